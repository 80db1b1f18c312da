"""Tests of bundlebody.camera: weak-perspective projection, its Jacobians and fit, pinhole projection."""

from __future__ import annotations

import pytest
import torch

from bundlebody.camera import (
    fit_weak_perspective,
    perspective_project,
    weak_perspective_jacobians,
    weak_perspective_project,
)

DTYPES = (torch.float32, torch.float64)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _body_points(*shape: int, dtype: torch.dtype = torch.float64, seed: int = 0) -> torch.Tensor:
    """Body-sized point clouds ``(*shape, 3)``: ~0.5 m spread around a root at the origin."""
    return 0.5 * torch.randn(*shape, 3, generator=_gen(seed), dtype=torch.float64).to(dtype)


def _cameras(*batch: int, dtype: torch.dtype = torch.float64, seed: int = 1) -> torch.Tensor:
    g = _gen(seed)
    s = 300 + 400 * torch.rand(*batch, 1, generator=g, dtype=torch.float64)
    t = 500 + 200 * torch.randn(*batch, 2, generator=g, dtype=torch.float64)
    return torch.cat((s, t), -1).to(dtype)


# ------------------------------------------------------------------------------------------ projection


@pytest.mark.parametrize("dtype", DTYPES)
def test_weak_perspective_project_by_hand(dtype: torch.dtype) -> None:
    points = torch.tensor([[0.0, 0.0, 3.0], [0.1, -0.2, 2.0], [-1.0, 0.5, 10.0]], dtype=dtype)
    camera = torch.tensor([500.0, 320.0, 240.0], dtype=dtype)
    expected = torch.tensor([[320.0, 240.0], [370.0, 140.0], [-180.0, 490.0]], dtype=dtype)
    out = weak_perspective_project(points, camera)
    assert out.dtype == dtype
    torch.testing.assert_close(out, expected)


def test_weak_perspective_project_batches_and_broadcasts() -> None:
    points = _body_points(4, 5, 17)  # (T, P, K, 3)
    cameras = _cameras(4, 5)
    out = weak_perspective_project(points, cameras)
    assert out.shape == (4, 5, 17, 2)
    for i in range(4):
        for j in range(5):
            s, t = cameras[i, j, 0], cameras[i, j, 1:]
            torch.testing.assert_close(out[i, j], s * points[i, j, :, :2] + t)
    # One set of points against many cameras, and one camera against many frames.
    assert weak_perspective_project(points[0, 0], cameras).shape == (4, 5, 17, 2)
    assert weak_perspective_project(points, cameras[0, 0]).shape == (4, 5, 17, 2)
    shared = weak_perspective_project(points[0, 0], cameras)[2, 3]
    torch.testing.assert_close(shared, cameras[2, 3, 0] * points[0, 0, :, :2] + cameras[2, 3, 1:])


def test_weak_perspective_ignores_depth() -> None:
    points = _body_points(17)
    moved = points.clone()
    moved[:, 2] += 7.0
    camera = _cameras()
    torch.testing.assert_close(weak_perspective_project(moved, camera), weak_perspective_project(points, camera))


# ------------------------------------------------------------------------------------------- Jacobians


