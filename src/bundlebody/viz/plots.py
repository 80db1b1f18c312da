"""Static pictures of fits (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COCO17_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (0, 2), (1, 3), (2, 4), (5, 6), (5, 7), (7, 9), (6, 8), (8, 10),
    (5, 11), (6, 12), (11, 12), (11, 13), (13, 15), (12, 14), (14, 16),
)  # fmt: skip
"""Skeleton edges between COCO-17 keypoints, for drawing."""


def _skeleton(ax, points: np.ndarray, color: str, label: str | None = None, style: str = "-") -> None:
    for k, (a, b) in enumerate(COCO17_EDGES):
        ax.plot(points[[a, b], 0], points[[a, b], 1], style, color=color, lw=1.8, label=label if k == 0 else None)


def demo_figure(
    path: Path,
    observed_2d: np.ndarray,
    fitted_2d: np.ndarray,
    truth_3d: np.ndarray,
    init_3d: np.ndarray,
    fit_3d: np.ndarray,
    error_init_mm: np.ndarray,
    error_fit_mm: np.ndarray,
    frame: int,
    image_size: tuple[float, float],
) -> Path:
    """Three panels: one frame's detections and fitted projection (px); the side view (depth vs height)
    of that frame's truth, initialisation and fit (m); per-frame error of init and fit (mm). Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bundlebody.io.atomic import atomic_write_bytes

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    ax = axes[0]
    seen = observed_2d[frame, :, 2] > 0
    ax.scatter(observed_2d[frame, seen, 0], observed_2d[frame, seen, 1], s=18, c="k", label="noisy 2D detections")
    _skeleton(ax, fitted_2d[frame], "tab:red", "bundle adjustment (projected)")
    ax.set_xlim(0, image_size[0])
    ax.set_ylim(image_size[1], 0)
    ax.set_aspect("equal")
    ax.set_title(f"frame {frame}: image (px)")
    ax.legend(loc="lower left", fontsize=8)
    ax = axes[1]
    for pts, color, label, style in ((truth_3d, "k", "truth", "-"), (init_3d, "tab:blue", "per-frame init", "--"), (fit_3d, "tab:red", "bundle adjustment", "-")):
        side = pts[frame][:, [2, 1]]  # depth (z, away from camera) vs height (y, down)
        _skeleton(ax, side - side[11:13].mean(0), color, label, style)
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_title("side view: depth z (m) vs height y (m)")
    ax.legend(loc="lower left", fontsize=8)
    ax = axes[2]
    ax.plot(error_init_mm, color="tab:blue", label=f"per-frame init ({np.nanmean(error_init_mm):.0f} mm)")
    ax.plot(error_fit_mm, color="tab:red", label=f"bundle adjustment ({np.nanmean(error_fit_mm):.0f} mm)")
    ax.set_xlabel("frame")
    ax.set_ylabel("mean keypoint error (mm, pelvis-aligned)")
    ax.set_title("3D error along the clip")
    ax.legend(fontsize=8)
    fig.tight_layout()
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(Path(path), buffer.getvalue())
    return Path(path)
