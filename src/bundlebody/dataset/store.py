"""The dataset on disk: committed clip results, and the compiled tables built from them.

Layout of ``DATASET/``::

    results/<video_id>__<settings hash>/   one committed clip (renamed into place whole, never partial)
        clips.parquet  frames.parquet  tracks/<id>/fits.npz + summary.json  [overlay.mp4]
    clips.parquet                          compiled: every clip row of this build's settings, with selection
    frames/part-NNNNN.parquet              compiled: the selected tracks' frames, SHARD_ROWS rows at most each
    dataset.json                           written last: schema version, settings, Table 3 counts

A result is committed by writing it into a hidden staging folder beside ``results/`` and renaming that
folder onto its final name, so a crash leaves either nothing (a ``.staging-*`` folder, removed at the next
start) or the whole result. The compiled files are rebuilt from the committed results by every run, into a
staging folder, then moved into place; ``dataset.json`` goes last and names the generation of the shards.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bundlebody.dataset.job import ClipResult
from bundlebody.dataset.schema import SCHEMA_VERSION, SHARD_ROWS, clips_table, empty_frames_table, frames_table
from bundlebody.dataset.selection import SelectionRule
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import atomic_write_json

DATASET_FILE = "dataset.json"
FORMAT = "bundlebody-dataset"


def results_dir(dataset: Path) -> Path:
    return Path(dataset) / "results"


def prepare(dataset: Path) -> None:
    """Create the dataset folder (or check an existing one is a dataset) and remove stale staging folders."""
    dataset = Path(dataset)
    if dataset.exists() and not dataset.is_dir():
        raise BundleBodyError("exists and is not a folder", where=f"--out {dataset}")
    if dataset.is_dir() and any(dataset.iterdir()) and not (results_dir(dataset).is_dir() or (dataset / DATASET_FILE).exists()):
        raise BundleBodyError("is a folder that is not a bundlebody dataset (refusing to write into it)", where=f"--out {dataset}")
    try:
        results_dir(dataset).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise BundleBodyError(f"cannot create the dataset folder: {error.strerror or error}", where=f"--out {dataset}") from None
    for stale in list(results_dir(dataset).glob(".staging-*")) + list(dataset.glob(".staging-*")) + list(dataset.glob(".old-*")):
        shutil.rmtree(stale, ignore_errors=True)


def committed_keys(dataset: Path) -> set[str]:
    """The names of every committed result."""
    folder = results_dir(dataset)
    return {p.name for p in folder.iterdir() if not p.name.startswith(".") and p.is_dir()} if folder.is_dir() else set()


def commit(dataset: Path, result: ClipResult) -> Path:
    """Write one clip's result into ``results/<key>`` all or nothing (a result already there is replaced whole)."""
    from bundlebody.io.fits import write_fit_files

    target = results_dir(dataset) / result.key
    staging = results_dir(dataset) / f".staging-{result.key}-{secrets.token_hex(4)}"
    staging.mkdir(parents=True)
    try:
        pq.write_table(clips_table(result.clip_rows), staging / "clips.parquet")
        frames = frames_table(result.frames, result.metadata) if result.frames is not None else empty_frames_table()
        pq.write_table(frames, staging / "frames.parquet")
        for track_id, arrays, text in result.fits:
            folder = staging / "tracks" / str(track_id)
            folder.mkdir(parents=True)
            write_fit_files(folder, arrays, text)
        if result.overlay is not None:
            (staging / "overlay.mp4").write_bytes(result.overlay)
        _fsync_tree(staging)
        if target.exists():  # a re-run result (e.g. --retry-failed): swap the old one out, then drop it
            old = results_dir(dataset) / f".staging-old-{result.key}-{secrets.token_hex(4)}"
            os.rename(target, old)
            os.rename(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return target


def _fsync_tree(folder: Path) -> None:
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            with open(path, "rb") as fh:
                os.fsync(fh.fileno())


def _read_committed(path: Path) -> pa.Table:
    """A committed result's table; a damaged file is a one-line error naming it."""
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as error:
        raise BundleBodyError(f"a committed result is damaged ({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}); "
                              "delete its result folder to fit that clip again", where=str(path)) from None  # fmt: skip


def read_clip_rows(dataset: Path, keys: list[str]) -> pa.Table:
    tables = [_read_committed(results_dir(dataset) / key / "clips.parquet") for key in keys]
    return pa.concat_tables(tables) if tables else clips_table([])


@dataclass(frozen=True)
class Compiled:
    """What :func:`compile_dataset` wrote: the ``dataset.json`` content, the clips table and the shard paths."""

    summary: dict
    clips: pa.Table
    shards: list[Path]


def compile_dataset(dataset: Path, keys: list[str], rule: SelectionRule, settings: dict, keep_rejected: bool = False,
                    shard_rows: int = SHARD_ROWS) -> Compiled:  # fmt: skip
    """Rebuild ``clips.parquet``, ``frames/`` and ``dataset.json`` from the committed results ``keys``
    (sorted: the same results always give the same files), applying ``rule``."""
    dataset = Path(dataset)
    keys = sorted(keys)
    rows = read_clip_rows(dataset, keys).to_pylist()
    for row in rows:
        if row["reason"] in ("failed", "no people", "crowded"):
            row["selected"] = False
            continue
        E = row["E_norm"]
        row["reason"] = rule.reason(row["max_people"], row["tracked_frames"], None if E is None or np.isnan(E) else E)
        row["selected"] = row["reason"] == "selected"
    chosen = {(r["video_id"], r["track_id"]) for r in rows if r["selected"]}
    keep = chosen | ({(r["video_id"], r["track_id"]) for r in rows if r["track_id"] >= 0} if keep_rejected else set())
    generation = secrets.token_hex(6)
    staging = dataset / f".staging-compile-{generation}"
    (staging / "frames").mkdir(parents=True)
    shards: list[Path] = []
    pending: list[pa.Table] = []
    pending_rows = 0
    frames_in_selected = inliers_in_selected = 0

    def flush() -> None:
        nonlocal pending, pending_rows
        if not pending:
            return
        table = pa.concat_tables(pending)
        meta = dict(table.schema.metadata or {})
        meta[b"bundlebody.generation"] = generation.encode()
        path = staging / "frames" / f"part-{len(shards):05d}.parquet"
        pq.write_table(table.replace_schema_metadata(meta), path)
        shards.append(path)
        pending, pending_rows = [], 0

    for key in keys:
        table = _read_committed(results_dir(dataset) / key / "frames.parquet")
        if table.num_rows == 0:
            continue
        video_id = table.column("video_id")[0].as_py()
        ids = np.asarray(table.column("track_id"))
        wanted = np.array([(video_id, int(t)) in keep for t in ids], dtype=bool)
        selected = np.array([(video_id, int(t)) in chosen for t in ids], dtype=bool)
        frames_in_selected += int(selected.sum())
        inliers_in_selected += int((np.asarray(table.column("inlier")) & selected).sum())
        table = table.filter(pa.array(wanted))
        while table.num_rows:
            room = shard_rows - pending_rows
            pending.append(table.slice(0, room))
            pending_rows += min(room, table.num_rows)
            table = table.slice(room)
            if pending_rows >= shard_rows:
                flush()
    flush()
    clips = clips_table(rows)
    pq.write_table(clips.replace_schema_metadata({**clips.schema.metadata, b"bundlebody.generation": generation.encode()}),
                   staging / "clips.parquet")  # fmt: skip
    summary = _summary(rows, rule, settings, generation, frames_in_selected, inliers_in_selected, len(shards), keep_rejected)
    _move_into_place(dataset, staging, summary)
    return Compiled(summary=summary, clips=clips, shards=[dataset / "frames" / p.name for p in shards])


def _summary(rows, rule, settings, generation, frames_in_selected, inliers, shard_count, keep_rejected) -> dict:
    videos = sorted({r["video_id"] for r in rows})
    failed = [r for r in rows if r["reason"] == "failed"]
    by_reason: dict[str, int] = {}
    for r in rows:
        by_reason[r["reason"]] = by_reason.get(r["reason"], 0) + 1
    failures: dict[str, int] = {}
    for r in failed:
        failures[r["message"]] = failures.get(r["message"], 0) + 1
    selected_videos = sorted({r["video_id"] for r in rows if r["selected"]})
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "generation": generation,
        "settings": settings,
        "selection": {"max_people": rule.max_people, "min_track_frames": rule.min_track_frames,
                      "enorm_threshold": rule.enorm_threshold, "keep_rejected": keep_rejected},  # fmt: skip
        "counts": {
            "videos": len(videos),
            "videos_failed": len({r["video_id"] for r in failed}),
            "tracks": sum(1 for r in rows if r["track_id"] >= 0),
            "selected_tracks": sum(1 for r in rows if r["selected"]),
            "selected_videos": len(selected_videos),
            "frames_in_selected_tracks": frames_in_selected,
            "inlier_frames": inliers,
        },
        "rows_by_reason": by_reason,
        "failures": failures,
        "frame_shards": shard_count,
    }


