"""Tests of bundlebody.body.rotations: conversions, numerics near 0 and pi, the right Jacobian, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bundlebody.body.rotations import (
    _SMALL_ANGLE,
    quat_xyzw_to_rotmat,
    quat_xyzw_to_rotvec,
    rotmat_to_quat_xyzw,
    rotmat_to_rotvec,
    rotmat_to_sixd,
    rotvec_to_rotmat,
    sixd_to_rotmat,
    skew,
    so3_right_jacobian,
    wrap_rotvec,
)

DTYPES = (torch.float32, torch.float64)
BATCH_SHAPES = ((), (5,), (2, 3))
# Rotation-vector round trips: float64 recovers the vector to ~1e-15; float32 to a few ulps of pi.
TOL = {torch.float32: dict(atol=2e-6, rtol=1e-5), torch.float64: dict(atol=1e-12, rtol=1e-10)}
# Angles where the closed forms and the Taylor branches meet or break down.
SPECIAL_ANGLES = (0.0, 1e-8, 1e-4, 0.999 * _SMALL_ANGLE, 1.001 * _SMALL_ANGLE, 0.5, 2.0, 3.0, math.pi - 1e-6)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _axes(n: int, dtype: torch.dtype, seed: int = 0) -> torch.Tensor:
    a = torch.randn(n, 3, generator=_gen(seed), dtype=torch.float64)
    return torch.nn.functional.normalize(a, dim=-1).to(dtype)


def _rotvecs(n: int, dtype: torch.dtype, max_angle: float = math.pi - 1e-2, seed: int = 0) -> torch.Tensor:
    """Random rotation vectors with angles uniform in (0, max_angle)."""
    angles = torch.rand(n, 1, generator=_gen(seed + 1), dtype=torch.float64) * max_angle
    return (_axes(n, torch.float64, seed) * angles).to(dtype)


def _scipy_rotmat(rotvec: torch.Tensor) -> np.ndarray:
    return Rotation.from_rotvec(rotvec.double().reshape(-1, 3).numpy()).as_matrix()


# ---------------------------------------------------------------------------------------------- skew


@pytest.mark.parametrize("dtype", DTYPES)
def test_skew_is_cross_product(dtype: torch.dtype) -> None:
    v = torch.randn(7, 3, generator=_gen(1), dtype=dtype)
    u = torch.randn(7, 3, generator=_gen(2), dtype=dtype)
    K = skew(v)
    torch.testing.assert_close((K @ u[..., None])[..., 0], torch.linalg.cross(v, u, dim=-1))
    torch.testing.assert_close(K.transpose(-1, -2), -K)


# ------------------------------------------------------------------------------------ rotvec <-> rotmat


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotvec_to_rotmat_matches_scipy(dtype: torch.dtype) -> None:
    # Angles beyond pi too: Rodrigues is valid for any angle.
    v = _rotvecs(64, dtype, max_angle=3 * math.pi)
    R = rotvec_to_rotmat(v)
    assert R.dtype == dtype
    atol = 1e-6 if dtype == torch.float32 else 1e-14
    np.testing.assert_allclose(R.double().numpy(), _scipy_rotmat(v), atol=atol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotvec_to_rotmat_special_angles_match_scipy(dtype: torch.dtype) -> None:
    axes = _axes(4, torch.float64)
    angles = torch.tensor(SPECIAL_ANGLES + (math.pi,), dtype=torch.float64)
    v = (axes[:, None, :] * angles[None, :, None]).to(dtype)
    atol = 1e-6 if dtype == torch.float32 else 1e-15
    np.testing.assert_allclose(rotvec_to_rotmat(v).double().numpy().reshape(-1, 3, 3), _scipy_rotmat(v), atol=atol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotvec_to_rotmat_orthonormal_det_one(dtype: torch.dtype) -> None:
    v = torch.cat((_rotvecs(64, dtype, max_angle=4 * math.pi), _rotvecs(16, dtype, max_angle=1e-3, seed=3)))
    R = rotvec_to_rotmat(v)
    eye = torch.eye(3, dtype=dtype).expand_as(R)
    atol = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[0], dtype=dtype), atol=atol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotvec_to_rotmat_zero_and_tiny_angles(dtype: torch.dtype) -> None:
    zero = torch.zeros(3, dtype=dtype)
    assert torch.equal(rotvec_to_rotmat(zero), torch.eye(3, dtype=dtype))
    # To first order R = I + [v]_x; the antisymmetric part must be exact to relative rounding at 1e-8.
    v = (_axes(5, torch.float64) * 1e-8).to(dtype)
    R = rotvec_to_rotmat(v)
    antisym = (R - R.transpose(-1, -2)) / 2
    torch.testing.assert_close(antisym, skew(v), atol=0, rtol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotvec_round_trip_random(dtype: torch.dtype) -> None:
    v = _rotvecs(256, dtype)
    torch.testing.assert_close(rotmat_to_rotvec(rotvec_to_rotmat(v)), v, **TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("angle", SPECIAL_ANGLES)
def test_rotvec_round_trip_special_angles(dtype: torch.dtype, angle: float) -> None:
    v = (_axes(8, torch.float64, seed=5) * angle).to(dtype)
    back = rotmat_to_rotvec(rotvec_to_rotmat(v))
    assert torch.isfinite(back).all()
    if angle < 1e-3:
        # Small vectors must come back to *relative* precision, not merely to an absolute tolerance.
        rtol = 1e-6 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(back, v, atol=0, rtol=rtol)
    else:
        torch.testing.assert_close(back, v, **TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotvec_round_trip_exactly_pi(dtype: torch.dtype) -> None:
    # At pi the axis sign is ambiguous (v and -v are the same rotation): compare matrices and angle.
    axes = torch.cat((torch.eye(3, dtype=torch.float64), -torch.eye(3, dtype=torch.float64), _axes(16, torch.float64)))
    v = (axes * math.pi).to(dtype)
    R = rotvec_to_rotmat(v)
    back = rotmat_to_rotvec(R)
    atol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(back.norm(dim=-1), torch.full((v.shape[0],), math.pi, dtype=dtype), atol=atol, rtol=0)
    torch.testing.assert_close(rotvec_to_rotmat(back), R, atol=atol, rtol=0)
    # And the recovered axis is parallel to the original one, up to sign.
    cos = (back * v).sum(-1).abs() / (back.norm(dim=-1) * v.norm(dim=-1))
    torch.testing.assert_close(cos, torch.ones_like(cos), atol=atol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotmat_to_rotvec_wraps_large_angles_into_zero_pi(dtype: torch.dtype) -> None:
    v = _rotvecs(64, dtype, max_angle=4 * math.pi, seed=7)
    R = rotvec_to_rotmat(v)
    back = rotmat_to_rotvec(R)
    assert (back.norm(dim=-1) <= math.pi + 1e-5).all()
    atol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(rotvec_to_rotmat(back), R, atol=atol, rtol=0)


# ------------------------------------------------------------------------------------------ quaternions


def _pivot_rotmats(dtype: torch.dtype) -> torch.Tensor:
    """Rotations that make each of Shepperd's four pivots (m00, m11, m22, trace) the largest one."""
    vs = [
        [0.0, 0.0, 0.0], [0.3, -0.2, 0.1],  # trace
        [math.pi, 0, 0], [2.9, 0.3, -0.2],  # m00
        [0, math.pi, 0], [0.2, -2.9, 0.3],  # m11
        [0, 0, math.pi], [-0.3, 0.2, 2.9],  # m22
    ]  # fmt: skip
    return rotvec_to_rotmat(torch.tensor(vs, dtype=torch.float64)).to(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotmat_to_quat_matches_scipy_on_every_pivot(dtype: torch.dtype) -> None:
    R = torch.cat((_pivot_rotmats(dtype), rotvec_to_rotmat(_rotvecs(64, torch.float64)).to(dtype)))
    pivots = torch.stack((R[:, 0, 0], R[:, 1, 1], R[:, 2, 2], R.diagonal(dim1=-2, dim2=-1).sum(-1)), -1)
    assert set(pivots.argmax(-1).tolist()) == {0, 1, 2, 3}
    q = rotmat_to_quat_xyzw(R)
    assert (q[..., 3] >= 0).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(R.shape[0], dtype=dtype))
    ref = Rotation.from_matrix(R.double().numpy()).as_quat()  # scipy is also [x, y, z, w]
    # q and -q are the same rotation (both signs occur at w = 0).
    dots = np.abs((q.double().numpy() * ref).sum(-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-6 if dtype == torch.float32 else 1e-13)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_to_rotmat_matches_scipy_and_ignores_norm(dtype: torch.dtype) -> None:
    q = torch.randn(32, 4, generator=_gen(4), dtype=dtype)
    R = quat_xyzw_to_rotmat(q)
    ref = Rotation.from_quat(q.double().numpy()).as_matrix()  # scipy normalises too
    atol = 1e-6 if dtype == torch.float32 else 1e-14
    np.testing.assert_allclose(R.double().numpy(), ref, atol=atol, rtol=0)
    torch.testing.assert_close(quat_xyzw_to_rotmat(-2.5 * q), R)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_round_trips(dtype: torch.dtype) -> None:
    R = torch.cat((_pivot_rotmats(dtype), rotvec_to_rotmat(_rotvecs(64, dtype, seed=9))))
    atol = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(quat_xyzw_to_rotmat(rotmat_to_quat_xyzw(R)), R, atol=atol, rtol=0)
    v = _rotvecs(64, dtype, seed=10)
    q = rotmat_to_quat_xyzw(rotvec_to_rotmat(v))
    torch.testing.assert_close(quat_xyzw_to_rotvec(q), v, **TOL[dtype])
    # Any sign and any positive norm give the same rotation vector.
    torch.testing.assert_close(quat_xyzw_to_rotvec(-3.0 * q), v, **TOL[dtype])
    torch.testing.assert_close(quat_xyzw_to_rotvec(0.01 * q), v, **TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_to_rotvec_small_and_identity(dtype: torch.dtype) -> None:
    assert torch.equal(quat_xyzw_to_rotvec(torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype)), torch.zeros(3, dtype=dtype))
    assert torch.equal(quat_xyzw_to_rotvec(torch.tensor([0.0, 0.0, 0.0, -2.0], dtype=dtype)), torch.zeros(3, dtype=dtype))
    # Half-angle sin of 1e-7 is below the series threshold (1e-6): the rotation vector is ~2 xyz.
    xyz = torch.tensor([1e-7, -2e-7, 3e-8], dtype=torch.float64)
    q = torch.cat((xyz, torch.sqrt(1 - xyz.square().sum())[None])).to(dtype)
    expected = Rotation.from_quat(q.double().numpy()).as_rotvec()
    np.testing.assert_allclose(quat_xyzw_to_rotvec(q).double().numpy(), expected, rtol=1e-6, atol=0)


# ------------------------------------------------------------------------------------------------- 6D


@pytest.mark.parametrize("dtype", DTYPES)
def test_sixd_round_trip(dtype: torch.dtype) -> None:
    R = torch.cat((_pivot_rotmats(dtype), rotvec_to_rotmat(_rotvecs(64, dtype, seed=11))))
    sixd = rotmat_to_sixd(R)
    assert sixd.shape == (R.shape[0], 6)
    torch.testing.assert_close(sixd[:, :3], R[:, :, 0])
    torch.testing.assert_close(sixd[:, 3:], R[:, :, 1])
    atol = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(sixd_to_rotmat(sixd), R, atol=atol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sixd_gram_schmidt(dtype: torch.dtype) -> None:
    a = torch.randn(32, 6, generator=_gen(12), dtype=dtype)
    R = sixd_to_rotmat(a)
    atol = 1e-6 if dtype == torch.float32 else 1e-14
    eye = torch.eye(3, dtype=dtype).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(32, dtype=dtype), atol=atol, rtol=0)
    a1, a2 = a[:, :3], a[:, 3:]
    # First column is a1 normalised; the second lies in span(a1, a2) on a2's side of a1.
    torch.testing.assert_close(R[:, :, 0], a1 / a1.norm(dim=-1, keepdim=True))
    normal = torch.linalg.cross(a1, a2, dim=-1)
    torch.testing.assert_close((R[:, :, 1] * normal).sum(-1), torch.zeros(32, dtype=dtype), atol=10 * atol, rtol=0)
    assert ((R[:, :, 1] * a2).sum(-1) > 0).all()
    # Invariant to positive scaling of either column.
    scaled = torch.cat((3.0 * a1, 0.2 * a2), dim=-1)
    torch.testing.assert_close(sixd_to_rotmat(scaled), R, atol=10 * atol, rtol=0)


# -------------------------------------------------------------------------------------- right Jacobian


_JACOBIAN_POINTS = (
    [0.0, 0.0, 0.0],
    [1e-8, -2e-8, 5e-9],
    [1e-4, 2e-4, -1e-4],
    [5e-4, -6e-4, 3e-4],  # just below the Taylor threshold (|v| ~ 8.4e-4)
    [8e-4, -6e-4, 3e-4],  # just above it (|v| ~ 1.04e-3)
    [0.3, -0.5, 0.2],
    [1.2, 0.4, -2.0],
    [2.9, 0.5, -0.3],
)


@pytest.mark.parametrize("v", _JACOBIAN_POINTS)
def test_right_jacobian_matches_finite_differences(v: list[float]) -> None:
    # Columns of J_r(v) are d/dh log(exp(v)^T exp(v + h e_j)) at h = 0; central differences in float64.
    vt = torch.tensor(v, dtype=torch.float64)
    R0t = rotvec_to_rotmat(vt).T
    h = 1e-6
    steps = h * torch.eye(3, dtype=torch.float64)
    plus = rotmat_to_rotvec(R0t @ rotvec_to_rotmat(vt + steps))
    minus = rotmat_to_rotvec(R0t @ rotvec_to_rotmat(vt - steps))
    numeric = ((plus - minus) / (2 * h)).T  # column j from step j
    torch.testing.assert_close(so3_right_jacobian(vt), numeric, atol=1e-8, rtol=0)


@pytest.mark.parametrize("v", _JACOBIAN_POINTS)
def test_right_jacobian_first_order_property(v: list[float]) -> None:
    # exp(v + d) = exp(v) exp(J_r d) + O(|d|^2): with |d| = 1e-5 the remainder is ~1e-10.
    vt = torch.tensor(v, dtype=torch.float64)
    d = 1e-5 * torch.tensor([0.3, -0.8, 0.5], dtype=torch.float64)
    lhs = rotvec_to_rotmat(vt + d)
    rhs = rotvec_to_rotmat(vt) @ rotvec_to_rotmat(so3_right_jacobian(vt) @ d)
    torch.testing.assert_close(lhs, rhs, atol=1e-9, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_right_jacobian_identities(dtype: torch.dtype) -> None:
    v = torch.cat((_rotvecs(32, dtype, seed=13), torch.zeros(1, 3, dtype=dtype)))
    J = so3_right_jacobian(v)
    R = rotvec_to_rotmat(v)
    atol = 1e-6 if dtype == torch.float32 else 1e-14
    assert torch.equal(J[-1], torch.eye(3, dtype=dtype))
    # J_r(v) v = v; J_r(-v) = J_r(v)^T (= J_l(v)); and J_l = R J_r.
    torch.testing.assert_close((J @ v[..., None])[..., 0], v, atol=atol, rtol=0)
    torch.testing.assert_close(so3_right_jacobian(-v), J.transpose(-1, -2), atol=atol, rtol=0)
    torch.testing.assert_close(R @ J, J.transpose(-1, -2), atol=atol, rtol=0)


def test_right_jacobian_float32_accuracy_across_the_taylor_threshold() -> None:
    # Regression: (1 - cos t) / t^2 cancels catastrophically just above the threshold; float32 must still
    # agree with float64 to a few ulps at every angle (it was off by ~3e-5 at t = 1.01e-3).
    angles = torch.tensor([0.5e-3, 0.99e-3, 1.01e-3, 1.5e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0], dtype=torch.float64)
    v = (_axes(16, torch.float64, seed=14)[:, None, :] * angles[None, :, None]).reshape(-1, 3)
    v32 = v.float()
    J32 = so3_right_jacobian(v32).double()
    J64 = so3_right_jacobian(v32.double())
    torch.testing.assert_close(J32, J64, atol=3e-7, rtol=0)


def test_angle_terms_continuous_at_threshold_float64() -> None:
    axis = _axes(1, torch.float64, seed=15)[0]
    below = axis * _SMALL_ANGLE * (1 - 1e-12)
    above = axis * _SMALL_ANGLE * (1 + 1e-12)
    torch.testing.assert_close(rotvec_to_rotmat(below), rotvec_to_rotmat(above), atol=1e-14, rtol=0)
    torch.testing.assert_close(so3_right_jacobian(below), so3_right_jacobian(above), atol=1e-14, rtol=0)


# ------------------------------------------------------------------------------------------- gradients


def _gradcheck_inputs() -> torch.Tensor:
    # Random angles plus a small one (Taylor branch), all away from the branch switch and from pi.
    v = torch.cat((_rotvecs(6, torch.float64, max_angle=2.5, seed=16), torch.tensor([[1e-4, -3e-4, 2e-4]], dtype=torch.float64)))
    return v.clone().requires_grad_(True)


def test_gradcheck_rotvec_to_rotmat() -> None:
    assert torch.autograd.gradcheck(rotvec_to_rotmat, (_gradcheck_inputs(),))
    assert torch.autograd.gradgradcheck(rotvec_to_rotmat, (_gradcheck_inputs(),))


def test_gradcheck_so3_right_jacobian() -> None:
    assert torch.autograd.gradcheck(so3_right_jacobian, (_gradcheck_inputs(),))


def test_gradcheck_rotmat_to_rotvec() -> None:
    R = torch.cat((rotvec_to_rotmat(_gradcheck_inputs().detach()), _pivot_rotmats(torch.float64)[[1, 3, 5, 7]]))
    assert torch.autograd.gradcheck(rotmat_to_rotvec, (R.clone().requires_grad_(True),))


def test_gradcheck_quaternion_functions() -> None:
    q = torch.randn(8, 4, generator=_gen(17), dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(quat_xyzw_to_rotmat, (q,))
    assert torch.autograd.gradcheck(quat_xyzw_to_rotvec, (q,))
    R = rotvec_to_rotmat(_gradcheck_inputs().detach()).requires_grad_(True)
    assert torch.autograd.gradcheck(rotmat_to_quat_xyzw, (R,))


def test_gradcheck_sixd_to_rotmat() -> None:
    a = torch.randn(8, 6, generator=_gen(18), dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(sixd_to_rotmat, (a,))


def test_gradcheck_at_exactly_zero() -> None:
    zero = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rotvec_to_rotmat, (zero,))
    assert torch.autograd.gradcheck(so3_right_jacobian, (zero,))


def test_gradients_at_exactly_zero_rotation_are_finite_and_correct() -> None:
    zero = torch.zeros(3, dtype=torch.float64)
    # dR/dv_j at 0 is [e_j]_x.
    dR = torch.autograd.functional.jacobian(rotvec_to_rotmat, zero)  # (3, 3, 3)
    torch.testing.assert_close(dR.permute(2, 0, 1), skew(torch.eye(3, dtype=torch.float64)))
    dJ = torch.autograd.functional.jacobian(so3_right_jacobian, zero)
    torch.testing.assert_close(dJ.permute(2, 0, 1), -0.5 * skew(torch.eye(3, dtype=torch.float64)))
    # log(exp(v)) = v, so its derivative at 0 is the identity, through the whole quaternion route.
    d_round = torch.autograd.functional.jacobian(lambda v: rotmat_to_rotvec(rotvec_to_rotmat(v)), zero)
    torch.testing.assert_close(d_round, torch.eye(3, dtype=torch.float64))
    for dtype in DTYPES:
        for fn in (rotvec_to_rotmat, so3_right_jacobian, lambda v: rotmat_to_rotvec(rotvec_to_rotmat(v))):
            v = torch.zeros(4, 3, dtype=dtype, requires_grad=True)
            fn(v).square().sum().backward()
            assert v.grad is not None and torch.isfinite(v.grad).all()
        R = torch.eye(3, dtype=dtype).repeat(4, 1, 1).requires_grad_(True)
        rotmat_to_rotvec(R).sum().backward()
        assert R.grad is not None and torch.isfinite(R.grad).all()


# ---------------------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_shapes_and_dtypes(batch: tuple[int, ...], dtype: torch.dtype) -> None:
    n = int(np.prod(batch)) if batch else 1
    v = _rotvecs(n, dtype, seed=19).reshape(*batch, 3)
    R = rotvec_to_rotmat(v)
    outputs = {
        "skew": (skew(v), (*batch, 3, 3)),
        "rotvec_to_rotmat": (R, (*batch, 3, 3)),
        "so3_right_jacobian": (so3_right_jacobian(v), (*batch, 3, 3)),
        "rotmat_to_rotvec": (rotmat_to_rotvec(R), (*batch, 3)),
        "rotmat_to_quat_xyzw": (rotmat_to_quat_xyzw(R), (*batch, 4)),
        "quat_xyzw_to_rotvec": (quat_xyzw_to_rotvec(rotmat_to_quat_xyzw(R)), (*batch, 3)),
        "quat_xyzw_to_rotmat": (quat_xyzw_to_rotmat(rotmat_to_quat_xyzw(R)), (*batch, 3, 3)),
        "rotmat_to_sixd": (rotmat_to_sixd(R), (*batch, 6)),
        "sixd_to_rotmat": (sixd_to_rotmat(rotmat_to_sixd(R)), (*batch, 3, 3)),
    }
    for name, (out, shape) in outputs.items():
        assert out.shape == shape, name
        assert out.dtype == dtype, name
    # Batched results equal the per-element ones.
    flat = rotvec_to_rotmat(v.reshape(-1, 3))
    torch.testing.assert_close(R.reshape(-1, 3, 3), flat)
    torch.testing.assert_close(rotmat_to_rotvec(R), v, **TOL[dtype])


def test_wrap_rotvec_keeps_the_rotation_within_one_turn() -> None:
    g = torch.Generator().manual_seed(3)
    axes = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=torch.float64), dim=-1)
    angles = torch.linspace(0.0, 9 * math.pi, 200, dtype=torch.float64)
    v = axes * angles[:, None]
    w = wrap_rotvec(v)
    assert (w.norm(dim=-1) <= math.pi + 1e-12).all()
    torch.testing.assert_close(rotvec_to_rotmat(w), rotvec_to_rotmat(v), rtol=0, atol=1e-12)
    inside = angles <= math.pi
    assert torch.equal(w[inside], v[inside])  # already within a turn: untouched
    # the same axis (or its opposite, for angles between pi and 2 pi mod 2 pi)
    cross = torch.linalg.cross(w[~inside], axes[~inside])
    assert cross.norm(dim=-1).max() < 1e-9
    assert torch.equal(wrap_rotvec(torch.zeros(2, 3, dtype=torch.float64)), torch.zeros(2, 3, dtype=torch.float64))
