"""Data-engine throughput (issue 12 item 7): the same inputs built with 1 and with 2 Ray workers, in one run.

Keypoint inputs: ``--clips`` synthetic clips of ``--frames`` frames (the real Anny body in smooth random
poses, projected with 3 px noise and 10% dropped keypoints, bundlebody keypoint npz files). Video inputs
(``--video``): the package's demo clip (Pose2Sim, 1080 x 1920, 100 frames, 60 fps) cut into clips of
``--clip-seconds``. Each build starts from an empty dataset folder and includes everything a user waits for
(Ray's start, each worker's model loading, fitting, committing, compiling). Ray's own start-up (``ray.init``
plus one empty task, then ``ray.shutdown``) is measured apart and subtracted for the per-clip rates.

Prints clips/hour (videos/hour), frames/s, the 2-worker speed-up, seconds per stage summed over clips, and the
peak resident memory of a worker; then the Kinetics-400 estimate (107K videos of ~250 frames).

    OMP_NUM_THREADS=1 python benchmarks/dataset_throughput.py [--clips 36] [--frames 100] [--video] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
import torch  # noqa: E402

from bundlebody.dataset.engine import build  # noqa: E402
from bundlebody.dataset.job import BuildSettings  # noqa: E402
from bundlebody.dataset.selection import SelectionRule  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "src" / "bundlebody" / "demo_data" / "pose2sim_single_cam01.mp4"


def keypoint_inputs(folder: Path, clips: int, frames: int) -> Path:
    from bundlebody.body.anny import AnnyBody
    from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
    from bundlebody.io.keypoints import KeypointSequence, write_keypoints_npz

    body = AnnyBody(dtype=torch.float64)
    folder.mkdir(parents=True)
    for i in range(clips):
        g = torch.Generator().manual_seed(i)
        poses = smooth_pose_sequence(frames, len(body.optimised_bones), g, amplitude=0.3)
        clip = make_clip(body, poses, seed=i, image_size=(450.0, 450.0))
        kp = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1).numpy()[:, None]
        seq = KeypointSequence(kp, np.full((frames, 1), 0.9), np.ones(frames, np.int64), image_size=np.array([450, 450]), fps=25.0)
        write_keypoints_npz(folder / f"synthetic_{i:03d}.npz", seq)
    return folder


def ray_startup() -> float:
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    ray.get(ray.remote(lambda: 0).remote())
    ray.shutdown()
    return time.perf_counter() - t0


def measure(inputs: list[Path], workers: int, settings: BuildSettings, startup: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "D"
        t0 = time.perf_counter()
        compiled = build(inputs, out, settings, SelectionRule(min_track_frames=1), workers=workers)
        wall = time.perf_counter() - t0
        rows = pq.read_table(out / "clips.parquet").to_pylist()
    clips = {r["video_id"]: r for r in rows}
    frames = sum(int(r["clip_stop"] or 0) - int(r["clip_start"] or 0) for r in clips.values())
    work = max(wall - startup, 1e-9)
    stages = {k: float(sum(r[k] for r in clips.values())) for k in ("decode_detect_s", "track_s", "fit_s", "total_s")}
    return {
        "workers": workers, "clips": len(clips), "frames": frames, "wall_s": wall, "wall_minus_ray_start_s": work,
        "clips_per_hour": 3600 * len(clips) / work, "frames_per_s": frames / work, "stage_seconds_summed": stages,
        "worker_peak_rss_mb": float(max(r["worker_peak_rss_mb"] for r in clips.values())),
        "failed": compiled.summary["counts"]["videos_failed"],
    }  # fmt: skip


def report(name: str, one: dict, two: dict) -> dict:
    speedup = two["frames_per_s"] / one["frames_per_s"]
    for r in (one, two):
        st = r["stage_seconds_summed"]
        print(f"{name:9s} {r['workers']} worker(s): {r['clips']} clips, {r['frames']} frames in {r['wall_s']:.1f} s "
              f"({r['wall_minus_ray_start_s']:.1f} s without Ray's start): {r['clips_per_hour']:.0f} clips/hour, {r['frames_per_s']:.1f} frames/s; "
              f"per stage (summed over clips) detect/read {st['decode_detect_s']:.1f} s, track {st['track_s']:.1f} s, fit {st['fit_s']:.1f} s, "
              f"clip total {st['total_s']:.1f} s; worker peak RSS {r['worker_peak_rss_mb']:.0f} MB; failed {r['failed']}")  # fmt: skip
    print(f"{name:9s} speed-up with 2 workers: {speedup:.2f}x")
    return {"one_worker": one, "two_workers": two, "speedup": speedup}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clips", type=int, default=36, help="keypoint clips (12 measured 1.39x: each worker's model loading and first clip are not amortised; 36: 1.77x)")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--video", action="store_true", help="also the video inputs (detection; slow)")
    parser.add_argument("--clip-seconds", type=float, default=0.4, help="video clip length (the demo is 1.7 s at 60 fps)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    startup = ray_startup()
    print(f"Ray start-up (init + one empty task + shutdown, 2 CPUs): {startup:.1f} s")
    results: dict = {"ray_startup_s": startup, "cpu": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        folder = keypoint_inputs(Path(tmp) / "kp", args.clips, args.frames)
        settings = BuildSettings()
        results["keypoints"] = report("keypoints", measure([folder], 1, settings, startup), measure([folder], 2, settings, startup))
    if args.video:
        settings = BuildSettings(clip_seconds=args.clip_seconds)
        results["video"] = report("video", measure([DEMO], 1, settings, startup), measure([DEMO], 2, settings, startup))
    kp = results["keypoints"]["two_workers"]
    per_frame_core_s = 2 / kp["frames_per_s"]  # two workers on two cores
    if "video" in results:
        per_frame_core_s = 2 / results["video"]["two_workers"]["frames_per_s"]
    core_hours = 107_000 * 250 * per_frame_core_s / 3600
    print(f"Kinetics-400 estimate ({'video' if 'video' in results else 'keypoint'} inputs' rate): {per_frame_core_s * 1000:.0f} ms per frame "
          f"per core -> {core_hours:,.0f} core-hours; in one day on {math.ceil(core_hours / 24 / 16):,} node(s) of 16 cores")  # fmt: skip
    results["kinetics400"] = {"seconds_per_frame_per_core": per_frame_core_s, "core_hours": core_hours, "nodes_16_cores_one_day": core_hours / 24 / 16}
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
