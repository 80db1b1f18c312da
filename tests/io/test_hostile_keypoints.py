"""Hostile keypoint inputs (issue 14): every case is a one-line BundleBodyError naming the file and the field,
raised before anything large is allocated, or a valid sequence with the bad keypoints made missing.

The blow-ups of the issue (image_id 10^9 / 10^6 / 2^63, a zip-bomb npz, an npy header declaring 570 GiB)
are also run in a subprocess whose address space is capped at 2 GB (``RLIMIT_AS``), so an allocation
before the check would fail the test instead of passing by luck.
"""

from __future__ import annotations

import io
import json
import logging
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bundlebody.body.model import COCO17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.io import keypoints as kmod
from bundlebody.io.keypoints import (
    KeypointSequence,
    read_coco_results,
    read_keypoints,
    read_keypoints_json,
    read_keypoints_npz,
    read_openpose_folder,
    write_keypoints_json,
    write_keypoints_npz,
)

TWO_GB = 2 << 30


def _entry(image_id, keypoints=None, **extra) -> dict:
    return {"image_id": image_id, "category_id": 1, "keypoints": keypoints or [100.0, 120.0, 0.9] * 17, "score": 0.9, **extra}


def _coco(path: Path, entries) -> Path:
    path.write_text(json.dumps(entries))
    return path


def _one_line(error: BundleBodyError, *fragments: str) -> str:
    message = str(error)
    assert "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return message


def _sequence(**kw) -> KeypointSequence:
    kp = np.tile(np.array([100.0, 120.0, 0.9]), (17, 1))
    return KeypointSequence.from_frames([[(kp, 0.9)], [], [(kp + 1, 0.8), (kp + 2, 0.7)]], **kw)


def _npz_arrays(seq: KeypointSequence, tmp_path: Path) -> dict[str, np.ndarray]:
    path = write_keypoints_npz(tmp_path / "valid.npz", seq)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array)
    return buf.getvalue()


def _zip(path: Path, members: dict[str, bytes], compression=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def _lying_header(shape: tuple, descr: str = "<f8") -> bytes:
    """An npy header declaring ``shape`` followed by a few bytes of data (a 4 KB file claiming GiBs)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue() + b"\0" * 4000


def _in_capped_subprocess(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter limited to 2 GB of address space."""
    prelude = f"import resource\nresource.setrlimit(resource.RLIMIT_AS, ({TWO_GB}, {TWO_GB}))\n"
    return subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, timeout=300)


# ------------------------------------------------------------------------------------------ COCO frame counts


@pytest.mark.parametrize("image_id", [10**9, 10**6, 2**63, kmod.MAX_FRAMES])
def test_coco_huge_image_id_is_a_one_line_error(tmp_path, image_id):
    path = _coco(tmp_path / "ids.json", [_entry(0), _entry(image_id)])
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    _one_line(info.value, str(path), "entry 1", "'image_id'", str(image_id), "200,000-frame limit")


def test_coco_largest_image_id_is_read(tmp_path):
    seq = read_coco_results(_coco(tmp_path / "last.json", [_entry(kmod.MAX_FRAMES - 1)]))
    assert seq.num_frames == kmod.MAX_FRAMES and int(seq.people.sum()) == 1


def test_coco_frames_argument_beyond_the_limit(tmp_path):
    with pytest.raises(BundleBodyError, match="200,000-frame limit"):
        read_coco_results(_coco(tmp_path / "few.json", [_entry(0)]), frames=10**7)


def test_person_slots_are_bounded_before_allocating(tmp_path, monkeypatch):
    monkeypatch.setattr(kmod, "MAX_PERSON_SLOTS", 5)
    entries = [_entry(t) for t in range(3)] + [_entry(0), _entry(0)]  # 3 frames x 3 people = 9 slots
    with pytest.raises(BundleBodyError) as info:
        read_coco_results(_coco(tmp_path / "crowd.json", entries))
    _one_line(info.value, "crowd.json", "3 frames x 3 people", "person slots")


def test_openpose_folder_with_more_files_than_frames_allowed(tmp_path, monkeypatch):
    monkeypatch.setattr(kmod, "MAX_FRAMES", 3)
    for i in range(5):
        (tmp_path / f"v_{i:012d}_keypoints.json").write_text('{"people": []}')
    with pytest.raises(BundleBodyError) as info:
        read_openpose_folder(tmp_path)
    _one_line(info.value, str(tmp_path), "more than 3", "frame limit")


# ------------------------------------------------------------------------------------------ numbers in JSON


