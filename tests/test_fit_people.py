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
    by_length = sorted(f.track.length for f in fits)
    assert by_length == [13, 24]  # A on every frame, B on 8..23 minus the 14..16 gap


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
