"""``bundlebody.io.atomic``: replacing files (old contents gone, no temporaries), a write interrupted by
``KeyboardInterrupt`` keeping the old file, and ``ResultFolder`` on its own -- a new, an empty and an earlier
result folder replaced as a whole, a failed block leaving the target untouched, foreign files and non-folders
refused with the folder named, the lock against a second writer, recovery of an interrupted two-rename swap
and of dead runs' staging folders (also for a name with glob metacharacters), nested result names.

``tests/io/test_keypoints.py`` checks the file writers' formats, permissions and failed writes;
``tests/test_kill.py`` SIGKILLs real runs at each write step.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import (
    KILL_POINT_ENV,
    ResultFolder,
    atomic_save_npz,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    checkpoint,
)

OWN = {"fits.npz", "summary.json"}


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _write_result(folder: Path, **files: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).write_text(text)


# ------------------------------------------------------------------------------------------------- files


def test_each_writer_replaces_an_existing_file_completely(tmp_path):
    path = tmp_path / "out"
    path.write_bytes(b"x" * 10_000)
    atomic_write_bytes(path, b"short")
    assert path.read_bytes() == b"short"
    atomic_write_text(path, "text")
    assert path.read_text() == "text"
    atomic_write_json(path, {"a": [1, 2]})
    assert json.loads(path.read_text()) == {"a": [1, 2]} and path.read_text().endswith("\n")
    atomic_save_npz(path, x=np.arange(3))
    with np.load(path, allow_pickle=False) as z:
        assert z.files == ["x"] and z["x"].tolist() == [0, 1, 2]
    assert _names(tmp_path) == ["out"]


def test_json_writes_paths_as_text_and_refuses_other_objects(tmp_path):
    atomic_write_json(tmp_path / "j.json", {"path": Path("a") / "b.npz", "n": np.int64(3), "m": np.eye(2)})
    back = json.loads((tmp_path / "j.json").read_text())
    assert back == {"path": os.path.join("a", "b.npz"), "n": 3, "m": [[1.0, 0.0], [0.0, 1.0]]}
    with pytest.raises(TypeError, match="set is not JSON serializable"):
        atomic_write_json(tmp_path / "k.json", {"s": {1, 2}})
    assert not (tmp_path / "k.json").exists()


def test_text_writer_refuses_bytes(tmp_path):
    with pytest.raises(TypeError, match="needs a str, got bytes"):
        atomic_write_text(tmp_path / "t.txt", b"bytes")
    assert _names(tmp_path) == []


def test_text_writer_honours_the_encoding(tmp_path):
    atomic_write_text(tmp_path / "t.txt", "é", encoding="latin-1")
    assert (tmp_path / "t.txt").read_bytes() == b"\xe9"


def test_keyboard_interrupt_mid_write_keeps_the_old_file_and_no_temporary(tmp_path):
    class Interrupted:
        def __array__(self, *args, **kwargs):
            raise KeyboardInterrupt

    path = tmp_path / "out.npz"
    path.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        atomic_save_npz(path, a=np.arange(100), b=Interrupted())
    assert path.read_bytes() == b"old" and _names(tmp_path) == ["out.npz"]


def test_checkpoint_is_silent_unless_its_step_is_named(monkeypatch, capsys):
    monkeypatch.setenv(KILL_POINT_ENV, "some-other-step")
    checkpoint("folder-staged")
    monkeypatch.delenv(KILL_POINT_ENV)
    checkpoint("folder-staged")
    assert capsys.readouterr().err == ""


# ------------------------------------------------------------------------------------------ ResultFolder


def test_a_new_folder_gets_exactly_the_staged_files(tmp_path):
    target = tmp_path / "deep" / "fit"
    with ResultFolder(target, OWN) as staging:
        assert staging.parent == target.parent and staging.name.startswith(".fit.") and staging.name.endswith(".tmp")
        assert not target.exists()  # nothing is visible until the block ends
        (staging / "fits.npz").write_text("new")
    assert _names(target) == ["fits.npz"] and (target / "fits.npz").read_text() == "new"
    assert _names(target.parent) == [".fit.lock", "fit"]  # the staging folder is gone


def test_an_empty_folder_is_replaced(tmp_path):
    target = tmp_path / "fit"
    target.mkdir()
    with ResultFolder(target, OWN) as staging:
        (staging / "summary.json").write_text("{}")
    assert _names(target) == ["summary.json"]


def test_an_earlier_result_is_replaced_as_a_whole(tmp_path):
    target = tmp_path / "fit"
    _write_result(target, **{"fits.npz": "old", "summary.json": "old"})
    with ResultFolder(target, OWN) as staging:
        assert (target / "fits.npz").read_text() == "old"  # readers still see the old result
        (staging / "fits.npz").write_text("new")
    assert _names(target) == ["fits.npz"]  # the old summary.json does not survive beside the new files
    assert (target / "fits.npz").read_text() == "new"
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith((".tmp", ".old"))] == []


def test_a_failed_block_leaves_the_old_result_and_no_staging_folder(tmp_path):
    target = tmp_path / "fit"
    _write_result(target, **{"fits.npz": "old"})
    with pytest.raises(RuntimeError, match="fit failed"):
        with ResultFolder(target, OWN) as staging:
            (staging / "fits.npz").write_text("half")
            raise RuntimeError("fit failed")
    assert _names(target) == ["fits.npz"] and (target / "fits.npz").read_text() == "old"
    assert _names(tmp_path) == [".fit.lock", "fit"]
    with ResultFolder(target, OWN) as staging:  # the lock was released
        (staging / "fits.npz").write_text("new")
    assert (target / "fits.npz").read_text() == "new"


def test_a_folder_with_foreign_files_is_refused_and_kept(tmp_path):
    target = tmp_path / "fit"
    _write_result(target, **{"fits.npz": "old", "notes.txt": "mine", "a.txt": "", "b.txt": "", "c.txt": ""})
    listed = r"--out .*fit: holds files this command did not write \(a\.txt, b\.txt, c\.txt, \.\.\.\)"
    with pytest.raises(BundleBodyError, match=listed):
        with ResultFolder(target, OWN):
            pytest.fail("the block must not run")
    assert _names(target) == ["a.txt", "b.txt", "c.txt", "fits.npz", "notes.txt"]


NESTED = {"tracks": {"fits.npz", "summary.json"}}
"""Like ``fit VIDEO``: ``tracks/<id>/`` subfolders holding a fit each."""


def test_nested_result_names_are_allowed_and_others_refused(tmp_path):
    target = tmp_path / "video"
    _write_result(target / "tracks" / "0", **{"fits.npz": "old", "summary.json": "old"})
    _write_result(target / "tracks" / "3", **{"fits.npz": "old"})
    (target / "summary.json").write_text("old")
    with ResultFolder(target, {"summary.json", "tracks"}, NESTED) as staging:
        _write_result(staging / "tracks" / "1", **{"fits.npz": "new"})
    assert _names(target) == ["tracks"] and _names(target / "tracks") == ["1"]  # tracks 0 and 3 are gone
    # a file of another name inside a track folder is foreign, named by its path in the result
    (target / "tracks" / "1" / "mine.csv").write_text("y")
    with pytest.raises(BundleBodyError, match=r"\(tracks/1/mine\.csv\)"):
        with ResultFolder(target, {"summary.json", "tracks"}, NESTED):
            pass
    assert (target / "tracks" / "1" / "mine.csv").read_text() == "y"


def test_a_stray_file_directly_in_a_nested_folder_is_named_by_its_own_path(tmp_path):
    target = tmp_path / "video"
    _write_result(target / "tracks", **{"notes.txt": "mine"})
    with pytest.raises(BundleBodyError, match=r"\(tracks/notes\.txt\)"):
        with ResultFolder(target, {"tracks"}, NESTED):
            pass


def test_a_file_directly_in_a_nested_folder_is_foreign_even_with_an_own_name(tmp_path):
    target = tmp_path / "video"
    _write_result(target / "tracks", **{"fits.npz": "the user's file"})
    try:
        with pytest.raises(BundleBodyError, match=r"tracks/fits\.npz"):
            with ResultFolder(target, {"tracks"}, NESTED) as staging:
                _write_result(staging / "tracks" / "0", **{"fits.npz": "new"})
    finally:
        assert (target / "tracks" / "fits.npz").exists(), "the user's file was deleted"


def test_a_target_that_is_a_file_is_refused_with_the_option_named(tmp_path):
    target = tmp_path / "fit"
    target.write_text("a file")
    with pytest.raises(BundleBodyError, match=rf"^--dataset {target}: exists and is not a folder"):
        with ResultFolder(target, OWN, option="--dataset"):
            pass
    assert target.read_text() == "a file"


def test_a_parent_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "plain").write_text("x")
    with pytest.raises(BundleBodyError, match=r"plain is a file, not a folder"):
        with ResultFolder(tmp_path / "plain" / "fit", OWN):
            pass


def test_a_second_writer_is_refused_while_the_first_holds_the_lock(tmp_path):
    target = tmp_path / "fit"
    with ResultFolder(target, OWN) as staging:
        with pytest.raises(BundleBodyError, match=rf"--out {target}: another bundlebody run is writing this folder"):
            with ResultFolder(tmp_path / "." / "fit", OWN):
                pass
        assert staging.is_dir()  # the refused writer did not touch the first one's staging folder
        (staging / "fits.npz").write_text("first")
    assert (target / "fits.npz").read_text() == "first"


@pytest.mark.parametrize("name", ["fit", "run[1]*?"])
def test_an_interrupted_two_rename_swap_is_undone_and_dead_staging_removed(tmp_path, name):
    target = tmp_path / name
    # a run died between "target -> .name.X.old" and "staging -> target", and another before its commit
    old = tmp_path / f".{name}.0123456789ab.old"
    _write_result(old, **{"fits.npz": "previous"})
    dead = tmp_path / f".{name}.ba9876543210.tmp"
    _write_result(dead, **{"fits.npz": "half"})
    unrelated = tmp_path / ".other.0123456789ab.tmp"
    _write_result(unrelated, **{"x": "keep"})
    with ResultFolder(target, OWN) as staging:
        # the previous result is back in place before this run replaces it
        assert (target / "fits.npz").read_text() == "previous"
        assert not old.exists() and not dead.exists()
        (staging / "summary.json").write_text("new")
    assert _names(target) == ["summary.json"]
    assert unrelated.is_dir()  # another folder's temporaries are not this run's to delete
