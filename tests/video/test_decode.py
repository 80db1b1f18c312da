"""``video.decode`` beyond ``tests/video/test_video.py`` (real videos' size, rate, count, exact ranges, rotation by
90 degrees), ``test_decode_hostile.py`` (tiny, corrupt, non-regular files) and ``test_workers.py``
(``prefetched``): lossless round trips (frames written with the PNG codec come back bit for bit, ranges and
threads included), the header fields ``probe`` reports and ``VideoInfo.estimated_frames``, a truncated
file yielding its intact frames before the error, a file without a video stream, rotations of 180 and
270 degrees, bad frame ranges refused with messages naming the file, and (``shared_data``) the header frame
counts and durations of real videos and exact threaded decoding of a real H.264 file."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.video.decode import VideoInfo, count_frames, iter_frames, probe, read_frame

FPS = 12


def _frames(n: int, height: int = 32, width: int = 48) -> list[np.ndarray]:
    return [np.random.default_rng(i).integers(0, 256, (height, width, 3), dtype=np.uint8) for i in range(n)]


def _write(path: Path, frames: list[np.ndarray], codec: str = "png", pix_fmt: str = "rgb24", rotation: int | None = None) -> Path:
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=FPS)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = pix_fmt
        if rotation is not None:
            stream.set_display_rotation(rotation)
        for image in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.fixture(scope="module")
def lossless(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    """Nine frames of noise in a PNG-coded AVI: decoding gives back exactly these pixels."""
    frames = _frames(9)
    return _write(tmp_path_factory.mktemp("video") / "noise.avi", frames), frames


def test_lossless_video_decodes_to_the_written_pixels(lossless):
    path, frames = lossless
    got = list(iter_frames(path))
    assert len(got) == len(frames) == count_frames(path)
    for written, decoded in zip(frames, got):
        assert decoded.dtype == np.uint8 and decoded.shape == (32, 48, 3)
        np.testing.assert_array_equal(decoded, written)


def test_ranges_and_single_frames_are_exact(lossless):
    path, frames = lossless
    for start, stop in ((0, 1), (3, 7), (8, 9), (5, None), (7, 100)):
        got = list(iter_frames(path, start, stop))
        expected = frames[start:stop]
        assert len(got) == len(expected), (start, stop)
        for a, b in zip(got, expected):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(read_frame(path, np.int64(4)), frames[4])  # numpy integers are indices too
    assert list(iter_frames(path, np.int32(2), np.int32(2))) == []
    with pytest.raises(BundleBodyError, match="frame 9 is past the end"):
        read_frame(path, 9)


def test_threaded_decoding_gives_the_same_frames(lossless):
    path, frames = lossless
    for a, b in zip(iter_frames(path, 2, threads=True), frames[2:], strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "start, stop, message",
    [(-1, None, r"start must be a frame index >= 0, got -1"), (True, None, r"start must be a frame index >= 0, got True"),
     (1.5, None, r"start must be a frame index >= 0, got 1\.5"), (0, -2, r"stop must be a frame index >= 0 or None, got -2"),
     (0, 2.0, r"stop must be a frame index >= 0 or None, got 2\.0"), (4, 3, r"stop \(3\) is before start \(4\)")],
)  # fmt: skip
def test_bad_ranges_are_refused_naming_the_file(lossless, start, stop, message):
    path, _ = lossless
    with pytest.raises(BundleBodyError, match=message) as info:
        next(iter_frames(path, start, stop))
    assert str(path) in str(info.value)


def test_probe_reports_the_header(lossless, tmp_path):
    path, frames = lossless
    info = probe(path)
    assert (info.width, info.height, info.codec, info.rotation) == (48, 32, "png", 0)
    assert info.fps == pytest.approx(FPS) and info.declared_frames == len(frames)
    assert info.duration_s == pytest.approx(len(frames) / FPS, rel=1e-6)
    assert info.estimated_frames == len(frames) and info.path == path
    # Matroska declares no frame count: the estimate comes from duration x fps, and is still right here
    mkv = probe(_write(tmp_path / "noise.mkv", frames, codec="ffv1", pix_fmt="bgr0"))
    assert mkv.declared_frames is None and mkv.codec == "ffv1"
    assert mkv.estimated_frames == len(frames) == count_frames(tmp_path / "noise.mkv")


def test_estimated_frames_prefers_the_header_then_duration_times_fps():
    def info(**kw) -> VideoInfo:
        return VideoInfo(Path("v.mp4"), 64, 48, **{"fps": 25.0, "codec": "h264", "declared_frames": None, "duration_s": None, **kw})

    assert info(declared_frames=444, duration_s=2.72).estimated_frames == 444  # the header, right or wrong
    assert info(duration_s=2.72).estimated_frames == 68
    assert info(duration_s=2.0, fps=None).estimated_frames is None
    assert info(fps=30.0).estimated_frames is None


def test_a_truncated_file_yields_its_intact_frames_then_fails(lossless, tmp_path):
    path, frames = lossless
    data = path.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    got = []
    with pytest.raises(BundleBodyError, match=r"(truncated|corrupt)") as info:
        for frame in iter_frames(cut):
            got.append(frame)
    assert str(cut) in str(info.value)
    assert 0 < len(got) < len(frames)
    for a, b in zip(got, frames):
        np.testing.assert_array_equal(a, b)  # what came before the cut is intact
    assert f"after {len(got)} frame(s)" in str(info.value) or "truncated" in str(info.value)
    with pytest.raises(BundleBodyError, match=str(cut)):
        count_frames(cut)


def test_a_file_without_a_video_stream_is_refused(tmp_path):
    path = tmp_path / "sound.wav"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("pcm_s16le", rate=8000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 800), np.int16), format="s16", layout="mono")
        frame.sample_rate = 8000
        for packet in stream.encode(frame):
            container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    for read in (probe, count_frames, lambda p: list(iter_frames(p))):
        with pytest.raises(BundleBodyError, match="the file has no video stream") as info:
            read(path)
        assert str(path) in str(info.value)


@pytest.mark.parametrize("rotation, size", [(180, (48, 32)), (270, (32, 48)), (90, (32, 48))])
def test_display_rotations_turn_the_frames_as_a_player_does(tmp_path, rotation, size):
    frames = _frames(2)
    path = _write(tmp_path / f"turned{rotation}.mov", frames, rotation=rotation)
    info = probe(path)
    assert info.rotation == rotation and (info.width, info.height) == size
    assert (probe(path, autorotate=False).width, probe(path, autorotate=False).height) == (48, 32)
    turned = read_frame(path, 1)
    assert turned.shape == (size[1], size[0], 3)
    np.testing.assert_array_equal(turned, np.rot90(frames[1], k=rotation // 90))  # counter-clockwise
    np.testing.assert_array_equal(read_frame(path, 1, autorotate=False), frames[1])


@pytest.mark.parametrize(
    "relative, frames, fps",
    [("pose2sim/Demo_MultiPerson/videos/cam01.mp4", 100, 60.0), ("opencv/vtest.avi", 795, 10.0)],
    ids=["h264", "msmpeg4"],
)
def test_real_videos_declare_their_frame_count_and_duration(shared_data, relative, frames, fps):
    path = shared_data / "videos" / relative
    if not path.is_file():
        pytest.skip(f"{path} not in the shared data")
    info = probe(path)
    assert info.declared_frames == frames and info.estimated_frames == frames
    assert info.duration_s == pytest.approx(frames / fps, rel=1e-3)


def test_threaded_decoding_of_a_real_h264_video_is_exact(shared_data):
    path = shared_data / "videos" / "pose2sim" / "Demo_MultiPerson" / "videos" / "cam01.mp4"
    if not path.is_file():
        pytest.skip(f"{path} not in the shared data")
    for a, b in zip(iter_frames(path, 0, 6, threads=True), iter_frames(path, 0, 6), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("rotation", [0, 90])
def test_frames_scaled_while_decoded_match_a_resize_of_the_full_frame(tmp_path, rotation):
    """``iter_frames(size=...)`` gives the displayed frame at that size (a rotated file's sides swapped as it is
    displayed), within a few grey levels of decoding at full size and resizing bilinearly."""
    from PIL import Image

    g = np.random.default_rng(3)
    smooth = [np.repeat(np.repeat(g.integers(0, 255, size=(8, 12, 3), dtype=np.uint8), 8, 0), 8, 1) for _ in range(2)]
    path = _write(tmp_path / f"s{rotation}.mov", smooth, rotation=rotation if rotation else None)
    full = list(iter_frames(path))
    shown = (full[0].shape[1] // 2, full[0].shape[0] // 2)  # (width, height) as displayed
    small = list(iter_frames(path, size=shown))
    assert len(small) == 2 and small[0].shape == (shown[1], shown[0], 3)
    for a, b in zip(full, small):
        expected = np.asarray(Image.fromarray(a).resize(shown, Image.BILINEAR)).astype(int)
        assert np.abs(expected - b).mean() < 4.0
