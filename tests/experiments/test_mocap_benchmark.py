"""The ablation benchmark: clips, observation models, rows, the JSON contract, and the real-camera check."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from bundlebody.cli import app
from bundlebody.experiments.mocap_benchmark import ROWS, make_benchmark_clip, run_rows
from bundlebody.eval.observations import detector_observations, gt_observations
from bundlebody.fitting import rest_initialisation

SEQUENCE = "npz/cmu_usc_csci520/07_05.npz"


@pytest.fixture(scope="module")
def sequence(shared_data):
    return shared_data / "mocap" / SEQUENCE


def test_gt_clip_observes_the_retargeted_body_exactly(anny32, sequence):
    clip = make_benchmark_clip(anny32, sequence, "gt", fps=10, seed=1, max_frames=12)
    T = clip.observations.shape[0]
    assert clip.observations.shape == (T, 17, 3) and clip.raw_std17.shape == (T, 17, 3)
    assert np.all(clip.observations[..., 2] == 1)
    # the retargeted body and the raw motion share the camera: limb joints agree to the retargeting residual
    assert clip.retarget_residual_mm < 30
    inside = (clip.observations[..., 0] > 0) & (clip.observations[..., 0] < 1280)
    assert inside.mean() > 0.9
    again = make_benchmark_clip(anny32, sequence, "gt", fps=10, seed=1, max_frames=12)
    np.testing.assert_array_equal(clip.observations, again.observations)  # fixed by the seed


def test_detector_model_drops_jitters_and_misses():
    rng = np.random.default_rng(0)
    T = 400
    base = np.tile(np.stack([np.linspace(100, 200, 17), np.linspace(50, 400, 17)], -1), (T, 1, 1))
    depth = np.full((T, 17), 5.0)
    obs = detector_observations(base, depth, rng)
    conf = obs[..., 2]
    assert 0.05 < (conf == 0).mean() < 0.4
    assert np.all(obs[conf == 0][:, :2] == 0)
    seen = conf > 0
    err = np.linalg.norm(obs[..., :2] - base, axis=-1)[seen]
    assert 1.0 < np.median(err) < 20.0  # jitter ~2% of a 350 px box
    assert (conf.sum(-1) == 0).any()  # some frames are missed entirely
    np.testing.assert_array_equal(gt_observations(base)[..., :2], base)


def test_rows_and_json_contract(anny32, sequence, tmp_path):
    clip = make_benchmark_clip(anny32, sequence, "gt", fps=10, seed=0, max_frames=10)
    rows, curves = run_rows(anny32, clip, rest_initialisation, None, ROWS)
    for row in ROWS:
        for key in ("mpjpe_mm", "pa_mpjpe_mm", "accel_mm", "ordinal_depth_acc", "ms_per_frame", "frames"):
            assert np.isfinite(rows[row][key]), (row, key)
        assert curves[row].shape == (10,)
    out = tmp_path / "b.json"
    result = CliRunner().invoke(app, ["benchmark", "mocap", str(sequence), "--observation", "gt", "--rows", "init,E_R+E_P+E_T",
                                      "--max-frames", "8", "--json", str(out), "--quiet"])  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert set(report) >= {"rows", "sequences", "observation", "fps", "seed", "preset", "version"}
    assert set(report["rows"]) == {"init", "E_R+E_P+E_T"}
    assert report["sequences"][0]["path"] == str(sequence)
    assert set(report["sequences"][0]["rows"]["init"]) >= {"mpjpe_mm", "pa_mpjpe_mm", "accel_mm", "ordinal_depth_acc", "ms_per_frame", "frames"}


def test_rows_weight_the_initialisation_by_the_lifters_trust(anny32, sequence, monkeypatch):
    """``init_trust_m``: the rows ask the lifter's initialiser for its trust in its own estimate; full trust is the
    plain fit, no trust on every keypoint another one (E_I's keypoint rows gone), the init row never changes, and
    an initialiser that cannot say how sure it is is refused naming the setting."""
    from dataclasses import replace

    from bundlebody.config import PRESETS
    from bundlebody.errors import BundleBodyError
    from bundlebody.init.lifter import LifterInitialiser

    clip = make_benchmark_clip(anny32, sequence, "detector", fps=10, seed=0, max_frames=10)
    rows = ("init", "E_R+E_P+E_T")
    asked = []

    def trust(value):
        def answer(self, body, keypoints, init, scale_m):
            asked.append((tuple(keypoints.shape), tuple(init.pose.shape), scale_m))
            return torch.full(keypoints.shape[:2], value, dtype=torch.float64)
        return answer

    weights = replace(PRESETS["h36m"], init_trust_m=0.03)
    lifter = LifterInitialiser()
    plain, _ = run_rows(anny32, clip, lifter, None, rows)
    monkeypatch.setattr(LifterInitialiser, "trust", trust(1.0))
    full, _ = run_rows(anny32, clip, lifter, None, rows, weights)
    monkeypatch.setattr(LifterInitialiser, "trust", trust(0.0))
    none, _ = run_rows(anny32, clip, lifter, None, rows, weights)
    assert asked == [((10, 17, 3), (10, len(anny32.optimised_bones), 3), 0.03)] * 2
    assert full["E_R+E_P+E_T"]["pa_mpjpe_mm"] == pytest.approx(plain["E_R+E_P+E_T"]["pa_mpjpe_mm"], rel=1e-9)
    assert abs(none["E_R+E_P+E_T"]["mpjpe_mm"] - plain["E_R+E_P+E_T"]["mpjpe_mm"]) > 0.1
    assert none["init"]["mpjpe_mm"] == plain["init"]["mpjpe_mm"]
    with pytest.raises(BundleBodyError, match="lifter's initialisation") as error:
        run_rows(anny32, clip, rest_initialisation, None, rows, weights)
    assert error.value.where == "init_trust_m"


def test_bad_benchmark_input(sequence, tmp_path):
    runner = CliRunner()
    assert "--observation" in runner.invoke(app, ["benchmark", "mocap", str(sequence), "--observation", "x"]).output
    assert "--rows" in runner.invoke(app, ["benchmark", "mocap", str(sequence), "--rows", "init,E_Z"]).output
    assert "nope.npz" in runner.invoke(app, ["benchmark", "mocap", str(tmp_path / "nope.npz")]).output


def test_aist_views_project_into_the_real_images(anny32, shared_data):
    from bundlebody.experiments.real_cameras import aist_view_clips, project, read_aist_setting

    setting = shared_data / "mocap" / "raw" / "aistpp" / "setting1.json"
    cameras = read_aist_setting(setting)
    assert len(cameras) == 9
    clips = aist_view_clips(anny32, shared_data / "mocap" / "npz" / "aistpp" / "aist_sample.npz", setting, fps=5)
    for camera, clip in clips[:3]:
        obs = clip.observations
        assert (obs[..., 2] > 0).mean() > 0.95
        assert np.all(obs[:, 0, 1] < obs[:, 15, 1])  # the nose is above the ankle in every image
        # the retargeted body seen by the same real camera lands on the real keypoints (retargeting residual)
        assert np.abs(project(camera, clip.retargeted_coco) - obs[..., :2]).mean() < 15


def test_bad_camera_file(tmp_path):
    from bundlebody.errors import BundleBodyError
    from bundlebody.experiments.real_cameras import read_aist_setting

    bad = tmp_path / "setting.json"
    bad.write_text('[{"name": "c01"}]')
    with pytest.raises(BundleBodyError, match="setting.json"):
        read_aist_setting(bad)


def test_scored_through_the_sources_convention(anny32, shared_data):
    """The retargeted truth of a held-out CMU walk, scored as fits are, sits within 10 mm of the raw joints with the
    source's learned convention (its own bone heads: ~40 mm); a source without one keeps the bone heads."""
    from bundlebody.body.model import LIMB12_STD17
    from bundlebody.experiments.mocap_benchmark import evaluation_rig

    clip = make_benchmark_clip(anny32, shared_data / "mocap" / "npz/cmu_convseq2seq/test_walking_10.npz", "gt", fps=10, seed=0)
    assert clip.source == "cmu_convseq2seq"
    limbs = list(LIMB12_STD17)
    centred = lambda X: X - X[:, [1, 5]].mean(1, keepdims=True)  # noqa: E731
    floor = 1000 * np.linalg.norm(centred(clip.retargeted_std17) - centred(clip.raw_std17), axis=-1)[clip.valid][:, limbs].mean()
    assert floor < 10
    import torch

    shape = torch.zeros(anny32.shape_dim, dtype=torch.float64)
    own = anny32.keypoint_rig(shape, "std17", shape_derivatives=False).to(torch.float64)
    assert not torch.equal(evaluation_rig(anny32, shape, "cmu_convseq2seq").offsets, own.offsets)
    assert torch.equal(evaluation_rig(anny32, shape, "aistpp").offsets, own.offsets)
