"""Input and output: 2D keypoint files (``bundlebody.io.keypoints``) and atomic writes (``bundlebody.io.atomic``)."""
