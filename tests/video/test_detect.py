"""``bundlebody.video.detect`` beyond tests/video/test_video.py (which round-trips a detections file and runs
BlazePose on single frames): backends by name and their refusals, ``FileDetector``'s offset, ``detect_frames``'
reset and progress, ``detect_video`` on a real shared video (the frames it passes are video frames
``start..stop``, with the stream's size and fps; an empty range is refused; BlazePose through it on two
frames), and the detections-file refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.video.decode import probe, read_frame
from bundlebody.video.detect import (
    BACKENDS,
    Detections,
    Detector,
    FileDetector,
    boxes_from_keypoints,
    detect_frames,
    detect_video,
    detections_to_sequence,
    make_detector,
    read_detections,
    sequence_to_detections,
    write_detections,
)


@pytest.fixture(scope="module")
def video(shared_data) -> Path:
    path = shared_data / "videos" / "pose2sim" / "Demo_SinglePerson" / "videos" / "cam01.mp4"
    if not path.exists():
        pytest.skip(f"no real test video at {path}")
    return path


class BrightestPixel:
    """A real (if simple) detector: one 'person' whose 17 keypoints sit on the frame's brightest pixel, with
    the frame's mean brightness / 255 as confidence. Counts its resets."""

    name = "brightest"

    def __init__(self) -> None:
        self.resets = 0
        self.indices: list[int] = []

    def reset(self) -> None:
        self.resets += 1
        self.indices = []

    def detect(self, frame: np.ndarray, index: int) -> Detections:
        self.indices.append(int(index))
        return Detections(boxes_from_keypoints(_brightest(frame)[None], [0.9]), _brightest(frame)[None])


def _brightest(frame: np.ndarray) -> np.ndarray:
    grey = frame.astype(np.float64).sum(-1)
    y, x = np.unravel_index(int(np.argmax(grey)), grey.shape)
    kp = np.zeros((17, 3))
    kp[:, 0], kp[:, 1], kp[:, 2] = x, y, frame.mean() / 255.0
    return kp


