"""``dataset.stats``: reading a built dataset, on real committed results and compiled Parquet files.

``table3``'s figures against the compile's own counts and its failure lines; ``enorm_histogram`` writing a
PNG of the expected size (with tracks, and with none); ``show_clip`` writing the HTML report of a stored
clip from its real fits file, and naming the clip or the reason when it cannot; ``show_overlay`` returning
the stored overlay, rendering one from the fits over the source video, and None where it cannot (keypoint
inputs, an unknown clip, a missing or unreadable video) without loading a body model it does not need.
The ``bundlebody dataset stats/show`` commands on a Ray build are ``tests/dataset/test_engine*.py``'s.
"""

from __future__ import annotations

import re
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from PIL import Image

from bundlebody.config import PRESETS
from bundlebody.dataset import store
from bundlebody.dataset.inputs import Clip, Input
from bundlebody.dataset.job import BuildSettings, ClipResult, _base_row, failure, result_key
from bundlebody.dataset.selection import SelectionRule
from bundlebody.dataset.stats import enorm_histogram, show_clip, show_overlay, table3
from bundlebody.errors import BundleBodyError
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
from bundlebody.fitting import fit_keypoints
from bundlebody.io.fits import fit_files
from bundlebody.video.decode import count_frames, probe

T_FRAMES = 6


@pytest.fixture(scope="module")
def settings() -> BuildSettings:
    return BuildSettings()


@pytest.fixture(scope="module")
def fit_file(anny32) -> tuple[dict, str]:
    """The fits arrays and summary of a real (initialisation-only) fit of a 6-frame synthetic clip."""
    poses = smooth_pose_sequence(T_FRAMES, len(anny32.optimised_bones), torch.Generator().manual_seed(2))
    clip = make_clip(anny32, poses, seed=2)
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(anny32, keypoints, clip.image_size, PRESETS["h36m"], "none", init=clip.init)
    return fit_files(fit, anny32, fps=25.0)


