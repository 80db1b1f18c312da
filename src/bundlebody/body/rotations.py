"""Rotations: axis-angle (rotation vector) <-> matrix <-> 6D, batched over any leading dimensions.

Numerics: every function is exact (to float rounding) at and near zero angle and near pi; where a
closed form divides by the angle, a Taylor series is used below a small threshold instead, and the
branch is chosen with ``torch.where`` on safe inputs so gradients stay finite everywhere.
"""

from __future__ import annotations

import math

import torch

# Below this angle (radians) the closed forms lose digits to cancellation; Taylor series take over.
# At 1e-3 the first omitted series term is ~theta^4/6! ~ 1e-15, below float64 rounding.
_SMALL_ANGLE = 1e-3


def skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` vector -> ``(..., 3, 3)`` cross-product matrix ``[v]_x`` (``[v]_x u = v x u``)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), dim=-1).reshape(*v.shape[:-1], 3, 3)


def _angle_terms(rotvec: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Angle ``(...)`` and the coefficients a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3."""
    theta2 = (rotvec * rotvec).sum(-1)
    small = theta2 < _SMALL_ANGLE**2
    # Evaluate the closed form on a safe angle so that the unused branch never produces inf/nan gradients.
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    safe = safe2.sqrt()
    a = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(safe) / safe)
    # 1 - cos t = 2 sin^2(t / 2): the left side cancels catastrophically just above _SMALL_ANGLE (float32
    # loses ~1e-1 relative in b, i.e. ~3e-5 absolute in the right Jacobian); the right side does not.
    half_sinc = torch.sin(safe / 2) / (safe / 2)
    b = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, 0.5 * half_sinc * half_sinc)
    c = torch.where(small, 1 / 6 - theta2 / 120 + theta2**2 / 5040, (safe - torch.sin(safe)) / (safe2 * safe))
    return theta2, a, b, c


def rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` axis-angle, radians -> ``(..., 3, 3)`` rotation matrix (Rodrigues)."""
    _, a, b, _ = _angle_terms(rotvec)
    K = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def wrap_rotvec(rotvec: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> the rotation vector of the same rotation with angle at most pi.

    ``theta (1 - 2 pi k / |theta|)`` with ``k = round(|theta| / 2 pi)``: the same axis, the angle moved by
    whole turns. Vectors already within ``|theta| <= pi`` are returned unchanged.
    """
    angle = rotvec.norm(dim=-1, keepdim=True)
    turns = torch.round(angle / (2 * math.pi))
    wrapped = rotvec * (1 - 2 * math.pi * turns / angle.clamp_min(1e-300))
    return torch.where(angle > math.pi, wrapped, rotvec)


def so3_right_jacobian(rotvec: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> ``(..., 3, 3)`` right Jacobian: ``exp(v + d) = exp(v) exp(J_r(v) d)`` to first order.

    ``J_r(v) = I - b [v]_x + c [v]_x^2`` with b, c as in ``_angle_terms``.
    """
    _, _, b, c = _angle_terms(rotvec)
    K = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye - b[..., None, None] * K + c[..., None, None] * (K @ K)


def rotmat_to_rotvec(rotmat: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrix -> ``(..., 3)`` axis-angle with angle in [0, pi].

    Uses the quaternion route (Shepperd's method picks the best-conditioned component), which stays
    accurate near pi where the ``(R - R^T) / (2 sin t)`` formula breaks down.
    """
    q = rotmat_to_quat_xyzw(rotmat)
    return quat_xyzw_to_rotvec(q)


def rotmat_to_quat_xyzw(rotmat: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` -> ``(..., 4)`` unit quaternion ``[x, y, z, w]`` with ``w >= 0``."""
    m = rotmat
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate (unnormalised) quaternions, each well conditioned when its pivot is largest.
    cand = torch.stack(
        (
            torch.stack((1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]), -1),
            torch.stack((m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]), -1),
            torch.stack((m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]), -1),
            torch.stack((m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace), -1),
        ),
        dim=-2,
    )  # fmt: skip
    pivots = torch.stack((m00, m11, m22, trace), -1)
    best = pivots.argmax(-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def quat_xyzw_to_rotvec(quat: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` quaternion ``[x, y, z, w]`` (any sign, any norm > 0) -> ``(..., 3)`` axis-angle, angle in [0, pi]."""
    q = quat / quat.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., 3:] < 0, -q, q)
    xyz, w = q[..., :3], q[..., 3]
    s = xyz.norm(dim=-1)
    angle = 2 * torch.atan2(s, w)
    small = s < 1e-6
    # angle / s = 2 atan2(s, w) / s -> (2 / w) (1 - s^2 / (3 w^2)) as s -> 0 (then w -> 1).
    safe_s = torch.where(small, torch.ones_like(s), s)
    w_safe = torch.where(small, w, torch.ones_like(w))
    scale = torch.where(small, 2 / w_safe * (1 - s * s / (3 * w_safe * w_safe)), angle / safe_s)
    return xyz * scale[..., None]


def quat_xyzw_to_rotmat(quat: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` quaternion ``[x, y, z, w]`` -> ``(..., 3, 3)`` rotation matrix."""
    q = quat / quat.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)  # fmt: skip


def rotmat_to_sixd(rotmat: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` -> ``(..., 6)``: the first two columns (Zhou et al. 2019), column-major."""
    return torch.cat((rotmat[..., :, 0], rotmat[..., :, 1]), dim=-1)


def sixd_to_rotmat(sixd: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` -> ``(..., 3, 3)`` by Gram-Schmidt on the two columns (any non-degenerate input)."""
    a1, a2 = sixd[..., :3], sixd[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)
