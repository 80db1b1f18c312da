"""The normal equations' structure: block-tridiagonal over frames, plus one dense shape block (an "arrow").

    [ D_0  L_0^T                 | C_0 ]   [dz_0]     [g_0]
    [ L_0  D_1   L_1^T           | C_1 ]   [dz_1]     [g_1]
    [      ...   ...    ...      | ... ] . [ .. ] = - [...]
    [            L_T-2  D_T-1    | C_T-1]  [dz_T-1]   [g_T-1]
    [ C_0^T ...         C_T-1^T  | E   ]   [db  ]     [g_b]

``D_t`` (n x n) couples frame t with itself, ``L_t = H[t+1, t]`` neighbouring frames, ``C_t`` (n x S)
frame t with the shape, ``E`` (S x S) the shape with itself. Solved in O(T) by block Cholesky over
frames (the Thomas recursion) with all right-hand sides at once, then a Schur complement on the shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.linalg.blas import dgemm as _dgemm
from scipy.linalg.blas import dsyrk as _dsyrk
from scipy.linalg.blas import dtrsm as _dtrsm
from scipy.linalg.lapack import dpotrf as _dpotrf


@dataclass(frozen=True)
class ArrowSystem:
    """The assembled Gauss-Newton system (float64).

    Attributes:
        diagonal: ``(T, n, n)`` D_t.
        lower: ``(T-1, n, n)`` L_t = H[t+1, t].
        frame_shape: ``(T, n, S)`` C_t.
        shape_shape: ``(S, S)`` E.
        gradient_frames: ``(T, n)``.
        gradient_shape: ``(S,)``.
    """

    diagonal: torch.Tensor
    lower: torch.Tensor
    frame_shape: torch.Tensor
    shape_shape: torch.Tensor
    gradient_frames: torch.Tensor
    gradient_shape: torch.Tensor

    def dense(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The full matrix ``(T n + S, T n + S)`` and gradient (for tests and tiny problems)."""
        T, n, _ = self.diagonal.shape
        S = self.shape_shape.shape[0]
        N = T * n + S
        H = torch.zeros(N, N, dtype=self.diagonal.dtype)
        for t in range(T):
            H[t * n : (t + 1) * n, t * n : (t + 1) * n] = self.diagonal[t]
            if t + 1 < T:
                H[(t + 1) * n : (t + 2) * n, t * n : (t + 1) * n] = self.lower[t]
                H[t * n : (t + 1) * n, (t + 1) * n : (t + 2) * n] = self.lower[t].T
            H[t * n : (t + 1) * n, T * n :] = self.frame_shape[t]
            H[T * n :, t * n : (t + 1) * n] = self.frame_shape[t].T
        H[T * n :, T * n :] = self.shape_shape
        g = torch.cat([self.gradient_frames.reshape(-1), self.gradient_shape])
        return H, g


