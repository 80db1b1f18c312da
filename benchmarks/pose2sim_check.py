"""Pose2Sim 4-view check (issue 6, item 7): monocular cam01 fits against a triangulated 4-view reference.

See :mod:`bundlebody.experiments.pose2sim_check` for the method. Detections (BlazePose, all four views) and the
cam01 fit are cached under ``--work``, so a rerun only re-triangulates and re-scores (``--refit`` fits
again).

    OMP_NUM_THREADS=1 python benchmarks/pose2sim_check.py --clip both --work /tmp/p2s_work \\
        --json docs/results_pose2sim.json
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from bundlebody.experiments.pose2sim_check import CLIPS, run_check  # noqa: E402
from bundlebody.io.atomic import atomic_write_json  # noqa: E402


def _mm(x) -> str:
    return "   -" if x is None or x != x else f"{x:6.1f}"


def table(results: list[dict]) -> str:
    """The printed table: one row per matched track and one per clip (pooled), mm."""
    lines = [
        "clip    track  frames  ref px  views | PA-MPJPE init    BA  | MPJPE(pelvis) init    BA | proportions % init   BA",
        "-" * 113,
    ]
    for r in results:
        ref = r["reference"]
        rows = [(f"{t['id']}", t["body"], t["reference_median_px"], t["reference_mean_views"]) for t in r["tracks"] if t["status"] == "matched"]
        if r["clip_scores"]:
            rows.append(("all", r["clip_scores"], ref["evaluated_median_reprojection_px"], ref["evaluated_mean_views"]))
        for name, s, px, views in rows:
            lines.append(
                f"{r['clip']:<7} {name:>5} {s['frames']:>7}  {_mm(px)}  {views or 0:5.2f} |      {_mm(s['init']['pa_mpjpe_mm'])} {_mm(s['ba']['pa_mpjpe_mm'])} |"
                f"          {_mm(s['init']['mpjpe_pelvis_mm'])} {_mm(s['ba']['mpjpe_pelvis_mm'])} |"
                + (f"              {s['init']['proportion_error_pct']:4.1f} {s['ba']['proportion_error_pct']:4.1f}" if "proportion_error_pct" in s["init"] else "")
            )
        for t in r["tracks"]:
            if t["status"] != "matched":
                lines.append(f"{r['clip']:<7} {t['id']:>5}  unmatched: {t['status']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clip", choices=["single", "multi", "both"], default="both")
    parser.add_argument("--work", type=Path, default=Path("pose2sim-work"), help="cache folder (detections, fits)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here (e.g. docs/results_pose2sim.json)")
    parser.add_argument("--data", type=Path, default=None, help="the pose2sim folder (default ../shared/data/videos/pose2sim)")
    parser.add_argument("--max-frames", type=int, default=None, help="only the first frames (quick look)")
    parser.add_argument("--refit", action="store_true", help="fit cam01 again even if cached")
    parser.add_argument("--focal", default="auto", help="cam01 fit's camera, as fit VIDEO --focal: auto | none (weak perspective) | PX | calibrated")
    parser.add_argument("--preset", default="h36m", help="energy weights of the cam01 fit, h36m (as bundlebody fit VIDEO) | kinetics")
    parser.add_argument("--config", type=Path, default=None, help="a settings TOML for the cam01 fit, as fit VIDEO --config")
    parser.add_argument("--lifter", type=Path, default=None, help="the lifter that initialises the cam01 fit, as fit VIDEO --lifter (default: the shipped one)")
    args = parser.parse_args(argv)
    clips = list(CLIPS) if args.clip == "both" else [args.clip]
    results = []
    for clip in clips:
        results.append(run_check(clip, args.work, args.data, max_frames=args.max_frames, refit=args.refit, preset=args.preset, focal=args.focal, config=args.config, lifter=args.lifter,
                                 status=lambda m: print(m, file=sys.stderr, flush=True)))  # fmt: skip
    print(table(results))
    for r in results:
        c = (r["clip_scores"] or {}).get("pa_change_mm")
        if c:
            print(f"{r['clip']}: PA-MPJPE change BA - init {c['mean']:+.1f} mm, {100 * c['level']:.0f}% interval "
                  f"[{c['low']:+.1f}, {c['high']:+.1f}] (paired, {c['block_frames']}-frame block bootstrap over the pooled frames)")  # fmt: skip
    for r in results:
        ref = r["reference"]
        print(f"{r['clip']}: reference {ref['people_per_frame_mean']:.2f} people/frame, median reprojection "
              f"{ref['median_reprojection_px']:.1f} px over all joints, views per joint {ref['views_histogram']}")  # fmt: skip
    if args.json is not None:
        atomic_write_json(args.json, {"benchmark": "pose2sim_check", "command": " ".join(["python", "benchmarks/pose2sim_check.py", *(argv or sys.argv[1:])]),
                                      "results": results})  # fmt: skip
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
