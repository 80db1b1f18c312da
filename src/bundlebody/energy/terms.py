"""The paper's energy terms (eq. 2-8) as small pure functions returning per-frame energies.

Every function takes plain tensors and returns ``(T,)`` energies (for temporal terms, entry ``t`` holds
the pair ``(t-1, t)`` and entry 0 is zero), so each term can be tested alone against a hand computation
and summed by the caller. Units: 2D in reference pixels, 3D in metres, camera in normalised image units.
"""

from __future__ import annotations

import torch

from bundlebody.energy.gmm import GaussianMixture
from bundlebody.energy.robust import Robust


def reprojection_energy(
    projected: torch.Tensor, detected: torch.Tensor, confidence: torch.Tensor, weight: float, rho: Robust
) -> torch.Tensor:
    """E_R per frame: ``lambda_R sum_i w_i rho(x_i - x_det,i)`` (rho element-wise on x and y).

    Args:
        projected: ``(T, K, 2)`` model keypoints projected, px.
        detected: ``(T, K, 2)`` detections, px.
        confidence: ``(T, K)`` detection confidences in [0, 1] (0 = missing).
    """
    return weight * (confidence[..., None] * rho.value(projected - detected)).sum((-1, -2))


def _pair_differences(x: torch.Tensor) -> torch.Tensor:
    """``(T, ...)`` -> ``(T, ...)`` with ``out[t] = x[t] - x[t-1]`` and ``out[0] = 0``."""
    return torch.cat([torch.zeros_like(x[:1]), x[1:] - x[:-1]], 0)


def temporal_keypoint_energy(points: torch.Tensor, weight: float, rho: Robust) -> torch.Tensor:
    """``lambda sum_i rho(P_t,i - P_t-1,i)`` per frame, for 3D ``(T, K, 3)`` or 2D ``(T, K, 2)`` points."""
    return weight * rho.value(_pair_differences(points)).sum((-1, -2))


def temporal_camera_energy(
    camera: torch.Tensor,
    weight: float,
    rho: Robust,
    penalise_scale: bool = True,
    translation_cap: float | None = None,
) -> torch.Tensor:
    """``lambda_3 rho(Omega_t - Omega_t-1)`` per frame, camera ``(T, 3)`` [s, tx, ty] in normalised units.

    ``penalise_scale=False`` drops the scale component; ``translation_cap`` (normalised units) caps each
    translation component's penalty at ``rho(cap)`` (paper §4, robust variant).
    """
    diff = _pair_differences(camera)
    penalty = rho.value(diff)
    if translation_cap is not None:
        cap = rho.value(torch.tensor(translation_cap, dtype=camera.dtype))
        penalty = torch.cat([penalty[:, :1], penalty[:, 1:].clamp_max(cap)], 1)
    if not penalise_scale:
        penalty = penalty[:, 1:]
    return weight * penalty.sum(-1)


def initialisation_energy(
    keypoints_3d: torch.Tensor,
    keypoints_3d_init: torch.Tensor,
    shape: torch.Tensor,
    shape_init: torch.Tensor,
    weight: float,
    shape_weight: float,
    rho_3d: Robust,
    rho_shape: Robust,
) -> torch.Tensor:
    """E_I per frame: ``lambda_I (sum_i rho(X_i - X~_i) + lambda_beta rho(beta - beta~))`` (eq. 8).

    Args:
        keypoints_3d, keypoints_3d_init: ``(T, K, 3)`` m.
        shape, shape_init: ``(S,)`` unconstrained shape (one for the clip; the shape part is counted every frame,
            as the paper's sum over t places it).
    """
    per_frame = rho_3d.value(keypoints_3d - keypoints_3d_init).sum((-1, -2))
    shape_part = rho_shape.value(shape - shape_init).sum()
    return weight * (per_frame + shape_weight * shape_part)


def joint_angle_energy(body_pose: torch.Tensor, prior: GaussianMixture, weight: float) -> torch.Tensor:
    """``lambda_J E_J(theta_t)`` per frame; ``body_pose (T, D)`` rotation vectors of the non-root optimised bones.

    E_J is the GMM's negative log-likelihood measured from its floor (``GaussianMixture.nll_floor``, the
    bound set by the mixture's highest peak): the paper's E_J up to a constant, so the minimiser is the
    same, but never negative, so E_norm = E / L (eq. 9) cannot run to minus infinity as the motion L -> 0.
    """
    return weight * (prior.negative_log_likelihood(body_pose) - prior.nll_floor)


def trajectory_length(keypoints_3d: torch.Tensor) -> torch.Tensor:
    """Denominator of E_norm (eq. 9): ``sum_t sum_i ||X_t,i - X_t-1,i||`` (m), keypoints ``(T, K, 3)``."""
    return _pair_differences(keypoints_3d).norm(dim=-1).sum()
