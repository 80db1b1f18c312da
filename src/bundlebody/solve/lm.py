"""Structured Levenberg-Marquardt for the whole-video energy: its Gauss-Newton system, and ``solve_lm``.

Per iteration (the loop is ``solve.levenberg_marquardt``'s, shared with retargeting): one linearisation from
the fast keypoint path's analytic Jacobians (batched over frames), Huber curvature from IRLS weights until
steps stop paying (then exact curvature, floored at a share of the IRLS weight), the damped normal equations
assembled per frame and per neighbouring pair, one O(T) block-tridiagonal solve with a Schur complement on the shape, and steps accepted
only when the true energy decreases (Nielsen's damping rule). The gradient is always exact, so the fixed
point is the energy's true minimum. Rotation vectors are kept within one turn (``canonical_chart``).

Unknowns per frame ``z_t = [pose (3B), camera (3)]``, camera in reference pixels; plus the clip's shape.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import torch

from bundlebody.body.rig import rig_jacobians, subtree_matrix
from bundlebody.body.rotations import wrap_rotvec
from bundlebody.camera import projection_jacobians
from bundlebody.config import SolverConfig
from bundlebody.solve.blocks import ArrowSystem
from bundlebody.solve.levenberg_marquardt import IterationRecord, SolveReport, levenberg_marquardt
from bundlebody.solve.problem import BodyParams, EnergyBreakdown, Problem, energy
from bundlebody.solve.residuals import PriorTerm


class Accumulator:
    """Gauss-Newton blocks being summed term by term (see ``blocks.ArrowSystem``): ``T`` frames of ``n``
    unknowns, a shared block of ``S``. Each method adds one residual space's rows (``solve.residuals.SPACES``)
    from their derivative and curvature weights (``Block.derivatives``, energy weights folded in)."""

    def __init__(self, T: int, n: int, S: int, dtype: torch.dtype) -> None:
        self.D = torch.zeros(T, n, n, dtype=dtype)
        self.L = torch.zeros(max(T - 1, 0), n, n, dtype=dtype)
        self.C = torch.zeros(T, n, S, dtype=dtype)
        self.E = torch.zeros(S, S, dtype=dtype)
        self.gz = torch.zeros(T, n, dtype=dtype)
        self.gb = torch.zeros(S, dtype=dtype)

    def unary(self, J: torch.Tensor, Jb: torch.Tensor | None, d: torch.Tensor, w: torch.Tensor) -> None:
        """Residuals of one frame each: ``J (T, m, n)``, ``Jb (T, m, S)``, derivative ``d = rho'(r) (T, m)``,
        curvature weights ``w (T, m)`` (energy weights already folded into d and w)."""
        Jt = J.transpose(1, 2)
        Jw = J * w[..., None]
        self.D.baddbmm_(Jt, Jw)
        self.gz.add_(torch.bmm(Jt, d[..., None]).squeeze(-1))
        if Jb is not None:
            self.C.baddbmm_(Jw.transpose(1, 2), Jb)
            self._shape_terms(Jb, d, w)

    def own(self, d: torch.Tensor, w: torch.Tensor) -> None:
        """``unknowns`` rows ``z_t - target``: their Jacobian is the identity on frame t's unknowns; ``d, w (T, n)``."""
        self.D.diagonal(dim1=1, dim2=2).add_(w)
        self.gz.add_(d)

    def shared(self, d: torch.Tensor, w: torch.Tensor, frames: torch.Tensor | float) -> None:
        """``shape`` rows ``b - target`` (``d, w (1, S)``), counted in ``frames`` frames (eq. 8's sum over t):
        the identity on the shared block."""
        self.gb += frames * d[0]
        self.E += torch.diag(frames * w[0])

    def own_steps(self, d: torch.Tensor, w: torch.Tensor, columns: slice, unit: float) -> None:
        """Rows ``(z_t - z_t-1)[columns] / unit`` for t = 1..T-1 (``d, w (T-1, m)``): steps of some of a frame's
        own unknowns, whose Jacobian is ``1 / unit`` on those columns of frame t and ``-1 / unit`` of frame t-1
        (added straight onto the diagonals: as products of mostly-zero Jacobians they cost more than the rest)."""
        k = 1.0 / unit
        cw, cd = w * (k * k), d * k
        own = self.D.diagonal(dim1=1, dim2=2)[:, columns]  # (T, m) views
        own[1:] += cw
        own[:-1] += cw
        self.L.diagonal(dim1=1, dim2=2)[:, columns] -= cw
        self.gz[1:, columns] += cd
        self.gz[:-1, columns] -= cd

    def keypoint_terms(
        self,
        P: torch.Tensor,
        Q: torch.Tensor,
        cam: torch.Tensor,
        s: torch.Tensor,
        unary3: tuple[torch.Tensor, torch.Tensor],
        unary2: tuple[torch.Tensor, torch.Tensor] | None,
        pair3: tuple[torch.Tensor, torch.Tensor],
        pair2: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> None:
        """Every keypoint term at once, on the rows of the 3D keypoints ``X (T, r = 3K)``.

        ``P (T, r, 3B)`` and ``Q (T, r, S)`` are d X / d pose and d X / d shape. A 2D row ``x = s X_xy + t``
        is the same row scaled by ``s``, plus the camera columns ``cam (T, r, 3)`` = d x / d [s, tx, ty]
        (zero on z rows), so 2D terms come in the same ``(T, r)`` layout (zero on z rows) and the pose block
        of all terms together is one product with ``r`` rows (``s^2 W2`` folded into the row weights).
        Each term is ``(d, w)``: ``rho'`` and curvature weights, energy weights folded in; unary ``(T, r)``
        (3D: E_I, 2D: E_R), pair ``(T-1, r)`` for ``row(z_t) - row(z_t-1)`` (E_T's 3D and 2D parts).
        A frame's rows enter its own block with weight ``unary + pair before + pair after``.
        ``unary2`` and ``pair2`` None: only the 3D terms (a perspective camera's 2D terms are not scaled 3D
        rows; :meth:`image_terms` assembles them).
        """
        T, _, nb = P.shape
        S = Q.shape[-1]
        image = unary2 is not None and pair2 is not None
        W3, G3 = unary3[1].clone(), unary3[0].clone()
        families = [(W3, G3, pair3)]
        if image:
            W2, G2 = unary2[1].clone(), unary2[0].clone()
            families.append((W2, G2, pair2))
        if T > 1:
            for W, G, (pd, pw) in families:
                W[1:] += pw
                W[:-1] += pw
                G[1:] += pd
                G[:-1] -= pd
        sc = s[:, None]
        Pt, camt = P.transpose(1, 2), cam.transpose(1, 2)
        D = self.D
        # (products into fresh tensors, then one strided add: baddbmm_ into a block view loops per frame)
        D[:, :nb, :nb] += torch.bmm(Pt, P * ((W3 + sc * sc * W2) if image else W3)[..., None])
        # (skinny products are taken row-first, as (v^T P)^T: torch's batched product is several times slower
        # with the transposed P on the left than with P on the right)
        self.gz[:, :nb] += torch.bmm(((G3 + sc * G2) if image else G3)[:, None], P)[:, 0]
        if image:
            pose_camera = torch.bmm((cam * (sc * W2)[..., None]).transpose(1, 2), P).transpose(1, 2)  # (T, 3B, 3)
            D[:, :nb, nb:] += pose_camera
            D[:, nb:, :nb] += pose_camera.transpose(1, 2)
            D[:, nb:, nb:] += torch.bmm(camt, cam * W2[..., None])
            self.gz[:, nb:] += torch.bmm(camt, G2[..., None]).squeeze(-1)
        # Shape: 3D rows Q, 2D rows s Q.  C_t = J_t^T [W_t Jb_t - P_t Jb_t-1 - P_t+1 Jb_t+1] per row family.
        M3 = Q * W3[..., None]
        shape_families = [(M3, Q, unary3, pair3)]
        if image:
            SQ = s[:, None, None] * Q
            M2 = SQ * W2[..., None]
            shape_families.append((M2, SQ, unary2, pair2))
        for _, J, (ud, uw), _ in shape_families:
            self.E.addmm_((J * uw[..., None]).reshape(-1, S).T, J.reshape(-1, S))
            self.gb.addmv_(J.reshape(-1, S).T, ud.reshape(-1))
        if T > 1:
            p3w = pair3[1]
            sa, sb = sc[1:], sc[:-1]
            L = self.L
            if image:
                p2w = pair2[1]
                L[:, :nb, :nb] -= torch.bmm(Pt[1:], P[:-1] * (p3w + sa * sb * p2w)[..., None])
                L[:, :nb, nb:] -= torch.bmm((cam[:-1] * (sa * p2w)[..., None]).transpose(1, 2), P[1:]).transpose(1, 2)
                L[:, nb:, :nb] -= torch.bmm(camt[1:], P[:-1] * (sb * p2w)[..., None])
                L[:, nb:, nb:] -= torch.bmm(camt[1:], cam[:-1] * p2w[..., None])
            else:
                L[:, :nb, :nb] -= torch.bmm(Pt[1:], P[:-1] * p3w[..., None])
            for M, J, _, (pd, pw) in shape_families:
                M[1:] -= J[:-1] * pw[..., None]
                M[:-1] -= J[1:] * pw[..., None]
                Bd = (J[1:] - J[:-1]).reshape(-1, S)
                self.E.addmm_((Bd * pw.reshape(-1, 1)).T, Bd)
                self.gb.addmv_(Bd.T, pd.reshape(-1))
        if image:
            self.C[:, :nb] += torch.bmm((M3 + sc[..., None] * M2).transpose(1, 2), P).transpose(1, 2)
            self.C[:, nb:] += torch.bmm(camt, M2)
        else:
            self.C[:, :nb] += torch.bmm(M3.transpose(1, 2), P).transpose(1, 2)

    def image_terms(
        self,
        P2: torch.Tensor,
        Q2: torch.Tensor,
        cam2: torch.Tensor,
        unary: tuple[torch.Tensor, torch.Tensor],
        pair: tuple[torch.Tensor, torch.Tensor],
    ) -> None:
        """The 2D keypoint terms on their own image rows ``x (T, R = 2K)``, for a projection whose Jacobian is
        not ``s`` times the 3D rows' (perspective): ``P2 (T, R, 3B)``, ``Q2 (T, R, S)``, ``cam2 (T, R, 3)`` are
        d x / d pose, shape and camera. ``unary (T, R)`` (E_R) and ``pair (T-1, R)`` (E_T's 2D part, on
        ``x_t - x_t-1``) as ``(d, w)``, as in :meth:`keypoint_terms`."""
        T = P2.shape[0]
        Z = torch.cat([P2, cam2], -1)  # (T, R, n): d x / d z_t
        W, G = unary[1].clone(), unary[0].clone()
        if T > 1:
            pd, pw = pair
            W[1:] += pw
            W[:-1] += pw
            G[1:] += pd
            G[:-1] -= pd
        Zt = Z.transpose(1, 2)
        self.D += torch.bmm(Zt, Z * W[..., None])
        self.gz += torch.bmm(G[:, None], Z)[:, 0]
        S = Q2.shape[-1]
        self.E.addmm_((Q2 * unary[1][..., None]).reshape(-1, S).T, Q2.reshape(-1, S))
        self.gb.addmv_(Q2.reshape(-1, S).T, unary[0].reshape(-1))
        M = Q2 * W[..., None]
        if T > 1:
            self.L -= torch.bmm(Zt[1:], Z[:-1] * pw[..., None])
            M[1:] -= Q2[:-1] * pw[..., None]
            M[:-1] -= Q2[1:] * pw[..., None]
            Bd = (Q2[1:] - Q2[:-1]).reshape(-1, S)
            self.E.addmm_((Bd * pw.reshape(-1, 1)).T, Bd)
            self.gb.addmv_(Bd.T, pd.reshape(-1))
        self.C += torch.bmm(M.transpose(1, 2), Z).transpose(1, 2)

    def _shape_terms(self, Jb: torch.Tensor, d: torch.Tensor, w: torch.Tensor) -> None:
        S = Jb.shape[-1]
        flat = Jb.reshape(-1, S)
        self.E.addmm_((flat * w.reshape(-1, 1)).T, flat)
        self.gb.addmv_(flat.T, d.reshape(-1))

    def system(self) -> ArrowSystem:
        return ArrowSystem(self.D, self.L, self.C, self.E, self.gz, self.gb)


def linearise(
    problem: Problem, params: BodyParams, curvature: str = "irls", current: EnergyBreakdown | None = None, floor: float = 0.0
) -> tuple[ArrowSystem, EnergyBreakdown, dict[str, float]]:
    """The Gauss-Newton system at ``params`` and the energy there (``curvature``: ``"irls"`` or ``"exact"``;
    ``floor``: the exact curvature's floor, ``SolverConfig.exact_curvature_floor``; 0: exact).

    ``current``: the energy at ``params`` when the caller has it (LM's accepted trial point), so it is not
    evaluated twice; its residual rows are those the system is assembled from.
    """
    t0 = time.perf_counter()
    if current is not None and current.rig is not None and current.rig.d_heads is not None:
        rig = current.rig  # the trial LM accepted was evaluated with the shape derivatives
    else:
        rig = problem.body.keypoint_rig(params.shape, "coco17", shape_derivatives=True).to(torch.float64)
    jac = rig_jacobians(rig, params.pose, subtree=_subtree(rig))
    t1 = time.perf_counter()
    T, K = jac.keypoints.shape[:2]
    B = params.pose.shape[1]
    n = 3 * B + 3
    S = params.shape.shape[0]
    X = jac.keypoints
    s = params.camera[:, 0]
    perspective = problem.focal is not None
    # Weak perspective: every keypoint term lives on the rows of X (3K), 2D rows being s X_xy + t (see
    # Accumulator.keypoint_terms). Perspective: the 2D terms get their own image rows (image_terms).
    r3 = 3 * K
    P = jac.d_pose.reshape(T, r3, 3 * B)
    Q = jac.d_shape.reshape(T, r3, S)
    cam = X.new_zeros(T, K, 3, 3)  # d x / d [s, tx, ty] on the x and y rows
    cam[:, :, 0, 0] = X[..., 0]
    cam[:, :, 1, 0] = X[..., 1]
    cam[:, :, 0, 1] = 1.0
    cam[:, :, 1, 2] = 1.0
    cam = cam.reshape(T, r3, 3)

    def on_rows(v: torch.Tensor) -> torch.Tensor:  # (T', 2K) 2D quantities -> (T', 3K), zero on z rows
        if perspective:
            return v
        out = v.new_zeros(v.shape[0], K, 3)
        out[..., :2] = v.reshape(v.shape[0], K, 2)
        return out.reshape(v.shape[0], r3)

    acc = Accumulator(T, n, S, X.dtype)
    if current is None:
        current = energy(problem, params, rig, keypoints_3d=X)
    r2 = 2 * K if perspective else r3
    unary3, pair3 = (X.new_zeros(T, r3), X.new_zeros(T, r3)), (X.new_zeros(T - 1, r3), X.new_zeros(T - 1, r3))
    unary2, pair2 = (X.new_zeros(T, r2), X.new_zeros(T, r2)), (X.new_zeros(T - 1, r2), X.new_zeros(T - 1, r2))
    rows_of = {"points": (unary3, lambda v: v), "image": (unary2, on_rows), "points_pair": (pair3, lambda v: v),
               "image_pair": (pair2, on_rows)}  # fmt: skip
    # Every term as the energy defines it (solve/problem.build_terms): each block's rho' and curvature, scaled by
    # the term's weight in its untruncated frames, summed into the rows of its space.
    for term in current.residuals.terms:
        if isinstance(term, PriorTerm):
            _, grad, curv = term.prior.nll_gradient_curvature(term.pose)
            acc.gz[:, 3 : 3 * B] += term.weight * grad
            acc.D[:, 3 : 3 * B, 3 : 3 * B] += term.weight * curv
            continue
        active = term.weight * term.active  # (T,)
        for block in term.blocks:
            d, c = block.derivatives(curvature, floor)
            if block.space == "shape":  # one row set, counted in every (untruncated) frame
                acc.shared(d, c, active.sum())
            elif block.space == "camera_pair":
                acc.own_steps(active[1:, None] * d, active[1:, None] * c, slice(n - 3, n), problem.camera_unit)
            else:
                (gradient, weight), place = rows_of[block.space]
                scale = (active[1:] if block.space.endswith("_pair") else active)[:, None]
                gradient += place(scale * d)
                weight += place(scale * c)
    if perspective:
        dx_dX, dx_dcam = projection_jacobians(X, params.camera, problem.focal, problem.principal)  # (T, K, 2, 3)
        P2 = torch.matmul(dx_dX, P.reshape(T, K, 3, 3 * B)).reshape(T, 2 * K, 3 * B)
        Q2 = torch.matmul(dx_dX, Q.reshape(T, K, 3, S)).reshape(T, 2 * K, S)
        acc.keypoint_terms(P, Q, cam, s, unary3, None, pair3, None)
        acc.image_terms(P2, Q2, dx_dcam.reshape(T, 2 * K, 3), unary2, pair2)
    else:
        acc.keypoint_terms(P, Q, cam, s, unary3, unary2, pair3, pair2)
    t2 = time.perf_counter()
    return acc.system(), current, {"jacobian_s": t1 - t0, "assembly_s": t2 - t1}


_SUBTREES: dict[int, torch.Tensor] = {}


def _subtree(rig) -> torch.Tensor:
    key = hash(tuple(rig.parents.tolist()))
    if key not in _SUBTREES:
        _SUBTREES[key] = subtree_matrix(rig.parents)
    return _SUBTREES[key]


def _apply_step(problem: Problem, params: BodyParams, dz: torch.Tensor, db: torch.Tensor) -> BodyParams:
    T, B = params.pose.shape[:2]
    return BodyParams(
        shape=params.shape + db,
        pose=canonical_chart(problem, params.pose + dz[:, : 3 * B].reshape(T, B, 3)),
        camera=params.camera + dz[:, 3 * B :],
    )


def canonical_chart(problem: Problem, pose: torch.Tensor) -> torch.Tensor:
    """``pose (T, B, 3)`` with every rotation vector past pi moved to the same rotation's vector within pi.

    A whole turn changes no keypoint, so only E_J could tell the two apart; the shipped priors are fitted
    on canonical vectors (retarget version rt2, ``bundlebody.prior.health`` checks that every component's
    mean lies within one turn), so the wrapped vector is the one the prior means, and every bone is wrapped
    unconditionally. (Until issue 18 the non-root bones were wrapped only where that prior, fitted on
    vectors many turns out, scored the wrapped frame at least as well.) Without this, unobservable twists
    (clavicle against shoulder, a forearm about its own axis) drift to many turns, where the rotation
    vector's Jacobian is nearly singular, and LM crawls there for tens of iterations (the solver benchmark
    at T = 250). ``problem`` is unused; it stays in the signature for callers.
    """
    del problem
    return wrap_rotvec(pose)


@dataclass(frozen=True)
class VideoLeastSquares:
    """The whole-video energy as :class:`bundlebody.solve.levenberg_marquardt.LeastSquares` (variables: ``BodyParams``)."""

    problem: Problem
    curvature_floor: float = 0.0  # SolverConfig.exact_curvature_floor

    def evaluate(self, params: BodyParams) -> EnergyBreakdown:
        # With the shape derivatives: most trials are accepted, and the next linearisation then reuses this rig.
        rig = self.problem.body.keypoint_rig(params.shape, "coco17", shape_derivatives=True).to(torch.float64)
        return energy(self.problem, params, rig)

    def linearise(self, params: BodyParams, curvature: str, current: EnergyBreakdown | None):
        return linearise(self.problem, params, curvature, current, self.curvature_floor)

    def retract(self, params: BodyParams, dz: torch.Tensor, db: torch.Tensor) -> BodyParams:
        return _apply_step(self.problem, params, dz, db)


def solve_lm(
    problem: Problem,
    start: BodyParams | None = None,
    config: SolverConfig = SolverConfig(),
    progress: Callable[[IterationRecord], None] | None = None,
) -> tuple[BodyParams, SolveReport]:
    """Minimise the problem's energy from ``start`` (default: its initialisation); returns params (solver units).

    ``progress`` is called with each iteration's record (the CLI draws its progress bar from it).
    """
    torch.set_num_threads(config.threads)
    params = (start or problem.init).to(torch.float64).detach()
    return levenberg_marquardt(VideoLeastSquares(problem, config.exact_curvature_floor), params, config, progress)
