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

import torch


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


def damped(system: ArrowSystem, damping: float, min_diagonal: float, isotropic: float = 0.0) -> ArrowSystem:
    """Levenberg-Marquardt damping: add ``damping * damping_diagonal(...)`` to the diagonal."""
    d_scale, e_scale = damping_diagonal(system, min_diagonal, isotropic)
    D = system.diagonal + torch.diag_embed(damping * d_scale)
    E = system.shape_shape + torch.diag(damping * e_scale)
    return ArrowSystem(D, system.lower, system.frame_shape, E, system.gradient_frames, system.gradient_shape)


def solve_arrow(system: ArrowSystem) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``H [dz; db] = -[g_z; g_b]``; returns ``dz (T, n)``, ``db (S,)``.

    Raises ``torch.linalg.LinAlgError`` if the (damped) system is not positive definite.
    """
    D, L, C = system.diagonal, system.lower, system.frame_shape
    T, n, _ = D.shape
    S = C.shape[-1]
    rhs = torch.cat([-system.gradient_frames[..., None], C], -1)  # (T, n, 1 + S)
    # Per-frame blocks as lists and fused multiply-adds: at n ~ 50 each step is a handful of small LAPACK
    # calls, so the number of torch operations per frame is what the solve costs.
    D_t, L_t, rhs_t = D.unbind(0), L.transpose(1, 2).unbind(0), rhs.unbind(0)
    chol = [torch.linalg.cholesky(D_t[0])]
    coupling: list[torch.Tensor] = []  # F_t = chol_{t-1}^-1 L_{t-1}^T, so E_t = F_t^T
    y = [torch.linalg.solve_triangular(chol[0], rhs_t[0], upper=False)]
    for t in range(1, T):
        F = torch.linalg.solve_triangular(chol[-1], L_t[t - 1], upper=False)
        Ft = F.T
        chol.append(torch.linalg.cholesky(torch.addmm(D_t[t], Ft, F, alpha=-1.0)))
        coupling.append(F)
        y.append(torch.linalg.solve_triangular(chol[-1], torch.addmm(rhs_t[t], Ft, y[-1], alpha=-1.0), upper=False))
    x = [torch.linalg.solve_triangular(chol[-1].T, y[-1], upper=True)]
    for t in range(T - 2, -1, -1):
        x.append(torch.linalg.solve_triangular(chol[t].T, torch.addmm(y[t], coupling[t], x[-1], alpha=-1.0), upper=True))
    X = torch.stack(x[::-1])  # (T, n, 1 + S): H_zz^-1 [-g_z, C]
    x_g, x_c = X[..., 0], X[..., 1:]
    if S == 0:
        return x_g, system.gradient_shape.new_zeros(0)
    schur = system.shape_shape - torch.einsum("tns,tnr->sr", C, x_c)
    rhs_b = -system.gradient_shape - torch.einsum("tns,tn->s", C, x_g)
    db = torch.linalg.solve(schur, rhs_b)
    dz = x_g - torch.einsum("tns,s->tn", x_c, db)
    return dz, db