@pytest.mark.parametrize("batch", ((), (3,), (2, 4)))
def test_jacobians_match_autograd(batch: tuple[int, ...]) -> None:
    points = _body_points(*batch, 6, seed=2)
    camera = _cameras(*batch, seed=3)
    d_points, d_camera = weak_perspective_jacobians(points, camera)
    assert d_points.shape == (*batch, 6, 2, 3)
    assert d_camera.shape == (*batch, 6, 2, 3)
    jac_p, jac_c = torch.autograd.functional.jacobian(weak_perspective_project, (points, camera))
    # jac_p: (*batch, K, 2, *batch, K, 3); keep the block-diagonal over batch and keypoints.
    n = int(torch.tensor(batch).prod()) if batch else 1
    jac_p = jac_p.reshape(n, 6, 2, n, 6, 3)
    jac_c = jac_c.reshape(n, 6, 2, n, 3)
    idx = torch.arange(n)
    kdx = torch.arange(6)
    block_p = jac_p[idx[:, None], kdx[None, :], :, idx[:, None], kdx[None, :], :]  # (n, K, 2, 3)
    block_c = jac_c[idx, :, :, idx, :]  # (n, K, 2, 3)
    torch.testing.assert_close(d_points.reshape(n, 6, 2, 3), block_p)
    torch.testing.assert_close(d_camera.reshape(n, 6, 2, 3), block_c)
    # Nothing couples different frames or keypoints.
    off = jac_p.clone()
    off[idx[:, None], kdx[None, :], :, idx[:, None], kdx[None, :], :] = 0
    assert torch.count_nonzero(off) == 0


def test_jacobians_by_hand() -> None:
    points = torch.tensor([[0.1, -0.2, 2.0]], dtype=torch.float64)
    camera = torch.tensor([500.0, 3.0, 4.0], dtype=torch.float64)
    d_points, d_camera = weak_perspective_jacobians(points, camera)
    torch.testing.assert_close(d_points[0], torch.tensor([[500.0, 0, 0], [0, 500.0, 0]], dtype=torch.float64))
    torch.testing.assert_close(d_camera[0], torch.tensor([[0.1, 1, 0], [-0.2, 0, 1]], dtype=torch.float64))


def test_jacobians_broadcast_batch_dims() -> None:
    points = _body_points(5, seed=4)  # one point set
    camera = _cameras(3, seed=5)  # three cameras
    d_points, d_camera = weak_perspective_jacobians(points, camera)
    assert d_points.shape == (3, 5, 2, 3) and d_camera.shape == (3, 5, 2, 3)
    torch.testing.assert_close(d_camera[1, :, :, 0], points[:, :2])


def test_gradcheck_weak_perspective_project() -> None:
    points = _body_points(2, 5, seed=6).requires_grad_(True)
    camera = _cameras(2, seed=7).requires_grad_(True)
    assert torch.autograd.gradcheck(weak_perspective_project, (points, camera))
    assert torch.autograd.gradcheck(lambda p, c: weak_perspective_jacobians(p, c)[1], (points, camera))


# ------------------------------------------------------------------------------------------------- fit


@pytest.mark.parametrize("dtype", DTYPES)
def test_fit_recovers_known_camera_exactly(dtype: torch.dtype) -> None:
    points = _body_points(6, 17, dtype=dtype, seed=8)
    camera = _cameras(6, dtype=dtype, seed=9)
    keypoints = weak_perspective_project(points, camera)
    weights = torch.rand(6, 17, generator=_gen(10), dtype=torch.float64).to(dtype)
    weights[0, 3:] = 0  # only three keypoints seen
    fitted = fit_weak_perspective(points, keypoints, weights)
    assert fitted.shape == (6, 3) and fitted.dtype == dtype
    tol = dict(atol=1e-3, rtol=1e-5) if dtype == torch.float32 else dict(atol=1e-9, rtol=1e-12)
    torch.testing.assert_close(fitted, camera, **tol)


def test_fit_is_weighted_least_squares() -> None:
    # With noisy data the fit must be the stationary point of the weighted objective.
    points = _body_points(17, seed=11)
    keypoints = weak_perspective_project(points, _cameras(seed=12)) + 5 * torch.randn(17, 2, generator=_gen(13), dtype=torch.float64)
    weights = torch.rand(17, generator=_gen(14), dtype=torch.float64)
    camera = fit_weak_perspective(points, keypoints, weights).requires_grad_(True)
    energy = (weights[:, None] * (weak_perspective_project(points, camera) - keypoints).square()).sum()
    (grad,) = torch.autograd.grad(energy, camera)
    torch.testing.assert_close(grad, torch.zeros(3, dtype=torch.float64), atol=1e-7, rtol=0)
    # And scaling all weights changes nothing.
    torch.testing.assert_close(fit_weak_perspective(points, keypoints, 7.0 * weights), camera.detach())


