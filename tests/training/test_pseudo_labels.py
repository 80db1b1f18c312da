"""Weak supervision (issue 13): the PA keypoint loss, reading an engine-built dataset as pseudo-labels, and a
short fine-tuning run on them that lowers the pseudo-label loss."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synthetic_people import sequence  # noqa: E402

from bundlebody.body.rotations import rotvec_to_rotmat  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.eval.metrics import pa_mpjpe  # noqa: E402
from bundlebody.init.lifter import LifterNet, default_lifter_path  # noqa: E402
from bundlebody.training.pseudo_labels import pa_keypoint_loss, read_pseudo_labels  # noqa: E402
from bundlebody.io.keypoints import write_keypoints_npz  # noqa: E402

BIN = Path(sys.executable).parent


def _random_rotation(g: torch.Generator, n: int) -> torch.Tensor:
    return rotvec_to_rotmat(2.0 * torch.randn(n, 3, generator=g, dtype=torch.float64))


def test_pa_loss_is_pa_mpjpe_and_invariant():
    g = torch.Generator().manual_seed(0)
    target = 0.4 * torch.randn(6, 17, 3, generator=g, dtype=torch.float64)
    pred = target + 0.05 * torch.randn(6, 17, 3, generator=g, dtype=torch.float64)
    loss = pa_keypoint_loss(pred, target)
    np.testing.assert_allclose(loss.numpy(), pa_mpjpe(pred.numpy(), target.numpy()), rtol=1e-9, atol=1e-12)
    assert float(loss.min()) > 0.01  # the noise is not aligned away
    # A similarity transform of the prediction changes nothing; a reflection does.
    R = _random_rotation(g, 6)
    moved = 2.7 * torch.einsum("nab,njb->nja", R, pred) + torch.tensor([0.3, -1.0, 5.0], dtype=torch.float64)
    np.testing.assert_allclose(pa_keypoint_loss(moved, target).numpy(), loss.numpy(), rtol=1e-9)
    mirrored = pred * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    assert bool((pa_keypoint_loss(mirrored, target) > 2 * loss).all())
    # Exact agreement on a perfect prediction up to similarity.
    assert float(pa_keypoint_loss(0.5 * target + 1.0, target).max()) < 1e-6


def test_pa_loss_gradient_is_finite_and_descends():
    g = torch.Generator().manual_seed(1)
    target = 0.4 * torch.randn(4, 17, 3, generator=g)
    pred = torch.randn(4, 17, 3, generator=g)
    pred[0] = 0.0  # every joint at one point
    pred[1, :, 1:] = 0.0  # collinear
    pred.requires_grad_(True)
    loss = pa_keypoint_loss(pred, target)
    loss.sum().backward()
    assert torch.isfinite(loss).all() and torch.isfinite(pred.grad).all()
    # Plain gradient descent on the prediction lowers the aligned error.
    x = torch.randn(3, 17, 3, generator=g, requires_grad=True)
    start = float(pa_keypoint_loss(x, target[:3]).mean().detach())
    opt = torch.optim.Adam([x], lr=0.05)
    for _ in range(100):
        opt.zero_grad()
        pa_keypoint_loss(x, target[:3]).mean().backward()
        opt.step()
    assert float(pa_keypoint_loss(x, target[:3]).mean().detach()) < 0.3 * start


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The engine on three synthetic one-person keypoint files: two walks (selected) and a 12-frame one
    (rejected as short, stored with --keep-rejected)."""
    folder = tmp_path_factory.mktemp("pool")
    write_keypoints_npz(folder / "walk0.npz", sequence(30, [dict(frames=range(30), x0=150, dx=3)]))
    write_keypoints_npz(folder / "walk1.npz", sequence(30, [dict(frames=range(30), x0=420, dx=-3, scale=120.0)]))
    write_keypoints_npz(folder / "short.npz", sequence(12, [dict(frames=range(12), x0=300, dx=1)]))
    out = tmp_path_factory.mktemp("built") / "D"
    settings = folder.parent / "fast.toml"
    settings.write_text("[solver]\nmax_iterations = 15\n")  # a short fit: the reading is under test, not the fit
    command = [str(BIN / "bundlebody"), "dataset", "build", str(folder), "--out", str(out), "--quiet", "--workers", "1",
               "--enorm-threshold", "5", "--keep-rejected", "--config", str(settings)]  # fmt: skip
    # RAY_AUTH_MODE before Python starts: the engine's own setdefault comes after Ray has read it (seen here).
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RAY_AUTH_MODE": os.environ.get("RAY_AUTH_MODE", "token")}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def test_reads_selected_inlier_frames(dataset, tmp_path):
    clips = pq.read_table(dataset / "clips.parquet").to_pylist()
    frames = pq.read_table(dataset / "frames").to_pylist()
    selected = {(r["video_id"], r["track_id"]) for r in clips if r["selected"]}
    assert len(selected) == 2 and any(r["reason"] == "short" for r in clips)
    want = [r for r in frames if (r["video_id"], r["track_id"]) in selected and r["inlier"]]
    labels = read_pseudo_labels(dataset)
    assert len(labels) == len(want) > 30
    assert labels.keypoints_2d.shape == (len(want), 17, 3) and labels.keypoints_3d.shape == (len(want), 17, 3)
    assert {t[1:] for t in labels.tracks} == selected
    # The rows are the stored ones: detections as input, the fit's 3D as target.
    key = lambda k2, k3: np.asarray(k2, np.float32).tobytes() + np.asarray(k3, np.float32).tobytes()  # noqa: E731
    stored = {key(r["keypoints_2d"], r["keypoints_3d"]) for r in want}
    assert all(key(a.reshape(-1), b.reshape(-1)) in stored for a, b in zip(labels.keypoints_2d, labels.keypoints_3d))
    c = labels.counts[0]
    assert (c["tracks"], c["selected_tracks"], c["frames_used"]) == (3, 2, len(want))
    assert str(dataset) in labels.describe() and f"used {len(want)}" in labels.describe()
    # Without selection: every observed stored frame of all three tracks.
    every = read_pseudo_labels(dataset, selection=False)
    assert len(every) == sum(r["observed"] for r in frames) > len(labels)
    assert len({t[1:] for t in every.tracks}) == 3
    # A fraction is a seeded subset.
    half = read_pseudo_labels(dataset, fraction=0.5, seed=3)
    assert len(half) == round(0.5 * len(want))
    assert np.array_equal(half.keypoints_3d, read_pseudo_labels(dataset, fraction=0.5, seed=3).keypoints_3d)
    with pytest.raises(BundleBodyError, match="pseudo-fraction"):
        read_pseudo_labels(dataset, fraction=0.0)
    # --no-selection on a dataset that stored only its selected tracks is refused.
    only = tmp_path / "only_selected"
    shutil.copytree(dataset, only)
    summary = json.loads((only / "dataset.json").read_text())
    summary["selection"]["keep_rejected"] = False
    (only / "dataset.json").write_text(json.dumps(summary))
    with pytest.raises(BundleBodyError, match="keep-rejected"):
        read_pseudo_labels(only, selection=False)


