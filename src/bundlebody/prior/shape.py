"""A shape prior over Anny's phenotype sliders: Anny's own age-conditioned distribution.

Anny ships ``SimpleShapeDistribution``: per sex, Beta distributions of height, weight, muscle and
proportions conditioned on age, calibrated by its authors to WHO height-for-age data (CC0/Apache-2.0 data
in the anny wheel). We use it as it is (no reason found to fit another: it covers infants to adults and
is what Anny's own inverter uses). The negative log-likelihood of the four conditioned sliders, with the
sexes mixed by the gender slider (age and gender themselves uniform), is

    E_S(shape) = -sum_k log[(1 - g) p_boys,k(v_k | age) + g p_girls,k(v_k | age)],   v = sigmoid(shape).

It is evaluated in the solver's unconstrained coordinates (differentiable; the Jacobian of the sigmoid
is included), so it can be added to the energy or used to judge a fitted shape.
"""

from __future__ import annotations

import torch

from bundlebody.errors import BundleBodyError

CONDITIONED = ("height", "weight", "muscle", "proportions")


class AnnyShapePrior:
    """``negative_log_likelihood(shape (..., 6)) -> (...)`` for AnnyBody's unconstrained shape."""

    def __init__(self, body) -> None:
        from anny.shape_distribution import SimpleShapeDistribution

        model = getattr(body, "_anny64", None)
        if model is None:
            raise BundleBodyError("the shape prior needs the Anny body model", where="body")
        self._distribution = SimpleShapeDistribution(model)
        self._index = {name: i for i, name in enumerate(body.shape_names)}
        missing = [n for n in ("age", "gender", *CONDITIONED) if n not in self._index]
        if missing:
            raise BundleBodyError(f"the body model has no shape sliders {missing}", where="body")

    def negative_log_likelihood(self, shape: torch.Tensor) -> torch.Tensor:
        """E_S of unconstrained ``shape (..., 6)`` (float64)."""
        eps = 1e-6
        lead = shape.shape[:-1]
        v = torch.sigmoid(shape.to(torch.float64)).reshape(-1, shape.shape[-1])  # Anny's distributions want a batch
        age = v[..., self._index["age"]]
        gender = v[..., self._index["gender"]].clamp(eps, 1 - eps)
        total = torch.zeros_like(age)
        for name in CONDITIONED:
            value = v[..., self._index[name]].clamp(eps, 1 - eps)
            boys = getattr(self._distribution, f"boys_conditional_{name}_distribution").get_torch_distribution(age)
            girls = getattr(self._distribution, f"girls_conditional_{name}_distribution").get_torch_distribution(age)
            total = total + torch.logaddexp(torch.log1p(-gender) + boys.log_prob(value), torch.log(gender) + girls.log_prob(value))
        return -total.reshape(lead)

    def sample(self, n: int, seed: int = 0) -> torch.Tensor:
        """``n`` unconstrained shapes drawn from Anny's distribution ``(n, 6)``."""
        torch.manual_seed(seed)
        _, phenotypes = self._distribution.sample(n)
        native = torch.stack([torch.as_tensor(phenotypes[name], dtype=torch.float64) for name in self._index], -1)
        native = native.clamp(1e-4, 1 - 1e-4)
        return torch.log(native) - torch.log1p(-native)
