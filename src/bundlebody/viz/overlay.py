"""Overlay video and contact sheet: the fitted bodies (shaded meshes, or skeletons, or both) drawn over the
decoded frames, one colour per track."""

from __future__ import annotations

import io
import os
import queue
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
from PIL import Image, ImageDraw

from bundlebody.io.atomic import atomic_write_bytes
from bundlebody.viz.plots import COCO17_EDGES
from bundlebody.viz.raster import draw_meshes

if TYPE_CHECKING:  # pragma: no cover
    from bundlebody.body.model import BodyModel
    from bundlebody.viz.mesh import TrackBody

MAX_SIDE = 1280
"""Default longest side of the overlay video, px: a 1080 x 1920 video is drawn at 724 x 1280."""
ENCODER_PRESET = "veryfast"
"""Default x264 preset: 2-3x faster than x264's ``medium`` at a similar file size (benchmarks/overlay_speed.py)."""

STYLES = ("mesh", "skeleton", "both")
"""What the overlay draws: each track's fitted body mesh (the default where the fits' body model is at hand),
its fitted 2D skeleton, or the mesh with the skeleton on top."""

COLOURS = ((230, 57, 70), (29, 120, 220), (40, 167, 69), (255, 159, 28), (142, 68, 173), (23, 190, 207))