def test_fit_far_from_origin_is_accurate() -> None:
    # Centred sums: a body 100 m to the side still fits exactly.
    points = _body_points(17, seed=15) + torch.tensor([100.0, -50.0, 0.0], dtype=torch.float64)
    camera = torch.tensor([400.0, -4e4, 2e4], dtype=torch.float64)
    fitted = fit_weak_perspective(points, weak_perspective_project(points, camera), torch.ones(17, dtype=torch.float64))
    torch.testing.assert_close(fitted, camera, atol=1e-8, rtol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_fit_all_zero_weights_gives_documented_fallback(dtype: torch.dtype) -> None:
    points = _body_points(3, 17, dtype=dtype, seed=16)
    keypoints = torch.full((3, 17, 2), float("nan"), dtype=dtype)  # missing detections may be NaN
    weights = torch.zeros(3, 17, dtype=dtype)
    fitted = fit_weak_perspective(points, keypoints, weights, default_scale=450.0)
    assert torch.isfinite(fitted).all()
    torch.testing.assert_close(fitted, torch.tensor([[450.0, 0.0, 0.0]] * 3, dtype=dtype))
    # The default default_scale is 1 px/m; still finite and positive.
    fallback = fit_weak_perspective(points, keypoints, weights)
    torch.testing.assert_close(fallback, torch.tensor([[1.0, 0.0, 0.0]] * 3, dtype=dtype))


def test_fit_ignores_nan_at_zero_weight_and_mixes_frames() -> None:
    points = _body_points(2, 17, seed=17)
    camera = _cameras(2, seed=18)
    keypoints = weak_perspective_project(points, camera)
    weights = torch.ones(2, 17, dtype=torch.float64)
    keypoints[0, :4] = float("nan")
    weights[0, :4] = 0
    weights[1] = 0
    fitted = fit_weak_perspective(points, keypoints, weights, default_scale=torch.tensor([111.0, 222.0], dtype=torch.float64))
    torch.testing.assert_close(fitted[0], camera[0], atol=1e-9, rtol=1e-12)
    torch.testing.assert_close(fitted[1], torch.tensor([222.0, 0.0, 0.0], dtype=torch.float64))


def test_fit_single_keypoint_uses_default_scale_and_hits_it() -> None:
    points = _body_points(17, seed=19)
    keypoints = 100 * torch.randn(17, 2, generator=_gen(20), dtype=torch.float64)
    weights = torch.zeros(17, dtype=torch.float64)
    weights[5] = 0.7
    fitted = fit_weak_perspective(points, keypoints, weights, default_scale=500.0)
    assert torch.isfinite(fitted).all()
    assert fitted[0] == 500.0
    torch.testing.assert_close(weak_perspective_project(points, fitted)[5], keypoints[5])


def test_fit_clamps_negative_scale() -> None:
    # Mirrored detections would give s < 0; the scale is clamped and the translation refitted for it.
    points = _body_points(17, seed=21)
    camera = torch.tensor([-300.0, 200.0, 100.0], dtype=torch.float64)
    keypoints = weak_perspective_project(points, camera)
    weights = torch.ones(17, dtype=torch.float64)
    fitted = fit_weak_perspective(points, keypoints, weights, default_scale=400.0)
    assert fitted[0] == pytest.approx(0.4)  # 1e-3 * default_scale
    centroid_2d = (keypoints * weights[:, None]).sum(0) / weights.sum()
    centroid_3d = (points[:, :2] * weights[:, None]).sum(0) / weights.sum()
    torch.testing.assert_close(fitted[1:], centroid_2d - fitted[0] * centroid_3d)
    explicit = fit_weak_perspective(points, keypoints, weights, default_scale=400.0, min_scale=10.0)
    assert explicit[0] == 10.0


def test_fit_broadcasts_one_point_set_over_frames() -> None:
    points = _body_points(17, seed=22)
    cameras = _cameras(5, seed=23)
    keypoints = weak_perspective_project(points, cameras)
    fitted = fit_weak_perspective(points, keypoints, torch.ones(17, dtype=torch.float64))
    assert fitted.shape == (5, 3)
    torch.testing.assert_close(fitted, cameras, atol=1e-9, rtol=1e-12)


# --------------------------------------------------------------------------------------------- pinhole


def test_perspective_project_by_hand() -> None:
    points = torch.tensor([[0.0, 0.0, 2.0], [0.5, -0.25, 2.0], [1.0, 1.0, 4.0]], dtype=torch.float64)
    principal = torch.tensor([320.0, 240.0], dtype=torch.float64)
    expected = torch.tensor([[320.0, 240.0], [445.0, 177.5], [445.0, 365.0]], dtype=torch.float64)
    torch.testing.assert_close(perspective_project(points, 500.0, principal), expected)
    torch.testing.assert_close(perspective_project(points, torch.tensor(500.0, dtype=torch.float64), principal), expected)
    fxy = perspective_project(points, torch.tensor([500.0, 1000.0], dtype=torch.float64), principal)
    torch.testing.assert_close(fxy[:, 0], expected[:, 0])
    torch.testing.assert_close(fxy[:, 1], 240.0 + 2 * (expected[:, 1] - 240.0))


def test_perspective_tends_to_weak_perspective_for_distant_shallow_bodies() -> None:
    # A body of depth extent ~1 m at 1 km projects like weak perspective with s = f / Z.
    points = 0.5 * _body_points(2, 17, seed=24) + torch.tensor([0.0, 0.0, 1000.0], dtype=torch.float64)
    principal = torch.tensor([320.0, 240.0], dtype=torch.float64)
    persp = perspective_project(points, 1e5, principal)
    weak = weak_perspective_project(points, torch.tensor([100.0, 320.0, 240.0], dtype=torch.float64))
    torch.testing.assert_close(persp, weak, atol=0.1, rtol=0)
    assert persp.shape == (2, 17, 2)


def test_perspective_project_requires_positive_depth() -> None:
    points = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="Z > 0"):
        perspective_project(points, 500.0, torch.zeros(2, dtype=torch.float64))


