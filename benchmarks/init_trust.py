"""Trusting the lifter per keypoint: E_I weighted by the lifter's own agreement with its mirrored prediction.

The shipped lifter averages its prediction for the image with its prediction for the mirrored image. How far
the two disagree, per COCO-17 keypoint (``Lifter.flip_disagreement``), is a free estimate of its error; this
benchmark weights each initial keypoint's row of E_I by ``keypoint_trust(d, scale) = 1 / (1 + (d / scale)^2)``
(the energy setting ``init_trust_m``; ``make_problem(init_weights=)``) and compares bundle adjustment with and
without it, ``h36m`` weights otherwise:

    OMP_NUM_THREADS=1 python benchmarks/init_trust.py --set tuning  --observation detector|gt [--scales 0.03,0.05]
    OMP_NUM_THREADS=1 python benchmarks/init_trust.py --set heldout --observation detector|gt
    OMP_NUM_THREADS=1 python benchmarks/init_trust.py --set pose2sim --work W   # W: benchmarks/pose2sim_check.py's cache

``tuning``: the HDM05 tuning clips of ``robust_thresholds.py`` (actors bd, bk, mm; the scale is chosen there);
``heldout``: section 1's 21 held-out sequences (docs/benchmark_sequences.txt); ``pose2sim``: the Pose2Sim 4-view
check's cam01 fits (``fit VIDEO``'s path, perspective camera), refitted from the cached detections.
On ``tuning`` it also prints how well the disagreement ranks the lifter's per-frame PA-MPJPE (Spearman).
Results: docs/RESULTS.md, "Trusting the lifter per keypoint".
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.config import preset  # noqa: E402
from bundlebody.experiments.mocap_benchmark import average_rows, make_benchmark_clip, run_rows  # noqa: E402
from bundlebody.init.lifter import LifterInitialiser, lifter_initialisation, load_lifter  # noqa: E402
from bundlebody.io.atomic import atomic_write_json  # noqa: E402
from bundlebody.prior.files import load_pose_prior  # noqa: E402


def disagreement(body, keypoints: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
    """``(T, 17)`` m: the shipped lifter's flip disagreement, its keypoints posed at the clip's ``shape``."""
    rig = body.keypoint_rig(shape.to(torch.float64), "coco17", shape_derivatives=False).to(torch.float64)
    return load_lifter().flip_disagreement(keypoints, rig)


def mocap_clips(body, which: str, observation: str, stride: int):
    if which == "tuning":
        from robust_thresholds import MOCAP, tuning_files

        return [make_benchmark_clip(body, f, observation, 10.0, i, max_frames=300) for i, f in enumerate(tuning_files(MOCAP, stride))]
    files = [ROOT / line.strip() for line in (ROOT / "docs" / "benchmark_sequences.txt").read_text().splitlines() if line.strip()]
    return [make_benchmark_clip(body, f, observation, 10.0, 0, max_frames=300) for f in files]


def ranking(body, clips) -> float:
    """Spearman correlation over frames between the mean flip disagreement and the lifter's PA-MPJPE."""
    from scipy.stats import spearmanr

    from bundlebody.body.model import LIMB12_STD17
    from bundlebody.body.rig import rig_keypoints
    from bundlebody.eval import metrics
    from bundlebody.experiments.mocap_benchmark import STD17_HIPS, evaluation_rig

    errors, spread = [], []
    for clip in clips:
        kp = torch.from_numpy(clip.observations)
        init = lifter_initialisation(body, kp)
        X = rig_keypoints(evaluation_rig(body, init.shape, clip.source), init.pose).numpy()
        centred = lambda P: P - P[:, STD17_HIPS].mean(1, keepdims=True)  # noqa: E731
        limbs = list(LIMB12_STD17)
        valid = np.repeat(clip.valid[:, None], len(limbs), 1)
        e = metrics.pa_mpjpe(centred(X)[:, limbs], centred(clip.raw_std17)[:, limbs], valid)
        d = disagreement(body, kp, init.shape).mean(1).numpy()
        ok = np.isfinite(e)
        errors.append(e[ok])
        spread.append(d[ok])
    return float(spearmanr(np.concatenate(errors), np.concatenate(spread)).correlation)


