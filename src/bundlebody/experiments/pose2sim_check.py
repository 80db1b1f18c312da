"""A real 3D check without bought ground truth: Pose2Sim's calibrated 4-view demos (issue 6, item 7).

Pose2Sim ships two demo trials (``Demo_SinglePerson``, ``Demo_MultiPerson``, BSD-3): four synchronised
views (``videos/cam01..04.mp4``, 100 frames, 60 fps, portrait ~1088x1920) and their Qualisys
calibration (``calibration/Calib.qca.txt``). The check:

1. runs the project's default detector (BlazePose, :func:`bundlebody.video.detect.make_detector`) on
   every view, caching ``WORK/<clip>/detections/camXX.npz`` (bundlebody's keypoint format) so reruns
   skip it;
2. per frame, groups the detections of the same person across views (:func:`associate_frame`: greedy
   on the 2-view triangulation reprojection error, one detection per view per person);
3. triangulates every group (:func:`bundlebody.eval.triangulation.triangulate_robust`: confidence
   threshold, largest subset of views that agree) -> a 3D COCO-17 reference in metres;
4. fits cam01 monocularly with the project's own video pipeline (:func:`bundlebody.fit_video.fit_video`,
   with ``bundlebody fit VIDEO``'s defaults: the ``h36m`` preset, ``R,P,T`` terms, a perspective camera
   with ``--focal auto``; other presets and cameras on request), from the cached cam01 detections, into
   ``WORK/<clip>/fit_<preset>_f<focal>``;
5. matches each fitted track, frame by frame, to the reference person whose cam01 projection is
   nearest to the track's fitted 2D detections, and scores ``keypoints3d_init`` (the per-frame lifter)
   and ``keypoints3d`` (bundle adjustment) against it, in cam01's camera axes.

Metrics (:mod:`bundlebody.eval.metrics`), in mm, averaged over the track's frames that have a cam01
observation and a matched reference (and, pooled over the clip, the PA-MPJPE change from init to bundle
adjustment with its paired block-bootstrap interval, :func:`bundlebody.eval.metrics.paired_difference`): PA-MPJPE, and MPJPE after subtracting the pelvis (the mid-hip
point) of each (so global orientation in cam01's axes and the body's scale count). Joints: the 12 body
joints of COCO-17 (shoulders, elbows, wrists, hips, knees, ankles; :data:`BODY_JOINTS`) where the
reference is valid. The five face keypoints are left out of the headline: they span ~15 cm, mostly
measure where a model places its eye and ear vertices against where the detector puts them, and no
standard 3D benchmark set contains them; the all-17 figures are in the JSON too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from bundlebody.camera import resolve_focal
from bundlebody.errors import BundleBodyError
from bundlebody.eval.metrics import mpjpe, pa_mpjpe, paired_difference, proportion_error, summarise
from bundlebody.eval.triangulation import (
    PinholeCamera,
    projection_matrices,
    read_qualisys_calibration,
    reprojection_errors,
    triangulate_dlt,
    triangulate_robust,
)

__all__ = [
    "BODY_JOINTS",
    "CLIPS",
    "Reference",
    "associate_frame",
    "cached_detections",
    "clip_cameras",
    "clip_reference",
    "evaluate_track",
    "match_reference",
    "run_check",
    "triangulate_people",
]

CLIPS = {"single": "Demo_SinglePerson", "multi": "Demo_MultiPerson"}
"""Clip name -> the Pose2Sim demo folder."""
VIEWS = ("cam01", "cam02", "cam03", "cam04")
BODY_JOINTS = tuple(range(5, 17))
BONES: dict[str, tuple[tuple[int, int], ...]] = {
    "upper arm": ((5, 7), (6, 8)), "forearm": ((7, 9), (8, 10)), "thigh": ((11, 13), (12, 14)),
    "shin": ((13, 15), (14, 16)), "shoulders": ((5, 6),), "hips": ((11, 12),), "torso": ((5, 11), (6, 12)),
}  # fmt: skip
"""COCO-17 bones whose length shares :func:`bundlebody.eval.metrics.proportion_error` compares (left and right averaged)."""
"""COCO-17 indices of shoulders, elbows, wrists, hips, knees and ankles (the headline joint set)."""
LEFT_HIP, RIGHT_HIP = 11, 12

MIN_CONFIDENCE = 0.3
"""Detector confidence below which a 2D keypoint is never triangulated (Pose2Sim's own default)."""
ASSOCIATION_PX = 30.0
"""Largest median 2-view reprojection error, px, for two detections to be the same person."""
TRIANGULATION_PX = 25.0
"""Largest reprojection error, px, of any view used for a reference joint."""
MATCH_PX = 60.0
"""Largest median cam01 distance, px, between a track's 2D keypoints and a reference person's projection."""
CHANGE_BLOCK = 10
"""Frames per block in the bootstrap interval of the pooled PA-MPJPE change (1/6 s at the demos' 60 fps;
tracks are concatenated, so a few blocks straddle two tracks)."""


def default_data_root() -> Path:
    """``../shared/data/videos/pose2sim`` next to the repository (override: ``BUNDLEBODY_POSE2SIM``)."""
    env = os.environ.get("BUNDLEBODY_POSE2SIM")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3].parent / "shared" / "data" / "videos" / "pose2sim"


