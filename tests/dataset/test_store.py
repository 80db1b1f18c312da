"""``dataset.store``: the dataset folder, committed clip results and the compiled tables, on real Parquet files.

``tests/dataset/test_selection.py`` checks the selection reasons, the shard sizes and the Table 3 counts of one
compile. Here: ``prepare`` refusing what is not a dataset and clearing a crash's leftovers; ``committed_keys``;
``commit`` round trips (rows, frames, fits files, overlay), replacing a result whole, and leaving nothing
behind when it fails part-way (an older result of the same key intact); ``compile_dataset`` determinism,
one generation across every file, an empty build, and a failed compile leaving the previous build readable;
``read_summary`` refusing what is not a compiled dataset with a message naming the file.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bundlebody.dataset import store
from bundlebody.dataset.inputs import Clip, Input
from bundlebody.dataset.job import BuildSettings, ClipResult, _base_row, failure, result_key
from bundlebody.dataset.schema import SCHEMA_VERSION, clips_table, frames_table
from bundlebody.dataset.selection import SelectionRule
from bundlebody.errors import BundleBodyError


@pytest.fixture(scope="module")
def settings() -> BuildSettings:
    return BuildSettings()


def _clip(name: str) -> Clip:
    return Clip(Input(Path(f"/videos/{name}.mp4"), "video", name.encode().hex().ljust(32, "0")[:32]))


def _result(settings, name: str, tracks: list[tuple[int, float]], overlay: bytes | None = None, fits: bool = True) -> ClipResult:
    """A result as a worker returns it: ``tracks`` = (frames, E_norm) per track, each with a small fits file."""
    clip = _clip(name)
    rows, cols, fit_files = [], [], []
    for track_id, (T, enorm) in enumerate(tracks):
        row = _base_row(clip, settings)
        row.update(track_id=track_id, first_frame=0, last_frame=T - 1, tracked_frames=T, inlier_frames=T // 2, E_norm=enorm,
                   max_people=len(tracks), clip_stop=T, reason="", message="")  # fmt: skip
        rows.append(row)
        cols.append({
            "video_id": np.array([clip.video_id] * T, object), "track_id": np.full(T, track_id, np.int32),
            "frame": np.arange(T, dtype=np.int32), "time_s": np.arange(T) / 25.0, "observed": np.ones(T, bool),
            "inlier": np.arange(T) % 2 == 0, "keypoints_2d": np.full((T, 51), float(track_id)), "fitted_2d": np.zeros((T, 34)),
            "keypoints_3d": np.arange(T * 51, dtype=float).reshape(T, 51), "pose": np.zeros((T, 6)), "shape": np.zeros((T, 6)),
            "camera": np.ones((T, 3)), "focal_px": np.full(T, np.nan), **{k: np.zeros(T) for k in ("E_R", "E_I", "E_J", "E_T3d", "E_T2d", "E_Tcam")},
        })  # fmt: skip
        if fits:
            fit_files.append((track_id, {"pose": np.full((T, 2, 3), 0.1 * track_id), "frames": np.array(T)}, f'{{"track": {track_id}}}\n'))
    frames = {k: np.concatenate([c[k] for c in cols]) for k in cols[0]}
    return ClipResult(key=result_key(clip, settings), clip_rows=rows, frames=frames, fits=fit_files, overlay=overlay,
                      metadata={"bone_names": ["a", "b"]})  # fmt: skip


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _rows(table) -> list[dict]:
    """The table's rows without their NaN cells (NaN != NaN)."""
    return [{k: v for k, v in r.items() if not (isinstance(v, float) and np.isnan(v))} for r in table.to_pylist()]


# ---------------------------------------------------------------------------------------------- prepare


