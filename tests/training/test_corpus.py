"""The mocap corpus as training data (training/corpus.py): the fixed split, sampling strides, the index reader."""

from __future__ import annotations

import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.training.corpus import SOURCE_SETTINGS, SequenceEntry, is_held_out, read_index, select_sequences


def _entry(file: str, source: str, subject: str, trial: str) -> SequenceEntry:
    return SequenceEntry(file, source, subject, trial, 100, 120.0)


def test_split_is_fixed():
    assert is_held_out(_entry("npz/cmu_convseq2seq/test_walking_6.npz", "cmu_convseq2seq", "cmu_unknown", "x"))
    assert not is_held_out(_entry("npz/cmu_convseq2seq/train_walking_1.npz", "cmu_convseq2seq", "cmu_unknown", "x"))
    assert is_held_out(_entry("npz/cmu_usc_csci520/09_06.npz", "cmu_usc_csci520", "cmu_09", "09_06"))
    assert not is_held_out(_entry("npz/cmu_usc_csci520/07_05.npz", "cmu_usc_csci520", "cmu_07", "07_05"))
    assert is_held_out(_entry("npz/hdm05/HDM_dg_x.npz", "hdm05", "hdm05_dg", "x"))
    assert is_held_out(_entry("npz/cmu_bvh11/131_02.npz", "cmu_bvh11", "cmu_131", "131_02"))
    assert not is_held_out(_entry("npz/cmu_bvh11/131_01.npz", "cmu_bvh11", "cmu_131", "131_01"))


def test_selection_keeps_every_kth_sequence_in_file_order():
    stride = SOURCE_SETTINGS["hdm05"][2]
    rows = [_entry(f"npz/hdm05/{k:02d}.npz", "hdm05", "hdm05_bd", str(k)) for k in (5, 1, 4, 0, 3, 2)]
    picked = select_sequences(rows + [_entry("npz/aistpp/a.npz", "aistpp", "a", "a")], ["hdm05"])
    assert [e.stem for e in picked] == [f"{k:02d}" for k in range(0, 6, stride)]


def test_the_real_index_reads_and_a_missing_one_is_named(shared_data, tmp_path):
    entries = read_index(shared_data / "mocap")
    assert len(entries) > 300 and {"hdm05", "cmu_convseq2seq", "aistpp"} <= {e.source for e in entries}
    with pytest.raises(BundleBodyError, match="index.csv"):
        read_index(tmp_path)
