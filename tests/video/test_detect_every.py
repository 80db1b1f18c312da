"""BlazePose in tracking mode (issue 16 item 1): the person detector on every N-th frame, people followed by
their landmarks in between, and the detector again at once when somebody is lost."""

from __future__ import annotations

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError


@pytest.fixture(scope="module")
def frames(shared_data):
    from bundlebody.video.decode import iter_frames

    path = shared_data / "videos" / "pose2sim" / "Demo_MultiPerson" / "videos" / "cam01.mp4"
    return [f for _, f in zip(range(12), iter_frames(path))]


def _run(frames, every):
    from bundlebody.video.blazepose import BlazePoseDetector

    detector = BlazePoseDetector(detect_every=every)
    detector.reset()
    found = [detector.detect(f, i) for i, f in enumerate(frames)]
    return found, detector.stats


def test_following_people_keeps_everyone_with_a_fraction_of_the_detector_runs(frames):
    every, every_stats = _run(frames, 1)
    followed, followed_stats = _run(frames, 5)
    views = every_stats["detector_runs"] // len(frames)  # detector passes per frame: the full frame and its tiles
    assert followed_stats["detector_runs"] <= views * 4  # keyframes 0, 5, 10 (+ at most one re-detection)
    assert sum(len(d) for d in followed) >= sum(len(d) for d in every) - 1
    # one landmark pass per person: on a keyframe a person both detected and followed is landmarked once (from
    # the detector's region), so following never costs more passes than detecting on every frame (it cost 43
    # against 44 here when keyframes landmarked both regions; 37 now)
    assert followed_stats["landmark_runs"] <= every_stats["landmark_runs"] - 5
    # the people followed are the people detected: each keypoint set near one of the every-frame ones
    for a, b in zip(every, followed):
        for person in b.keypoints:
            seen = person[:, 2] > 0.5
            nearest = min(float(np.median(np.linalg.norm(person[seen, :2] - q[seen, :2], axis=1))) for q in a.keypoints)
            assert nearest < 40.0


def test_a_lost_person_makes_the_detector_run_at_once(frames):
    from bundlebody.video.blazepose import BlazePoseDetector

    detector = BlazePoseDetector(detect_every=100)
    detector.reset()
    first = detector.detect(frames[0], 0)
    runs = detector.stats["detector_runs"]
    blank = np.zeros_like(frames[1])  # everybody vanishes
    assert len(detector.detect(blank, 1)) == 0
    assert detector.stats["detector_runs"] > runs  # looked for them again on that very frame
    again = detector.detect(frames[2], 2)  # nobody to follow: a keyframe
    assert len(again) >= len(first) - 1


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_detect_every_must_be_a_whole_number(bad):
    from bundlebody.video.blazepose import BlazePoseDetector

    with pytest.raises(BundleBodyError, match="detect_every"):
        BlazePoseDetector(detect_every=bad)


def test_the_data_engine_hashes_the_same_default():
    from bundlebody.dataset.job import BuildSettings
    from bundlebody.video.blazepose import DEFAULT_DETECT_EVERY

    assert BuildSettings().detect_every == DEFAULT_DETECT_EVERY
    assert BuildSettings(detect_every=5).hash != BuildSettings().hash
