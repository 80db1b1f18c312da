"""The dataset's Parquet tables: columns, types, units and the schema version (readable by pandas, DuckDB,
Ray Data, any Arrow reader).

``DATASET/clips.parquet``: one row per (clip, track) -- and one row with ``track_id = -1`` for a clip that
failed, was crowded or had nobody in it:

=================== ======== =========================================================================
column              type     meaning
=================== ======== =========================================================================
video_id            string   the clip's id (``<stem>-<12 hex of fingerprint>[-cNNNN]``)
source              string   the input's path as given
fingerprint         string   BLAKE2b-128 of the input's bytes (hex)
kind                string   ``video`` or ``keypoints``
clip_index          int32    the clip's number within its input (``--clip-seconds``), 0 otherwise
clip_start, clip_stop int32  the clip's frames of the input, ``clip_start <= i < clip_stop``
track_id            int32    the track number within the clip, -1 for a clip-level row
first_frame, last_frame int32 the track's first and last detected frame (input frame index)
tracked_frames      int32    frames with a detection of the track
inlier_frames       int32    frames passing the paper's inlier test
E_norm              float64  eq. 9 (energy per metre of 3D keypoint motion; every term >= 0); NaN if none
selected            bool     the track is in the dataset's frames
reason              string   ``selected``, ``crowded``, ``short``, ``E_norm``, ``failed``, ``no people``
message             string   the failure's one-line reason ('' otherwise)
max_people          int32    the most detections in any frame of the clip
fps                 float64  frames per second (NaN when unknown)
image_width, image_height float64 px
settings_hash       string   what the fit depended on (see ``engine.BuildSettings``)
bundlebody_version  string
decode_detect_s, track_s, fit_s, total_s float64 seconds per stage (the clip's, on its worker)
worker_peak_rss_mb  float64  the worker process's peak resident memory after the clip, MB
=================== ======== =========================================================================

``DATASET/frames/part-NNNNN.parquet`` (at most ``SHARD_ROWS`` rows each): one row per (clip, track, frame) of
the selected tracks (all tracks with ``--keep-rejected``), every frame of the track's fitted span:

=================== ================= ============================================================
video_id, track_id  string, int32     as in clips.parquet
frame               int32             the input's frame index
time_s              float64           ``frame / fps`` (NaN when the rate is unknown)
observed            bool              the track has a detection in this frame
inlier              bool              the paper's inlier test on the fit (only observed frames pass)
keypoints_2d        list<float32>[51] the detection fitted, COCO-17 ``[x, y, conf]`` px (zeros if unobserved)
fitted_2d           list<float32>[34] the fit's COCO-17 projections ``[x, y]`` px
keypoints_3d        list<float32>[51] the fit's COCO-17 3D keypoints, camera axes (x right, y down, z away),
                                      root-centred, m
pose                list<float32>     ``B x 3`` axis-angle rad of the optimised bones (``bone_names`` in the
                                      schema metadata; root = global rotation in camera axes)
shape               list<float32>     the clip's unconstrained shape (``shape_names`` in the metadata)
camera              list<float32>[3]  ``[s px/m, tx px, ty px]``
focal_px            float32           the perspective camera's focal length px (NaN: weak perspective)
E_R ... E_Tcam      float32           this frame's energy terms (``energy_terms`` in the metadata)
=================== ================= ============================================================

Both files carry ``bundlebody.schema_version`` in their Arrow metadata; the frames' metadata also has
``bone_names``, ``shape_names``, ``keypoint_names``, ``energy_terms`` (JSON lists) and ``body_model``.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

SCHEMA_VERSION = 1
SHARD_ROWS = 100_000
"""Most rows per frames shard (about 60 MB with Anny's 16 bones)."""
ENERGY_TERMS = ("E_R", "E_I", "E_J", "E_T3d", "E_T2d", "E_Tcam")

CLIP_COLUMNS: tuple[tuple[str, pa.DataType], ...] = (
    ("video_id", pa.string()), ("source", pa.string()), ("fingerprint", pa.string()), ("kind", pa.string()),
    ("clip_index", pa.int32()), ("clip_start", pa.int32()), ("clip_stop", pa.int32()), ("track_id", pa.int32()),
    ("first_frame", pa.int32()), ("last_frame", pa.int32()), ("tracked_frames", pa.int32()), ("inlier_frames", pa.int32()),
    ("E_norm", pa.float64()), ("selected", pa.bool_()), ("reason", pa.string()), ("message", pa.string()),
    ("max_people", pa.int32()), ("fps", pa.float64()), ("image_width", pa.float64()), ("image_height", pa.float64()),
    ("settings_hash", pa.string()), ("bundlebody_version", pa.string()),
    ("decode_detect_s", pa.float64()), ("track_s", pa.float64()), ("fit_s", pa.float64()), ("total_s", pa.float64()),
    ("worker_peak_rss_mb", pa.float64()),
)  # fmt: skip
TIMING_COLUMNS = ("decode_detect_s", "track_s", "fit_s", "total_s", "worker_peak_rss_mb")
"""Columns that differ between two runs of the same build (everything else is reproducible)."""


def _metadata(extra: dict | None = None) -> dict[bytes, bytes]:
    meta = {"bundlebody.schema_version": str(SCHEMA_VERSION)}
    meta.update({k: json.dumps(v) for k, v in (extra or {}).items()})
    return {k.encode(): v.encode() for k, v in meta.items()}


def clips_schema() -> pa.Schema:
    return pa.schema([pa.field(name, kind) for name, kind in CLIP_COLUMNS], metadata=_metadata())


def clips_table(rows: list[dict]) -> pa.Table:
    """``rows``: dicts with every column of :data:`CLIP_COLUMNS` (None -> null)."""
    return pa.Table.from_pylist(rows, schema=clips_schema())


def frames_schema(bones: int, shape_dim: int, metadata: dict) -> pa.Schema:
    fixed = lambda n: pa.list_(pa.float32(), n)  # noqa: E731
    fields = [
        ("video_id", pa.string()), ("track_id", pa.int32()), ("frame", pa.int32()), ("time_s", pa.float64()),
        ("observed", pa.bool_()), ("inlier", pa.bool_()), ("keypoints_2d", fixed(51)), ("fitted_2d", fixed(34)),
        ("keypoints_3d", fixed(51)), ("pose", fixed(3 * bones)), ("shape", fixed(shape_dim)), ("camera", fixed(3)),
        ("focal_px", pa.float32()),
    ] + [(name, pa.float32()) for name in ENERGY_TERMS]  # fmt: skip
    return pa.schema([pa.field(n, t) for n, t in fields], metadata=_metadata(metadata))


def _fixed_list(values: np.ndarray, width: int) -> pa.FixedSizeListArray:
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=pa.float32()), width)


def frames_table(columns: dict[str, np.ndarray], metadata: dict) -> pa.Table:
    """``columns``: per-row numpy arrays (N rows); the list columns as ``(N, width)`` arrays."""
    bones = columns["pose"].shape[1] // 3
    schema = frames_schema(bones, columns["shape"].shape[1], metadata)
    arrays = []
    for field in schema:
        value = columns[field.name]
        if pa.types.is_fixed_size_list(field.type):
            arrays.append(_fixed_list(value, field.type.list_size))
        else:
            arrays.append(pa.array(value, type=field.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def empty_frames_table() -> pa.Table:
    """A frames table with no rows (a clip without fitted tracks); its list widths are 0."""
    return frames_schema(0, 0, {}).empty_table()


__all__ = ["CLIP_COLUMNS", "ENERGY_TERMS", "SCHEMA_VERSION", "SHARD_ROWS", "TIMING_COLUMNS", "clips_schema", "clips_table",
           "empty_frames_table", "frames_schema", "frames_table"]  # fmt: skip
