"""Which Huber thresholds: the paper's robust function (its Huber "i.e. L1 error": linear beyond a few px)
against the 10-reference-px threshold used before, chosen on a *tuning* set that no reported figure uses.

The tuning set: HDM05 actors bd, bk and mm (never in the lifter's or the default prior's training data; the
section 1 benchmark and the weak-supervision evaluation use actor dg and held-out CMU), every
``--stride``-th file, resampled to 10 fps, seen by a seeded virtual camera as in section 1. Each variant fits
every clip from the shipped lifter with ``E_R+E_P+E_T`` under the default ``h36m`` weights with the listed
thresholds changed, and prints the frame-weighted MPJPE / PA-MPJPE (mm) of the initialisation and the fit.

    OMP_NUM_THREADS=1 python benchmarks/robust_thresholds.py --observation detector|gt [--stride 6] [--only huber|lambda] [--json OUT]

The ``lambda`` rows vary the pull to the lifter and the pose prior's weight instead (docs/RESULTS.md, "Trusting
the lifter per keypoint").

Reported figures (held-out mocap, Pose2Sim) come from ``bundlebody benchmark mocap`` and
``benchmarks/pose2sim_check.py`` with the chosen setting (docs/RESULTS.md, "Robust functions").
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.config import preset  # noqa: E402
from bundlebody.experiments.mocap_benchmark import average_rows, make_benchmark_clip, run_rows  # noqa: E402
from bundlebody.init.lifter import lifter_initialisation  # noqa: E402
from bundlebody.prior.files import load_pose_prior  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MOCAP = ROOT.parent / "shared" / "data" / "mocap"
TUNING_ACTORS = ("hdm05_bd", "hdm05_bk", "hdm05_mm")


def tuning_files(mocap: Path, stride: int) -> list[Path]:
    with open(mocap / "index.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["source"] == "hdm05" and r["subject"] in TUNING_ACTORS]
    return [mocap / r["file"] for r in sorted(rows, key=lambda r: r["file"])][::stride]


def variants() -> dict:
    h = preset("h36m")  # every row names the thresholds it sets; the rest are the defaults (3d 0.05, camera 0.1, shape 1)
    rows = {f"huber_2d {d:g}" + (" (before)" if d == 10 else " (chosen)" if d == 3 else ""): replace(h, huber_2d=float(d))
            for d in (10, 5, 3, 2, 1)}  # fmt: skip
    rows.update({
        "huber_2d 10, huber_3d 0.02": replace(h, huber_2d=10.0, huber_3d=0.02),
        "huber_2d 1, huber_3d 0.02": replace(h, huber_2d=1.0, huber_3d=0.02),
        "huber_2d 3, huber_3d 0.1": replace(h, huber_2d=3.0, huber_3d=0.1),
        "huber_2d 3, huber_camera 0.02": replace(h, huber_2d=3.0, huber_camera=0.02),
        "huber_2d 3, huber_camera 0.5": replace(h, huber_2d=3.0, huber_camera=0.5),
        "huber_2d 3, huber_shape 0.2": replace(h, huber_2d=3.0, huber_shape=0.2),
        "huber_2d 3, huber_shape 5": replace(h, huber_2d=3.0, huber_shape=5.0),
    })
    # A weaker pull to the lifter (lambda_I; h36m: 10) and a stronger pose prior (lambda_J; h36m: 1e-4), 2026-12-22:
    # large gains here that did not carry over to the held-out sets (docs/RESULTS.md, "Trusting the lifter per keypoint").
    rows.update({f"lambda_I {i:g}, lambda_J {j:g}" + (f", lambda_1 {l:g}" if l != 5 else ""): replace(h, lambda_I=float(i), lambda_J=float(j), lambda_1=float(l))
                 for i, j, l in ((10, 1e-3, 5), (10, 1e-2, 5), (30, 1e-4, 5), (5, 1e-3, 5), (3, 1e-4, 5), (3, 1e-3, 5), (3, 3e-3, 5), (2, 1e-3, 5),
                                 (2, 3e-3, 5), (1, 1e-4, 5), (1, 3e-4, 5), (1, 1e-3, 5), (1, 3e-3, 5), (0.5, 1e-3, 5), (0.3, 1e-3, 5),
                                 (10, 1e-4, 20), (10, 1e-4, 1), (3, 1e-4, 20), (3, 1e-3, 10), (3, 1e-3, 2.5), (1, 1e-3, 10))})  # fmt: skip
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--observation", default="detector", choices=["detector", "gt"])
    parser.add_argument("--stride", type=int, default=6, help="every N-th tuning file (default 6)")
    parser.add_argument("--only", default=None, help="semicolon-separated substrings of row names (e.g. 'huber' or 'lambda')")
    parser.add_argument("--mocap", type=Path, default=MOCAP)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    files = tuning_files(args.mocap, args.stride)
    body, prior = AnnyBody(), load_pose_prior("cmu")
    clips = [make_benchmark_clip(body, f, args.observation, 10.0, i, max_frames=300) for i, f in enumerate(files)]
    print(f"{len(clips)} tuning clips, {sum(c.observations.shape[0] for c in clips)} frames, {args.observation}", flush=True)
    results = {}
    for name, weights in variants().items():
        if args.only and not any(o.strip() and o.strip() in name for o in args.only.split(";")):
            continue
        t0 = time.perf_counter()
        rows = average_rows([run_rows(body, c, lifter_initialisation, prior, ["init", "E_R+E_P+E_T"], weights)[0] for c in clips])
        i, b = rows["init"], rows["E_R+E_P+E_T"]
        results[name] = rows
        gain = 100 * (b["pa_mpjpe_mm"] / i["pa_mpjpe_mm"] - 1)
        print(
            f"{name:<30} init {i['mpjpe_mm']:6.1f} / {i['pa_mpjpe_mm']:5.1f}   BA {b['mpjpe_mm']:6.1f} / "
            f"{b['pa_mpjpe_mm']:5.1f}  ({100 * (b['mpjpe_mm'] / i['mpjpe_mm'] - 1):+.1f}% / {gain:+.1f}%)  "
            f"accel {b['accel_mm']:.1f}  {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps({"observation": args.observation, "files": [str(f) for f in files], "rows": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
