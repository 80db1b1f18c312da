"""Synthetic multi-person detections for the video-pipeline tests (no detector, no body model needed).

A COCO-17 stick figure (metres, y down, root between the hips) is scaled and moved through the image; each
person is visible on chosen frames. Writes bundlebody's keypoint npz (what ``fit VIDEO --detections``
reads) and a matching blank video.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bundlebody.io.keypoints import KeypointSequence

# COCO-17 order: nose, eyes, ears, shoulders, elbows, wrists, hips, knees, ankles (the person's left first).
TEMPLATE = np.array(
    [[0.0, -0.65], [0.03, -0.68], [-0.03, -0.68], [0.07, -0.66], [-0.07, -0.66], [0.18, -0.5], [-0.18, -0.5],
     [0.22, -0.25], [-0.22, -0.25], [0.24, 0.0], [-0.24, 0.0], [0.1, 0.0], [-0.1, 0.0], [0.1, 0.45], [-0.1, 0.45],
     [0.1, 0.88], [-0.1, 0.88]]  # fmt: skip
)


def person(centre_x: float, centre_y: float, scale: float = 150.0, phase: float = 0.0) -> np.ndarray:
    """(17, 3) [x, y, conf] px of the stick figure standing at (centre_x, centre_y), arms swinging by phase."""
    xy = TEMPLATE.copy()
    xy[[7, 9], 0] += 0.05 * np.sin(phase)
    xy[[8, 10], 0] -= 0.05 * np.sin(phase)
    out = np.ones((17, 3))
    out[:, :2] = xy * scale + (centre_x, centre_y)
    out[:, 2] = 0.9
    return out


def sequence(frames: int, people: list[dict], image_size=(640, 480), fps: float = 10.0) -> KeypointSequence:
    """``people``: dicts with ``frames`` (the frames it is detected in), ``x0``, ``dx`` (px per frame), ``y``, ``scale``."""
    slots = np.zeros((frames, len(people), 17, 3))
    counts = np.zeros(frames, np.int64)
    for p in people:
        for t in p["frames"]:
            slots[t, counts[t]] = person(p["x0"] + p.get("dx", 0.0) * t, p.get("y", 260.0), p.get("scale", 150.0), 0.3 * t)
            counts[t] += 1
    scores = (slots[..., 2].mean(-1) > 0) * 0.9
    return KeypointSequence(slots, scores, counts, image_size=np.array(image_size), fps=fps, source="synthetic")


def write_video(path: Path, frames: int, size=(640, 480), fps: int = 10) -> Path:
    """A blank grey video of ``frames`` frames (mpeg4)."""
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=fps)
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        for t in range(frames):
            image = np.full((size[1], size[0], 3), 60 + t % 100, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return Path(path)


def two_people(frames: int = 24) -> KeypointSequence:
    """Person A walks right over every frame; person B appears at frame 8, is missed on 14-16, walks left."""
    b = [t for t in range(8, frames) if not 14 <= t <= 16]
    return sequence(frames, [dict(frames=range(frames), x0=150, dx=4), dict(frames=b, x0=520, dx=-3)])
