"""The pictures of docs/RESULTS.md: per-frame error along one held-out clip (init vs bundle adjustment) and a
skeleton overlay of a few frames (truth, per-frame init, bundle adjustment), for one observation model.

    python benchmarks/results_plots.py SEQUENCE.npz --observation detector --out docs/results_clip.png
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.body.model import LIMB12_STD17  # noqa: E402
from bundlebody.body.rig import rig_keypoints  # noqa: E402
from bundlebody.config import PRESETS, SolverConfig  # noqa: E402
from bundlebody.experiments.mocap_benchmark import make_benchmark_clip  # noqa: E402
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.init.lifter import lifter_initialisation  # noqa: E402
from bundlebody.prior.files import load_pose_prior  # noqa: E402

STD17_EDGES = ((0, 1), (1, 2), (2, 3), (0, 5), (5, 6), (6, 7), (0, 9), (9, 10), (9, 11), (11, 12), (12, 13), (9, 14), (14, 15), (15, 16))


def std17_of(body, params) -> np.ndarray:
    rig = body.keypoint_rig(params.shape.to(torch.float64), "std17", shape_derivatives=False).to(torch.float64)
    X = rig_keypoints(rig, params.pose.to(torch.float64)).numpy()
    return X - X[:, [1, 5]].mean(1, keepdims=True)  # hips' midpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sequence")
    parser.add_argument("--observation", default="detector")
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--out", default="docs/results_clip.png")
    args = parser.parse_args()
    torch.set_num_threads(1)
    body = AnnyBody()
    prior = load_pose_prior("cmu")
    clip = make_benchmark_clip(body, Path(args.sequence), args.observation, args.fps, seed=0, max_frames=300)
    keypoints = torch.from_numpy(clip.observations)
    init = lifter_initialisation(body, keypoints)
    fit = fit_keypoints(body, keypoints, clip.image_size, PRESETS["h36m"], "lm", SolverConfig(), init, prior, "h36m")
    gt = clip.raw_std17 - clip.raw_std17[:, [1, 5]].mean(1, keepdims=True)
    limbs = list(LIMB12_STD17)
    curves = {}
    for name, params in (("per-frame init (lifter)", init), ("bundle adjustment E_R+E_P+E_T", fit.params)):
        X = std17_of(body, params)
        curves[name] = (X, 1000 * np.linalg.norm(X[:, limbs] - gt[:, limbs], axis=-1).mean(-1))
    fig = plt.figure(figsize=(15, 8))
    ax = fig.add_subplot(2, 1, 1)
    for (name, (_, err)), colour in zip(curves.items(), ("tab:blue", "tab:red")):
        ax.plot(err, color=colour, label=f"{name}: {np.nanmean(err):.0f} mm")
    ax.set_xlabel(f"frame ({clip.fps:g} fps)")
    ax.set_ylabel("MPJPE, 12 limb joints (mm)")
    ax.set_title(f"{clip.name}, {args.observation} observations: per-frame error against the raw motion")
    ax.legend()
    (X_init, e_init), (X_fit, _) = curves.values()
    frames = np.linspace(0, len(gt) - 1, 5).round().astype(int)
    for i, t in enumerate(frames):
        a = fig.add_subplot(2, 5, 6 + i)
        for pts, colour, style, label in ((gt, "k", "-", "raw motion"), (X_init, "tab:blue", "--", "init"), (X_fit, "tab:red", "-", "bundle adj.")):
            for k, (p, q) in enumerate(STD17_EDGES):
                a.plot(pts[t, [p, q], 0], pts[t, [p, q], 1], style, color=colour, lw=1.6, label=label if k == 0 else None)
        a.invert_yaxis()
        a.set_aspect("equal")
        a.set_title(f"frame {t} (front view, m)", fontsize=9)
        if i == 0:
            a.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