def test_prepare_creates_a_dataset_and_refuses_what_is_not_one(tmp_path):
    fresh = tmp_path / "new" / "D"
    store.prepare(fresh)
    assert store.results_dir(fresh) == fresh / "results" and (fresh / "results").is_dir()
    store.prepare(fresh)  # again: it is a dataset now
    empty = tmp_path / "empty"
    empty.mkdir()
    store.prepare(empty)  # an empty folder may become one
    assert (empty / "results").is_dir()
    file = tmp_path / "file"
    file.write_text("x")
    with pytest.raises(BundleBodyError, match=rf"--out {file}.*exists and is not a folder"):
        store.prepare(file)
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(BundleBodyError, match=rf"--out {foreign}.*not a bundlebody dataset \(refusing to write into it\)"):
        store.prepare(foreign)
    assert sorted(p.name for p in foreign.iterdir()) == ["holiday.jpg"]  # nothing written into it
    compiled_only = tmp_path / "compiled"
    compiled_only.mkdir()
    (compiled_only / "dataset.json").write_text("{}")
    store.prepare(compiled_only)  # a dataset.json marks a dataset too
    assert (compiled_only / "results").is_dir()


def test_prepare_removes_a_crashs_leftovers_and_keeps_committed_results(tmp_path, settings):
    out = tmp_path / "D"
    store.prepare(out)
    kept = store.commit(out, _result(settings, "kept", [(5, 1.0)]))
    before = _tree(kept)
    leftovers = [store.results_dir(out) / ".staging-x-1234", store.results_dir(out) / ".staging-old-y-5678",
                 out / ".staging-compile-abc", out / ".old-def"]  # fmt: skip
    for folder in leftovers:
        (folder / "sub").mkdir(parents=True)
        (folder / "sub" / "half.parquet").write_bytes(b"PAR1")
    store.prepare(out)
    assert not any(folder.exists() for folder in leftovers)
    assert _tree(kept) == before and store.committed_keys(out) == {kept.name}


def test_committed_keys_are_the_visible_result_folders(tmp_path, settings):
    out = tmp_path / "D"
    assert store.committed_keys(out) == set()  # not even a results folder yet
    store.prepare(out)
    assert store.committed_keys(out) == set()
    a = store.commit(out, _result(settings, "a", [(3, 1.0)]))
    b = store.commit(out, failure(_clip("b"), settings, "b.mp4: not a readable video"))
    (store.results_dir(out) / ".staging-z-0000").mkdir()
    (store.results_dir(out) / "notes.txt").write_text("a stray file")
    assert store.committed_keys(out) == {a.name, b.name}
    assert a.name == result_key(_clip("a"), settings) and a.name.endswith("__" + settings.hash)


# ----------------------------------------------------------------------------------------------- commit


def test_commit_round_trips_rows_frames_fits_and_overlay(tmp_path, settings):
    out = tmp_path / "D"
    store.prepare(out)
    result = _result(settings, "walk", [(6, 1.0), (4, 3.0)], overlay=b"\x00\x00\x00\x18ftypmp42 an overlay")
    target = store.commit(out, result)
    assert target == store.results_dir(out) / result.key and _hidden(store.results_dir(out)) == []
    assert _rows(pq.read_table(target / "clips.parquet")) == _rows(clips_table(result.clip_rows))
    frames = pq.read_table(target / "frames.parquet")
    assert frames.num_rows == 10 and _rows(frames) == _rows(frames_table(result.frames, result.metadata))
    assert frames.schema.metadata == frames_table(result.frames, result.metadata).schema.metadata
    for track_id, arrays, text in result.fits:
        folder = target / "tracks" / str(track_id)
        assert sorted(p.name for p in folder.iterdir()) == ["fits.npz", "summary.json"]
        with np.load(folder / "fits.npz") as z:
            assert set(z.files) == set(arrays) and all(np.array_equal(z[k], arrays[k]) for k in arrays)
        assert (folder / "summary.json").read_text() == text
    assert (target / "overlay.mp4").read_bytes() == result.overlay
    no_frames = store.commit(out, failure(_clip("bad"), settings, "bad.mp4: truncated"))
    assert pq.read_table(no_frames / "frames.parquet").num_rows == 0  # an empty table, not a missing file
    assert sorted(p.name for p in no_frames.iterdir()) == ["clips.parquet", "frames.parquet"]