@pytest.mark.parametrize("digits", [400, 5000])
@pytest.mark.parametrize("where_in_file", ["keypoints", "image_id", "score"])
def test_very_long_numbers_are_one_line_errors(tmp_path, digits, where_in_file):
    long_number = "1" * digits
    entry = '{"image_id": 0, "category_id": 1, "keypoints": [%s], "score": 0.5}' % ", ".join(["1.0"] * 51)
    if where_in_file == "keypoints":
        entry = entry.replace("[1.0,", f"[{long_number},", 1)
    elif where_in_file == "image_id":
        entry = entry.replace('"image_id": 0', f'"image_id": {long_number}')
    else:
        entry = entry.replace('"score": 0.5', f'"score": {long_number}.5')
    path = tmp_path / "long.json"
    path.write_text(f"[{entry}]")
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    _one_line(info.value, str(path), f"{digits if where_in_file != 'score' else digits + 2} characters")


def test_long_numbers_in_bundlebody_json_and_openpose(tmp_path):
    doc = json.loads(json.dumps({"format": "bundlebody-keypoints", "version": 1, "keypoint_names": list(COCO17_NAMES),
                                 "fps": 30, "image_size": [640, 480], "frames": []}))  # fmt: skip
    text = json.dumps(doc).replace('"fps": 30', '"fps": ' + "3" * 400)
    (tmp_path / "own.json").write_text(text)
    with pytest.raises(BundleBodyError, match="400 characters"):
        read_keypoints_json(tmp_path / "own.json")
    folder = tmp_path / "op"
    folder.mkdir()
    (folder / "v_000000000000_keypoints.json").write_text('{"people": [{"pose_keypoints_2d": [%s]}]}' % ("9" * 5000))
    with pytest.raises(BundleBodyError, match=r"v_000000000000_keypoints\.json.*5000 characters"):
        read_keypoints(folder)


def test_nan_and_inf_keypoints_become_missing(tmp_path):
    path = tmp_path / "nan.json"
    kp = "[NaN, 5, 0.9, Infinity, 5, 0.9, 1, -Infinity, 0.9, " + ", ".join(["10.0, 10.0, 0.9"] * 14) + "]"
    path.write_text('[{"image_id": 0, "category_id": 1, "keypoints": %s, "score": NaN}]' % kp)
    seq = read_keypoints(path)
    assert np.all(np.isfinite(seq.keypoints)) and np.all(seq.keypoints[0, 0, :3] == 0)
    assert seq.keypoints[0, 0, 3, 2] == np.float32(0.9) and seq.scores[0, 0] == 0


# ------------------------------------------------------------------------------------------ absurd values


def test_keypoint_far_outside_the_image_is_missing_with_one_warning(tmp_path, caplog):
    rows = [[100.0, 120.0, 0.99] for _ in range(17)]
    rows[0] = [-1e30, 120.0, 0.99]
    rows[5] = [640 * 10 + 1, 120.0, 0.99]  # just beyond 10 image widths
    rows[6] = [640 * 10 - 1, 120.0, 0.99]  # just inside: kept
    doc = {"format": "bundlebody-keypoints", "version": 1, "keypoint_names": list(COCO17_NAMES), "fps": 30,
           "image_size": [640, 480], "frames": [{"people": [{"keypoints": rows, "score": 0.9}]}] * 3}  # fmt: skip
    path = tmp_path / "far.json"
    path.write_text(json.dumps(doc))
    with caplog.at_level(logging.WARNING, logger="bundlebody.io.keypoints"):
        seq = read_keypoints(path)
    assert np.all(seq.keypoints[:, 0, [0, 5]] == 0) and np.all(seq.keypoints[:, 0, 6, 2] > 0)
    warnings = [r.getMessage() for r in caplog.records if r.name == "bundlebody.io.keypoints"]
    assert len(warnings) == 1, warnings
    assert "6 keypoint(s)" in warnings[0] and str(path) in warnings[0] and "x=-1e+30" in warnings[0] and "\n" not in warnings[0]


