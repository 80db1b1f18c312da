"""The joint-angle prior's maths: a Gaussian mixture over the optimised bones' rotation vectors (paper eq. 7).

``E_J(theta) = -log sum_g pi_g N(theta; mu_g, Sigma_g)``, evaluated stably with log-sum-exp. For the
Levenberg-Marquardt solver it also gives the exact gradient and a positive-definite curvature
``sum_g gamma_g Sigma_g^-1`` (the responsibility-weighted precisions; the terms from the responsibilities'
own derivatives, which can make the true Hessian indefinite between modes, are left out). Fitting by EM is
here too; reading and writing prior files is in :mod:`bundlebody.prior.files` (the core does no I/O).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bundlebody.errors import BundleBodyError

@dataclass(frozen=True)
class GaussianMixture:
    """A Gaussian mixture over D-dimensional vectors.

    Attributes:
        log_weights: ``(G,)`` log mixture weights (log-sum-exp to 0).
        means: ``(G, D)``.
        precision_cholesky: ``(G, D, D)`` lower-triangular ``L_g`` with ``Sigma_g^-1 = L_g L_g^T``.
        bones: names of the bones whose rotation vectors make up D (3 per bone), or empty.
        provenance: free text (sources, frame counts, licence).
    """

    log_weights: torch.Tensor
    means: torch.Tensor
    precision_cholesky: torch.Tensor
    bones: tuple[str, ...] = ()
    provenance: str = ""

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def _log_components(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, D)`` -> ``(N, G)`` log pi_g + log N(x; mu_g, Sigma_g)."""
        L = self.precision_cholesky.to(x.dtype)
        diff = x[:, None, :] - self.means.to(x.dtype)[None]  # (N, G, D)
        z = torch.einsum("ngd,gde->nge", diff, L)  # rows of L^T diff
        half_logdet_precision = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)  # (G,)
        D = self.dim
        return (
            self.log_weights.to(x.dtype)
            + half_logdet_precision
            - 0.5 * D * math.log(2 * math.pi)
            - 0.5 * (z * z).sum(-1)
        )

    @property
    def nll_floor(self) -> float:
        """A lower bound of the NLL over all x: ``-log sum_g pi_g N(mu_g; mu_g, Sigma_g)`` (each density is
        at most its peak). ``NLL(x) - nll_floor >= 0`` everywhere, and equals 0 at the mode of a one-component
        mixture; E_J is measured from it so that every energy term, and so E_norm (eq. 9), is >= 0."""
        L = self.precision_cholesky.to(torch.float64)
        peaks = self.log_weights.to(torch.float64) + torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1) - 0.5 * self.dim * math.log(2 * math.pi)
        return float(-torch.logsumexp(peaks, dim=0))

    def negative_log_likelihood(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, D)`` -> ``(N,)`` E_J (differentiable)."""
        return -torch.logsumexp(self._log_components(x), dim=-1)

    def nll_gradient_curvature(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(N, D)`` -> E_J ``(N,)``, its exact gradient ``(N, D)``, and the PSD curvature ``(N, D, D)``."""
        logc = self._log_components(x)
        nll = -torch.logsumexp(logc, dim=-1)
        gamma = torch.softmax(logc, dim=-1)  # responsibilities (N, G)
        L = self.precision_cholesky.to(x.dtype)
        precision = L @ L.transpose(-1, -2)  # (G, D, D)
        diff = x[:, None, :] - self.means.to(x.dtype)[None]  # (N, G, D)
        weighted = torch.bmm(diff.transpose(0, 1), precision)  # (G, N, D): Sigma_g^-1 (x - mu_g), precision symmetric
        grad = (gamma.T[..., None] * weighted).sum(0)
        G, D = precision.shape[0], self.dim
        curvature = (gamma @ precision.reshape(G, D * D)).reshape(-1, D, D)
        return nll, grad, curvature

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` samples ``(n, D)``."""
        comp = torch.multinomial(self.log_weights.exp(), n, replacement=True, generator=generator)
        eps = torch.randn(n, self.dim, generator=generator, dtype=self.means.dtype)
        L = self.precision_cholesky[comp]
        # x = mu + L^-T eps has covariance (L L^T)^-1.
        offset = torch.linalg.solve_triangular(L.transpose(-1, -2), eps[..., None], upper=True).squeeze(-1)
        return self.means[comp] + offset


def fit_gaussian_mixture(
    x: torch.Tensor,
    components: int = 8,
    iterations: int = 200,
    seed: int = 0,
    regularisation: float = 1e-4,
    bones: tuple[str, ...] = (),
    provenance: str = "",
) -> GaussianMixture:
    """Full-covariance EM on ``x (N, D)`` (float64), k-means++-style seeding with a fixed seed.

    ``regularisation`` (variance units, rad^2) is added to every covariance diagonal.
    """
    x = x.double()
    N, D = x.shape
    if N < components:
        raise BundleBodyError(f"need at least {components} samples to fit {components} components, got {N}")
    g = torch.Generator().manual_seed(seed)
    centres = [x[torch.randint(N, (1,), generator=g)].squeeze(0)]
    for _ in range(1, components):
        d2 = torch.cdist(x, torch.stack(centres)).min(1).values ** 2
        centres.append(x[torch.multinomial(d2 / d2.sum(), 1, generator=g)].squeeze(0))
    means = torch.stack(centres)
    cov = torch.cov(x.T) + regularisation * torch.eye(D, dtype=x.dtype)
    covs = cov.expand(components, D, D).clone()
    log_w = torch.full((components,), -math.log(components), dtype=x.dtype)
    mix = expectation_maximisation(x, log_w, means, covs, iterations, regularisation)
    return GaussianMixture(mix.log_weights, mix.means, mix.precision_cholesky, bones=bones, provenance=provenance)


def expectation_maximisation(
    x: torch.Tensor, log_w: torch.Tensor, means: torch.Tensor, covs: torch.Tensor, iterations: int, regularisation: float
) -> GaussianMixture:
    """Full-covariance EM on ``x (N, D)`` from ``log_w (G,)``, ``means (G, D)``, ``covs (G, D, D)``; stops when
    the mean NLL changes by less than 1e-8 (relative) or after ``iterations``; ``regularisation`` is added
    to every covariance diagonal."""
    N, D = x.shape
    previous = math.inf
    eye = torch.eye(D, dtype=x.dtype)
    for _ in range(iterations):
        Lp = torch.linalg.cholesky(torch.linalg.inv(covs))
        mix = GaussianMixture(log_w, means, Lp)
        logc = mix._log_components(x)
        nll = -torch.logsumexp(logc, -1).mean().item()
        gamma = torch.softmax(logc, -1)  # (N, G)
        nk = gamma.sum(0) + 1e-10
        log_w = (nk / N).log()
        means = (gamma.T @ x) / nk[:, None]
        diff = x[:, None, :] - means[None]
        covs = torch.einsum("ng,ngd,nge->gde", gamma, diff, diff) / nk[:, None, None] + regularisation * eye
        if abs(previous - nll) < 1e-8 * max(1.0, abs(nll)):
            break
        previous = nll
    Lp = torch.linalg.cholesky(torch.linalg.inv(covs))
    return GaussianMixture(log_w - torch.logsumexp(log_w, 0), means, Lp)
