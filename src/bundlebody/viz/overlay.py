"""Overlay video and contact sheet: fitted skeletons drawn over the decoded frames, one colour per track."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from PIL import Image, ImageDraw

from bundlebody.io.atomic import atomic_write_bytes
from bundlebody.viz.plots import COCO17_EDGES

COLOURS = ((230, 57, 70), (29, 120, 220), (40, 167, 69), (255, 159, 28), (142, 68, 173), (23, 190, 207))


def draw_skeletons(frame: np.ndarray, skeletons: Sequence[np.ndarray | None], width: int = 3) -> np.ndarray:
    """Draw each ``(17, 2)`` px skeleton (None: not in this frame) on an RGB ``(H, W, 3)`` frame; returns a copy."""
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    r = max(2, width)
    for k, points in enumerate(skeletons):
        if points is None or not np.isfinite(points).all():
            continue
        colour = COLOURS[k % len(COLOURS)]
        for a, b in COCO17_EDGES:
            draw.line([tuple(points[a]), tuple(points[b])], fill=colour, width=width)
        for x, y in points:
            draw.ellipse([x - r, y - r, x + r, y + r], fill=colour)
    return np.asarray(image)


def render_overlay(
    video: Path,
    out_video: Path,
    out_sheet: Path,
    tracks_2d: Sequence[np.ndarray],
    tracks_seen: Sequence[np.ndarray],
    fps: float,
    sheet_frames: int = 8,
    progress: Callable[[int], None] | None = None,
) -> None:
    """Write ``out_video`` (H.264 or MPEG-4, yuv420p) and ``out_sheet`` (PNG grid) atomically.

    ``tracks_2d[k]`` ``(T, 17, 2)`` px: track k's fitted projections; ``tracks_seen[k]`` ``(T, 17)``: the
    confidences of its matched detections (a frame with none is drawn only if the fit covers it).
    """
    import av

    from bundlebody.video.decode import iter_frames, probe

    info = probe(video)
    T = tracks_2d[0].shape[0] if tracks_2d else (info.declared_frames or 0)
    wanted = set(np.linspace(0, max(T - 1, 0), num=min(sheet_frames, max(T, 1))).round().astype(int).tolist())
    thumbs: list[np.ndarray] = []
    width, height = info.width - info.width % 2, info.height - info.height % 2  # yuv420p needs even sizes
    tmp = out_video.with_name(f".{out_video.name}.{os.getpid()}.tmp.mp4")
    out_video.parent.mkdir(parents=True, exist_ok=True)
    try:
        with av.open(str(tmp), "w") as container:
            stream = _video_stream(container, fps, width, height)
            for t, frame in enumerate(iter_frames(video)):
                if tracks_2d and t >= T:
                    break
                skeletons = [k[t] for k in tracks_2d]
                drawn = draw_skeletons(frame, skeletons, width=max(3, round(max(frame.shape[:2]) / 250)))[:height, :width]
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(drawn), format="rgb24")):
                    container.mux(packet)
                if t in wanted:
                    thumbs.append(_thumbnail(drawn, 360))
                if progress is not None:
                    progress(t)
            for packet in stream.encode():
                container.mux(packet)
        os.replace(tmp, out_video)
    finally:
        if tmp.exists():
            tmp.unlink()
    atomic_write_bytes(out_sheet, _sheet_png(thumbs))


def _video_stream(container, fps: float, width: int, height: int):
    from fractions import Fraction

    rate = Fraction(fps).limit_denominator(1000) if fps and fps > 0 else Fraction(30)
    for codec in ("libx264", "h264", "mpeg4"):
        try:
            stream = container.add_stream(codec, rate=rate)
        except Exception:  # the codec is not in this FFmpeg build
            continue
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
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
    Image.fromarray(sheet).save(buffer, format="PNG")
    return buffer.getvalue()
