"""Experiment drivers: the benchmarks behind docs/RESULTS.md, each fitting clips with the real pipeline and scoring them with
``bundlebody.eval`` (metrics, observation models, synthetic clips, triangulation).

* ``mocap_benchmark``: the paper's ablation on held-out free mocap through virtual cameras (``bundlebody benchmark mocap``);
* ``real_cameras``: the AIST++ sequence in its real 9-camera calibration;
* ``pose2sim_check``: the Pose2Sim 4-view check of ``fit VIDEO`` against a triangulated reference.
"""
