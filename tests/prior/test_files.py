"""``prior.files`` beyond what ``tests/prior/test_prior_file.py`` (hostile files), ``tests/energy/test_gmm.py``
(round trip, missing keys) and ``tests/training/test_prior.py`` (the shipped priors) check: the optional
keys and their defaults, integer arrays, multi-line provenance, the remaining refusals (size limits on
components and dimensions, a non-scalar version, 2-D bones, absurd weights), ``load_pose_prior`` by path and
its bones check, and ``save_gaussian_mixture`` replacing a file whole."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from bundlebody.energy.gmm import GaussianMixture
from bundlebody.errors import BundleBodyError
from bundlebody.prior.files import (
    DEFAULT_PRIOR,
    MAX_COMPONENTS,
    MAX_DIMENSIONS,
    PRIOR_FILES,
    default_prior_path,
    load_gaussian_mixture,
    load_pose_prior,
    save_gaussian_mixture,
)


def _arrays(G: int = 2, D: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    """A valid mixture's three required arrays (weights summing to 1, lower-triangular factors)."""
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.2, 1.0, G)
    L = np.tril(rng.normal(size=(G, D, D)) * 0.3)
    L[:, np.arange(D), np.arange(D)] = rng.uniform(0.5, 2.0, (G, D))
    return {"log_weights": np.log(w / w.sum()), "means": rng.normal(size=(G, D)), "precision_cholesky": L}


def _save(tmp_path, name: str = "prior.npz", **arrays) -> Path:
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def _mixture(G: int = 2, D: int = 6, bones=("b0", "b1"), provenance: str = "test") -> GaussianMixture:
    a = _arrays(G, D)
    return GaussianMixture(*(torch.from_numpy(a[k]) for k in ("log_weights", "means", "precision_cholesky")), bones, provenance)


def test_only_the_three_arrays_are_required(tmp_path):
    arrays = _arrays()
    mix = load_gaussian_mixture(_save(tmp_path, **arrays))
    assert mix.bones == () and mix.provenance == "" and mix.dim == 6
    for key in ("log_weights", "means", "precision_cholesky"):
        np.testing.assert_array_equal(getattr(mix, key).numpy(), arrays[key])
        assert getattr(mix, key).dtype == torch.float64


def test_integer_and_float32_arrays_are_read_as_float64(tmp_path):
    arrays = {"log_weights": np.zeros(1, np.int32), "means": np.array([[1, -2, 3]], np.int64),
              "precision_cholesky": np.eye(3, dtype=np.float32)[None] * 2}  # fmt: skip
    mix = load_gaussian_mixture(_save(tmp_path, **arrays))
    assert mix.means.dtype == torch.float64 and mix.means.tolist() == [[1.0, -2.0, 3.0]]
    # one component N([1, -2, 3], I / 4): the NLL at the mean is -log of the peak density
    x = torch.tensor([[1.0, -2.0, 3.0]], dtype=torch.float64)
    expected = 1.5 * math.log(2 * math.pi) - 3 * math.log(2.0)
    assert float(mix.negative_log_likelihood(x)[0]) == pytest.approx(expected, rel=1e-12)


def test_provenance_lines_are_joined_and_bones_keep_their_order(tmp_path):
    path = _save(tmp_path, **_arrays(), bones=np.array(["spine", "neck"]), provenance=np.array(["line one", "line two"]))
    mix = load_gaussian_mixture(path)
    assert mix.bones == ("spine", "neck") and mix.provenance == "line one\nline two"


def test_save_then_load_keeps_bones_and_provenance_and_replaces_the_file(tmp_path):
    path = tmp_path / "p.npz"
    first = _mixture(provenance="first\nwith two lines")
    save_gaussian_mixture(first, path)
    back = load_gaussian_mixture(path)
    assert back.bones == ("b0", "b1") and back.provenance == "first\nwith two lines"
    torch.testing.assert_close(back.precision_cholesky, first.precision_cholesky, rtol=0, atol=0)
    second = _mixture(G=3, D=3, bones=("only",), provenance="second")
    save_gaussian_mixture(second, path)  # over the first: the new file whole, nothing else left beside it
    again = load_gaussian_mixture(path)
    assert again.bones == ("only",) and again.provenance == "second" and again.means.shape == (3, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]