def test_keypoint_far_away_without_image_size(tmp_path, caplog):
    kp = [100.0, 120.0, 0.99] * 17
    kp[0] = -1e30
    with caplog.at_level(logging.WARNING, logger="bundlebody.io.keypoints"):
        seq = read_keypoints(_coco(tmp_path / "c.json", [_entry(0, kp)]))
    assert np.all(seq.keypoints[0, 0, 0] == 0) and seq.keypoints[0, 0, 1, 2] > 0
    assert any("no image size" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("size, shown", [([1e300, 1e300], "1e+300"), ([1920, 10**6], "1000000"), ([0, 480], "[0, 480]")])
def test_absurd_image_size_is_a_one_line_error_with_the_real_number(tmp_path, size, shown):
    doc = {"format": "bundlebody-keypoints", "version": 1, "keypoint_names": list(COCO17_NAMES), "fps": 30,
           "image_size": size, "frames": []}  # fmt: skip
    path = tmp_path / "size.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    message = _one_line(info.value, str(path), "image_size", shown)
    assert "e+18" not in message


def test_absurd_image_size_in_npz(tmp_path):
    arrays = _npz_arrays(_sequence(), tmp_path)
    arrays["image_size"] = np.array([1e300, 1e300])
    np.savez(tmp_path / "size.npz", **arrays)
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(tmp_path / "size.npz")
    _one_line(info.value, "size.npz", "image_size", "1e+300")


# ------------------------------------------------------------------------------------------ value types


@pytest.mark.parametrize("dtype, word", [(str, "text"), (complex, "complex"), (bool, "booleans")])
@pytest.mark.parametrize("key", ["keypoints", "scores", "people"])
def test_npz_values_that_are_not_real_numbers(tmp_path, dtype, word, key):
    arrays = _npz_arrays(_sequence(), tmp_path)
    arrays[key] = arrays[key].astype(dtype)
    np.savez(tmp_path / "typed.npz", **arrays)
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(tmp_path / "typed.npz")
    _one_line(info.value, "typed.npz", f"'{key}'", word)


def test_npz_object_array_is_refused_without_unpickling(tmp_path):
    arrays = _npz_arrays(_sequence(), tmp_path)
    arrays["keypoints"] = np.array([object()] * 3, dtype=object)
    np.savez(tmp_path / "objects.npz", **arrays)  # pickled member
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(tmp_path / "objects.npz")
    _one_line(info.value, "objects.npz", "'keypoints'", "Python objects")


@pytest.mark.parametrize("values", [[["1", "2", "0.5"]], [[1j, 2, 0.5]], [[True, False, True]]])
def test_hand_built_sequence_refuses_strings_complex_and_bool(values):
    keypoints = np.array(values * 17).reshape(1, 1, 17, 3)
    assert keypoints.dtype.kind in "Ucb"
    with pytest.raises(BundleBodyError, match="real numbers"):
        KeypointSequence(keypoints, np.zeros((1, 1)), [1], source="mine")


def test_json_keypoints_as_strings_or_booleans(tmp_path):
    for bad in ['"12.5"', "true", "[1]"]:
        text = json.dumps([_entry(0)]).replace("100.0", bad, 1)
        path = _coco(tmp_path / "strings.json", [])
        path.write_text(text)
        with pytest.raises(BundleBodyError) as info:
            read_keypoints(path)
        _one_line(info.value, str(path), "entry 0: 'keypoints'[0]", "not a number")


# ------------------------------------------------------------------------------------------ npz sizes


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> Path:
    """A real zip bomb (~0.4 MB): a valid keypoint npz whose 'scores' inflate to more than the member limit."""
    folder = tmp_path_factory.mktemp("bomb")
    arrays = _npz_arrays(_sequence(), folder)
    path = folder / "bomb.npz"
    count = kmod._NPZ_MEMBER_BYTES // 8 + 1024
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for key, value in arrays.items():
            if key != "scores":
                archive.writestr(f"{key}.npy", _npy(value))
        with archive.open("scores.npy", "w", force_zip64=True) as member:  # streamed: never in memory at once
            np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False, "shape": (count,)})
            zeros = bytes(1 << 24)
            left = count * 8
            while left:
                member.write(zeros[: min(left, len(zeros))])
                left -= min(left, len(zeros))
    return path


def test_zip_bomb_npz_is_refused_by_its_declared_size(bomb):
    assert bomb.stat().st_size < 2_000_000
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(bomb)
    _one_line(info.value, "bomb.npz", "'scores'", "declares", "limit")


def test_npy_header_declaring_570_gib(tmp_path):
    arrays = _npz_arrays(_sequence(), tmp_path)
    members = {f"{k}.npy": _npy(v) for k, v in arrays.items()}
    members["keypoints.npy"] = _lying_header((150_000, 1_000, 17, 3))  # 570 GiB of float64 in a 4 KB member
    path = _zip(tmp_path / "liar.npz", members)
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    _one_line(info.value, "liar.npz", "'keypoints'", "person slots")
    members["keypoints.npy"] = _lying_header((100, 10, 17, 3))  # within the limits, but more than the member holds
    path = _zip(tmp_path / "short.npz", members)
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    _one_line(info.value, "short.npz", "'keypoints'", "declares shape", "holds")