def _synthetic_training_data(body, labels):
    """A 64-frame synthetic mocap set on two shape anchors, with ``labels`` prepared beside it."""
    from bundlebody.training import lifter as train

    shapes = torch.tensor([[0.5, 0.2, 0.0, 0.0, 0.0, -0.5], [-0.5, 0.6, 0.3, -0.2, 0.4, 0.3]], dtype=torch.float64)
    g = torch.Generator().manual_seed(2)
    R = rotvec_to_rotmat(0.3 * torch.randn(64, 16, 3, generator=g, dtype=torch.float64)).to(torch.float32)
    data = train.TrainData(R, torch.arange(64) % 2, train.build_anchors(body, shapes), 2, {"synthetic": 64})
    return train.prepare_pseudo_data(body, labels, data)


def test_finetuning_lowers_the_pseudo_label_loss(anny64, dataset):
    from dataclasses import replace

    from bundlebody.training import lifter as train

    labels = read_pseudo_labels(dataset)
    cfg = replace(train.TrainConfig(), steps=40, batch=32, lr=2e-3, warmup=2, lr_final=2e-4)
    pseudo, data = _synthetic_training_data(anny64, labels)
    assert data.anchors.shapes.shape[0] == 2 + len(labels.tracks)
    pcfg = train.PseudoConfig(batch=32, mirror=0.0)
    everything = torch.arange(len(pseudo.features))

    def pseudo_pa(net) -> float:
        with torch.no_grad():
            return float(train.pseudo_losses(net, pseudo, everything, data.anchors, pcfg, torch.Generator().manual_seed(0))["pa"])

    def run(weights: train.PseudoConfig):
        torch.manual_seed(0)
        net = LifterNet(64, 1)
        before = pseudo_pa(net)
        net, info = train.finetune_network(data, pseudo, net, cfg, weights)
        return before, pseudo_pa(net), info

    before, after, info = run(pcfg)
    _, control, _ = run(replace(pcfg, w_pa=0.0, w_2d=0.0))  # the same steps without the pseudo-label terms
    assert np.isfinite(after) and after < 0.7 * before and after < 0.8 * control, (before, after, control)
    assert info["history"][-1]["step"] == cfg.steps and info["pseudo_samples"] == cfg.steps * pcfg.batch
    net = train.load_net(default_lifter_path())  # a shipped lifter loads as a trainable copy
    assert net.training and all(p.requires_grad for p in net.parameters())
    with pytest.raises(BundleBodyError, match="pseudo-loss"):
        train.finetune_network(data, pseudo, net, cfg, replace(pcfg, loss="abs"))