@pytest.mark.parametrize(
    "key, shape, what",
    [("means", (1, MAX_DIMENSIONS + 1), "means"), ("log_weights", (MAX_COMPONENTS + 1,), "log_weights"),
     ("means", (MAX_COMPONENTS + 1, 3), "means")],
)  # fmt: skip
def test_more_components_or_dimensions_than_the_limits_are_refused(tmp_path, key, shape, what):
    arrays = _arrays()
    arrays[key] = np.zeros(shape)
    path = _save(tmp_path, **arrays)
    with pytest.raises(BundleBodyError, match=rf"{what}.*at most {MAX_COMPONENTS} components of {MAX_DIMENSIONS} dimensions") as info:
        load_gaussian_mixture(path)
    assert str(path) in str(info.value)


def test_a_version_that_is_an_array_is_refused(tmp_path):
    path = _save(tmp_path, **_arrays(), format_version=np.array([1, 1]))
    with pytest.raises(BundleBodyError, match=r"unsupported 'format_version'.*an array of shape \(2,\)"):
        load_gaussian_mixture(path)
    assert load_gaussian_mixture(_save(tmp_path, "v1.npz", **_arrays(), format_version=np.array(1))).dim == 6


def test_bones_that_are_not_a_list_are_refused(tmp_path):
    path = _save(tmp_path, **_arrays(), bones=np.array([["a", "b"], ["c", "d"]]))
    with pytest.raises(BundleBodyError, match=r"'bones' must be a list of names, got shape \(2, 2\)"):
        load_gaussian_mixture(path)


@pytest.mark.parametrize("log_weights, fragment", [(np.log([0.25, 0.25]), "summing to 0.5"), (np.array([800.0, 0.0]), "summing to 1")])
def test_weights_not_summing_to_one_name_the_sum_when_it_is_printable(tmp_path, log_weights, fragment):
    arrays = _arrays()
    arrays["log_weights"] = log_weights
    with pytest.raises(BundleBodyError, match="'log_weights' must be the logs of weights summing to 1") as info:
        load_gaussian_mixture(_save(tmp_path, **arrays))
    assert fragment in str(info.value) and "inf" not in str(info.value)


def test_load_pose_prior_by_path_and_its_bones_check(tmp_path):
    path = tmp_path / "mine.npz"
    save_gaussian_mixture(_mixture(bones=("b0", "b1")), path)
    assert load_pose_prior(path, bones=("b0", "b1")).bones == ("b0", "b1")
    assert load_pose_prior(str(path)).dim == 6  # a string that is not a shipped name is a path
    with pytest.raises(BundleBodyError, match=r"over bones \('b0', 'b1'\).*expected \('b1', 'b0'\)"):
        load_pose_prior(path, bones=("b1", "b0"))  # the same bones in another order
    odd = tmp_path / "odd.npz"
    save_gaussian_mixture(_mixture(D=7, bones=("b0", "b1")), odd)  # the right names, but 7 dimensions, not 6
    with pytest.raises(BundleBodyError, match=r"\(7 dims\)") as info:
        load_pose_prior(odd, bones=("b0", "b1"))
    assert str(odd) in str(info.value)
    with pytest.raises(BundleBodyError, match="not found"):
        load_pose_prior("no_such_prior")  # neither a shipped name nor a file


def test_default_prior_path_names_the_choices():
    assert DEFAULT_PRIOR in PRIOR_FILES
    assert default_prior_path().name == PRIOR_FILES[DEFAULT_PRIOR]
    for name, file in PRIOR_FILES.items():
        assert default_prior_path(name).name == file and default_prior_path(name).is_file()
    with pytest.raises(BundleBodyError, match=r"unknown pose prior 'smpl' \(have \['cmu', 'cmu_hdm05'\]\)"):
        default_prior_path("smpl")
