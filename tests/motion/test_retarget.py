"""Retargeting mocap std17 joints onto Anny (bundlebody.motion.retarget)."""

from __future__ import annotations

import math
import numpy as np
import pytest
import torch

from bundlebody.body.anny import ANNY_TO_CAMERA
from bundlebody.body.model import LIMB12_STD17, STD17_NAMES
from bundlebody.body.rig import rig_keypoints
from bundlebody.motion import Motion, read_npz
from bundlebody.motion.retarget import CORE15_STD17, Retargeted, retarget


def _synthetic_motion(body, frames: int = 12, seed: int = 0):
    """A motion made by posing Anny's own std17 rig (known pose, shape, translation, any yaw)."""
    g = torch.Generator().manual_seed(seed)
    B = len(body.optimised_bones)
    shape = torch.tensor([0.6, -0.4, 0.3, -0.2, 0.5, 0.2], dtype=torch.float64)
    pose = 0.35 * torch.randn(frames, B, 3, generator=g, dtype=torch.float64)
    yaw = torch.linspace(-3.0, 3.0, frames, dtype=torch.float64)  # about camera -y (up): any heading
    pose[:, 0] = 0.1 * torch.randn(frames, 3, generator=g, dtype=torch.float64)
    pose[:, 0, 1] = yaw
    trans = torch.tensor([0.3, -0.9, 4.0], dtype=torch.float64) + 0.2 * torch.randn(frames, 3, generator=g, dtype=torch.float64)
    rig = body.keypoint_rig(shape, "std17", shape_derivatives=False)
    cam = rig_keypoints(rig, pose, trans).numpy()
    world = cam @ ANNY_TO_CAMERA.numpy()  # X_world = C^T X_cam
    motion = Motion(
        joints=world, fps=30.0, joint_names=STD17_NAMES, parents=np.full(17, -1), std17=world, glitch_mask=np.zeros(frames, dtype=bool),
        source="synthetic", name="anny_posed",
    )  # fmt: skip
    return motion, cam


def test_retarget_recovers_posed_anny(anny32):
    motion, cam = _synthetic_motion(anny32)
    result = retarget(anny32, motion, fps=30.0, iterations=40)
    assert isinstance(result, Retargeted)
    F, B = cam.shape[0], len(anny32.optimised_bones)
    assert result.pose.shape == (F, B, 3) and result.translation.shape == (F, 3)
    assert result.shape.shape == (anny32.shape_dim,) and result.residual_mm.shape == (F, 17)
    assert result.valid.all()
    # Random 0.35 rad poses on every bone plus any heading: the joints come back to a few mm (the
    # small pose regulariser and a hard frame or two keep the worst joint above the median).
    per_joint = np.median(result.residual_mm, axis=0)
    assert np.all(per_joint < 5.0), per_joint
    assert np.median(result.residual_mm) < 3.0


def test_retarget_masks_missing_and_glitch(anny32):
    motion, _ = _synthetic_motion(anny32, frames=6, seed=1)
    std = np.array(motion.std17)
    std[2, 3] = np.nan  # a missing ankle
    std[:, 4] = np.nan  # no toes at all (like AIST++)
    glitch = np.zeros(6, dtype=bool)
    glitch[4] = True
    m = Motion(joints=std, fps=30.0, joint_names=STD17_NAMES, parents=np.full(17, -1), std17=std, glitch_mask=glitch)
    result = retarget(anny32, m, fps=30.0, iterations=25)
    assert list(result.valid) == [True, True, False, True, False, True]
    assert np.isnan(result.residual_mm[:, 4]).all()
    assert np.all(np.isfinite(result.pose))
    assert result.median_residual_mm() < 5.0


def test_retarget_real_walk(anny32, shared_data):
    path = shared_data / "mocap" / "npz" / "cmu_usc_csci520" / "07_05.npz"
    if not path.is_file():
        pytest.skip("07_05 not in the shared corpus")
    motion = read_npz(path).frames(0, 240)  # 2 s at 120 fps -> 60 frames at 30 fps
    result = retarget(anny32, motion, fps=30.0)
    assert result.num_frames == 60 and result.valid.all()
    limb = result.median_residual_mm(LIMB12_STD17)
    assert limb < 30.0, limb
    assert result.median_residual_mm(CORE15_STD17) < 30.0
    # Upright, facing roughly the world's -Y (the camera): the root rotation is a plain yaw.
    assert result.pose[:, 1:].std() < 1.0


