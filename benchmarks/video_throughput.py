"""`bundlebody fit VIDEO` end to end, per stage, on the real clips of ../shared/data/videos (issue 16 item 5), in
the same process: the path before this change (BlazePose with one model instance, the detector on every frame:
``workers=1``), the default now (two instances side by side on their own threads, decoding on a third), and
tracking mode on top (the person detector on every N-th frame, people followed by their landmarks between).
Speed and recall side by side: frames per second per stage and end to end (the stages' sum; the body model is
loaded once before, not counted), and people per frame found. The first two give the same detections.

    OMP_NUM_THREADS=1 python benchmarks/video_throughput.py [--max-frames N] [--every 5] [--json docs/results_video_throughput.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.config import PRESETS, SolverConfig  # noqa: E402
from bundlebody.fit_video import fit_video  # noqa: E402
from bundlebody.io.keypoints import read_keypoints  # noqa: E402
from bundlebody.prior.files import load_pose_prior  # noqa: E402
from bundlebody.video.blazepose import DEFAULT_WORKERS, BlazePoseDetector  # noqa: E402
from real_videos import CLIPS  # noqa: E402

STAGES = ("detect_s", "track_s", "fit_s", "render_s")


def cpu_ticks() -> tuple[int, int]:
    """(all, stolen) CPU ticks of the machine so far (/proc/stat; (0, 0) where there is none): on a shared
    virtual machine the time the host gave to other guests, which a second thread cannot use either."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return sum(fields[:8]), fields[7] if len(fields) > 7 else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--max-frames", type=int, default=None, help="only each clip's first frames")
    parser.add_argument("--every", type=int, default=5, help="detect_every of the tracking mode (default 5)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    body, prior = AnnyBody(), load_pose_prior()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, video in CLIPS.items():
            row = {}
            runs = (("before: 1 worker, every frame", 1, 1), (f"default: {DEFAULT_WORKERS} workers, every frame", DEFAULT_WORKERS, 1),
                    (f"{DEFAULT_WORKERS} workers, detector every {args.every}th", DEFAULT_WORKERS, args.every))  # fmt: skip
            for label, workers, every in runs:
                out = Path(tmp) / f"{name.replace(' ', '_')}_{workers}_{every}"
                detector = BlazePoseDetector(workers=workers, detect_every=every)
                ticks = cpu_ticks()
                summary = fit_video(video, out, body, PRESETS["h36m"], SolverConfig(), prior, "h36m", max_frames=args.max_frames,
                                    detector=detector)  # fmt: skip
                detector.close()
                spent, stolen = (b - a for a, b in zip(ticks, cpu_ticks()))
                frames = summary["frames"]
                seq = read_keypoints(out / "detections.npz")
                t = summary["timings"]
                total = sum(t.get(k, 0.0) for k in STAGES)
                row[label] = {
                    "frames": frames, "people_per_frame": float(np.mean(seq.people)) if frames else 0.0, "tracks": len(summary["tracks"]),
                    "seconds": {k: t.get(k, 0.0) for k in STAGES}, "fps_end_to_end": frames / total if total else float("nan"),
                    "fps_detect": frames / t["detect_s"] if t.get("detect_s") else float("nan"),
                    "cpu_stolen_percent": 100.0 * stolen / spent if spent else float("nan"),
                }  # fmt: skip
                r = row[label]
                print(f"{name:<22} {label:<34} {frames:4d} frames: {r['fps_end_to_end']:5.2f} frames/s end to end "
                      f"(detect {t['detect_s']:5.1f} s, track {t['track_s']:4.1f}, fit {t['fit_s']:5.1f}, render {t.get('render_s', 0):5.1f}), "
                      f"{r['people_per_frame']:.2f} people/frame, {r['tracks']} tracks, {r['cpu_stolen_percent']:.0f}% CPU stolen",
                      flush=True)  # fmt: skip
            before, default, tracking = row.values()
            for key, r in (("default", default), ("tracking", tracking)):
                row[f"speed_up_end_to_end_{key}"] = r["fps_end_to_end"] / before["fps_end_to_end"]
                row[f"speed_up_detect_{key}"] = r["fps_detect"] / before["fps_detect"]
            print(f"{name:<22} against before: default {row['speed_up_end_to_end_default']:.2f}x end to end "
                  f"({row['speed_up_detect_default']:.2f}x detection), tracking mode {row['speed_up_end_to_end_tracking']:.2f}x "
                  f"({row['speed_up_detect_tracking']:.2f}x)", flush=True)  # fmt: skip
            results[name] = row
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "video_throughput", "max_frames": args.max_frames, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
