"""Calibrated multi-view geometry for a 3D check without bought ground truth: Qualisys calibrations and DLT.

Pure numpy. Conventions:

* world points ``(..., 3)`` in **metres**, in the calibration's world frame;
* a camera maps them to its own frame by ``x_cam = R X + t`` (OpenCV convention: x right, y down,
  z forward = the viewing direction, metres) and to pixels by ``K`` plus Brown-Conrady distortion;
* pixels ``(..., 2)`` with the origin at the top-left corner of the video frame, x right, y down;
* a projection matrix is ``P = K [R | t]`` ``(3, 4)``: ideal (undistorted) pixels of world metres.

:func:`read_qualisys_calibration` reads a Qualisys ``.qca.txt`` XML file (the Pose2Sim demos'
``calibration/Calib.qca.txt``). What its fields mean was established by reprojection of real
detections (BlazePose on the four Pose2Sim demo views, see :mod:`bundlebody.experiments.pose2sim_check` and
docs/RESULTS.md), not taken on trust:

* focal length and principal point are stored in 1/64 px: ``f = focalLength{U,V} / 64``,
  ``c = centerPoint{U,V} / 64 - fov_video {left, top}``;
* ``transform``: ``x, y, z`` is the camera centre ``C`` in the world, in millimetres, and ``r11..r33``
  (row-major ``M``) the world-to-camera rotation of a camera frame with y up and z pointing backwards
  (looking down -z, as OpenGL); so OpenCV's rotation is ``R = diag(1, -1, -1) M`` and ``t = -R C / 1000``.
  Measured on the Pose2Sim single-person demo (BlazePose, 100 frames, all 8 combinations of ``M`` or
  ``M^T``, centre or translation, with or without the axis flip): only this one puts every triangulated
  joint in front of all four cameras, with a median 4-view reprojection error of 15 px (the others:
  hundreds of px, or most points behind some camera, or no consistent 2-view subset at all);
* ``radialDistortion1..3`` / ``tangentalDistortion1..2`` are Brown-Conrady ``k1, k2, k3, p1, p2`` in
  normalised image coordinates (OpenCV's order and meaning; read as pixel units they would be absurd).
  They are mild (|k1| ~ 0.05: ~15 px at the image corners); undistorting the detections before
  triangulating changes the demo's median reprojection error by ~0.1 px because the people stand near
  the image centres. The check undistorts anyway (:meth:`PinholeCamera.undistort_pixels`).

The per-view residuals of 4-view points are biased by 4-15 px per camera (a systematic offset that no
focal scale, principal-point shift of the two 1080-px-wide single-person views, or frame offset of 1-2
frames removes; the best frame offsets gain 1 px): the reference is good to a few centimetres, not to
millimetres (see docs/RESULTS.md).

:func:`triangulate_dlt` is the weighted linear (DLT) triangulation; :func:`triangulate_robust` adds a
confidence threshold and picks, per point, the largest subset of views whose reprojection errors all stay
under a threshold, returning NaN where fewer than two views agree.
"""

from __future__ import annotations

import itertools
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bundlebody.errors import BundleBodyError

__all__ = [
    "PinholeCamera",
    "RobustTriangulation",
    "projection_matrices",
    "read_qualisys_calibration",
    "reprojection_errors",
    "triangulate_dlt",
    "triangulate_robust",
]