# ------------------------------------------------------------------------- canonical rotation vectors


def test_canonical_rotvec_wraps_keeps_the_rotation_and_breaks_the_tie():
    import math

    from bundlebody.body.rotations import rotvec_to_rotmat
    from bundlebody.motion.retarget import canonical_rotvec

    g = torch.Generator().manual_seed(3)
    axis = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = 25.0 * torch.rand(200, 1, generator=g, dtype=torch.float64)  # up to ~4 turns
    v = angle * axis
    c = canonical_rotvec(v)
    assert (c.norm(dim=-1) <= math.pi + 1e-12).all()
    torch.testing.assert_close(rotvec_to_rotmat(c), rotvec_to_rotmat(v), rtol=0, atol=1e-9)
    assert torch.equal(canonical_rotvec(c), c)  # idempotent
    small = v[v.norm(dim=-1) < 3.0]
    assert torch.equal(canonical_rotvec(small), small)  # within a turn and off the tie: untouched
    # The tie at pi: v and -v are one rotation and get one vector, whichever side (or turn) they come from.
    u = torch.nn.functional.normalize(torch.tensor([[0.3, -0.8, 0.5], [0.0, 0.0, -1.0]], dtype=torch.float64), dim=-1)
    expected = -math.pi * u  # both rows' largest-magnitude component (-0.8, -1) is made positive
    for w in (math.pi * u, -math.pi * u, 3 * math.pi * u, -(math.pi - 1e-12) * u):
        torch.testing.assert_close(canonical_rotvec(w), expected, rtol=0, atol=1e-9)
    n = canonical_rotvec(np.array([[0.0, 2 * math.pi + 0.1, 0.0]]))  # numpy in, numpy out
    assert isinstance(n, np.ndarray) and np.allclose(n, [[0.0, 0.1, 0.0]])


def test_retargeted_rotation_vectors_stay_within_one_turn(anny32, shared_data):
    """Issue 18: on this real clip (CMU 'directing traffic', 4 s at 10 fps) retarget version rt1 carried the
    clavicle / upper-arm twist to 11.8 rad; every vector must now be canonical, and the joints fit as well."""
    import math

    path = shared_data / "mocap" / "npz" / "cmu_convseq2seq" / "train_directing_traffic_4.npz"
    if not path.is_file():
        pytest.skip("train_directing_traffic_4 not in the shared corpus")
    motion = read_npz(path).resample(10.0).frames(120, 160)
    result = retarget(anny32, motion, fps=None)
    assert result.valid.all()
    norms = np.linalg.norm(result.pose, axis=-1)
    assert norms.max() <= math.pi + 1e-6, norms.max()
    assert result.median_residual_mm() < 9.0  # rt1: 6.7 mm on these frames


# ------------------------------------------------------------------ the retargeting energy as an LM problem


def _problem(body, frames: int = 5, seed: int = 2, **kwargs):
    from bundlebody.motion.retarget import camera_targets, retargeting_problem

    motion, _ = _synthetic_motion(body, frames=frames, seed=seed)
    X, glitch, _ = camera_targets(motion, fps=None)
    return retargeting_problem(body, X, glitch, **kwargs)


@pytest.mark.parametrize("fit_shape", [True, False])
def test_retargeting_system_gradient_matches_autograd(anny32, fit_shape: bool):
    """The LM system is the energy's own: its gradient is autograd's (H = 2 J^T W J, g = 2 J^T W r), the shape's
    entries zero when the shape is fixed."""
    problem, (pose, trans, shared), _ = _problem(anny32, fit_shape=fit_shape)
    g = torch.Generator().manual_seed(5)
    pose = pose + 0.3 * torch.randn(pose.shape, generator=g, dtype=torch.float64)
    trans = trans + 0.05 * torch.randn(trans.shape, generator=g, dtype=torch.float64)
    shared = shared + 0.2 * torch.randn(shared.shape, generator=g, dtype=torch.float64)
    system, current, _ = problem.linearise((pose, trans, shared), "exact", None)
    x = [v.clone().requires_grad_(True) for v in (pose, trans)]
    e = problem.energy((x[0], x[1], shared))
    assert float(e.detach()) == pytest.approx(float(current.total), rel=1e-12)
    dp, dt = torch.autograd.grad(e, x)
    F = pose.shape[0]
    torch.testing.assert_close(system.gradient_frames, torch.cat([dp.reshape(F, -1), dt], 1), rtol=1e-7, atol=1e-9)
    # The rig's shape derivatives are its own (no autograd through the shape): central differences.
    h = 1e-5
    expected = torch.zeros_like(shared)
    for i in range(shared.shape[0]):
        step = torch.zeros_like(shared)
        step[i] = h
        expected[i] = (problem.energy((pose, trans, shared + step)) - problem.energy((pose, trans, shared - step))) / (2 * h)
    if not fit_shape:
        expected[: anny32.shape_dim] = 0.0  # a fixed shape gets no step
    torch.testing.assert_close(system.gradient_shape, expected, rtol=1e-6, atol=1e-7)
    # Gauss-Newton is the exact Hessian where the residuals vanish; here at least symmetric positive definite.
    D = system.diagonal
    torch.testing.assert_close(D, D.transpose(1, 2))
    assert bool((torch.linalg.eigvalsh(D) > 0).all())


