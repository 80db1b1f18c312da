"""``bundlebody.dataset.schema``: the clips and frames Parquet tables -- the columns and types the module
documents, round trips through a Parquet file (nulls, NaN, fixed-size lists of the documented widths, the
metadata as JSON), the schema version, the empty frames table, and refusal of list columns of the wrong width.

``tests/dataset/test_engine.py`` checks the tables a real dataset build writes.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bundlebody.dataset import schema
from bundlebody.dataset.schema import (
    CLIP_COLUMNS,
    ENERGY_TERMS,
    SCHEMA_VERSION,
    SHARD_ROWS,
    TIMING_COLUMNS,
    clips_schema,
    clips_table,
    empty_frames_table,
    frames_schema,
    frames_table,
)

TYPES = {"string": pa.string(), "int32": pa.int32(), "float64": pa.float64(), "bool": pa.bool_()}


def _documented_clip_columns() -> list[tuple[str, pa.DataType]]:
    """The clips table of the module docstring (the first ``====`` table), as (name, type) pairs."""
    lines = schema.__doc__.splitlines()
    rules = [i for i, line in enumerate(lines) if line.startswith("=" * 19)]
    columns = []
    for line in lines[rules[1] + 1 : rules[2]]:  # rule, header, rule, *body*, rule
        match = re.match(r"^([a-zA-Z_0-9]+(?:, [a-zA-Z_0-9]+)*)\s+(string|int32|float64|bool)(\s|$)", line)
        assert match, line
        columns += [(name, TYPES[match.group(2)]) for name in match.group(1).split(", ")]
    return columns


def _documented_frame_columns(bones: int, shape_dim: int) -> list[tuple[str, pa.DataType]]:
    """The frames table of the module docstring (the second ``====`` table), as (name, type) pairs."""
    lines = schema.__doc__.splitlines()
    rules = [i for i, line in enumerate(lines) if line.startswith("=" * 19)]
    first, second = (m.span() for m in list(re.finditer("=+", lines[rules[3]]))[:2])
    variable = {"pose": 3 * bones, "shape": shape_dim}
    columns = []
    for line in lines[rules[3] + 1 : rules[4]]:  # no header row: rule, *body*, rule
        names, kinds = line[: first[1]].strip(), line[second[0] : second[1]].strip()
        if not names:  # a continued description
            continue
        names = list(ENERGY_TERMS) if names == "E_R ... E_Tcam" else names.split(", ")
        kinds = kinds.split(", ") if "," in kinds else [kinds] * len(names)
        for name, kind in zip(names, kinds, strict=True):
            if kind.startswith("list<float32>"):
                width = kind[len("list<float32>") :].strip("[]")
                columns.append((name, pa.list_(pa.float32(), int(width) if width else variable[name])))
            else:
                columns.append((name, {**TYPES, "float32": pa.float32()}[kind]))
    return columns


def _frames_columns(N: int, bones: int = 2, shape_dim: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    columns = {
        "video_id": np.array([f"clip-{i % 2}" for i in range(N)]),
        "track_id": np.arange(N) % 3,
        "frame": np.arange(N) + 10,
        "time_s": (np.arange(N) + 10) / 25.0,
        "observed": np.arange(N) % 2 == 0,
        "inlier": np.arange(N) % 3 == 0,
        "keypoints_2d": rng.normal(size=(N, 51)),
        "fitted_2d": rng.normal(size=(N, 34)),
        "keypoints_3d": rng.normal(size=(N, 51)),
        "pose": rng.normal(size=(N, 3 * bones)),
        "shape": rng.normal(size=(N, shape_dim)),
        "camera": rng.normal(size=(N, 3)),
        "focal_px": np.full(N, np.nan),
    }
    columns.update({term: rng.uniform(size=N) for term in ENERGY_TERMS})
    return columns


def _clip_row(**changes) -> dict:
    row = {name: None for name, _ in CLIP_COLUMNS}
    row.update(video_id="walk-0123456789ab", source="walk.mp4", kind="video", clip_index=0, clip_start=0,
               clip_stop=120, track_id=2, first_frame=5, last_frame=99, E_norm=0.25, selected=True,
               reason="selected", message="", fps=29.97, image_width=1280.0, image_height=720.0)  # fmt: skip
    row.update(changes)
    return row


# ------------------------------------------------------------------------------------------------ clips


def test_clip_columns_are_the_documented_ones_in_order():
    assert [name for name, _ in CLIP_COLUMNS] == [name for name, _ in _documented_clip_columns()]
    for (name, kind), (_, documented) in zip(CLIP_COLUMNS, _documented_clip_columns()):
        assert kind == documented, name
    assert clips_schema().names == [name for name, _ in CLIP_COLUMNS]


def test_timing_columns_are_float_clip_columns():
    kinds = dict(CLIP_COLUMNS)
    assert set(TIMING_COLUMNS) <= set(kinds)
    assert all(kinds[name] == pa.float64() for name in TIMING_COLUMNS)
    assert "worker_peak_rss_mb" in TIMING_COLUMNS and "E_norm" not in TIMING_COLUMNS


def test_clips_table_round_trips_through_parquet_with_nulls_and_nan(tmp_path):
    rows = [
        _clip_row(),
        _clip_row(track_id=-1, reason="failed", message="decode error", selected=False, E_norm=float("nan"),
                  fps=None, first_frame=None),  # fmt: skip
    ]
    pq.write_table(clips_table(rows), tmp_path / "clips.parquet")
    back = pq.read_table(tmp_path / "clips.parquet")
    assert back.schema.equals(clips_schema(), check_metadata=False)
    got = back.to_pylist()
    assert got[0] == _clip_row()
    assert got[1]["fps"] is None and got[1]["first_frame"] is None and got[1]["source"] == "walk.mp4"
    assert np.isnan(got[1]["E_norm"]) and got[1]["track_id"] == -1 and got[1]["message"] == "decode error"


def test_missing_clip_fields_become_null():
    got = clips_table([{"video_id": "v"}]).to_pylist()[0]
    assert got["video_id"] == "v"
    assert all(got[name] is None for name, _ in CLIP_COLUMNS if name != "video_id")


def test_a_clip_value_of_the_wrong_type_is_refused():
    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError, TypeError)):
        clips_table([_clip_row(track_id="two")])


def test_both_tables_carry_the_schema_version():
    assert SCHEMA_VERSION == 1 and SHARD_ROWS == 100_000
    for sch in (clips_schema(), frames_schema(2, 3, {}), empty_frames_table().schema):
        assert sch.metadata[b"bundlebody.schema_version"] == str(SCHEMA_VERSION).encode()


# ----------------------------------------------------------------------------------------------- frames


def test_frame_columns_are_the_documented_ones_in_order():
    documented = _documented_frame_columns(16, 11)
    sch = frames_schema(16, 11, {})
    assert sch.names == [name for name, _ in documented]
    for name, kind in documented:
        assert sch.field(name).type == kind, name


def test_frames_schema_list_widths_follow_the_bones_and_shape():
    sch = frames_schema(16, 11, {})
    widths = {f.name: f.type.list_size for f in sch if pa.types.is_fixed_size_list(f.type)}
    assert widths == {"keypoints_2d": 51, "fitted_2d": 34, "keypoints_3d": 51, "pose": 48, "shape": 11, "camera": 3}
    assert all(sch.field(n).type.value_type == pa.float32() for n in widths)
    assert sch.names[-len(ENERGY_TERMS) :] == list(ENERGY_TERMS)
    assert all(sch.field(term).type == pa.float32() for term in ENERGY_TERMS)
    assert sch.field("track_id").type == pa.int32() and sch.field("frame").type == pa.int32()


def test_frames_table_round_trips_through_parquet(tmp_path):
    columns = _frames_columns(7)
    meta = {"bone_names": ["root", "spine"], "shape_names": ["a", "b", "c", "d"], "body_model": "anny",
            "energy_terms": list(ENERGY_TERMS)}  # fmt: skip
    pq.write_table(frames_table(columns, meta), tmp_path / "part-00000.parquet")
    back = pq.read_table(tmp_path / "part-00000.parquet")
    assert back.num_rows == 7 and back.schema.equals(frames_schema(2, 4, meta), check_metadata=False)
    for name, value in columns.items():
        got = back.column(name).to_numpy(zero_copy_only=False)
        if value.ndim == 2:
            got = np.stack(got)
            np.testing.assert_array_equal(got, value.astype(np.float32), err_msg=name)
        elif value.dtype.kind == "f" and back.schema.field(name).type == pa.float32():
            np.testing.assert_array_equal(got, value.astype(np.float32), err_msg=name)
        else:
            np.testing.assert_array_equal(got, value, err_msg=name)
    metadata = back.schema.metadata
    assert json.loads(metadata[b"bone_names"]) == ["root", "spine"]
    assert json.loads(metadata[b"body_model"]) == "anny"
    assert json.loads(metadata[b"energy_terms"]) == list(ENERGY_TERMS)


def test_frames_table_reads_back_with_pandas(tmp_path):
    pd = pytest.importorskip("pandas")
    pq.write_table(frames_table(_frames_columns(4, bones=1, shape_dim=2), {}), tmp_path / "f.parquet")
    frame = pd.read_parquet(tmp_path / "f.parquet")
    assert list(frame["frame"]) == [10, 11, 12, 13]
    assert [len(v) for v in frame["pose"]] == [3] * 4 and [len(v) for v in frame["shape"]] == [2] * 4


def test_frames_list_column_of_the_wrong_width_is_refused():
    columns = _frames_columns(5)
    columns["keypoints_2d"] = columns["keypoints_2d"][:, :50]  # 250 values: not whole rows of 51
    with pytest.raises(pa.ArrowInvalid):
        frames_table(columns, {})
    columns = _frames_columns(4)
    columns["fitted_2d"] = np.zeros((4, 17))  # 68 values: whole rows of 34, but 2 of them for 4 frames
    with pytest.raises(pa.ArrowInvalid, match="length"):
        frames_table(columns, {})


def test_empty_frames_table_has_every_column_and_no_rows(tmp_path):
    empty = empty_frames_table()
    assert empty.num_rows == 0
    assert empty.schema.names == frames_schema(16, 11, {}).names
    pq.write_table(empty, tmp_path / "empty.parquet")
    assert pq.read_table(tmp_path / "empty.parquet").num_rows == 0