def test_commit_replaces_an_earlier_result_whole(tmp_path, settings):
    out = tmp_path / "D"
    store.prepare(out)
    first = store.commit(out, _result(settings, "walk", [(6, 1.0), (4, 3.0)], overlay=b"old overlay"))
    assert (first / "tracks" / "1").is_dir()
    again = _result(settings, "walk", [(5, 0.5)])  # a re-run (--retry-failed): one track, no overlay
    second = store.commit(out, again)
    assert second == first
    assert sorted(p.name for p in second.iterdir()) == ["clips.parquet", "frames.parquet", "tracks"]
    assert sorted(p.name for p in (second / "tracks").iterdir()) == ["0"]
    assert [r["E_norm"] for r in pq.read_table(second / "clips.parquet").to_pylist()] == [0.5]
    assert _hidden(store.results_dir(out)) == [] and store.committed_keys(out) == {first.name}


def test_a_commit_that_fails_part_way_leaves_nothing_and_keeps_the_earlier_result(tmp_path, settings):
    out = tmp_path / "D"
    store.prepare(out)
    good = _result(settings, "walk", [(6, 1.0)])
    committed = store.commit(out, good)
    before = _tree(committed)
    # two fits for track 0: the second folder cannot be made, after the tables and the first fits were written
    broken = replace(_result(settings, "walk", [(6, 2.0), (3, 2.0)]), fits=good.fits + good.fits)
    with pytest.raises(FileExistsError):
        store.commit(out, broken)
    assert _tree(committed) == before and _hidden(store.results_dir(out)) == []
    # a new clip whose frames cannot be tabled: no result folder appears at all
    missing_column = replace(_result(settings, "other", [(4, 1.0)]), frames={k: v for k, v in good.frames.items() if k != "camera"})
    with pytest.raises(KeyError):
        store.commit(out, missing_column)
    assert store.committed_keys(out) == {committed.name} and _hidden(store.results_dir(out)) == []


# ---------------------------------------------------------------------------------------------- compile


def _build(tmp_path, settings) -> tuple[Path, list[str]]:
    out = tmp_path / "D"
    store.prepare(out)
    for r in (_result(settings, "good", [(40, 1.0), (30, 0.5)]), _result(settings, "bad", [(40, 50.0)]),
              _result(settings, "short", [(8, 0.1)]), failure(_clip("x"), settings, "x.mp4: not a readable video")):  # fmt: skip
        store.commit(out, r)
    return out, sorted(store.committed_keys(out))


def _shard_rows(paths: list[Path]) -> list[dict]:
    return [row for p in paths for row in _rows(pq.read_table(p))]


def test_compile_is_deterministic_and_stamps_one_generation_everywhere(tmp_path, settings):
    out, keys = _build(tmp_path, settings)
    rule = SelectionRule(min_track_frames=25, enorm_threshold=2.0)
    first = store.compile_dataset(out, keys, rule, {"preset": "h36m"}, shard_rows=25)
    rows, clips = _shard_rows(first.shards), _rows(first.clips)
    second = store.compile_dataset(out, list(reversed(keys)), rule, {"preset": "h36m"}, shard_rows=25)
    assert second.summary["generation"] != first.summary["generation"]
    assert _shard_rows(second.shards) == rows and _rows(second.clips) == clips  # whatever the order of the keys
    assert [pq.read_metadata(p).num_rows for p in second.shards] == [25, 25, 20]  # the two good tracks' 70 frames
    assert {(r["video_id"].split("-")[0], r["track_id"]) for r in rows} == {("good", 0), ("good", 1)}
    generation = second.summary["generation"].encode()
    for path in [*second.shards, out / "clips.parquet"]:
        assert pq.read_schema(path).metadata[b"bundlebody.generation"] == generation
    assert sorted(p.name for p in (out / "frames").iterdir()) == [p.name for p in second.shards]
    on_disk = store.read_summary(out)
    assert on_disk == second.summary and on_disk["settings"] == {"preset": "h36m"} and on_disk["frame_shards"] == 3
    assert on_disk["counts"]["frames_in_selected_tracks"] == 70 and on_disk["counts"]["inlier_frames"] == 35
    assert on_disk["selection"] == {"max_people": 6, "min_track_frames": 25, "enorm_threshold": 2.0, "keep_rejected": False}
    assert on_disk["rows_by_reason"] == {"selected": 2, "E_norm": 1, "short": 1, "failed": 1}
    assert _hidden(out) == []  # no staging or old generation left


