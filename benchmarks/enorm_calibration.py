"""E_norm calibration (issue 12 item 6): does the selection score pick the clips and frames bundle adjustment
got right? Held-out mocap seen through virtual cameras with the ``detector`` observation model, plus the
corruptions an in-the-wild tracker makes, each clip fitted exactly as ``bundlebody dataset build`` fits a
keypoint input (lifter initialisation, ``h36m`` weights, weak perspective, ``fit_keypoints``):

- ``clean``: the observations as they are;
- ``wrong person``: a contiguous 25% of the frames show another person (another sequence's observations,
  elsewhere in the image), as when a detector latches onto a bystander;
- ``occlusion``: a contiguous 40% of the frames have no detection (a long occlusion);
- ``swap``: from the middle on, the observations are another person's (an identity switch).

Truth: the clip's own raw mocap joints (12 limb joints, PA-MPJPE per frame, mm) -- on every frame, so a
fit that follows the bystander is charged for it. Two disjoint sets:

- **calibration** (the threshold is chosen here): the 21 held-out sequences of docs/benchmark_sequences.txt;
- **validation** (never looked at while choosing): HDM05 actor ``bd`` (HDM05 is in neither the lifter's nor
  the default prior's training data; ``dg`` is the benchmark's), a different camera seed.

The threshold maximises Youden's J (true-positive rate of keeping good clips minus false-positive rate of
keeping bad ones) on the calibration set, where a clip is *bad* when its PA-MPJPE exceeds the 90th
percentile of the clean calibration clips'. Printed per set: Spearman's rank correlation of E_norm and
PA-MPJPE, the mean PA-MPJPE of selected vs rejected clips, and of inlier vs outlier frames.

``--config TOML`` fits every clip with those settings (``dataset build --config``'s), so the threshold can be chosen
for another energy (e.g. ``[energy] init_trust_m = 0.03``, E_I weighted by the lifter's doubt).

    OMP_NUM_THREADS=1 python benchmarks/enorm_calibration.py [--frames 100] [--validation 12] [--config TOML] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.body.model import LIMB12_STD17  # noqa: E402
from bundlebody.body.rig import rig_keypoints  # noqa: E402
from bundlebody.config import fit_settings  # noqa: E402
from bundlebody.eval import metrics  # noqa: E402
from bundlebody.experiments.mocap_benchmark import STD17_HIPS, make_benchmark_clip  # noqa: E402
from bundlebody.fit_video import inlier_frames  # noqa: E402
from bundlebody.fitting import fit_keypoints, initialise_with_trust  # noqa: E402
from bundlebody.init.lifter import LifterInitialiser  # noqa: E402
from bundlebody.prior.files import load_pose_prior  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MOCAP = ROOT.parent / "shared" / "data" / "mocap"
CORRUPTIONS = ("clean", "wrong person", "occlusion", "swap")


def corrupt(obs: np.ndarray, other: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """``obs``, ``other`` ``(T, 17, 3)`` px: the clip's observations with one in-the-wild corruption."""
    out = obs.copy()
    T = len(obs)
    bystander = other[np.arange(T) % len(other)].copy()
    bystander[..., 0] += rng.choice([-1, 1]) * rng.uniform(150, 350)  # another person, elsewhere in the frame
    if kind == "wrong person":
        n = max(1, int(0.25 * T))
        start = int(rng.integers(0, T - n + 1))
        out[start : start + n] = bystander[start : start + n]
    elif kind == "occlusion":
        n = max(1, int(0.4 * T))
        start = int(rng.integers(1, T - n)) if T - n > 1 else 0
        out[start : start + n] = 0.0
    elif kind == "swap":
        out[T // 2 :] = bystander[T // 2 :]
    return out


def frame_errors(body, params, clip) -> np.ndarray:
    """Per-frame PA-MPJPE (mm, 12 limb joints) of a fit against the clip's raw joints (NaN where invalid)."""
    rig = body.keypoint_rig(params.shape.to(torch.float64), "std17", shape_derivatives=False).to(torch.float64)
    std17 = rig_keypoints(rig, params.pose.to(torch.float64)).numpy()
    limbs = list(LIMB12_STD17)
    gt = clip.raw_std17 - clip.raw_std17[:, STD17_HIPS].mean(1, keepdims=True)
    pred = std17 - std17[:, STD17_HIPS].mean(1, keepdims=True)
    return 1000 * metrics.pa_mpjpe(pred[:, limbs], gt[:, limbs], np.repeat(clip.valid[:, None], len(limbs), 1))


def run_set(body, prior, paths: list[Path], frames: int, seed: int, label: str, config: Path | None = None) -> list[dict]:
    """Every clip of ``paths`` in each corruption, fitted as ``dataset build`` fits it (``config``: its ``--config``
    settings TOML on the ``h36m`` preset, e.g. ``[energy] init_trust_m``)."""
    clips = []
    for i, path in enumerate(paths):
        clips.append(make_benchmark_clip(body, path, "detector", fps=10.0, seed=seed + i, max_frames=frames))
    weights, solver_config = fit_settings("h36m", None, config)
    initialise = LifterInitialiser(None)
    rows = []
    rng = np.random.default_rng(seed)
    for i, clip in enumerate(clips):
        other = clips[(i + 1) % len(clips)].observations
        for kind in CORRUPTIONS:
            t0 = time.perf_counter()
            obs = corrupt(clip.observations, other, kind, rng)
            keypoints = torch.from_numpy(obs)
            start, trust = initialise_with_trust(initialise, body, keypoints, weights)
            fit = fit_keypoints(body, keypoints, clip.image_size, weights, "lm", solver_config, init=start, prior=prior, preset="h36m",
                                init_weights=trust)  # fmt: skip
            errors = frame_errors(body, fit.params, clip)
            inliers = inlier_frames(fit)
            motion = np.linalg.norm(np.diff(fit.keypoints_3d.numpy(), axis=0), axis=-1).sum(-1)  # (T-1,) m per frame pair
            rows.append({
                "set": label, "sequence": clip.name, "corruption": kind, "frames": int(len(obs)),
                "E_norm": float(fit.energy_norm), "pa_mpjpe_mm": float(np.nanmean(errors)),
                "energy_total": fit.energy_total, "energy_terms": {k: float(v.sum()) for k, v in fit.energy_terms.items()},
                "trajectory_length_m": float(motion.sum()), "motion_median_m": float(np.median(motion)) if len(motion) else 0.0,
                "inlier_frames": int(inliers.sum()), "frame_pa_mpjpe_mm": [None if not np.isfinite(e) else round(float(e), 2) for e in errors],
                "frame_inlier": inliers.astype(int).tolist(), "seconds": time.perf_counter() - t0,
            })  # fmt: skip
            print(f"{label:11s} {clip.name[:38]:38s} {kind:12s} E_norm {fit.energy_norm:8.3f}  PA-MPJPE {np.nanmean(errors):6.1f} mm  "
                  f"inliers {inliers.sum():3d}/{len(obs)}", flush=True)  # fmt: skip
    return rows


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    rank = lambda v: np.argsort(np.argsort(v)).astype(float)  # noqa: E731 (no ties in continuous values)
    return float(np.corrcoef(rank(x), rank(y))[0, 1])


SCORES = {
    "E_norm": lambda r: r["E_norm"],  # eq. 9: E / L
    "E per frame": lambda r: r["energy_total"] / r["frames"],
    "E / robust L": lambda r: r["energy_total"] / max(r["motion_median_m"] * max(r["frames"] - 1, 1), 1e-9),
    "outlier fraction": lambda r: 1.0 - r["inlier_frames"] / r["frames"],
}
"""Candidate selection scores (lower = keep). 'robust L' is the trajectory length as (T - 1) times the median
per-frame motion, so one jump (an identity switch) does not lengthen it."""


def choose_threshold(rows: list[dict], score=SCORES["E_norm"]) -> tuple[float, float, float]:
    """(threshold, Youden's J, the bad-clip error level) of ``score`` on the calibration rows."""
    clean = np.array([r["pa_mpjpe_mm"] for r in rows if r["corruption"] == "clean"])
    bad_level = float(np.percentile(clean, 90))
    e = np.array([score(r) for r in rows])
    good = np.array([r["pa_mpjpe_mm"] <= bad_level for r in rows])
    best = (float("nan"), -2.0)
    for t in np.unique(e):
        kept = e <= t
        j = kept[good].mean() - (kept[~good].mean() if (~good).any() else 0.0)
        if j > best[1]:
            best = (float(t), float(j))
    return best[0], best[1], bad_level


def describe(rows: list[dict], threshold: float) -> dict:
    e = np.array([r["E_norm"] for r in rows])
    err = np.array([r["pa_mpjpe_mm"] for r in rows])
    kept = e <= threshold
    frame_err = np.array([v if v is not None else np.nan for r in rows if r["E_norm"] <= threshold for v in r["frame_pa_mpjpe_mm"]], float)
    frame_in = np.array([v for r in rows if r["E_norm"] <= threshold for v in r["frame_inlier"]], bool)
    by_kind = {}
    for kind in CORRUPTIONS:
        sel = np.array([r["corruption"] == kind for r in rows])
        by_kind[kind] = {"clips": int(sel.sum()), "selected": int((kept & sel).sum()), "pa_mpjpe_mm": float(err[sel].mean()),
                         "E_norm_median": float(np.median(e[sel]))}  # fmt: skip
    return {
        "clips": len(rows),
        "spearman_enorm_pa_mpjpe": spearman(e, err),
        "selected_clips": int(kept.sum()),
        "pa_mpjpe_selected_mm": float(err[kept].mean()) if kept.any() else float("nan"),
        "pa_mpjpe_rejected_mm": float(err[~kept].mean()) if (~kept).any() else float("nan"),
        "selected_inlier_frames": int(frame_in.sum()),
        "pa_mpjpe_inlier_frames_mm": float(np.nanmean(frame_err[frame_in])) if frame_in.any() else float("nan"),
        "pa_mpjpe_outlier_frames_mm": float(np.nanmean(frame_err[~frame_in])) if (~frame_in).any() else float("nan"),
        "by_corruption": by_kind,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=100, help="frames per clip (10 fps)")
    parser.add_argument("--validation", type=int, default=12, help="HDM05 bd sequences in the validation set")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--config", type=Path, default=None,
                        help="a settings TOML every clip is fitted with (dataset build --config), e.g. [energy] init_trust_m = 0.03")
    parser.add_argument("--from-json", type=Path, default=None, help="recompute the figures from an earlier run's rows (no fitting)")
    args = parser.parse_args()
    if args.from_json:
        rows = json.loads(args.from_json.read_text())["rows"]
        summarise([r for r in rows if r["set"] == "calibration"], [r for r in rows if r["set"] == "validation"], args.json, 0.0)
        return
    if args.config is not None:
        from bundlebody.errors import BundleBodyError

        try:
            fit_settings("h36m", None, args.config)  # checked before the body model loads and any clip is fitted
        except BundleBodyError as error:
            sys.exit(f"--config: {error}")
    torch.set_num_threads(1)
    if not MOCAP.exists():
        sys.exit(f"needs the shared mocap data at {MOCAP}")
    body = AnnyBody(dtype=torch.float64)
    prior = load_pose_prior("cmu")
    listed = (ROOT / "docs" / "benchmark_sequences.txt").read_text().splitlines()
    calibration = [(ROOT / line.strip()).resolve() for line in listed if line.strip()]
    actor_bd = sorted((MOCAP / "npz" / "hdm05").glob("HDM_bd_*.npz"))
    validation = actor_bd[:: max(1, len(actor_bd) // args.validation)][: args.validation]
    t0 = time.perf_counter()
    cal_rows = run_set(body, prior, calibration, args.frames, 100, "calibration", args.config)
    val_rows = run_set(body, prior, validation, args.frames, 500, "validation", args.config)
    summarise(cal_rows, val_rows, args.json, time.perf_counter() - t0)


def summarise(cal_rows: list[dict], val_rows: list[dict], json_out: Path | None, seconds: float) -> None:
    print("\ncandidate scores (lower = keep): Spearman with clip PA-MPJPE, and each score's own Youden threshold from the"
          " calibration set applied to the validation set (mean PA-MPJPE of selected vs rejected clips)")
    candidates = {}
    for name, score in SCORES.items():
        rho = [spearman(np.array([score(r) for r in rows]), np.array([r["pa_mpjpe_mm"] for r in rows])) for rows in (cal_rows, val_rows)]
        t, j, _ = choose_threshold(cal_rows, score)
        kept = np.array([score(r) <= t for r in val_rows])
        err = np.array([r["pa_mpjpe_mm"] for r in val_rows])
        candidates[name] = {"spearman_calibration": rho[0], "spearman_validation": rho[1], "threshold": t, "youden_j": j,
                            "validation_selected": int(kept.sum()), "validation_selected_mm": float(err[kept].mean()) if kept.any() else None,
                            "validation_rejected_mm": float(err[~kept].mean()) if (~kept).any() else None}  # fmt: skip
        c = candidates[name]
        print(f"    {name:18s} Spearman {rho[0]:+.2f} / {rho[1]:+.2f}   threshold {t:.3f}: validation {c['validation_selected']}/{len(val_rows)} "
              f"selected, {c['validation_selected_mm'] or float('nan'):.1f} vs {c['validation_rejected_mm'] or float('nan'):.1f} mm")  # fmt: skip
    threshold, youden, bad_level = choose_threshold(cal_rows)
    result = {
        "threshold": threshold, "youden_j": youden, "bad_clip_pa_mpjpe_mm": bad_level,
        "calibration": describe(cal_rows, threshold), "validation": describe(val_rows, threshold), "candidate_scores": candidates,
        "seconds": seconds, "rows": cal_rows + val_rows,
    }  # fmt: skip
    print(f"\nE_norm threshold {threshold:.3f} (Youden J {youden:.2f} on the calibration set; a bad clip: PA-MPJPE > {bad_level:.1f} mm)")
    for name in ("calibration", "validation"):
        d = result[name]
        print(f"{name:11s} {d['clips']} clips  Spearman(E_norm, PA-MPJPE) {d['spearman_enorm_pa_mpjpe']:+.2f}  "
              f"selected {d['selected_clips']}: {d['pa_mpjpe_selected_mm']:.1f} mm vs rejected {d['pa_mpjpe_rejected_mm']:.1f} mm  "
              f"inlier frames of selected clips {d['pa_mpjpe_inlier_frames_mm']:.1f} mm vs their outliers {d['pa_mpjpe_outlier_frames_mm']:.1f} mm")  # fmt: skip
        for kind, k in d["by_corruption"].items():
            print(f"    {kind:12s} {k['selected']:2d}/{k['clips']:2d} selected  PA-MPJPE {k['pa_mpjpe_mm']:6.1f} mm  median E_norm {k['E_norm_median']:.3f}")
        wins = total = 0
        rows = cal_rows if name == "calibration" else val_rows
        for seq in sorted({r["sequence"] for r in rows}):
            by = {r["corruption"]: r for r in rows if r["sequence"] == seq}
            for kind in ("wrong person", "swap"):
                total += 1
                wins += by[kind]["E_norm"] > by["clean"]["E_norm"]
        d["corrupted_above_clean"] = [wins, total]
        print(f"    within a sequence, E_norm ranks the wrong-person / swap fit above the clean one in {wins}/{total}")
    if json_out:
        json_out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {json_out}")

if __name__ == "__main__":
    main()
