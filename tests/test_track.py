"""The tracker does not attach isolated stray detections to a track's ends (issue 14)."""

from __future__ import annotations

import numpy as np
import pytest

from synthetic_people import person, sequence

from bundlebody.io.keypoints import KeypointSequence
from bundlebody.video.track import Track, prune_strays, track_people


def _with_strays(frames: int = 60) -> KeypointSequence:
    """One person walking on frames 38..59, plus lone detections on frames 24 and 30 near where they walk."""
    seq = sequence(frames, [dict(frames=range(38, frames), x0=100, dx=3)])
    kp = np.zeros((frames, 1, 17, 3))
    kp[:, :1] = seq.keypoints[:, :1]
    people = seq.people.copy()
    for t in (24, 30):  # a false positive close to the person's later path (cheap to join for the shortest path)
        kp[t, 0] = person(100 + 3 * 38, 260.0)
        people[t] = 1
    return KeypointSequence(kp, (people[:, None] > 0) * 0.9, people, image_size=np.array([640, 480]), fps=10.0)


def test_shortest_path_alone_would_attach_the_strays():
    seq = _with_strays()
    (track,) = track_people(seq, min_length=5, min_run=1)  # pruning off: the paper's shortest path as is
    assert track.first == 24 and track.length == 24  # both strays joined before the person appears


def test_track_people_drops_isolated_strays_at_the_ends():
    seq = _with_strays()
    (track,) = track_people(seq, min_length=5)
    assert track.first == 38 and track.last == 59 and track.length == 22
    assert (track.indices[:38] == -1).all()


def test_prune_strays_keeps_runs_and_interior_gaps():
    idx = np.full(100, -1)
    idx[[3]] = 0  # lone stray
    idx[20:40] = 0
    idx[44:46] = 0  # a short run inside (a gap of 3 before it): kept, it does not stretch the span
    idx[50:70] = 0
    idx[90:92] = 0  # a trailing stray pair, 20 frames after the body
    pruned = prune_strays(Track(idx, 0.0), min_run=5, isolation_gap=5)
    assert pruned.first == 20 and pruned.last == 69
    assert pruned.length == 20 + 2 + 20
    # a run of min_run detections is a body of frames, not a stray
    idx2 = np.full(30, -1)
    idx2[0:5] = 0
    idx2[20:30] = 0
    assert prune_strays(Track(idx2, 0.0)).first == 0


def test_pruned_stray_stays_available_and_short_tracks_are_not_made():
    seq = _with_strays()
    tracks = track_people(seq, min_length=2)
    assert tracks[0].first == 38
    # the two strays (frames 24, 30) make no track of their own: the run is too short to be a person
    assert all(t.first >= 38 or t.length >= 2 for t in tracks)


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_bad_pruning_settings_give_a_clear_error(bad):
    from bundlebody.errors import BundleBodyError

    with pytest.raises(BundleBodyError, match="min_run"):
        track_people(_with_strays(), min_run=bad)
