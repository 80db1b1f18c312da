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


def _spy_fits(monkeypatch):
    """Record what fit_people hands the real fit_keypoints (which still runs)."""
    from bundlebody import fit_video as module

    calls = []
    real = module.fit_keypoints

    def spy(*args, **kwargs):
        calls.append(kwargs)
        fit = real(*args, **kwargs)
        kwargs["fit"] = fit  # tracks are fitted side by side: calls come in any order, matched by their fit
        return fit

    monkeypatch.setattr(module, "fit_keypoints", spy)
    return calls


def _with_bystander():
    """two_people plus a passer-by detected on frames 18-21 only (too short to be tracked: unclaimed)."""
    from synthetic_people import sequence

    b = [t for t in range(8, 24) if not 14 <= t <= 16]
    return sequence(24, [dict(frames=range(24), x0=150, dx=4), dict(frames=b, x0=520, dx=-3), dict(frames=range(18, 22), x0=330, dx=0)])


def test_no_inner_min_without_its_truncation(anny32, monkeypatch):
    """The h36m energy (no tau_R, no tau_I) fits each track to its own detections only: an untruncated inner
    min would let the passer-by pull the fit at full weight (issue 18 item 4). Before, every video fit got
    the unclaimed detections whatever the preset."""
    calls = _spy_fits(monkeypatch)
    fits = fit_people(_with_bystander(), (640.0, 480.0), anny32, PRESETS["h36m"], FAST, focal_px=640.0, min_track_length=5)
    assert len(fits) == 2 and len(calls) == 2
    assert all(c["candidates"] is None and c["candidate_inits"] is None for c in calls)


def test_the_robust_energy_gets_every_candidate_detection_and_initialisation(anny32, monkeypatch):
    """With tau_R and tau_I (kinetics) E_R's and E_I's inner mins see the unclaimed passer-by on the track's
    own frames: its detections, and the initialiser's estimate of it on exactly the frames it is detected."""
    calls = _spy_fits(monkeypatch)
    fits = fit_people(_with_bystander(), (640.0, 480.0), anny32, PRESETS["kinetics"], FAST, focal_px=640.0, min_track_length=5)
    a = next(i for i, f in enumerate(fits) if f.first_frame == 0 and f.fit.frames == 24)
    call = next(c for c in calls if c["fit"] is fits[a].fit)
    cand = call["candidates"]
    assert cand is not None and cand.shape[0] == 24
    seen = (cand[..., 2] > 0).any(-1).sum(1)  # detections offered per frame: A itself, plus the passer-by on 18-21
    assert seen[18:22].tolist() == [2, 2, 2, 2] and (seen[:18] == 1).all() and (seen[22:] == 1).all()
    (other,), frames = call["candidate_inits"], call["candidate_init_frames"]
    assert np.flatnonzero(frames[:, 0].numpy()).tolist() == [18, 19, 20, 21]
    assert other.pose.shape == fits[a].fit.params.pose.shape


def test_e_i_inner_min_takes_the_nearest_initialisation_only_where_it_exists(anny32):
    """Eq. 11's inner min: in a frame where another person's initial estimate is nearer to the body than the
    track's own, E_I measures from it; where that person has no estimate, from the track's own."""
    import torch

    from bundlebody.solve.problem import energy, make_problem

    sequence = _with_bystander()
    kp = torch.from_numpy(sequence.keypoints[:, 0]).to(torch.float64)
    from bundlebody.fitting import rest_initialisation

    own = rest_initialisation(anny32, kp)
    truth = own.to(torch.float64)
    bent = truth.pose.clone()
    bent[:, 1:] += 0.4  # the track's own estimate: every bone 0.4 rad off
    own_init = type(truth)(truth.shape, bent, truth.camera)
    frames = torch.zeros(24, 1, dtype=torch.bool)
    frames[[3, 9]] = True
    w = PRESETS["kinetics"]
    problem = make_problem(anny32, kp[..., :2], kp[..., 2], own_init, w, (640.0, 480.0), candidate_inits=[truth],
                           candidate_init_frames=frames)  # fmt: skip
    e = energy(problem, truth, anny32.keypoint_rig(truth.shape.to(torch.float64)))
    near = [3, 9]
    far = [t for t in range(24) if t not in near]
    assert float(e.initialisation_untruncated[near].abs().max()) < 1e-9  # matched to the exact estimate
    assert float(e.initialisation_untruncated[far].min()) > 1e-3  # still measured from the bent own estimate
    torch.testing.assert_close(e.init_3d[far], problem.keypoints_3d_init[far])