def draw_skeletons(frame: np.ndarray, skeletons: Sequence[np.ndarray | None], width: int = 3,
                   observed: Sequence[bool] | None = None) -> np.ndarray:  # fmt: skip
    """Draw each ``(17, 2)`` px skeleton (None: not in this frame) on an RGB ``(H, W, 3)`` frame; returns a copy.

    ``observed[k]`` False (a gap frame of track k: no detection, the fit bridges it): drawn as a thin dashed
    outline in a faded colour, without joints, so it is never mistaken for a measured frame.
    """
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    r = max(2, width)
    for k, points in enumerate(skeletons):
        if points is None or not np.isfinite(points).all():
            continue
        colour = COLOURS[k % len(COLOURS)]
        if observed is not None and not observed[k]:
            faded = tuple(int(0.45 * c + 0.55 * 255) for c in colour)
            for a, b in COCO17_EDGES:
                _dashed(draw, points[a], points[b], faded, max(1, width // 2), dash=3 * width)
            continue
        for a, b in COCO17_EDGES:
            draw.line([tuple(points[a]), tuple(points[b])], fill=colour, width=width)
        for x, y in points:
            draw.ellipse([x - r, y - r, x + r, y + r], fill=colour)
    return np.asarray(image)


def _dashed(draw, a, b, colour, width: int, dash: int) -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.hypot(*(b - a)))
    steps = max(1, int(length // max(dash, 1)))
    for i in range(0, steps, 2):
        p, q = a + (b - a) * (i / steps), a + (b - a) * (min(i + 1, steps) / steps)
        draw.line([tuple(p), tuple(q)], fill=colour, width=width)


def skeletons_at(t: int, tracks_2d: Sequence[np.ndarray], tracks_observed: Sequence[np.ndarray],
                 first_frames: Sequence[int]) -> tuple[list[np.ndarray | None], list[bool]]:  # fmt: skip
    """Each track's skeleton at video frame ``t`` (None outside its span) and whether it is observed there."""
    skeletons: list[np.ndarray | None] = []
    seen: list[bool] = []
    for points, observed, first in zip(tracks_2d, tracks_observed, first_frames):
        local = t - int(first)
        inside = 0 <= local < points.shape[0]
        skeletons.append(points[local] if inside else None)
        seen.append(bool(observed[local]) if inside else False)
    return skeletons, seen


def render_overlay(
    video: Path,
    out_video: Path,
    out_sheet: Path,
    tracks_2d: Sequence[np.ndarray],
    tracks_observed: Sequence[np.ndarray],
    fps: float,
    sheet_frames: int = 8,
    progress: Callable[[int], None] | None = None,
    first_frames: Sequence[int] | None = None,
    frames: int | None = None,
    max_side: int | None = MAX_SIDE,
    preset: str | None = ENCODER_PRESET,
    body: BodyModel | None = None,
    bodies: Sequence[TrackBody] | None = None,
    style: str = "mesh",
) -> None:
    """Write ``out_video`` (H.264 or MPEG-4, yuv420p) and ``out_sheet`` (PNG grid) atomically.

    ``tracks_2d[k]`` ``(T_k, 17, 2)`` px: track k's fitted projections over its span, which starts at video
    frame ``first_frames[k]`` (default 0); nothing of track k is drawn outside it. ``tracks_observed[k]``
    ``(T_k,)`` bool (or ``(T_k, 17)`` confidences): frames with a detection; the others (gaps) are drawn
    dashed and faded. ``frames``: the video frames to write (default: up to the last track's end, or all).
    ``max_side``: the overlay's longest side, px (frames are scaled down to it, never up; None: the video's
    size); ``preset``: the H.264 encoder's speed preset (None: the encoder's default, ``medium``).
    ``style`` (:data:`STYLES`): ``"mesh"`` shades ``bodies[k]`` (a :class:`bundlebody.viz.mesh.TrackBody`, track
    k's fitted body, posed by ``body``, the body model it was fitted with) over the frames, gap frames hatched
    and faint, nearer people in front; ``"both"`` adds the skeletons on top; ``"skeleton"`` draws only those
    (also what the mesh styles fall back to without ``body`` and ``bodies``).
    """
    import av

    from bundlebody.video.decode import iter_frames, prefetched, probe

    if style not in STYLES:
        raise ValueError(f"overlay style must be one of {', '.join(STYLES)}, got {style!r}")
    info = probe(video)
    first_frames = [0] * len(tracks_2d) if first_frames is None else [int(f) for f in first_frames]
    observed = [np.asarray(o).reshape(np.shape(o)[0], -1).max(-1) > 0 for o in tracks_observed]
    if frames is None:
        frames = max((f + k.shape[0] for f, k in zip(first_frames, tracks_2d)), default=info.declared_frames or 0)
    T = int(frames)
    wanted = set(np.linspace(0, max(T - 1, 0), num=min(sheet_frames, max(T, 1))).round().astype(int).tolist())
    thumbs: list[np.ndarray] = []
    scale = 1.0 if max_side is None else min(1.0, float(max_side) / max(info.width, info.height, 1))
    size = (max(2, round(info.width * scale)), max(2, round(info.height * scale)))
    width, height = size[0] - size[0] % 2, size[1] - size[1] % 2  # yuv420p needs even sizes
    meshes = None
    if style != "skeleton" and body is not None and bodies is not None:
        from bundlebody.viz.mesh import MeshFrames

        meshes = MeshFrames(body, bodies, scale=scale)
    skeleton_drawn = style != "mesh" or meshes is None
    colours = [COLOURS[k % len(COLOURS)] for k in range(len(tracks_2d))]
    tmp = out_video.with_name(f".{out_video.name}.{os.getpid()}.tmp.mp4")
    out_video.parent.mkdir(parents=True, exist_ok=True)
    try:
        with av.open(str(tmp), "w") as container, _Encoder(container, _video_stream(container, fps, width, height, preset)) as encoder:
            decoded = iter_frames(video, size=size if scale < 1.0 else None)  # scaled as it is decoded
            for t, frame in enumerate(prefetched(decoded)):  # decoded on a thread of its own
                if T and t >= T:
                    break
                skeletons, seen = skeletons_at(t, tracks_2d, observed, first_frames)
                drawn = frame
                if meshes is not None:
                    drawn = draw_meshes(drawn, [m for m in meshes.at(t, colours, seen) if m is not None])
                if skeleton_drawn:
                    skeletons = [None if k is None else k * scale for k in skeletons]
                    drawn = draw_skeletons(drawn, skeletons, width=max(3, round(max(frame.shape[:2]) / 250)), observed=seen)
                drawn = np.ascontiguousarray(drawn[:height, :width])
                encoder.put(drawn)  # encoded on a thread of its own while the next frame is drawn
                if t in wanted:
                    thumbs.append(_thumbnail(drawn, 360))
                if progress is not None:
                    progress(t)
        os.replace(tmp, out_video)
    finally:
        if tmp.exists():
            tmp.unlink()
    atomic_write_bytes(out_sheet, _sheet_png(thumbs))


class _Encoder:
    """Encodes and muxes RGB frames into ``stream`` of ``container`` on a thread of its own (x264 and the colour
    conversion release the GIL), so encoding overlaps the drawing of the next frames; at most ``depth`` frames
    wait. A context manager: leaving it normally flushes the encoder and waits for the thread; an error in the
    thread is raised at the next :meth:`put` or on leaving; leaving on an error stops the thread unflushed."""

    def __init__(self, container, stream, depth: int = 4) -> None:
        self._container, self._stream = container, stream
        self._frames: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="encode", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import av

        try:
            while True:
                frame = self._frames.get()
                if frame is None:  # the end: flush
                    packets = self._stream.encode()
                elif frame is False:  # abandoned
                    return
                else:
                    packets = self._stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24"))
                for packet in packets:
                    self._container.mux(packet)
                if frame is None:
                    return
        except BaseException as error:  # raised in the drawing thread
            self._error = error

    def _send(self, item) -> None:
        while self._thread.is_alive():
            try:
                self._frames.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def put(self, frame: np.ndarray) -> None:
        """Queue one ``(H, W, 3)`` uint8 RGB frame (not to be changed afterwards)."""
        if self._error is not None:
            raise self._error
        self._send(frame)

    def __enter__(self) -> "_Encoder":
        return self

    def __exit__(self, kind, error, trace) -> None:
        self._send(None if kind is None else False)
        self._thread.join()
        if kind is None and self._error is not None:
            raise self._error


def _video_stream(container, fps: float, width: int, height: int, preset: str | None = None):
    from fractions import Fraction

    rate = Fraction(fps).limit_denominator(1000) if fps and fps > 0 else Fraction(30)
    for codec in ("libx264", "h264", "mpeg4"):
        try:
            stream = container.add_stream(codec, rate=rate)
        except Exception:  # the codec is not in this FFmpeg build
            continue
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        if preset is not None and stream.codec_context.name == "libx264":
            stream.options = {"preset": preset}
        return stream
    raise RuntimeError("no H.264 or MPEG-4 encoder in this FFmpeg build")


def _thumbnail(frame: np.ndarray, width: int) -> np.ndarray:
    h, w = frame.shape[:2]
    scale = width / w
    return np.asarray(Image.fromarray(frame).resize((width, max(1, round(h * scale)))))


def _sheet_png(thumbs: list[np.ndarray], columns: int = 4) -> bytes:
    if not thumbs:
        thumbs = [np.zeros((270, 480, 3), np.uint8)]
    h = max(t.shape[0] for t in thumbs)
    w = max(t.shape[1] for t in thumbs)
    rows = (len(thumbs) + columns - 1) // columns
    sheet = np.full((rows * h, min(columns, len(thumbs)) * w, 3), 255, np.uint8)
    for i, t in enumerate(thumbs):
        r, c = divmod(i, columns)
        sheet[r * h : r * h + t.shape[0], c * w : c * w + t.shape[1]] = t
    buffer = io.BytesIO()
    Image.fromarray(sheet).save(buffer, format="PNG", compress_level=1)  # 4x faster than the default 6, ~15% larger
    return buffer.getvalue()