@pytest.fixture(scope="module")
def source_video(tmp_path_factory) -> Path:
    """A real 6-frame video file for the clip to come from."""
    path = tmp_path_factory.mktemp("videos") / "walk.avi"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=25)
        stream.width, stream.height, stream.pix_fmt = 160, 120, "yuv420p"
        for i in range(T_FRAMES):
            image = np.full((120, 160, 3), 40 * i, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _input(name: str, kind: str = "video", path: Path | None = None) -> Clip:
    return Clip(Input(path or Path(f"/videos/{name}.mp4"), kind, name.encode().hex().ljust(32, "0")[:32]))


def _result(settings, clip: Clip, tracks: list[tuple[int, float]], fits=None, overlay: bytes | None = None) -> ClipResult:
    """``tracks``: (frames, E_norm) per track; ``fits``: one (arrays, text) for every track, or None."""
    rows, cols = [], []
    for track_id, (T, enorm) in enumerate(tracks):
        row = _base_row(clip, settings)
        row.update(track_id=track_id, first_frame=0, last_frame=T - 1, tracked_frames=T, inlier_frames=T, E_norm=enorm,
                   max_people=len(tracks), clip_stop=T, fps=25.0)  # fmt: skip
        rows.append(row)
        cols.append({
            "video_id": np.array([clip.video_id] * T, object), "track_id": np.full(T, track_id, np.int32),
            "frame": np.arange(T, dtype=np.int32), "time_s": np.arange(T) / 25.0, "observed": np.ones(T, bool),
            "inlier": np.ones(T, bool), "keypoints_2d": np.zeros((T, 51)), "fitted_2d": np.zeros((T, 34)),
            "keypoints_3d": np.zeros((T, 51)), "pose": np.zeros((T, 48)), "shape": np.zeros((T, 6)),
            "camera": np.ones((T, 3)), "focal_px": np.full(T, np.nan), **{k: np.zeros(T) for k in ("E_R", "E_I", "E_J", "E_T3d", "E_T2d", "E_Tcam")},
        })  # fmt: skip
    frames = {k: np.concatenate([c[k] for c in cols]) for k in cols[0]}
    tracks_fits = [(i, arrays, text) for i, (arrays, text) in enumerate(fits or [])]
    return ClipResult(key=result_key(clip, settings), clip_rows=rows, frames=frames, fits=tracks_fits, overlay=overlay,
                      metadata={"bone_names": ["b"] * 16})  # fmt: skip


def _dataset(tmp_path, settings, results, rule: SelectionRule = SelectionRule(min_track_frames=5, enorm_threshold=2.0)) -> Path:
    out = tmp_path / "D"
    store.prepare(out)
    for result in results:
        store.commit(out, result)
    store.compile_dataset(out, sorted(store.committed_keys(out)), rule, {})
    return out


@pytest.fixture()
def built(tmp_path, settings, fit_file, source_video) -> Path:
    """A fitted video clip (one selected track, one rejected), a keypoint clip, two failures with one message."""
    return _dataset(tmp_path, settings, [
        _result(settings, _input("walk", path=source_video), [(T_FRAMES, 1.0), (T_FRAMES, 9.0)], fits=[fit_file, fit_file]),
        _result(settings, _input("dance", kind="keypoints"), [(T_FRAMES, 0.5)], fits=[fit_file]),
        failure(_input("x"), settings, "not a readable video"), failure(_input("y"), settings, "not a readable video"),
    ])  # fmt: skip


def _video_id(dataset: Path, name: str) -> str:
    import pyarrow.parquet as pq

    return next(r["video_id"] for r in pq.read_table(dataset / "clips.parquet").to_pylist() if r["video_id"].startswith(name))


# ----------------------------------------------------------------------------------------------- table3


def test_table3_reports_the_compiled_counts(built):
    text = table3(built)
    summary = store.read_summary(built)
    figure = lambda label: int(re.search(rf"^  {re.escape(label)}\s+(\d+)$", text, re.M).group(1))  # noqa: E731
    assert figure("videos (clips)") == summary["counts"]["videos"] == 4
    assert figure("videos failed") == 2 and figure("tracks fitted") == 3
    assert figure("selected tracks") == 2 and figure("selected videos") == 2
    assert figure("frames in selected tracks") == 2 * T_FRAMES and figure("BA inlier frames (training)") == 2 * T_FRAMES
    assert "E_norm <= 2.0, at most 6 people, tracks of >= 5 frames" in text.splitlines()[0]
    assert "rows by reason: E_norm 1, failed 2, selected 2" in text
    assert text.splitlines()[-1] == "  failed x2: not a readable video"


def test_table3_lists_the_commonest_failures_first_and_at_most_twenty(tmp_path, settings):
    results = [failure(_input(f"v{i}"), settings, f"v{i}.mp4: broken") for i in range(22)]
    results += [failure(_input(f"w{i}"), settings, "the same message") for i in range(3)]
    text = table3(_dataset(tmp_path, settings, results))
    lines = [line for line in text.splitlines() if line.startswith("  failed x")]
    assert len(lines) == 20 and lines[0] == "  failed x3: the same message"
    assert all(line.startswith("  failed x1: v") for line in lines[1:])


def test_stats_refuse_a_folder_that_is_not_a_compiled_dataset(tmp_path):
    store.prepare(tmp_path / "D")  # prepared, never compiled
    for read in (table3, lambda d: enorm_histogram(d, tmp_path / "h.png"), lambda d: show_clip(d, "walk")):
        with pytest.raises(BundleBodyError, match="not a compiled bundlebody dataset") as info:
            read(tmp_path / "D")
        assert str(tmp_path / "D") in str(info.value)
    assert not (tmp_path / "h.png").exists()


# --------------------------------------------------------------------------------------- enorm_histogram


def test_enorm_histogram_is_a_png(built, tmp_path, settings):
    out = tmp_path / "plots" / "enorm.png"
    assert enorm_histogram(built, out) == out
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size == (660, 352)  # 6 x 3.2 in at 110 dpi
        assert len(np.unique(np.asarray(image.convert("RGB")).reshape(-1, 3), axis=0)) > 4  # bars, axes and text, not a blank page
    # no tracks at all and no threshold: still a (blank-axes) plot
    empty = _dataset(tmp_path / "empty", settings, [failure(_input("z"), settings, "z.mp4: broken")], SelectionRule(enorm_threshold=None))
    with Image.open(enorm_histogram(empty, tmp_path / "none.png")) as image:
        assert image.size == (660, 352)
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["none.png"]  # no temporary file left


# --------------------------------------------------------------------------------------------- show_clip


def test_show_clip_writes_the_report_of_the_stored_fits(built, tmp_path):
    video_id = _video_id(built, "walk")
    page = show_clip(built, video_id)
    assert page == built / "show" / f"{video_id}.html"
    html = page.read_text(encoding="utf-8")
    assert html.lstrip().lower().startswith("<!doctype html") and "walk.avi" in html
    assert f"<title>{video_id} (" in html and "2 fit(s)" in html  # both stored tracks
    other = show_clip(built, _video_id(built, "dance"), tmp_path / "elsewhere.html")
    assert other == tmp_path / "elsewhere.html" and "1 fit(s)" in other.read_text(encoding="utf-8")


def test_show_clip_names_an_unknown_clip_and_a_clip_without_tracks(built):
    with pytest.raises(BundleBodyError, match=r"no clip 'nope' in this dataset \(e\.g\. dance-.*walk-.*x-") as info:
        show_clip(built, "nope")
    assert str(built) in str(info.value)
    with pytest.raises(BundleBodyError, match=r"clip 'x-[0-9a-f]+' has no fitted track \(failed: not a readable video\)"):
        show_clip(built, _video_id(built, "x"))
    assert not (built / "show").exists()


# ------------------------------------------------------------------------------------------ show_overlay


def _no_body():
    pytest.fail("the body model was loaded although nothing is drawn with it")


def test_show_overlay_renders_the_fits_over_the_source_video(built, source_video):
    video_id = _video_id(built, "walk")
    target = show_overlay(built, video_id)
    assert target == built / "show" / f"{video_id}.mp4"
    assert count_frames(target) == T_FRAMES and (probe(target).width, probe(target).height) == (160, 120)
    assert target.with_suffix(".png").is_file()  # the contact sheet beside it


def test_show_overlay_returns_the_stored_overlay_and_none_where_it_cannot(tmp_path, settings, fit_file, source_video):
    stored = b"\x00\x00\x00\x18ftypmp42 the stored overlay"
    videos = tmp_path / "videos"
    videos.mkdir()
    for name in ("kept", "bare"):
        (videos / f"{name}.avi").write_bytes(source_video.read_bytes())
    (videos / "junk.avi").write_text("not a video")
    out = _dataset(tmp_path, settings, [
        _result(settings, _input("kept", path=videos / "kept.avi"), [(T_FRAMES, 1.0)], fits=[fit_file], overlay=stored),
        _result(settings, _input("gone", path=videos / "gone.mp4"), [(T_FRAMES, 1.0)], fits=[fit_file]),  # deleted since
        _result(settings, _input("junk", path=videos / "junk.avi"), [(T_FRAMES, 1.0)], fits=[fit_file]),
        _result(settings, _input("bare", path=videos / "bare.avi"), [(T_FRAMES, 1.0)]),  # a track row but no fits file
        _result(settings, _input("dance", kind="keypoints"), [(T_FRAMES, 1.0)], fits=[fit_file]),
    ])  # fmt: skip
    kept = show_overlay(out, _video_id(out, "kept"), body=_no_body)
    assert kept.read_bytes() == stored and kept.parent.parent == store.results_dir(out)
    for name in ("gone", "bare", "dance"):
        assert show_overlay(out, _video_id(out, name), body=_no_body) is None, name
    assert show_overlay(out, "no-such-clip", body=_no_body) is None
    assert show_overlay(out, _video_id(out, "junk")) is None  # the source is there but is not a video
    assert not (out / "show").exists() or not any((out / "show").glob("*.mp4"))


def test_show_overlay_does_not_load_the_body_for_an_unreadable_video(tmp_path, settings, fit_file):
    junk = tmp_path / "junk.avi"
    junk.write_text("not a video")
    out = _dataset(tmp_path, settings, [_result(settings, _input("junk", path=junk), [(T_FRAMES, 1.0)], fits=[fit_file])])
    assert show_overlay(out, _video_id(out, "junk"), body=_no_body) is None
