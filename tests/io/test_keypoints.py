"""Keypoint readers/writers (bundlebody.io.keypoints) and atomic writes (bundlebody.io.atomic)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from bundlebody.body.model import COCO17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import atomic_save_npz, atomic_write_bytes, atomic_write_json, atomic_write_text
from bundlebody.io.keypoints import (
    BODY25_TO_COCO17,
    COCO18_TO_COCO17,
    KeypointSequence,
    read_coco_results,
    read_keypoints,
    read_keypoints_json,
    read_keypoints_npz,
    read_openpose_folder,
    sanitize_keypoints,
    write_keypoints,
    write_keypoints_json,
    write_keypoints_npz,
)

BODY25 = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "MidHip", "RHip",
    "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar", "LBigToe", "LSmallToe",
    "LHeel", "RBigToe", "RSmallToe", "RHeel",
)  # fmt: skip
COCO18 = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "RHip", "RKnee",
    "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
)  # fmt: skip


def _openpose_name(coco_name: str) -> str:
    side, part = coco_name.split("_") if "_" in coco_name else ("", coco_name)
    return {"left": "L", "right": "R", "": ""}[side] + part.capitalize()


def _person(seed: int, conf: float = 0.9) -> np.ndarray:
    """A (17, 3) person with distinct coordinates."""
    rng = np.random.default_rng(seed)
    kp = np.empty((17, 3))
    kp[:, :2] = rng.uniform(0, 640, size=(17, 2))
    kp[:, 2] = conf
    return kp


def _sequence(**kw) -> KeypointSequence:
    frames = [
        [(_person(1), 0.9), (_person(2, 0.5), 0.95)],
        [],
        [(_person(3, 0.7), 0.4)],
    ]
    return KeypointSequence.from_frames(frames, **kw)


def _assert_same(a: KeypointSequence, b: KeypointSequence) -> None:
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.people, b.people)
    assert (a.image_size is None) == (b.image_size is None)
    if a.image_size is not None:
        np.testing.assert_array_equal(a.image_size, b.image_size)
    assert a.fps == b.fps


def _no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


# ------------------------------------------------------------------------------------------------
# KeypointSequence


def test_sequence_shapes_padding_and_best_person():
    seq = _sequence()
    assert seq.keypoints.shape == (3, 2, 17, 3) and seq.keypoints.dtype == np.float32
    assert seq.scores.shape == (3, 2) and seq.people.tolist() == [2, 0, 1]
    assert np.all(seq.keypoints[1] == 0) and np.all(seq.keypoints[2, 1] == 0) and seq.scores[2, 1] == 0
    best = seq.best_person()
    assert best.shape == (3, 17, 3)
    np.testing.assert_allclose(best[0], _person(2, 0.5), rtol=1e-6)  # higher score wins
    assert np.all(best[1] == 0)  # nobody
    np.testing.assert_allclose(best[2], _person(3, 0.7), rtol=1e-6)
    assert seq.best_person_index().tolist() == [1, -1, 0]


def test_best_person_ignores_padding_even_with_zero_scores():
    seq = KeypointSequence.from_frames([[(_person(1), 0.0)], [(_person(2), 0.0), (_person(3), 0.0)]])
    assert seq.best_person_index().tolist() == [0, 0]
    empty = KeypointSequence.from_frames([[], []])
    assert empty.keypoints.shape == (2, 0, 17, 3) and np.all(empty.best_person() == 0)


def test_sanitisation_rules():
    kp = np.array(
        [[10, 20, math.nan], [math.inf, 5, 0.5], [3, 4, 1.7], [3, 4, -0.2], [7, 8, 0.0], [1e39, 2, 0.5]]
    )
    out = sanitize_keypoints(kp)
    assert out.dtype == np.float32 and np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, [[0, 0, 0], [0, 0, 0], [3, 4, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    seq = KeypointSequence(np.full((1, 1, 17, 3), math.nan), [[math.nan]], [1])
    assert np.all(seq.keypoints == 0) and seq.scores[0, 0] == 0


def test_sequence_rejects_bad_fields():
    with pytest.raises(BundleBodyError, match="shape"):
        KeypointSequence(np.zeros((2, 1, 18, 3)), np.zeros((2, 1)), [1, 1], source="x.npz")
    with pytest.raises(BundleBodyError, match="people counts"):
        KeypointSequence(np.zeros((1, 1, 17, 3)), np.zeros((1, 1)), [2])
    with pytest.raises(BundleBodyError, match="fps"):
        _sequence(fps=-1.0)
    with pytest.raises(BundleBodyError, match="image_size"):
        _sequence(image_size=[640])


# ------------------------------------------------------------------------------------------------
# Own formats


@pytest.mark.parametrize("suffix", [".npz", ".json"])
@pytest.mark.parametrize("meta", [{}, {"fps": 29.97, "image_size": (640, 480)}])
def test_round_trip(tmp_path, suffix, meta):
    seq = _sequence(**meta)
    path = tmp_path / f"kp{suffix}"
    write_keypoints(path, seq)
    back = read_keypoints(path)
    _assert_same(seq, back)
    assert back.source == str(path)
    assert _no_temp_files(tmp_path)
    reader = read_keypoints_npz if suffix == ".npz" else read_keypoints_json
    _assert_same(seq, reader(path))


def test_npz_contents(tmp_path):
    path = write_keypoints_npz(tmp_path / "kp.npz", _sequence(fps=25))
    with np.load(path, allow_pickle=False) as z:
        assert int(z["format_version"]) == 1
        assert tuple(z["keypoint_names"].tolist()) == COCO17_NAMES
        assert z["keypoints"].shape == (3, 2, 17, 3) and z["image_size"].size == 0 and float(z["fps"]) == 25


def test_json_contents(tmp_path):
    path = write_keypoints_json(tmp_path / "kp.json", _sequence(image_size=(640, 480)))
    doc = json.loads(path.read_text())
    assert doc["format"] == "bundlebody-keypoints" and doc["version"] == 1
    assert doc["keypoint_names"] == list(COCO17_NAMES) and doc["fps"] is None and doc["image_size"] == [640, 480]
    assert [len(f["people"]) for f in doc["frames"]] == [2, 0, 1]
    assert len(doc["frames"][0]["people"][0]["keypoints"]) == 17


def test_npz_checks_version_and_names(tmp_path):
    seq = _sequence()
    base = dict(
        keypoints=seq.keypoints, scores=seq.scores, people=seq.people, image_size=np.zeros(0, np.int64),
        fps=np.zeros(0), format_version=np.asarray(1), keypoint_names=np.asarray(COCO17_NAMES),
    )  # fmt: skip
    atomic_save_npz(tmp_path / "v2.npz", **{**base, "format_version": np.asarray(2)})
    with pytest.raises(BundleBodyError, match=r"v2\.npz.*format_version.*2"):
        read_keypoints_npz(tmp_path / "v2.npz")
    names = list(COCO17_NAMES)
    names[1], names[2] = names[2], names[1]
    atomic_save_npz(tmp_path / "names.npz", **{**base, "keypoint_names": np.asarray(names)})
    with pytest.raises(BundleBodyError, match=r"names\.npz.*keypoint_names"):
        read_keypoints_npz(tmp_path / "names.npz")
    atomic_save_npz(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(BundleBodyError, match=r"other\.npz.*missing 'keypoints'"):
        read_keypoints(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(BundleBodyError, match=r"junk\.npz"):
        read_keypoints(tmp_path / "junk.npz")


def test_json_checks_version_and_fields(tmp_path):
    path = write_keypoints_json(tmp_path / "kp.json", _sequence())
    doc = json.loads(path.read_text())
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**doc, "version": 7}))
    with pytest.raises(BundleBodyError, match=r"bad\.json.*version.*7"):
        read_keypoints(bad)
    bad.write_text(json.dumps({**doc, "version": math.nan}))
    with pytest.raises(BundleBodyError, match=r"bad\.json.*'version' must be an integer"):
        read_keypoints(bad)
    doc["frames"][2]["people"][0]["keypoints"] = doc["frames"][2]["people"][0]["keypoints"][:16]
    bad.write_text(json.dumps(doc))
    with pytest.raises(BundleBodyError, match=r"bad\.json.*frame 2, person 0.*16"):
        read_keypoints(bad)


# ------------------------------------------------------------------------------------------------
# COCO results


def _coco_entry(image_id: int, kp: np.ndarray, score: float | None = None) -> dict:
    entry = {"image_id": image_id, "category_id": 1, "keypoints": kp.reshape(-1).tolist()}
    if score is not None:
        entry["score"] = score
    return entry


def test_coco_results_people_and_missing_frames(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(
        json.dumps([_coco_entry(3, _person(1), 0.8), _coco_entry(0, _person(2), 0.6), _coco_entry(3, _person(3), 0.9)])
    )
    seq = read_keypoints(path)
    assert seq.num_frames == 4 and seq.people.tolist() == [1, 0, 0, 2]
    np.testing.assert_allclose(seq.keypoints[3, 0], _person(1), rtol=1e-6)  # file order kept within a frame
    np.testing.assert_allclose(seq.best_person()[3], _person(3), rtol=1e-6)
    np.testing.assert_allclose(seq.scores[3], [0.8, 0.9], rtol=1e-6)
    assert seq.image_size is None and seq.fps is None
    longer = read_coco_results(path, frames=6)
    assert longer.num_frames == 6 and longer.people.tolist() == [1, 0, 0, 2, 0, 0]
    with pytest.raises(BundleBodyError, match=r"results\.json.*entry 0.*image_id"):
        read_coco_results(path, frames=2)


def test_coco_nan_and_none_become_missing(tmp_path):
    kp = _person(1).reshape(-1).tolist()
    kp[0:3] = [None, None, None]
    kp[3:6] = [float("nan"), 12.0, 0.9]
    kp[8] = 2  # COCO GT "visible" flag -> confidence 1
    path = tmp_path / "nan.json"
    path.write_text(json.dumps([{"image_id": 0, "category_id": 1, "keypoints": kp}]))  # NaN literal, no score
    seq = read_coco_results(path)
    assert np.all(np.isfinite(seq.keypoints)) and np.all(np.isfinite(seq.scores))
    np.testing.assert_array_equal(seq.keypoints[0, 0, :2], 0)
    assert seq.keypoints[0, 0, 2, 2] == 1.0
    assert seq.scores[0, 0] == pytest.approx((1.0 + 14 * 0.9) / 17, rel=1e-6)  # missing score = mean conf


def test_coco_wrong_keypoint_count_names_file_and_entry(tmp_path):
    path = tmp_path / "short_results.json"
    path.write_text(json.dumps([_coco_entry(0, _person(1), 0.5), {"image_id": 1, "keypoints": [1.0] * 50}]))
    with pytest.raises(BundleBodyError) as info:
        read_keypoints(path)
    message = str(info.value)
    assert "short_results.json" in message and "entry 1" in message and "50" in message


@pytest.mark.parametrize(
    "entry, pattern",
    [
        ({"keypoints": [0.0] * 51}, "entry 0 has no 'image_id'"),
        ({"image_id": -1, "keypoints": [0.0] * 51}, "entry 0: 'image_id'"),
        ({"image_id": 0, "category_id": 2, "keypoints": [0.0] * 51}, "category_id"),
        ({"image_id": 0, "keypoints": ["a"] * 51}, r"'keypoints'\[0\]"),
        ({"image_id": 0, "keypoints": [0.0] * 51, "score": "high"}, "'score'"),
    ],
)
def test_coco_bad_entries(tmp_path, entry, pattern):
    path = tmp_path / "r.json"
    path.write_text(json.dumps([entry]))
    with pytest.raises(BundleBodyError, match=pattern):
        read_coco_results(path)


def test_coco_empty_list_is_an_empty_sequence(tmp_path):
    path = tmp_path / "empty.json"
    path.write_text("[]")
    seq = read_keypoints(path)
    assert seq.num_frames == 0 and seq.keypoints.shape == (0, 0, 17, 3) and seq.best_person().shape == (0, 17, 3)
    seq = read_coco_results(path, frames=5)
    assert seq.num_frames == 5 and seq.people.tolist() == [0] * 5


# ------------------------------------------------------------------------------------------------
# OpenPose


def _openpose_person(layout: tuple[str, ...], seed: int) -> tuple[list[float], np.ndarray]:
    """A flat OpenPose person in ``layout`` and the (17, 3) COCO keypoints it should become."""
    rng = np.random.default_rng(seed)
    flat = np.concatenate([rng.uniform(0, 500, (len(layout), 2)), rng.uniform(0.1, 1, (len(layout), 1))], 1)
    expected = np.stack([flat[layout.index(_openpose_name(n))] for n in COCO17_NAMES])
    return flat.reshape(-1).tolist(), expected


def _write_openpose(folder: Path, frames: list[list[list[float]]], numbers=None) -> None:
    folder.mkdir()
    for i, people in enumerate(frames):
        n = i if numbers is None else numbers[i]
        doc = {"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": p} for p in people]}
        (folder / f"clip_{n:012d}_keypoints.json").write_text(json.dumps(doc))


def test_index_maps_match_openpose_names():
    assert [BODY25[i] for i in BODY25_TO_COCO17] == [_openpose_name(n) for n in COCO17_NAMES]
    assert [COCO18[i] for i in COCO18_TO_COCO17] == [_openpose_name(n) for n in COCO17_NAMES]


@pytest.mark.parametrize("layout", [BODY25, COCO18], ids=["BODY_25", "COCO-18"])
def test_openpose_folder(tmp_path, layout):
    a, exp_a = _openpose_person(layout, 1)
    b, exp_b = _openpose_person(layout, 2)
    c, exp_c = _openpose_person(layout, 3)
    folder = tmp_path / "openpose"
    # frame numbers 2, 10, 9 written out of order: sorted numerically (not by name length or write order)
    _write_openpose(folder, [[a, b], [], [c]], numbers=[2, 10, 9])
    (folder / "notes.txt").write_text("ignored")
    seq = read_keypoints(folder)
    assert seq.source == str(folder) and seq.people.tolist() == [2, 1, 0]
    np.testing.assert_allclose(seq.keypoints[0, 0], exp_a, rtol=1e-6)
    np.testing.assert_allclose(seq.keypoints[0, 1], exp_b, rtol=1e-6)
    np.testing.assert_allclose(seq.keypoints[1, 0], exp_c, rtol=1e-6)
    np.testing.assert_allclose(seq.scores[0], [exp_a[:, 2].mean(), exp_b[:, 2].mean()], rtol=1e-6)


def test_openpose_errors(tmp_path):
    a, _ = _openpose_person(BODY25, 1)
    folder = tmp_path / "bad"
    _write_openpose(folder, [[a], [a, a[:60]]])
    with pytest.raises(BundleBodyError) as info:
        read_openpose_folder(folder)
    message = str(info.value)
    assert "clip_000000000001_keypoints.json" in message and "person 1" in message and "60" in message

    dup = tmp_path / "dup"
    _write_openpose(dup, [[a]])
    (dup / "other_000000000000_keypoints.json").write_text(json.dumps({"people": []}))
    with pytest.raises(BundleBodyError, match="frame number 0 appears in two files"):
        read_openpose_folder(dup)

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BundleBodyError, match="no OpenPose"):
        read_keypoints(empty)


def test_openpose_zero_confidence_points_are_missing(tmp_path):
    a, _ = _openpose_person(COCO18, 1)
    a[0:3] = [123.0, 45.0, 0.0]  # OpenPose writes undetected parts as (x, y, 0) -- or (0, 0, 0)
    folder = tmp_path / "op"
    _write_openpose(folder, [[a]])
    seq = read_openpose_folder(folder)
    np.testing.assert_array_equal(seq.keypoints[0, 0, 0], [0, 0, 0])


# ------------------------------------------------------------------------------------------------
# Dispatch


def test_read_keypoints_unknown_inputs(tmp_path):
    other = tmp_path / "thing.json"
    other.write_text(json.dumps({"hello": 1}))
    with pytest.raises(BundleBodyError, match=r"thing\.json.*Supported keypoint inputs.*OpenPose.*COCO.*npz"):
        read_keypoints(other)
    single = tmp_path / "frame_000_keypoints.json"
    single.write_text(json.dumps({"people": []}))
    with pytest.raises(BundleBodyError, match="single OpenPose frame"):
        read_keypoints(single)
    csv = tmp_path / "kp.csv"
    csv.write_text("1,2,3")
    with pytest.raises(BundleBodyError, match=r"kp\.csv.*\.csv.*Supported"):
        read_keypoints(csv)
    broken = tmp_path / "broken.json"
    broken.write_text("[{")
    with pytest.raises(BundleBodyError, match=r"broken\.json.*not valid JSON.*line 1"):
        read_keypoints(broken)
    with pytest.raises(BundleBodyError, match="no such file"):
        read_keypoints(tmp_path / "missing.json")


# ------------------------------------------------------------------------------------------------
# Atomic writes


def test_atomic_writers_create_parents_and_exact_names(tmp_path):
    atomic_write_bytes(tmp_path / "a" / "b" / "x.bin", b"\x00\x01")
    assert (tmp_path / "a" / "b" / "x.bin").read_bytes() == b"\x00\x01"
    atomic_write_text(tmp_path / "t.txt", "héllo\r\n")
    assert (tmp_path / "t.txt").read_bytes() == "héllo\r\n".encode()
    atomic_write_json(tmp_path / "j.json", {"b": 1, "a": np.float32(0.5), "c": np.arange(2)})
    text = (tmp_path / "j.json").read_text()
    assert json.loads(text) == {"b": 1, "a": 0.5, "c": [0, 1]} and text.index('"b"') < text.index('"a"')
    assert '\n  "b": 1' in text  # indent 2
    atomic_save_npz(tmp_path / "arr.npz", x=np.arange(4))
    atomic_save_npz(tmp_path / "noext", x=np.arange(4))  # no ".npz" appended
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "arr.npz", "j.json", "noext", "t.txt"]
    with np.load(tmp_path / "noext") as z:
        assert z["x"].tolist() == [0, 1, 2, 3]


def test_atomic_file_permissions_follow_umask(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "p.txt", "x")
    finally:
        os.umask(old)
    assert (path.stat().st_mode & 0o777) == 0o644


@pytest.mark.parametrize(
    "write",
    [
        lambda p: atomic_write_json(p, {"ok": 1, "bad": object()}),  # fails before touching the disk
        lambda p: atomic_write_json(p, {"nan": math.nan}),  # strict JSON
        lambda p: atomic_write_bytes(p, "not bytes"),  # fails while writing the temp file
        lambda p: atomic_save_npz(p, a=np.arange(1000), b=np.array([object()], dtype=object)),  # mid-archive
    ],
    ids=["json-unserialisable", "json-nan", "bytes-type", "npz-object-array"],
)
def test_failed_atomic_write_keeps_old_file_and_leaves_no_temp(tmp_path, write):
    path = tmp_path / "out.npz"
    path.write_bytes(b"old contents")
    with pytest.raises((TypeError, ValueError)):
        write(path)
    assert path.read_bytes() == b"old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]


def test_failed_keypoint_write_keeps_old_file(tmp_path, monkeypatch):
    path = write_keypoints_npz(tmp_path / "kp.npz", _sequence())
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        write_keypoints_npz(path, _sequence(fps=30))
    assert path.read_bytes() == before and _no_temp_files(tmp_path)


def test_frame_size_is_the_files_or_the_extent_of_everyone():
    kp = np.zeros((2, 2, 17, 3))
    kp[0, 0, :, :2], kp[0, 0, :, 2] = 100.0, 0.9
    kp[1, 1, :, :2], kp[1, 1, :, 2] = (300.0, 200.0), 0.9  # a second person further out
    kp[1, 1, 3, :2] = (5000.0, 5000.0)  # a keypoint with confidence 0 does not count
    kp[1, 1, 3, 2] = 0.0
    seq = KeypointSequence(kp, np.full((2, 2), 0.9), np.array([1, 2]), source="k.json")
    assert seq.frame_size() == pytest.approx((300 * 1.05 + 1, 200 * 1.05 + 1))
    sized = KeypointSequence(kp, np.full((2, 2), 0.9), np.array([1, 2]), image_size=np.array([640, 480]))
    assert sized.frame_size() == (640.0, 480.0)
    empty = KeypointSequence(np.zeros((2, 1, 17, 3)), np.zeros((2, 1)), np.array([1, 1]), source="k.json")
    with pytest.raises(BundleBodyError, match="k.json.*non-zero confidence"):
        empty.frame_size()
