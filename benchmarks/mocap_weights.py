"""Which energy weights suit the shipped lifter: the held-out mocap benchmark (docs/RESULTS.md section 1's
21 sequences, detector-like noise, 10 fps) with the kinetics preset and variants of it, against h36m.

Each row fits every sequence from the same lifter initialisation with ``E_R+E_P+E_T`` and prints the
frame-weighted MPJPE / PA-MPJPE (mm) of the initialisation and of the fit. Used for the choice of
``bundlebody fit VIDEO``'s default weights (docs/RESULTS.md, Pose2Sim section, point 1).

    OMP_NUM_THREADS=1 python benchmarks/mocap_weights.py [--only kinetics,h36m] [--observation detector|gt] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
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


def variants() -> dict:
    k, h = preset("kinetics"), preset("h36m")
    return {
        "kinetics": k,
        "kinetics, lambda_I 10, lambda_beta 0.2 (h36m's pull to the init)": replace(k, lambda_I=10.0, lambda_beta=0.2),
        "kinetics, h36m temporal weights": replace(k, lambda_1=h.lambda_1, lambda_2=h.lambda_2, lambda_3=h.lambda_3),
        "kinetics, Huber instead of the hinge": replace(k, reprojection="huber"),
        "kinetics, no tau_R / tau_I": replace(k, tau_R=None, tau_I=None),
        "h36m": h,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", default=None, help="comma-separated substrings of row names")
    parser.add_argument("--observation", default="detector", choices=["detector", "gt"])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    os.chdir(ROOT)  # the sequence list's paths are relative to the repository root
    files = [Path(line.strip()) for line in (ROOT / "docs" / "benchmark_sequences.txt").read_text().splitlines() if line.strip()]
    body, prior = AnnyBody(), load_pose_prior("cmu")
    clips = [make_benchmark_clip(body, f, args.observation, 10.0, 0, max_frames=300) for f in files]
    results = {}
    for name, weights in variants().items():
        if args.only and not any(o.strip() in name for o in args.only.split(",")):
            continue
        rows = average_rows([run_rows(body, c, lifter_initialisation, prior, ["init", "E_R+E_P+E_T"], weights)[0] for c in clips])
        i, b = rows["init"], rows["E_R+E_P+E_T"]
        results[name] = rows
        print(f"{name:<62} init {i['mpjpe_mm']:6.1f} / {i['pa_mpjpe_mm']:5.1f}   BA {b['mpjpe_mm']:6.1f} / {b['pa_mpjpe_mm']:5.1f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"observation": args.observation, "sequences": [str(f) for f in files], "rows": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