def damping_diagonal(system: ArrowSystem, min_diagonal: float, isotropic: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The damping scale of every unknown: Marquardt's ``diag(H)``, floored at ``min_diagonal``, plus an
    isotropic part: ``isotropic`` times the mean diagonal of the unknown's column in the frame block.

    The isotropic part damps directions that are nearly null although each coordinate is not (a distal
    bone's twist about its own axis moves no keypoint), which Marquardt's scaling alone leaves undamped.
    Returns ``(T, n)`` and ``(S,)``.
    """
    d = torch.diagonal(system.diagonal, dim1=-2, dim2=-1)
    e = torch.diagonal(system.shape_shape)
    d_scale = d.clamp_min(min_diagonal) + isotropic * d.mean(0, keepdim=True)
    e_scale = e.clamp_min(min_diagonal)
    return d_scale, e_scale


def damped(system: ArrowSystem, damping: float, min_diagonal: float, isotropic: float = 0.0,
           scales: tuple[torch.Tensor, torch.Tensor] | None = None) -> ArrowSystem:  # fmt: skip
    """Levenberg-Marquardt damping: add ``damping * damping_diagonal(...)`` to the diagonal (``scales``: that
    diagonal when already computed for this system, as the solver does once per linearisation)."""
    d_scale, e_scale = damping_diagonal(system, min_diagonal, isotropic) if scales is None else scales
    D = system.diagonal.clone()  # one copy, its diagonal raised in place (diag_embed built a second (T, n, n))
    torch.diagonal(D, dim1=-2, dim2=-1).add_(damping * d_scale)
    E = system.shape_shape.clone()
    torch.diagonal(E).add_(damping * e_scale)
    return ArrowSystem(D, system.lower, system.frame_shape, E, system.gradient_frames, system.gradient_shape)


def solve_arrow(system: ArrowSystem) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``H [dz; db] = -[g_z; g_b]``; returns ``dz (T, n)``, ``db (S,)`` (float64, whatever came in).

    The Thomas recursion over frames calls BLAS and LAPACK directly (SciPy's wrappers: ``dpotrf``, ``dtrsm``,
    ``dsyrk``, ``dgemm``): at n ~ 50 each frame is a handful of small calls, so what a call costs besides its
    flops is what the solve costs, and SciPy's wrappers cost a third of torch's operators (T = 250, n = 51:
    ~15 vs ~35 ms per solve on a 2-core machine). Every block is handed over as the column-major matrix its
    row-major memory already is: ``D_t`` is symmetric, ``L_t``'s memory is ``L_t^T``.

    Raises ``torch.linalg.LinAlgError`` if the (damped) system is not positive definite.
    """
    D = system.diagonal.detach().to(torch.float64).numpy()
    L = system.lower.detach().to(torch.float64).numpy()
    C = system.frame_shape.detach().to(torch.float64).numpy()
    T, n, _ = D.shape
    S = C.shape[-1]
    # Right-hand sides [-g_t, C_t], stored (T, 1 + S, n): each frame's (n, 1 + S) in column-major order.
    rhs = np.concatenate([-system.gradient_frames.detach().to(torch.float64).numpy()[:, None, :], C.transpose(0, 2, 1)], 1)
    chol: list[np.ndarray] = []
    coupling: list[np.ndarray] = [np.empty(0)]  # F_t = chol_{t-1}^-1 L_{t-1}^T (Fortran order), t >= 1
    y: list[np.ndarray] = []
    for t in range(T):
        if t == 0:
            block, right = D[0].T, rhs[0].T
        else:
            F = _dtrsm(1.0, chol[-1], L[t - 1].T, lower=1)
            coupling.append(F)
            block = _dsyrk(-1.0, F, beta=1.0, c=D[t].T, trans=1, lower=1)  # D_t - F^T F (lower half)
            right = _dgemm(-1.0, F, y[-1], 1.0, rhs[t].T, trans_a=1)
        c, info = _dpotrf(block, lower=1, clean=0, overwrite_a=t > 0)
        if info != 0:
            raise torch.linalg.LinAlgError(f"the damped system is not positive definite (frame {t}, LAPACK dpotrf info {info})")
        chol.append(c)
        y.append(_dtrsm(1.0, c, right, lower=1, overwrite_b=t > 0))
    x: list[np.ndarray] = [None] * T  # type: ignore[list-item]
    x[T - 1] = _dtrsm(1.0, chol[T - 1], y[T - 1], lower=1, trans_a=1, overwrite_b=1)
    for t in range(T - 2, -1, -1):
        x[t] = _dtrsm(1.0, chol[t], _dgemm(-1.0, coupling[t + 1], x[t + 1], 1.0, y[t], overwrite_c=1), lower=1, trans_a=1, overwrite_b=1)
    X = torch.from_numpy(np.stack(x))  # (T, n, 1 + S): H_zz^-1 [-g_z, C]
    if not bool(torch.isfinite(X).all()):
        raise torch.linalg.LinAlgError("the damped system's solution is not finite")
    x_g, x_c = X[..., 0], X[..., 1:]
    if S == 0:
        return x_g, system.gradient_shape.new_zeros(0, dtype=torch.float64)
    C_t = torch.from_numpy(C)
    gradient_shape = system.gradient_shape.detach().to(torch.float64)
    schur = system.shape_shape.detach().to(torch.float64) - torch.einsum("tns,tnr->sr", C_t, x_c)
    rhs_b = -gradient_shape - torch.einsum("tns,tn->s", C_t, x_g)
    db = torch.linalg.solve(schur, rhs_b)
    dz = x_g - torch.einsum("tns,s->tn", x_c, db)
    return dz, db
