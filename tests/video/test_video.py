"""bundlebody.video: decoding real videos, BlazePose on real frames, shortest-path tracking, detections files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.io.keypoints import KeypointSequence, read_keypoints
from bundlebody.video.decode import count_frames, iter_frames, probe, read_frame
from bundlebody.video.detect import (
    Detections,
    Detector,
    FileDetector,
    boxes_from_keypoints,
    detect_frames,
    detections_to_sequence,
    read_detections,
    write_detections,
)
from bundlebody.video.track import (
    Track,
    fill_skipped,
    keypoint_distances,
    nearest_tracked_frames,
    shortest_path_track,
    track_keypoints,
    track_people,
    candidate_detections,
    track_sequence,
)

VIDEOS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "videos"
P2S_SINGLE = VIDEOS / "pose2sim" / "Demo_SinglePerson" / "videos" / "cam01.mp4"
P2S_MULTI = VIDEOS / "pose2sim" / "Demo_MultiPerson" / "videos" / "cam01.mp4"
SPORTS2D = VIDEOS / "sports2d" / "demo.mp4"
VTEST = VIDEOS / "opencv" / "vtest.avi"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real test video not found at {path} (shared/data/videos)")
    return path


# ------------------------------------------------------------------------------------------ decoding


@pytest.mark.parametrize(
    "path, size, fps, frames, codec",
    [
        (P2S_MULTI, (1088, 1920), 60.0, 100, "h264"),
        (SPORTS2D, (1768, 994), 30.0, 230, "vp9"),
        (VTEST, (768, 576), 10.0, 795, "msmpeg4"),
    ],
    ids=["pose2sim", "sports2d", "vtest"],
)
def test_real_videos_size_fps_and_frame_count_by_decoding(path, size, fps, frames, codec):
    info = probe(need(path))
    assert (info.width, info.height) == size
    assert info.fps == pytest.approx(fps)
    assert info.codec == codec
    assert count_frames(path) == frames


def test_frames_are_rgb_uint8_and_a_range_is_exact():
    path = need(P2S_MULTI)
    head = list(iter_frames(path, 0, 13))
    part = list(iter_frames(path, 10, 13))
    assert len(head) == 13 and len(part) == 3
    for frame in part:
        assert frame.shape == (1920, 1088, 3) and frame.dtype == np.uint8
    for a, b in zip(head[10:], part):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(read_frame(path, 12), head[12])
    assert not np.array_equal(head[0], head[12])
    # a stop past the end just ends; an empty range yields nothing
    assert len(list(iter_frames(path, 98, 500))) == 2
    assert list(iter_frames(path, 5, 5)) == []
    with pytest.raises(BundleBodyError, match="past the end"):
        read_frame(path, 100)
    with pytest.raises(BundleBodyError, match="before start"):
        list(iter_frames(path, 5, 2))


def test_truncated_videos_raise_errors_naming_the_file(tmp_path):
    for source in (need(VTEST), need(P2S_MULTI), need(SPORTS2D)):
        data = source.read_bytes()
        cut = tmp_path / f"cut_{source.name}"
        cut.write_bytes(data[: len(data) // 2])
        with pytest.raises(BundleBodyError) as error:
            count_frames(cut)
        assert str(cut) in str(error.value)
        assert "truncated" in str(error.value)


def test_non_video_missing_and_folder_raise_errors_naming_the_path(tmp_path):
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n")
    empty = tmp_path / "empty.avi"
    empty.write_bytes(b"")
    for path in (text, empty):
        with pytest.raises(BundleBodyError, match="not a readable video file") as error:
            probe(path)
        assert str(path) in str(error.value)
        with pytest.raises(BundleBodyError, match=str(path)):
            list(iter_frames(path))
    with pytest.raises(BundleBodyError, match="not found"):
        count_frames(tmp_path / "missing.mp4")
    with pytest.raises(BundleBodyError, match="folder"):
        probe(tmp_path)
    image = tmp_path / "still.png"  # an image is a one-frame "video" to FFmpeg; it decodes
    from PIL import Image

    Image.new("RGB", (8, 6), (255, 0, 0)).save(image)
    assert count_frames(image) == 1


def test_display_rotation_is_applied(tmp_path):
    av = pytest.importorskip("av")
    path = tmp_path / "rotated.mp4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 32, "yuv420p"
        stream.set_display_rotation(90)
        image = np.zeros((32, 64, 3), np.uint8)
        image[:, :16] = 255  # white band on the left
        for _ in range(3):
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    info = probe(path)
    assert (info.width, info.height, info.rotation) == (32, 64, 90)
    frame = read_frame(path, 0)
    assert frame.shape == (64, 32, 3)
    assert frame[-8:, :, 0].mean() > 200 and frame[:40, :, 0].mean() < 40  # left band -> bottom (90 deg CCW)
    assert read_frame(path, 0, autorotate=False).shape == (32, 64, 3)


# ------------------------------------------------------------------------------------------ BlazePose pieces


def test_pose_detection_anchor_count_and_layout():
    from bundlebody.video.blazepose import pose_detection_anchors, ssd_anchors

    anchors = pose_detection_anchors()
    assert anchors.shape == (2254, 4)
    assert 28 * 28 * 2 + 14 * 14 * 2 + 7 * 7 * 6 == 2254
    np.testing.assert_allclose(anchors[0], [0.5 / 28, 0.5 / 28, 1, 1])
    np.testing.assert_allclose(anchors[1], anchors[0])  # two anchors per cell on the stride-8 layer
    np.testing.assert_allclose(anchors[1568], [0.5 / 14, 0.5 / 14, 1, 1])
    np.testing.assert_allclose(anchors[-1], [6.5 / 7, 6.5 / 7, 1, 1])
    assert np.all(anchors[-6:] == anchors[-1])  # the three stride-32 layers share one grid: 6 per cell
    # the classic SSD options without fixed sizes: 1 + interpolated anchors per layer, scale ratios
    free = ssd_anchors(fixed_anchor_size=False)
    assert free.shape == (2254, 4) and free[0, 2] == pytest.approx(0.1484375)


def test_decode_and_weighted_nms():
    from bundlebody.video.blazepose import decode_detections, pose_detection_anchors, weighted_nms

    anchors = pose_detection_anchors()
    raw = np.zeros((2254, 12), np.float32)
    logits = np.full(2254, -10.0, np.float32)
    i, j = 100, 101  # same cell: two overlapping detections
    logits[i], logits[j] = 3.0, 1.0
    raw[i, :4] = [2.24, 0.0, 44.8, 44.8]  # cx offset 0.01, w = h = 0.2 (relative to 224)
    raw[j, :4] = [4.48, 0.0, 44.8, 44.8]
    raw[i, 4:6] = [0.0, 22.4]  # keypoint 0 at anchor + (0, 0.1)
    raw[j, 4:6] = [0.0, 22.4]
    scores, boxes, kps = decode_detections(raw, logits, anchors, min_score=0.5)
    assert len(scores) == 2
    a = anchors[i]
    np.testing.assert_allclose(boxes[0], [a[0] + 0.01 - 0.1, a[1] - 0.1, a[0] + 0.01 + 0.1, a[1] + 0.1], atol=1e-6)
    np.testing.assert_allclose(kps[0, 0], [a[0], a[1] + 0.1], atol=1e-6)
    s, b, _ = weighted_nms(scores, boxes, kps)
    assert len(s) == 1 and s[0] == pytest.approx(1 / (1 + math.exp(-3)))
    w = np.array([1 / (1 + math.exp(-3)), 1 / (1 + math.exp(-1))])
    np.testing.assert_allclose(b[0, 0], (w * boxes[:, 0]).sum() / w.sum(), atol=1e-6)
    s, b, _ = weighted_nms(scores, boxes, kps, weighted=False)
    np.testing.assert_allclose(b[0], boxes[0])


def test_roi_alignment_rotation_and_projection():
    from bundlebody.video.blazepose import roi_from_alignment

    upright = roi_from_alignment(np.array([100.0, 200.0]), np.array([100.0, 120.0]))
    assert upright.rotation == pytest.approx(0.0)
    assert upright.size == pytest.approx(2 * 80 * 1.25)
    lying = roi_from_alignment(np.array([0.0, 0.0]), np.array([10.0, 0.0]))  # head to the right
    assert lying.rotation == pytest.approx(math.pi / 2)
    # the crop's "up" maps to the image's +x, and matrix() agrees with project()
    np.testing.assert_allclose(lying.project(np.array([0.5, 0.0])), [lying.size / 2, 0.0], atol=1e-9)
    m = lying.matrix(256)
    for uv in ([0.0, 0.0], [256.0, 0.0], [100.0, 30.0]):
        np.testing.assert_allclose(m[:, :2] @ uv + m[:, 2], lying.project(np.array(uv) / 256), atol=1e-9)


# ------------------------------------------------------------------------------------------ BlazePose on real frames


@pytest.fixture(scope="module")
def blazepose():
    from bundlebody.video.blazepose import BlazePoseDetector
    from bundlebody.video.models import blazepose_model_files

    try:
        blazepose_model_files(quiet=True)  # pip download once, then cached
    except BundleBodyError as error:
        pytest.skip(f"BlazePose model files unavailable: {error}")
    return BlazePoseDetector()


def _walker(detections: Detections) -> np.ndarray:
    """The largest person (the walking subject; the bystander is far smaller)."""
    boxes = detections.boxes
    return detections.keypoints[int(np.argmax((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])))]


def test_blazepose_finds_the_walking_person_in_pose2sim_frames(blazepose):
    path = need(P2S_SINGLE)
    assert isinstance(blazepose, Detector)
    for index in (0, 99):
        frame = read_frame(path, index)
        height, width = frame.shape[:2]
        found = blazepose.detect(frame, index)
        assert 1 <= len(found) <= 3
        kp = _walker(found)
        assert kp[:, 2].mean() > 0.7
        inside = (kp[:, 0] >= 0) & (kp[:, 0] < width) & (kp[:, 1] >= 0) & (kp[:, 1] < height)
        assert inside.all()
        hips_y, knees_y, ankles_y = kp[11:13, 1].mean(), kp[13:15, 1].mean(), kp[15:17, 1].mean()
        shoulders_y, nose_y = kp[5:7, 1].mean(), kp[0, 1]
        assert nose_y < hips_y and shoulders_y < hips_y < knees_y < ankles_y
        height_px = ankles_y - nose_y
        assert 500 < height_px < 1500  # a standing adult in a 1920 px tall frame
        box = found.boxes[np.argmax(found.boxes[:, 4])]
        assert 0 < box[4] <= 1 and box[0] < box[2] and box[1] < box[3]


# MediaPipe 0.10.21's own legacy pipeline (mp.solutions.pose, static_image_mode, model_complexity=1, no
# smoothing) on Pose2Sim Demo_SinglePerson cam01 frame 0: the 33 landmarks in pixels (run once, outside
# this project: mediapipe needs numpy < 2).
MEDIAPIPE_P2S_SINGLE_FRAME0 = [
    [509.3, 444.1], [512.5, 427.9], [513.9, 427.1], [515.3, 426.2], [505.2, 426.1], [501.2, 424.0], [496.6, 421.8],
    [505.1, 422.4], [472.2, 417.1], [505.4, 457.7], [494.7, 457.1], [515.8, 512.6], [370.4, 492.0], [531.5, 624.3],
    [295.5, 604.7], [545.7, 728.2], [265.8, 732.0], [544.5, 764.3], [256.7, 765.5], [540.3, 764.8], [269.8, 765.8],
    [536.3, 755.9], [278.2, 755.4], [458.8, 739.3], [376.7, 730.0], [453.8, 917.3], [366.8, 906.5], [417.3, 1084.8],
    [330.0, 1012.9], [402.2, 1105.1], [326.1, 1026.4], [435.4, 1153.6], [336.3, 1070.3],
]  # fmt: skip


def test_blazepose_agrees_with_mediapipes_own_pipeline(blazepose):
    from bundlebody.video.blazepose import BlazePoseDetector

    frame = read_frame(need(P2S_SINGLE), 0)
    people = BlazePoseDetector(tiles=False).detect_people(frame)  # MediaPipe's view: the full frame only
    reference = np.array(MEDIAPIPE_P2S_SINGLE_FRAME0)
    errors = [np.linalg.norm(p.landmarks[:33, :2] - reference, axis=1) for p in people]
    best = min(errors, key=lambda e: e.mean())
    # measured: 6.5 px mean, 16 px max for a person ~700 px tall (resampling details differ)
    assert best.mean() < 10.0 and best.max() < 30.0


def test_tiles_find_the_small_bystander(blazepose):
    from bundlebody.video.blazepose import BlazePoseDetector

    frame = read_frame(need(P2S_MULTI), 30)
    full_only = BlazePoseDetector(tiles=False, model_files=None)
    few = len(full_only.detect(frame, 30))
    many = len(blazepose.detect(frame, 30))
    assert many >= 3 and many > few


# ------------------------------------------------------------------------------------------ detections files


def _person(x: float, y: float, conf: float = 0.9, spread: float = 30.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kp = np.zeros((17, 3))
    kp[:, 0] = x + rng.uniform(-spread, spread, 17)
    kp[:, 1] = y + rng.uniform(-2 * spread, 2 * spread, 17)
    kp[:, 2] = conf
    return kp


def test_detections_round_trip_through_npz_and_json(tmp_path):
    frames = [
        Detections(boxes_from_keypoints(np.stack([_person(100, 200), _person(400, 220, seed=1)]), [0.9, 0.7]),
                   np.stack([_person(100, 200), _person(400, 220, seed=1)])),
        Detections.empty(),
        Detections(boxes_from_keypoints(_person(120, 210)[None], [0.8]), _person(120, 210)[None]),
    ]  # fmt: skip
    seq = detections_to_sequence(frames, image_size=(640, 480), fps=25.0, source="clip.mp4")
    assert seq.num_frames == 3 and list(seq.people) == [2, 0, 1]
    for name in ("d.npz", "d.json"):
        path = write_detections(tmp_path / name, seq)
        back, back_seq = read_detections(path)
        assert back_seq.fps == 25.0 and list(back_seq.image_size) == [640, 480]
        assert [len(d) for d in back] == [2, 0, 1]
        for a, b in zip(frames, back):
            np.testing.assert_array_equal(a.keypoints, b.keypoints)
            np.testing.assert_allclose(a.boxes, b.boxes)
    replay = FileDetector(tmp_path / "d.npz")
    got = detect_frames([None] * 4, replay)
    assert [len(d) for d in got] == [2, 0, 1, 0]


def test_detections_from_coco_results_and_openpose(tmp_path):
    coco = tmp_path / "results.json"
    kp = _person(50, 60)
    coco.write_text(json.dumps([
        {"image_id": 0, "category_id": 1, "keypoints": kp.reshape(-1).tolist(), "score": 0.75},
        {"image_id": 2, "category_id": 1, "keypoints": kp.reshape(-1).tolist(), "score": 0.5},
    ]))  # fmt: skip
    frames, _ = read_detections(coco)
    assert [len(d) for d in frames] == [1, 0, 1]
    np.testing.assert_allclose(frames[0].keypoints[0], kp, atol=1e-4)
    assert frames[0].scores[0] == pytest.approx(0.75)
    np.testing.assert_allclose(frames[0].boxes[0, :4], [kp[:, 0].min(), kp[:, 1].min(), kp[:, 0].max(), kp[:, 1].max()], atol=1e-4)
    folder = tmp_path / "openpose"
    folder.mkdir()
    body25 = np.zeros((25, 3))
    body25[0] = [10, 20, 0.9]
    (folder / "v_000000000000_keypoints.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": body25.reshape(-1).tolist()}]}))
    frames, _ = read_detections(folder)
    assert len(frames) == 1 and frames[0].keypoints[0, 0].tolist() == pytest.approx([10, 20, 0.9])


def test_cli_detect_writes_a_detections_file(tmp_path, blazepose):
    from typer.testing import CliRunner

    from bundlebody.cli import app

    out = tmp_path / "detections.npz"
    result = CliRunner().invoke(app, ["detect", str(need(P2S_SINGLE)), "--out", str(out), "--start", "10", "--stop", "12", "--quiet"])
    assert result.exit_code == 0, result.output
    seq = read_keypoints(out)
    assert seq.num_frames == 2 and seq.fps == 60.0 and list(seq.image_size) == [1080, 1920]
    assert seq.people.min() >= 1
    bad = tmp_path / "bad.mp4"
    bad.write_text("nope")
    result = CliRunner().invoke(app, ["detect", str(bad), "--out", str(out)])
    assert result.exit_code == 2 and str(bad) in result.output


# ------------------------------------------------------------------------------------------ tracking


def _walkers(T: int = 30, missing: int = 10, distractor: int = 12, seed: int = 0) -> tuple[KeypointSequence, dict]:
    """Two people walking towards each other's side, A missing in one frame, a one-frame distractor, the
    slots shuffled every frame. Returns the sequence and, per person, the true slot per frame."""
    rng = np.random.default_rng(seed)
    shape = rng.uniform(-40, 40, (17, 2))
    truth = {"A": np.full(T, -1), "B": np.full(T, -1)}
    frames = []
    for t in range(T):
        people = []
        if t != missing:
            people.append(("A", np.c_[shape + [100 + 6 * t, 200] + rng.normal(0, 2, (17, 2)), np.full(17, 0.9)]))
        people.append(("B", np.c_[shape + [600 - 5 * t, 260] + rng.normal(0, 2, (17, 2)), np.full(17, 0.8)]))
        if t == distractor:
            people.append(("D", np.c_[rng.uniform(0, 700, (17, 2)), np.full(17, 0.6)]))
        order = rng.permutation(len(people))
        frame = []
        for slot, k in enumerate(order):
            name, kp = people[k]
            if name in truth:
                truth[name][t] = slot
            frame.append((kp, 0.9))
        frames.append(frame)
    return KeypointSequence.from_frames(frames, image_size=(800, 600), fps=30.0), truth


def test_tracking_recovers_two_people_through_a_missing_frame_and_a_distractor():
    seq, truth = _walkers()
    tracks = track_people(seq, min_length=5)
    assert len(tracks) == 2
    got = sorted((t.indices.tolist() for t in tracks), key=lambda ix: ix[10] >= 0)
    assert got[0] == truth["A"].tolist()  # A: skipped at frame 10
    assert got[1] == truth["B"].tolist()
    a = tracks[[t.length for t in tracks].index(29)]
    assert a.indices[10] == -1 and a.first == 0 and a.last == 29
    # the cost is the sum of step MSEs plus one skip of 100 px -> 100^2 px^2, in reference px (450 / 800 per image px)
    steps = [
        keypoint_distances(seq.keypoints[s, [a.indices[s]]], seq.keypoints[t, [a.indices[t]]])[0, 0]
        for s, t in zip(a.frames[:-1], a.frames[1:])
    ]
    assert a.cost == pytest.approx(sum(steps) * (450 / 800) ** 2 + 100.0**2)
    # tracks never share a detection
    for t in range(seq.num_frames):
        used = [tr.indices[t] for tr in tracks if tr.indices[t] >= 0]
        assert len(used) == len(set(used))


def test_tracking_skip_penalty_bounds_and_gate():
    seq, _ = _walkers()
    best = shortest_path_track(seq)
    assert isinstance(best, Track) and best.num_frames == 30
    # no skips allowed inside a track: A is cut at its missing frame, B stays whole
    tracks = track_people(seq, max_skip=0, min_length=5)
    assert [t.length for t in tracks][:1] == [30]
    assert all(t.length <= 19 for t in tracks[1:])
    # a tiny skip penalty makes skipping cheaper than any noisy step: the best path is one detection
    assert shortest_path_track(seq, skip_cost_px=0.5).length == 1
    assert track_people(seq, skip_cost_px=0.5, min_length=2) == []
    # A leaves at frame 15 and C appears far away: without a gate the track jumps; with one it does not
    frames = []
    shape = np.random.default_rng(1).uniform(-40, 40, (17, 2))
    for t in range(60):
        x, y = (100 + 5 * t, 200) if t < 30 else (500, 230 + t)  # a 257 px jump at frame 30
        frames.append([(np.c_[shape + [x, y], np.full(17, 0.9)], 0.9)])
    jumpy = KeypointSequence.from_frames(frames)  # no image size: costs in image px
    assert shortest_path_track(jumpy).length == 60  # 257^2 px^2 is cheaper than 30 skips of 100^2
    gated = track_people(jumpy, max_step_px=150.0, min_length=5)
    assert sorted((t.first, t.last) for t in gated) == [(0, 29), (30, 59)]
    with pytest.raises(BundleBodyError, match="skip_cost_px"):
        track_people(seq, skip_cost_px=-1)


def test_skipped_frames_are_filled_from_the_nearest_tracked_frame():
    track = Track(np.array([-1, -1, 3, -1, -1, -1, 0, -1, 2, -1]), 0.0)
    np.testing.assert_array_equal(nearest_tracked_frames(track), [2, 2, 2, 2, 2, 6, 6, 6, 8, 8])  # ties: earlier
    values = np.arange(10)[:, None] * np.ones((1, 3))
    np.testing.assert_array_equal(fill_skipped(values, track)[:, 0], [2, 2, 2, 2, 2, 6, 6, 6, 8, 8])
    assert (nearest_tracked_frames(Track(np.full(4, -1), 0.0)) == -1).all()
    with pytest.raises(BundleBodyError):
        fill_skipped(values[:4], Track(np.full(4, -1), 0.0))

    seq, _ = _walkers()
    a = next(t for t in track_people(seq, min_length=5) if t.indices[10] == -1)
    kp = track_keypoints(seq, a)
    assert kp.shape == (30, 17, 3) and (kp[10] == 0).all() and (kp[11, :, 2] > 0).all()
    one = track_sequence(seq, a)
    assert one.max_people == 1 and one.people.tolist() == [int(i >= 0) for i in a.indices]
    np.testing.assert_array_equal(one.best_person(), kp)


# ------------------------------------------------------------------------------------------ model files


def test_model_files_are_checked_and_failures_say_what_to_do(tmp_path, monkeypatch):
    import zipfile

    from bundlebody.video import models

    monkeypatch.setenv("BUNDLEBODY_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("BUNDLEBODY_BLAZEPOSE_DIR", raising=False)
    monkeypatch.delenv("BUNDLEBODY_MEDIAPIPE_WHEEL", raising=False)
    assert not models.blazepose_models_ready()
    with pytest.raises(BundleBodyError, match="not in the cache yet"):
        models.blazepose_model_files(download=False)

    # a wheel without the files, and one with wrong bytes
    empty = tmp_path / "mediapipe-0.10.21-empty.whl"
    with zipfile.ZipFile(empty, "w") as z:
        z.writestr("mediapipe/__init__.py", "")
    monkeypatch.setenv("BUNDLEBODY_MEDIAPIPE_WHEEL", str(empty))
    with pytest.raises(BundleBodyError, match="has no mediapipe/modules/pose_detection"):
        models.blazepose_model_files()
    wrong = tmp_path / "mediapipe-0.10.21-wrong.whl"
    with zipfile.ZipFile(wrong, "w") as z:
        z.writestr(models.POSE_DETECTION.member, b"x" * 10)
        z.writestr(models.POSE_LANDMARK_FULL.member, b"y" * 10)
    monkeypatch.setenv("BUNDLEBODY_MEDIAPIPE_WHEEL", str(wrong))
    with pytest.raises(BundleBodyError, match="sha256"):
        models.blazepose_model_files()
    monkeypatch.delenv("BUNDLEBODY_MEDIAPIPE_WHEEL")

    # pip failing (no network, no pip): the error says how to fix it
    class Done:
        returncode, stdout, stderr = 1, "", "ERROR: Could not find a version that satisfies the requirement"

    monkeypatch.setattr(models.subprocess, "run", lambda *a, **k: Done())
    with pytest.raises(BundleBodyError, match="BUNDLEBODY_MEDIAPIPE_WHEEL"):
        models.blazepose_model_files(quiet=True)
    assert not any((tmp_path / "cache" / "models").glob(".mediapipe-wheel-*"))  # temporary folder removed

    monkeypatch.setenv("BUNDLEBODY_BLAZEPOSE_DIR", str(tmp_path))
    with pytest.raises(BundleBodyError, match="missing pose_detection.tflite"):
        models.blazepose_model_files()


def test_candidates_exclude_detections_other_tracks_claim():
    """The inner min of a track sees its own and unclaimed detections, never another track's: in A's missing
    frame only B (claimed by B's track) and nothing else is there, so A's frame 10 has no candidate at all."""
    seq, truth = _walkers()
    tracks = track_people(seq, min_length=5)
    a = next(n for n, t in enumerate(tracks) if t.indices[10] == -1)
    b = 1 - a
    cand = candidate_detections(seq, tracks, a)
    assert cand.shape == seq.keypoints.shape and cand.dtype == np.float32
    for t in range(seq.num_frames):
        conf = cand[t, :, :, 2].max(-1)
        if t != 10:
            assert conf[truth["A"][t]] > 0  # its own detection stays, unchanged
            np.testing.assert_array_equal(cand[t, truth["A"][t]], seq.keypoints[t, truth["A"][t]])
        assert conf[truth["B"][t]] == 0  # B's is never offered to A
    assert (cand[10, :, :, 2] == 0).all()
    # the distractor (frame 12) is claimed by nobody and stays a candidate for both
    d = [p for p in range(int(seq.people[12])) if p not in (truth["A"][12], truth["B"][12])]
    assert len(d) == 1 and cand[12, d[0], :, 2].max() > 0
    assert candidate_detections(seq, tracks, b)[12, d[0], :, 2].max() > 0
    with pytest.raises(BundleBodyError, match="track 2 of 2"):
        candidate_detections(seq, tracks, 2)
