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


def _scaled(seq: KeypointSequence, factor: float) -> KeypointSequence:
    kp = seq.keypoints.copy()
    kp[..., :2] *= factor
    return KeypointSequence(kp, seq.scores, seq.people, image_size=seq.image_size * factor, fps=seq.fps)


def test_costs_are_in_reference_pixels_so_resolution_does_not_change_tracks():
    """The paper's 100 px skip penalty is in the energy's reference pixels (its ~450-px frames): the same scene
    at 4x the resolution gives the same tracks and costs. Measured in image px (before), the bystander who
    stands in for the missed person at 640 px was skipped at 2560 px."""
    frames = 40
    seq = sequence(frames, [dict(frames=[t for t in range(frames) if not 20 <= t <= 22], x0=100, dx=4),
                            dict(frames=range(20, 23), x0=100 + 4 * 21 + 60, dx=0)])  # fmt: skip
    small = track_people(seq, min_length=2, min_run=1)
    large = track_people(_scaled(seq, 4.0), min_length=2, min_run=1)
    assert [t.indices.tolist() for t in small] == [t.indices.tolist() for t in large]
    assert [t.cost for t in small] == pytest.approx([t.cost for t in large])
    assert small[0].length == frames  # a 60-px (42 reference px) step beats three skips of 100 reference px
    # image px (before): the same scene at 2560 px skips the bystander (steps of ~270 px cost more than 3 skips)
    assert track_people(_scaled(seq, 4.0), min_length=2, min_run=1, reference_image_size=None)[0].length == frames - 3
    # a frame size the caller knows better than the file: image_size= overrides (here 160 px: 2.8 reference px per px)
    assert track_people(seq, min_length=2, min_run=1, image_size=(160, 120))[0].length == frames - 3


def test_a_gap_may_be_as_long_as_the_paper_allows():
    """A person missed for 40 frames (occluded, out of frame) and seen again where they left is one track; with
    a bound on skipped frames (before: 15) they were two."""
    seq = sequence(100, [dict(frames=[*range(30), *range(70, 100)], x0=100, dx=1)])
    (track,) = track_people(seq, min_length=5)
    assert (track.first, track.last, track.length) == (0, 99, 60)
    assert len(track_people(seq, min_length=5, max_skip=15)) == 2


def _brute_force_cost(kp, people, skip2, scale2):
    """The cheapest path by the plain dynamic programme over every earlier frame (no cut)."""
    from bundlebody.video.track import keypoint_distances

    T = len(people)
    best = []
    for t in range(T):
        cost = np.full(people[t], t * skip2)
        for s in range(t):
            if people[s] and people[t]:
                d = keypoint_distances(kp[s, : people[s]], kp[t, : people[t]]) * scale2
                cost = np.minimum(cost, (best[s][:, None] + d + (t - s - 1) * skip2).min(0))
        best.append(cost)
    return min([T * skip2] + [best[t].min() + (T - 1 - t) * skip2 for t in range(T) if people[t]])


@pytest.mark.parametrize("seed", range(12))
def test_the_look_back_cut_is_exact(seed):
    from bundlebody.video.track import shortest_path_track

    rng = np.random.default_rng(seed)
    T, P = 30, 3
    walkers = [dict(frames=[t for t in range(T) if rng.random() > 0.35], x0=rng.uniform(50, 500), dx=rng.uniform(-15, 15),
                    y=rng.uniform(150, 350)) for _ in range(P)]  # fmt: skip
    seq = sequence(T, walkers)
    kp = seq.keypoints.astype(np.float64)
    kp[..., :2] += rng.normal(0, rng.uniform(1, 40), kp[..., :2].shape)
    seq = KeypointSequence(kp, seq.scores, seq.people, image_size=seq.image_size, fps=seq.fps)
    skip = rng.uniform(5, 120)
    track = shortest_path_track(seq, skip_cost_px=skip)
    scale2 = (450 / 640) ** 2
    brute = _brute_force_cost(seq.keypoints.astype(np.float64), seq.people, skip**2, scale2)
    assert track.cost == pytest.approx(brute, rel=1e-12)


def test_videos_bridge_gaps_of_up_to_ten_seconds():
    """fit_people bounds a gap at MAX_GAP_SECONDS (the paper's clips are 10 s: unbounded there) so a long
    video's programme does not look back to its start from every frame."""
    from bundlebody.video.track import MAX_GAP_SECONDS, gap_frames

    assert MAX_GAP_SECONDS == 10.0 and gap_frames(30.0) == 300 and gap_frames(None) is None and gap_frames(float("nan")) is None
    seq = sequence(60, [dict(frames=[*range(10), *range(25, 60)], x0=100, dx=1)], fps=1.0)  # missed for 15 s
    assert len(track_people(seq, min_length=5)) == 1
    assert len(track_people(seq, min_length=5, max_skip=gap_frames(seq.fps))) == 2