def test_the_lifters_trust_weighs_only_the_tracks_own_estimate_in_the_inner_min(anny32):
    """``init_weights`` are the track's own estimate's: in a frame where the inner min of E_I picks another person's
    estimate those rows weigh 1. With the own estimate's trust at 0 everywhere, E_I vanishes where the own estimate is
    the nearer one and stays where the other person's (truth) is."""
    import torch

    from bundlebody.solve.problem import energy, make_problem

    sequence = _with_bystander()
    kp = torch.from_numpy(sequence.keypoints[:, 0]).to(torch.float64)
    from bundlebody.fitting import rest_initialisation

    truth = rest_initialisation(anny32, kp).to(torch.float64)
    bent = truth.pose.clone()
    bent[:, 1:] += 0.4
    own_init = type(truth)(truth.shape, bent, truth.camera)
    frames = torch.zeros(24, 1, dtype=torch.bool)
    frames[[3, 9]] = True
    problem = make_problem(anny32, kp[..., :2], kp[..., 2], own_init, PRESETS["kinetics"], (640.0, 480.0), candidate_inits=[truth],
                           candidate_init_frames=frames, init_weights=torch.zeros(24, 17))  # fmt: skip
    near_truth = type(truth)(truth.shape, truth.pose + 0.05, truth.camera)
    e = energy(problem, near_truth, anny32.keypoint_rig(truth.shape.to(torch.float64)))
    far = [t for t in range(24) if t not in (3, 9)]
    assert float(e.initialisation_untruncated[far].abs().max()) < 1e-12  # own estimate picked: its trust (0) applies
    assert float(e.initialisation_untruncated[[3, 9]].min()) > 1e-6  # the other estimate picked: weight 1


def test_tracks_fitted_side_by_side_give_the_same_fits_in_track_order(people, anny32):
    sequence, serial = people
    parallel = fit_people(sequence, (640.0, 480.0), anny32, PRESETS["h36m"], FAST, focal_px=640.0, min_track_length=5, workers=2)
    one = fit_people(sequence, (640.0, 480.0), anny32, PRESETS["h36m"], FAST, focal_px=640.0, min_track_length=5, workers=1)
    for fits in (parallel, one):
        assert [f.id for f in fits] == [f.id for f in serial]
        for a, b in zip(fits, serial):
            for name in ("pose", "shape", "camera"):
                np.testing.assert_array_equal(getattr(a.fit.params, name).numpy(), getattr(b.fit.params, name).numpy())
            assert a.row == b.row


@pytest.mark.parametrize("workers", [1, 2])
def test_map_tracks_reports_progress_and_raises_the_first_failing_track_in_track_order(workers):
    import threading
    import time

    from bundlebody.errors import BundleBodyError
    from bundlebody.fit_video import _map_tracks

    done, started, gate = [], [], threading.Event()

    def fit(number):
        started.append(number)
        if number == 3:
            gate.set()
            raise BundleBodyError("track 3 failed")
        if number == 1:
            gate.wait(5)  # fails after track 3 has failed, but comes first
            time.sleep(1.0)  # (margins for the main thread to cancel what has not started, on a loaded machine)
            raise BundleBodyError("track 1 failed")
        time.sleep(1.0 if number > 3 else 0.0)
        return number

    assert _map_tracks(lambda n: n * 10, [1, 5, 2, 9], workers, done.append) == [0, 10, 20, 30]
    assert done == [0, 1, 2, 3, 4]
    if workers == 2:
        with pytest.raises(BundleBodyError, match="track 1 failed"):
            _map_tracks(fit, [6, 5, 4, 3, 2, 1], workers, lambda d: None)
        assert 5 not in started  # once a fit has failed, no new one starts (4 had: its thread was free first)
    else:
        with pytest.raises(BundleBodyError, match="track 1 failed"):
            _map_tracks(fit, [1] * 6, workers, lambda d: None)
        assert started == [0, 1]
