"""The peer as a benchmark row (issue 15 item 5): BlazePose's own per-frame 3D (``pose_world_landmarks``,
mediapipe 0.10.21, full model, tracking mode) scored in the Pose2Sim 4-view check on the same frames, the same
person and the same 12 joints as our per-frame lifter and our bundle adjustment.

BlazePose gives one person per frame; each of its frames is matched to the reference person nearest to its
2D landmarks in cam01 (as our tracks are, ``eval.pose2sim_check.match_reference``), and scored where one of
our tracks is matched to the same person in the same frame. The reference is triangulated from BlazePose's
own 2D keypoints, so its joint definitions favour the peer.

mediapipe is never part of bundlebody's install: this script makes a virtual environment for it
(``--venv``, default ``WORK/venv-mediapipe``: ``python3.11 -m venv`` + ``pip install mediapipe==0.10.21``, about
1.2 GB with jax and OpenCV) and runs ``benchmarks/blazepose_world.py`` there.

    OMP_NUM_THREADS=1 python benchmarks/pose2sim_peer.py --work /tmp/p2s_work [--json docs/results_pose2sim_peer.json]

``--work`` is ``benchmarks/pose2sim_check.py``'s cache (detections and cam01 fits are reused or made).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from bundlebody.eval.metrics import pa_mpjpe, paired_difference, summarise
from bundlebody.experiments.pose2sim_check import BODY_JOINTS, CHANGE_BLOCK, CLIPS, clip_reference, match_reference, run_check

ROOT = Path(__file__).resolve().parent
BLAZE_TO_COCO = [0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28]
"""BlazePose's 33 landmarks -> COCO-17 (nose, eye centres, ears, shoulders, elbows, wrists, hips, knees, ankles)."""
MEDIAPIPE = "mediapipe==0.10.21"


def ensure_venv(venv: Path) -> Path:
    python = venv / "bin" / "python"
    if python.exists() and subprocess.call([str(python), "-c", "import mediapipe, cv2"], stderr=subprocess.DEVNULL) == 0:
        return python
    print(f"making {venv} with {MEDIAPIPE} (once)", file=sys.stderr, flush=True)
    subprocess.check_call(["python3.11", "-m", "venv", str(venv)])
    subprocess.check_call([str(python), "-m", "pip", "install", "-q", MEDIAPIPE])
    return python


def peer_landmarks(python: Path, video: Path, out: Path) -> dict:
    if not out.exists():
        partial = out.with_suffix(".partial.npz")
        subprocess.check_call([str(python), str(ROOT / "blazepose_world.py"), str(video), str(partial)])
        partial.replace(out)
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def compare(clip: str, work: Path, python: Path) -> dict:
    result = run_check(clip, work, status=lambda m: print(m, file=sys.stderr, flush=True))
    _, videos, _, cameras, _, reference = clip_reference(clip, work)
    peer = peer_landmarks(python, videos[0], Path(work) / clip / "blazepose_world.npz")
    T = int(peer["frames"])
    observed = peer["image"][:, BLAZE_TO_COCO].copy()
    observed[~peer["found"]] = 0.0
    peer_3d = peer["world"][:, BLAZE_TO_COCO]
    _, peer_match = match_reference(reference, cameras[0], observed)

    fit_dir = Path(result["fit_dir"])
    summary = json.loads((fit_dir / "summary.json").read_text())
    ours: list[tuple[int, int, dict, np.ndarray]] = []
    for row in summary["tracks"]:
        with np.load(fit_dir / row["fits"]) as f:
            fits = {k: f[k] for k in ("keypoints3d", "keypoints3d_init", "observed2d")}
            first = int(f["first_frame"]) if "first_frame" in f.files else 0
        _, index = match_reference(reference, cameras[0], fits["observed2d"], first_frame=first)
        ours.append((row["id"], first, fits, index))

    rows = {"peer": [], "init": [], "ba": [], "gt": []}
    tracks_used: dict[int, int] = {}
    for t in range(min(T, reference.points.shape[0])):
        person = peer_match[t]
        if person < 0:
            continue
        for track_id, first, fits, index in ours:
            local = t - first
            if 0 <= local < index.shape[0] and index[local] == person and (fits["observed2d"][local, :, 2] > 0).any():
                rows["peer"].append(peer_3d[t])
                rows["init"].append(fits["keypoints3d_init"][local])
                rows["ba"].append(fits["keypoints3d"][local])
                rows["gt"].append(cameras[0].to_camera(reference.points[t, person]))
                tracks_used[track_id] = tracks_used.get(track_id, 0) + 1
                break
    if not rows["gt"]:
        return {"clip": clip, "frames": 0}
    gt = np.asarray(rows["gt"], np.float64)
    valid = np.zeros(gt.shape[:2], bool)
    valid[:, list(BODY_JOINTS)] = True
    valid &= np.isfinite(gt).all(-1) & np.isfinite(np.asarray(rows["peer"])).all(-1)
    per = {k: pa_mpjpe(np.asarray(rows[k], np.float64), gt, valid) for k in ("peer", "init", "ba")}
    out = {"clip": clip, "frames": int(valid.any(1).sum()), "tracks_matched": tracks_used,
           "peer_frames_found": int(peer["found"].sum()), "peer_landmark_fps": float(T / max(float(peer["seconds"]), 1e-9)),
           "pa_mpjpe_mm": {k: 1000 * summarise(v) for k, v in per.items()}}  # fmt: skip
    for k in ("init", "ba"):
        d = paired_difference(per["peer"], per[k], block=CHANGE_BLOCK)
        out[f"{k}_minus_peer_mm"] = {"mean": 1000 * d.mean, "low": 1000 * d.low, "high": 1000 * d.high}
        out[f"{k}_vs_peer_percent"] = 100 * (out["pa_mpjpe_mm"][k] / out["pa_mpjpe_mm"]["peer"] - 1)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, default=Path("pose2sim-work"))
    parser.add_argument("--venv", type=Path, default=None, help="the mediapipe venv (default WORK/venv-mediapipe)")
    parser.add_argument("--clip", choices=["single", "multi", "both"], default="both")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    python = ensure_venv(args.venv or args.work / "venv-mediapipe")
    results = [compare(c, args.work, python) for c in (CLIPS if args.clip == "both" else [args.clip])]
    print(f"{'clip':<7} {'frames':>6} | PA-MPJPE (mm) BlazePose 3D   lifter    BA | BA vs BlazePose")
    for r in results:
        if not r["frames"]:
            print(f"{r['clip']:<7} no frame where BlazePose and a track see the same person")
            continue
        s, d = r["pa_mpjpe_mm"], r["ba_minus_peer_mm"]
        print(f"{r['clip']:<7} {r['frames']:>6} |               {s['peer']:6.1f}   {s['init']:6.1f} {s['ba']:5.1f} | "
              f"{r['ba_vs_peer_percent']:+.1f}% ({d['mean']:+.1f} mm, 95% [{d['low']:+.1f}, {d['high']:+.1f}]); tracks {r['tracks_matched']}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "pose2sim_peer", "peer": MEDIAPIPE + " pose_world_landmarks, full model, tracking",
                                         "results": results}, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
