"""People found per frame and detector speed of the BlazePose backend (and of the opt-in YOLO11-pose one,
when ``pip install 'bundlebody[yolo]'`` is installed) on the real test videos.

Videos (../shared/data/videos, see its README): Pose2Sim Demo_MultiPerson cam01 (1088x1920, 3 people
present in every frame: the subject, a woman walking through, a small bystander), Sports2D demo.mp4
(1768x994, a man on a box and a woman walking; a third person passes the left edge late in the clip),
OpenCV vtest.avi (768x576, 2-8 small pedestrians). The first ``--frames`` frames of each.

Configurations (rows): ``full frame`` (the detector sees only the whole frame: MediaPipe's own
behaviour), ``tiles 0.6`` (the default small-people pass: the full frame plus overlapping tiles of 0.6 x
the short side), ``tiles 0.6+0.35`` (a second, finer grid), and each of the tiled ones with
``propagate`` (the previous frame's people re-run through the landmark model). With the ``yolo`` extra
installed, also ``yolo 640`` and ``yolo 1280`` (YOLO11n-pose at that input size, 1 torch thread; its
weights are AGPL-3.0).

Columns: mean / max people per frame, detector wall and process-CPU ms per frame (decoding excluded,
one LiteRT thread), detector and landmark-model runs per frame, and the number of tracks the
shortest-path tracker (``track_people``, default settings, min length 10) makes of them.

    OMP_NUM_THREADS=1 python benchmarks/detect.py [--frames 100] [--videos p2s,sports2d,vtest] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from bundlebody.video.blazepose import DEFAULT_TILES, SMALL_PEOPLE_TILES, BlazePoseDetector  # noqa: E402
from bundlebody.video.decode import iter_frames, probe  # noqa: E402
from bundlebody.video.detect import detections_to_sequence, make_detector  # noqa: E402
from bundlebody.video.track import track_people  # noqa: E402

VIDEOS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "videos"
CLIPS = {
    "p2s": ("Pose2Sim multi cam01 (3 present)", VIDEOS / "pose2sim" / "Demo_MultiPerson" / "videos" / "cam01.mp4"),
    "sports2d": ("Sports2D demo.mp4", VIDEOS / "sports2d" / "demo.mp4"),
    "vtest": ("OpenCV vtest.avi", VIDEOS / "opencv" / "vtest.avi"),
}
CONFIGS = {
    "full frame": dict(tiles=()),
    "tiles 0.6": dict(tiles=DEFAULT_TILES),
    "tiles 0.6 +propagate": dict(tiles=DEFAULT_TILES, propagate=True),
    "tiles 0.6+0.35": dict(tiles=SMALL_PEOPLE_TILES),
    "tiles 0.6+0.35 +propagate": dict(tiles=SMALL_PEOPLE_TILES, propagate=True),
}
try:
    from bundlebody.video.yolo import yolo_available
except ImportError:  # an older checkout
    yolo_available = lambda: False  # noqa: E731
if yolo_available():
    CONFIGS["yolo 640"] = dict(backend="yolo", imgsz=640)
    CONFIGS["yolo 1280"] = dict(backend="yolo", imgsz=1280)


def run(path: Path, frames: int, options: dict) -> dict:
    options = dict(options)
    backend = options.pop("backend", "blazepose")
    detector = BlazePoseDetector(**options) if backend == "blazepose" else make_detector(backend, **options)
    found, wall, cpu = [], 0.0, 0.0
    for index, frame in enumerate(iter_frames(path, 0, frames)):
        w0, c0 = time.perf_counter(), time.process_time()
        found.append(detector.detect(frame, index))
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
    n = len(found)
    counts = np.array([len(d) for d in found])
    info = probe(path)
    tracks = track_people(detections_to_sequence(found, image_size=(info.width, info.height), fps=info.fps))
    return {
        "frames": n,
        "people_mean": float(counts.mean()),
        "people_max": int(counts.max()),
        "wall_ms": 1000 * wall / n,
        "cpu_ms": 1000 * cpu / n,
        "detector_runs": detector.stats.get("detector_runs", n) / n,
        "landmark_runs": detector.stats.get("landmark_runs", 0) / n,
        "tracks": len(tracks),
        "track_lengths": [t.length for t in tracks],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--videos", default="p2s,sports2d,vtest")
    parser.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated row names")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = {}
    header = f"{'video':<34}{'configuration':<28}{'people/frame':>13}{'max':>5}{'wall ms':>9}{'CPU ms':>8}{'det/f':>7}{'lm/f':>6}{'tracks':>7}"
    print(header)
    print("-" * len(header))
    for key in args.videos.split(","):
        label, path = CLIPS[key]
        if not path.exists():
            print(f"{label:<34}missing: {path}")
            continue
        for name in args.configs.split(","):
            r = run(path, args.frames, CONFIGS[name])
            results[f"{key}/{name}"] = r
            print(
                f"{label:<34}{name:<28}{r['people_mean']:13.2f}{r['people_max']:5d}{r['wall_ms']:9.0f}{r['cpu_ms']:8.0f}"
                f"{r['detector_runs']:7.1f}{r['landmark_runs']:6.1f}{r['tracks']:7d}",
                flush=True,
            )
    print(f"({args.frames} frames per video, decoding excluded, 1 LiteRT thread, load average {os.getloadavg()[0]:.1f})")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
