"""BlazePose's model instances side by side (issue 16 item 1): the same detections from any number of workers,
and decoding on a thread of its own (``decode.prefetched``)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError


@pytest.fixture(scope="module")
def frames(shared_data):
    from bundlebody.video.decode import iter_frames

    path = shared_data / "videos" / "pose2sim" / "Demo_MultiPerson" / "videos" / "cam01.mp4"
    return [f for _, f in zip(range(6), iter_frames(path))]


@pytest.mark.parametrize("every", [1, 3])
def test_two_workers_find_exactly_what_one_finds(frames, every):
    from bundlebody.video.blazepose import BlazePoseDetector

    found = {}
    for workers in (1, 2):
        detector = BlazePoseDetector(workers=workers, detect_every=every)
        found[workers] = ([detector.detect(f, i) for i, f in enumerate(frames)], dict(detector.stats))
        detector.close()
    (one, one_stats), (two, two_stats) = found[1], found[2]
    assert one_stats == two_stats and one_stats["landmark_runs"] > len(frames)  # several people per frame
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.boxes, b.boxes)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, 65])
def test_bad_worker_counts_are_refused(bad):
    from bundlebody.video.blazepose import BlazePoseDetector

    with pytest.raises(BundleBodyError, match="workers must be a whole number from 1 to 64"):
        BlazePoseDetector(workers=bad)


def test_prefetched_gives_the_same_frames_and_raises_where_the_source_failed():
    from bundlebody.video.decode import prefetched

    assert list(prefetched(iter(range(50)), depth=2)) == list(range(50))

    def failing():
        yield 1
        yield 2
        raise BundleBodyError("truncated", where="clip.mp4")

    got = []
    with pytest.raises(BundleBodyError, match="clip.mp4"):
        for item in prefetched(failing()):
            got.append(item)
    assert got == [1, 2]
    with pytest.raises(ValueError, match="depth"):
        next(prefetched(iter([]), depth=0))


def test_stopping_early_stops_the_thread_and_closes_the_source():
    from bundlebody.video.decode import prefetched

    closed = threading.Event()

    def endless():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed.set()

    before = threading.active_count()
    for item in prefetched(endless(), depth=3):
        if item == 10:
            break
    assert closed.is_set() and threading.active_count() == before
