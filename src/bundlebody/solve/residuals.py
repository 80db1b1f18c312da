"""What an energy term is: robust residual blocks over the solver's variables.

Every term of eq. 1 -- E_R, E_I, E_J and E_T's 3D, 2D and camera parts -- is built once, by
:func:`bundlebody.solve.problem.build_terms`, as a :class:`Term` of :class:`Block` s: which residual rows it has
and what they are rows *of* (a space), each row's weight, its robust function, a cap on a row's penalty, the
term's weight and its per-frame truncation (the paper's tau). The energy's value
(:func:`bundlebody.solve.problem.energy`) and the Levenberg-Marquardt system (:func:`bundlebody.solve.lm.linearise`:
gradient and Gauss-Newton curvature, assembled by the spaces' known Jacobians) both read that one list, so a term
is never written twice; a new term is one more entry there. A term's per-frame energy is

    weight * min(sum over its blocks and rows of w * min(rho(r), cap), truncation)

with the robust variant's inner mins (the detection, and the initial estimate, each frame is matched to) made
when the term is built.

Spaces, and the residual rows' shapes (``T`` frames, ``K`` keypoints, ``S`` shape parameters):

* ``points``: ``(T, 3K)`` the 3D keypoints ``X_t`` minus a target (m);
* ``image``: ``(T, 2K)`` the projected keypoints ``x_t`` minus a target (reference px);
* ``points_pair``: ``(T - 1, 3K)`` ``X_t - X_t-1``; ``image_pair``: ``(T - 1, 2K)`` ``x_t - x_t-1``;
* ``camera_pair``: ``(T - 1, 3)`` ``(camera_t - camera_t-1) / unit`` (normalised camera units);
* ``shape``: ``(1, S)`` the shape (the shared block) minus a target, counted once in every frame (eq. 8's sum
  over t);
* ``unknowns``: ``(T, n)`` a frame's own unknowns ``z_t`` minus a target (a Tikhonov term; Jacobian: identity).

The video energy's terms live in the first six; retargeting's (``motion.retarget``: joints in ``points``, its
regularisers in ``unknowns`` and ``shape``) are built from the same blocks and assembled by the same
accumulator (``solve.lm.Accumulator``).

A pair row ``(t-1, t)`` belongs to frame t (frame 0 has none).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

from bundlebody.energy.gmm import GaussianMixture
from bundlebody.energy.robust import Robust

SPACES = ("points", "image", "points_pair", "image_pair", "camera_pair", "shape", "unknowns")


@dataclass(frozen=True)
class Block:
    """Robust residual rows of one term in one space.

    Attributes:
        space: one of :data:`SPACES`.
        rows: ``(N, m)`` residuals (``N``: T, T - 1 or 1 by the space; leading dims beyond are allowed for
            the inner mins' candidates, ``(..., m)``).
        weight: row weights, broadcastable to ``rows`` (confidences; 0 drops a row).
        rho: the robust function, element-wise.
        cap: ``(m,)`` a cap on each row's penalty ``rho(r)`` (+inf: none), or None.
    """

    space: str
    rows: torch.Tensor
    weight: torch.Tensor
    rho: Robust
    cap: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.space not in SPACES:
            raise ValueError(f"unknown residual space {self.space!r} (have {', '.join(SPACES)})")

    def penalties(self) -> torch.Tensor:
        """``(N, m)`` ``w * min(rho(r), cap)``."""
        value = self.rho.value(self.rows)
        if self.cap is not None:
            value = torch.minimum(value, self.cap)
        return self.weight * value

    def per_frame(self, frames: int) -> torch.Tensor:
        """``(T,)`` the block's energy in each frame (pairs in their later frame, the shape in every frame)."""
        total = self.penalties().sum(-1)
        if self.space == "shape":
            return total.sum().expand(frames)
        if self.space.endswith("_pair"):
            return torch.cat([total.new_zeros(1), total], 0)
        return total

    def derivatives(self, curvature: str, floor: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """``(N, m)`` ``w rho'(r)`` and ``w`` times the curvature (``"irls"``: ``rho'(r) / r``; ``"exact"``:
        ``rho''(r)``, raised to at least ``floor * rho'(r) / r`` when ``floor > 0``: see
        ``SolverConfig.exact_curvature_floor``), zero on rows at their cap (a capped penalty is constant)."""
        d = self.rho.derivative(self.rows)
        if curvature == "irls":
            c = self.rho.irls_weight(self.rows)
        else:
            c = self.rho.exact_curvature(self.rows)
            if floor > 0:
                c = torch.maximum(c, floor * self.rho.irls_weight(self.rows))
        if self.cap is not None:
            free = (self.rho.value(self.rows) < self.cap).to(self.rows.dtype)
            d, c = d * free, c * free
        return self.weight * d, self.weight * c


@dataclass(frozen=True)
class Term:
    """One term of eq. 1 over ``frames`` frames: its blocks (at least one), weight and per-frame truncation.

    Its sums are computed once, when first asked for (the energy, the inlier test and the solver all read them).
    """

    name: str
    blocks: tuple[Block, ...]
    weight: float
    frames: int
    truncation: float | None = None

    @cached_property
    def inner(self) -> torch.Tensor:
        """``(T,)`` the unweighted, untruncated sum of the blocks in each frame."""
        total = self.blocks[0].per_frame(self.frames)
        for block in self.blocks[1:]:
            total = total + block.per_frame(self.frames)
        return total

    @cached_property
    def per_frame(self) -> torch.Tensor:
        """``(T,)`` the term's energy in each frame."""
        return self.weight * (self.inner if self.truncation is None else self.inner.clamp_max(self.truncation))

    @cached_property
    def active(self) -> torch.Tensor:
        """``(T,)`` 1 in frames below the truncation (the others are constant: no gradient), else 0."""
        inner = self.inner.detach()
        if self.truncation is None:
            return torch.ones_like(inner)
        return (inner < self.truncation).to(inner.dtype)


@dataclass(frozen=True)
class PriorTerm:
    """E_J: the joint-angle GMM's negative log-likelihood above its floor, not a least-squares term.

    Attributes:
        pose: ``(T, D)`` rotation vectors of the non-root optimised bones.
    """

    name: str
    pose: torch.Tensor
    prior: GaussianMixture
    weight: float

    @cached_property
    def per_frame(self) -> torch.Tensor:
        """``(T,)`` ``lambda_J (NLL(theta_t) - floor)`` per frame: the paper's E_J up to a constant (same minimiser), but
        never negative, so E_norm = E / L (eq. 9) cannot run to minus infinity as the motion L -> 0."""
        return self.weight * (self.prior.negative_log_likelihood(self.pose) - self.prior.nll_floor)


@dataclass(frozen=True)
class Terms:
    """:func:`build_terms`' result: the terms, and the matches its inner mins made.

    Attributes:
        terms: the switched-on terms, in :data:`bundlebody.solve.problem.TERM_NAMES` order.
        detected_2d: ``(T, K, 2)`` reference px, confidences ``(T, K)``: the detection each frame is matched to.
        init_3d: ``(T, K, 3)`` m: the initial keypoints each frame is matched to in E_I.
    """

    terms: tuple[Term | PriorTerm, ...]
    detected_2d: torch.Tensor
    confidences: torch.Tensor
    init_3d: torch.Tensor

    def get(self, name: str) -> Term | PriorTerm | None:
        return next((t for t in self.terms if t.name == name), None)


def reprojection_block(projected: torch.Tensor, detected: torch.Tensor, confidence: torch.Tensor, rho: Robust) -> Block:
    """E_R's rows: ``projected (..., K, 2)`` minus ``detected (..., K, 2)`` px, weighted by ``confidence (..., K)``."""
    difference = projected - detected
    rows = difference.reshape(*difference.shape[:-2], -1)
    return Block("image", rows, confidence.repeat_interleave(2, dim=-1), rho)


def reprojection_error(projected: torch.Tensor, detected: torch.Tensor, confidence: torch.Tensor, rho: Robust) -> torch.Tensor:
    """``(...)`` E_R's unweighted, untruncated sum ``sum_i w_i rho(x_i - x_det,i)`` per frame (the paper's inlier
    test compares it with tau_R)."""
    return reprojection_block(projected, detected, confidence, rho).penalties().sum(-1)


__all__ = ["SPACES", "Block", "PriorTerm", "Term", "Terms", "reprojection_block", "reprojection_error"]
