"""Every clip of ../shared/data/videos: what `fit VIDEO` writes is accepted by export, view and report, and
no track has a frame outside its span (issue 14). Slow (detection): ``pytest -m slow tests/test_real_clips.py``.

``BUNDLEBODY_TEST_DETECTIONS=<folder>`` reuses ``<folder>/<clip name>.npz`` from ``bundlebody detect`` (clip
name: ``Demo_MultiPerson_cam01``, ``sports2d_demo``, ``opencv_vtest``) where present, else detects.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bundlebody.cli import app
from bundlebody.io.fits import read_fits

runner = CliRunner()
VIDEOS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "videos"
CLIPS = sorted(p for p in VIDEOS.rglob("*") if p.suffix.lower() in (".mp4", ".avi")) if VIDEOS.exists() else []


def clip_name(video: Path) -> str:
    folder = video.parent.parent.name if video.parent.name == "videos" else video.parent.name
    return f"{folder}_{video.stem}"


def check_result(out: Path, tmp: Path) -> dict:
    """Assert the documented contract on a fit VIDEO folder; export, view and report every track."""
    summary = json.loads((out / "summary.json").read_text())
    assert not list(out.rglob("*.tmp*"))
    pages = []
    for row in summary["tracks"]:
        path = out / row["fits"]
        data = read_fits(path)
        T = data["pose"].shape[0]
        assert int(data["first_frame"]) == row["first_frame"] and row["first_frame"] + T - 1 == row["last_frame"]
        assert data["observed"][0] and data["observed"][-1] and int(data["observed"].sum()) == row["tracked_frames"]
        assert (data["camera"][:, 0] > 0).all(), f"track {row['id']}: camera scale not positive"
        assert len(row["inlier_mask"]) == T and row["inlier_frames"] <= row["tracked_frames"]
        for fmt in ("bvh", "glb", "csv"):
            result = runner.invoke(app, ["export", str(path), "--format", fmt, "--out", str(tmp / f"{row['id']}.{fmt}")])
            assert result.exit_code == 0, result.output
        pages.append(str(path))
    if pages:
        result = runner.invoke(app, ["view", *pages, "--out", str(tmp / "view.html"), "--quiet"])
        assert result.exit_code == 0, result.output
        result = runner.invoke(app, ["report", str(out / "tracks"), "--out", str(tmp / "report.html")])
        assert result.exit_code == 0, result.output
    return summary


@pytest.mark.slow
@pytest.mark.parametrize("video", CLIPS, ids=[clip_name(v) for v in CLIPS])
def test_every_real_clip_fits_into_files_every_reader_accepts(video, tmp_path):
    out = tmp_path / "out"
    args = ["fit", str(video), "--out", str(out), "--quiet"]
    cache = os.environ.get("BUNDLEBODY_TEST_DETECTIONS")
    if cache and (Path(cache) / f"{clip_name(video)}.npz").exists():
        args += ["--detections", str(Path(cache) / f"{clip_name(video)}.npz")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = check_result(out, tmp_path)
    print(clip_name(video), summary["frames"], "frames;", [(t["id"], t["first_frame"], t["last_frame"], t["tracked_frames"], t["inlier_frames"])
                                                          for t in summary["tracks"]])  # fmt: skip
