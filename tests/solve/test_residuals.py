"""solve/residuals.py: each kind of term block against a hand computation (eq. 2-8), truncation, caps, the
GMM term, derivatives against autograd; and E_norm's trajectory length."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from bundlebody.energy.gmm import GaussianMixture
from bundlebody.energy.robust import Robust
from bundlebody.fitting import trajectory_length
from bundlebody.solve.residuals import Block, PriorTerm, Term, reprojection_block

f64 = torch.float64


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=f64)


def _reprojection_case():
    projected = t([[[0.0, 0.0], [10.0, 0.0]], [[1.0, 1.0], [0.0, 0.0]]])
    detected = t([[[1.0, 0.0], [0.0, 0.0]], [[1.0, 4.0], [0.0, -0.5]]])
    confidence = t([[0.5, 1.0], [1.0, 0.0]])
    return projected, detected, confidence


def test_reprojection_energy_huber_with_confidences() -> None:
    # delta 2: frame 0: 0.5 * rho(-1) + 1 * rho(10) = 0.5 * 0.5 + 2 * (10 - 1) = 18.25
    #          frame 1: 1 * (rho(0) + rho(-3)) + 0 * rho(0.5) = 2 * (3 - 1) = 4
    e = Term("E_R", (reprojection_block(*_reprojection_case(), rho=Robust(2.0)),), 0.1, 2).per_frame
    torch.testing.assert_close(e, t([1.825, 0.4]))


def test_reprojection_energy_hinge() -> None:
    # dead 5, delta 2: only the 10 px residual counts: a = 5 -> 2 (5 - 1) = 8
    e = Term("E_R", (reprojection_block(*_reprojection_case(), rho=Robust(2.0, dead=5.0)),), 0.1, 2).per_frame
    torch.testing.assert_close(e, t([0.8, 0.0]))


def test_truncation_caps_each_frames_unweighted_sum_then_weights_it() -> None:
    """The robust variant's tau: frame 0's unweighted 18.25 is cut to 10, frame 1's 4 stays; then times 0.1;
    the truncated frame is constant (no gradient)."""
    term = Term("E_R", (reprojection_block(*_reprojection_case(), rho=Robust(2.0)),), 0.1, 2, truncation=10.0)
    torch.testing.assert_close(term.inner, t([18.25, 4.0]))
    torch.testing.assert_close(term.per_frame, t([1.0, 0.4]))
    torch.testing.assert_close(term.active, t([0.0, 1.0]))


@pytest.mark.parametrize("rho", [Robust(0.5), Robust(2.0, dead=1.0)])
def test_a_blocks_derivative_is_the_gradient_of_its_penalties_and_capped_rows_have_none(rho) -> None:
    g = torch.Generator().manual_seed(0)
    rows = 3 * torch.randn(4, 6, generator=g, dtype=f64)
    weight = torch.rand(4, 6, generator=g, dtype=f64)
    cap = t([0.3, 1.0, float("inf"), 0.3, 1.0, float("inf")])
    for block_cap in (None, cap):
        r = rows.clone().requires_grad_(True)
        (gradient,) = torch.autograd.grad(Block("image", r, weight, rho, block_cap).penalties().sum(), r)
        d, c = Block("image", rows, weight, rho, block_cap).derivatives("exact")
        torch.testing.assert_close(d, gradient, rtol=1e-12, atol=1e-15)
        assert (c >= 0).all() and (Block("image", rows, weight, rho, block_cap).derivatives("irls")[1] >= 0).all()
    with pytest.raises(ValueError, match="unknown residual space 'pixels'"):
        Block("pixels", rows, weight, rho)


def test_the_exact_curvatures_floor_is_a_share_of_the_irls_weight_where_it_is_larger() -> None:
    """Huber delta 2: quadratic rows keep curvature 1, linear rows get ``floor * 2 / |r|`` instead of 0, rows
    in a hinge's dead zone stay 0 (no IRLS weight there either), capped rows stay 0; the derivative is unchanged."""
    rows = t([[0.5, -1.5, 4.0, -8.0]])
    weight = t([[1.0, 2.0, 1.0, 0.5]])
    d0, c0 = Block("image", rows, weight, Robust(2.0)).derivatives("exact")
    d, c = Block("image", rows, weight, Robust(2.0)).derivatives("exact", floor=0.3)
    torch.testing.assert_close(d, d0)
    torch.testing.assert_close(c0, t([[1.0, 2.0, 0.0, 0.0]]))
    torch.testing.assert_close(c, t([[1.0, 2.0, 0.3 * 2 / 4, 0.5 * 0.3 * 2 / 8]]))
    _, irls = Block("image", rows, weight, Robust(2.0)).derivatives("irls", floor=0.3)  # the floor is only the exact's
    torch.testing.assert_close(irls, t([[1.0, 2.0, 0.5, 0.5 * 0.25]]))
    _, hinge = Block("image", t([[3.0, 6.0, 12.0]]), t(1.0), Robust(2.0, dead=5.0)).derivatives("exact", floor=0.3)
    torch.testing.assert_close(hinge, t([[0.0, 1.0, 0.3 * 2 / 12]]))
    capped = Block("image", rows, weight, Robust(2.0), t([0.1, 10.0, 10.0, 1.0])).derivatives("exact", floor=0.3)[1]
    torch.testing.assert_close(capped, t([[0.0, 2.0, 0.3 * 2 / 4, 0.0]]))