# ------------------------------------------------------------------------------------------ bad inputs


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: weak_perspective_project(torch.zeros(17, 2), torch.zeros(3)), "points"),
        (lambda: weak_perspective_project(torch.zeros(3), torch.zeros(3)), "points"),
        (lambda: weak_perspective_project(torch.zeros(17, 3), torch.zeros(2)), "camera"),
        (lambda: weak_perspective_project(torch.zeros(4, 17, 3), torch.zeros(5, 3)), "camera"),
        (lambda: weak_perspective_jacobians(torch.zeros(17, 4), torch.zeros(3)), "points"),
        (lambda: weak_perspective_jacobians(torch.zeros(17, 3), torch.zeros(3, 1)), "camera"),
        (lambda: fit_weak_perspective(torch.zeros(17, 2), torch.zeros(17, 2), torch.ones(17)), "points"),
        (lambda: fit_weak_perspective(torch.zeros(17, 3), torch.zeros(17, 3), torch.ones(17)), "keypoints_2d"),
        (lambda: fit_weak_perspective(torch.zeros(17, 3), torch.zeros(17, 2), torch.ones(16)), "weights"),
        (lambda: fit_weak_perspective(torch.zeros(17, 3), torch.zeros(16, 2), torch.ones(17)), "keypoints_2d"),
        (lambda: fit_weak_perspective(torch.zeros(2, 17, 3), torch.zeros(3, 17, 2), torch.ones(17)), "keypoints_2d"),
        (lambda: fit_weak_perspective(torch.zeros(17, 3), torch.zeros(17, 2), -torch.ones(17)), "weights"),
        (lambda: fit_weak_perspective(torch.zeros(17, 3), torch.zeros(17, 2), torch.ones(17), default_scale=0.0), "default_scale"),
        (lambda: fit_weak_perspective(torch.zeros(4, 17, 3), torch.zeros(4, 17, 2), torch.ones(17), default_scale=torch.ones(3)), "default_scale"),
        (lambda: perspective_project(torch.ones(17, 2), 500.0, torch.zeros(2)), "points"),
        (lambda: perspective_project(torch.ones(17, 3), 500.0, torch.zeros(3)), "principal"),
        (lambda: perspective_project(torch.ones(17, 3), torch.ones(3), torch.zeros(2)), "focal"),
    ],
)
def test_bad_inputs_raise_value_error_naming_argument(call, name: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=name):
        call()


