"""Finding the engine's inputs: folders, manifests, OpenPose folders, fingerprints, clips."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from bundlebody.dataset.inputs import Clip, Input, discover, fingerprint, make_input, split_clips
from bundlebody.errors import BundleBodyError


def _touch(path: Path, data: bytes = b"x") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_folders_are_searched_recursively_and_openpose_folders_are_one_input(tmp_path):
    _touch(tmp_path / "a.mp4")
    _touch(tmp_path / "deep" / "er" / "b.MOV")
    _touch(tmp_path / "deep" / "kp.json", b"[]")
    _touch(tmp_path / "deep" / "notes.md")
    _touch(tmp_path / ".hidden" / "c.mp4")
    _touch(tmp_path / "deep" / ".d.mp4")
    op = tmp_path / "openpose"
    for i in range(3):
        _touch(op / f"clip_{i:012d}_keypoints.json", b"{}")
    found = discover([tmp_path])
    names = sorted(p.relative_to(tmp_path).as_posix() for p in found)
    assert names == ["a.mp4", "deep/er/b.MOV", "deep/kp.json", "openpose"]
    assert [make_input(p).kind for p in sorted(found)] == ["video", "video", "keypoints", "keypoints"]


def test_manifest_paths_comments_and_duplicates(tmp_path):
    video = _touch(tmp_path / "v" / "one.mp4")
    _touch(tmp_path / "v" / "two.mp4")
    manifest = tmp_path / "list.txt"
    manifest.write_text(f"# my clips\nv/one.mp4   # relative to the manifest\n\n{video}\nv\n")
    found = discover([manifest, video])
    assert [p.name for p in found] == ["one.mp4", "two.mp4"]
    (tmp_path / "bad.txt").write_text("missing.mp4\n")
    with pytest.raises(BundleBodyError, match=r"bad\.txt: .*missing\.mp4: no such file"):
        discover([tmp_path / "bad.txt"])
    with pytest.raises(BundleBodyError, match="not a video, keypoint file"):
        discover([_touch(tmp_path / "x.doc")])


def test_fingerprint_follows_content_not_name(tmp_path):
    a = _touch(tmp_path / "a.mp4", b"same bytes")
    b = _touch(tmp_path / "b.mp4", b"same bytes")
    c = _touch(tmp_path / "c.mp4", b"other bytes")
    assert fingerprint(a) == fingerprint(b) != fingerprint(c)
    assert make_input(a).name.startswith("a-") and make_input(a).name[2:] == make_input(b).name[2:]
    fifo = tmp_path / "pipe.mp4"
    os.mkfifo(fifo)
    with pytest.raises(BundleBodyError, match="not a regular file"):
        make_input(fifo)


def test_split_clips():
    item = Input(Path("v.mp4"), "video", "0" * 32)
    assert split_clips(item, 250, 25.0, None) == [Clip(item)]
    assert split_clips(item, 250, None, 10.0) == [Clip(item)]
    clips = split_clips(item, 640, 25.0, 10.0)  # 250-frame clips; the 140-frame tail is kept (>= half a clip)
    assert [(c.start, c.stop) for c in clips] == [(0, 250), (250, 500), (500, 640)]
    clips = split_clips(item, 600, 25.0, 10.0)  # a 100-frame tail (< half) joins the clip before it
    assert [(c.start, c.stop) for c in clips] == [(0, 250), (250, 600)]
    assert len({c.video_id for c in clips}) == 2 and clips[1].video_id.endswith("-c0001")


def test_plan_splits_keypoint_inputs_and_records_unreadable_ones(tmp_path):
    """The driver's plan: a 60-frame keypoint file at 25 fps in 1-s clips, an unreadable file as a failure."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from synthetic_people import sequence

    from bundlebody.dataset.engine import plan
    from bundlebody.dataset.job import BuildSettings
    from bundlebody.io.keypoints import write_keypoints_npz

    write_keypoints_npz(tmp_path / "walk.npz", sequence(60, [dict(frames=range(60), x0=200, dx=1)], fps=25.0))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    clips, failures = plan([tmp_path], BuildSettings(clip_seconds=1.0))
    assert [(c.start, c.stop) for c in clips] == [(0, 25), (25, 60)]
    assert len(failures) == 1 and failures[0].clip_rows[0]["reason"] == "failed" and "bad.npz" in failures[0].clip_rows[0]["message"]
    whole, _ = plan([tmp_path / "walk.npz"], BuildSettings())
    assert len(whole) == 1 and whole[0].stop is None
    assert BuildSettings(clip_seconds=1.0).hash != BuildSettings().hash == BuildSettings().hash
    assert BuildSettings(detect_every=5).hash != BuildSettings().hash  # other detections, other fits


def test_the_settings_hash_covers_the_trackers_version(monkeypatch):
    """A tracker whose costs changed (issue 18: reference px, gaps of any length) makes other tracks from the
    same settings, so a resumed build must not reuse the old rows."""
    from bundlebody.dataset.job import BuildSettings
    from bundlebody.video import track

    before = BuildSettings().hash
    monkeypatch.setattr(track, "TRACKER_VERSION", track.TRACKER_VERSION + 1)
    assert BuildSettings().hash != before
