"""BVH export: the optimised skeleton with the fitted shape's rest offsets and the fit's rotations.

* Hierarchy: the optimised bones under their own (model) names, depth first; every leaf ends in an
  ``End Site`` (``skeleton`` explains where). OFFSETs are the reference-pose bone vectors of the fitted
  shape, in the chosen world (``--up``), every rest frame aligned to the world.
* Channels: the root ``Xposition Yposition Zposition Zrotation Yrotation Xrotation``, every other joint
  ``Zrotation Yrotation Xrotation`` (local matrix ``Rz Ry Rx``, degrees). The local rotations are exactly
  the fit's (``skeleton.skeleton_motion``); the root position is the recovered root motion
  (``root_motion``), so the file's joint positions reproduce the fit's kinematics in that world.
* Units: **centimetres** (the common BVH unit: MotionBuilder, Mixamo and most retargeting tools read it
  as is; in Blender's BVH importer set the scale to 0.01 to get metres).
* ``Frame Time`` = 1 / fps (the fit's frame rate divided by ``--decimate``; 30 fps when unknown).
* Euler angles are unwrapped frame to frame (multiples of 360 degrees only; the rotation is unchanged).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from bundlebody.export.skeleton import SkeletonMotion, skeleton_motion
from bundlebody.io.atomic import atomic_write_text

CM_PER_M = 100.0


def euler_zyx_deg(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotations -> ``(..., 3)`` degrees ``(z, y, x)`` with ``R = Rz(z) Ry(y) Rx(x)``.

    At gimbal lock (``|y| = 90``) the x angle is set to 0 and z carries the rest.
    """
    R = np.asarray(R, dtype=np.float64)
    cy = np.hypot(R[..., 0, 0], R[..., 1, 0])
    y = np.arctan2(-R[..., 2, 0], cy)
    locked = cy < 1e-9
    z = np.where(locked, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    x = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    return np.degrees(np.stack([z, y, x], axis=-1))


def bvh_text(skel: SkeletonMotion, fps: float, scale: float = CM_PER_M) -> str:
    """The BVH document of ``skel`` at ``fps`` frames per second, lengths times ``scale`` (file units per metre)."""
    kids = skel.children
    out = io.StringIO()
    w = out.write
    fmt = lambda v: " ".join(f"{float(x) * scale:.6f}" for x in v)  # noqa: E731

    def joint(b: int, depth: int) -> None:
        pad = "  " * depth
        w(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {skel.names[b]}\n{pad}{{\n")
        w(f"{pad}  OFFSET {fmt(skel.offsets[b])}\n")
        if depth == 0:
            w(f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n")
        else:
            w(f"{pad}  CHANNELS 3 Zrotation Yrotation Xrotation\n")
        for c in kids[b]:
            joint(c, depth + 1)
        if not kids[b]:
            end = skel.end_sites.get(b, np.zeros(3))
            w(f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {fmt(end)}\n{pad}  }}\n")
        w(f"{pad}}}\n")

    w("HIERARCHY\n")
    joint(0, 0)
    order = skel.depth_first()
    angles = euler_zyx_deg(skel.local_rotations[:, order])  # (T, B, 3)
    angles = np.unwrap(angles, period=360.0, axis=0)
    T = angles.shape[0]
    values = np.concatenate([skel.root_positions * scale, angles.reshape(T, -1)], axis=1)
    w(f"MOTION\nFrames: {T}\nFrame Time: {1.0 / fps:.8f}\n")
    for row in values:
        w(" ".join(f"{v:.6f}" for v in row))
        w("\n")
    return out.getvalue()


def write_bvh(path: str | Path, clip, body, up: str = "y") -> Path:
    """Write ``clip`` (an ``api.Clip``) as BVH to ``path`` atomically; returns the path."""
    skel = skeleton_motion(clip, body, up)
    return atomic_write_text(path, bvh_text(skel, clip.fps))