# ---------------------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------------------


def cached_detections(video: Path, path: Path, detector=None, status: Callable[[str], None] | None = None, stop: int | None = None):
    """The video's detections (frames ``< stop``): read from ``path`` if it exists, else detected (BlazePose)
    and written there.

    Returns a :class:`bundlebody.io.keypoints.KeypointSequence`.
    """
    from bundlebody.video.detect import detect_video, make_detector, read_detections, write_detections

    if path.exists():
        return read_detections(path)[1]
    if status:
        status(f"detecting {video}")
    sequence = detect_video(video, detector if detector is not None else make_detector("blazepose"), stop=stop)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_detections(path, sequence)
    return sequence


def clip_cameras(folder: Path, sizes: list[tuple[int, int]] | None = None) -> list[PinholeCamera]:
    """The four cameras of a demo folder, in :data:`VIEWS` order.

    ``sizes``: the videos' ``(width, height)``; a video the size of its calibration is used as is. The
    single-person demo's cam01 and cam02 are 1080 px wide against a calibrated 1088: the camera is kept
    unshifted (shifting its principal point by 4 or 8 px either way changes the median 4-view
    reprojection error by under 1 px with no consistent optimum, so a crop cannot be told from a resample)
    and only the size is updated.
    """
    path = folder / "calibration" / "Calib.qca.txt"
    cameras = read_qualisys_calibration(path)
    missing = [v for v in VIEWS if v not in cameras]
    if missing:
        raise BundleBodyError(f"no camera {', '.join(missing)} (have {', '.join(cameras)})", where=str(path))
    out = []
    for i, view in enumerate(VIEWS):
        camera = cameras[view]
        if sizes is not None and tuple(sizes[i]) != camera.size:
            w, h = sizes[i]
            if h != camera.size[1] or abs(w - camera.size[0]) > 16:
                raise BundleBodyError(f"video {view} is {w}x{h}, calibrated {camera.size[0]}x{camera.size[1]}", where=str(path))
            camera = camera.shifted(0.0, 0.0, size=(int(w), int(h)))
        out.append(camera)
    return out


# ---------------------------------------------------------------------------------------------------------
# Association and triangulation
# ---------------------------------------------------------------------------------------------------------


COCO_FLIP = (0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15)
"""COCO-17 index of each keypoint's left/right counterpart."""


