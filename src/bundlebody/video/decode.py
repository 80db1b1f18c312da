"""Streaming video decoding with PyAV: frames as RGB ``uint8`` arrays, one at a time.

* :func:`probe` reads the stream's size, frame rate and codec without decoding.
* :func:`iter_frames` yields ``(H, W, 3)`` RGB ``uint8`` frames, optionally a range ``[start, stop)``;
  only one decoded frame is held at a time, never the whole video.
* :func:`count_frames` counts frames by *decoding* them (no colour conversion). Container headers
  are not trusted: OpenCV's ``tree.avi`` says 444 frames and holds 68.

Frame ``i`` is the ``i``-th frame the decoder outputs (presentation order, 0-based); a range is
exact because it is found by decoding from the start, not by seeking.

A display rotation stored in the file (phone videos) is applied by default (``autorotate``), so
frames come out the way a player shows them; the reported width/height are those of the rotated
frames.

Every failure a user can cause -- a missing file, a file that is not a video, a video without a
video stream, a corrupt or truncated file -- raises :class:`~bundlebody.errors.BundleBodyError`
naming the file. A truncated file is recognised when decoding fails part-way, or when the decoder
runs dry before the frame count the header declares *and* the last packet runs into the end of the
file (a complete file ends with an index/trailer after its last packet).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from bundlebody.errors import BundleBodyError

__all__ = ["MIN_VIDEO_SIDE", "VideoInfo", "count_frames", "iter_frames", "prefetched", "probe", "read_frame"]

MIN_VIDEO_SIDE = 16
"""Smallest frame width or height, px, that :func:`probe` accepts (nobody can be seen in less)."""


@dataclass(frozen=True)
class VideoInfo:
    """What the first video stream of a file says about itself.

    Attributes:
        path: the file.
        width, height: frame size in pixels after ``autorotate`` (that of the frames iter_frames gives).
        fps: frames per second (the stream's average rate, else its guessed rate), or None if unknown.
        codec: the decoder's name (``h264``, ``vp9``, ``msmpeg4``...).
        declared_frames: the frame count in the container header, or None when it gives none;
            **may be wrong** (use :func:`count_frames` for the truth).
        duration_s: the stream's (else the container's) duration in seconds, or None.
        rotation: the display rotation in degrees, counter-clockwise, applied when ``autorotate``.
    """

    path: Path
    width: int
    height: int
    fps: float | None
    codec: str
    declared_frames: int | None
    duration_s: float | None
    rotation: int = 0

    @property
    def estimated_frames(self) -> int | None:
        """Header frame count, else duration x fps, else None (for progress bars, not for logic)."""
        if self.declared_frames:
            return self.declared_frames
        if self.duration_s and self.fps:
            return int(round(self.duration_s * self.fps))
        return None


def _av():
    try:
        import av
    except ImportError:  # pragma: no cover - av is a hard dependency
        raise BundleBodyError("PyAV is not installed: pip install av==18.1.1", where="video decoding") from None
    return av


def _open(path: str | os.PathLike[str]):
    """Open a container and its first video stream; every failure becomes a BundleBodyError naming the file."""
    av = _av()
    from bundlebody.io.npz import check_regular_file

    path = Path(path)
    where = str(path)
    check_regular_file(path, "video file")  # before FFmpeg opens it: a FIFO would block, /dev/zero never end
    try:
        container = av.open(str(path), mode="r")
    except av.error.FFmpegError as e:
        raise BundleBodyError(
            f"not a readable video file: {_reason(e)} (not a video, or a truncated or corrupt one)", where=where
        ) from None
    except (OSError, ValueError) as e:
        raise BundleBodyError(f"cannot open the video file ({e})", where=where) from None
    if not container.streams.video:
        container.close()
        raise BundleBodyError("the file has no video stream", where=where)
    stream = container.streams.video[0]
    if not stream.codec_context or not stream.codec_context.name:
        container.close()
        raise BundleBodyError("the video stream has no known codec", where=where)
    return container, stream


def _reason(error: Exception) -> str:
    text = getattr(error, "strerror", None) or str(error)
    return text.split(":")[0].strip() if text else type(error).__name__


def _fps(stream) -> float | None:
    for rate in (stream.average_rate, stream.guessed_rate, stream.base_rate):
        if rate:
            value = float(Fraction(rate))
            if value > 0:
                return value
    return None


def _duration(stream, container) -> float | None:
    if stream.duration and stream.time_base:
        return float(stream.duration * stream.time_base)
    if container.duration:
        return container.duration / 1_000_000.0
    return None


def probe(path: str | os.PathLike[str], *, autorotate: bool = True) -> VideoInfo:
    """Size, frame rate, codec and header frame count of the first video stream (decodes one frame only
    to learn its display rotation).

    Checks what can be checked before any work is done on the video, so a command fails before it writes
    anything: the file is a regular file FFmpeg reads as a video, its first frame decodes, and the frames
    are at least ``MIN_VIDEO_SIDE`` px a side. Corruption further into the file is found when the frames
    are read (:func:`iter_frames`).
    """
    av = _av()
    container, stream = _open(path)
    where = str(path)
    try:
        width, height = int(stream.codec_context.width), int(stream.codec_context.height)
        rotation = 0
        try:
            first = next(_decoded(path, container, stream), None)
        except BundleBodyError:
            raise
        except (av.error.FFmpegError, ValueError, OSError) as e:
            raise BundleBodyError(f"cannot decode the first frame: {_reason(e)} (the file is corrupt or truncated)", where=where) from None
        if first is None:  # pragma: no cover - _decoded raises for a stream without frames
            raise BundleBodyError("the video stream has no decodable frames", where=where)
        rotation = _rotation(first)
        width, height = first.width, first.height
        if autorotate and rotation % 180:
            width, height = height, width
        if width <= 0 or height <= 0:
            raise BundleBodyError(f"the video stream has no frame size ({width} x {height})", where=where)
        if width < MIN_VIDEO_SIDE or height < MIN_VIDEO_SIDE:
            raise BundleBodyError(
                f"the frames are {width} x {height} px; at least {MIN_VIDEO_SIDE} x {MIN_VIDEO_SIDE} are needed to see a person",
                where=where,
            )
        frames = int(stream.frames) if stream.frames and stream.frames > 0 else None
        return VideoInfo(
            path=Path(path),
            width=int(width),
            height=int(height),
            fps=_fps(stream),
            codec=str(stream.codec_context.name),
            declared_frames=frames,
            duration_s=_duration(stream, container),
            rotation=rotation,
        )
    finally:
        container.close()


def _rotation(frame) -> int:
    """The frame's display rotation rounded to a multiple of 90 degrees (counter-clockwise)."""
    try:
        angle = float(getattr(frame, "rotation", 0) or 0)
    except (TypeError, ValueError):  # pragma: no cover
        return 0
    return int(round(angle / 90.0)) * 90 % 360


