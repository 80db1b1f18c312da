"""Rebuild the shipped pose priors (src/bundlebody/data/pose_prior_cmu*.npz + .txt) and docs/prior_samples.png.

    .venv/bin/python scripts/fit_prior.py [--mocap ../shared/data/mocap] [--no-cache]

Retargeted sequences are cached under bundlebody's cache folder (``retargeted/``), so a rerun only refits.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from bundlebody.body.anny import AnnyBody
    from bundlebody.training.prior import build_priors, plot_samples
    from bundlebody.prior.files import load_gaussian_mixture

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mocap", type=Path, default=ROOT.parent / "shared" / "data" / "mocap")
    parser.add_argument("--out", type=Path, default=ROOT / "src" / "bundlebody" / "data")
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "prior_samples.png")
    parser.add_argument("--no-cache", action="store_true", help="re-retarget every sequence")
    args = parser.parse_args()
    body = AnnyBody(dtype=torch.float64)
    summary = build_priors(args.mocap, args.out, body=body, use_cache=not args.no_cache)
    plot_samples(load_gaussian_mixture(args.out / "pose_prior_cmu.npz"), body, args.plot)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