def _pair_cost(a: NDArray, b: NDArray, Pa: NDArray, Pb: NDArray, min_joints: int = 6) -> float:
    """Median over shared confident joints of the 2-view triangulation's mean reprojection error (px),
    the lower of ``b`` as detected and ``b`` with left and right swapped (BlazePose swaps sides now and then
    in one view; the per-joint robust triangulation then drops that view's swapped joints); inf with fewer
    than ``min_joints`` shared joints or a point behind a camera."""
    best = np.inf
    for other in (b, b[list(COCO_FLIP)]):
        shared = (a[:, 2] >= MIN_CONFIDENCE) & (other[:, 2] >= MIN_CONFIDENCE)
        if shared.sum() < min_joints:
            continue
        pts = np.stack([a[shared, :2], other[shared, :2]])
        P = np.stack([Pa, Pb])
        X = triangulate_dlt(pts, np.ones(pts.shape[:2]), P)
        err = reprojection_errors(X, pts, P)
        if np.isfinite(err).all():
            best = min(best, float(np.median(err.mean(0))))
    return best


def associate_frame(people: list[NDArray], projections: NDArray, max_px: float = ASSOCIATION_PX) -> list[dict[int, int]]:
    """Group one frame's detections by person across views.

    Args:
        people: per view ``(P_v, 17, 3)`` keypoints ``[x, y, conf]`` in *undistorted* px.
        projections: ``(V, 3, 4)``.
        max_px: the largest pair cost (median 2-view reprojection error, px) that links two detections.

    Returns:
        groups ``{view: person index}`` with at least two views each, at most one detection per view.
        Greedy: pairs in increasing cost join (or merge) groups when every cross pair is below ``max_px``.
    """
    V = len(people)
    nodes = [(v, p) for v in range(V) for p in range(people[v].shape[0])]
    cost: dict[tuple[tuple[int, int], tuple[int, int]], float] = {}
    edges = []
    for i, (va, pa) in enumerate(nodes):
        for vb, pb in nodes[i + 1 :]:
            if vb == va:
                continue
            c = _pair_cost(people[va][pa], people[vb][pb], projections[va], projections[vb])
            cost[(va, pa), (vb, pb)] = cost[(vb, pb), (va, pa)] = c
            if c <= max_px:
                edges.append((c, (va, pa), (vb, pb)))
    edges.sort(key=lambda e: e[0])
    group_of: dict[tuple[int, int], int] = {}
    groups: dict[int, dict[int, int]] = {}
    next_id = 0
    for _, a, b in edges:
        ga, gb = group_of.get(a), group_of.get(b)
        if ga is not None and ga == gb:
            continue
        members_a = groups[ga] if ga is not None else {a[0]: a[1]}
        members_b = groups[gb] if gb is not None else {b[0]: b[1]}
        if set(members_a) & set(members_b):
            continue
        if any(cost.get(((va, pa), (vb, pb)), np.inf) > max_px for va, pa in members_a.items() for vb, pb in members_b.items()):
            continue
        merged = {**members_a, **members_b}
        if ga is not None:
            target = ga
        elif gb is not None:
            target = gb
        else:
            target, next_id = next_id, next_id + 1
        for g in (ga, gb):
            if g is not None and g != target:
                del groups[g]
        groups[target] = merged
        for v, p in merged.items():
            group_of[(v, p)] = target
    return [groups[g] for g in sorted(groups)]


@dataclass
class Reference:
    """Triangulated people of a clip (T frames, up to M people per frame, V views).

    Attributes:
        points: ``(T, M, 17, 3)`` world metres; NaN for joints not triangulated and padding.
        error_px: ``(T, M, 17)`` mean reprojection error over the views used, px.
        views: ``(T, M, 17)`` int, views used per joint (0 = none).
        members: ``(T, M, V)`` int, each person's detection index per view (-1 = not in that view).
    """

    points: NDArray[np.float64]
    error_px: NDArray[np.float64]
    views: NDArray[np.int64]
    members: NDArray[np.int64]