def test_blow_ups_stay_within_2_gb(tmp_path, bomb):
    """The issue's blow-ups, in one interpreter capped at 2 GB: image_ids 10^9, 10^6, 2^63, an npy header
    declaring 570 GiB, a zip bomb. Each must end in the one-line error, not a MemoryError or a kill."""
    ids = [_coco(tmp_path / f"id{i}.json", [_entry(0), _entry(image_id)]) for i, image_id in enumerate([10**9, 10**6, 2**63])]
    arrays = _npz_arrays(_sequence(), tmp_path)
    members = {f"{k}.npy": _npy(v) for k, v in arrays.items()}
    liar = _zip(tmp_path / "liar.npz", dict(members, **{"keypoints.npy": _lying_header((150_000, 1_000, 17, 3))}))
    paths = ids + [liar, bomb]
    result = _in_capped_subprocess(
        "from bundlebody.io.keypoints import read_keypoints\nfrom bundlebody.errors import BundleBodyError\n"
        f"for p in {[str(p) for p in paths]!r}:\n"
        "    try:\n        read_keypoints(p)\n        print('READ', p)\n"
        "    except BundleBodyError as e:\n        print('ERR', e)\n"
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.count("ERR ") == 5 and "READ" not in result.stdout, result.stdout
    assert result.stdout.count("frame limit") == 3 and "person slots" in result.stdout and "declares" in result.stdout


@pytest.mark.slow
def test_largest_accepted_npz_reads_within_2_gb(tmp_path):
    """A clip at the person-slot limit (200,000 frames x 5 people) is read in a 2 GB address space."""
    t, p = kmod.MAX_FRAMES, kmod.MAX_PERSON_SLOTS // kmod.MAX_FRAMES
    keypoints = np.zeros((t, p, 17, 3), np.float32)
    keypoints[:, 0] = (100.0, 120.0, 0.9)
    seq = KeypointSequence(keypoints, np.full((t, p), 0.5, np.float32), np.full(t, 1), image_size=(640, 480))
    write_keypoints_npz(tmp_path / "long.npz", seq)
    del seq, keypoints
    result = _in_capped_subprocess(
        f"from bundlebody.io.keypoints import read_keypoints\ns = read_keypoints({str(tmp_path / 'long.npz')!r})\n"
        "print(s.keypoints.shape, float(s.keypoints[..., 2].sum()))\n"
    )
    assert result.returncode == 0, result.stderr
    assert f"({t}, {p}, 17, 3)" in result.stdout


def test_text_file_named_npz_says_so_without_pickles(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("these are my notes, not an archive\n" * 3)
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    message = _one_line(info.value, str(path), "not an .npz file", "not a zip archive")
    assert "pickle" not in message.lower()
    short = tmp_path / "short.npz"
    short.write_text("hi\n")
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(short)
    assert "pickle" not in str(info.value).lower() and "not an .npz" in str(info.value)


def test_npy_file_named_npz(tmp_path):
    path = tmp_path / "array.npz"
    path.write_bytes(_npy(np.zeros((2, 17, 3))))
    with pytest.raises(BundleBodyError) as info:
        read_keypoints_npz(path)
    _one_line(info.value, str(path), "single .npy array")


# ------------------------------------------------------------------------------------------ non-regular files


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_fifo_is_refused_without_blocking(tmp_path, suffix):
    fifo = tmp_path / f"pipe{suffix}"
    os.mkfifo(fifo)
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(fifo)  # open() on a FIFO without a writer would block forever
    _one_line(info.value, str(fifo), "FIFO")


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_dev_zero_is_refused_without_reading(tmp_path, suffix):
    link = tmp_path / f"zero{suffix}"
    link.symlink_to("/dev/zero")
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(link)
    _one_line(info.value, str(link), "device")


def test_folder_where_a_file_is_expected(tmp_path):
    folder = tmp_path / "results.json"
    folder.mkdir()
    for reader in (read_coco_results, read_keypoints_json, read_keypoints_npz):
        with pytest.raises(BundleBodyError) as info:
            reader(folder)
        _one_line(info.value, str(folder), "folder")
    op = tmp_path / "op"
    op.mkdir()
    (op / "v_000000000000_keypoints.json").write_text('{"people": []}')
    (op / "v_000000000001_keypoints.json").mkdir()
    os.mkfifo(op / "v_000000000002_keypoints.json")
    with pytest.raises(BundleBodyError) as info:
        read_openpose_folder(op)
    _one_line(info.value, "v_000000000001_keypoints.json", "folder")


def test_oversized_json_is_refused_before_reading(tmp_path):
    path = tmp_path / "huge.json"
    with open(path, "wb") as f:  # sparse: no disk used, nothing to parse
        f.truncate(kmod.MAX_JSON_BYTES + 1)
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    _one_line(info.value, str(path), "64,000,000-byte limit", ".npz")


def test_round_trips_still_exact(tmp_path):
    seq = _sequence(image_size=(640, 480), fps=30.0)
    for writer, reader, name in ((write_keypoints_npz, read_keypoints_npz, "a.npz"), (write_keypoints_json, read_keypoints_json, "a.json")):
        back = reader(writer(tmp_path / name, seq))
        np.testing.assert_array_equal(back.keypoints, seq.keypoints)
        np.testing.assert_array_equal(back.scores, seq.scores)
        assert back.fps == 30.0 and back.image_size.tolist() == [640, 480]
