"""Overlay rendering speed (issue 16 items 2 and 3): ``viz.overlay.render_overlay`` with its defaults (the
longest side scaled to ``MAX_SIDE`` px, x264 preset ``ENCODER_PRESET``) against the old path (full size,
x264's default ``medium``), skeletons only, and the default style now, the shaded meshes (Anny), in the same
process, on the real clips of ../shared/data/videos.

Each clip is rendered with three tracks walking across it (upright bodies 0.3 of the frame's height, each
with its skeleton; drawing cost hardly depends on the pose), every frame of the clip. Prints ms per frame
(decode, scale, draw, encode, the contact sheet; for meshes also skinning), the ratios, and the file sizes.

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
import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.viz.mesh import TrackBody, screen_points  # noqa: E402
from bundlebody.viz.overlay import ENCODER_PRESET, MAX_SIDE, render_overlay  # noqa: E402
from real_videos import CLIPS  # noqa: E402

def tracks(body, width: int, height: int, frames: int) -> tuple[list[np.ndarray], list[TrackBody]]:
    """Three upright bodies crossing the frame: their 2D skeletons ``(T, 17, 2)`` px and their bodies."""
    skeletons, bodies = [], []
    pose = np.zeros((frames, len(body.optimised_bones), 3), np.float32)
    pose[:, 0] = [np.pi, 0.0, 0.0]  # upright in camera axes (y down), facing the camera
    size = (float(width), float(height))
    for k in range(3):
        x = np.linspace(0.2, 0.8, frames) * width if k % 2 == 0 else np.linspace(0.8, 0.2, frames) * width
        y = np.full(frames, (0.35 + 0.2 * k) * height)
        camera = np.stack([np.full(frames, 0.3 * height / 1.7), x, y], -1).astype(np.float32)
        bodies.append(TrackBody(np.zeros(body.shape_dim, np.float32), pose, camera, 0, size, float(max(size))))
        with torch.no_grad():
            out = body.forward(torch.zeros(body.shape_dim), torch.as_tensor(pose[:1]), torch.zeros(1, 3))
        points = screen_points(out.keypoints.expand(frames, -1, -1), torch.as_tensor(camera), size, float(max(size)))
        skeletons.append(points[..., :2].numpy())
    return skeletons, bodies


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    results = {}
    body = AnnyBody(dtype=torch.float32)
    with tempfile.TemporaryDirectory() as tmp:
        for name, video in CLIPS.items():
            info = probe(video)
            frames = sum(1 for _ in iter_frames(video))
            points, bodies = tracks(body, info.width, info.height, frames)
            observed = [np.ones(frames, bool)] * 3
            row = {"frames": frames, "size": [info.width, info.height]}
            now = f"max side {MAX_SIDE}, x264 {ENCODER_PRESET}"
            for label, options in (("before (skeletons, full size, x264 medium)", {"max_side": None, "preset": None, "style": "skeleton"}),
                                   (f"skeletons ({now})", {"style": "skeleton"}),
                                   (f"meshes, the default ({now})", {"body": body, "bodies": bodies})):  # fmt: skip
                out = Path(tmp) / f"{label[:3]}.mp4"
                t0 = time.perf_counter()
                render_overlay(video, out, Path(tmp) / "sheet.png", points, observed, fps=info.fps or 30.0, **options)
                seconds = time.perf_counter() - t0
                row[label] = {"ms_per_frame": 1000 * seconds / frames, "megabytes": out.stat().st_size / 1e6}
            before, skeletons, meshes = (row[k] for k in list(row)[2:])
            row["speed_up"] = before["ms_per_frame"] / skeletons["ms_per_frame"]
            row["mesh_over_skeleton"] = meshes["ms_per_frame"] / skeletons["ms_per_frame"]
            results[name] = row
            print(f"{name:<22} {frames:4d} frames {info.width}x{info.height}: before {before['ms_per_frame']:6.1f} ms/frame "
                  f"({before['megabytes']:.1f} MB), skeletons now {skeletons['ms_per_frame']:5.1f} ms/frame "
                  f"({skeletons['megabytes']:.1f} MB, {row['speed_up']:.1f}x), meshes {meshes['ms_per_frame']:5.1f} ms/frame "
                  f"({meshes['megabytes']:.1f} MB, {row['mesh_over_skeleton']:.2f}x the skeletons)", flush=True)  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "overlay_speed", "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