def triangulate_people(sequences: list, cameras: list[PinholeCamera], *, max_people: int = 8) -> Reference:
    """Associate and triangulate every frame of synchronised detections (``KeypointSequence`` per view)."""
    V = len(cameras)
    T = min(s.num_frames for s in sequences)
    P = projection_matrices(cameras)
    points = np.full((T, max_people, 17, 3), np.nan)
    error = np.full((T, max_people, 17), np.nan)
    views = np.zeros((T, max_people, 17), np.int64)
    members = np.full((T, max_people, V), -1, np.int64)
    for t in range(T):
        people = []
        for v, s in enumerate(sequences):
            kp = s.keypoints[t, : int(s.people[t])].astype(np.float64)
            und = kp.copy()
            und[..., :2] = cameras[v].undistort_pixels(kp[..., :2])
            und[kp[..., 2] <= 0] = 0.0
            people.append(und)
        for m, group in enumerate(associate_frame(people, P)[:max_people]):
            pts = np.zeros((V, 17, 2))
            conf = np.zeros((V, 17))
            for v, p in group.items():
                pts[v] = people[v][p, :, :2]
                conf[v] = people[v][p, :, 2]
                members[t, m, v] = p
            r = triangulate_robust(pts, conf, P, min_confidence=MIN_CONFIDENCE, max_error_px=TRIANGULATION_PX)
            points[t, m], error[t, m], views[t, m] = r.points, r.error_px, r.views
    return Reference(points, error, views, members)


# ---------------------------------------------------------------------------------------------------------
# Matching and scoring
# ---------------------------------------------------------------------------------------------------------


def match_reference(reference: Reference, camera: PinholeCamera, observed: NDArray, max_px: float = MATCH_PX,
                    first_frame: int = 0) -> tuple[NDArray, NDArray]:  # fmt: skip
    """Per frame, the reference person nearest to a track's 2D keypoints in ``camera``.

    Args:
        reference: the clip's :class:`Reference`.
        camera: the fitted view's camera (cam01).
        observed: ``(T, 17, 3)`` the track's fitted detections ``[x, y, conf]`` px (``observed2d``).
        max_px: largest median distance (over the confident joints both have) to accept a match.
        first_frame: the clip frame of ``observed[0]`` (a track's fit covers its own span; fits file
            ``first_frame``).

    Returns:
        ``(T, 17, 3)`` the matched person's world points (NaN where unmatched) and ``(T,)`` its index
        (-1 where unmatched), both aligned with ``observed``.
    """
    first_frame = int(first_frame)
    T = max(0, min(observed.shape[0], reference.points.shape[0] - first_frame))
    out = np.full((observed.shape[0], 17, 3), np.nan)
    index = np.full(observed.shape[0], -1, np.int64)
    for t in range(T):
        seen = observed[t, :, 2] >= MIN_CONFIDENCE
        if not seen.any():
            continue
        best, best_d = -1, np.inf
        for m in range(reference.points.shape[1]):
            X = reference.points[first_frame + t, m]
            ok = seen & np.isfinite(X).all(-1)
            if ok.sum() < 4:
                continue
            uv = camera.project(X[ok])
            d = float(np.nanmedian(np.linalg.norm(uv - observed[t, ok, :2], axis=-1)))
            if d < best_d:
                best, best_d = m, d
        if best >= 0 and best_d <= max_px:
            out[t], index[t] = reference.points[first_frame + t, best], best
    return out, index


def _scores(pred: NDArray, gt: NDArray, valid: NDArray) -> dict[str, float]:
    """PA-MPJPE and pelvis-aligned MPJPE (mm) of ``pred`` vs ``gt`` ``(T, J, 3)`` over ``valid`` ``(T, J)``."""
    pa = pa_mpjpe(pred, gt, valid)
    pelvis_ok = valid[:, LEFT_HIP] & valid[:, RIGHT_HIP]
    p = pred - 0.5 * (pred[:, LEFT_HIP] + pred[:, RIGHT_HIP])[:, None]
    g = gt - 0.5 * (gt[:, LEFT_HIP] + gt[:, RIGHT_HIP])[:, None]
    g = np.where(pelvis_ok[:, None, None], g, np.nan)
    root = mpjpe(p, g, valid, align="none")
    return {"pa_mpjpe_mm": 1000 * summarise(pa), "mpjpe_pelvis_mm": 1000 * summarise(root)}


