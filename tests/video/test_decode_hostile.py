"""Hostile video inputs (issue 14): a 1x1 px video, corrupt and truncated files, a non-video, a FIFO -> one-line
BundleBodyError from ``probe``, before any command writes anything."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import av
import numpy as np
import pytest
from typer.testing import CliRunner

from bundlebody.cli import app
from bundlebody.errors import BundleBodyError
from bundlebody.video.decode import MIN_VIDEO_SIDE, probe

runner = CliRunner()


def _video(path: Path, side: int, frames: int = 4) -> Path:
    container = av.open(str(path), "w")
    stream = container.add_stream("mpeg4", rate=10)
    stream.width = stream.height = side
    stream.pix_fmt = "yuv420p"
    for _ in range(frames):
        frame = av.VideoFrame.from_ndarray(np.full((side, side, 3), 120, np.uint8), format="rgb24")
        for packet in stream.encode(frame):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    return path


@pytest.fixture(scope="module")
def demo_bytes() -> bytes:
    return resources.files("bundlebody.demo_data").joinpath("pose2sim_single_cam01.mp4").read_bytes()


def _probe_error(path, *fragments) -> str:
    with pytest.raises(BundleBodyError) as info:
        probe(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message, message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return message


def test_one_pixel_video(tmp_path):
    _probe_error(_video(tmp_path / "dot.avi", 1), "1 x 1 px", f"at least {MIN_VIDEO_SIDE}")
    assert probe(_video(tmp_path / "small.avi", MIN_VIDEO_SIDE)).width == MIN_VIDEO_SIDE


def test_truncated_and_corrupt_videos(tmp_path, demo_bytes):
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(demo_bytes[: len(demo_bytes) // 3])
    _probe_error(cut, "not a readable video")
    corrupt = bytearray(demo_bytes)
    for i in range(4096, len(corrupt), 97):
        corrupt[i] = 0
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(bytes(corrupt))
    _probe_error(broken)


def test_not_a_video(tmp_path):
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n")
    _probe_error(text, "not a readable video")
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    _probe_error(empty)


def test_non_regular_files(tmp_path):
    fifo = tmp_path / "pipe.mp4"
    os.mkfifo(fifo)
    _probe_error(fifo, "FIFO")  # FFmpeg would block on it
    _probe_error(tmp_path, "folder")
    _probe_error(tmp_path / "absent.mp4", "not found")


@pytest.mark.parametrize("command", ["fit", "detect"])
def test_cli_one_pixel_video_writes_nothing(tmp_path, command):
    video = _video(tmp_path / "dot.avi", 1)
    out = tmp_path / "out"
    args = ["fit", str(video), "--out", str(out), "--quiet"] if command == "fit" else ["detect", str(video), "--out", str(out / "d.npz"), "--quiet"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "1 x 1 px" in lines[0], result.output
    assert not (out / "detections.npz").exists() and not (out / "d.npz").exists()
