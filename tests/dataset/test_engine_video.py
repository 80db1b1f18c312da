"""The data engine on a real video (BlazePose detection; slow: run with -m slow): clips of --clip-seconds,
every clip's tracks stored, `dataset show` renders the overlay of a stored clip from its fits."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

DEMO = Path(__file__).resolve().parents[2] / "src" / "bundlebody" / "demo_data" / "pose2sim_single_cam01.mp4"
BIN = Path(sys.executable).parent


@pytest.mark.slow
def test_video_clips_then_show(tmp_path):
    out = tmp_path / "D"
    done = subprocess.run([str(BIN / "bundlebody"), "dataset", "build", str(DEMO), "--out", str(out), "--clip-seconds", "0.5",
                           "--min-track-frames", "10", "--workers", "2", "--quiet"], capture_output=True, text=True, timeout=1800)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    clips = pq.read_table(out / "clips.parquet").to_pylist()
    assert sorted({(r["clip_start"], r["clip_stop"]) for r in clips}) == [(0, 30), (30, 60), (60, 100)]
    tracked = [r for r in clips if r["track_id"] >= 0]
    assert tracked and all(r["kind"] == "video" and r["clip_start"] <= r["first_frame"] <= r["last_frame"] < r["clip_stop"] for r in tracked)
    frames = pq.read_table(out / "frames").to_pylist()
    for r in frames:
        clip = next(c for c in tracked if c["video_id"] == r["video_id"] and c["track_id"] == r["track_id"])
        assert clip["first_frame"] <= r["frame"] <= clip["last_frame"] and abs(r["time_s"] - r["frame"] / 60.0) < 1e-9
    video_id = tracked[-1]["video_id"]
    shown = subprocess.run([str(BIN / "bundlebody"), "dataset", "show", str(out), video_id], capture_output=True, text=True, timeout=600)
    assert shown.returncode == 0, shown.stderr
    assert (out / "show" / f"{video_id}.html").is_file() and (out / "show" / f"{video_id}.mp4").stat().st_size > 1000