def evaluate_track(fits: dict, reference_world: NDArray, camera: PinholeCamera, joints: tuple[int, ...] = BODY_JOINTS) -> dict:
    """Score one fitted track against its matched reference.

    Args:
        fits: the track's ``fits.npz`` arrays (``keypoints3d``, ``keypoints3d_init``, ``observed2d``).
        reference_world: ``(T, 17, 3)`` matched reference, world metres (NaN = none).
        camera: the fitted view's camera: the reference is moved into its axes (x right, y down, z forward).
        joints: COCO-17 indices scored.

    Returns:
        ``frames`` evaluated, ``joints`` (valid joint-frames), and for ``init`` and ``ba``:
        ``pa_mpjpe_mm``, ``mpjpe_pelvis_mm`` and ``proportion_error_pct`` (the mean over :data:`BONES` of
        :func:`bundlebody.eval.metrics.proportion_error`: the shape's proportions against the reference's).
    """
    ba = np.asarray(fits["keypoints3d"], np.float64)
    init = np.asarray(fits["keypoints3d_init"], np.float64)
    observed = np.asarray(fits["observed2d"], np.float64)
    T = min(ba.shape[0], reference_world.shape[0])
    gt = camera.to_camera(reference_world[:T])
    frame_ok = (observed[:T, :, 2] > 0).any(-1)
    valid = np.zeros((T, 17), bool)
    valid[:, list(joints)] = True
    valid &= np.isfinite(gt).all(-1) & frame_ok[:, None]
    gt = np.where(valid[..., None], gt, np.nan)
    out = {"frames": int(valid.any(1).sum()), "joints": int(valid.sum())}
    out["init"] = _scores(init[:T], gt, valid)
    out["ba"] = _scores(ba[:T], gt, valid)
    for key, points in (("init", init), ("ba", ba)):  # the body's proportions (its shape), whatever its size
        seen = np.where(frame_ok[:, None, None], points[:T], np.nan)
        out[key]["proportion_error_pct"] = float(np.mean(proportion_error(seen, gt, tuple(BONES.values()))))
    return out


# ---------------------------------------------------------------------------------------------------------
# The whole check
# ---------------------------------------------------------------------------------------------------------


def _fit_cam01(video: Path, detections: Path, out: Path, max_frames: int | None, status, preset_name: str = "h36m",
               focal_px: float | None = None, config: Path | None = None, lifter: Path | None = None) -> dict:  # fmt: skip
    """``bundlebody fit VIDEO --detections FILE [--preset NAME] [--config TOML] [--lifter PATH]`` with the CLI's
    other defaults (R,P,T, cmu prior)."""
    from bundlebody.init.lifter import LifterInitialiser, load_lifter

    if lifter is not None:
        load_lifter(lifter)  # a bad file is refused here, naming it, before any track is fitted (then cached)

    from bundlebody.body.anny import AnnyBody
    from bundlebody.config import SolverConfig, load_settings, preset
    from bundlebody.fit_video import fit_video
    from bundlebody.prior.files import load_pose_prior

    weights, solver = preset(preset_name).with_terms("R,P,T"), SolverConfig()
    if config is not None:
        weights, solver = load_settings(config, weights, solver)
    if status:
        status(f"fitting {video} (cam01, {preset_name}) into {out}")
    return fit_video(video, out, AnnyBody(), weights, solver, load_pose_prior("cmu"), preset_name, detections,
                     max_frames=max_frames, focal=focal_px, initialise=LifterInitialiser(lifter))  # fmt: skip


