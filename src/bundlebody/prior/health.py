"""Is a joint-angle prior healthy? Support, range and held-out fit of a GMM over rotation vectors (issue 18).

A mixture fitted on rotation vectors that were never wrapped into one turn (retarget version ``rt1``) had
five of its eight components on 1-14 training frames, means of 20.9 rad and covariance eigenvalues of
489 rad^2: E_J had two working modes, a narrow well and a catch-all. The checks here catch such a prior:

* **support**: every component's weight is at least ``min_weight`` and carries at least ``min_frames``
  training frames (weight times the number of training frames);
* **range**: every component's mean rotation of every bone lies within one turn (norm <= pi);
* **spread**: no covariance eigenvalue exceeds ``max_variance`` (pi^2: a standard deviation of a half turn);
* **held-out fit** (when held-out vectors are given): the mean held-out NLL is finite and not worse than
  that of one Gaussian fitted to the same training vectors (``single_gaussian``).

``python3 ../shared/tools/prior_health.py PRIOR.npz`` applies the first three (with a 2% weight floor);
these defaults agree with it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch

from bundlebody.energy.gmm import GaussianMixture, fit_gaussian_mixture

MIN_WEIGHT = 0.02
MIN_FRAMES = 50.0
MAX_MEAN_ROTATION = math.pi  # rad
MAX_VARIANCE = math.pi**2  # rad^2


@dataclass(frozen=True)
class ComponentFigures:
    """One component's figures: ``weight``, ``max_mean_rotation`` (rad, the largest bone rotation of its
    mean), ``max_variance`` (rad^2, the largest eigenvalue of its covariance)."""

    weight: float
    max_mean_rotation: float
    max_variance: float


@dataclass(frozen=True)
class PriorHealth:
    """The health of one mixture.

    Attributes:
        components: per component, its figures.
        training_frames: the frames it was fitted on (None: support in frames not checked).
        held_out_nll: mean NLL of held-out vectors (None: not measured).
        single_gaussian_nll: the same for one Gaussian fitted to the same training vectors (None: not measured).
        problems: one line per failed check (empty: healthy).
    """

    components: tuple[ComponentFigures, ...]
    training_frames: int | None
    held_out_nll: float | None
    single_gaussian_nll: float | None
    problems: tuple[str, ...]

    @property
    def healthy(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        """One line: the extreme figures and the verdict."""
        w = min(c.weight for c in self.components)
        frames = "" if self.training_frames is None else f" ({w * self.training_frames:.0f} frames)"
        held = ""
        if self.held_out_nll is not None:
            held = f", held-out NLL {self.held_out_nll:.2f}"
            if self.single_gaussian_nll is not None:
                held += f" (one Gaussian {self.single_gaussian_nll:.2f})"
        verdict = "healthy" if self.healthy else f"UNHEALTHY: {'; '.join(self.problems)}"
        return (
            f"{len(self.components)} components: min weight {w:.3g}{frames}, max mean bone rotation "
            f"{max(c.max_mean_rotation for c in self.components):.2f} rad, max covariance eigenvalue "
            f"{max(c.max_variance for c in self.components):.2f} rad^2{held}; {verdict}"
        )


def component_figures(mix: GaussianMixture) -> tuple[ComponentFigures, ...]:
    """Per component: weight, largest bone rotation of its mean (rad), largest covariance eigenvalue (rad^2)."""
    weights = torch.softmax(mix.log_weights.to(torch.float64), 0)
    G, D = mix.means.shape
    mean_rotation = mix.means.to(torch.float64).reshape(G, D // 3, 3).norm(dim=-1).amax(-1)
    L = mix.precision_cholesky.to(torch.float64)
    # Covariance eigenvalues = 1 / eigenvalues of the precision L L^T.
    variance = 1.0 / torch.linalg.eigvalsh(L @ L.transpose(-1, -2)).amin(-1)
    return tuple(
        ComponentFigures(float(weights[g]), float(mean_rotation[g]), float(variance[g])) for g in range(G)
    )


def check_figures(
    components: tuple[ComponentFigures, ...],
    training_frames: int | None = None,
    held_out_nll: float | None = None,
    single_gaussian_nll: float | None = None,
    *,
    min_weight: float = MIN_WEIGHT,
    min_frames: float = MIN_FRAMES,
    max_mean_rotation: float = MAX_MEAN_ROTATION,
    max_variance: float = MAX_VARIANCE,
) -> PriorHealth:
    """The checks of the module docstring on figures already computed (see :func:`prior_health`)."""
    problems = []
    for g, c in enumerate(components):
        if c.weight < min_weight:
            problems.append(f"component {g} has weight {c.weight:.2e} < {min_weight:g}")
        if training_frames is not None and c.weight * training_frames < min_frames:
            problems.append(f"component {g} rests on {c.weight * training_frames:.1f} training frames < {min_frames:g}")
        if not c.max_mean_rotation <= max_mean_rotation:
            problems.append(f"component {g}'s mean has a bone rotation of {c.max_mean_rotation:.2f} rad > {max_mean_rotation:.4g}")
        if not c.max_variance <= max_variance:
            problems.append(f"component {g} has a covariance eigenvalue {c.max_variance:.3g} rad^2 > {max_variance:.4g}")
    if held_out_nll is not None:
        if not math.isfinite(held_out_nll):
            problems.append(f"held-out mean NLL is {held_out_nll}")
        elif single_gaussian_nll is not None and held_out_nll > single_gaussian_nll:
            problems.append(f"held-out mean NLL {held_out_nll:.2f} is worse than one Gaussian's {single_gaussian_nll:.2f}")
    return PriorHealth(tuple(components), training_frames, held_out_nll, single_gaussian_nll, tuple(problems))


def single_gaussian(train: torch.Tensor, regularisation: float, bones: tuple[str, ...] = ()) -> GaussianMixture:
    """One Gaussian (mean and covariance of ``train (N, D)``, ``regularisation`` rad^2 on the diagonal)."""
    return fit_gaussian_mixture(train.double(), components=1, iterations=1, regularisation=regularisation, bones=bones)


def prior_health(
    mix: GaussianMixture,
    training_frames: int | None = None,
    held_out: torch.Tensor | None = None,
    baseline: GaussianMixture | None = None,
    **limits: float,
) -> PriorHealth:
    """The health of ``mix`` (module docstring).

    Args:
        mix: the prior.
        training_frames: how many vectors it was fitted on (support in frames); None: read from its
            provenance ("Training frames used: N"), or not checked if it says nothing.
        held_out: ``(N, D)`` held-out vectors for the held-out check, or None.
        baseline: the single Gaussian to compare with (:func:`single_gaussian` on the training vectors), or None.
        limits: ``min_weight``, ``min_frames``, ``max_mean_rotation``, ``max_variance`` (see the module constants).
    """
    if training_frames is None:
        training_frames = training_frames_from_provenance(mix.provenance)
    nll = base = None
    if held_out is not None:
        nll = float(mix.negative_log_likelihood(held_out.double()).mean())
        if baseline is not None:
            base = float(baseline.negative_log_likelihood(held_out.double()).mean())
    return check_figures(component_figures(mix), training_frames, nll, base, **limits)


def training_frames_from_provenance(provenance: str) -> int | None:
    """The "Training frames used: N" of a shipped prior's provenance, or None."""
    match = re.search(r"Training frames used: (\d+)", provenance or "")
    return int(match.group(1)) if match else None


def held_out_figures_from_provenance(provenance: str) -> tuple[float, float] | None:
    """The "Health: ... held-out NLL A (one Gaussian B)" figures written by ``training.prior``, or None."""
    match = re.search(r"held-out NLL (-?[\d.]+|nan|inf) \(one Gaussian (-?[\d.]+|nan|inf)\)", provenance or "")
    return (float(match.group(1)), float(match.group(2))) if match else None


__all__ = [
    "ComponentFigures",
    "PriorHealth",
    "check_figures",
    "component_figures",
    "held_out_figures_from_provenance",
    "prior_health",
    "single_gaussian",
    "training_frames_from_provenance",
]