# ------------------------------------------------------------------------------ perspective (project)


def _perspective_case():
    g = torch.Generator().manual_seed(0)
    X = 0.4 * torch.randn(4, 17, 3, generator=g, dtype=torch.float64)
    cam = torch.tensor([[300.0, 500.0, 600.0]], dtype=torch.float64) + 10 * torch.randn(4, 3, generator=g, dtype=torch.float64)
    return X, cam, 1500.0, torch.tensor([540.0, 960.0], dtype=torch.float64)


def test_project_is_the_pinhole_image_of_the_root_at_depth_f_over_s():
    from bundlebody.camera import project

    X, cam, f, c = _perspective_case()
    Z0 = f / cam[:, 0]
    root = torch.cat([Z0[:, None] * (cam[:, 1:] - c) / f, Z0[:, None]], -1)  # the root's camera-frame position
    torch.testing.assert_close(project(X, cam, f, c), perspective_project(X + root[:, None], f, c), rtol=0, atol=1e-9)
    # the root itself lands on t, and f -> inf is weak perspective
    torch.testing.assert_close(project(torch.zeros(4, 1, 3, dtype=torch.float64), cam, f, c)[:, 0], cam[:, 1:])
    torch.testing.assert_close(project(X, cam, 1e12, c), weak_perspective_project(X, cam), rtol=0, atol=1e-6)
    assert torch.equal(project(X, cam), weak_perspective_project(X, cam))


def test_projection_jacobians_match_autograd():
    from bundlebody.camera import project, projection_jacobians

    X, cam, f, c = _perspective_case()
    dP, dC = projection_jacobians(X, cam, f, c)
    jp = torch.autograd.functional.jacobian(lambda p: project(p, cam, f, c), X)  # (4, 17, 2, 4, 17, 3)
    jc = torch.autograd.functional.jacobian(lambda q: project(X, q, f, c), cam)  # (4, 17, 2, 4, 3)
    b, k = torch.meshgrid(torch.arange(4), torch.arange(17), indexing="ij")
    torch.testing.assert_close(dP, jp[b, k, :, b, k], rtol=0, atol=1e-12)
    torch.testing.assert_close(dC, jc[b, k, :, b], rtol=0, atol=1e-12)


def test_project_needs_a_positive_focal_and_a_principal_point():
    from bundlebody.camera import project

    X, cam, _, c = _perspective_case()
    with pytest.raises(ValueError, match="focal"):
        project(X, cam, -5.0, c)
    with pytest.raises(ValueError, match="principal"):
        project(X, cam, 1000.0, None)


def test_resolve_focal_options():
    from bundlebody.camera import resolve_focal

    assert resolve_focal("auto", (1080.0, 1920.0)) == 1920.0
    assert resolve_focal(None, (640.0, 480.0)) is None and resolve_focal("None", (640.0, 480.0)) is None
    assert resolve_focal("1500", (640.0, 480.0)) == 1500.0 and resolve_focal(800, (640.0, 480.0)) == 800.0
    for bad in ("wide", "-3", "0", "inf", "nan"):
        with pytest.raises(ValueError, match="focal"):
            resolve_focal(bad, (640.0, 480.0))
