"""The joint-angle GMM prior: likelihood vs scipy, gradient vs autograd, curvature, sampling, EM, file I/O."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from bundlebody.energy.gmm import GaussianMixture, fit_gaussian_mixture
from bundlebody.errors import BundleBodyError
from bundlebody.prior.files import load_gaussian_mixture, save_gaussian_mixture


def _random_spd(D: int, g: torch.Generator, scale: float = 1.0) -> torch.Tensor:
    A = torch.randn(D, D, generator=g, dtype=torch.float64)
    return scale * (A @ A.T / D + 0.3 * torch.eye(D, dtype=torch.float64))


def _mixture(G: int = 2, D: int = 3, seed: int = 0) -> tuple[GaussianMixture, np.ndarray, np.ndarray, np.ndarray]:
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(G, generator=g, dtype=torch.float64) + 0.2
    w = w / w.sum()
    means = 1.5 * torch.randn(G, D, generator=g, dtype=torch.float64)
    covs = torch.stack([_random_spd(D, g, 0.5 + k) for k in range(G)])
    L = torch.linalg.cholesky(torch.linalg.inv(covs))
    mix = GaussianMixture(w.log(), means, L, bones=tuple(f"b{i}" for i in range(D // 3)), provenance="test mixture")
    return mix, w.numpy(), means.numpy(), covs.numpy()


def _scipy_nll(x: np.ndarray, w: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    logs = np.stack([np.log(w[k]) + multivariate_normal(means[k], covs[k]).logpdf(x) for k in range(len(w))], -1)
    return -logsumexp(logs, axis=-1)


def test_negative_log_likelihood_matches_scipy() -> None:
    mix, w, means, covs = _mixture(G=2, D=3)
    x = torch.randn(50, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 2.0
    got = mix.negative_log_likelihood(x)
    assert got.shape == (50,)
    np.testing.assert_allclose(got.numpy(), _scipy_nll(x.numpy(), w, means, covs), rtol=1e-12, atol=1e-12)
    assert mix.dim == 3


def test_negative_log_likelihood_is_stable_far_from_every_mode() -> None:
    """log-sum-exp: far points (every component density underflows in float64) still give finite values."""
    mix, w, means, covs = _mixture(G=3, D=6, seed=2)
    x = torch.full((2, 6), 200.0, dtype=torch.float64)
    got = mix.negative_log_likelihood(x)
    assert torch.isfinite(got).all()
    np.testing.assert_allclose(got.numpy(), _scipy_nll(x.numpy(), w, means, covs), rtol=1e-10)


def test_gradient_matches_autograd_and_curvature_is_psd() -> None:
    mix, *_ = _mixture(G=3, D=6, seed=3)
    x = (torch.randn(20, 6, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 1.5).requires_grad_(True)
    nll_auto = mix.negative_log_likelihood(x)
    (grad_auto,) = torch.autograd.grad(nll_auto.sum(), x)
    nll, grad, curvature = mix.nll_gradient_curvature(x.detach())
    torch.testing.assert_close(nll, nll_auto.detach(), rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(grad, grad_auto, rtol=1e-10, atol=1e-12)
    assert curvature.shape == (20, 6, 6)
    torch.testing.assert_close(curvature, curvature.transpose(1, 2), rtol=0, atol=1e-12)
    assert torch.linalg.eigvalsh(curvature).min() > 0  # precisions are PD, a convex combination stays PD


def test_curvature_of_one_component_is_its_precision() -> None:
    g = torch.Generator().manual_seed(5)
    cov = _random_spd(4, g)
    mix = GaussianMixture(torch.zeros(1, dtype=torch.float64), torch.zeros(1, 4, dtype=torch.float64),
                          torch.linalg.cholesky(torch.linalg.inv(cov))[None])  # fmt: skip
    x = torch.randn(3, 4, generator=g, dtype=torch.float64)
    _, grad, curvature = mix.nll_gradient_curvature(x)
    precision = torch.linalg.inv(cov)
    torch.testing.assert_close(curvature, precision.expand(3, 4, 4), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(grad, x @ precision, rtol=1e-10, atol=1e-12)


def test_sample_statistics_of_one_component() -> None:
    g = torch.Generator().manual_seed(6)
    D = 3
    cov = _random_spd(D, g)
    mean = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    mix = GaussianMixture(torch.zeros(1, dtype=torch.float64), mean[None], torch.linalg.cholesky(torch.linalg.inv(cov))[None])
    n = 200_000
    x = mix.sample(n, generator=torch.Generator().manual_seed(7))
    assert x.shape == (n, D)
    # standard errors: mean ~ sqrt(var / n) ~ 3e-3, covariance entries ~ var * sqrt(2 / n) ~ 4e-3
    torch.testing.assert_close(x.mean(0), mean, rtol=0, atol=0.015)
    torch.testing.assert_close(torch.cov(x.T), cov, rtol=0, atol=0.03)
    # reproducible with the same generator
    torch.testing.assert_close(mix.sample(5, torch.Generator().manual_seed(1)), mix.sample(5, torch.Generator().manual_seed(1)))


def test_sample_mixture_weights() -> None:
    mix, w, means, _ = _mixture(G=2, D=3, seed=8)
    means_far = torch.tensor([[-50.0, 0, 0], [50.0, 0, 0]], dtype=torch.float64)
    far = GaussianMixture(mix.log_weights, means_far, mix.precision_cholesky)
    x = far.sample(40_000, torch.Generator().manual_seed(9))
    fraction = (x[:, 0] > 0).double().mean().item()
    assert fraction == pytest.approx(w[1], abs=0.015)


def test_fit_recovers_two_separated_clusters() -> None:
    g = torch.Generator().manual_seed(10)
    cov_a = torch.tensor([[0.5, 0.2], [0.2, 0.3]], dtype=torch.float64)
    cov_b = torch.tensor([[0.2, -0.05], [-0.05, 0.6]], dtype=torch.float64)
    mean_a = torch.tensor([-4.0, 1.0], dtype=torch.float64)
    mean_b = torch.tensor([4.0, -2.0], dtype=torch.float64)
    na, nb = 3000, 7000
    xa = mean_a + torch.randn(na, 2, generator=g, dtype=torch.float64) @ torch.linalg.cholesky(cov_a).T
    xb = mean_b + torch.randn(nb, 2, generator=g, dtype=torch.float64) @ torch.linalg.cholesky(cov_b).T
    x = torch.cat([xa, xb])[torch.randperm(na + nb, generator=g)]

    mix = fit_gaussian_mixture(x, components=2, iterations=100, regularisation=1e-6, bones=("x",), provenance="two blobs")
    assert mix.dim == 2 and mix.bones == ("x",) and mix.provenance == "two blobs"
    torch.testing.assert_close(torch.logsumexp(mix.log_weights, 0), torch.tensor(0.0, dtype=torch.float64), rtol=0, atol=1e-12)
    order = torch.argsort(mix.means[:, 0])
    means = mix.means[order]
    weights = mix.log_weights.exp()[order]
    covs = torch.linalg.inv(mix.precision_cholesky @ mix.precision_cholesky.transpose(-1, -2))[order]
    torch.testing.assert_close(means, torch.stack([mean_a, mean_b]), rtol=0, atol=0.05)
    torch.testing.assert_close(weights, torch.tensor([0.3, 0.7], dtype=torch.float64), rtol=0, atol=0.01)
    torch.testing.assert_close(covs, torch.stack([cov_a, cov_b]), rtol=0, atol=0.05)


def test_fit_needs_enough_samples() -> None:
    with pytest.raises(BundleBodyError, match="at least 8"):
        fit_gaussian_mixture(torch.zeros(5, 3), components=8)


def test_save_load_round_trip(tmp_path) -> None:
    mix, *_ = _mixture(G=3, D=6, seed=11)
    path = tmp_path / "sub" / "prior.npz"
    save_gaussian_mixture(mix, path)
    back = load_gaussian_mixture(path)
    for name in ("log_weights", "means", "precision_cholesky"):
        torch.testing.assert_close(getattr(back, name), getattr(mix, name), rtol=0, atol=0)
        assert getattr(back, name).dtype == torch.float64
    assert back.bones == mix.bones == ("b0", "b1")
    assert back.provenance == "test mixture"
    x = torch.randn(4, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(back.negative_log_likelihood(x), mix.negative_log_likelihood(x), rtol=0, atol=0)


def test_load_missing_file_names_it(tmp_path) -> None:
    path = tmp_path / "nope.npz"
    with pytest.raises(BundleBodyError) as info:
        load_gaussian_mixture(path)
    assert str(path) in str(info.value)
    assert info.value.where == str(path)


def test_load_corrupt_file_names_it(tmp_path) -> None:
    path = tmp_path / "corrupt.npz"
    path.write_bytes(b"this is not an npz file at all \x00\x01\x02")
    with pytest.raises(BundleBodyError) as info:
        load_gaussian_mixture(path)
    assert str(path) in str(info.value)


def test_load_truncated_file_names_it(tmp_path) -> None:
    mix, *_ = _mixture()
    good = tmp_path / "good.npz"
    save_gaussian_mixture(mix, good)
    path = tmp_path / "truncated.npz"
    path.write_bytes(good.read_bytes()[:-40])
    with pytest.raises(BundleBodyError) as info:
        load_gaussian_mixture(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("missing", ["log_weights", "means", "precision_cholesky"])
def test_load_missing_key_names_file_and_key(tmp_path, missing: str) -> None:
    mix, *_ = _mixture()
    arrays = {
        "log_weights": mix.log_weights.numpy(),
        "means": mix.means.numpy(),
        "precision_cholesky": mix.precision_cholesky.numpy(),
    }
    del arrays[missing]
    path = tmp_path / f"no_{missing}.npz"
    np.savez(path, **arrays)
    with pytest.raises(BundleBodyError) as info:
        load_gaussian_mixture(path)
    assert str(path) in str(info.value)
    assert repr(missing) in str(info.value)


@pytest.mark.parametrize("bad", ["log_weights", "means"])
def test_load_inconsistent_shapes_names_file(tmp_path, bad: str) -> None:
    mix, *_ = _mixture(G=2, D=3)
    path = tmp_path / "bad_shapes.npz"
    arrays = {
        "log_weights": mix.log_weights.numpy(),
        "means": mix.means.numpy(),
        "precision_cholesky": mix.precision_cholesky.numpy(),
    }
    arrays[bad] = np.zeros(3)  # wrong length / a 1-D means
    np.savez(path, **arrays)
    with pytest.raises(BundleBodyError) as info:
        load_gaussian_mixture(path)
    assert str(path) in str(info.value)
