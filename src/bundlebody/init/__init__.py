"""Per-frame initialisation: the lifter, bundlebody's free stand-in for the paper's HMR initialiser.

* ``bundlebody.init.lifter``: the network (a residual MLP on box-normalised COCO-17 keypoints), loading
  the shipped weights (``bundlebody/data/lifter.pt``, provenance in ``lifter.txt``) and inference:
  ``load_lifter().predict(keypoints (T, 17, 3) px) -> BodyParams`` (Anny pose, clip shape and
  weak-perspective camera in image px), or ``lifter_initialisation(body, keypoints)`` as a drop-in for
  ``fitting.rest_initialisation``.
* ``bundlebody.training.lifter``: synthesising training data (retargeted free mocap of the prior's fixed
  train split, virtual cameras, detector-like noise), the training loop and the held-out evaluation.
  Rebuild the weights with ``bundlebody init train``.
"""
