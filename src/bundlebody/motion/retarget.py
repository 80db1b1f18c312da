"""Retarget mocap joints onto a body model: per-frame inverse kinematics with one shared shape.

The motion's Z-up world ``std17`` joints are taken to the camera frame the model uses at zero root
rotation (``X_cam = C X_world``, ``C = ANNY_TO_CAMERA``: Anny is Z up and facing -Y like the corpus, so
the same matrix applies), resampled to ``fps``, and fitted by Levenberg-Marquardt on

    sum_t sum_k w_tk ||x_k(theta_t, t_t, beta) - X_tk||^2
        + pose_reg * sum_t sum_{b >= 1} ||theta_tb||^2 + shape_reg * ||beta||^2

over every frame's pose and translation (``n = 3B + 3`` unknowns) and one shape ``beta`` for the whole
sequence. ``x_k`` are the model's std17 keypoints from the fast rig (``rig_jacobians``: analytic
Jacobians). Missing joints (NaN) and glitch frames get weight 0. The small pose regulariser keeps
unobservable rotations (a forearm's twist, the head bone, which moves no std17 joint) near zero. The
normal equations are an ``ArrowSystem`` with zero ``lower`` blocks (frames are independent given the
shape), and the loop is the project's one Levenberg-Marquardt (``solve.levenberg_marquardt``, the video
fit's too), on this energy's own problem (:func:`retargeting_problem`).

**Retarget version rt3** (issue 17) moved from this module's own LM loop (damping /3 on success, x4 up to 8
tries per iteration, stop on one small step) to the shared one (Nielsen's damping rule from the gain ratio,
stop on two small steps, a rejected step counting as an iteration: the cap went from 30 to 60), and fits in
two stages: first the poses and translations alone (at most ``pose_first_iterations``), the shape and offsets
held at their start, then everything. From the rest pose a shape step taken while every limb is still wrong
can settle the clip in another shape's basin; posing first avoids most of it. The energy has many local
minima and both versions end in one: on 25 sequences of every source (docs/RESULTS.md section 5) rt3 ends
lower than rt2 on 14 (down to 0.45x the energy), higher on 4 (at most 1.07x), geometric mean 0.91x.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import torch

from bundlebody.body.anny import ANNY_TO_CAMERA
from bundlebody.body.model import LIMB12_STD17, STD17_NAMES
from bundlebody.body.rig import rig_jacobians, rig_keypoints, subtree_matrix
from bundlebody.body.rotations import rotmat_to_rotvec, wrap_rotvec
from bundlebody.errors import BundleBodyError
from bundlebody.motion.types import Motion
from bundlebody.config import SolverConfig
from bundlebody.energy.robust import SQUARED
from bundlebody.solve.levenberg_marquardt import levenberg_marquardt
from bundlebody.solve.lm import Accumulator
from bundlebody.solve.residuals import Block, Term

log = logging.getLogger(__name__)

TOE_STD17: tuple[int, ...] = (4, 8)
"""std17 indices of the toes (Anny's feet are not optimised, so these fit worst)."""

NON_TOE_STD17: tuple[int, ...] = tuple(k for k in range(len(STD17_NAMES)) if k not in TOE_STD17)
"""Every std17 joint but the toes: a frame is valid when all of these are finite."""

CORE15_STD17: tuple[int, ...] = tuple(sorted(set(LIMB12_STD17) | {0, 9, 10}))
"""The 12 limb joints plus pelvis, neck base and head: the joints the retargeting target is set on."""

_ACROSS = ((1, 5), (11, 14))  # (left, right) pairs: hips, shoulders
_SHOULDERS = (11, 14)

# Joint-definition offsets: mocap skeletons put the pelvis, hip centres, neck base, skull base and
# shoulders at slightly different places than Anny's bone heads (the CMU pelvis is several cm above
# Anny's root head, for example). Each group below is one constant 3-vector per sequence (model axes,
# metres), added to its keypoints in the frame of the keypoint's *parent* bone, so it moves with the
# body. Left/right pairs share one vector mirrored in x (model +X = the subject's left).
# (std17 index, optimised bone index of the frame, mirror) per group.
_OFFSET_GROUPS: tuple[tuple[tuple[int, int, bool], ...], ...] = (
    ((0, 0, False),),  # pelvis, root frame
    ((1, 0, False), (5, 0, True)),  # hips, root frame
    ((9, 7, False),),  # neck base, upper spine frame
    ((10, 8, False),),  # head (skull base), neck frame
    ((11, 10, False), (14, 13, True)),  # shoulders, clavicle frames
)
OFFSET_DIM = 3 * len(_OFFSET_GROUPS)


@dataclass(frozen=True)
class Retargeted:
    """One motion retargeted onto a body model (camera frame at zero root rotation, see module docstring).

    Attributes:
        pose: ``(F, B, 3)`` axis-angle of the model's optimised bones (root rotation in camera axes), every
            vector canonical (``canonical_rotvec``: norm <= pi).
        shape: ``(S,)`` unconstrained shape, one for the sequence.
        translation: ``(F, 3)`` camera-frame root head, metres.
        joint_offsets: ``(OFFSET_DIM,)`` the fitted joint-definition offsets (metres, model axes).
        residual_mm: ``(F, 17)`` distance of each model std17 joint to its target, mm (NaN where the
            target is missing).
        valid: ``(F,)`` bool: not a glitch frame, and every std17 joint except the toes is finite.
        fps: frames per second of the retargeted frames.
        source: the motion's source.
        name: the motion's name.
    """

    pose: np.ndarray
    shape: np.ndarray
    translation: np.ndarray
    joint_offsets: np.ndarray
    residual_mm: np.ndarray
    valid: np.ndarray
    fps: float
    source: str = ""
    name: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.pose.shape[0])

    def median_residual_mm(self, joints: tuple[int, ...] = CORE15_STD17) -> float:
        """Median residual (mm) over valid frames and the given std17 joints (NaN if none)."""
        r = self.residual_mm[self.valid][:, list(joints)]
        r = r[np.isfinite(r)]
        return float(np.median(r)) if r.size else math.nan

    def per_joint_median_mm(self) -> dict[str, float]:
        """``{std17 name: median residual mm}`` over valid frames."""
        r = self.residual_mm[self.valid]
        out = {}
        for k, name in enumerate(STD17_NAMES):
            col = r[:, k][np.isfinite(r[:, k])]
            out[name] = float(np.median(col)) if col.size else math.nan
        return out

    def save(self, path) -> None:
        from bundlebody.io.atomic import atomic_save_npz

        atomic_save_npz(
            path,
            pose=self.pose,
            shape=self.shape,
            translation=self.translation,
            joint_offsets=self.joint_offsets,
            residual_mm=self.residual_mm,
            valid=self.valid,
            fps=np.array(self.fps),
            source=np.array(self.source),
            name=np.array(self.name),
        )

    @staticmethod
    def load(path) -> "Retargeted":
        try:
            with np.load(path, allow_pickle=False) as z:
                return Retargeted(
                    pose=z["pose"],
                    shape=z["shape"],
                    translation=z["translation"],
                    joint_offsets=z["joint_offsets"],
                    residual_mm=z["residual_mm"],
                    valid=z["valid"].astype(bool),
                    fps=float(z["fps"]),
                    source=str(z["source"]),
                    name=str(z["name"]),
                )
        except Exception as error:
            raise BundleBodyError(f"not a readable retargeted npz ({error})", where=str(path)) from None


