"""Why bundle adjustment loses to its initialiser on the Pose2Sim 4-view check: settings ablation.

Refits cam01 of both Pose2Sim demo clips from the cached detections of ``benchmarks/pose2sim_check.py``
(``--work``, default /tmp/p2s_work) with a list of energy/solver settings and scores every fit like the
check does (12 body joints, PA-MPJPE pooled over matched tracks, mm). Per setting it also reports the
subject's 2D fit (median distance, image px, between the fitted projections and the detections it fitted,
over joints with confidence >= 0.3; ``init`` = the lifter's own camera and pose), the fraction of frames
whose reprojection error is under tau_R (inliers) and whose E_I is truncated at tau_I, and the PA error at
wrists+elbows. Each track's inner min sees the frame's detections that no other track claims, as in
``bundlebody fit VIDEO``. Diagnostic only: nothing here changes a default.

    OMP_NUM_THREADS=1 python benchmarks/pose2sim_ablation.py --work /tmp/p2s_work --json docs/results_pose2sim_ablation.json
    OMP_NUM_THREADS=1 python benchmarks/pose2sim_ablation.py --work /tmp/p2s_work --diagnose
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.camera import project, resolve_focal  # noqa: E402
from bundlebody.config import SolverConfig, preset  # noqa: E402
from bundlebody.eval.metrics import _similarity_align, pa_mpjpe, summarise  # noqa: E402
from bundlebody.experiments.pose2sim_check import (  # noqa: E402
    BODY_JOINTS,
    CLIPS,
    MIN_CONFIDENCE,
    VIEWS,
    cached_detections,
    clip_cameras,
    default_data_root,
    match_reference,
    triangulate_people,
)
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.init.lifter import lifter_initialisation  # noqa: E402
from bundlebody.io.keypoints import KeypointSequence  # noqa: E402
from bundlebody.prior.files import load_pose_prior  # noqa: E402
from bundlebody.video.decode import probe  # noqa: E402
from bundlebody.video.track import candidate_detections, track_keypoints, track_people  # noqa: E402

ARMS = (7, 8, 9, 10)  # elbows, wrists
SUBJECT_TRACK = {"single": 1, "multi": 2}
"""The demo's subject among cam01's tracks (as in docs/RESULTS.md; the tracker's order at full frame rate)."""


def settings() -> dict[str, dict]:
    """name -> {weights, solver, step (frame subsampling)}."""
    # Rows without "focal" fit with weak perspective (the paper's camera).
    k = preset("kinetics").with_terms("R,P,T")
    h = preset("h36m").with_terms("R,P,T")
    s = SolverConfig()
    out = {
        "kinetics R,P,T": dict(weights=k),
        "kinetics R,P": dict(weights=k.with_terms("R,P")),
        "kinetics R only": dict(weights=k.with_terms("R")),
        "kinetics, no tau_I": dict(weights=replace(k, tau_I=None)),
        "kinetics, no tau_R/tau_I": dict(weights=replace(k, tau_I=None, tau_R=None)),
        "kinetics, Huber (no hinge)": dict(weights=replace(k, reprojection="huber")),
        "kinetics, hinge 5 image px": dict(weights=replace(k, hinge_px=5.0 * 450.0 / 1920.0)),
        "kinetics, lambda_I 10 (h36m)": dict(weights=replace(k, lambda_I=10.0, lambda_beta=0.2)),
        "kinetics, lambda_I 10, no tau_I": dict(weights=replace(k, lambda_I=10.0, lambda_beta=0.2, tau_I=None)),
        "kinetics, no GMM prior": dict(weights=k, no_prior=True),
        "kinetics, temporal x4 (fps^2)": dict(weights=replace(k, lambda_1=4 * k.lambda_1, lambda_2=4 * k.lambda_2, lambda_3=4 * k.lambda_3)),
        "kinetics, temporal x0.25": dict(weights=replace(k, lambda_1=k.lambda_1 / 4, lambda_2=k.lambda_2 / 4, lambda_3=k.lambda_3 / 4)),
        "kinetics, every 2nd frame (30 fps)": dict(weights=k, step=2),
        "kinetics, 10 iterations": dict(weights=k, solver=replace(s, max_iterations=10)),
        "kinetics, 300 iterations": dict(weights=k, solver=replace(s, max_iterations=300, relative_tolerance=1e-7)),
        "kinetics, lambda_1 0 (no 3D smoothness)": dict(weights=replace(k, lambda_1=0.0)),
        "kinetics, lambda_2 0 (no 2D smoothness)": dict(weights=replace(k, lambda_2=0.0)),
        "kinetics, lambda_2 1e-4 (h36m value)": dict(weights=replace(k, lambda_2=1e-4)),
        "kinetics, lambda_3 0 (no camera smoothness)": dict(weights=replace(k, lambda_3=0.0)),
        "kinetics, oracle 2D": dict(weights=k, oracle=True),
        "kinetics R,P, oracle 2D": dict(weights=k.with_terms("R,P"), oracle=True),
        "h36m R,P,T, perspective f auto (shipped)": dict(weights=h, focal="auto"),
        "h36m R,P,T, perspective f calibrated": dict(weights=h, focal="calibrated"),
        "h36m R,P,T, weak perspective": dict(weights=h),
        "kinetics R,P,T, perspective f auto": dict(weights=k, focal="auto"),
        "h36m, oracle 2D": dict(weights=h, oracle=True),
        "h36m, perspective f calibrated, oracle 2D": dict(weights=h, oracle=True, focal="calibrated"),
        "h36m R,P": dict(weights=h.with_terms("R,P")),
        "h36m, every 6th frame (10 fps)": dict(weights=h, step=6),
    }
    return out


def _subsample(seq: KeypointSequence, step: int) -> KeypointSequence:
    if step == 1:
        return seq
    return KeypointSequence(keypoints=seq.keypoints[::step], scores=seq.scores[::step], people=seq.people[::step],
                            image_size=seq.image_size, fps=(seq.fps or 60.0) / step, source=seq.source)  # fmt: skip


def _px(pred: np.ndarray, observed: np.ndarray) -> np.ndarray:
    ok = observed[..., 2] >= MIN_CONFIDENCE
    return np.linalg.norm(pred[..., :2] - observed[..., :2], axis=-1)[ok]


def load_clip(clip: str, work: Path, data: Path | None):
    folder = (data or default_data_root()) / CLIPS[clip]
    videos = [folder / "videos" / f"{v}.mp4" for v in VIEWS]
    seqs = [cached_detections(v, work / clip / "detections" / f"{n}.npz") for n, v in zip(VIEWS, videos)]
    infos = [probe(v) for v in videos]
    cameras = clip_cameras(folder, [(int(i.width), int(i.height)) for i in infos])
    reference = triangulate_people(seqs, cameras)
    return seqs[0], cameras[0], reference, (float(infos[0].width), float(infos[0].height))


def run_setting(body, prior, clip_data, spec: dict, clip: str) -> dict:
    seq, camera, reference, image_size = clip_data
    step = spec.get("step", 1)
    seq = _subsample(seq, step)
    frames = np.arange(0, reference.points.shape[0], step)
    ref_pts = reference.points[frames]
    from bundlebody.experiments.pose2sim_check import Reference

    ref = Reference(ref_pts, reference.error_px[frames], reference.views[frames], reference.members[frames])
    tracks = track_people(seq, min_length=min(10, seq.num_frames))
    pooled = {"init": [], "ba": [], "gt": [], "valid": []}
    px_init, px_ba, subj, per_track = [], [], {}, []
    t0 = time.perf_counter()
    subject_track = SUBJECT_TRACK[clip]
    for n, track in enumerate(tracks):
        kp_np = track_keypoints(seq, track)
        # As bundlebody fit VIDEO: every detection of the frame except those another track claims.
        candidates = torch.from_numpy(candidate_detections(seq, tracks, n)).to(torch.float64)
        if spec.get("oracle"):
            # The triangulated reference projected into cam01 replaces the detections (conf 1 where valid).
            matched, _ = match_reference(ref, camera, kp_np)
            ok = np.isfinite(matched).all(-1)
            uv = np.zeros(matched.shape[:2] + (2,))
            if ok.any():
                uv[ok] = camera.project(matched[ok])
            kp_np = np.concatenate([uv, ok[..., None].astype(float)], -1)
            candidates = torch.from_numpy(kp_np[:, None]).to(torch.float64)
        kp = torch.from_numpy(kp_np).to(torch.float64)
        init = lifter_initialisation(body, kp)
        w = spec["weights"]
        focal = spec.get("focal")
        focal_px = float(camera.K[0, 0]) if focal == "calibrated" else resolve_focal(focal, image_size)
        fit = fit_keypoints(body, kp, image_size, w, "lm", spec.get("solver", SolverConfig()), init,
                            None if spec.get("no_prior") else prior, "x", candidates=candidates, focal_px=focal_px)  # fmt: skip
        observed = fit.observed_2d.numpy()
        centre = None if focal_px is None else torch.tensor(image_size, dtype=torch.float64) / 2
        x_init = project(fit.keypoints_3d_init, fit.init.camera, focal_px, centre).numpy()
        x_ba = fit.keypoints_2d.numpy()
        matched, index = match_reference(ref, camera, kp_np if spec.get("oracle") else observed)
        T = fit.frames
        gt = camera.to_camera(matched[:T])
        valid = np.zeros((T, 17), bool)
        valid[:, list(BODY_JOINTS)] = True
        valid &= np.isfinite(gt).all(-1) & (observed[:T, :, 2] > 0).any(-1)[:, None]
        if not valid.any():
            continue
        pooled["init"].append(fit.keypoints_3d_init.numpy()[:T])
        pooled["ba"].append(fit.keypoints_3d.numpy()[:T])
        pooled["gt"].append(np.where(valid[..., None], gt, np.nan))
        pooled["valid"].append(valid)
        pi, pb = _px(x_init, observed), _px(x_ba, observed)
        row = _scores(fit.keypoints_3d_init.numpy()[:T], fit.keypoints_3d.numpy()[:T], gt, valid)
        row.update(px_init=float(np.median(pi)), px_ba=float(np.median(pb)), frames=int(valid.any(1).sum()))
        per_track.append(row)
        px_init.append(pi)
        px_ba.append(pb)
        if n == subject_track:
            e_r = fit.energy_terms["E_R"].numpy()
            e_i = fit.energy_terms["E_I"].numpy()
            has = observed[..., 2].sum(-1) > 0
            subj = {"px_init": float(np.median(pi)), "px_ba": float(np.median(pb)),
                    "inliers": float((e_r[has] < w.lambda_R * w.tau_R * (1 - 1e-9)).mean()) if w.tau_R else 1.0,
                    "ei_truncated": float((e_i[has] >= w.lambda_I * w.tau_I * (1 - 1e-9)).mean()) if w.tau_I else 0.0,
                    "iterations": len(fit.report.iterations),
                    "stop": fit.report.stop_reason}  # fmt: skip
            subj.update(_scores(fit.keypoints_3d_init.numpy()[:T], fit.keypoints_3d.numpy()[:T], gt, valid))
    seconds = time.perf_counter() - t0
    gt = np.concatenate(pooled["gt"])
    valid = np.concatenate(pooled["valid"])
    out = _scores(np.concatenate(pooled["init"]), np.concatenate(pooled["ba"]), gt, valid)
    out.update(px_init=float(np.median(np.concatenate(px_init))), px_ba=float(np.median(np.concatenate(px_ba))),
               frames=int(valid.any(1).sum()), tracks=len(tracks), fit_s=seconds, subject=subj, per_track=per_track)  # fmt: skip
    return out


def _scores(init: np.ndarray, ba: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    out = {}
    for name, pred in (("init", init), ("ba", ba)):
        pred = pred.astype(np.float64)
        out[f"pa_{name}"] = 1000 * summarise(pa_mpjpe(pred, gt, valid))
        # Per-joint error after the same per-frame similarity alignment, at elbows+wrists.
        ok = valid.any(1)
        g = np.where(valid[..., None], gt, 0.0)[ok]
        aligned = _similarity_align(np.nan_to_num(pred[ok]), g, valid[ok])
        err = np.linalg.norm(aligned - g, axis=-1)
        arms = valid[ok][:, list(ARMS)]
        out[f"arms_{name}"] = 1000 * float(err[:, list(ARMS)][arms].mean())
    return out


def diagnose(work: Path, data: Path | None) -> None:
    """Per track: cam01 detections vs the reference's cam01 projection (median px per joint), left/right
    swaps (detection > 20 px nearer the other side's reference), and the lifter's PA error per joint split
    into its systematic part (length of the mean residual over the clip) and by camera axis."""
    from bundlebody.body.rig import rig_keypoints
    from bundlebody.experiments.pose2sim_check import COCO_FLIP

    names = ["nose", "leye", "reye", "lear", "rear", "lsho", "rsho", "lelb", "relb", "lwri", "rwri", "lhip", "rhip",
             "lkne", "rkne", "lank", "rank"]  # fmt: skip
    body = AnnyBody()
    for clip in ("single","multi"):
        seq, cam, ref, size = load_clip(clip, work, data)
        tracks = track_people(seq, min_length=10)
        for n, tr in enumerate(tracks):
            kp = track_keypoints(seq, tr)
            matched, idx = match_reference(ref, cam, kp)
            ok = np.isfinite(matched).all(-1) & (kp[..., 2] >= MIN_CONFIDENCE)
            uv = np.full(matched.shape[:2]+(2,), np.nan); fin = np.isfinite(matched).all(-1)
            uv[fin] = cam.project(matched[fin])
            d = np.linalg.norm(kp[..., :2]-uv, axis=-1)
            dflip = np.linalg.norm(kp[:, COCO_FLIP, :2]-uv, axis=-1)
            # swap: detection nearer the other side's reference projection by > 20 px
            swap = ok & ok[:, COCO_FLIP] & (dflip + 20 < d)
            height = np.nanmedian([np.ptp(f[f[:,2]>=.3,1]) for f in kp if (f[:,2]>=.3).sum()>1])
            print(f"{clip} track {n}: height {height:.0f}px matched {int((idx>=0).sum())} frames; cam01 detection vs reference projection, median px:")
            print("   " + " ".join(f"{names[j]} {np.median(d[ok[:,j],j]):.0f}" for j in BODY_JOINTS))
            print("   swapped frames (L/R, >20px): " + " ".join(f"{names[j]} {int(swap[:,j].sum())}" for j in BODY_JOINTS if swap[:,j].any()) )
            # init systematic offset per joint after PA alignment
            init = lifter_initialisation(body, torch.from_numpy(kp).double())
            rig = body.keypoint_rig(init.shape.double(), "coco17", shape_derivatives=False).to(torch.float64)
            X = rig_keypoints(rig, init.pose.double()).numpy()
            gt = cam.to_camera(matched)
            valid = np.zeros(gt.shape[:2], bool); valid[:, list(BODY_JOINTS)] = True
            valid &= np.isfinite(gt).all(-1)
            f = valid.any(1)
            g = np.where(valid[...,None], gt, 0)[f]
            al = _similarity_align(X[f], g, valid[f])
            r = al - g
            v = valid[f]
            sysoff = np.array([np.linalg.norm(r[v[:,j], j].mean(0)) if v[:,j].any() else np.nan for j in range(17)])
            mean_err = np.array([np.linalg.norm(r[v[:,j], j], axis=-1).mean() if v[:,j].any() else np.nan for j in range(17)])
            print("   init PA per joint mm (systematic |mean residual| / mean error): " + " ".join(f"{names[j]} {1000*sysoff[j]:.0f}/{1000*mean_err[j]:.0f}" for j in BODY_JOINTS))
            # depth vs image-plane split of init PA error (camera axes: z = depth)
            print(f"   init PA residual rms by axis mm: x {1000*np.sqrt(np.mean(r[v][:,0]**2)):.0f} y {1000*np.sqrt(np.mean(r[v][:,1]**2)):.0f} z(depth) {1000*np.sqrt(np.mean(r[v][:,2]**2)):.0f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/p2s_work"))
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--only", default=None, help="comma-separated substrings of setting names")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--diagnose", action="store_true", help="print the 2D / per-joint diagnosis instead")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.diagnose:
        diagnose(args.work, args.data)
        return 0
    body, prior = AnnyBody(), load_pose_prior("cmu")
    clips = {c: load_clip(c, args.work, args.data) for c in CLIPS}
    results = {}
    for name, spec in settings().items():
        if args.only and not any(s.strip() in name for s in args.only.split(",")):
            continue
        row = {c: run_setting(body, prior, clips[c], spec, c) for c in CLIPS}
        results[name] = row
        parts = []
        for c in CLIPS:
            r = row[c]
            tr = " ".join(f"{t['pa_init']:.0f}>{t['pa_ba']:.0f}" for t in r["per_track"])
            sub = r["subject"]
            parts.append(f"{c} {r['pa_init']:5.1f}->{r['pa_ba']:5.1f} arms {r['arms_init']:4.0f}->{r['arms_ba']:4.0f} "
                         f"px {r['px_init']:4.1f}->{r['px_ba']:4.1f} [tracks {tr}] subj px {sub.get('px_init', np.nan):.0f}->{sub.get('px_ba', np.nan):.0f} "
                         f"inl {sub.get('inliers', np.nan):.2f} EItr {sub.get('ei_truncated', np.nan):.2f}")  # fmt: skip
        print(f"{name:<40} " + " | ".join(parts), flush=True)
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