def test_the_teacher_term_holds_the_rotations_where_the_starting_lifter_put_them(anny64, dataset):
    """``PseudoConfig.w_teacher``: zero for the teacher itself, positive for another network, its gradient only into
    the student; fine-tuning with it ends nearer the starting rotations than without it."""
    import copy
    from dataclasses import replace

    from bundlebody.training import lifter as train

    labels = read_pseudo_labels(dataset)
    pseudo, data = _synthetic_training_data(anny64, labels)
    everything = torch.arange(len(pseudo.features))
    pcfg = train.PseudoConfig(batch=32, mirror=0.0, w_teacher=1.0)
    torch.manual_seed(0)
    start = LifterNet(64, 1).eval()
    teacher = copy.deepcopy(start).requires_grad_(False)
    same = train.pseudo_losses(start, pseudo, everything, data.anchors, pcfg, torch.Generator().manual_seed(0), teacher)
    assert float(same["teacher"].detach()) == 0.0
    torch.manual_seed(1)
    other = LifterNet(64, 1).eval()
    terms = train.pseudo_losses(other, pseudo, everything, data.anchors, pcfg, torch.Generator().manual_seed(0), teacher)
    assert float(terms["teacher"].detach()) > 0.0
    terms["teacher"].backward()
    assert all(p.grad is None for p in teacher.parameters()) and any(p.grad is not None for p in other.parameters())

    cfg = replace(train.TrainConfig(), steps=30, batch=32, lr=2e-3, warmup=2, lr_final=2e-4)

    def drift(weight: float) -> float:
        net = train.finetune_network(data, pseudo, copy.deepcopy(start).train(), cfg, replace(pcfg, w_teacher=weight))[0]
        with torch.no_grad():
            return float(train.pseudo_losses(net, pseudo, everything, data.anchors, pcfg, torch.Generator().manual_seed(0), teacher)["teacher"])

    assert drift(1.0) < drift(0.0)


