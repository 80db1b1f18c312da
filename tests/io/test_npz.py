"""io/npz.py, the npz reader for users' files: every member or the named ones, with per-member and total bounds."""

from __future__ import annotations

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.io.npz import read_npz


def test_every_member_reads_the_open_ended_keys(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, a=np.arange(3), b=np.ones((2, 2)), c=np.array("text"))
    named = read_npz(path, ("a",), max_member_bytes=4096)
    assert list(named) == ["a"]
    everything = read_npz(path, ("a",), every_member=True, max_member_bytes=4096)
    assert sorted(everything) == ["a", "b", "c"] and str(everything["c"]) == "text"
    np.testing.assert_array_equal(everything["b"], np.ones((2, 2)))
    assert everything["a"].flags.writeable


def test_total_and_member_bounds_are_checked_before_reading(tmp_path):
    path = tmp_path / "b.npz"
    np.savez(path, a=np.zeros(1000), b=np.zeros(1000))  # 8 kB each, plus headers
    with pytest.raises(BundleBodyError, match=r"b\.npz: the thing's arrays declare .* bytes in all"):
        read_npz(path, (), every_member=True, max_member_bytes=1 << 20, max_total_bytes=10_000, what="thing")
    assert len(read_npz(path, ("a",), max_member_bytes=1 << 20, max_total_bytes=10_000)) == 1  # one member fits
    with pytest.raises(BundleBodyError, match="'a' declares .* more than the 4,096-byte limit"):
        read_npz(path, (), every_member=True, max_member_bytes=4096)
    with pytest.raises(BundleBodyError, match="missing 'z'"):
        read_npz(path, ("z",), every_member=True, max_member_bytes=1 << 20)


def test_text_past_the_last_unicode_code_point_is_refused(tmp_path):
    path = tmp_path / "u.npz"
    points = np.array(["ab"]).view(np.uint32).copy()
    points[0] = 0x110000  # one past U+10FFFF: numpy keeps it, str() of it fails deep inside Python
    np.savez(path, a=points.view("<U2"), b=np.array(["ok"], dtype=">U2"))
    with pytest.raises(BundleBodyError, match="'a' holds text that is not valid Unicode"):
        read_npz(path, ("a",), max_member_bytes=4096)
    assert str(read_npz(path, ("b",), max_member_bytes=4096)["b"][0]) == "ok"  # big-endian text reads