def run_mocap(args) -> dict:
    body, prior = AnnyBody(), load_pose_prior("cmu")
    clips = mocap_clips(body, args.set, args.observation, args.stride)
    print(f"{len(clips)} clips, {sum(c.observations.shape[0] for c in clips)} frames, {args.observation}", flush=True)
    out: dict = {}
    if args.set == "tuning":
        out["spearman_disagreement_vs_lifter_pa"] = ranking(body, clips)
        print(f"flip disagreement vs the lifter's per-frame PA-MPJPE: Spearman {out['spearman_disagreement_vs_lifter_pa']:.2f}", flush=True)
    for scale in [None, *args.scales]:
        t0 = time.perf_counter()
        weights = replace(preset("h36m"), init_trust_m=scale)
        per = [run_rows(body, c, LifterInitialiser(), prior, ("init", "E_R+E_P+E_T"), weights)[0] for c in clips]
        rows = average_rows(per)
        name = "no trust (h36m)" if scale is None else f"trust scale {scale:g} m"
        i, b = rows["init"], rows["E_R+E_P+E_T"]
        out[name] = rows
        print(f"{name:<20} init {i['mpjpe_mm']:.1f} / {i['pa_mpjpe_mm']:.1f}  BA {b['mpjpe_mm']:.1f} / {b['pa_mpjpe_mm']:.1f} mm "
              f"({100 * (b['mpjpe_mm'] / i['mpjpe_mm'] - 1):+.1f}% / {100 * (b['pa_mpjpe_mm'] / i['pa_mpjpe_mm'] - 1):+.1f}%), "
              f"{time.perf_counter() - t0:.0f} s", flush=True)  # fmt: skip
    return out


def run_pose2sim(args) -> dict:
    """The Pose2Sim check's cam01 fits (``fit VIDEO``'s path) with ``[energy] init_trust_m`` set, refitted."""
    from bundlebody.experiments.pose2sim_check import CLIPS, run_check

    out: dict = {}
    for scale in args.scales:
        config = Path(args.work) / f"trust{scale:g}.toml"  # its name also names the cached fits apart
        config.write_text(f"[energy]\ninit_trust_m = {scale!r}\n")
        for clip in CLIPS:
            scores = run_check(clip, args.work, refit=True, config=config)["clip_scores"]
            change = scores["pa_change_mm"]
            out[f"{clip} trust {scale:g}"] = scores
            print(f"{clip} trust scale {scale:g} m: PA-MPJPE init {scores['init']['pa_mpjpe_mm']:.1f} -> BA {scores['ba']['pa_mpjpe_mm']:.1f} "
                  f"({change['mean']:+.1f} [{change['low']:+.1f}, {change['high']:+.1f}]), MPJPE(pelvis) {scores['init']['mpjpe_pelvis_mm']:.1f} -> "
                  f"{scores['ba']['mpjpe_pelvis_mm']:.1f}", flush=True)  # fmt: skip
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", choices=["tuning", "heldout", "pose2sim"], default="tuning")
    parser.add_argument("--observation", default="detector", choices=["detector", "gt"])
    parser.add_argument("--scales", default="0.03,0.05", help="trust scales, m, comma-separated")
    parser.add_argument("--stride", type=int, default=6, help="every N-th tuning file (default 6)")
    parser.add_argument("--work", type=Path, default=None, help="--set pose2sim: the Pose2Sim check's cache folder")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        args.scales = [float(s) for s in args.scales.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--scales must be numbers of metres, got {args.scales!r}")
    if not args.scales or not all(np.isfinite(s) and s > 0 for s in args.scales):
        parser.error(f"--scales must be positive numbers of metres, got {args.scales}")
    if args.set == "pose2sim" and args.work is None:
        parser.error("--set pose2sim needs --work (the Pose2Sim check's cache)")
    torch.set_num_threads(1)
    out = run_pose2sim(args) if args.set == "pose2sim" else run_mocap(args)
    if args.json is not None:
        atomic_write_json(args.json, {"benchmark": "init_trust", "set": args.set, "observation": args.observation, "results": out})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
