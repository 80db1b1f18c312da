"""Camera maths: the solver's camera (weak perspective, optionally with perspective depth), and pinhole
projection (synthetic data).

Conventions: 3D points are in the camera frame (x right, y down, z forward, metres); 2D points are in
pixels, x right, y down. The camera of one frame is a ``(3,)`` vector ``[s, tx, ty]``: scale ``s`` in
px/m and image translation ``t = (tx, ty)`` in px. Weak perspective projects

    x = s * X[:2] + t

which is the paper's ``x = s Pi(R X) + u`` with the global rotation ``R`` already applied (it is the
body model's root rotation). With a focal length ``f`` (px) and principal point ``c`` the same three
numbers are a full pinhole camera: the root (``X = 0``) sits at depth ``Z0 = f / s`` and projects to
``t``, and a point ``X`` relative to it projects to

    x = c + (s * X[:2] + t - c) / (1 + s * X[2] / f)

(:func:`project`), the pinhole image of ``X + (Z0 (t - c) / f, Z0)``; as ``f -> inf`` it is weak
perspective again. So both models share the parameters, the initialisations and the camera terms. Every function is pure, batched over any leading dimensions (which
broadcast between arguments), and keeps the dtype and device of its inputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "default_focal",
    "fit_weak_perspective",
    "perspective_project",
    "project",
    "projection_jacobians",
    "resolve_focal",
    "weak_perspective_jacobians",
    "weak_perspective_project",
]


def _check_last(x: Tensor, name: str, size: int, rank: int, layout: str) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``x`` has at least ``rank`` dims and last dim ``size``."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {layout}, got {type(x).__name__}")
    if x.ndim < rank or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape {layout}, got {tuple(x.shape)}")


def _batch_shape(*named: tuple[str, torch.Size]) -> torch.Size:
    """Broadcast the leading (batch) shapes of several arguments, or raise ``ValueError`` naming them."""
    try:
        return torch.broadcast_shapes(*(shape for _, shape in named))
    except RuntimeError as error:
        desc = ", ".join(f"{name} {tuple(shape)}" for name, shape in named)
        raise ValueError(f"leading (batch) dimensions do not broadcast: {desc}") from error


def _check_points_and_camera(points: Tensor, camera: Tensor) -> None:
    _check_last(points, "points", 3, 2, "(..., K, 3)")
    _check_last(camera, "camera", 3, 1, "(..., 3)")
    _batch_shape(("points", points.shape[:-2]), ("camera", camera.shape[:-1]))


def weak_perspective_project(points: Tensor, camera: Tensor) -> Tensor:
    """Weak-perspective projection ``x = s * X[..., :2] + t``.

    Args:
        points: ``(..., K, 3)`` camera-frame points, metres.
        camera: ``(..., 3)`` ``[s (px/m), tx (px), ty (px)]``; its leading dims broadcast with ``points``'.

    Returns:
        ``(..., K, 2)`` image points, pixels.
    """
    _check_points_and_camera(points, camera)
    s = camera[..., None, 0:1]  # (..., 1, 1)
    t = camera[..., None, 1:3]  # (..., 1, 2)
    return s * points[..., :2] + t


def weak_perspective_jacobians(points: Tensor, camera: Tensor) -> tuple[Tensor, Tensor]:
    """Analytic Jacobians of :func:`weak_perspective_project`.

    Args:
        points: ``(..., K, 3)`` camera-frame points, metres.
        camera: ``(..., 3)`` ``[s, tx, ty]``.

    Returns:
        ``(d_points, d_camera)``, both ``(..., K, 2, 3)`` with the batch dims broadcast:
        ``d_points[..., k, i, j] = d x_k[i] / d X_k[j]`` (px/m; ``s`` on the first two diagonal entries,
        zero for depth) and ``d_camera[..., k, i, j] = d x_k[i] / d camera[j]`` (rows ``[X, 1, 0]`` and
        ``[Y, 0, 1]``).
    """
    _check_points_and_camera(points, camera)
    batch = _batch_shape(("points", points.shape[:-2]), ("camera", camera.shape[:-1]))
    k = points.shape[-2]
    s = camera[..., 0]
    zero = torch.zeros((), dtype=points.dtype, device=points.device).expand(*batch, k)
    one = torch.ones((), dtype=points.dtype, device=points.device).expand(*batch, k)
    s_k = s[..., None].expand(*batch, k)
    d_points = torch.stack((s_k, zero, zero, zero, s_k, zero), dim=-1).reshape(*batch, k, 2, 3)
    x = points[..., 0].expand(*batch, k)
    y = points[..., 1].expand(*batch, k)
    d_camera = torch.stack((x, one, zero, y, zero, one), dim=-1).reshape(*batch, k, 2, 3)
    return d_points, d_camera


def default_focal(image_size: tuple[float, float]) -> float:
    """The assumed focal length, px, when none is known: the image's longest side (a 53.13 degree field of
    view along it, a common phone or action-camera lens)."""
    return float(max(float(image_size[0]), float(image_size[1])))


def resolve_focal(focal: str | float | None, image_size: tuple[float, float]) -> float | None:
    """A focal-length option -> px or None (weak perspective).

    ``"auto"``: :func:`default_focal` (a wrong guess matters little, since perspective only changes the
    image of a body in proportion to its depth extent over its distance); ``"none"`` or None: weak
    perspective; a positive number, or its text: itself. Raises ``ValueError`` otherwise.
    """
    if focal is None or (isinstance(focal, str) and focal.strip().lower() == "none"):
        return None
    if isinstance(focal, str) and focal.strip().lower() == "auto":
        longest = default_focal(image_size)
        if not longest > 0:
            raise ValueError(f"focal 'auto' needs a positive image size, got {image_size}")
        return longest
    try:
        value = float(focal)
    except (TypeError, ValueError):
        raise ValueError(f"focal must be auto, none or a positive number of pixels, got {focal!r}") from None
    if not (value > 0 and value < float("inf")):
        raise ValueError(f"focal must be auto, none or a positive number of pixels, got {focal!r}")
    return value


MIN_DEPTH_RATIO = 0.1
""":func:`project` clamps a point's depth over the root's, ``1 + s X[2] / f``, at this (a point at or behind
the camera has no image; the body model's ~1 m extent never comes near it at a plausible depth)."""


def _check_perspective(points: Tensor, camera: Tensor, focal: float, principal: Tensor | None) -> None:
    _check_points_and_camera(points, camera)
    if principal is None or not focal > 0:
        raise ValueError(f"perspective projection needs a positive focal and a principal point, got {focal}, {principal}")


def _depth_ratio(points: Tensor, camera: Tensor, focal: float) -> Tensor:
    """``(..., K)`` ``1 + s Z / f``, clamped at :data:`MIN_DEPTH_RATIO`."""
    return (1.0 + camera[..., None, 0] * points[..., 2] / focal).clamp_min(MIN_DEPTH_RATIO)


def project(points: Tensor, camera: Tensor, focal: float | None = None, principal: Tensor | None = None) -> Tensor:
    """The solver's projection: weak perspective (``focal`` None) or perspective (module docstring).

    Args:
        points: ``(..., K, 3)`` camera-frame points relative to the root, metres.
        camera: ``(..., 3)`` ``[s (px/m), tx (px), ty (px)]``.
        focal: focal length, px, or None for weak perspective.
        principal: ``(2,)`` principal point, px (needed with ``focal``).

    Returns:
        ``(..., K, 2)`` image points, px.
    """
    if focal is None:
        return weak_perspective_project(points, camera)
    _check_perspective(points, camera, focal, principal)
    c = principal.to(points.dtype)
    u = camera[..., None, 0:1] * points[..., :2] + camera[..., None, 1:3] - c
    return c + u / _depth_ratio(points, camera, focal)[..., None]


def projection_jacobians(points: Tensor, camera: Tensor, focal: float | None = None, principal: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Analytic Jacobians of :func:`project`: ``(d_points, d_camera)``, both ``(..., K, 2, 3)``.

    With ``u = s X_xy + t - c`` and ``w = 1 + s Z / f``: ``dx/dX_xy = s / w``, ``dx/dZ = -s u / (f w^2)``,
    ``dx/ds = X_xy / w - Z u / (f w^2)``, ``dx/dt = 1 / w``. Where ``w`` is clamped the depth derivatives
    are those of the clamped value (zero).
    """
    if focal is None:
        return weak_perspective_jacobians(points, camera)
    _check_perspective(points, camera, focal, principal)
    batch = _batch_shape(("points", points.shape[:-2]), ("camera", camera.shape[:-1]))
    k = points.shape[-2]
    s = camera[..., None, 0].expand(*batch, k)  # (..., K)
    X = points.expand(*batch, k, 3)
    u = s[..., None] * X[..., :2] + camera[..., None, 1:3] - principal.to(points.dtype)  # (..., K, 2)
    raw = 1.0 + s * X[..., 2] / focal
    w = raw.clamp_min(MIN_DEPTH_RATIO)
    live = (raw > MIN_DEPTH_RATIO).to(points.dtype)
    dz = -u * (live * s / (focal * w * w))[..., None]  # (..., K, 2) d x / d Z
    ds_depth = -u * (live * X[..., 2] / (focal * w * w))[..., None]
    d_points = points.new_zeros(*batch, k, 2, 3)
    d_points[..., 0, 0] = s / w
    d_points[..., 1, 1] = s / w
    d_points[..., :, 2] = dz
    d_camera = points.new_zeros(*batch, k, 2, 3)
    d_camera[..., :, 0] = X[..., :2] / w[..., None] + ds_depth
    d_camera[..., 0, 1] = 1.0 / w
    d_camera[..., 1, 2] = 1.0 / w
    return d_points, d_camera


def fit_weak_perspective(
    points: Tensor,
    keypoints_2d: Tensor,
    weights: Tensor,
    *,
    default_scale: float | Tensor = 1.0,
    min_scale: float | Tensor | None = None,
) -> Tensor:
    """Closed-form weighted least-squares weak-perspective camera.

    Minimises ``sum_k w_k || s X_k[:2] + t - x_k ||^2`` over ``s`` and ``t``: with weighted centroids
    ``Xbar`` and ``xbar``, ``s = sum_k w_k <X_k - Xbar, x_k - xbar> / sum_k w_k ||X_k - Xbar||^2`` and
    ``t = xbar - s Xbar`` (both on the xy components of ``X``).

    Degenerate frames never give NaN or inf:

    * **All weights zero** (no detection): ``s = default_scale`` and ``t = 0``. There is no image
      evidence at all, so the result is only a placeholder; callers should replace it, e.g. from
      neighbouring frames (pass their scale as ``default_scale``).
    * **No spread** (a single weighted keypoint, or all weighted points at one xy): the scale is
      undetermined, so ``s = default_scale`` and ``t = xbar - s Xbar``, which puts the weighted centroid
      exactly on the detections.
    * **Non-positive or tiny scale** (mirrored or badly corrupted detections): ``s`` is clamped to
      ``min_scale`` (default ``1e-3 * default_scale``) and ``t = xbar - s Xbar``, the optimal
      translation for that fixed scale.

    Keypoints and points with zero weight are ignored completely, so non-finite values there (e.g. NaN
    for a missing detection) do not propagate.

    Args:
        points: ``(..., K, 3)`` camera-frame points, metres (only x and y are used).
        keypoints_2d: ``(..., K, 2)`` detections, pixels.
        weights: ``(..., K)`` non-negative confidences. The batch dims of the three arguments broadcast.
        default_scale: px/m, a float or a tensor broadcastable to the batch shape; used where the scale
            is undetermined (see above). Must be positive.
        min_scale: px/m, lower bound for ``s``; ``None`` means ``1e-3 * default_scale``.

    Returns:
        ``(..., 3)`` cameras ``[s, tx, ty]`` over the broadcast batch shape, ``s > 0``.

    Raises:
        ValueError: on bad shapes (naming the argument) or negative weights.
    """
    _check_last(points, "points", 3, 2, "(..., K, 3)")
    _check_last(keypoints_2d, "keypoints_2d", 2, 2, "(..., K, 2)")
    if not isinstance(weights, Tensor) or weights.ndim < 1:
        raise ValueError(f"weights must be a torch.Tensor of shape (..., K), got {getattr(weights, 'shape', weights)}")
    k = points.shape[-2]
    if keypoints_2d.shape[-2] != k or weights.shape[-1] != k:
        raise ValueError(
            f"points, keypoints_2d and weights must have the same K: got {tuple(points.shape)}, "
            f"{tuple(keypoints_2d.shape)}, {tuple(weights.shape)}"
        )
    batch = _batch_shape(
        ("points", points.shape[:-2]), ("keypoints_2d", keypoints_2d.shape[:-2]), ("weights", weights.shape[:-1])
    )
    if bool((weights < 0).any()):
        raise ValueError("weights must be non-negative")
    dtype, device = points.dtype, points.device
    default = torch.as_tensor(default_scale, dtype=dtype, device=device)
    if bool((default <= 0).any()) or not bool(torch.isfinite(default).all()):
        raise ValueError(f"default_scale must be positive and finite, got {default_scale}")
    floor = 1e-3 * default if min_scale is None else torch.as_tensor(min_scale, dtype=dtype, device=device)
    try:
        default = default.expand(batch)
    except RuntimeError as error:
        raise ValueError(f"default_scale must broadcast to the batch shape {tuple(batch)}") from error
    try:
        floor = floor.expand(batch)
    except RuntimeError as error:
        raise ValueError(f"min_scale must broadcast to the batch shape {tuple(batch)}") from error

    w = weights.to(dtype).expand(*batch, k)
    used = w > 0
    # Zero-weight entries are replaced by 0 before any product, so 0 * NaN never happens.
    p = torch.where(used[..., None], points[..., :2].expand(*batch, k, 2), 0)
    x = torch.where(used[..., None], keypoints_2d.to(dtype).expand(*batch, k, 2), 0)
    w = torch.where(used, w, 0)

    total = w.sum(-1)  # (...)
    has_weight = total > 0
    safe_total = torch.where(has_weight, total, 1)[..., None]
    p_bar = (w[..., None] * p).sum(-2) / safe_total  # (..., 2)
    x_bar = (w[..., None] * x).sum(-2) / safe_total
    # Centred sums: accurate even when the points sit far from the origin.
    dp = torch.where(used[..., None], p - p_bar[..., None, :], 0)
    dx = torch.where(used[..., None], x - x_bar[..., None, :], 0)
    spread = (w[..., None] * dp * dp).sum((-2, -1))
    cov = (w[..., None] * dp * dx).sum((-2, -1))
    # The spread is "zero" when it is at the rounding level of the uncentred second moment.
    moment = (w[..., None] * p * p).sum((-2, -1))
    eps = torch.finfo(dtype).eps
    has_spread = has_weight & (spread > 64 * eps * moment + torch.finfo(dtype).tiny)
    s = torch.where(has_spread, cov / torch.where(has_spread, spread, 1), default)
    s = torch.maximum(s, floor)
    t = torch.where(has_weight[..., None], x_bar - s[..., None] * p_bar, 0)
    return torch.cat((s[..., None], t), dim=-1)


def perspective_project(points: Tensor, focal: float | Tensor, principal: Tensor) -> Tensor:
    """Pinhole projection ``x = f * X[..., :2] / Z + c``.

    Args:
        points: ``(..., K, 3)`` camera-frame points, metres, with ``Z > 0`` (in front of the camera).
        focal: focal length in px: a float, a 0-d tensor, or a ``(..., 2)`` tensor ``[fx, fy]`` whose
            leading dims broadcast with ``points``'.
        principal: ``(..., 2)`` principal point ``[cx, cy]``, px (e.g. ``(2,)`` for one camera).

    Returns:
        ``(..., K, 2)`` image points, pixels.

    Raises:
        ValueError: on bad shapes (naming the argument) or any point with ``Z <= 0``.
    """
    _check_last(points, "points", 3, 2, "(..., K, 3)")
    _check_last(principal, "principal", 2, 1, "(..., 2)")
    f = torch.as_tensor(focal, dtype=points.dtype, device=points.device)
    if f.ndim == 0:
        f = f.expand(2)
    _check_last(f, "focal", 2, 1, "() or (..., 2)")
    _batch_shape(("points", points.shape[:-2]), ("focal", f.shape[:-1]), ("principal", principal.shape[:-1]))
    z = points[..., 2:3]
    if not bool((z > 0).all()):
        raise ValueError("points must all lie in front of the camera (Z > 0)")
    return f[..., None, :] * (points[..., :2] / z) + principal.to(points.dtype)[..., None, :]