def clip_reference(clip: str, work: Path, data_root: Path | None = None, max_frames: int | None = None,
                   status: Callable[[str], None] | None = None):  # fmt: skip
    """A demo clip's 4-view reference (steps 1-3 of the module docstring), detections cached in ``work/<clip>``.

    Returns ``(folder, videos, detections_dir, cameras, sizes, reference)``: the clip's folder, its four
    videos, the cache of their detections, their cameras (:class:`PinholeCamera`) and ``(width, height)`` px, and the
    triangulated :class:`Reference`."""
    from bundlebody.video.decode import probe

    if clip not in CLIPS:
        raise BundleBodyError(f"unknown clip {clip!r} (have {', '.join(CLIPS)})", where="--clip")
    folder = (data_root or default_data_root()) / CLIPS[clip]
    if not folder.exists():
        raise BundleBodyError("Pose2Sim demo folder not found", where=str(folder))
    work = Path(work) / clip
    videos = [folder / "videos" / f"{v}.mp4" for v in VIEWS]
    det_dir = work / ("detections" if max_frames is None else f"detections_{max_frames}")
    sequences = [cached_detections(video, det_dir / f"{v}.npz", status=status, stop=max_frames) for v, video in zip(VIEWS, videos)]
    infos = [probe(video) for video in videos]
    sizes = [(int(i.width), int(i.height)) for i in infos]
    cameras = clip_cameras(folder, sizes)
    return folder, videos, det_dir, cameras, sizes, triangulate_people(sequences, cameras)


