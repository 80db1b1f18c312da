"""From a video file to per-frame 2D people: decoding, detection, tracking.

* :mod:`bundlebody.video.decode` -- PyAV streaming decoder (RGB uint8 frames, frame ranges, frame
  counts by decoding, clear errors for unreadable or truncated files).
* :mod:`bundlebody.video.detect` -- the :class:`~bundlebody.video.detect.Detector` protocol, the
  per-frame :class:`~bundlebody.video.detect.Detections`, detectors that replay keypoint files, and
  :func:`~bundlebody.video.detect.detect_video` (video in, a ``KeypointSequence`` out).
* :mod:`bundlebody.video.blazepose` -- the default detector: MediaPipe BlazePose (Apache-2.0),
  multi-person, run on LiteRT with our own pre/post-processing, plus a tiled pass for small people.
* :mod:`bundlebody.video.models` -- getting the BlazePose model files offline (from the mediapipe
  wheel on PyPI, once, into bundlebody's cache) and checking them.
* :mod:`bundlebody.video.track` -- the paper's shortest-path tracking through the detections
  (Arnab et al. 2019, section 4, "Initialisation by tracking").

Nothing here is imported by ``import bundlebody``; PyAV and LiteRT are loaded when first used.
"""
