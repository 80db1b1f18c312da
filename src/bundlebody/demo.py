"""The README's first command: fit the default body model to a short real motion clip.

A CMU mocap walk (shipped, with its NOTICE) is retargeted onto the body model, seen by a virtual
weak-perspective camera with detector-like noise (3 px jitter, 10% of keypoints dropped), and given a
noisy per-frame initialisation, the role a per-frame regressor plays in the paper. The whole-video bundle
adjustment then fits every frame jointly. Writes ``fits.npz``, ``summary.json`` and ``demo.png``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import torch

from bundlebody.body.model import STD17_NAMES, BodyModel
from bundlebody.config import PRESETS, SolverConfig
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.errors import BundleBodyError
from bundlebody.eval.metrics import mpjpe
from bundlebody.eval.synthetic import make_clip
from bundlebody.fitting import fit_keypoints
from bundlebody.io.fits import write_fit
from bundlebody.motion.types import Motion, y_up_to_z_up
from bundlebody.viz.plots import demo_figure

DEMO_CLIP = "cmu_07_05_walk.npz"


def demo_motion() -> Motion:
    """The shipped clip as a Motion (Z up), 120 frames at 30 fps."""
    with resources.files("bundlebody.demo_data").joinpath(DEMO_CLIP).open("rb") as fh:
        with np.load(fh, allow_pickle=False) as z:
            std17 = y_up_to_z_up(z["std17"].astype(np.float64))
            fps = float(z["fps"])
            source = str(z["source"])
    return Motion(
        joints=std17,
        fps=fps,
        joint_names=STD17_NAMES,
        parents=np.full(17, -1),
        std17=std17,
        source=source,
        name="cmu_07_05",
    )


def run_demo(body: BodyModel, out: Path, prior: GaussianMixture | None = None, seed: int = 0) -> list[str]:
    """Run the demo into ``out``; returns the lines to print."""
    from bundlebody.motion.retarget import retarget

    motion = demo_motion()
    target = retarget(body, motion, fps=None)
    clip = make_clip(body, torch.as_tensor(target.pose, dtype=torch.float64), seed=seed, shape=torch.as_tensor(target.shape))
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    result = fit_keypoints(
        body, keypoints, clip.image_size, PRESETS["h36m"], "lm", SolverConfig(), clip.init, prior, "h36m"
    )
    truth = clip.keypoints_3d.numpy()
    err_init = 1000 * mpjpe(result.keypoints_3d_init.numpy(), truth, align="mean")
    err_fit = 1000 * mpjpe(result.keypoints_3d.numpy(), truth, align="mean")
    out = Path(out)
    npz, summary = write_fit(
        out, result, body, fps=motion.fps,
        extra_summary={
            "input": f"demo: {motion.source}",
            "mpjpe_mm": {"init": float(np.nanmean(err_init)), "fit": float(np.nanmean(err_fit))},
        },
    )  # fmt: skip
    frame = int(np.nanargmax(err_init - err_fit))
    picture = demo_figure(
        out / "demo.png", result.observed_2d.numpy(), result.keypoints_2d.numpy(), truth,
        result.keypoints_3d_init.numpy(), result.keypoints_3d.numpy(), err_init, err_fit, frame, clip.image_size,
    )  # fmt: skip
    if not np.isfinite(err_fit).all():
        raise BundleBodyError("the demo fit produced non-finite keypoints", where=str(npz))
    return [
        f"retargeted {motion.name} ({target.pose.shape[0]} frames) onto {body.name}",
        f"3D keypoint error (mm, pelvis-aligned): per-frame init {np.nanmean(err_init):.1f} -> bundle adjustment {np.nanmean(err_fit):.1f}",
        f"solve: {len(result.report.iterations)} iterations, {result.report.seconds:.2f} s",
        f"wrote {npz}, {summary}, {picture}",
    ]
