"""fit_people: every person of a detected sequence tracked and bundle-adjusted in memory (the data engine's entry)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from synthetic_people import two_people, write_video

from bundlebody.config import PRESETS, SolverConfig
from bundlebody.fit_video import TrackFit, fit_people, inlier_frames

FAST = SolverConfig(max_iterations=4)


@pytest.fixture(scope="module")
def people(anny32):
    sequence = two_people()
    return sequence, fit_people(sequence, (640.0, 480.0), anny32, PRESETS["h36m"], FAST, focal_px=640.0, min_track_length=5)


def test_fit_people_returns_one_track_fit_per_person_and_writes_nothing(people, tmp_path, monkeypatch):
    sequence, fits = people
    assert len(fits) == 2 and all(isinstance(f, TrackFit) for f in fits)
    assert [f.id for f in fits] == [0, 1]
    for f in fits:
        assert f.observed.dtype == bool and f.observed.shape == (f.fit.frames,)
        assert f.inliers.shape == (f.fit.frames,)
        np.testing.assert_array_equal(f.inliers, inlier_frames(f.fit))
        assert not (f.inliers & ~f.observed).any()  # an unobserved frame is never an inlier
        assert f.row["id"] == f.id and f.row["tracked_frames"] == int(f.observed.sum()) == f.track.length
        assert f.row["first_frame"] == f.track.first and f.row["inlier_frames"] == int(f.inliers.sum())
        assert f.first_frame + f.fit.frames - 1 <= sequence.num_frames - 1
        # the observed mask is the track's detections placed on the fit's frames
        np.testing.assert_array_equal(f.observed, f.track.indices[f.first_frame : f.first_frame + f.fit.frames] >= 0)
    a, b = sorted(fits, key=lambda f: f.first_frame)
    assert (a.first_frame, a.fit.frames, a.track.length) == (0, 24, 24)  # A on every frame
    # B is fitted over its own span, 8..23, not the whole video; its gap 14..16 is marked unobserved
    assert (b.first_frame, b.fit.frames, b.track.length) == (8, 16, 13)
    assert np.flatnonzero(~b.observed).tolist() == [6, 7, 8]
    assert b.row["first_frame"] == 8 and b.row["last_frame"] == 23 and b.row["frames"] == 16
    for f in fits:  # a valid camera on every frame, gaps included
        assert (f.fit.params.camera[:, 0] > 0).all() and np.isfinite(f.fit.keypoints_2d.numpy()).all()


def test_fit_video_writes_what_fit_people_returns(people, anny32, tmp_path, monkeypatch):
    from bundlebody import fit_video as module
    from bundlebody.io.keypoints import write_keypoints

    sequence, fits = people
    video = write_video(tmp_path / "blank.mp4", sequence.num_frames)
    detections = write_keypoints(tmp_path / "detections.npz", sequence)
    out = tmp_path / "out"
    summary = module.fit_video(video, out, anny32, PRESETS["h36m"], FAST, detections=detections, min_track_length=5)
    assert [row["id"] for row in summary["tracks"]] == [f.id for f in fits]
    for row, f in zip(summary["tracks"], fits):
        assert {k: v for k, v in row.items() if k != "E_norm"} == {k: v for k, v in f.row.items() if k != "E_norm"}
        assert json.loads((out / row["fits"]).with_name("summary.json").read_text())["track"]["id"] == f.id
    assert set(summary["timings"]) >= {"detect_s", "track_s", "fit_s", "render_s"}

    # every file fit wrote is accepted by export, view and report; the report counts tracked frames
    from bundlebody.cli import app

    runner = CliRunner()
    for row in summary["tracks"]:
        fits_path = out / row["fits"]
        data = np.load(fits_path)
        assert int(data["first_frame"]) == row["first_frame"] and data["observed"].shape == (row["frames"],)
        for fmt in ("bvh", "glb", "csv"):
            result = runner.invoke(app, ["export", str(fits_path), "--format", fmt, "--out", str(tmp_path / f"{row['id']}.{fmt}")])
            assert result.exit_code == 0, result.output
        csv_frames = [int(line.split(",")[0]) for line in (tmp_path / f"{row['id']}.csv").read_text().splitlines()[1:]]
        assert csv_frames == list(range(row["first_frame"], row["last_frame"] + 1))  # video frame numbers
    pages = [str(out / row["fits"]) for row in summary["tracks"]]
    result = runner.invoke(app, ["view", *pages, "--no-mesh", "--out", str(tmp_path / "view.html")])
    assert result.exit_code == 0, result.output
    page = (tmp_path / "view.html").read_text()
    assert '"start":0.8' in page and '"observed":[true' in page  # B starts at frame 8 (10 fps); its gap is marked
    import shutil

    shutil.copytree(out / "tracks", tmp_path / "copy")  # report writes report.html into the folder it is given
    result = runner.invoke(app, ["report", str(tmp_path / "copy"), "--out", str(tmp_path / "r.html")])
    assert result.exit_code == 0, result.output
    import html

    text = html.unescape((tmp_path / "r.html").read_text())
    assert "13 with a detection, of 16 in the span" in text and "8 to 23" in text


def test_a_non_positive_initial_camera_scale_takes_the_nearest_positive_one():
    import torch

    from bundlebody.fitting import positive_camera_scale
    from bundlebody.solve.problem import BodyParams

    camera = torch.tensor([[2.0, 0, 0], [3.0, 1, 1], [-5.0, 2, 2], [float("nan"), 3, 3], [4.0, 4, 4]], dtype=torch.float64)
    init = BodyParams(torch.zeros(3, dtype=torch.float64), torch.zeros(5, 2, 3, dtype=torch.float64), camera)
    fixed = positive_camera_scale(init).camera
    assert fixed[:, 0].tolist() == [2.0, 3.0, 3.0, 4.0, 4.0]  # frame 2 from frame 1 (tie: earlier), frame 3 from 4
    ok = BodyParams(init.shape, init.pose, camera.abs().nan_to_num(1.0))
    assert positive_camera_scale(ok) is ok
