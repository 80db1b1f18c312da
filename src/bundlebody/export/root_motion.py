"""Root motion from the weak-perspective camera, and the world axes of exported files.

**Why there is a translation at all.** The fit is weak perspective: every frame has a camera
``[s, tx, ty]`` (``x = s X[:2] + t``, ``s`` in px/m) and a root-centred body (the root bone's head at
the origin). That camera has no depth, but a pinhole camera of focal length ``f`` px sees a body of
scale ``s`` px/m at depth ``f / s``. With an *assumed* focal length the per-frame root translation in
the camera frame (x right, y down, z forward, metres) is therefore

    z_t = f / s_t,      x_t = (tx_t - cx) z_t / f,      y_t = (ty_t - cy) z_t / f,

with ``(cx, cy) = (W / 2, H / 2)`` the image centre. By construction a pinhole camera ``(f, cx, cy)``
projects the root exactly where the weak-perspective camera put it (``f x_t / z_t + cx = tx_t``), and
the same ``f`` is used for every frame, so the translation is consistent across the clip: a body drawn
10% larger is 10% closer.

A perspective fit (``bundlebody fit VIDEO``'s default; the fits file's ``focal_px`` is finite) *is* this
pinhole camera (``bundlebody.camera.project``): its focal length is used, and the translation is the
fit's own, not an interpretation.

**The focal length.** For a weak-perspective fit, default: the image's longest side in pixels, a field of view of
``2 atan(1/2)`` = 53.13 degrees along that side (a typical phone or webcam). Pass the real value when
known (``--focal PX``). ``f`` only sets the depth: ``x_t = (tx_t - cx) / s_t`` and
``y_t = (ty_t - cy) / s_t`` do not depend on it, ``z_t`` is proportional to it, so a wrong ``f``
stretches or compresses the motion along the viewing axis (towards / away from the camera) only. The
body's own size comes from its shape and is unaffected.

**Nothing is smoothed.** The depth follows ``1 / s`` frame for frame, so any jitter of the fitted scale
shows up as depth jitter (relative depth noise = relative scale noise). Smooth in the animation tool,
or refit with a stronger camera-smoothness weight, if that matters; the exporter never alters the fit.

**World axes** (``--up``): animation tools want an up axis, so exports rotate the camera frame into a
world (a proper rotation, never a mirror); the camera stays at the world origin:

* ``"y"``: ``(x, y, z)_camera -> (x, -y, -z)``: Y up, the camera looking down -Z (the glTF/OpenGL
  camera convention). A person facing the camera faces +Z (the BVH/glTF "forward").
* ``"z"``: ``(x, y, z)_camera -> (x, z, -y)``: Z up, the camera looking down +Y (Blender's front view).
  A person facing the camera faces -Y (Blender's "front"); this is Anny's own model frame.

The absolute height of the world origin is the camera's, not a floor: the fit knows no floor.
"""

from __future__ import annotations

import math

import numpy as np

from bundlebody.camera import default_focal
from bundlebody.errors import BundleBodyError

UP_AXES = ("y", "z")

CAMERA_TO_WORLD: dict[str, np.ndarray] = {
    "y": np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]),
    "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}
"""``{up: (3, 3)}`` rotations camera frame -> world (see the module docstring)."""
for _m in CAMERA_TO_WORLD.values():
    _m.setflags(write=False)


def camera_to_world(up: str) -> np.ndarray:
    """The ``(3, 3)`` rotation camera frame -> the world with ``up`` ("y" or "z") up."""
    try:
        return CAMERA_TO_WORLD[up].copy()
    except KeyError:
        raise BundleBodyError(f"unknown up axis {up!r} (choose from {', '.join(UP_AXES)})", where="--up") from None


def field_of_view_deg(focal: float, side_px: float) -> float:
    """Field of view (degrees) along an image side of ``side_px`` pixels for focal length ``focal`` px."""
    return math.degrees(2.0 * math.atan(0.5 * float(side_px) / float(focal)))


def root_translation(camera: np.ndarray, image_size, focal: float | None = None, frame_numbers=None) -> np.ndarray:
    """``camera (T, 3)`` ``[s px/m, tx px, ty px]`` -> ``(T, 3)`` root translation, camera frame, metres.

    ``image_size`` is ``(W, H)`` px; ``focal`` px (default ``default_focal(image_size)``). Raises
    BundleBodyError for a non-positive or non-finite focal length or camera scale, naming the frame: its row, or
    ``frame_numbers[row]`` when given (the file's frame of a decimated row).
    """
    camera = np.asarray(camera, dtype=np.float64)
    if camera.ndim != 2 or camera.shape[1] != 3:
        raise BundleBodyError(f"camera must be (T, 3) [s, tx, ty], got {camera.shape}", where="camera")
    f = default_focal(image_size) if focal is None else float(focal)
    if not (math.isfinite(f) and f > 0):
        raise BundleBodyError(f"the focal length must be a positive number of pixels, got {focal}", where="--focal")
    s = camera[:, 0]
    bad = ~(np.isfinite(camera).all(1) & (s > 0))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        frame = row if frame_numbers is None else int(np.asarray(frame_numbers)[row])
        raise BundleBodyError(
            f"frame {frame}: camera {camera[row].tolist()} has no positive finite scale, so no depth", where="camera"
        )
    cx, cy = 0.5 * float(image_size[0]), 0.5 * float(image_size[1])
    z = f / s
    return np.stack([(camera[:, 1] - cx) * z / f, (camera[:, 2] - cy) * z / f, z], axis=-1)
