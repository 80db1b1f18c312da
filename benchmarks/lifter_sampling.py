"""Does the lifter get better with more frames of its training motion? (issue 15 item 1)

The shipped recipe (``bundlebody init train``'s ``TrainConfig``, seed 0) trained on today's retargeted corpus
with its training sampling (``base``: cmu_daz_retargeted at 10 fps, the other sources at the prior's rates),
or with every source at 30 fps and long sequences whole (``big``: 2.8x the frames of the same 112 sequences),
and any lifters evaluated on the fixed held-out split exactly as training evaluates (PA-MPJPE mm on the 12
limb joints of std17 against the raw mocap, 4 seeded virtual cameras per sequence).

    OMP_NUM_THREADS=1 python benchmarks/lifter_sampling.py train base OUT.pt      # ~22 min on one core
    OMP_NUM_THREADS=1 python benchmarks/lifter_sampling.py train big OUT.pt       # ~29 min (retargets at 30 fps first)
    OMP_NUM_THREADS=1 python benchmarks/lifter_sampling.py eval shipped A.pt ...  # the shipped lifter and others
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

import bundlebody.training.lifter as training  # noqa: E402

MOCAP = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"
BIG = {s: (30.0, 3000) for s in ("cmu_bvh11", "cmu_usc_csci520", "cmu_isaacgymenvs_fbx", "aistpp", "cmu_convseq2seq", "cmu_daz_retargeted")}


def train(variant: str, out: Path) -> None:
    if variant == "big":
        training.TRAIN_SETTINGS = BIG
    elif variant != "base":
        raise SystemExit(f"unknown variant {variant!r} (base | big)")
    summary = training.train_lifter(MOCAP, out, training.TrainConfig(), progress=lambda m: print(m, flush=True),
                                    command=f"benchmarks/lifter_sampling.py train {variant} {out}")  # fmt: skip
    summary.pop("history", None)
    print(json.dumps(summary, indent=1, default=str))


def evaluate(names: list[str]) -> None:
    from bundlebody.body.anny import AnnyBody
    from bundlebody.init.lifter import load_lifter

    body = AnnyBody(dtype=torch.float64)
    held = training.load_corpus(body, MOCAP, training.TRAIN_SOURCES, held_out=True, raw=True)
    extra = training.load_corpus(body, MOCAP, training.EXTRA_EVAL_SOURCES, held_out=True, raw=True)
    cfg = training.TrainConfig()
    for name in names:
        lifter = load_lifter(None if name == "shipped" else name)
        sets = {"CMU held-out, noisy": training.evaluate(lifter, body, held, cfg),
                "CMU held-out, clean": training.evaluate(lifter, body, held, cfg, noise=False),
                "HDM05 held-out, noisy": training.evaluate(lifter, body, extra, cfg)}  # fmt: skip
        cells = [f"{k} {r.sums['lifter']['pa_mpjpe'] / r.frames:.2f}" for k, r in sets.items()]
        print(f"{name}: PA-MPJPE mm: " + ", ".join(cells), flush=True)


if __name__ == "__main__":
    torch.set_num_threads(1)
    if len(sys.argv) >= 4 and sys.argv[1] == "train":
        train(sys.argv[2], Path(sys.argv[3]))
    elif len(sys.argv) >= 3 and sys.argv[1] == "eval":
        evaluate(sys.argv[2:])
    else:
        raise SystemExit(__doc__)
