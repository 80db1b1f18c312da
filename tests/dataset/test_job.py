"""One clip of the data engine in process (``bundlebody.dataset.job``), what the Ray end-to-end tests
(tests/dataset/test_engine*.py) do not check directly: ``run_clip`` on keypoint clips (rows, frame numbers
offset by the clip's start, the frames table agreeing with the fits arrays, crowded / no people / failed
rows that never raise), ``failure``'s one-line message, ``result_key`` and what ``BuildSettings.hash`` covers."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synthetic_people import sequence  # noqa: E402

from bundlebody.config import SolverConfig, preset  # noqa: E402
from bundlebody.dataset.inputs import Clip, make_input  # noqa: E402
from bundlebody.dataset.job import BuildSettings, _base_row, failure, result_key, run_clip  # noqa: E402
from bundlebody.dataset.schema import ENERGY_TERMS  # noqa: E402
from bundlebody.io.keypoints import write_keypoints_npz  # noqa: E402

FRAMES = 24


@pytest.fixture(scope="module")
def settings() -> BuildSettings:
    return BuildSettings(min_track_length=5)


@pytest.fixture(scope="module")
def two_walkers(tmp_path_factory):
    """A keypoint file of two people walking for 24 frames at 10 fps, its input and the sequence."""
    seq = sequence(FRAMES, [dict(frames=range(FRAMES), x0=140, dx=3), dict(frames=range(FRAMES), x0=470, dx=-3)])
    path = write_keypoints_npz(tmp_path_factory.mktemp("walkers") / "walkers.npz", seq)
    return make_input(path), seq


@pytest.fixture(scope="module")
def cut(two_walkers, settings):
    """``run_clip`` on frames 6..18 of the file (clip number 2)."""
    item, _ = two_walkers
    clip = Clip(item, index=2, start=6, stop=18)
    return clip, run_clip(clip, settings)


def test_a_cut_clip_fits_every_person_with_frames_numbered_in_the_input(cut, two_walkers, settings):
    clip, result = cut
    assert result.key == result_key(clip, settings) == f"{clip.video_id}__{settings.hash}"
    assert clip.video_id.endswith("-c0002")
    rows = result.clip_rows
    assert sorted(r["track_id"] for r in rows) == [0, 1]
    for row in rows:
        assert set(row) == set(_base_row(clip, settings))  # every row has the clips table's columns
        assert (row["clip_start"], row["clip_stop"], row["clip_index"]) == (6, 18, 2)
        assert (row["first_frame"], row["last_frame"], row["tracked_frames"]) == (6, 17, 12)
        assert row["max_people"] == 2 and row["fps"] == 10.0 and (row["image_width"], row["image_height"]) == (640.0, 480.0)
        assert row["reason"] == "" and row["kind"] == "keypoints" and np.isfinite(row["E_norm"])
        assert row["settings_hash"] == settings.hash
    assert result.metadata["energy_terms"] == list(ENERGY_TERMS) and result.metadata["body_model"] == "anny"
    assert result.overlay is None  # keypoint clips have no video to draw on


def test_the_frames_table_agrees_with_the_input_and_the_fits(cut, two_walkers):
    clip, result = cut
    _, seq = two_walkers
    frames = result.frames
    n = len(frames["frame"])
    assert n == 2 * 12 and all(len(v) == n for v in frames.values())
    fits = {track: arrays for track, arrays, _ in result.fits}
    assert sorted(fits) == [0, 1]
    for track, arrays in fits.items():
        rows = frames["track_id"] == track
        np.testing.assert_array_equal(frames["frame"][rows], np.arange(6, 18))
        np.testing.assert_allclose(frames["time_s"][rows], np.arange(6, 18) / 10.0)
        assert set(frames["video_id"][rows]) == {clip.video_id}
        assert int(arrays["first_frame"]) == 6
        np.testing.assert_allclose(frames["keypoints_3d"][rows], arrays["keypoints3d"].reshape(12, -1), atol=1e-6)
        np.testing.assert_allclose(frames["camera"][rows], arrays["camera"], atol=1e-6)
        np.testing.assert_allclose(frames["pose"][rows], arrays["pose"].reshape(12, -1), atol=1e-6)
        # the observations are the file's keypoints of the clip's frames (either walker's slot)
        observed = frames["keypoints_2d"][rows].reshape(12, 17, 3)
        slot = int(np.argmin([np.abs(seq.keypoints[6, p] - observed[0]).max() for p in range(2)]))
        np.testing.assert_allclose(observed, seq.keypoints[6:18, slot], atol=1e-4)
        assert frames["observed"][rows].all()
    for name in ENERGY_TERMS:
        assert frames[name].shape == (n,)


def test_a_whole_input_clip_ends_at_the_files_last_frame(two_walkers, settings):
    item, _ = two_walkers
    result = run_clip(Clip(item), settings)
    assert result.key.startswith(item.name + "__")  # the whole input: no clip suffix
    assert {(r["clip_start"], r["clip_stop"], r["first_frame"], r["last_frame"]) for r in result.clip_rows} == {(0, FRAMES, 0, FRAMES - 1)}


def test_a_crowded_clip_is_one_row_and_not_fitted(two_walkers):
    item, _ = two_walkers
    result = run_clip(Clip(item), BuildSettings(max_people=1))
    assert len(result.clip_rows) == 1 and result.frames is None and result.fits == []
    row = result.clip_rows[0]
    assert (row["reason"], row["max_people"], row["track_id"], row["clip_stop"]) == ("crowded", 2, -1, FRAMES)


def test_no_detections_or_only_short_tracks_give_a_no_people_row(tmp_path, settings):
    empty = write_keypoints_npz(tmp_path / "empty.npz", sequence(12, [dict(frames=[], x0=200)]))
    short = write_keypoints_npz(tmp_path / "short.npz", sequence(12, [dict(frames=range(3), x0=200)]))
    for path, max_people in ((empty, 0), (short, 1)):
        result = run_clip(Clip(make_input(path)), settings)
        assert [r["reason"] for r in result.clip_rows] == ["no people"], path
        assert result.clip_rows[0]["max_people"] == max_people and result.frames is None and result.fits == []


def test_a_bad_input_or_setting_is_a_failed_row_never_an_exception(tmp_path, two_walkers, settings):
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not really a zip")
    result = run_clip(Clip(make_input(broken)), settings)
    row = result.clip_rows[0]
    assert row["reason"] == "failed" and str(broken) in row["message"] and row["total_s"] > 0
    item, _ = two_walkers
    result = run_clip(Clip(item), replace(settings, focal="-3"))  # a negative focal length
    (row,) = result.clip_rows
    assert row["reason"] == "failed" and row["message"].startswith("--focal: focal must be auto, none or a positive number")
    assert result.frames is None and result.fits == []


def test_failure_is_one_line_of_at_most_500_characters(two_walkers, settings):
    item, _ = two_walkers
    clip = Clip(item, index=1, start=0, stop=10)
    result = failure(clip, settings, "bad.mp4:\n  truncated\tstream " + "x" * 600, seconds=1.5)
    (row,) = result.clip_rows
    assert row["message"].startswith("bad.mp4: truncated stream xxx") and len(row["message"]) == 500
    assert "\n" not in row["message"] and "\t" not in row["message"]
    assert (row["reason"], row["total_s"], row["track_id"], row["selected"]) == ("failed", 1.5, -1, False)
    assert result.key == result_key(clip, settings) and result.frames is None


def test_the_settings_hash_follows_what_the_fit_depends_on():
    base = BuildSettings()
    assert BuildSettings().hash == base.hash and len(base.hash) == 16 and int(base.hash, 16) >= 0
    changed = [
        BuildSettings(weights=preset("kinetics")), BuildSettings(preset="kinetics", weights=preset("kinetics")),
        BuildSettings(solver=SolverConfig(max_iterations=3)), BuildSettings(focal="auto"), BuildSettings(max_people=7),
        BuildSettings(min_track_length=11), BuildSettings(backend="yolo"),
    ]  # fmt: skip
    hashes = [s.hash for s in changed]
    assert base.hash not in hashes and len(set(hashes)) == len(hashes)
    identity = base.identity()
    assert {"tracker_version", "bundlebody_version", "settings", "lifter", "prior"} <= set(identity)


def test_the_settings_hash_follows_the_model_files_content(tmp_path):
    from bundlebody.prior.files import default_prior_path

    copy = tmp_path / "prior.npz"
    copy.write_bytes(default_prior_path().read_bytes())
    same_content = BuildSettings(prior=str(copy))
    assert same_content.hash == BuildSettings().hash  # a fingerprint of the content, not of the path
    copy.write_bytes(copy.read_bytes() + b"\0")
    assert BuildSettings(prior=str(copy)).hash != BuildSettings().hash
