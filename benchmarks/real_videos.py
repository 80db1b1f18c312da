"""The real video clips the video benchmarks run on (../shared/data/videos), by name; imported by
``overlay_speed.py`` and ``video_throughput.py`` (benchmarks run as scripts, so this folder is on the path)."""

from __future__ import annotations

from pathlib import Path

VIDEOS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "videos"
CLIPS = {
    "pose2sim multi cam01": VIDEOS / "pose2sim" / "Demo_MultiPerson" / "videos" / "cam01.mp4",
    "sports2d demo": VIDEOS / "sports2d" / "demo.mp4",
    "vtest": VIDEOS / "opencv" / "vtest.avi",
}
