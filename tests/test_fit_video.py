"""bundlebody fit VIDEO end to end on a real clip, and its bad inputs (one-line errors, no partial files)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bundlebody.cli import app
from bundlebody.io.fits import read_fits

runner = CliRunner()


@pytest.fixture(scope="module")
def multi_person(shared_data):
    return shared_data / "videos" / "pose2sim" / "Demo_MultiPerson" / "videos" / "cam01.mp4"


def test_fit_video_writes_the_documented_layout(multi_person, tmp_path_factory):
    import time

    from bundlebody.dataset.selection import inlier_mask

    out = tmp_path_factory.mktemp("video")
    started = time.perf_counter()
    result = runner.invoke(app, ["fit", str(multi_person), "--out", str(out), "--max-frames", "12", "--max-iters", "15", "--quiet"])
    wall = time.perf_counter() - started
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 12 and summary["preset"] == "h36m"
    assert summary["focal_px"] == max(summary["image_size"])  # --focal auto: perspective, the longest side
    assert len(summary["tracks"]) >= 2  # three people walk through this clip
    stages = [summary["timings"][key] for key in ("detect_s", "track_s", "fit_s", "render_s")]
    assert all(t > 0 for t in stages) and sum(stages) <= wall, (stages, wall)  # each stage ran, inside the run
    for track in summary["tracks"]:
        fits = read_fits(out / track["fits"])
        span = track["last_frame"] - track["first_frame"] + 1  # a track is fitted over its own span
        assert fits["keypoints3d"].shape == (span, 17, 3) and np.isfinite(fits["keypoints3d"]).all()
        assert json.loads((out / "tracks" / str(track["id"]) / "summary.json").read_text())["frames"] == span
        # the paper's inlier test, recomputed from the written projections and detections (kinetics' 5 px hinge,
        # tau_R 50: the rule every track is selected by), on the frames the person was observed
        expected = inlier_mask(fits["keypoints2d"], fits["observed2d"], tuple(summary["image_size"])) & fits["observed"]
        assert track["inlier_mask"] == expected.astype(int).tolist() and track["inlier_frames"] == int(expected.sum())
    assert (out / "overlay.mp4").stat().st_size > 1000 and (out / "contact_sheet.png").stat().st_size > 1000
    assert summary["overlay_style"] == "mesh"  # the fitted bodies are drawn (tests/viz/test_mesh.py checks the pixels)
    assert (out / "detections.npz").exists()
    assert not list(out.rglob("*.tmp*"))
    # the fast version of tests/test_real_clips.py: export, view and report accept every track of a real clip
    from test_real_clips import check_result

    check_result(out, tmp_path_factory.mktemp("readers"))
    # --no-overlay: the same fit, nothing drawn; the summary names no picture; the stage line is printed
    again = tmp_path_factory.mktemp("no-overlay")
    result = runner.invoke(app, ["fit", str(multi_person), "--out", str(again), "--max-frames", "12", "--max-iters", "15",
                                 "--detections", str(out / "detections.npz"), "--no-overlay"])  # fmt: skip
    assert result.exit_code == 0, result.output
    plain = json.loads((again / "summary.json").read_text())
    assert plain["overlay"] is None and plain["contact_sheet"] is None and "render_s" not in plain["timings"]
    assert not (again / "overlay.mp4").exists() and not (again / "contact_sheet.png").exists()
    assert [t["tracked_frames"] for t in plain["tracks"]] == [t["tracked_frames"] for t in summary["tracks"]]
    assert "stages: detect" in result.output and "frames/s" in result.output and "render" not in result.output.split("stages:")[1]


def test_not_a_video_gives_a_one_line_error(tmp_path):
    bad = tmp_path / "fake.mp4"
    bad.write_bytes(b"this is not a video")
    result = runner.invoke(app, ["fit", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code != 0 and "fake.mp4" in result.output
    assert not (tmp_path / "o" / "summary.json").exists()


def test_bad_focal_gives_a_one_line_error_before_anything_is_written(multi_person, tmp_path):
    out = tmp_path / "o"
    result = runner.invoke(app, ["fit", str(multi_person), "--out", str(out), "--focal", "wide", "--quiet"])
    assert result.exit_code != 0 and "--focal" in result.output and "wide" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not out.exists()


def test_bad_overlay_style_gives_a_one_line_error_before_anything_is_written(multi_person, tmp_path):
    out = tmp_path / "o"
    result = runner.invoke(app, ["fit", str(multi_person), "--out", str(out), "--overlay-style", "cube"])
    assert result.exit_code == 2 and "--overlay-style" in result.output and "mesh, skeleton, both" in result.output
    assert "Traceback" not in result.output and not out.exists()


def test_missing_video(tmp_path):
    result = runner.invoke(app, ["fit", str(tmp_path / "none.mp4"), "--out", str(tmp_path / "o")])
    assert result.exit_code != 0 and "none.mp4" in result.output


def _write_video(path, frames: int, size=(320, 240)):
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        for t in range(frames):
            image = np.full((size[1], size[0], 3), 40 + 10 * t, np.uint8)  # an empty grey room
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


@pytest.mark.parametrize("frames", [1, 6])
def test_video_with_no_people_gives_an_empty_but_valid_result(tmp_path, frames):
    video = tmp_path / "empty.mp4"
    _write_video(video, frames)
    out = tmp_path / "out"
    result = runner.invoke(app, ["fit", str(video), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == frames and summary["tracks"] == []
    assert (out / "overlay.mp4").exists() and (out / "contact_sheet.png").exists()
    assert not list(out.rglob("*.tmp*"))


def test_a_ready_detector_is_used_as_given(multi_person, anny32, tmp_path):
    """fit_video(detector=...): the caller's detector runs (here tracking mode on one instance), not one made
    from backend / detect_every; the summary says which detect_every ran; --overlay-style skeleton is kept."""
    from bundlebody.config import PRESETS, SolverConfig
    from bundlebody.fit_video import fit_video
    from bundlebody.video.blazepose import BlazePoseDetector

    detector = BlazePoseDetector(workers=1, detect_every=4)
    summary = fit_video(multi_person, tmp_path / "o", anny32, PRESETS["h36m"], SolverConfig(max_iterations=5), max_frames=8,
                        detector=detector, overlay_style="skeleton")  # fmt: skip
    assert summary["detect_every"] == 4 and summary["frames"] == 8 and summary["overlay_style"] == "skeleton"
    assert 0 < detector.stats["detector_runs"] < 8 * 9  # keyframes only (9 passes each), not every frame
    detector.close()