def _to_rgb(frame, autorotate: bool, size: tuple[int, int] | None = None) -> np.ndarray:
    k = _rotation(frame) // 90 if autorotate else 0
    if size is None:
        image = frame.to_ndarray(format="rgb24")
    else:  # scaled in the colour conversion (FFmpeg's swscale, bilinear), in the stored frame's orientation
        width, height = (size[1], size[0]) if k % 2 else size
        image = frame.to_ndarray(width=int(width), height=int(height), format="rgb24", interpolation="BILINEAR")
    if k:
        image = np.ascontiguousarray(np.rot90(image, k=k))
    return image


def _check_range(start: int, stop: int | None, where: str) -> tuple[int, int | None]:
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or start < 0:
        raise BundleBodyError(f"start must be a frame index >= 0, got {start!r}", where=where)
    if stop is not None:
        if isinstance(stop, bool) or not isinstance(stop, (int, np.integer)) or stop < 0:
            raise BundleBodyError(f"stop must be a frame index >= 0 or None, got {stop!r}", where=where)
        if stop < start:
            raise BundleBodyError(f"stop ({stop}) is before start ({start})", where=where)
    return int(start), None if stop is None else int(stop)


def _decoded(path: str | os.PathLike[str], container, stream) -> Iterator:
    """The stream's decoded frames; decoder errors and truncation become BundleBodyErrors naming the file."""
    av = _av()
    where = str(path)
    count = 0
    last_end = -1
    try:
        for packet in container.demux(stream):
            if packet.size and packet.pos is not None and packet.pos >= 0:
                last_end = max(last_end, int(packet.pos) + int(packet.size))
            for frame in packet.decode():
                yield frame
                count += 1
    except av.error.FFmpegError as e:
        raise BundleBodyError(
            f"cannot decode the video after {count} frame(s): {_reason(e)} (the file is corrupt or truncated)",
            where=where,
        ) from None
    declared = int(stream.frames) if stream.frames and stream.frames > 0 else 0
    if declared and count < declared and last_end >= 0:
        size = os.path.getsize(path)
        if last_end >= size - 8:
            raise BundleBodyError(
                f"the video is truncated: the header declares {declared} frames, only {count} could be decoded "
                "and the data stops at the end of the file",
                where=where,
            )
    if count == 0:
        raise BundleBodyError("the video stream has no decodable frames", where=where)