def _pairs(points: torch.Tensor, space: str, weight: float, rho: Robust) -> torch.Tensor:
    T = points.shape[0]
    block = Block(space, (points[1:] - points[:-1]).reshape(T - 1, points[0].numel()), t(1.0), rho)
    return Term("E_T", (block,), weight, T).per_frame


def test_temporal_keypoint_energy_3d() -> None:
    X = t([[[0.0, 0.0, 0.0]], [[0.01, 0.0, -0.2]], [[0.01, 0.1, -0.2]]])
    # delta 0.05: pair 1: 0.5e-4 + 0 + 0.05 (0.2 - 0.025) = 0.0088; pair 2: 0.05 (0.1 - 0.025) = 0.00375
    e = _pairs(X, "points_pair", 5.0, Robust(0.05))
    torch.testing.assert_close(e, t([0.0, 0.044, 0.01875]))


def test_temporal_keypoint_energy_2d() -> None:
    x = t([[[0.0, 0.0], [5.0, 5.0]], [[3.0, 0.0], [5.0, 6.0]]])
    # delta 2: kp 0: rho(3) = 2 (3 - 1) = 4; kp 1: rho(1) = 0.5
    e = _pairs(x, "image_pair", 1e-3, Robust(2.0))
    torch.testing.assert_close(e, t([0.0, 4.5e-3]))


def test_temporal_keypoint_energy_one_frame_is_zero() -> None:
    e = _pairs(t([[[1.0, 2.0, 3.0]]]), "points_pair", 5.0, Robust(0.05))
    torch.testing.assert_close(e, t([0.0]))


_CAMERAS = t([[1.0, 0.0, 0.0], [1.05, 0.3, -0.05], [1.05, 0.3, 0.5], [1.55, 0.3, 0.5]])
# delta 0.1, differences: pair 1 (0.05, 0.3, -0.05): 0.00125, 0.025, 0.00125
#                         pair 2 (0, 0, 0.55):        0,       0,     0.05
#                         pair 3 (0.5, 0, 0):         0.045,   0,     0


@pytest.mark.parametrize(
    "penalise_scale, cap, expected",
    [
        (True, None, [0.0, 0.0275, 0.05, 0.045]),
        (False, None, [0.0, 0.02625, 0.05, 0.0]),
        # cap 0.2: rho(0.2) = 0.015 caps the translation parts only (not the scale)
        (True, 0.2, [0.0, 0.00125 + 0.015 + 0.00125, 0.015, 0.045]),
        (False, 0.2, [0.0, 0.015 + 0.00125, 0.015, 0.0]),
    ],
)
def test_temporal_camera_energy(penalise_scale: bool, cap: float | None, expected: list[float]) -> None:
    rho = Robust(0.1)
    limit = None if cap is None else torch.stack([t(float("inf")), rho.value(t(cap)), rho.value(t(cap))])
    block = Block("camera_pair", _CAMERAS[1:] - _CAMERAS[:-1], t([1.0 if penalise_scale else 0.0, 1.0, 1.0]), rho, limit)
    e = Term("E_Tcam", (block,), 2.0, 4).per_frame
    torch.testing.assert_close(e, 2.0 * t(expected))
    # a capped row is constant: no gradient, no curvature
    d, c = block.derivatives("irls")
    if cap is not None:
        assert d[0, 1] == 0 and c[0, 1] == 0 and d[1, 2] == 0 and d[0, 2] != 0


