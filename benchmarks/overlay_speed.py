"""Overlay rendering speed (issue 16 item 2): ``viz.overlay.render_overlay`` with its defaults (the longest
side scaled to ``MAX_SIDE`` px, x264 preset ``ENCODER_PRESET``) against the old path (full size, x264's default
``medium``), in the same process, on the real clips of ../shared/data/videos.

Each clip is rendered with three stick-figure tracks walking across it (drawing cost does not depend on
where the skeletons are), every frame of the clip. Prints ms per frame (decode, scale, draw, encode, the
contact sheet), the ratio, and the file sizes.

    OMP_NUM_THREADS=1 python benchmarks/overlay_speed.py [--json docs/results_overlay_speed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from bundlebody.video.decode import iter_frames, probe  # noqa: E402
from bundlebody.viz.overlay import ENCODER_PRESET, MAX_SIDE, render_overlay  # noqa: E402
from real_videos import CLIPS  # noqa: E402

TEMPLATE = np.array([[0.0, -0.65], [0.03, -0.68], [-0.03, -0.68], [0.07, -0.66], [-0.07, -0.66], [0.18, -0.5], [-0.18, -0.5],
                     [0.22, -0.25], [-0.22, -0.25], [0.24, 0.0], [-0.24, 0.0], [0.1, 0.0], [-0.1, 0.0], [0.1, 0.45],
                     [-0.1, 0.45], [0.1, 0.88], [-0.1, 0.88]])  # fmt: skip


def tracks(width: int, height: int, frames: int) -> list[np.ndarray]:
    out = []
    for k in range(3):
        x = np.linspace(0.2, 0.8, frames) * width if k % 2 == 0 else np.linspace(0.8, 0.2, frames) * width
        y = np.full(frames, (0.35 + 0.2 * k) * height)
        out.append(TEMPLATE[None] * (0.3 * height) + np.stack([x, y], -1)[:, None])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, video in CLIPS.items():
            info = probe(video)
            frames = sum(1 for _ in iter_frames(video))
            points = tracks(info.width, info.height, frames)
            observed = [np.ones(frames, bool)] * 3
            row = {"frames": frames, "size": [info.width, info.height]}
            for label, options in (("before (full size, x264 medium)", {"max_side": None, "preset": None}),
                                   (f"now (max side {MAX_SIDE}, x264 {ENCODER_PRESET})", {})):  # fmt: skip
                out = Path(tmp) / f"{label[:3]}.mp4"
                t0 = time.perf_counter()
                render_overlay(video, out, Path(tmp) / "sheet.png", points, observed, fps=info.fps or 30.0, **options)
                seconds = time.perf_counter() - t0
                row[label] = {"ms_per_frame": 1000 * seconds / frames, "megabytes": out.stat().st_size / 1e6}
            before, now = (row[k] for k in list(row)[2:])
            row["speed_up"] = before["ms_per_frame"] / now["ms_per_frame"]
            results[name] = row
            print(f"{name:<22} {frames:4d} frames {info.width}x{info.height}: before {before['ms_per_frame']:6.1f} ms/frame "
                  f"({before['megabytes']:.1f} MB), now {now['ms_per_frame']:5.1f} ms/frame ({now['megabytes']:.1f} MB): "
                  f"{row['speed_up']:.1f}x", flush=True)  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "overlay_speed", "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
