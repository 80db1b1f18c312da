"""The default body model: protocol, fast keypoint path vs Anny's own forward, Jacobians, offline build."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from bundlebody.body.model import COCO17_NAMES, STD17_NAMES, BodyModel
from bundlebody.body.rig import rig_jacobians, rig_keypoints
from bundlebody.errors import BundleBodyError


def _random_inputs(body, T: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    pose = 0.5 * torch.randn(T, len(body.optimised_bones), 3, generator=g, dtype=dtype)
    shape = 1.5 * torch.randn(body.shape_dim, generator=g, dtype=dtype)
    translation = 0.5 * torch.randn(T, 3, generator=g, dtype=dtype)
    return shape, pose, translation


def test_protocol_and_sets(anny32):
    assert isinstance(anny32, BodyModel)
    assert anny32.keypoint_sets["coco17"] == COCO17_NAMES
    assert anny32.keypoint_sets["std17"] == STD17_NAMES
    assert anny32.optimised_bones[0] == "root"
    assert anny32.shape_dim == 6
    lo, hi = anny32.native_shape_range
    native = anny32.native_shape(torch.tensor([-50.0, -3, 0, 3, 50, 0]))
    assert torch.all(native >= lo) and torch.all(native <= hi)
    # the reparameterisation has a non-zero derivative everywhere the solver goes (no clamp)
    z = torch.linspace(-8, 8, 9, requires_grad=True)
    anny32.native_shape(z).sum().backward()
    assert torch.all(z.grad > 0)


def test_zero_pose_is_upright_facing_camera(anny32):
    shape = torch.zeros(6)
    pose = torch.zeros(1, len(anny32.optimised_bones), 3)
    out = anny32.forward(shape, pose, keypoint_set="coco17")
    kp = out.keypoints[0]
    names = COCO17_NAMES
    nose, la = kp[names.index("nose")], kp[names.index("left_ankle")]
    ls, rs = kp[names.index("left_shoulder")], kp[names.index("right_shoulder")]
    assert nose[1] < la[1] - 1.0  # y down: the head is more than a metre above the ankles
    assert ls[0] > rs[0]  # subject's left appears on the image right when facing the camera
    assert nose[2] < 0.5 * (ls[2] + rs[2])  # the nose is nearer the camera than the shoulders
    assert out.vertices.shape == (1, anny32.vertex_count, 3) and out.faces.shape[1] == 3


@pytest.mark.parametrize("keypoint_set", ["coco17", "std17"])
@pytest.mark.parametrize("seed", [0, 1])
def test_fast_path_equals_full_forward_float32(anny32, keypoint_set, seed):
    shape, pose, translation = _random_inputs(anny32, T=5, seed=seed, dtype=torch.float32)
    rig = anny32.keypoint_rig(shape, keypoint_set, shape_derivatives=False)
    fast = rig_keypoints(rig, pose, translation)
    full = anny32.forward(shape, pose, translation, keypoint_set=keypoint_set).keypoints
    assert fast.dtype == torch.float32  # the pose is float32; the rig is cast by rig_keypoints
    assert (fast - full).abs().max().item() < 1e-5


def test_fast_path_jacobians_match_autograd_and_finite_differences(anny64):
    shape, pose, translation = _random_inputs(anny64, T=3, seed=3)
    rig = anny64.keypoint_rig(shape, "coco17")
    jac = rig_jacobians(rig, pose, translation)
    full_pose = torch.autograd.functional.jacobian(lambda p: rig_keypoints(rig, p, translation), pose)
    per_frame = torch.stack([full_pose[t, :, :, t] for t in range(pose.shape[0])])
    assert torch.allclose(jac.d_pose, per_frame, atol=1e-10)
    full_tr = torch.autograd.functional.jacobian(lambda tr: rig_keypoints(rig, pose, tr), translation)
    assert torch.allclose(jac.d_translation.expand(3, -1, -1, -1), torch.stack([full_tr[t, :, :, t] for t in range(3)]), atol=1e-12)
    # shape: central differences of Anny's own full forward (independent of the rig maths)
    eps = 1e-6
    for s in range(anny64.shape_dim):
        e = torch.zeros(anny64.shape_dim, dtype=torch.float64)
        e[s] = eps
        plus = anny64.forward(shape + e, pose, translation).keypoints
        minus = anny64.forward(shape - e, pose, translation).keypoints
        assert torch.allclose(jac.d_shape[..., s], (plus - minus) / (2 * eps), atol=1e-7)


def test_full_forward_is_differentiable(anny32):
    shape, pose, translation = _random_inputs(anny32, T=2, seed=4, dtype=torch.float32)
    shape.requires_grad_(True)
    pose.requires_grad_(True)
    anny32.forward(shape, pose, translation).keypoints.square().sum().backward()
    assert torch.isfinite(pose.grad).all() and pose.grad.abs().sum() > 0
    assert torch.isfinite(shape.grad).all() and shape.grad.abs().sum() > 0


def test_bad_pose_shape_names_the_field(anny32):
    from bundlebody.errors import BundleBodyError

    with pytest.raises(BundleBodyError, match="pose"):
        anny32.forward(torch.zeros(6), torch.zeros(2, 5, 3))
    with pytest.raises(BundleBodyError, match="keypoint set"):
        anny32.keypoint_rig(torch.zeros(6), "smpl24")


NETWORK_GUARD = textwrap.dedent(
    """
    import socket
    attempts = []
    def refuse(*args, **kwargs):
        attempts.append(args)
        raise OSError("network blocked by the test")
    socket.socket.connect = refuse
    socket.create_connection = refuse
    socket.getaddrinfo = refuse
    import torch
    from bundlebody.body.anny import AnnyBody
    body = AnnyBody()
    rig = body.keypoint_rig(torch.zeros(6))
    out = body.forward(torch.zeros(6), torch.zeros(1, len(body.optimised_bones), 3))
    assert out.keypoints.shape == (1, 17, 3)
    print("NET ATTEMPTS", len(attempts))
    """
)


def test_anny_builds_and_runs_with_the_network_blocked(tmp_path):
    """Builds (or, with a warm cache, loads) Anny in a child process whose sockets all refuse, and, where
    ``unshare`` exists, inside an empty network namespace as well."""
    cmd = [sys.executable, "-c", NETWORK_GUARD]
    if os.geteuid() == 0 and subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0:
        cmd = ["unshare", "-n", *cmd]
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "NET ATTEMPTS 0" in result.stdout


def test_corrupt_cache_file_gives_a_clear_error(tmp_path):
    cache = tmp_path / "cache"
    (cache / "anny" / "v14").mkdir(parents=True)
    from bundlebody.body import anny_cache

    real = next(p for p in anny_cache.anny_cache_files() if p.name.startswith("build_compact_model_data_"))
    (cache / "anny" / "v14" / real.name).write_bytes(b"not a safetensors file")
    script = "from bundlebody.body.anny import AnnyBody\nAnnyBody()"
    env = dict(os.environ, BUNDLEBODY_CACHE_DIR=str(cache))
    env.pop("ANNY_CACHE_DIR", None)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode != 0
    assert "BundleBodyError" in result.stderr and str(cache / "anny") in result.stderr


@pytest.mark.parametrize("shape_values", [[0.0] * 6, [0.3, -0.2, 0.1, 0.5, -0.4, 0.2], [2.5, -3.0, 1.7, -0.8, 4.0, -2.2]])
def test_closed_form_shape_derivatives_equal_forward_mode_autodiff(anny64, shape_values):
    """The rig's shape derivatives (closed form) against forward-mode autodiff through Anny's own phenotype
    code; shape 0 puts every slider exactly on an anchor (0.5), where the cell convention matters."""
    import functools

    from bundlebody.body.rig import build_keypoint_rig

    shape = torch.tensor(shape_values, dtype=torch.float64)
    fast = anny64.keypoint_rig(shape, "coco17", shape_derivatives=True)
    basis = anny64._rig_basis("coco17")
    autodiff = build_keypoint_rig(
        functools.partial(anny64._rig_inputs, basis), shape, anny64._optimised_index, fast.model_to_camera, fast.names
    )
    assert (fast.heads - autodiff.heads).abs().max() < 1e-14
    assert (fast.offsets - autodiff.offsets).abs().max() < 1e-14
    # roma's own derivative of the polar rotation is damped (1/t -> t / (t^2 + 1e-10)): a 1e-10 relative gap
    torch.testing.assert_close(fast.d_heads, autodiff.d_heads, rtol=0, atol=1e-9)
    torch.testing.assert_close(fast.d_offsets, autodiff.d_offsets, rtol=0, atol=1e-9)


def test_rest_orientation_derivative_matches_central_differences(anny64):
    from bundlebody.body.anny import _blendshape_coefficients, _rest_orientations, _rest_orientations_and_derivatives

    m = anny64._anny64
    shape = torch.tensor([0.3, -0.2, 0.1, 0.5, -0.4, 0.2], dtype=torch.float64)
    coeffs = _blendshape_coefficients(m, torch.sigmoid(shape)[None])[0]
    direction = torch.randn(2, coeffs.shape[0], generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.1
    R, dR = _rest_orientations_and_derivatives(m, coeffs, direction)
    assert (R - _rest_orientations(m, coeffs)).abs().max() < 1e-15
    # central differences of the SVD-based polar rotation (Anny's default, Horn's method, is only 1e-12 exact
    # per entry); some rest matrices are nearly degenerate, so the steps must be small (error ~ 2e3 h^2)
    import roma

    basis = m.bone_orientation_blendshapes.to(torch.float64)
    template = m.bone_template_orientation_matrices.to(torch.float64)

    def polar(c):
        return roma.special_procrustes(template + torch.einsum("a,afij->fij", c, basis), method="svd")[1:]

    h = 1e-6
    for s in range(2):
        fd = (polar(coeffs + h * direction[s]) - polar(coeffs - h * direction[s])) / (2 * h)
        torch.testing.assert_close(dR[s, 1:], fd, rtol=0, atol=2e-8)
    assert dR[:, 0].abs().max() == 0  # Anny's root keeps the identity rest orientation


def test_the_rig_basis_cache_is_built_once_when_tracks_ask_for_it_side_by_side(anny64, tmp_path, monkeypatch):
    """fit VIDEO fits tracks on several threads: on a fresh machine they all ask for the keypoint rig's basis at
    once. It is written once, whole (no temporary file left), and every thread gets the same basis."""
    import threading

    monkeypatch.setenv("BUNDLEBODY_CACHE_DIR", str(tmp_path))
    build = type(anny64)._rig_basis.__wrapped__  # past the per-instance memo, as a new process would be
    results, errors = [None] * 3, []

    def ask(k):
        try:
            results[k] = build(anny64, "coco17")
        except Exception as error:  # pragma: no cover - what the test is for
            errors.append(error)

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert [p.name for p in tmp_path.iterdir()] == [next(tmp_path.iterdir()).name] and next(tmp_path.iterdir()).suffix == ".pt"
    stored = torch.load(next(tmp_path.iterdir()), weights_only=True)
    for basis in results:
        assert basis.keys() == stored.keys() and all(torch.equal(basis[k], stored[k]) for k in stored)


def test_prepare_leaves_the_rig_basis_ready_so_no_fit_builds_it(anny64, tmp_path, monkeypatch):
    """``load_body`` prepares the rig while the model loads: afterwards ``keypoint_rig`` neither builds nor reads."""
    basis = anny64._rig_basis("coco17")
    from importlib.metadata import version

    monkeypatch.setenv("BUNDLEBODY_CACHE_DIR", str(tmp_path))
    torch.save(basis, tmp_path / f"anny-{version('anny')}-rig-basis-coco17.pt")  # as a first run left it
    type(anny64)._rig_basis.cache_clear()
    try:
        anny64.prepare()
        monkeypatch.setattr(type(anny64), "_compute_rig_basis", lambda *a: pytest.fail("built again"))
        monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("read again"))
        rig = anny64.keypoint_rig(torch.zeros(anny64.shape_dim, dtype=torch.float64), "coco17", shape_derivatives=False)
        assert rig.weights.shape[0] == 17
        with pytest.raises(BundleBodyError, match="unknown keypoint set 'coco133'"):
            anny64.prepare("coco133")
    finally:
        type(anny64)._rig_basis.cache_clear()