def run_check(
    clip: str,
    work: Path,
    data_root: Path | None = None,
    *,
    max_frames: int | None = None,
    refit: bool = False,
    preset: str = "h36m",
    focal: str = "auto",
    status: Callable[[str], None] | None = None,
    config: Path | None = None,
    lifter: Path | None = None,
) -> dict:
    """Run the check on one demo clip (``"single"`` or ``"multi"``); caches in ``work/<clip>``.

    ``max_frames``: only the first frames (a quick test; cached apart, in ``detections_<N>`` and ``fit_<N>``).
    ``refit``: fit cam01 again even if ``work/<clip>/fit_<preset>/summary.json`` exists.
    ``preset``: the energy weights of the cam01 fit (``bundlebody fit VIDEO --preset``).
    ``focal``: its camera, as ``bundlebody fit VIDEO --focal`` (``"auto"``: perspective with the video's
    longest side as focal length; ``"none"``: weak perspective; px), or ``"calibrated"`` (cam01's calibrated
    focal length). ``config``: a settings TOML for the fit (``bundlebody fit --config``; cached apart, by its name).
    ``lifter``: the lifter that initialises the fit (``bundlebody fit VIDEO --lifter``; default the shipped one;
    cached apart, by the file's name).

    Returns a JSON-ready dict: the reference's quality (``reference``), per track scores (``tracks``) and
    the clip's pooled scores (``clip``: per-frame errors pooled over matched tracks), in mm and px.
    """
    import json

    folder, videos, det_dir, cameras, sizes, reference = clip_reference(clip, work, data_root, max_frames, status)
    work = Path(work) / clip

    focal_px = float(cameras[0].K[0, 0]) if focal == "calibrated" else resolve_focal(focal, sizes[0])
    name = f"fit_{preset}_f{focal}" + ("" if max_frames is None else f"_{max_frames}") + ("" if config is None else f"_{Path(config).stem}") + (
        "" if lifter is None else f"_lifter-{Path(lifter).stem}")
    fit_dir = work / name
    if refit or not (fit_dir / "summary.json").exists():
        _fit_cam01(videos[0], det_dir / "cam01.npz", fit_dir, max_frames, status, preset, focal_px, config, lifter)
    summary = json.loads((fit_dir / "summary.json").read_text())

    tracks = []
    pooled: dict[str, list] = {"init": [], "ba": [], "gt": [], "valid": []}
    used_error, used_views = [], []
    for row in summary["tracks"]:
        with np.load(fit_dir / row["fits"]) as f:
            fits = {k: f[k] for k in ("keypoints3d", "keypoints3d_init", "observed2d")}
            first = int(f["first_frame"]) if "first_frame" in f.files else 0
        matched, index = match_reference(reference, cameras[0], fits["observed2d"], first_frame=first)
        result = {"id": row["id"], "tracked_frames": row["tracked_frames"], "matched_frames": int((index >= 0).sum()),
                  "E_norm": row["E_norm"]}  # fmt: skip
        if result["matched_frames"] == 0:
            result["status"] = "no reference person (not seen consistently by two other views)"
            tracks.append(result)
            continue
        result["status"] = "matched"
        result["body"] = evaluate_track(fits, matched, cameras[0], BODY_JOINTS)
        result["all17"] = evaluate_track(fits, matched, cameras[0], tuple(range(17)))
        tracks.append(result)
        T = min(fits["keypoints3d"].shape[0], matched.shape[0])
        gt = cameras[0].to_camera(matched[:T])
        valid = np.zeros((T, 17), bool)
        valid[:, list(BODY_JOINTS)] = True
        valid &= np.isfinite(gt).all(-1) & (fits["observed2d"][:T, :, 2] > 0).any(-1)[:, None]
        pooled["init"].append(fits["keypoints3d_init"][:T])
        pooled["ba"].append(fits["keypoints3d"][:T])
        pooled["gt"].append(np.where(valid[..., None], gt, np.nan))
        pooled["valid"].append(valid)
        m = index[:T]
        track_error, track_views = [], []
        for t in np.flatnonzero(m >= 0):
            joints = valid[t]
            track_error.extend(reference.error_px[first + t, m[t], joints].tolist())
            track_views.extend(reference.views[first + t, m[t], joints].tolist())
        result["reference_median_px"] = float(np.median(track_error)) if track_error else None
        result["reference_mean_views"] = float(np.mean(track_views)) if track_views else None
        used_error.extend(track_error)
        used_views.extend(track_views)
    clip_scores = None
    if pooled["gt"]:
        gt = np.concatenate(pooled["gt"])
        valid = np.concatenate(pooled["valid"])
        init_kp = np.concatenate(pooled["init"]).astype(np.float64)
        ba_kp = np.concatenate(pooled["ba"]).astype(np.float64)
        change = paired_difference(pa_mpjpe(init_kp, gt, valid), pa_mpjpe(ba_kp, gt, valid), block=CHANGE_BLOCK)
        clip_scores = {"frames": int(valid.any(1).sum()), "joints": int(valid.sum()),
                       "init": _scores(init_kp, gt, valid), "ba": _scores(ba_kp, gt, valid),
                       "pa_change_mm": {"mean": 1000 * change.mean, "low": 1000 * change.low, "high": 1000 * change.high,
                                        "level": change.level, "block_frames": change.block}}  # fmt: skip
    all_views = reference.views[reference.views > 0]
    all_err = reference.error_px[reference.views > 0]
    people = (reference.views.sum(-1) > 0).sum(-1)
    ref = {
        "frames": int(reference.points.shape[0]),
        "people_per_frame_mean": float(people.mean()),
        "people_per_frame_max": int(people.max()) if people.size else 0,
        "median_reprojection_px": float(np.median(all_err)) if all_err.size else None,
        "views_histogram": {str(k): int((all_views == k).sum()) for k in range(2, len(VIEWS) + 1)},
        "evaluated_median_reprojection_px": float(np.median(used_error)) if used_error else None,
        "evaluated_mean_views": float(np.mean(used_views)) if used_views else None,
        "thresholds": {"min_confidence": MIN_CONFIDENCE, "association_px": ASSOCIATION_PX,
                       "triangulation_px": TRIANGULATION_PX, "match_px": MATCH_PX},  # fmt: skip
    }
    return {"clip": clip, "folder": str(folder), "fit_dir": str(fit_dir), "preset": preset, "focal_px": focal_px, "joints": "12 body joints (COCO 5-16)",
            "reference": ref, "tracks": tracks, "clip_scores": clip_scores}  # fmt: skip