QUALISYS_SUBPIXELS = 64.0
"""Qualisys stores focal lengths and principal points in 1/64 pixel."""


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """One calibrated camera: ``x_cam = R X + t`` (metres), then ``K`` and Brown-Conrady distortion.

    Attributes:
        name: the camera's name (Qualisys ``serial``).
        size: ``(width, height)`` px of the calibrated image (``fov_video``).
        K: ``(3, 3)`` intrinsics, px.
        R: ``(3, 3)`` world-to-camera rotation.
        t: ``(3,)`` world-to-camera translation, metres.
        distortion: ``(5,)`` ``[k1, k2, k3, p1, p2]`` (normalised coordinates; zeros = none).
    """

    name: str
    size: tuple[int, int]
    K: NDArray[np.float64]
    R: NDArray[np.float64]
    t: NDArray[np.float64]
    distortion: NDArray[np.float64] = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, np.float64).reshape(3, 3))
        object.__setattr__(self, "R", np.asarray(self.R, np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, np.float64).reshape(3))
        object.__setattr__(self, "distortion", np.asarray(self.distortion, np.float64).reshape(5))

    @property
    def centre(self) -> NDArray[np.float64]:
        """``(3,)`` the camera centre in the world, metres (``-R^T t``)."""
        return -self.R.T @ self.t

    @property
    def projection(self) -> NDArray[np.float64]:
        """``(3, 4)`` ``K [R | t]``: world metres -> ideal (undistorted) pixels."""
        return self.K @ np.concatenate([self.R, self.t[:, None]], axis=1)

    def shifted(self, dx: float = 0.0, dy: float = 0.0, name: str | None = None, size: tuple[int, int] | None = None) -> "PinholeCamera":
        """The same camera for an image whose pixel origin moved by ``(dx, dy)`` px (a crop: the principal
        point becomes ``c - (dx, dy)``); ``size`` the new image size."""
        K = self.K.copy()
        K[0, 2] -= dx
        K[1, 2] -= dy
        return PinholeCamera(name or self.name, size or self.size, K, self.R, self.t, self.distortion)

    def to_camera(self, points: ArrayLike) -> NDArray[np.float64]:
        """World points ``(..., 3)`` m -> camera frame ``(..., 3)`` m."""
        X = np.asarray(points, np.float64)
        return X @ self.R.T + self.t

    def distort_normalised(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Ideal normalised coordinates ``(..., 2)`` -> distorted normalised coordinates (Brown-Conrady)."""
        xy = np.asarray(xy, np.float64)
        k1, k2, k3, p1, p2 = self.distortion
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, points: ArrayLike, distort: bool = True) -> NDArray[np.float64]:
        """World points ``(..., 3)`` m -> pixels ``(..., 2)`` (with the lens distortion unless ``distort=False``).

        Points at or behind the camera's plane give NaN.
        """
        Xc = self.to_camera(points)
        z = Xc[..., 2:]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.where(z > 0, Xc[..., :2] / np.where(z > 0, z, 1.0), np.nan)
        if distort:
            xy = self.distort_normalised(xy)
        K = self.K
        return np.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2], K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)

    def undistort_pixels(self, pixels: ArrayLike, iterations: int = 20) -> NDArray[np.float64]:
        """Observed (distorted) pixels ``(..., 2)`` -> ideal pinhole pixels ``(..., 2)``.

        Inverts the distortion by fixed-point iteration in normalised coordinates (as OpenCV's
        ``undistortPoints``); NaN stays NaN. Exact to well under 0.01 px for this calibration's mild
        distortion (|k1| ~ 0.05) inside the image.
        """
        uv = np.asarray(pixels, np.float64)
        if not self.distortion.any():
            return uv.copy()
        fx, fy, cx, cy, s = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.K[0, 1]
        yd = (uv[..., 1] - cy) / fy
        xd = (uv[..., 0] - cx - s * yd) / fx
        target = np.stack([xd, yd], axis=-1)
        xy = target.copy()
        for _ in range(iterations):
            xy = xy + (target - self.distort_normalised(xy))
        return np.stack([fx * xy[..., 0] + s * xy[..., 1] + cx, fy * xy[..., 1] + cy], axis=-1)


def projection_matrices(cameras: list[PinholeCamera]) -> NDArray[np.float64]:
    """``(V, 3, 4)`` the cameras' projection matrices."""
    return np.stack([c.projection for c in cameras])


def _float_attr(element: ET.Element, name: str, where: str) -> float:
    value = element.get(name)
    if value is None:
        raise BundleBodyError(f"<{element.tag}> has no attribute {name!r}", where=where)
    try:
        out = float(value)
    except ValueError:
        raise BundleBodyError(f"<{element.tag}> attribute {name}={value!r} is not a number", where=where) from None
    if not np.isfinite(out):
        raise BundleBodyError(f"<{element.tag}> attribute {name}={value!r} is not finite", where=where)
    return out


def read_qualisys_calibration(path: str | os.PathLike[str]) -> dict[str, PinholeCamera]:
    """Read a Qualisys calibration (``.qca.txt`` XML) -> cameras by serial, in file order.

    Args:
        path: the XML file (``<calibration><cameras><camera serial=...>`` with ``fov_video``,
            ``transform`` and ``intrinsic`` children, as the Pose2Sim demos ship).

    Returns:
        ``{serial: PinholeCamera}`` (dicts keep the file's order). See the module docstring for how the
        fields are interpreted (1/64 px intrinsics, ``transform``: camera centre in mm and a y-up,
        z-backwards world-to-camera rotation).

    Raises:
        BundleBodyError: naming the file (and camera) when the file is unreadable, not XML, has no
            camera, or a camera lacks a field, has a non-numeric one or a non-rotation matrix.
    """
    where = str(path)
    try:
        root = ET.parse(path).getroot()
    except OSError as error:
        raise BundleBodyError(f"cannot read the calibration ({error.strerror or error})", where=where) from None
    except ET.ParseError as error:
        raise BundleBodyError(f"not a Qualisys XML calibration ({error})", where=where) from None
    cameras: dict[str, PinholeCamera] = {}
    for number, cam in enumerate(root.iter("camera")):
        serial = cam.get("serial") or f"camera{number + 1}"
        here = f"{where}: camera {serial}"
        parts = {}
        for tag in ("fov_video", "transform", "intrinsic"):
            child = cam.find(tag)
            if child is None:
                raise BundleBodyError(f"no <{tag}> element", where=here)
            parts[tag] = child
        fov = {k: _float_attr(parts["fov_video"], k, here) for k in ("left", "top", "right", "bottom")}
        tr, intr = parts["transform"], parts["intrinsic"]
        M = np.array([[_float_attr(tr, f"r{i}{j}", here) for j in (1, 2, 3)] for i in (1, 2, 3)])
        centre_mm = np.array([_float_attr(tr, k, here) for k in ("x", "y", "z")])
        if not np.allclose(M @ M.T, np.eye(3), atol=1e-4) or np.linalg.det(M) <= 0:
            raise BundleBodyError("<transform> r11..r33 is not a rotation matrix", where=here)
        fu = _float_attr(intr, "focalLengthU", here) / QUALISYS_SUBPIXELS
        fv = _float_attr(intr, "focalLengthV", here) / QUALISYS_SUBPIXELS
        cu = _float_attr(intr, "centerPointU", here) / QUALISYS_SUBPIXELS - fov["left"]
        cv = _float_attr(intr, "centerPointV", here) / QUALISYS_SUBPIXELS - fov["top"]
        skew = float(intr.get("skew", 0.0) or 0.0)
        if fu <= 0 or fv <= 0:
            raise BundleBodyError(f"focal lengths must be positive (got {fu:g}, {fv:g} px)", where=here)
        distortion = np.array([_float_attr(intr, k, here) if intr.get(k) is not None else 0.0
                               for k in ("radialDistortion1", "radialDistortion2", "radialDistortion3",
                                         "tangentalDistortion1", "tangentalDistortion2")])  # fmt: skip
        K = np.array([[fu, skew, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
        R = np.diag([1.0, -1.0, -1.0]) @ M  # the file's camera looks down -z with y up (see the module docstring)
        t = -R @ (centre_mm / 1000.0)
        size = (int(round(fov["right"] - fov["left"] + 1)), int(round(fov["bottom"] - fov["top"] + 1)))
        if serial in cameras:
            raise BundleBodyError(f"camera serial {serial!r} appears twice", where=where)
        cameras[serial] = PinholeCamera(serial, size, K, R, t, distortion)
    if not cameras:
        raise BundleBodyError("no <camera> element in the calibration", where=where)
    return cameras


# ---------------------------------------------------------------------------------------------------------
# Triangulation
# ---------------------------------------------------------------------------------------------------------


def _check_inputs(points2d: ArrayLike, confidences: ArrayLike, projections: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    x = np.asarray(points2d, np.float64)
    w = np.asarray(confidences, np.float64)
    P = np.asarray(projections, np.float64)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise ValueError(f"projections: must have shape (V, 3, 4), got {P.shape}")
    V = P.shape[0]
    if x.ndim != 3 or x.shape[0] != V or x.shape[2] != 2:
        raise ValueError(f"points2d: must have shape (V={V}, N, 2), got {x.shape}")
    if w.shape != x.shape[:2]:
        raise ValueError(f"confidences: must have shape {x.shape[:2]}, got {w.shape}")
    return x, w, P


def triangulate_dlt(points2d: ArrayLike, confidences: ArrayLike, projections: ArrayLike) -> NDArray[np.float64]:
    """Weighted linear triangulation of N points seen in V views.

    Each view ``v`` contributes the two rows ``x P_3 - P_1`` and ``y P_3 - P_2`` of the homogeneous system
    ``A X = 0``; each row is scaled to unit norm (so that the algebraic error is comparable across views
    and roughly proportional to the pixel error) and then multiplied by the view's weight. The solution is
    the right singular vector of the smallest singular value.

    Args:
        points2d: ``(V, N, 2)`` ideal (undistorted) pixels.
        confidences: ``(V, N)`` weights ``>= 0``; 0, NaN or a non-finite point excludes the observation.
        projections: ``(V, 3, 4)`` projection matrices (world metres -> pixels).

    Returns:
        ``(N, 3)`` world points (metres); NaN where fewer than two views have positive weight or the
        solution is at infinity.
    """
    x, w, P = _check_inputs(points2d, confidences, projections)
    V, N = w.shape
    good = np.isfinite(w) & (w > 0) & np.isfinite(x).all(-1)
    w = np.where(good, w, 0.0)
    x = np.where(good[..., None], x, 0.0)
    rows_x = x[..., 0, None] * P[:, None, 2] - P[:, None, 0]  # (V, N, 4)
    rows_y = x[..., 1, None] * P[:, None, 2] - P[:, None, 1]
    A = np.stack([rows_x, rows_y], axis=2)  # (V, N, 2, 4)
    norms = np.linalg.norm(A, axis=-1, keepdims=True)
    A = A / np.where(norms > 0, norms, 1.0) * w[..., None, None]
    A = A.transpose(1, 0, 2, 3).reshape(N, 2 * V, 4)
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1]  # (N, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:]
    bad = (good.sum(0) < 2) | (np.abs(Xh[:, 3]) < 1e-12) | ~np.isfinite(X).all(-1)
    X[bad] = np.nan
    return X


def reprojection_errors(points3d: ArrayLike, points2d: ArrayLike, projections: ArrayLike) -> NDArray[np.float64]:
    """``(V, N)`` pixel distance between each view's observation and the projection of ``points3d``
    ``(N, 3)``; NaN for missing inputs and for points at or behind a camera."""
    X = np.asarray(points3d, np.float64)
    x = np.asarray(points2d, np.float64)
    P = np.asarray(projections, np.float64)
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)  # (N, 4)
    proj = np.einsum("vij,nj->vni", P, Xh)  # (V, N, 3)
    z = proj[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = proj[..., :2] / z[..., None]
    err = np.linalg.norm(uv - x, axis=-1)
    return np.where(z > 0, err, np.nan)


class RobustTriangulation(NamedTuple):
    """What :func:`triangulate_robust` returns (N points, V views).

    Attributes:
        points: ``(N, 3)`` world metres; NaN where fewer than ``min_views`` views agree.
        error_px: ``(N,)`` mean reprojection error over the views used, px (NaN where ``points`` is).
        views: ``(N,)`` int, number of views used (0 where ``points`` is NaN).
        used: ``(V, N)`` bool, which views were used.
    """

    points: NDArray[np.float64]
    error_px: NDArray[np.float64]
    views: NDArray[np.int64]
    used: NDArray[np.bool_]


def triangulate_robust(
    points2d: ArrayLike,
    confidences: ArrayLike,
    projections: ArrayLike,
    *,
    min_confidence: float = 0.3,
    max_error_px: float = 20.0,
    min_views: int = 2,
) -> RobustTriangulation:
    """Triangulate each point from the largest subset of views that agree with each other.

    Observations with confidence below ``min_confidence`` (or non-finite) are dropped. Then, per point,
    every subset of the remaining views with at least ``min_views`` members is triangulated
    (:func:`triangulate_dlt`, confidence-weighted); a subset is *consistent* when the point lies in front
    of all its cameras and reprojects within ``max_error_px`` in every one of them. The point keeps the
    largest consistent subset (ties: the lowest mean reprojection error). This costs ``2^V`` DLT solves,
    vectorised over points: fine for the few views of a studio capture (V <= 10 or so).

    Args:
        points2d: ``(V, N, 2)`` ideal (undistorted) pixels.
        confidences: ``(V, N)`` detector confidences in [0, 1].
        projections: ``(V, 3, 4)``.
        min_confidence: observations below this are never used.
        max_error_px: largest reprojection error, px, any used view may have.
        min_views: fewest views a point may be triangulated from (>= 2).

    Returns:
        :class:`RobustTriangulation`.
    """
    x, w, P = _check_inputs(points2d, confidences, projections)
    if min_views < 2:
        raise ValueError(f"min_views: must be >= 2, got {min_views}")
    V, N = w.shape
    ok = np.isfinite(w) & (w >= min_confidence) & (w > 0) & np.isfinite(x).all(-1)
    best_points = np.full((N, 3), np.nan)
    best_err = np.full(N, np.inf)
    best_size = np.zeros(N, np.int64)
    best_used = np.zeros((V, N), bool)
    for size in range(V, min_views - 1, -1):
        for subset in itertools.combinations(range(V), size):
            idx = list(subset)
            has = ok[idx].all(0) & (best_size <= size)
            if not has.any():
                continue
            cols = np.flatnonzero(has)
            X = triangulate_dlt(x[idx][:, cols], w[idx][:, cols], P[idx])
            err = reprojection_errors(X, x[idx][:, cols], P[idx])  # (size, n); NaN behind a camera
            consistent = np.isfinite(X).all(-1) & np.isfinite(err).all(0) & (np.nan_to_num(err, nan=np.inf) <= max_error_px).all(0)
            mean = np.where(consistent, np.nanmean(np.where(np.isfinite(err), err, 0.0), axis=0), np.inf)
            better = consistent & ((best_size[cols] < size) | (mean < best_err[cols]))
            c = cols[better]
            best_points[c] = X[better]
            best_err[c] = mean[better]
            best_size[c] = size
            best_used[:, c] = False
            best_used[np.ix_(idx, c)] = True
    found = best_size >= min_views
    best_err[~found] = np.nan
    best_points[~found] = np.nan
    return RobustTriangulation(best_points, best_err, np.where(found, best_size, 0), best_used & found)