def test_the_prior_term_is_the_pose_priors_nll_above_its_floor_and_fine_tuning_lowers_it(anny64, dataset):
    """``PseudoConfig.w_prior``: with a one-component prior of identity covariance about mu the term is
    ``mean |rotvec(non-root rotations) - mu|^2 / 2`` exactly; fine-tuning with it ends at a lower term than without;
    asking for it without a prior (or one of the wrong size) is refused naming it."""
    import copy
    from dataclasses import replace

    from bundlebody.body.rotations import rotmat_to_rotvec
    from bundlebody.energy.gmm import GaussianMixture
    from bundlebody.training import lifter as train

    labels = read_pseudo_labels(dataset)
    pseudo, data = _synthetic_training_data(anny64, labels)
    everything = torch.arange(len(pseudo.features))
    torch.manual_seed(0)
    start = LifterNet(64, 1).eval()
    D = 3 * (start.bones - 1)
    mu = 0.3 * torch.randn(1, D, dtype=torch.float64)
    prior = GaussianMixture(torch.zeros(1, dtype=torch.float64), mu, torch.eye(D, dtype=torch.float64)[None])
    pcfg = train.PseudoConfig(batch=32, mirror=0.0, w_prior=1.0)
    terms = train.pseudo_losses(start, pseudo, everything, data.anchors, pcfg, torch.Generator().manual_seed(0), prior=prior)
    with torch.no_grad():
        x = rotmat_to_rotvec(start(pseudo.features).rotations[:, 1:].to(torch.float64)).flatten(1)
    w = pseudo.usable.to(torch.float64)
    expected = float((0.5 * (x - mu).pow(2).sum(1) * w).sum() / w.sum())
    assert float(terms["prior"].detach()) == pytest.approx(expected, rel=1e-5)
    baseline = train.pseudo_losses(start, pseudo, everything, data.anchors, replace(pcfg, w_prior=0.0), torch.Generator().manual_seed(0))
    assert float(terms["total"].detach()) == pytest.approx(float(baseline["total"].detach()) + expected, rel=1e-5)

    cfg = replace(train.TrainConfig(), steps=30, batch=32, lr=2e-3, warmup=2, lr_final=2e-4)

    def prior_term(weight: float) -> float:
        net = train.finetune_network(data, pseudo, copy.deepcopy(start).train(), cfg, replace(pcfg, w_prior=weight), prior=prior)[0]
        with torch.no_grad():
            return float(train.pseudo_losses(net, pseudo, everything, data.anchors, pcfg, torch.Generator().manual_seed(0), prior=prior)["prior"])

    assert prior_term(1.0) < prior_term(0.0)
    with pytest.raises(BundleBodyError, match="fine-tuning loss is inf at step 1"):  # a weight too large to train with
        train.finetune_network(data, pseudo, copy.deepcopy(start).train(), cfg, replace(pcfg, w_prior=1e308), prior=prior)
    small = GaussianMixture(torch.zeros(1, dtype=torch.float64), mu[:, :3], torch.eye(3, dtype=torch.float64)[None])
    for wrong in (None, small):
        with pytest.raises(BundleBodyError, match="w_prior"):
            train.finetune_network(data, pseudo, copy.deepcopy(start).train(), cfg, pcfg, prior=wrong)


@pytest.mark.parametrize("victim", ["frames", "clips.parquet"])
def test_a_table_that_is_not_parquet_is_a_one_line_error(dataset, tmp_path, victim):
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken, ignore=shutil.ignore_patterns("results"))
    for table in ([broken / "clips.parquet"] if victim == "clips.parquet" else sorted((broken / "frames").glob("part-*.parquet"))):
        table.write_text("not parquet")
    with pytest.raises(BundleBodyError, match="not a readable dataset table") as info:
        read_pseudo_labels(broken)
    assert "\n" not in str(info.value) and str(broken) in str(info.value)
