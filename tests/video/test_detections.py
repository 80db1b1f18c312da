"""``bundlebody.video.detections``: one frame's people (``Detections``: shapes, empty frames, sanitised
keypoints and scores, copies of the inputs, shape errors) and ``boxes_from_keypoints`` (the span of the
confident keypoints against a brute-force answer, people with none, the score column).

``tests/video/test_video.py`` uses both through the detector file round trip.
"""

from __future__ import annotations

import numpy as np
import pytest

from bundlebody.video.detections import NUM_KEYPOINTS, Detections, Detector, boxes_from_keypoints


def _people(P: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kp = np.zeros((P, NUM_KEYPOINTS, 3), np.float32)
    kp[..., 0] = rng.uniform(0, 640, (P, NUM_KEYPOINTS))
    kp[..., 1] = rng.uniform(0, 480, (P, NUM_KEYPOINTS))
    kp[..., 2] = rng.uniform(0.05, 1.0, (P, NUM_KEYPOINTS))
    return kp


# ------------------------------------------------------------------------------------------ Detections


def test_detections_keep_boxes_and_keypoints_and_count_people():
    kp = _people(3)
    boxes = np.array([[1, 2, 3, 4, 0.9], [5, 6, 7, 8, 0.5], [9, 10, 11, 12, 0.1]], np.float32)
    found = Detections(boxes, kp)
    assert len(found) == 3
    np.testing.assert_array_equal(found.boxes, boxes)
    np.testing.assert_array_equal(found.keypoints, kp)
    np.testing.assert_array_equal(found.scores, boxes[:, 4])
    assert found.boxes.dtype == np.float32 and found.keypoints.dtype == np.float32


@pytest.mark.parametrize(
    "boxes, keypoints",
    [(np.zeros((0, 5)), np.zeros((0, 17, 3))), ([], []), (np.zeros(0), np.zeros(0))],
    ids=["shaped", "lists", "flat"],
)
def test_an_empty_frame_has_the_right_shapes(boxes, keypoints):
    for found in (Detections(boxes, keypoints), Detections.empty()):
        assert len(found) == 0
        assert found.boxes.shape == (0, 5) and found.keypoints.shape == (0, 17, 3) and found.scores.shape == (0,)


def test_one_flat_box_is_one_person():
    found = Detections([10, 20, 30, 40, 0.7], _people(1))
    assert found.boxes.shape == (1, 5) and found.scores.tolist() == pytest.approx([0.7])


def test_keypoints_are_sanitised_and_scores_clipped():
    kp = _people(2, seed=1)
    kp[0, 3] = [np.nan, 10.0, 0.9]  # non-finite: the whole keypoint is missing
    kp[0, 4] = [100.0, 200.0, 0.0]  # zero confidence: missing, all zeros
    kp[1, 5, 2] = 1.5  # confidence clipped to 1
    kp[1, 6, 2] = -0.2  # negative confidence: missing
    boxes = np.array([[0, 0, 1, 1, np.nan], [0, 0, 1, 1, 3.0]], np.float32)
    found = Detections(boxes, kp)
    np.testing.assert_array_equal(found.keypoints[0, 3], 0.0)
    np.testing.assert_array_equal(found.keypoints[0, 4], 0.0)
    assert found.keypoints[1, 5, 2] == 1.0 and found.keypoints[1, 5, 0] == kp[1, 5, 0]
    np.testing.assert_array_equal(found.keypoints[1, 6], 0.0)
    np.testing.assert_array_equal(found.scores, [0.0, 1.0])
    untouched = np.ones((2, 17), bool)
    untouched[0, 3:5] = untouched[1, 5:7] = False
    np.testing.assert_array_equal(found.keypoints[untouched], kp[untouched])


def test_detections_copy_their_inputs():
    kp = _people(1, seed=2)
    boxes = np.array([[0, 0, 5, 5, 2.0]], np.float32)
    kp_before, boxes_before = kp.copy(), boxes.copy()
    found = Detections(boxes, kp)
    np.testing.assert_array_equal(kp, kp_before)  # the score 2.0 was clipped in the copy only
    np.testing.assert_array_equal(boxes, boxes_before)
    boxes[0, 0] = kp[0, 0, 0] = -99.0
    assert found.boxes[0, 0] == 0.0 and found.keypoints[0, 0, 0] == kp_before[0, 0, 0]


@pytest.mark.parametrize("shape", [(2, 18, 3), (2, 17, 2), (17, 3), (2, 17, 3, 1)])
def test_keypoints_of_the_wrong_shape_are_refused(shape):
    with pytest.raises(ValueError, match=r"keypoints must have shape \(P, 17, 3\)"):
        Detections(np.zeros((2, 5)), np.ones(shape))


def test_boxes_and_keypoints_must_count_the_same_people():
    with pytest.raises(ValueError, match="2 boxes but 1 keypoint sets"):
        Detections(np.zeros((2, 5)), _people(1))
    with pytest.raises(ValueError, match="0 boxes but 1 keypoint sets"):
        Detections(np.zeros((0, 5)), _people(1))


def test_a_box_row_must_have_five_values():
    with pytest.raises(ValueError):
        Detections(np.zeros((2, 4)), _people(2))  # 8 values: not whole rows of 5


def test_detector_protocol_needs_detect_and_reset():
    class Replay:
        name = "replay"

        def __init__(self, frames):
            self.frames = frames

        def detect(self, frame, index):
            return self.frames[index]

        def reset(self):
            pass

    class NoReset:
        name = "half"

        def detect(self, frame, index):
            return Detections.empty()

    replay = Replay([Detections.empty(), Detections([0, 0, 1, 1, 1], _people(1))])
    assert isinstance(replay, Detector) and not isinstance(NoReset(), Detector)
    assert len(replay.detect(None, 1)) == 1


# -------------------------------------------------------------------------------- boxes_from_keypoints


@pytest.mark.parametrize("min_confidence", [0.0, 0.3, 0.8])
def test_boxes_span_the_confident_keypoints(min_confidence):
    kp = _people(6, seed=3)
    scores = np.linspace(0.1, 0.9, 6)
    boxes = boxes_from_keypoints(kp, scores, min_confidence)
    assert boxes.shape == (6, 5) and boxes.dtype == np.float32
    np.testing.assert_allclose(boxes[:, 4], scores, rtol=1e-6)
    for p in range(6):  # brute force
        xs = [x for x, _, c in kp[p] if c > min_confidence]
        ys = [y for _, y, c in kp[p] if c > min_confidence]
        assert xs, "every synthetic person has a keypoint above 0.8"
        np.testing.assert_array_equal(boxes[p, :4], [min(xs), min(ys), max(xs), max(ys)])


def test_a_person_without_confident_keypoints_gets_a_zero_box_but_keeps_its_score():
    kp = _people(2, seed=4)
    kp[1, :, 2] = 0.2
    boxes = boxes_from_keypoints(kp, [0.6, 0.4], min_confidence=0.5)
    np.testing.assert_array_equal(boxes[1], np.array([0, 0, 0, 0, 0.4], np.float32))
    assert (boxes[0, 2:4] > boxes[0, :2]).all()


def test_boxes_exclude_keypoints_at_exactly_the_threshold():
    kp = np.zeros((1, 17, 3), np.float32)
    kp[0, 0] = [10, 10, 0.5]  # not above 0.5
    kp[0, 1] = [20, 30, 0.51]
    kp[0, 2] = [40, 25, 0.9]
    np.testing.assert_array_equal(boxes_from_keypoints(kp, [1.0], 0.5)[0], [20, 25, 40, 30, 1.0])


def test_boxes_from_no_people_and_round_trip_into_detections():
    assert boxes_from_keypoints(np.zeros((0, 17, 3)), np.zeros(0)).shape == (0, 5)
    kp = _people(2, seed=5)
    found = Detections(boxes_from_keypoints(kp, [0.9, 0.8]), kp)
    assert len(found) == 2
    np.testing.assert_array_equal(found.boxes[:, 0], kp[:, :, 0].min(1))
