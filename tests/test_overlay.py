"""The overlay draws a track only inside its span, and its gap frames differently from observed ones (issue 14)."""

from __future__ import annotations

import numpy as np

from synthetic_people import person

from bundlebody.viz.overlay import draw_skeletons, skeletons_at


def test_nothing_is_drawn_outside_a_tracks_span():
    a = np.zeros((10, 17, 2))
    b = np.ones((4, 17, 2))
    observed = [np.ones(10, bool), np.array([True, False, False, True])]
    skeletons, seen = skeletons_at(3, [a, b], observed, [0, 5])
    assert skeletons[0] is not None and skeletons[1] is None and seen == [True, False]
    skeletons, seen = skeletons_at(6, [a, b], observed, [0, 5])
    assert skeletons[1] is not None and seen == [True, False]  # frame 6 = b's frame 1: a gap
    skeletons, _ = skeletons_at(9, [a, b], observed, [0, 5])
    assert skeletons[1] is None  # past b's last frame (8)


def test_gap_frames_are_drawn_faded_and_dashed():
    frame = np.zeros((480, 640, 3), np.uint8)
    points = person(320, 260)[:, :2]
    solid = draw_skeletons(frame, [points], observed=[True])
    faded = draw_skeletons(frame, [points], observed=[False])
    default = draw_skeletons(frame, [points])
    np.testing.assert_array_equal(solid, default)
    lit_solid, lit_faded = (solid.sum(-1) > 0).sum(), (faded.sum(-1) > 0).sum()
    assert 0 < lit_faded < 0.6 * lit_solid  # thinner, dashed, no joints
    colour = solid[solid.sum(-1) > 0].max(0)
    assert not (faded == colour).all(-1).any()  # never in the observed frames' colour
    assert not draw_skeletons(frame, [None]).any()
