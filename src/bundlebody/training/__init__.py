"""Training: how the shipped data files are fitted, and the lifter's fine-tuning on the data engine's output.

* ``corpus``: the shared mocap corpus as training data (index, the one fixed train / held-out split, per-source
  sampling and licences, retargeting with a cache).
* ``prior``: the joint-angle GMM fitted on it (``bundlebody prior fit``; ``data/pose_prior_*.npz``).
* ``lifter``: the per-frame lifter's training data (virtual cameras, detector-like noise), training loop and
  held-out evaluation (``bundlebody init train``; ``data/lifter.pt``), and its fine-tuning on pseudo-labels.
* ``pseudo_labels``: a compiled data engine dataset's selected inlier frames, read as training targets.
* ``cli``: the ``bundlebody init`` and ``bundlebody prior`` commands.

Nothing here runs when a video is fitted: the fitting path loads the files these build (``init.lifter``,
``prior.files``), never this room.
"""