def _person(x: float, y: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kp = np.zeros((17, 3))
    kp[:, 0] = x + rng.uniform(-30, 30, 17)
    kp[:, 1] = y + rng.uniform(-60, 60, 17)
    kp[:, 2] = 0.8
    return kp


def _file(tmp_path: Path, frames: int = 6, name: str = "d.npz") -> Path:
    """A detections file: frame t holds t % 3 people."""
    per_frame = []
    for t in range(frames):
        kp = np.stack([_person(100 + 10 * t + 200 * p, 300, seed=t * 3 + p) for p in range(t % 3)]) if t % 3 else np.zeros((0, 17, 3))
        per_frame.append(Detections(boxes_from_keypoints(kp, np.full(len(kp), 0.7)), kp))
    return write_detections(tmp_path / name, detections_to_sequence(per_frame, image_size=(640, 480), fps=30.0))


# --------------------------------------------------------------------------------------------- backends


@pytest.mark.parametrize("name", ["openpose", "BlazePose", "file", ""])
def test_an_unknown_backend_is_refused_naming_the_option_and_the_choices(name):
    with pytest.raises(BundleBodyError, match=rf"^--backend: unknown detector backend {name!r} \(have: blazepose, yolo, file:PATH\)"):
        make_detector(name)
    assert BACKENDS == ("blazepose", "yolo")


def test_a_file_backend_replays_the_file_with_its_offset(tmp_path):
    path = _file(tmp_path)
    detector = make_detector(f"file:{path}", offset=10)
    assert isinstance(detector, FileDetector) and isinstance(detector, Detector)
    assert detector.path == path and len(detector) == 6 and detector.sequence.fps == 30.0
    counts = [len(detector.detect(None, i)) for i in range(8, 18)]
    assert counts == [0, 0, 0, 1, 2, 0, 1, 2, 0, 0]  # frames 10..15 are the file's 0..5; nobody before or after
    np.testing.assert_array_equal(detector.detect(None, 14).keypoints, FileDetector(path).detect(None, 4).keypoints)


def test_a_file_backend_of_a_missing_or_unsupported_file_names_it(tmp_path):
    with pytest.raises(BundleBodyError, match=r"nothing\.npz: no such file or folder"):
        make_detector(f"file:{tmp_path / 'nothing.npz'}")
    text = tmp_path / "d.csv"
    text.write_text("x,y\n")
    with pytest.raises(BundleBodyError, match=r"d\.csv: .*unknown keypoint file type '\.csv'"):
        FileDetector(text)


# ---------------------------------------------------------------------------------------- detect_frames


def test_detect_frames_resets_first_and_reports_every_frame_with_its_index():
    frames = [np.full((4, 6, 3), v, np.uint8) for v in (10, 200, 30)]
    frames[1][2, 5] = 255
    detector = BrightestPixel()
    detector.indices = [99]  # left over from an earlier run: reset must clear it
    seen = []
    found = detect_frames(frames, detector, first_index=40, progress=lambda i, d: seen.append((i, len(d))))
    assert detector.resets == 1 and detector.indices == [40, 41, 42]
    assert seen == [(40, 1), (41, 1), (42, 1)]
    np.testing.assert_allclose(found[1].keypoints[0, 0], [5.0, 2.0, frames[1].mean() / 255], rtol=1e-6)


# ----------------------------------------------------------------------------------------- detect_video


def test_detect_video_passes_video_frames_start_to_stop(video):
    info = probe(video)
    detector = BrightestPixel()
    seq = detect_video(video, detector, start=3, stop=6)
    assert detector.indices == [3, 4, 5] and seq.num_frames == 3
    assert tuple(seq.image_size) == (info.width, info.height) and seq.fps == info.fps and seq.source == str(video)
    for t, index in enumerate((3, 4, 5)):
        np.testing.assert_allclose(seq.keypoints[t, 0], _brightest(read_frame(video, index)), rtol=1e-5, atol=1e-4)
    assert list(seq.people) == [1, 1, 1] and np.allclose(seq.scores[:, 0], 0.9)


def test_detect_video_with_a_detections_file_is_aligned_on_video_frames(video, tmp_path):
    path = _file(tmp_path, frames=8)
    seq = detect_video(video, FileDetector(path), start=2, stop=6)
    assert list(seq.people) == [2, 0, 1, 2]  # the file's frames 2..5
    np.testing.assert_array_equal(seq.keypoints[3, :2], read_detections(path)[1].keypoints[5, :2])


def test_an_empty_frame_range_is_refused_naming_the_video(video):
    with pytest.raises(BundleBodyError, match=rf"{video.name}: no frames in the range start=500, stop=None"):
        detect_video(video, BrightestPixel(), start=500)
    with pytest.raises(BundleBodyError, match=r"no frames in the range start=4, stop=4"):
        detect_video(video, BrightestPixel(), start=4, stop=4)


def test_blazepose_through_detect_video_matches_its_own_detect_on_the_first_frame(video):
    """The default backend on two real frames: detect_video's frame 0 is a fresh detector's view of video frame 10."""
    from bundlebody.video.models import blazepose_model_files

    try:
        blazepose_model_files(quiet=True)
    except BundleBodyError as error:
        pytest.skip(f"BlazePose model files unavailable: {error}")
    seq = detect_video(video, make_detector("blazepose", workers=1), start=10, stop=12)
    assert seq.num_frames == 2 and seq.people.min() >= 1 and seq.fps == 60.0
    fresh = make_detector("blazepose", workers=1).detect(read_frame(video, 10), 10)
    n = int(seq.people[0])
    assert n == len(fresh)
    np.testing.assert_allclose(seq.keypoints[0, :n], fresh.keypoints, atol=1e-3)
    np.testing.assert_allclose(seq.scores[0, :n], fresh.scores, atol=1e-6)


# ------------------------------------------------------------------------------------- detections files


def test_sequence_and_detections_convert_both_ways(tmp_path):
    seq = read_detections(_file(tmp_path))[1]
    frames = sequence_to_detections(seq)
    assert [len(d) for d in frames] == list(seq.people) == [0, 1, 2, 0, 1, 2]
    back = detections_to_sequence(frames, image_size=(640, 480), fps=30.0)
    np.testing.assert_array_equal(back.keypoints, seq.keypoints)
    np.testing.assert_array_equal(back.scores, seq.scores)  # the person score travels as the box score
    for d in frames:  # boxes are the extent of the confident keypoints
        for p in range(len(d)):
            kp = d.keypoints[p]
            np.testing.assert_allclose(d.boxes[p, :4], [kp[:, 0].min(), kp[:, 1].min(), kp[:, 0].max(), kp[:, 1].max()], atol=1e-4)


@pytest.mark.parametrize("name", ["d.csv", "d.npz.tmp", "d"])
def test_detections_are_written_only_as_npz_or_json(tmp_path, name):
    seq = read_detections(_file(tmp_path))[1]
    with pytest.raises(BundleBodyError, match="keypoint files must end in .npz or .json"):
        write_detections(tmp_path / "out" / name, seq)
    assert not (tmp_path / "out").exists()


def test_writing_detections_over_a_file_replaces_it_and_leaves_no_temporary(tmp_path):
    first = _file(tmp_path, frames=3, name="same.json")
    second = _file(tmp_path, frames=5, name="same.json")
    assert first == second and read_detections(second)[1].num_frames == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["same.json"]
    assert json.loads(second.read_text())["format"] == "bundlebody-keypoints"


def test_a_single_openpose_frame_is_refused_with_what_to_pass_instead(tmp_path):
    frame = tmp_path / "v_000000000000_keypoints.json"
    frame.write_text(json.dumps({"people": []}))
    with pytest.raises(BundleBodyError, match=r"keypoints\.json: .*pass the folder holding all the \*_keypoints\.json files"):
        read_detections(frame)
    assert len(read_detections(tmp_path)[0]) == 1  # the folder is the OpenPose input
