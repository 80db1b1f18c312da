"""Fit the joint-angle prior E_J on free motion capture (the shared corpus), retargeted onto Anny.

Pipeline: every chosen corpus sequence is retargeted onto Anny (``bundlebody.motion.retarget``; results
cached as npz under ``cache_root() / "retargeted"``, keyed by file name and ``RETARGET_VERSION``), the
rotation vectors of the non-root optimised bones of every valid, well-fitted frame are collected
(``pose[:, 1:].reshape(F, -1)``), and an 8-component full-covariance Gaussian mixture is fitted with a
fixed seed. A fixed split holds sequences out for evaluation (``is_held_out``) and is written into the
provenance. Two priors are built: ``pose_prior_cmu`` (CMU sources + AIST++; CMU terms + CC BY 4.0) and
``pose_prior_cmu_hdm05`` (adds HDM05: CC BY-SA 3.0, so that file is share-alike).

The std17 joints carry no information on the ``head`` bone's rotation (no std17 joint lies beyond the
skull base), so retargeting leaves it at zero; the fitted mixture would then pin the head rigidly to the
neck. ``free_bones`` replaces those dimensions in every component by an independent, zero-mean
Gaussian of standard deviation ``FREE_BONE_SIGMA`` (a broad, honest "unknown" instead of a false
certainty); the provenance says so.

Rebuild the shipped files with ``python scripts/fit_prior.py`` (see its ``--help``).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from bundlebody.body.anny import ANNY_OPTIMISED_BONES
from bundlebody.body.model import STD17_NAMES
from bundlebody.energy.gmm import GaussianMixture, expectation_maximisation, fit_gaussian_mixture
from bundlebody.errors import BundleBodyError
from bundlebody.motion.retarget import CORE15_STD17, Retargeted
from bundlebody.prior.files import save_gaussian_mixture
from bundlebody.prior.health import MIN_FRAMES, MIN_WEIGHT, PriorHealth, prior_health, single_gaussian
from bundlebody.training.corpus import (
    CMU_SOURCES,
    HDM05_SOURCES,
    HELD_OUT_SUBJECTS,
    HELD_OUT_TRIALS,
    LICENCES,
    MAX_FRAME_RESIDUAL_MM,
    RETARGET_VERSION,
    SOURCE_SETTINGS,
    SequenceEntry,
    is_held_out,
    read_index,
    retarget_entry,
    select_sequences,
)

log = logging.getLogger(__name__)

SEED = 0
COMPONENTS = 8
COVARIANCE_REGULARISATION = 1e-3  # rad^2 added to every covariance diagonal (sigma floor ~0.03 rad)
FREE_BONES: tuple[str, ...] = ("head",)
FREE_BONE_SIGMA = 0.35  # rad

def pose_vectors(result: Retargeted, max_residual_mm: float = MAX_FRAME_RESIDUAL_MM) -> np.ndarray:
    """``(N, 3 (B - 1))`` non-root rotation vectors of the valid, well-fitted frames."""
    r = result.residual_mm[:, list(CORE15_STD17)]
    good = result.valid & (np.nanmean(r, axis=1) < max_residual_mm)
    return result.pose[good, 1:].reshape(int(good.sum()), -1)


def free_bones(
    mix: GaussianMixture, bones: Sequence[str] = FREE_BONES, sigma: float = FREE_BONE_SIGMA
) -> GaussianMixture:
    """Replace the dimensions of ``bones`` in every component by an independent N(0, sigma^2 I)."""
    dims = [3 * mix.bones.index(b) + j for b in bones if b in mix.bones for j in range(3)]
    if not dims:
        return mix
    L = mix.precision_cholesky
    cov = torch.linalg.inv(L @ L.transpose(-1, -2))
    cov[:, dims, :] = 0.0
    cov[:, :, dims] = 0.0
    for d in dims:
        cov[:, d, d] = sigma**2
    means = mix.means.clone()
    means[:, dims] = 0.0
    Lp = torch.linalg.cholesky(torch.linalg.inv(cov))
    return GaussianMixture(mix.log_weights, means, Lp, bones=mix.bones, provenance=mix.provenance)


def fit_supported_mixture(
    x: torch.Tensor,
    components: int = COMPONENTS,
    seed: int = SEED,
    regularisation: float = COVARIANCE_REGULARISATION,
    min_weight: float = MIN_WEIGHT,
    min_frames: float = MIN_FRAMES,
    iterations: int = 200,
    max_splits: int = 20,
    bones: tuple[str, ...] = (),
) -> GaussianMixture:
    """EM (``fit_gaussian_mixture``), then, while a component carries too little support (weight under
    ``min_weight`` or under ``min_frames`` frames), that component is replaced by a split of the
    best-supported one (both halves at its mean +- one standard deviation along its widest axis, half its
    weight each, its covariance) and EM continues from there (the split move of split-and-merge EM,
    Ueda et al. 2000). k-means++ seeding favours far-out frames, and EM keeps a narrow component on a
    handful of them (issue 18: the rt2 corpus gave components on 3 and 16 frames); the splits put those
    components where the data are. At most ``max_splits`` splits; the result may still lack support
    (the caller's health check says so).
    """
    x = x.double()
    N, D = x.shape
    floor = max(min_weight, min_frames / N)
    mix = fit_gaussian_mixture(x, components=components, iterations=iterations, seed=seed, regularisation=regularisation)
    for _ in range(max_splits):
        w = mix.log_weights.exp()
        weak = torch.nonzero(w < floor).flatten()
        if weak.numel() == 0:
            break
        L = mix.precision_cholesky
        covs = torch.linalg.inv(L @ L.transpose(-1, -2))
        means, log_w = mix.means.clone(), mix.log_weights.clone()
        dead = int(weak[torch.argmin(w[weak])])
        strong = int(torch.argmax(torch.where(w >= floor, w, torch.zeros_like(w))))
        values, vectors = torch.linalg.eigh(covs[strong])
        step = values[-1].clamp_min(0).sqrt() * vectors[:, -1]
        means[dead], means[strong] = means[strong] + step, means[strong] - step
        covs[dead] = covs[strong]
        log_w[dead] = log_w[strong] = (0.5 * w[strong]).log()
        mix = expectation_maximisation(x, log_w, means, covs, iterations, regularisation)
    return GaussianMixture(mix.log_weights, mix.means, mix.precision_cholesky, bones=bones)


def knee_flexion_sign(body) -> float:
    """+1 if a positive rotation about model +X of ``lowerleg01.L`` bends Anny's knee the natural way
    (the ankle swings behind the knee, i.e. away from the camera: +z), else -1 (found from the rig)."""
    from bundlebody.body.rig import rig_keypoints

    rig = body.keypoint_rig(torch.zeros(body.shape_dim, dtype=torch.float64), "std17", shape_derivatives=False)
    B = len(body.optimised_bones)
    pose = torch.zeros(1, B, 3, dtype=torch.float64)
    pose[0, body.optimised_bones.index("lowerleg01.L"), 0] = 0.5
    kp = rig_keypoints(rig, pose)[0]
    knee, ankle = STD17_NAMES.index("l_knee"), STD17_NAMES.index("l_ankle")
    return 1.0 if float(kp[ankle, 2] - kp[knee, 2]) > 0 else -1.0


def backwards_knees(x: torch.Tensor, body, hyperextension: float = 0.5) -> torch.Tensor:
    """Prior vectors ``(N, 3 (B - 1))`` with both knees bent backwards: the flexion component (about
    model X) negated, at least ``hyperextension`` rad past straight."""
    sign = knee_flexion_sign(body)
    out = x.clone()
    for bone in ("lowerleg01.L", "lowerleg01.R"):
        d = 3 * (body.optimised_bones.index(bone) - 1)
        flex = sign * out[:, d]
        out[:, d] = sign * -(flex.abs() + hyperextension)
    return out


def random_poses(n: int, dim: int, angle: float = 1.0, seed: int = 1) -> torch.Tensor:
    """``(n, dim)``: every bone's rotation vector uniformly random in direction, ``angle`` rad long."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, dim // 3, 3, generator=g, dtype=torch.float64)
    return (angle * v / v.norm(dim=-1, keepdim=True)).reshape(n, dim)


def prior_check(mix: GaussianMixture, held_out: torch.Tensor, body) -> dict[str, float]:
    """Mean NLL of held-out real frames, random 1-rad poses and backwards-knee versions of the real frames."""
    return {
        "held_out": float(mix.negative_log_likelihood(held_out).mean()),
        "random_1rad": float(mix.negative_log_likelihood(random_poses(len(held_out), mix.dim)).mean()),
        "backwards_knees": float(mix.negative_log_likelihood(backwards_knees(held_out, body)).mean()),
    }


def _summarise(results: Sequence[tuple[SequenceEntry, Retargeted]]) -> dict[str, dict[str, float]]:
    """Per source: sequences, valid frames, median residual (core 15 joints and all 17), mm."""
    out: dict[str, dict[str, float]] = {}
    by: dict[str, list[Retargeted]] = {}
    for e, r in results:
        by.setdefault(e.source, []).append(r)
    for source, rs in by.items():
        core = np.concatenate([r.residual_mm[r.valid][:, list(CORE15_STD17)].ravel() for r in rs])
        every = np.concatenate([r.residual_mm[r.valid].ravel() for r in rs])
        out[source] = {
            "sequences": len(rs),
            "frames": int(sum(int(r.valid.sum()) for r in rs)),
            "fps": rs[0].fps,
            "median_core15_mm": float(np.nanmedian(core)) if core.size else math.nan,
            "median_all17_mm": float(np.nanmedian(every)) if every.size else math.nan,
        }
    return out


def provenance_text(
    title: str,
    licence: str,
    train: Sequence[tuple[SequenceEntry, Retargeted]],
    held: Sequence[tuple[SequenceEntry, Retargeted]],
    frames_used: int,
    check: dict[str, float],
    health: PriorHealth | None = None,
) -> str:
    lines = [
        title,
        "",
        f"Licence of this file: {licence}",
        "",
        "What: an 8-component full-covariance Gaussian mixture over the rotation vectors (axis-angle, rad,",
        "Anny's world-aligned local axes) of Anny's 15 non-root optimised bones, in order:",
        "  " + ", ".join(ANNY_OPTIMISED_BONES[1:]),
        "How: bundlebody.training.prior (retarget std17 mocap joints onto Anny by Levenberg-Marquardt IK with one",
        f"shape and constant joint-definition offsets per sequence; retarget version {RETARGET_VERSION}),",
        f"EM with seed {SEED}, {COMPONENTS} components, covariance regularisation {COVARIANCE_REGULARISATION} rad^2;",
        f"frames kept: valid (no glitch, finite) with mean core-15 residual < {MAX_FRAME_RESIDUAL_MM} mm.",
        f"The {', '.join(FREE_BONES)} bone is unobserved by std17 joints: its 3 dimensions are an independent",
        f"N(0, {FREE_BONE_SIGMA}^2) in every component (not fitted).",
        f"Training frames used: {frames_used}.",
        "",
        "Sampling per source (fps, max frames per sequence, every k-th sequence):",
    ]
    sources = sorted({e.source for e, _ in list(train) + list(held)})
    for s in sources:
        fps, mx, k = SOURCE_SETTINGS.get(s, (30.0, 600, 1))
        lines.append(f"  {s}: {fps:g} fps, <= {mx} frames, every {k}. sequence; licence {LICENCES.get(s, '?')}")
    lines.append("")
    lines.append("Split (fixed): held out = all cmu_convseq2seq test_* files; subjects "
                 + "; ".join(f"{s}: {', '.join(v)}" for s, v in HELD_OUT_SUBJECTS.items())
                 + "; trials " + "; ".join(f"{s}: {', '.join(v)}" for s, v in HELD_OUT_TRIALS.items())
                 + ". AIST++ (one sequence) is training only.")
    for label, rows in (("Training", train), ("Held out", held)):
        lines.append("")
        lines.append(f"{label} sequences ({len(rows)}; retargeted frames valid/total; median residual mm core15/all17):")
        summary = _summarise(rows)
        for s in sorted(summary):
            v = summary[s]
            lines.append(
                f"  {s}: {v['sequences']} seqs, {v['frames']} valid frames at {v['fps']:g} fps, "
                f"median residual {v['median_core15_mm']:.1f} / {v['median_all17_mm']:.1f} mm"
            )
        for e, r in rows:
            lines.append(f"    {e.file} {int(r.valid.sum())}/{r.num_frames}")
    lines.append("")
    lines.append("Check (mean NLL, lower = more plausible): " + ", ".join(f"{k} {v:.1f}" for k, v in check.items()))
    if health is not None:
        lines.append(
            "Health (bundlebody.prior.health: weight >= 2% and >= 50 frames per component, means within one turn, "
            "covariance eigenvalues <= pi^2, held-out NLL not worse than one Gaussian fitted to the same frames):"
        )
        lines.append("  " + health.summary())
    return "\n".join(lines) + "\n"


def build_priors(
    mocap_dir: Path,
    out_dir: Path,
    body=None,
    use_cache: bool = True,
    progress: bool = True,
    allow_unhealthy: bool = False,
) -> dict:
    """Retarget, fit and write ``pose_prior_cmu.npz`` and ``pose_prior_cmu_hdm05.npz`` (+ ``.txt``).

    Each prior is checked by :func:`bundlebody.prior.health.prior_health` (support, range, spread, and the
    held-out split against one Gaussian fitted to the same training frames); the result is written into
    its provenance, and an unhealthy prior is not written (a BundleBodyError) unless ``allow_unhealthy``.
    Returns a summary: per-source residuals, frame counts, the NLL checks and the health of both priors.
    """
    from bundlebody.body.anny import AnnyBody

    torch.set_num_threads(1)
    mocap_dir, out_dir = Path(mocap_dir), Path(out_dir)
    body = AnnyBody(dtype=torch.float64) if body is None else body
    entries = read_index(mocap_dir)
    chosen = select_sequences(entries, CMU_SOURCES + HDM05_SOURCES)
    results: list[tuple[SequenceEntry, Retargeted]] = []
    start = time.time()
    for i, e in enumerate(chosen):
        results.append((e, retarget_entry(body, mocap_dir, e, use_cache=use_cache)))
        if progress and (i % 20 == 0 or i == len(chosen) - 1):
            print(f"[{time.time() - start:6.0f} s] retargeted {i + 1}/{len(chosen)} ({e.file})", flush=True)
    summary: dict = {"residuals": _summarise(results), "priors": {}}
    bones = tuple(ANNY_OPTIMISED_BONES[1:])
    specs = (
        ("pose_prior_cmu", CMU_SOURCES,
         "bundlebody pose prior E_J: CMU mocap (+ AIST++) only",
         "CMU Graphics Lab Motion Capture Database terms (free for research and commercial use; do not resell "
         "the data) + CC BY 4.0 (AIST++ annotations, Google LLC). No HDM05, SMPL, AMASS or NC data."),
        ("pose_prior_cmu_hdm05", CMU_SOURCES + HDM05_SOURCES,
         "bundlebody pose prior E_J: CMU mocap (+ AIST++) + HDM05",
         "CC BY-SA 3.0 (share-alike: derived from HDM05, Mueller, Roeder, Clausen, Eberhardt, Krueger, Weber: "
         "Documentation Mocap Database HDM05, 2007) + CMU mocap terms + CC BY 4.0 (AIST++). Keep separate from "
         "the CMU-only prior."),
    )
    for stem, sources, title, licence in specs:
        train = [(e, r) for e, r in results if e.source in sources and not is_held_out(e)]
        held = [(e, r) for e, r in results if e.source in sources and is_held_out(e)]
        x = torch.from_numpy(np.concatenate([pose_vectors(r) for _, r in train]))
        mix = fit_supported_mixture(x, COMPONENTS, SEED, COVARIANCE_REGULARISATION, bones=bones)
        mix = free_bones(mix)
        xh = torch.from_numpy(np.concatenate([pose_vectors(r) for _, r in held]))
        check = prior_check(mix, xh, body)
        one = free_bones(single_gaussian(x, COVARIANCE_REGULARISATION, bones))  # the same head treatment
        health = prior_health(mix, len(x), xh, one)
        if progress:
            print(f"{stem}: {health.summary()}", flush=True)
        if not health.healthy and not allow_unhealthy:
            raise BundleBodyError(f"the fitted prior is not healthy, not written: {health.summary()}", where=stem)
        text = provenance_text(title, licence, train, held, len(x), check, health)
        mix = GaussianMixture(mix.log_weights, mix.means, mix.precision_cholesky, bones=bones, provenance=text)
        out_dir.mkdir(parents=True, exist_ok=True)
        save_gaussian_mixture(mix, out_dir / f"{stem}.npz")
        (out_dir / f"{stem}.txt").write_text(text)
        summary["priors"][stem] = {"train_frames": len(x), "held_out_frames": len(xh), "nll": check,
                                   "health": health.summary(), "healthy": health.healthy}  # fmt: skip
        if progress:
            print(f"{stem}: {len(x)} training frames, {len(xh)} held-out; mean NLL {check}", flush=True)
    return summary


def plot_samples(mix: GaussianMixture, body, path: Path, n: int = 8, seed: int = 0) -> Path:
    """Render ``n`` samples of the mixture as std17 skeletons (front and side views) to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bundlebody.body.rig import rig_keypoints

    g = torch.Generator().manual_seed(seed)
    x = mix.sample(n, generator=g)
    B = len(body.optimised_bones)
    pose = torch.zeros(n, B, 3, dtype=torch.float64)
    pose[:, 1:] = x.reshape(n, B - 1, 3)
    rig = body.keypoint_rig(torch.zeros(body.shape_dim, dtype=torch.float64), "std17", shape_derivatives=False)
    kp = rig_keypoints(rig, pose).numpy()  # camera frame: x right, y down, z forward
    edges = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10),
             (9, 11), (11, 12), (12, 13), (9, 14), (14, 15), (15, 16)]  # fmt: skip
    left = {1, 2, 3, 4, 11, 12, 13}
    fig, axes = plt.subplots(2, n, figsize=(2.0 * n, 5.0))
    for i in range(n):
        for row, (a, label) in enumerate(((0, "front"), (2, "side"))):
            ax = axes[row, i]
            for p, q in edges:
                colour = "tab:red" if q in left else ("tab:blue" if q not in (9, 10) else "k")
                if p == 0 and q == 9:
                    colour = "k"
                ax.plot(kp[i, [p, q], a], -kp[i, [p, q], 1], color=colour, lw=2)
            ax.set_aspect("equal")
            ax.set_xlim(-0.9, 0.9)
            ax.set_ylim(-1.1, 0.8)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_ylabel(label)
    fig.suptitle(f"8 samples of the pose prior ({mix.dim} dims; red = left side; side view: facing left)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