def test_keep_rejected_keeps_the_rejected_tracks_frames_but_counts_only_the_selected(tmp_path, settings):
    out, keys = _build(tmp_path, settings)
    kept = store.compile_dataset(out, keys, SelectionRule(min_track_frames=25, enorm_threshold=2.0), {}, keep_rejected=True)
    rows = _shard_rows(kept.shards)
    assert len(rows) == 40 + 30 + 40 + 8
    assert {(r["video_id"].split("-")[0], r["track_id"]) for r in rows} == {("good", 0), ("good", 1), ("bad", 0), ("short", 0)}
    assert kept.summary["counts"]["selected_tracks"] == 2 and kept.summary["counts"]["frames_in_selected_tracks"] == 70
    assert kept.summary["selection"]["keep_rejected"] is True


def test_compiling_nothing_gives_an_empty_readable_dataset(tmp_path):
    out = tmp_path / "D"
    store.prepare(out)
    compiled = store.compile_dataset(out, [], SelectionRule(), {})
    assert compiled.shards == [] and compiled.clips.num_rows == 0 and list((out / "frames").iterdir()) == []
    assert pq.read_table(out / "clips.parquet").num_rows == 0
    assert set(store.read_summary(out)["counts"].values()) == {0} and store.read_summary(out)["frame_shards"] == 0


def test_a_failed_compile_leaves_the_previous_build_in_place(tmp_path, settings):
    out, keys = _build(tmp_path, settings)
    rule = SelectionRule(min_track_frames=25, enorm_threshold=2.0)
    previous = store.compile_dataset(out, keys, rule, {}, shard_rows=25)
    files = {p.name: p.read_bytes() for p in previous.shards}
    bad = next(k for k in keys if k.startswith("short"))
    (store.results_dir(out) / bad / "frames.parquet").write_bytes(b"PAR1 but not really")  # damaged after its commit
    with pytest.raises(BundleBodyError, match=rf"{bad}/frames\.parquet: a committed result is damaged .*delete its result folder"):
        store.compile_dataset(out, keys, rule, {}, shard_rows=1000)
    assert [n.split("-")[1] for n in _hidden(out)] == ["compile"]  # only its own staging folder is left
    assert store.read_summary(out)["generation"] == previous.summary["generation"]
    assert {p.name: p.read_bytes() for p in (out / "frames").iterdir()} == files
    store.prepare(out)  # the next start clears the failed compile's staging folder
    assert _hidden(out) == []


# ------------------------------------------------------------------------------------------ read_summary


def test_read_summary_refuses_what_is_not_a_compiled_dataset(tmp_path, settings):
    out = tmp_path / "D"
    store.prepare(out)
    with pytest.raises(BundleBodyError, match=r"not a compiled bundlebody dataset \(no dataset.json; run 'bundlebody dataset build'\)") as info:
        store.read_summary(out)
    assert str(out) in str(info.value)
    path = out / store.DATASET_FILE
    cases = [(b"{not json", "unreadable dataset.json"), (b"\xff\xfe{}", "unreadable dataset.json"), (b"[1, 2]", "not a bundlebody dataset.json"),
             (json.dumps({"format": "something-else", "schema_version": SCHEMA_VERSION}).encode(), "not a bundlebody dataset.json"),
             (json.dumps({"format": store.FORMAT, "schema_version": 99}).encode(),
              f"schema version 99, this bundlebody reads {SCHEMA_VERSION}")]  # fmt: skip
    for content, message in cases:
        path.write_bytes(content)
        with pytest.raises(BundleBodyError, match=message) as info:
            store.read_summary(out)
        assert str(path) in str(info.value), content
    path.unlink()
    os.mkdir(path)  # a folder of that name is no dataset.json either
    with pytest.raises(BundleBodyError, match="no dataset.json"):
        store.read_summary(out)
