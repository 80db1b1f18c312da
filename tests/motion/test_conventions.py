"""The mocap sources' conventions (motion/conventions.py): their files round-trip, hostile ones are refused, the
shipped ones fit Anny's std17 rig."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bundlebody.body.conventions import KeypointConvention, apply_convention, convention_bones
from bundlebody.errors import BundleBodyError
from bundlebody.motion.conventions import convention_for, load_conventions, save_conventions, shipped_conventions, source_of


@pytest.fixture(scope="module")
def rig(anny64):
    return anny64.keypoint_rig(torch.full((anny64.shape_dim,), 0.3, dtype=torch.float64), "std17").to(torch.float64)


def _offsets(bones: np.ndarray, seed: int) -> np.ndarray:
    """Any offsets a file may hold (none on a missing parent bone)."""
    offsets = np.random.default_rng(seed).normal(scale=0.03, size=(bones.shape[0], 2, 3))
    offsets[bones < 0] = 0.0
    return offsets


def test_files_round_trip_and_hostile_files_are_refused(rig, tmp_path):
    bones = convention_bones(rig)
    conventions = {n: KeypointConvention(n, "std17", bones, _offsets(bones, i), 10 + i) for i, n in enumerate(("a", "b"))}
    path = tmp_path / "c.npz"
    save_conventions(path, conventions, "made by a test")
    back = load_conventions(path)
    assert sorted(back) == ["a", "b"] and back["b"].frames == 11 and path.with_suffix(".txt").read_text() == "made by a test\n"
    np.testing.assert_array_equal(back["a"].offsets, conventions["a"].offsets)
    good = dict(np.load(path))
    for key, value, message in (
        ("offsets", good["offsets"] * 100, "under 1 m"),
        ("offsets", good["offsets"][:, :3], "inconsistent shapes"),
        ("bones", good["bones"] - 5, "whole numbers"),
        ("names", np.array([1.0, 2.0]), "must hold text"),
        ("offsets", np.array(["x"]), "must hold numbers"),
    ):
        bad = tmp_path / f"bad_{key}.npz"
        np.savez(bad, **{**good, key: value})
        with pytest.raises(BundleBodyError, match=message) as error:
            load_conventions(bad)
        assert str(bad) in str(error.value)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, **{**good, "names": np.array([object(), object()], dtype=object)})
    with pytest.raises(BundleBodyError, match=str(pickled)):
        load_conventions(pickled)
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(BundleBodyError, match="text.npz"):
        load_conventions(tmp_path / "text.npz")


def test_shipped_conventions_fit_anny(anny64, rig):
    shipped = shipped_conventions()
    assert {"cmu_convseq2seq", "cmu_bvh11", "hdm05"} <= set(shipped) and "aistpp" not in shipped
    for convention in shipped.values():
        assert np.array_equal(convention.bones, convention_bones(rig)) and convention.frames > 0
        apply_convention(rig, convention)  # fits this rig


def test_a_sources_convention_is_found_by_its_folder(rig):
    assert source_of("../shared/data/mocap/npz/hdm05/HDM_dg_x.npz") == "hdm05"
    assert convention_for(rig, "hdm05") is shipped_conventions()["hdm05"]
    assert convention_for(rig, "aistpp") is None and convention_for(rig, "no_such_source") is None
