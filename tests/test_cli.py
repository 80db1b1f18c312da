"""The command line as a user meets it: help, version, doctor, fit on every input format, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from bundlebody.cli import app
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
from bundlebody.io.fits import read_fits

runner = CliRunner()


@pytest.fixture(scope="module")
def clip(anny32):
    poses = smooth_pose_sequence(12, len(anny32.optimised_bones), torch.Generator().manual_seed(1))
    return make_clip(anny32, poses, seed=2)


def _coco_results(clip, path, extra_person: bool = True, nan_frame: int | None = None):
    entries = []
    for t in range(clip.keypoints_2d.shape[0]):
        kp = torch.cat([clip.keypoints_2d[t], clip.confidences[t, :, None]], -1).numpy().astype(float)
        if nan_frame == t:
            kp[3, :2] = np.nan
        entries.append({"image_id": t, "category_id": 1, "keypoints": [None if np.isnan(v) else v for v in kp.reshape(-1)], "score": 0.9})
        if extra_person:  # a smaller, lower-scoring bystander that must not be fitted
            entries.append({"image_id": t, "category_id": 1, "keypoints": (kp * [0.3, 0.3, 1.0]).reshape(-1).tolist(), "score": 0.2})
    path.write_text(json.dumps(entries))
    return path


def test_help_and_version():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0 and "fit" in result.output and "doctor" in result.output
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("bundlebody ")


def test_doctor_reports_body_model_and_cache(anny32):
    result = runner.invoke(app, ["doctor"])
    assert result.exit_code == 0, result.output
    assert "Anny" in result.output and "cache" in result.output
    assert "[ok] pose prior" in result.output and "lifter" in result.output and "BlazePose" in result.output


@pytest.mark.parametrize("solver", ["lm", "none"])
def test_fit_coco_results_writes_the_documented_files(clip, tmp_path, solver):
    inp = _coco_results(clip, tmp_path / "kp.json", extra_person=False, nan_frame=3)
    out = tmp_path / "out"
    result = runner.invoke(app, ["fit", str(inp), "--out", str(out), "--solver", solver, "--max-iters", "15", "--quiet"])
    assert result.exit_code == 0, result.output
    fits = read_fits(out / "fits.npz")
    T = clip.keypoints_2d.shape[0]
    assert fits["keypoints3d"].shape == (T, 17, 3) and fits["keypoints3d_init"].shape == (T, 17, 3)
    assert fits["keypoints2d"].shape == (T, 17, 2)
    assert list(fits["keypoint_names"][:2]) == ["nose", "left_eye"]
    assert np.isfinite(fits["keypoints3d"]).all()
    summary = json.loads((out / "summary.json").read_text())
    for key in ("frames", "energy_total", "energy_terms", "E_norm", "iterations", "solve_seconds", "solver", "preset", "bundlebody_version"):
        assert key in summary
    assert summary["frames"] == T and summary["solver"] == solver
    if solver == "none":
        np.testing.assert_allclose(fits["pose"], fits["pose_init"])
    else:
        assert summary["energy_total"] < summary["initial_energy"]
    err = np.abs(fits["keypoints2d"] - clip.keypoints_2d.numpy()).mean()
    assert err < 40


@pytest.mark.parametrize("solver", ["lm", "none"])
def test_a_keypoint_file_with_several_people_is_tracked_like_a_video(clip, tmp_path, solver):
    """Every person of a multi-person keypoint file is tracked (the paper's shortest paths) and fitted, in the
    video layout; before, only the highest-scoring person per frame was fitted (issue 18 item 5)."""
    inp = _coco_results(clip, tmp_path / "kp.json", nan_frame=3)
    out = tmp_path / "out"
    result = runner.invoke(app, ["fit", str(inp), "--out", str(out), "--solver", solver, "--max-iters", "15", "--quiet"])
    assert result.exit_code == 0, result.output
    assert not (out / "fits.npz").exists()
    summary = json.loads((out / "summary.json").read_text())
    T = clip.keypoints_2d.shape[0]
    assert summary["frames"] == T and len(summary["tracks"]) == 2 and summary["input"] == str(inp)
    errors = []
    for row in summary["tracks"]:
        fits = read_fits(out / row["fits"])
        assert fits["keypoints3d"].shape == (row["frames"], 17, 3) and row["tracked_frames"] == T
        errors.append(np.abs(fits["keypoints2d"] - clip.keypoints_2d.numpy()).mean())
        if solver == "none":
            np.testing.assert_allclose(fits["pose"], fits["pose_init"])
    assert min(errors) < 40 < max(errors)  # one track is the main person, the other the small bystander
    assert (out / "detections.npz").exists()
    bad = runner.invoke(app, ["fit", str(inp), "--out", str(tmp_path / "o2"), "--init", f"file:{tmp_path / 'x.npz'}", "--quiet"])
    assert bad.exit_code != 0 and "--init" in bad.output and "people per frame" in bad.output


def test_fit_openpose_folder_and_terms(clip, tmp_path):
    folder = tmp_path / "openpose"
    folder.mkdir()
    body25_from_coco = {0: 0, 16: 1, 15: 2, 18: 3, 17: 4, 5: 5, 2: 6, 6: 7, 3: 8, 7: 9, 4: 10, 12: 11, 9: 12, 13: 13, 10: 14, 14: 15, 11: 16}
    for t in range(clip.keypoints_2d.shape[0]):
        body25 = np.zeros((25, 3))
        kp = torch.cat([clip.keypoints_2d[t], clip.confidences[t, :, None]], -1).numpy()
        for op, coco in body25_from_coco.items():
            body25[op] = kp[coco]
        (folder / f"clip_{t:012d}_keypoints.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": body25.reshape(-1).tolist()}]}))
    out = tmp_path / "out"
    result = runner.invoke(app, ["fit", str(folder), "--out", str(out), "--terms", "R,P", "--max-iters", "10", "--quiet"])
    assert result.exit_code == 0, result.output
    fits = read_fits(out / "fits.npz")
    assert np.all(fits["energy_E_T3d"] == 0) and np.any(fits["energy_E_R"] > 0)


def test_fit_with_zero_confidence_frames_and_one_frame(clip, tmp_path, anny32):
    from bundlebody.io.keypoints import KeypointSequence, write_keypoints_npz

    kp = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1).numpy().astype(np.float32)
    kp[4:7, :, 2] = 0.0  # three frames with no detection at all
    seq = KeypointSequence(keypoints=kp[:, None], scores=np.ones((len(kp), 1), np.float32), people=np.ones(len(kp), int),
                           image_size=np.array([450, 450]), fps=30.0, source="test")
    write_keypoints_npz(tmp_path / "kp.npz", seq)
    result = runner.invoke(app, ["fit", str(tmp_path / "kp.npz"), "--out", str(tmp_path / "a"), "--max-iters", "10", "--quiet"])
    assert result.exit_code == 0, result.output
    assert np.isfinite(read_fits(tmp_path / "a" / "fits.npz")["keypoints3d"]).all()
    one = KeypointSequence(keypoints=kp[:1, None], scores=np.ones((1, 1), np.float32), people=np.ones(1, int),
                           image_size=np.array([450, 450]), fps=None, source="test")
    write_keypoints_npz(tmp_path / "one.npz", one)
    result = runner.invoke(app, ["fit", str(tmp_path / "one.npz"), "--out", str(tmp_path / "b"), "--max-iters", "10", "--quiet"])
    assert result.exit_code == 0, result.output
    assert np.isfinite(read_fits(tmp_path / "b" / "fits.npz")["keypoints3d"]).all()


def test_fit_init_from_file_round_trips(clip, tmp_path):
    inp = _coco_results(clip, tmp_path / "kp.json", extra_person=False)
    runner.invoke(app, ["fit", str(inp), "--out", str(tmp_path / "first"), "--solver", "none", "--quiet"])
    result = runner.invoke(app, ["fit", str(inp), "--out", str(tmp_path / "second"), "--solver", "none",
                                 "--init", f"file:{tmp_path / 'first' / 'fits.npz'}", "--quiet"])
    assert result.exit_code == 0, result.output
    a, b = read_fits(tmp_path / "first" / "fits.npz"), read_fits(tmp_path / "second" / "fits.npz")
    np.testing.assert_allclose(a["pose"], b["pose"], atol=1e-6)


@pytest.mark.parametrize(
    "args, message",
    [
        (["fit", "MISSING.json", "--out", "o"], "MISSING.json"),
        (["fit", "{kp}", "--out", "o", "--solver", "magic"], "--solver"),
        (["fit", "{kp}", "--out", "o", "--preset", "nope"], "--preset"),
        (["fit", "{kp}", "--out", "o", "--terms", "RX"], "--terms"),
        (["fit", "{kp}", "--out", "o", "--init", "file:NOPE.npz"], "NOPE.npz"),
        (["fit", "{kp}", "--out", "o", "--init", "nonsense"], "--init"),
        (["fit", "{people}", "--out", "o", "--init", "nonsense"], "unknown initialisation 'nonsense'"),
        (["benchmark", "mocap", "{kp}", "--init", "file:x.npz"], "lifter | rest"),
        (["benchmark", "mocap", "{kp}", "--init", "nonsense"], "unknown initialisation 'nonsense'"),
    ],
)
def test_bad_input_gives_a_one_line_error(clip, tmp_path, args, message):
    kp = _coco_results(clip, tmp_path / "kp.json", extra_person=False)
    people = _coco_results(clip, tmp_path / "people.json", extra_person=True)
    args = [a.replace("{people}", str(people)) for a in args]
    args = [a.replace("{kp}", str(kp)) for a in args]
    result = runner.invoke(app, args)
    assert result.exit_code != 0
    assert message in result.output
    assert not (tmp_path / "o" / "fits.npz").exists()


def test_wrong_keypoint_count_names_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"image_id": 0, "category_id": 1, "keypoints": [1.0] * 54, "score": 1.0}]))
    result = runner.invoke(app, ["fit", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code != 0 and "bad.json" in result.output


def test_fit_kinetics_preset_on_several_people_keeps_each_track_on_its_person(clip, tmp_path):
    inp = _coco_results(clip, tmp_path / "kp.json", extra_person=True)
    out = tmp_path / "out"
    result = runner.invoke(app, ["fit", str(inp), "--out", str(out), "--preset", "kinetics", "--max-iters", "15", "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["preset"] == "kinetics" and len(summary["tracks"]) == 2
    # the bystander is a scaled-down copy; the inner min may only pick detections no other track claims, so
    # the main person's track stays matched to the main person on every frame
    seen = clip.confidences.numpy() > 0
    matched = []
    for row in summary["tracks"]:
        fits = read_fits(out / row["fits"])
        matched.append(np.abs(fits["observed2d"][..., :2] - clip.keypoints_2d.numpy())[seen].max())
        assert json.loads((out / "tracks" / str(row["id"]) / "summary.json").read_text())["settings"]["energy"]["tau_R"] == 50.0
    assert min(matched) < 1e-3



def test_stage_times_line_adds_up_the_stages():
    from bundlebody.cli import stage_times

    line = stage_times({"detect_s": 48.0, "track_s": 0.25, "fit_s": 10.5, "render_s": 21.25}, 100)
    assert line.startswith("stages: detect 48.0 s, track 0.2 s, fit 10.5 s, render 21.2 s")
    assert "total 80.0 s, 1.2 frames/s" in line and "model loading not counted" in line
    assert "frames/s" not in stage_times({"track_s": 0.0}, 0)


def test_fit_weighs_the_lifters_keypoints_by_its_trust_only_with_the_lifter(clip, tmp_path):
    """``[energy] init_trust_m``: with the lifter's initialisation the fit runs and records the setting; with
    ``--init rest`` it is refused naming the setting, and nothing is written."""
    runner = CliRunner()
    inp = _coco_results(clip, tmp_path / "kp.json", extra_person=False)
    cfg = tmp_path / "trust.toml"
    cfg.write_text("[energy]\ninit_trust_m = 0.03\n")
    out = tmp_path / "fit"
    result = runner.invoke(app, ["fit", str(inp), "--out", str(out), "--config", str(cfg), "--max-iters", "5", "--quiet"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "summary.json").read_text())["settings"]["energy"]["init_trust_m"] == 0.03
    refused = runner.invoke(app, ["fit", str(inp), "--out", str(tmp_path / "rest"), "--init", "rest", "--config", str(cfg), "--quiet"])
    assert refused.exit_code != 0 and "init_trust_m" in refused.output and "lifter" in refused.output
    assert not (tmp_path / "rest").exists()
