"""bundlebody.video.blazepose's own pieces (tests/video/test_video.py and test_detect_every.py run the models on
real frames): the alignment ROI and its crop geometry, weighted NMS against a brute-force answer, the heatmap
refinement by hand, the bilinear crop against a direct per-pixel computation with replicated borders, the
detect_every check, the tile grid, the Person box and COCO-17 mapping, and the detector's cheap refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bundlebody.body.model import COCO17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.video.blazepose import (
    BLAZEPOSE_TO_COCO17,
    NUM_BODY_LANDMARKS,
    NUM_LANDMARKS,
    Person,
    Roi,
    check_detect_every,
    refine_from_heatmap,
    roi_from_alignment,
    tile_views,
    warp_affine_replicate,
    weighted_nms,
)

# MediaPipe's 33 BlazePose body landmarks, in model order (the pose_landmarker documentation).
BLAZEPOSE_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip


# ------------------------------------------------------------------------------------------ ROI


@pytest.mark.parametrize(
    "dx, dy, rotation",
    [(0, -1, 0.0), (1, 0, math.pi / 2), (-1, 0, -math.pi / 2), (0, 1, -math.pi), (1, -1, math.pi / 4), (-1, 1, -3 * math.pi / 4)],
    ids=["up", "right", "left", "down", "up-right", "down-left"],
)
def test_the_roi_rotation_turns_the_scale_point_upright(dx, dy, rotation):
    roi = roi_from_alignment(np.array([300.0, 200.0]), np.array([300.0 + 40 * dx, 200.0 + 40 * dy]), scale=1.5)
    assert roi.rotation == pytest.approx(rotation, abs=1e-12)
    assert -math.pi <= roi.rotation < math.pi
    assert (roi.cx, roi.cy) == (300.0, 200.0) and roi.size == pytest.approx(2 * 40 * math.hypot(dx, dy) * 1.5)


def test_the_scale_point_lands_straight_above_the_crop_centre():
    rng = np.random.default_rng(0)
    for _ in range(20):
        centre, point = rng.uniform(-500, 1500, 2), rng.uniform(-500, 1500, 2)
        scale = rng.uniform(0.8, 2.0)
        roi = roi_from_alignment(centre, point, scale)
        # |point - centre| = size / (2 scale): in crop units (side 1) that is 1 / (2 scale) above the centre
        np.testing.assert_allclose(roi.project(np.array([0.5, 0.5 - 0.5 / scale])), point, atol=1e-9)
        np.testing.assert_allclose(roi.project(np.array([0.5, 0.5])), centre, atol=1e-9)


def test_roi_matrix_and_project_agree_and_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        roi = Roi(rng.uniform(-100, 800), rng.uniform(-100, 800), rng.uniform(5, 900), rng.uniform(-math.pi, math.pi))
        out = int(rng.choice([64, 224, 256]))
        m = roi.matrix(out)
        uv = rng.uniform(-0.5 * out, 1.5 * out, (10, 2))
        image = uv @ m[:, :2].T + m[:, 2]
        np.testing.assert_allclose(image, roi.project(uv / out), atol=1e-9)
        # a rotation scaled by size / out: det = (size / out)^2, and the inverse maps the image points back
        assert np.linalg.det(m[:, :2]) == pytest.approx((roi.size / out) ** 2, rel=1e-12)
        back = (image - m[:, 2]) @ np.linalg.inv(m[:, :2]).T
        np.testing.assert_allclose(back, uv, atol=1e-7)
        # the crop's corners are the rotated square's corners: all at size / sqrt(2) from the centre
        corners = roi.project(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
        np.testing.assert_allclose(np.hypot(corners[:, 0] - roi.cx, corners[:, 1] - roi.cy), roi.size / math.sqrt(2), rtol=1e-12)


# ------------------------------------------------------------------------------------------ NMS


def _brute_nms(scores, boxes, keypoints, threshold, weighted):
    def iou(a, b):
        w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
        h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
        union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
        return w * h / union if union > 0 else 0.0

    alive = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    out = []
    while alive:
        best = alive[0]
        group = [i for i in alive if i == best or iou(boxes[best].astype(float), boxes[i].astype(float)) > threshold]
        alive = [i for i in alive if i not in group]
        if weighted:
            w = np.array([float(scores[i]) for i in group])
            box = sum(w[j] * boxes[i].astype(float) for j, i in enumerate(group)) / w.sum()
            kp = sum(w[j] * keypoints[i].astype(float) for j, i in enumerate(group)) / w.sum()
        else:
            box, kp = boxes[best], keypoints[best]
        out.append((float(scores[best]), box, kp))
    return out


@pytest.mark.parametrize("weighted", [True, False])
@pytest.mark.parametrize("threshold", [0.3, 0.5, 0.0])
def test_weighted_nms_matches_a_brute_force_greedy_grouping(weighted, threshold):
    rng = np.random.default_rng(int(threshold * 10) + weighted)
    for _ in range(5):
        n = 40
        xy = rng.uniform(0, 1, (n, 2))
        wh = rng.uniform(0.05, 0.4, (n, 2))
        boxes = np.concatenate([xy, xy + wh], 1).astype(np.float32)
        scores = rng.uniform(0.5, 1, n).astype(np.float32)
        kps = rng.uniform(0, 1, (n, 4, 2)).astype(np.float32)
        s, b, k = weighted_nms(scores, boxes, kps, threshold, weighted=weighted)
        expected = _brute_nms(scores, boxes, kps, threshold, weighted)
        assert len(s) == len(expected) and 1 <= len(s) <= n
        assert list(s) == sorted(s, reverse=True)
        for i, (es, eb, ek) in enumerate(expected):
            assert s[i] == es
            np.testing.assert_allclose(b[i], eb, atol=1e-6)
            np.testing.assert_allclose(k[i], ek, atol=1e-6)


def test_nms_of_nothing_and_of_disjoint_boxes():
    s, b, k = weighted_nms(np.zeros(0, np.float32), np.zeros((0, 4), np.float32), np.zeros((0, 4, 2), np.float32))
    assert s.shape == (0,) and b.shape == (0, 4) and k.shape == (0, 4, 2)
    boxes = np.array([[0, 0, 1, 1], [2, 2, 3, 3], [0.5, 0.5, 1.4, 1.4]], np.float32)  # the third overlaps the first by 0.25
    s, b, _ = weighted_nms(np.array([0.6, 0.9, 0.7], np.float32), boxes, np.zeros((3, 4, 2), np.float32))
    np.testing.assert_array_equal(s, np.array([0.9, 0.7, 0.6], np.float32))  # nothing merged at IoU 0.3
    np.testing.assert_allclose(b, boxes[[1, 2, 0]], rtol=1e-6)


# ------------------------------------------------------------------------------------ heatmap


def _heatmap(fill: float = -80.0, size: int = 64, landmarks: int = 2) -> np.ndarray:
    return np.full((size, size, landmarks), fill, np.float32)


def _sig(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_refinement_is_the_sigmoid_weighted_mean_cell_in_the_window():
    hm = _heatmap()
    hm[10, 20, 0], hm[12, 23, 0] = 2.0, 1.0  # both in landmark 0's 7x7 window (rows 7-13, cols 17-23)
    hm[10, 24, 0] = 50.0  # one column outside it: ignored
    hm[40, 40, 1] = 6.0  # landmark 1's peak, alone
    xy = np.array([[20.5 / 64, 10.5 / 64], [40.9 / 64, 40.1 / 64]], np.float32)
    out = refine_from_heatmap(xy, hm)
    s2, s1 = _sig(2.0), _sig(1.0)
    assert out[0, 0] == pytest.approx((20 * s2 + 23 * s1) / (s2 + s1) / 64, abs=1e-6)
    assert out[0, 1] == pytest.approx((10 * s2 + 12 * s1) / (s2 + s1) / 64, abs=1e-6)
    # MediaPipe's convention: the cell's corner (col / w), not its centre
    np.testing.assert_allclose(out[1], [40 / 64, 40 / 64], atol=1e-6)
    assert out.dtype == np.float32 and xy[0, 0] == np.float32(20.5 / 64)  # the input is not modified


def test_refinement_needs_a_confident_window_and_a_landmark_inside_the_crop():
    xy = np.array([[20.5 / 64, 10.5 / 64], [1.2, 0.5]], np.float32)
    weak = _heatmap(-1.0)  # every sigmoid 0.27 < 0.5: unchanged
    np.testing.assert_array_equal(refine_from_heatmap(xy, weak), xy)
    # with a lower bar, a flat window refines to its mean cell (col 20, row 10)
    low = refine_from_heatmap(xy, weak, min_confidence=0.2)
    np.testing.assert_allclose(low[0], [20 / 64, 10 / 64], atol=1e-6)
    np.testing.assert_array_equal(low[1], xy[1])  # outside the crop: never refined
    # at the border the window is clipped: cols 0-4 and rows 0-3 around cell (1, 0), a 3x3 kernel: cols 0-2
    edge = np.array([[1.5 / 64, 0.2 / 64], [0.5, 0.5]], np.float32)
    flat = _heatmap(0.0)
    np.testing.assert_allclose(refine_from_heatmap(edge, flat)[0], [2 / 64, 1.5 / 64], atol=1e-6)
    np.testing.assert_allclose(refine_from_heatmap(edge, flat, kernel_size=3)[0], [1 / 64, 0.5 / 64], atol=1e-6)


# ------------------------------------------------------------------------------------------ warp


def _bilinear_replicate(image: np.ndarray, matrix: np.ndarray, size: int) -> np.ndarray:
    """Per output pixel: sample at matrix @ (u + 0.5, v + 0.5, 1) - 0.5 (pixel-index coordinates), bilinearly,
    neighbours outside the image replaced by the nearest edge pixel."""
    img = image.reshape(image.shape[0], image.shape[1], -1).astype(np.float64)
    h, w, c = img.shape
    out = np.zeros((size, size, c))
    for v in range(size):
        for u in range(size):
            x, y = matrix @ np.array([u + 0.5, v + 0.5, 1.0]) - 0.5
            x0, y0 = math.floor(x), math.floor(y)
            fx, fy = x - x0, y - y0
            for dy, wy in ((0, 1 - fy), (1, fy)):
                for dx, wx in ((0, 1 - fx), (1, fx)):
                    yy, xx = min(max(y0 + dy, 0), h - 1), min(max(x0 + dx, 0), w - 1)
                    out[v, u] += wy * wx * img[yy, xx]
    return out


@pytest.mark.parametrize("shape", [(30, 40, 3), (17, 9, 3), (12, 12), (1, 7, 3), (6, 1, 3)], ids=str)
def test_the_crop_matches_a_direct_bilinear_sample_with_replicated_borders(shape):
    rng = np.random.default_rng(len(shape) + shape[0])
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    h, w = shape[:2]
    matrices = [
        Roi(w / 2, h / 2, 1.6 * max(h, w), 0.7).matrix(24),  # larger than the image: borders everywhere
        Roi(0.0, h * 0.8, 0.5 * max(h, w), -2.0).matrix(24),  # centred on the left edge
        np.array([[0.37, -0.21, 3.3], [0.18, 0.41, -1.7]]),
    ]
    for m in matrices:
        got = warp_affine_replicate(image, m, 24)
        assert got.shape == (24, 24, 3 if len(shape) == 3 else 1) and got.dtype == np.float32
        np.testing.assert_allclose(got, _bilinear_replicate(image, m, 24), atol=2e-3)


def test_the_identity_crop_is_the_image_and_a_flat_image_stays_flat():
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (20, 20, 3), dtype=np.uint8)
    same = warp_affine_replicate(image, np.array([[1.0, 0, 0], [0, 1.0, 0]]), 20)
    np.testing.assert_array_equal(same, image.astype(np.float32))
    shifted = warp_affine_replicate(image, np.array([[1.0, 0, 3], [0, 1.0, -2]]), 20)  # 3 right, 2 up; edges replicated
    np.testing.assert_array_equal(shifted[2:, :17], image[:18, 3:].astype(np.float32))
    np.testing.assert_array_equal(shifted[0], shifted[2])
    flat = np.full((9, 13, 3), 77, np.uint8)
    crop = warp_affine_replicate(flat, Roi(-50.0, 40.0, 300.0, 2.5).matrix(16), 16)
    np.testing.assert_allclose(crop, 77.0, atol=1e-4)  # replicated, never black


# ------------------------------------------------------------------------------- detect_every, tiles


@pytest.mark.parametrize("value, expected", [(1, 1), (5, 5), (10_000, 10_000), (3.0, 3), (np.float64(7.0), 7)])
def test_check_detect_every_accepts_whole_numbers_from_1_to_10000(value, expected):
    got = check_detect_every(value)
    assert got == expected and type(got) is int


@pytest.mark.parametrize("value", [0, -3, 10_001, 2.5, True, False, "5", None])
def test_check_detect_every_refuses_everything_else_naming_where(value):
    with pytest.raises(BundleBodyError, match=r"^--detect-every: must be a whole number from 1 to 10,000, got "):
        check_detect_every(value, where="--detect-every")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_check_detect_every_refuses_nan_and_infinity_naming_where(value):
    with pytest.raises(BundleBodyError, match="^BlazePose detect_every: must be a whole number"):
        check_detect_every(value, where="BlazePose detect_every")


def test_check_detect_every_accepts_a_numpy_integer():
    assert check_detect_every(np.int64(7)) == 7


@pytest.mark.parametrize(
    "width, height, fraction, overlap", [(1920, 1080, 0.6, 0.25), (768, 576, 0.35, 0.25), (994, 1768, 0.6, 0.5), (100, 100, 0.6, 0.0)]
)
def test_tiles_are_squares_inside_the_image_covering_it_with_the_overlap(width, height, fraction, overlap):
    tiles = tile_views(width, height, fraction, overlap)
    side = fraction * min(width, height)
    covered = np.zeros((height, width), bool)
    for t in tiles:
        assert t.w == pytest.approx(side) and t.h == pytest.approx(side)
        assert t.x0 >= 0 and t.y0 >= 0 and t.x0 + t.w <= width + 1e-9 and t.y0 + t.h <= height + 1e-9
        covered[int(t.y0): int(math.ceil(t.y0 + t.h)), int(t.x0): int(math.ceil(t.x0 + t.w))] = True
    assert covered.all()
    xs = sorted({t.x0 for t in tiles})
    ys = sorted({t.y0 for t in tiles})
    assert len(tiles) == len(xs) * len(ys)  # a grid
    for starts in (xs, ys):
        steps = np.diff(starts)
        assert np.all(steps <= side * (1 - overlap) + 1e-9)  # neighbours overlap by at least `overlap`
    assert len(tile_views(200, 200, 1.0, 0.25)) == 1  # a tile as large as the image: the image itself


# ----------------------------------------------------------------------------------------- Person


def _person(rng: np.random.Generator, score: float = 0.8) -> Person:
    lm = np.zeros((NUM_LANDMARKS, 5), np.float32)
    lm[:, 0] = rng.uniform(100, 500, NUM_LANDMARKS)
    lm[:, 1] = rng.uniform(50, 400, NUM_LANDMARKS)
    lm[:, 2] = rng.uniform(-50, 50, NUM_LANDMARKS)
    lm[:, 3] = rng.uniform(0, 1, NUM_LANDMARKS)
    lm[:, 4] = rng.uniform(0, 1, NUM_LANDMARKS)
    return Person(lm, score, 0.9, Roi(300.0, 200.0, 400.0, 0.1), np.zeros((NUM_LANDMARKS, 3), np.float32))


def test_coco17_takes_the_same_named_blazepose_landmarks_with_visibility_as_confidence():
    assert [BLAZEPOSE_NAMES[i] for i in BLAZEPOSE_TO_COCO17] == list(COCO17_NAMES)
    p = _person(np.random.default_rng(4))
    kp = p.coco17()
    assert kp.shape == (17, 3) and kp.dtype == np.float32
    for k, i in enumerate(BLAZEPOSE_TO_COCO17):
        np.testing.assert_array_equal(kp[k], p.landmarks[i, [0, 1, 3]])


def test_the_box_spans_the_body_landmarks_only_clipped_to_the_image():
    p = _person(np.random.default_rng(5), score=0.42)
    body = p.landmarks[:NUM_BODY_LANDMARKS, :2]
    p.landmarks[33:, :2] = [[5000.0, -3000.0]] * (NUM_LANDMARKS - NUM_BODY_LANDMARKS)  # auxiliary: not part of the box
    box = p.box(640, 480)
    np.testing.assert_allclose(box, [*body.min(0), *body.max(0), 0.42], rtol=1e-6)
    p.landmarks[3, :2] = [-20.0, 470.0]
    p.landmarks[30, :2] = [700.0, 10.0]
    np.testing.assert_allclose(p.box(640, 480), [0.0, 10.0, 640.0, 470.0, 0.42], rtol=1e-6)
    np.testing.assert_allclose(p.box(600, 300)[[2, 3]], [600.0, 300.0])


def test_the_next_frames_roi_follows_the_auxiliary_landmarks():
    p = _person(np.random.default_rng(6))
    p.landmarks[33, :2], p.landmarks[34, :2] = [320.0, 260.0], [320.0, 100.0]  # hips centre, 160 px below the top point
    roi = p.aux_roi()
    assert (roi.cx, roi.cy, roi.rotation) == (320.0, 260.0, 0.0) and roi.size == pytest.approx(2 * 160 * 1.25)


# --------------------------------------------------------------------------------- the detector


def test_bad_tile_options_are_refused_before_any_model_is_loaded():
    from bundlebody.video.blazepose import BlazePoseDetector

    missing = {"detector": "/nonexistent/d.tflite", "landmarks": "/nonexistent/l.tflite"}
    for kwargs, match in (({"tiles": [0.6, 1.0]}, r"tile fractions must be in \(0, 1\), got \[0.6, 1.0\]"),
                          ({"tiles": [0.0]}, "tile fractions"), ({"tile_overlap": 1.0}, r"tile_overlap must be in \[0, 1\), got 1.0"),
                          ({"tile_overlap": -0.1}, "tile_overlap")):  # fmt: skip
        with pytest.raises(BundleBodyError, match=match):
            BlazePoseDetector(model_files=missing, **kwargs)
    with pytest.raises(BundleBodyError, match="LiteRT cannot load the model"):
        BlazePoseDetector(model_files=missing)  # good options: only then are the files opened


@pytest.fixture(scope="module")
def detector():
    from bundlebody.video.blazepose import BlazePoseDetector
    from bundlebody.video.models import blazepose_model_files

    try:
        files = blazepose_model_files(download=False, quiet=True)
    except BundleBodyError as error:
        pytest.skip(f"BlazePose model files not in the cache: {error}")
    return BlazePoseDetector(model_files=files, workers=1)


def test_the_detector_views_are_the_frame_then_the_tiles(detector):
    views = detector.views(1920, 1080)
    assert (views[0].x0, views[0].y0, views[0].w, views[0].h) == (0.0, 0.0, 1920.0, 1080.0)
    assert views[1:] == tile_views(1920, 1080, 0.6, 0.25) and len(views) == 9
    assert len(detector.views(200, 120)) == 1 + len(tile_views(200, 120, 0.6, 0.25))


def test_the_detector_refuses_bad_frames_and_skips_impossible_rois_without_running(detector):
    with pytest.raises(BundleBodyError, match="^frame 3: BlazePose needs the frame's pixels"):
        detector.detect(None, 3)
    for bad in (np.zeros((40, 40), np.uint8), np.zeros((40, 40, 4), np.uint8), np.zeros((40, 40, 3), np.float32)):
        with pytest.raises(BundleBodyError, match=r"frames must be \(H, W, 3\) uint8 RGB arrays"):
            detector.detect_people(bad)
    frame = np.zeros((120, 160, 3), np.uint8)
    runs = detector.stats["landmark_runs"]
    for roi in (Roi(80.0, 60.0, 3.0, 0.0), Roi(80.0, 60.0, float("nan"), 0.0), Roi(80.0, 60.0, 100.0, math.radians(170))):
        assert detector.landmarks_in(frame, roi, 0.9) is None
    assert detector.stats["landmark_runs"] == runs  # none of these ran the landmark model
    assert detector.landmarks_in(frame, Roi(80.0, 60.0, 100.0, 0.0), 0.9) is None  # a black frame: nobody present
    assert detector.stats["landmark_runs"] == runs + 1


def test_a_candidate_framing_somebody_already_framed_is_set_apart():
    """One landmark pass per person: a candidate region whose square overlaps a known region by IoU > 0.5 (the
    same person found twice, by the detector and by following) is dropped; the rest are kept in order."""
    from bundlebody.video.blazepose import _apart

    known = [Roi(100.0, 100.0, 80.0, 0.0), Roi(400.0, 300.0, 120.0, 0.3)]
    same = (0.9, Roi(108.0, 96.0, 84.0, 0.2))  # IoU ~ 0.76 with the first
    beside = (0.8, Roi(150.0, 100.0, 80.0, 0.0))  # IoU 30 / 130 ~ 0.23: somebody next to them
    small_inside = (0.7, Roi(400.0, 300.0, 40.0, 0.0))  # IoU 1/9: a child in front, not the same region
    far = (0.6, Roi(900.0, 50.0, 60.0, 0.0))
    kept = _apart([same, beside, small_inside, far], known)
    assert kept == [beside, small_inside, far]
    assert _apart([same, far], []) == [same, far] and _apart([], known) == []
    # either side of the threshold: squares of side 2 shifted by 0.5 (IoU 0.6: dropped) and 0.8 (IoU 0.43: kept)
    unit = [Roi(0.0, 0.0, 2.0, 0.0)]
    assert _apart([(1.0, Roi(0.5, 0.0, 2.0, 0.0))], unit) == [] and len(_apart([(1.0, Roi(0.8, 0.0, 2.0, 0.0))], unit)) == 1
