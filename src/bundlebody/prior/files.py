"""The shipped pose priors (package data in ``bundlebody/data``) and loading them by name or path.

* ``"cmu"`` -> ``pose_prior_cmu.npz``: CMU mocap + AIST++ only (CMU terms + CC BY 4.0): the default.
* ``"cmu_hdm05"`` -> ``pose_prior_cmu_hdm05.npz``: adds HDM05, so it is **CC BY-SA 3.0** (share-alike).

Each file has a ``.txt`` provenance note next to it (sources, split, frame counts, licence); the same
text is in the mixture's ``provenance``. Rebuild them with ``python scripts/fit_prior.py``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from bundlebody.errors import BundleBodyError
from bundlebody.prior.gmm import GaussianMixture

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
    mix = GaussianMixture.load(path)
    if bones is not None:
        if tuple(mix.bones) != tuple(bones) or mix.dim != 3 * len(bones):
            raise BundleBodyError(
                f"pose prior is over bones {mix.bones} ({mix.dim} dims), expected {tuple(bones)}", where=str(path)
            )
    return mix