def _move_into_place(dataset: Path, staging: Path, summary: dict) -> None:
    """clips.parquet and frames/ from ``staging`` replace the old ones; dataset.json is written last."""
    old = dataset / f".old-{summary['generation']}"
    old.mkdir()
    (dataset / DATASET_FILE).unlink(missing_ok=True)  # readers see "not compiled" until the new one lands
    for name in ("frames", "clips.parquet"):
        if (dataset / name).exists():
            os.rename(dataset / name, old / name)
        os.rename(staging / name, dataset / name)
    atomic_write_json(dataset / DATASET_FILE, summary)
    shutil.rmtree(old, ignore_errors=True)
    shutil.rmtree(staging, ignore_errors=True)


def read_summary(dataset: Path) -> dict:
    """``dataset.json`` of a compiled dataset (``BundleBodyError`` naming the folder otherwise)."""
    path = Path(dataset) / DATASET_FILE
    if not path.is_file():
        raise BundleBodyError("not a compiled bundlebody dataset (no dataset.json; run 'bundlebody dataset build')", where=str(dataset))
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BundleBodyError(f"unreadable dataset.json: {error}", where=str(path)) from None
    if not isinstance(summary, dict) or summary.get("format") != FORMAT:
        raise BundleBodyError("not a bundlebody dataset.json", where=str(path))
    if summary.get("schema_version") != SCHEMA_VERSION:
        raise BundleBodyError(f"schema version {summary.get('schema_version')!r}, this bundlebody reads {SCHEMA_VERSION}", where=str(path))
    return summary


__all__ = ["Compiled", "commit", "committed_keys", "compile_dataset", "prepare", "read_summary", "results_dir"]