def test_initialisation_energy_counts_shape_every_frame() -> None:
    X = t([[[0.01, 0.0, 0.0]], [[0.0, 0.1, 0.0]]])
    X_init = torch.zeros_like(X)
    shape, shape_init = t([0.5, 3.0]), t([0.0, 0.0])
    # 3D (delta 0.05): frame 0: 0.5e-4; frame 1: 0.05 (0.1 - 0.025) = 0.00375
    # shape (delta 1): 0.125 + (3 - 0.5) = 2.625, times lambda_beta 0.2 = 0.525, in every frame
    blocks = (Block("points", (X - X_init).reshape(2, -1), t(1.0), Robust(0.05)), Block("shape", (shape - shape_init)[None], t(0.2), Robust(1.0)))
    e = Term("E_I", blocks, 10.0, 2).per_frame
    torch.testing.assert_close(e, t([10 * (0.5e-4 + 0.525), 10 * (0.00375 + 0.525)]))


def test_joint_angle_energy_vs_scipy_mixture() -> None:
    w = np.array([0.3, 0.7])
    means = np.array([[0.1, -0.2, 0.3], [-0.4, 0.0, 0.2]])
    covs = np.array([np.diag([0.04, 0.09, 0.01]), [[0.1, 0.02, 0.0], [0.02, 0.05, 0.01], [0.0, 0.01, 0.2]]])
    L = np.linalg.cholesky(np.linalg.inv(covs))
    prior = GaussianMixture(torch.from_numpy(np.log(w)), torch.from_numpy(means), torch.from_numpy(L))
    theta = np.array([[0.0, 0.0, 0.0], [0.5, -0.5, 0.1], [3.0, 3.0, -3.0]])
    e = PriorTerm("E_J", torch.from_numpy(theta), prior, 1e-4).per_frame
    logs = np.stack([np.log(w[k]) + multivariate_normal(means[k], covs[k]).logpdf(theta) for k in range(2)], -1)
    # and by hand from the densities' formula
    direct = []
    for x in theta:
        comps = []
        for k in range(2):
            d = x - means[k]
            mahalanobis = d @ np.linalg.solve(covs[k], d)
            comps.append(np.log(w[k]) - 0.5 * (3 * math.log(2 * math.pi) + np.log(np.linalg.det(covs[k])) + mahalanobis))
        direct.append(-logsumexp(comps))
    # E_J is the NLL measured from the floor set by the highest peak: -log sum_k w_k N(mu_k; mu_k, Sigma_k)
    floor = -logsumexp([np.log(w[k]) + multivariate_normal(means[k], covs[k]).logpdf(means[k]) for k in range(2)])
    np.testing.assert_allclose(prior.nll_floor, floor, rtol=1e-12)
    np.testing.assert_allclose(e.numpy(), 1e-4 * (-logsumexp(logs, axis=-1) - floor), rtol=1e-12)
    np.testing.assert_allclose(e.numpy(), 1e-4 * (np.array(direct) - floor), rtol=1e-12)


def test_joint_angle_energy_is_never_negative() -> None:
    """The floor bounds the NLL from below: random poses, the means, and a narrow well all give E_J >= 0
    (the raw NLL of the same mixture is negative at its modes, which made E_norm prefer standing still)."""
    torch.manual_seed(0)
    D = 6
    A = torch.randn(3, D, D, dtype=torch.float64)
    precision = A @ A.transpose(-1, -2) + torch.eye(D, dtype=torch.float64) * torch.tensor([1.0, 50.0, 1e4])[:, None, None]
    prior = GaussianMixture(torch.log(torch.tensor([0.5, 0.4999, 1e-4], dtype=torch.float64)), torch.randn(3, D, dtype=torch.float64),
                            torch.linalg.cholesky(precision))  # fmt: skip
    samples = torch.cat([prior.means, torch.randn(2000, D, dtype=torch.float64), prior.means + 1e-3 * torch.randn(3, D, dtype=torch.float64)])
    assert (prior.negative_log_likelihood(prior.means) < 0).any()
    e = PriorTerm("E_J", samples, prior, 1.0).per_frame
    assert (e >= 0).all() and e.min() < 5.0


def test_trajectory_length() -> None:
    X = torch.zeros(3, 2, 3, dtype=f64)
    X[1, 0] = t([0.3, 0.4, 0.0])  # 0.5
    X[1, 1] = t([0.0, 0.0, 1.0])  # 1
    X[2, 0] = X[1, 0]  # 0
    X[2, 1] = X[1, 1] + t([1.0, 2.0, 2.0])  # 3
    torch.testing.assert_close(trajectory_length(X), t(4.5))
    torch.testing.assert_close(trajectory_length(X[:1]), t(0.0))
