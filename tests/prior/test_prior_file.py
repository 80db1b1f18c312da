"""Hostile pose prior files (``--prior``, ``load_gaussian_mixture``, issue 14): one-line errors naming the
file and the key, checked before large arrays are read."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import torch

from bundlebody.errors import BundleBodyError
from bundlebody.prior.files import default_prior_path, load_pose_prior
from bundlebody.prior.files import load_gaussian_mixture


@pytest.fixture(scope="module")
def shipped() -> dict[str, np.ndarray]:
    with np.load(default_prior_path("cmu")) as z:
        return {k: z[k] for k in z.files}


def _error(path, *fragments) -> str:
    with pytest.raises(BundleBodyError) as info:
        load_gaussian_mixture(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message, message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return message


def _with(tmp_path, arrays, **changes):
    data = dict(arrays)
    for key, value in changes.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value
    path = tmp_path / "prior.npz"
    np.savez(path, **data)
    return path


def test_shipped_priors_load(shipped):
    for name in ("cmu", "cmu_hdm05"):
        mix = load_pose_prior(name)
        assert mix.dim == 45 and len(mix.bones) == 15 and mix.provenance
        assert float(torch.logsumexp(mix.log_weights, 0)) == pytest.approx(0, abs=1e-9)


@pytest.mark.parametrize("key", ["log_weights", "means", "precision_cholesky"])
def test_string_arrays(tmp_path, shipped, key):
    _error(_with(tmp_path, shipped, **{key: shipped[key].astype(str)}), repr(key), "real numbers")


def test_text_bones_and_provenance(tmp_path, shipped):
    _error(_with(tmp_path, shipped, bones=np.arange(15)), "'bones'", "text")
    _error(_with(tmp_path, shipped, format_version=np.array("one")), "'format_version'")
    _error(_with(tmp_path, shipped, format_version=np.array(2)), "'format_version' 2")


@pytest.mark.parametrize(
    "key, make",
    [
        ("means", lambda a: a[:, :3]),
        ("means", lambda a: a[0]),
        ("log_weights", lambda a: a[:3]),
        ("precision_cholesky", lambda a: a[:, :3, :3]),
        ("means", lambda a: a[:0]),
    ],
)
def test_wrong_shapes(tmp_path, shipped, key, make):
    _error(_with(tmp_path, shipped, **{key: make(shipped[key])}), "shape")


@pytest.mark.parametrize("key", ["log_weights", "means", "precision_cholesky"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_values(tmp_path, shipped, key, value):
    bad = shipped[key].copy()
    bad.reshape(-1)[bad.size // 2] = value
    _error(_with(tmp_path, shipped, **{key: bad}), repr(key), "non-finite")


def test_weights_not_summing_to_one(tmp_path, shipped):
    _error(_with(tmp_path, shipped, log_weights=shipped["log_weights"] + 1.0), "'log_weights'", "2.71828")


@pytest.mark.parametrize("edit", ["negative_diagonal", "zero_diagonal", "upper_triangle"])
def test_non_psd_precision(tmp_path, shipped, edit):
    L = shipped["precision_cholesky"].copy()
    if edit == "negative_diagonal":
        L[3, 7, 7] = -L[3, 7, 7]
    elif edit == "zero_diagonal":
        L[3, 7, 7] = 0.0
    else:
        L[3, 2, 9] = 0.5
    _error(_with(tmp_path, shipped, precision_cholesky=L), "'precision_cholesky'[3]", "not positive definite")


def test_huge_declared_prior_is_refused_before_reading(tmp_path, shipped):
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (100_000, 1000, 1000)})
    path = tmp_path / "huge.npz"
    with zipfile.ZipFile(path, "w") as archive:
        for key in ("log_weights", "means"):
            b = io.BytesIO()
            np.lib.format.write_array(b, shipped[key])
            archive.writestr(f"{key}.npy", b.getvalue())
        archive.writestr("precision_cholesky.npy", buf.getvalue() + bytes(1000))
    _error(path, "'precision_cholesky'", "at most 1024 components")


@pytest.mark.parametrize("key", ["format_version", "means", "bones"])
def test_empty_member_of_absurd_shape_is_refused(tmp_path, shipped, key):
    """No data, so no size check catches it, but its repr walked every outer index: the 10-minute fuzz's
    ``format_version`` of shape (10^8, 1000, 17, 0) took 24 GB before the message was built."""
    path = _with(tmp_path, shipped, **{key: np.zeros((100_000_000, 1000, 17, 0), np.float32)})
    _error(path, repr(key), "empty array of shape (100000000, 1000, 17, 0)")


def test_not_an_npz_and_non_regular_files(tmp_path):
    text = tmp_path / "prior.npz"
    text.write_text("a text file\n" * 10)
    assert "pickle" not in _error(text, "not an .npz file").lower()
    _error(tmp_path, "folder")
    _error(tmp_path / "absent.npz", "not found")


def test_load_pose_prior_checks_the_bones(shipped):
    with pytest.raises(BundleBodyError, match="bones"):
        load_pose_prior("cmu", bones=("root", "spine"))
