"""The joint-angle prior E_J: a Gaussian mixture over Anny's non-root optimised bones' rotation vectors.

``gmm`` (the mixture: NLL, gradient, curvature, EM fitting, npz files), ``fit`` (building it from the
shared mocap corpus retargeted onto Anny), ``files`` (the shipped priors: ``load_pose_prior("cmu")``).
"""
