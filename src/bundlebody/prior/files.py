"""The shipped pose priors (package data in ``bundlebody/data``) and loading them by name or path.

* ``"cmu"`` -> ``pose_prior_cmu.npz``: CMU mocap + AIST++ only (CMU terms + CC BY 4.0): the default.
* ``"cmu_hdm05"`` -> ``pose_prior_cmu_hdm05.npz``: adds HDM05, so it is **CC BY-SA 3.0** (share-alike).

Each file has a ``.txt`` provenance note next to it (sources, split, frame counts, licence); the same
text is in the mixture's ``provenance``. Rebuild them with ``python scripts/fit_prior.py``.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from bundlebody.energy.gmm import GaussianMixture
from bundlebody.errors import BundleBodyError

FORMAT_VERSION = 1
MAX_COMPONENTS = 1024
"""Most mixture components a prior file may have (the shipped ones have 8)."""
MAX_DIMENSIONS = 1024
"""Most dimensions (3 per bone) a prior file may have (the shipped ones have 45)."""
MAX_PRECISION_VALUES = 1 << 24
"""Most values of ``precision_cholesky`` (G x D x D) read: 128 MB of float64."""

PRIOR_FILES: dict[str, str] = {"cmu": "pose_prior_cmu.npz", "cmu_hdm05": "pose_prior_cmu_hdm05.npz"}
DEFAULT_PRIOR = "cmu"


def default_prior_path(name: str = DEFAULT_PRIOR) -> Path:
    """Path of the shipped prior called ``name`` (``"cmu"`` or ``"cmu_hdm05"``)."""
    if name not in PRIOR_FILES:
        raise BundleBodyError(f"unknown pose prior {name!r} (have {sorted(PRIOR_FILES)})", where="pose prior")
    path = Path(str(resources.files("bundlebody").joinpath("data", PRIOR_FILES[name])))
    if not path.is_file():
        raise BundleBodyError("shipped pose prior file is missing (rebuild: scripts/fit_prior.py)", where=str(path))
    return path


def load_pose_prior(name: str | Path = DEFAULT_PRIOR, bones: tuple[str, ...] | None = None) -> GaussianMixture:
    """A shipped prior by name, or any mixture npz by path; with ``bones``, check it covers exactly those
    bones (3 dimensions each) in that order."""
    path = default_prior_path(name) if isinstance(name, str) and name in PRIOR_FILES else Path(name)
    mix = load_gaussian_mixture(path)
    if bones is not None:
        if tuple(mix.bones) != tuple(bones) or mix.dim != 3 * len(bones):
            raise BundleBodyError(
                f"pose prior is over bones {mix.bones} ({mix.dim} dims), expected {tuple(bones)}", where=str(path)
            )
    return mix


def save_gaussian_mixture(mix: GaussianMixture, path: Path) -> None:
    """Write a mixture npz (atomic)."""
    from bundlebody.io.atomic import atomic_save_npz

    atomic_save_npz(
        Path(path),
        format_version=np.array(FORMAT_VERSION),
        log_weights=mix.log_weights.double().numpy(),
        means=mix.means.double().numpy(),
        precision_cholesky=mix.precision_cholesky.double().numpy(),
        bones=np.array(mix.bones, dtype=str),
        provenance=np.array(mix.provenance),
    )


def load_gaussian_mixture(path: Path) -> GaussianMixture:
    """Read a mixture npz, with errors naming the file and the key at fault.

    The file is read by :func:`bundlebody.io.npz.read_npz` (regular files only, sizes checked before
    anything is allocated, no pickles). Refused with a one-line BundleBodyError: a missing key, text
    or complex arrays, shapes that disagree, more than ``MAX_COMPONENTS`` components or
    ``MAX_DIMENSIONS`` dimensions, non-finite values, weights that do not sum to 1, and a
    ``precision_cholesky`` that is not lower-triangular with a positive diagonal (its precision
    ``L L^T`` would not be positive definite).
    """
    from bundlebody.io.npz import read_npz

    path = Path(path)
    where = str(path)
    numeric = ("log_weights", "means", "precision_cholesky", "format_version")

    def check_header(key: str, shape: tuple, dtype: np.dtype) -> None:
        if key in numeric and dtype.kind not in "fiu":
            raise BundleBodyError(f"{key!r} must hold real numbers, got dtype {dtype}", where=where)
        if key in ("bones", "provenance") and dtype.kind != "U":
            raise BundleBodyError(f"{key!r} must hold text, got dtype {dtype}", where=where)
        limit = {"log_weights": (1,), "means": (2,), "precision_cholesky": (3,)}.get(key)
        if limit is not None and len(shape) == limit[0]:
            if any(n > MAX_DIMENSIONS for n in shape[1:]) or shape[0] > MAX_COMPONENTS or math.prod(shape) > MAX_PRECISION_VALUES:
                raise BundleBodyError(
                    f"{key!r} has shape {shape}; at most {MAX_COMPONENTS} components of {MAX_DIMENSIONS} "
                    f"dimensions ({MAX_PRECISION_VALUES:,} precision values) are read",
                    where=where,
                )
        elif key in ("bones", "provenance", "format_version") and math.prod(shape) > MAX_DIMENSIONS:
            raise BundleBodyError(f"{key!r} has shape {shape}, far more values than it can hold", where=where)

    data = read_npz(
        path, ("log_weights", "means", "precision_cholesky"), optional=("bones", "provenance", "format_version"),
        max_member_bytes=MAX_PRECISION_VALUES * 8 + 4096,
        check=check_header, what="pose prior file",
    )  # fmt: skip
    if "format_version" in data:
        version = data["format_version"]
        if version.shape != () or not np.isfinite(version) or version != FORMAT_VERSION:
            raise BundleBodyError(
                f"unsupported 'format_version' {version.tolist() if version.size == 1 else f'(an array of shape {version.shape})'!r}; "
                f"this bundlebody reads {FORMAT_VERSION}", where=where
            )
    means = data["means"]
    if means.ndim != 2:
        raise BundleBodyError(f"means must be (G, D), got shape {means.shape}", where=where)
    G, D = means.shape
    if G == 0 or D == 0:
        raise BundleBodyError(f"means must be (G, D) with at least one component and dimension, got {means.shape}", where=where)
    if data["log_weights"].shape != (G,) or data["precision_cholesky"].shape != (G, D, D):
        raise BundleBodyError(
            f"inconsistent shapes of log_weights {data['log_weights'].shape} / means {means.shape} / "
            f"precision_cholesky {data['precision_cholesky'].shape} (expected (G,), (G, D), (G, D, D))",
            where=where,
        )
    arrays = {k: np.asarray(data[k], dtype=np.float64) for k in ("log_weights", "means", "precision_cholesky")}
    for key, value in arrays.items():
        if not np.all(np.isfinite(value)):
            raise BundleBodyError(f"{key!r} has non-finite values (NaN or inf)", where=where)
    total = float(np.logaddexp.reduce(arrays["log_weights"]))
    if abs(total) > 1e-6:
        raise BundleBodyError(
            f"'log_weights' must be the logs of weights summing to 1, got weights summing to {math.exp(total):.6g}"
            if total < 700 else "'log_weights' must be the logs of weights summing to 1",
            where=where,
        )
    L = arrays["precision_cholesky"]
    diagonal = np.diagonal(L, axis1=1, axis2=2)
    rows, cols = np.triu_indices(D, k=1)
    bad = np.flatnonzero((diagonal <= 0).any(axis=1) | (L[:, rows, cols] != 0).any(axis=1))
    if bad.size:
        raise BundleBodyError(
            f"'precision_cholesky'[{int(bad[0])}] is not a Cholesky factor (lower-triangular with a positive "
            "diagonal): that component's precision is not positive definite",
            where=where,
        )
    bones = data.get("bones", np.array([], dtype=str))
    provenance = data.get("provenance", np.array(""))
    if bones.ndim != 1:
        raise BundleBodyError(f"'bones' must be a list of names, got shape {bones.shape}", where=where)
    return GaussianMixture(
        log_weights=torch.from_numpy(arrays["log_weights"]),
        means=torch.from_numpy(arrays["means"]),
        precision_cholesky=torch.from_numpy(arrays["precision_cholesky"]),
        bones=tuple(str(b) for b in bones.tolist()),
        provenance="\n".join(str(p) for p in np.atleast_1d(provenance).tolist()),
    )