def test_pose_first_stage_holds_the_shared_block(anny32):
    """The first stage (``pose_first_iterations``) moves poses and translations only: the shape and offsets
    come out exactly as they went in, the energy falls, and the full fit from there still recovers the body."""
    from dataclasses import replace

    from bundlebody.config import SolverConfig
    from bundlebody.solve.levenberg_marquardt import levenberg_marquardt

    problem, start, _ = _problem(anny32, frames=6, seed=3)
    start = (start[0], start[1], start[2] + 0.1)  # a shared block away from its optimum
    (pose, trans, shared), report = levenberg_marquardt(replace(problem, free=torch.zeros_like(problem.free)), start, SolverConfig(max_iterations=10), robust=False)
    assert torch.equal(shared, start[2])
    assert not torch.equal(pose, start[0]) and report.final_energy < report.initial_energy
    motion, _ = _synthetic_motion(anny32, frames=6, seed=3)
    for first in (0, 20):
        assert np.median(retarget(anny32, motion, fps=None, pose_first_iterations=first).residual_mm) < 3.0


def test_retargeting_system_is_the_dense_gauss_newton_of_its_terms(anny32):
    """Every row of the three terms (joints, pose regulariser, shared regulariser counted in every frame) stacked
    into one dense residual vector r (weights as square roots): the assembled system is 2 J^T J and 2 J^T r of
    it, J by autograd on the frames' unknowns (the rig has no autograd through the shape: the shape-held case),
    and the energy is r^T r."""
    from dataclasses import replace

    problem, (pose, trans, shared), _ = _problem(anny32, frames=3, seed=4)
    problem = replace(problem, free=torch.zeros_like(problem.free))
    g = torch.Generator().manual_seed(1)
    pose = pose + 0.2 * torch.randn(pose.shape, generator=g, dtype=torch.float64)
    shared = shared + 0.1 * torch.randn(shared.shape, generator=g, dtype=torch.float64)
    F, B = pose.shape[:2]

    def rows(z: torch.Tensor) -> torch.Tensor:
        p, t = z[:, : 3 * B].reshape(F, B, 3), z[:, 3 * B :]
        out = [torch.sqrt(term.blocks[0].weight) * term.blocks[0].rows for term in problem.terms((p, t, shared))]
        out[2] = out[2] * math.sqrt(F)  # the shared block's rows count in each of the F frames
        return torch.cat([v.reshape(-1) for v in out])

    z = torch.cat([pose.reshape(F, -1), trans], 1)
    r = rows(z)
    J = torch.autograd.functional.jacobian(rows, z).reshape(r.shape[0], -1)
    system, current, _ = problem.linearise((pose, trans, shared), "exact", None)
    assert float(current.total) == pytest.approx(float(r @ r), rel=1e-12)
    n = 3 * B + 3
    H = 2 * J.T @ J
    for f in range(F):
        torch.testing.assert_close(system.diagonal[f], H[f * n : (f + 1) * n, f * n : (f + 1) * n], rtol=1e-10, atol=1e-10)
    assert float(H[:n, n : 2 * n].abs().max()) == 0.0  # frames are independent given the shared block
    torch.testing.assert_close(system.gradient_frames.reshape(-1), 2 * J.T @ r, rtol=1e-10, atol=1e-10)
    assert system.gradient_shape.numel() == 0  # held: no shared unknowns in the system