ANTIPODAL_TOLERANCE = 1e-9
"""rad: a rotation vector whose angle is within this of pi is treated as the tie at pi (``canonical_rotvec``)."""


def canonical_rotvec(rotvec: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """``(..., 3)`` rotation vectors -> the canonical vector of each one's rotation (same type and dtype).

    Canonical: the angle (norm) is at most pi, the vector moved by whole turns along its own axis
    (:func:`bundlebody.body.rotations.wrap_rotvec`); at the tie, an angle within ``ANTIPODAL_TOLERANCE``
    of pi, where ``v`` and ``-v`` are the same rotation, the vector is set to exactly pi along whichever of
    ``+-axis`` has its largest-magnitude component positive (the first such component on equal magnitudes).
    Applying it twice changes nothing; the rotation is unchanged (at the tie, by at most the tolerance).
    """
    as_numpy = isinstance(rotvec, np.ndarray)
    v = torch.from_numpy(np.asarray(rotvec)) if as_numpy else rotvec
    out = wrap_rotvec(v)
    angle = out.norm(dim=-1, keepdim=True)
    tie = (angle - math.pi).abs() <= ANTIPODAL_TOLERANCE
    if bool(tie.any()):
        axis = out / angle.clamp_min(1e-300)
        lead = axis.abs().argmax(dim=-1, keepdim=True)  # the first index of the largest magnitude
        sign = torch.where(torch.gather(axis, -1, lead) < 0, -1.0, 1.0).to(out.dtype)
        out = torch.where(tie, math.pi * sign * axis, out)
    return out.numpy() if as_numpy else out


def _frame_from_points(points: np.ndarray) -> np.ndarray:
    """``(F, 17, 3)`` camera-frame std17 -> ``(F, 3, 3)`` body frames, columns (across = subject's left, up, forward).

    NaN where the frame's hips/shoulders/neck are missing.
    """
    across = np.zeros(points.shape[:1] + (3,))
    for left, right in _ACROSS:
        d = points[:, left] - points[:, right]
        across += np.nan_to_num(d / np.linalg.norm(d, axis=-1, keepdims=True), nan=0.0)
    top = points[:, 9]
    top = np.where(np.isfinite(top), top, points[:, list(_SHOULDERS)].mean(1))
    up = top - points[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        across = across / np.linalg.norm(across, axis=-1, keepdims=True)
    up = up - (up * across).sum(-1, keepdims=True) * across
    with np.errstate(invalid="ignore", divide="ignore"):
        up = up / np.linalg.norm(up, axis=-1, keepdims=True)
    fwd = np.cross(across, up)
    frame = np.stack([across, up, fwd], axis=-1)
    bad = ~np.isfinite(frame).all(axis=(1, 2))
    frame[bad] = np.nan
    return frame


def _initial_root(rest: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Closed-form root rotation vectors ``(F, 3)`` taking the rest body frame onto each target frame."""
    F_rest = _frame_from_points(rest[None])[0]
    F_t = _frame_from_points(target)
    R = F_t @ F_rest.T[None]
    ok = np.isfinite(R).all(axis=(1, 2))
    if ok.any():  # frames without a frame copy the nearest one that has one
        idx = np.flatnonzero(ok)
        nearest = idx[np.clip(np.searchsorted(idx, np.arange(len(R))), 0, len(idx) - 1)]
        R = R[nearest]
    else:
        R = np.broadcast_to(np.eye(3), R.shape).copy()
    # Re-orthonormalise (the frames are orthonormal already; guards rounding).
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    return rotmat_to_rotvec(torch.from_numpy(R)).numpy()


def _with_offsets(rig, offsets: torch.Tensor, derivatives: bool):
    """The std17 rig with the joint-definition ``offsets (OFFSET_DIM,)`` added; with ``derivatives``
    its shape derivatives are extended by ``OFFSET_DIM`` columns (d keypoint / d offset)."""
    r = rig.offsets.clone()
    K, B = r.shape[:2]
    mirror = torch.tensor([-1.0, 1.0, 1.0], dtype=r.dtype)
    d_off = torch.zeros(K, B, 3, OFFSET_DIM, dtype=r.dtype)
    for g, members in enumerate(_OFFSET_GROUPS):
        o = offsets[3 * g : 3 * g + 3]
        for k, bone, mirrored in members:
            sign = mirror if mirrored else torch.ones(3, dtype=r.dtype)
            r[k, bone] += sign * o
            d_off[k, bone, :, 3 * g : 3 * g + 3] = torch.diag(sign)
    if not derivatives:
        return replace(rig, offsets=r, d_heads=None, d_offsets=None)
    d_heads = torch.cat([rig.d_heads, torch.zeros(B, 3, OFFSET_DIM, dtype=r.dtype)], -1)
    d_offsets = torch.cat([rig.d_offsets, d_off], -1)
    return replace(rig, offsets=r, d_heads=d_heads, d_offsets=d_offsets)


def camera_targets(motion: Motion, fps: float | None = 30.0, max_frames: int | None = None):
    """The motion's std17 in the camera frame at zero root rotation, resampled.

    Returns ``(targets (F, 17, 3), glitch (F,), fps)``.
    """
    if motion.std17 is None:
        raise BundleBodyError("the motion has no std17 joints to retarget", where=motion.name or None)
    m = motion if fps is None else motion.resample(fps)
    if max_frames is not None and m.num_frames > max_frames:
        m = m.frames(0, int(max_frames))
    C = ANNY_TO_CAMERA.numpy()
    X = np.asarray(m.std17, dtype=np.float64) @ C.T
    return X, np.asarray(m.glitch_mask, dtype=bool), float(m.fps)


def retarget(
    body,
    motion: Motion,
    fps: float | None = 30.0,
    iterations: int = 60,
    *,
    max_frames: int | None = None,
    pose_reg: float = 1e-4,
    shape_reg: float = 1e-4,
    offset_reg: float = 0.05,
    toe_weight: float = 0.5,
    shape: torch.Tensor | np.ndarray | None = None,
    fit_shape: bool = True,
    fit_offsets: bool = True,
    tolerance: float = 1e-7,
    pose_first_iterations: int = 20,
) -> Retargeted:
    """Fit ``body``'s std17 rig to ``motion``'s std17 joints (see the module docstring).

    Args:
        body: a BodyModel (Anny: ``AnnyBody``); its ``keypoint_rig(shape, "std17")`` is used.
        motion: a Motion with ``std17`` (Z-up world, metres).
        fps: resample to this rate first (None: keep the motion's rate).
        iterations: Levenberg-Marquardt iterations (at most; a rejected step counts as one).
        max_frames: keep only the first ``max_frames`` frames after resampling.
        pose_reg: Tikhonov weight (m^2 per rad^2) on every non-root bone's rotation vector.
        shape_reg: Tikhonov weight on the unconstrained shape, per frame.
        offset_reg: Tikhonov weight (per frame) on the joint-definition offsets (m^-2 scale: a 5 cm
            offset costs about as much as a 1 cm residual on one joint of every frame).
        toe_weight: weight of the toe joints (Anny's feet are frozen at their reference orientation).
        shape: initial (or, with ``fit_shape=False``, fixed) unconstrained shape; zero by default.
        fit_shape: optimise the shared shape.
        fit_offsets: also fit the constant joint-definition offsets (``_OFFSET_GROUPS``), which absorb
            the differences between the mocap skeleton's joint centres and Anny's bone heads.
        tolerance: stop when two accepted steps in a row each lower the cost by less than this fraction
            (``SolverConfig.relative_tolerance``).
        pose_first_iterations: first at most this many iterations on the poses and translations alone, the
            shape and offsets held at their start (0: everything from the start).
    """
    X_np, glitch, out_fps = camera_targets(motion, fps, max_frames)
    problem, start, valid = retargeting_problem(
        body, X_np, glitch, pose_reg=pose_reg, shape_reg=shape_reg, offset_reg=offset_reg, toe_weight=toe_weight, shape=shape,
        fit_shape=fit_shape, fit_offsets=fit_offsets, name=motion.name,
    )  # fmt: skip
    config = SolverConfig(max_iterations=iterations, relative_tolerance=tolerance, min_diagonal=1e-9, isotropic_damping=0.0)
    if pose_first_iterations and problem.solve_shared:  # poses first, the shared block held (module docstring)
        held = replace(problem, free=torch.zeros_like(problem.free))
        start, _ = levenberg_marquardt(held, start, replace(config, max_iterations=pose_first_iterations), robust=False)
    (pose, trans, shared), report = levenberg_marquardt(problem, start, config, robust=False)
    log.debug("retarget %s: %d iterations, cost %.6g (%s)", motion.name, len(report.iterations), report.final_energy, report.stop_reason)
    pose = canonical_rotvec(pose)  # already canonical after every accepted step; kept as the contract
    kp = rig_keypoints(problem.rig_at(shared, False), pose, trans).numpy()
    residual = np.linalg.norm(kp - X_np, axis=-1) * 1000.0
    valid = valid & np.isfinite(residual[:, list(NON_TOE_STD17)]).all(-1) & np.isfinite(pose.numpy()).all((1, 2))
    S = body.shape_dim
    offsets = shared[S:] if fit_offsets else torch.zeros(OFFSET_DIM, dtype=shared.dtype)
    return Retargeted(
        pose=pose.numpy(),
        shape=shared[:S].numpy(),
        translation=trans.numpy(),
        joint_offsets=offsets.numpy(),
        residual_mm=residual,
        valid=valid,
        fps=float(out_fps),
        source=motion.source,
        name=motion.name,
    )


@dataclass(frozen=True)
class _Cost:
    total: float


@dataclass(frozen=True)
class _RetargetLeastSquares:
    """The retargeting energy (module docstring) as a ``LeastSquares`` problem for the project's one
    Levenberg-Marquardt loop. Variables ``(pose (F, B, 3), translation (F, 3), shared (P,))``; per frame the
    unknowns are ``z_t = [pose_t (3B), translation_t (3)]``, the shared block the shape and joint offsets.
    Frames are independent given the shared block (zero ``lower`` blocks).

    Its three terms are residual blocks (``solve.residuals``), defined once in :meth:`terms` and read both by
    the energy's value and by the Gauss-Newton assembly (``solve.lm.Accumulator``): ``joints`` (``points``
    rows, the std17 keypoints minus their targets), ``pose_reg`` (``unknowns`` rows, ``z_t`` itself) and
    ``shared_reg`` (``shape`` rows, the shared block itself, counted in every frame), each plain squares
    (:data:`bundlebody.energy.robust.SQUARED`, ``r^2 / 2``) at term weight 2, so the energy is the module
    docstring's ``sum w r^2`` as written."""

    rig_at: Callable[[torch.Tensor, bool], object]
    subtree: torch.Tensor
    targets: torch.Tensor  # (F, 17, 3) camera frame, m (0 where missing)
    weights: torch.Tensor  # (F, 51) per residual row
    reg: torch.Tensor  # (n,) Tikhonov weights on z_t
    shared_reg: torch.Tensor  # (P,) on the shared block, per frame
    free: torch.Tensor  # (P,) bool: the shared unknowns that move (none: the shared block is held)

    @property
    def solve_shared(self) -> bool:
        return bool(self.free.any())

    def terms(self, x, keypoints: torch.Tensor | None = None) -> tuple[Term, ...]:
        """The energy's terms at ``x`` (``keypoints (F, 17, 3)``: the rig's at ``x`` when the caller has them)."""
        pose, trans, shared = x
        F = pose.shape[0]
        if keypoints is None:
            keypoints = rig_keypoints(self.rig_at(shared, False), pose, trans)
        z = torch.cat([pose.reshape(F, -1), trans], 1)
        blocks = (
            ("joints", Block("points", (keypoints - self.targets).reshape(F, -1), self.weights, SQUARED)),
            ("pose_reg", Block("unknowns", z, self.reg, SQUARED)),
            ("shared_reg", Block("shape", shared[None], self.shared_reg, SQUARED)),
        )
        return tuple(Term(name, (block,), 2.0, F) for name, block in blocks)

    def energy(self, x) -> torch.Tensor:
        """The energy (a 0-d tensor, differentiable through the poses and translations)."""
        return sum(term.per_frame.sum() for term in self.terms(x))

    def evaluate(self, x) -> _Cost:
        return _Cost(float(self.energy(x)))

    def linearise(self, x, curvature: str, current: _Cost | None):
        """The system of the energy as written (``H = 2 J^T W J + 2 diag(reg)``, ``g = 2 J^T W r + 2 reg z``),
        assembled term by term from :meth:`terms`."""
        del curvature  # plain squares: IRLS and exact curvature agree
        t0 = time.perf_counter()
        pose, trans, shared = x
        F, B = pose.shape[:2]
        n = 3 * B + 3
        jac = rig_jacobians(self.rig_at(shared, self.solve_shared), pose, trans, subtree=self.subtree)
        t1 = time.perf_counter()
        Jf = torch.cat([jac.d_pose.reshape(F, -1, 3 * B), jac.d_translation.reshape(1, -1, 3).expand(F, -1, 3)], -1)  # (F, 51, n)
        free = self.free.to(pose.dtype)
        Js = jac.d_shape.reshape(F, -1, shared.shape[0]) * free if self.solve_shared else None  # held: zero columns
        acc = Accumulator(F, n, shared.shape[0] if self.solve_shared else 0, pose.dtype)
        for term in self.terms(x, jac.keypoints):
            (block,) = term.blocks
            d, c = block.derivatives("exact")
            d, c = term.weight * d, term.weight * c
            if block.space == "points":
                acc.unary(Jf, Js, d, c)
            elif block.space == "unknowns":
                acc.own(d, c)
            elif block.space == "shape" and self.solve_shared:  # a held entry gets no gradient, so no step
                acc.shared(d * free, c, F)
        t2 = time.perf_counter()
        return acc.system(), current if current is not None else self.evaluate(x), {"jacobian_s": t1 - t0, "assembly_s": t2 - t1}

    def retract(self, x, dz: torch.Tensor, db: torch.Tensor):
        """The step, its rotations taken to canonical vectors (a whole turn moves no joint; only the pose
        regulariser, which then measures the real angle, can tell, and it can only drop)."""
        pose, trans, shared = x
        F, B = pose.shape[:2]
        new_shared = shared + db if self.solve_shared else shared
        return canonical_rotvec(pose + dz[:, : 3 * B].reshape(F, B, 3)), trans + dz[:, 3 * B :], new_shared


def retargeting_problem(
    body,
    targets: np.ndarray,
    glitch: np.ndarray | None = None,
    *,
    pose_reg: float = 1e-4,
    shape_reg: float = 1e-4,
    offset_reg: float = 0.05,
    toe_weight: float = 0.5,
    shape: torch.Tensor | np.ndarray | None = None,
    fit_shape: bool = True,
    fit_offsets: bool = True,
    name: str = "",
) -> tuple[_RetargetLeastSquares, tuple[torch.Tensor, torch.Tensor, torch.Tensor], np.ndarray]:
    """The retargeting energy on camera-frame std17 ``targets (F, 17, 3)`` (NaN = missing; arguments as
    :func:`retarget`'s), its starting point ``(pose (F, B, 3), translation (F, 3), shared (P,))`` and the
    frames that count, ``valid (F,)`` (not a glitch, every joint but the toes finite)."""
    dtype = torch.float64
    X_np = np.asarray(targets, dtype=np.float64)
    F = X_np.shape[0]
    if X_np.shape != (F, len(STD17_NAMES), 3) or F < 1:
        raise BundleBodyError(f"targets must be (F, 17, 3), got {X_np.shape}", where=name or None)
    glitch = np.zeros(F, dtype=bool) if glitch is None else np.asarray(glitch, dtype=bool)
    finite = np.isfinite(X_np).all(-1)  # (F, 17)
    valid = ~glitch & finite[:, list(NON_TOE_STD17)].all(-1)
    joint_w = np.ones(len(STD17_NAMES))
    joint_w[list(TOE_STD17)] = toe_weight
    W_np = np.where(finite & valid[:, None], joint_w[None], 0.0)
    X = torch.from_numpy(np.nan_to_num(X_np, nan=0.0))
    w = torch.from_numpy(W_np).repeat_interleave(3, dim=1)  # (F, 51) per residual row

    B = len(body.optimised_bones)
    S = body.shape_dim
    P = S + (OFFSET_DIM if fit_offsets else 0)  # the shared unknowns: shape, then joint offsets
    n = 3 * B + 3
    shared = torch.zeros(P, dtype=dtype)
    if shape is not None:
        shared[:S] = torch.as_tensor(shape, dtype=dtype)
    free = torch.zeros(P, dtype=torch.bool)
    free[:S] = fit_shape
    free[S:] = True
    shared_reg = torch.full((P,), shape_reg, dtype=dtype)  # per frame (the ``shape`` space counts it in every one)
    shared_reg[S:] = offset_reg

    def rig_at(x: torch.Tensor, derivatives: bool):
        rig = body.keypoint_rig(x[:S], "std17", shape_derivatives=derivatives).to(dtype)
        if fit_offsets:
            rig = _with_offsets(rig, x[S:], derivatives)
        return rig

    # Initial guess: root from the body frame, translation at the pelvis, every other bone at zero.
    rig0 = rig_at(shared, False)
    rest = rig_keypoints(rig0, torch.zeros(1, B, 3, dtype=dtype))[0].numpy()
    pose = torch.zeros(F, B, 3, dtype=dtype)
    pose[:, 0] = canonical_rotvec(torch.from_numpy(_initial_root(rest, np.where(valid[:, None, None], X_np, np.nan))))
    pelvis = np.where(finite[:, 0:1], X_np[:, 0], np.nan)
    if np.isfinite(pelvis).any():
        idx = np.flatnonzero(np.isfinite(pelvis).all(-1))
        nearest = idx[np.clip(np.searchsorted(idx, np.arange(F)), 0, len(idx) - 1)]
        pelvis = pelvis[nearest]
    else:
        pelvis = np.zeros((F, 3))
    trans = torch.from_numpy(pelvis.copy())

    reg = torch.full((n,), pose_reg, dtype=dtype)
    reg[:3] = 1e-9  # root rotation and translation: only enough to keep empty frames definite
    reg[3 * B :] = 1e-9
    problem = _RetargetLeastSquares(rig_at, subtree_matrix(rig0.parents), X, w, reg, shared_reg, free)
    return problem, (pose, trans, shared), valid