def iter_frames(
    path: str | os.PathLike[str],
    start: int = 0,
    stop: int | None = None,
    *,
    autorotate: bool = True,
    threads: bool = False,
    size: tuple[int, int] | None = None,
) -> Iterator[np.ndarray]:
    """Yield the frames ``start <= i < stop`` (``stop=None``: to the end) as ``(H, W, 3)`` RGB uint8; with ``size``
    ``(width, height)`` px (as displayed), scaled to it while they are converted to RGB (far cheaper than
    converting at full size and resizing after).

    Frames before ``start`` are decoded but not converted (exact, no seeking). A ``stop`` beyond the
    end simply ends the iteration; the errors of :func:`count_frames` (truncation, corruption) are
    raised when they are met, i.e. possibly after some frames were yielded. ``threads=True`` lets
    FFmpeg decode with several threads (faster on an idle machine, not on a shared one).
    """
    start, stop = _check_range(start, stop, str(path))
    if stop is not None and stop == start:
        return
    container, stream = _open(path)
    if threads:
        stream.thread_type = "AUTO"
    try:
        for index, frame in enumerate(_decoded(path, container, stream)):
            if index < start:
                continue
            if stop is not None and index >= stop:
                break
            yield _to_rgb(frame, autorotate, size)
    finally:
        container.close()


def prefetched(frames: Iterator[np.ndarray], depth: int = 4) -> Iterator[np.ndarray]:
    """The same items as ``frames``, produced on a thread of their own up to ``depth`` ahead, so decoding
    overlaps whatever the consumer does with each frame (FFmpeg and the colour conversion release the GIL).

    At most ``depth + 2`` frames are held at once. An error raised by ``frames`` is raised here, at the item where
    it happened; closing this generator early (``break``, an exception in the consumer) stops the thread and
    closes ``frames`` (its file) before returning.
    """
    import queue
    import threading

    if depth < 1:
        raise ValueError(f"depth must be at least 1, got {depth}")
    items: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                items.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for frame in frames:
                if not put((frame, None)):
                    break
        except BaseException as error:  # handed to the consumer, raised there
            put((done, error))
            return
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()
        put((done, None))

    worker = threading.Thread(target=produce, name="decode", daemon=True)
    worker.start()
    try:
        while True:
            frame, error = items.get()
            if frame is done:
                if error is not None:
                    raise error
                return
            yield frame
    finally:
        stop.set()
        worker.join()


def read_frame(path: str | os.PathLike[str], index: int, *, autorotate: bool = True) -> np.ndarray:
    """One frame (decodes from the start up to it); a BundleBodyError if the video is shorter."""
    for frame in iter_frames(path, index, index + 1, autorotate=autorotate):
        return frame
    raise BundleBodyError(f"frame {index} is past the end of the video", where=str(path))


def count_frames(path: str | os.PathLike[str]) -> int:
    """The number of frames, counted by decoding every frame (no colour conversion: ~1-10 ms a frame)."""
    container, stream = _open(path)
    try:
        return sum(1 for _ in _decoded(path, container, stream))
    finally:
        container.close()
