"""The selection rule (crowded, short, E_norm) and the compiled tables, without Ray."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bundlebody.dataset import store
from bundlebody.dataset.inputs import Clip, Input
from bundlebody.dataset.job import BuildSettings, ClipResult, _base_row, failure
from bundlebody.dataset.selection import SelectionRule


def test_rule_order_and_bad_settings():
    rule = SelectionRule(max_people=6, min_track_frames=25, enorm_threshold=2.0)
    assert rule.reason(7, 100, 0.1) == "crowded"
    assert rule.reason(6, 24, 0.1) == "short"
    assert rule.reason(1, 25, 2.0) == "selected"
    assert rule.reason(1, 25, 2.01) == "E_norm"
    assert rule.reason(1, 25, None) == "E_norm" and rule.reason(1, 25, math.inf) == "E_norm"
    assert SelectionRule(enorm_threshold=None).reason(1, 30, 1e9) == "selected"
    for bad in (dict(max_people=0), dict(min_track_frames=0), dict(enorm_threshold=-1.0), dict(enorm_threshold=math.nan)):
        with pytest.raises(ValueError):
            SelectionRule(**bad)


def _fake_result(settings, name: str, tracks: list[tuple[int, float]], bones: int = 2) -> ClipResult:
    """A committed-looking result: ``tracks`` = (frames, E_norm) per track."""
    clip = Clip(Input(Path(f"/videos/{name}.mp4"), "video", name.encode().hex().ljust(32, "0")))
    rows, cols = [], []
    for track_id, (T, enorm) in enumerate(tracks):
        row = _base_row(clip, settings)
        row.update(track_id=track_id, first_frame=0, last_frame=T - 1, tracked_frames=T, inlier_frames=T // 2, E_norm=enorm,
                   max_people=len(tracks), clip_stop=T)  # fmt: skip
        rows.append(row)
        cols.append({
            "video_id": np.array([clip.video_id] * T, object), "track_id": np.full(T, track_id, np.int32),
            "frame": np.arange(T, dtype=np.int32), "time_s": np.arange(T) / 25.0, "observed": np.ones(T, bool),
            "inlier": np.arange(T) % 2 == 0, "keypoints_2d": np.zeros((T, 51)), "fitted_2d": np.zeros((T, 34)),
            "keypoints_3d": np.zeros((T, 51)), "pose": np.zeros((T, 3 * bones)), "shape": np.zeros((T, 6)),
            "camera": np.ones((T, 3)), "focal_px": np.full(T, np.nan), **{k: np.zeros(T) for k in ("E_R", "E_I", "E_J", "E_T3d", "E_T2d", "E_Tcam")},
        })  # fmt: skip
    frames = {k: np.concatenate([c[k] for c in cols]) for k in cols[0]}
    from bundlebody.dataset.job import result_key

    return ClipResult(key=result_key(clip, settings), clip_rows=rows, frames=frames, metadata={"bone_names": ["a", "b"]})


@pytest.fixture(scope="module")
def settings():
    return BuildSettings()


def test_compile_selects_shards_and_counts(tmp_path, settings):
    out = tmp_path / "D"
    store.prepare(out)
    results = [_fake_result(settings, "good", [(40, 1.0), (10, 0.5)]), _fake_result(settings, "bad", [(40, 50.0)]),
               failure(Clip(Input(Path("/videos/x.mp4"), "video", "f" * 32)), settings, "x.mp4: not a readable video")]  # fmt: skip
    for r in results:
        store.commit(out, r)
    (store.results_dir(out) / ".staging-half-written").mkdir()  # a crash's leftover: never read, removed by prepare
    keys = sorted(store.committed_keys(out))
    assert len(keys) == 3
    compiled = store.compile_dataset(out, keys, SelectionRule(enorm_threshold=2.0), {"x": 1}, shard_rows=15)
    clips = {(r["video_id"].split("-")[0], r["track_id"]): r for r in compiled.clips.to_pylist()}
    assert clips[("good", 0)]["reason"] == "selected" and clips[("good", 1)]["reason"] == "short"
    assert clips[("bad", 0)]["reason"] == "E_norm" and clips[("x", -1)]["reason"] == "failed"
    assert [pq.read_metadata(p).num_rows for p in compiled.shards] == [15, 15, 10]
    counts = compiled.summary["counts"]
    assert counts == {"videos": 3, "videos_failed": 1, "tracks": 3, "selected_tracks": 1, "selected_videos": 1,
                      "frames_in_selected_tracks": 40, "inlier_frames": 20}  # fmt: skip
    assert compiled.summary["failures"] == {"x.mp4: not a readable video": 1}
    again = store.compile_dataset(out, keys, SelectionRule(enorm_threshold=100.0), {"x": 1}, keep_rejected=True, shard_rows=1000)
    assert sum(pq.read_metadata(p).num_rows for p in again.shards) == 90 and len(list((out / "frames").iterdir())) == 1
    assert again.summary["counts"]["selected_tracks"] == 2
    store.prepare(out)
    assert not list(store.results_dir(out).glob(".staging-*"))
    assert store.read_summary(out)["generation"] == again.summary["generation"]


def test_inlier_mask_is_the_papers_hinge_test_in_reference_pixels():
    """e_R: per coordinate 0 below 5 reference px, then L1 (after a 1-px quadratic corner), confidence-weighted,
    summed over keypoints; an inlier is a frame with a detection and e_R < tau_R = 50."""
    import numpy as np

    from bundlebody.config import PRESETS
    from bundlebody.dataset.selection import inlier_mask

    T, size = 4, (900.0, 600.0)  # 2 image px per reference px
    fitted = np.full((T, 17, 2), 300.0)
    observed = np.concatenate([fitted, np.ones((T, 17, 1))], -1)
    # frame 0 exact; frame 1 one keypoint 20 reference px off in x: e = 20 - 5 - 0.5 = 14.5; frame 2 every
    # keypoint 8 reference px off: 17 x 2.5 = 42.5 (inlier); frame 3: no detection
    observed[1, 0, 0] += 40.0
    observed[2, :, 0] += 16.0
    observed[3, :, 2] = 0.0
    assert inlier_mask(fitted, observed, size).tolist() == [True, True, True, False]
    observed[2, :, 0] += 2.0  # 9 reference px: 17 x 3.5 = 59.5 > 50
    assert inlier_mask(fitted, observed, size).tolist() == [True, True, False, False]
    assert inlier_mask(fitted, observed, size, PRESETS["h36m"]).tolist() == [True, True, False, False]  # not robust: kinetics' test
