"""The paper's ablation (Table 1) on free real motion: benchmark clips and the rows init, E_R, E_R+E_P, E_R+E_P+E_T.

A clip: a real mocap sequence (shared npz format) resampled to ``fps``, retargeted onto the body model
(so the observed keypoints are the model's COCO-17, as detectors give), seen by a seeded virtual
pinhole camera (azimuth anywhere, elevation 0-30 deg, distance 3.5-7 m, focal 900-1600 px, 1280 x 720
px, optionally a slowly orbiting camera), observed by ``gt`` or ``detector`` (``eval.observations``).

Ground truth is the **raw** motion: errors are on the 12 limb joints of the fitted body's std17 against
the source's own std17 joints (aligned on the hips' midpoint; PA-MPJPE per frame with scale), the fitted body's
std17 placed by the source's learned joint convention (``motion.conventions``, fitted on training sequences
only; the model's bone heads for a source without one); ``floor_*``: the retargeted truth scored the same way,
the part of every error that is the skeletons' difference. And, so the retargeting residual stays visible, all
COCO-17 keypoints are also scored against the retargeted body (``*_vs_retargeted``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from bundlebody.body.conventions import apply_convention
from bundlebody.body.model import LIMB12_STD17, BodyModel, KeypointRig
from bundlebody.body.rig import rig_keypoints
from bundlebody.body.rotations import rotvec_to_rotmat, rotmat_to_rotvec
from bundlebody.config import PRESETS, EnergyWeights, SolverConfig
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.eval import metrics
from bundlebody.eval.observations import DetectorNoise, detector_observations, gt_observations
from bundlebody.fitting import fit_keypoints, initialise_with_trust
from bundlebody.motion.conventions import convention_for, source_of
from bundlebody.motion.npz import read_npz
from bundlebody.motion.retarget import camera_targets, retarget
from bundlebody.solve.problem import BodyParams

ROWS: tuple[str, ...] = ("init", "E_R", "E_R+E_P", "E_R+E_P+E_T")
STD17_HIPS = [1, 5]
ROW_TERMS = {"E_R": "R", "E_R+E_P": "RP", "E_R+E_P+E_T": "RPT"}
IMAGE_SIZE = (1280.0, 720.0)


@dataclass(frozen=True)
class BenchmarkClip:
    """One benchmark clip.

    Attributes:
        name: the sequence's file stem; path: its file.
        fps: frames per second after resampling.
        observations: ``(T, 17, 3)`` [x, y, conf] px.
        raw_std17: ``(T, 17, 3)`` the source's own joints, camera frame, m (NaN where missing).
        retargeted_coco: ``(T, 17, 3)`` the retargeted body's COCO-17 keypoints, camera frame, m.
        valid: ``(T,)`` frames usable as ground truth (not glitches).
        retarget_residual_mm: median retargeting residual on the limb joints, mm.
        image_size: (width, height) px.
        retargeted_std17: ``(T, 17, 3)`` the retargeted body's std17 in the source's convention
            (:func:`evaluation_rig`), camera frame, m; None: no floor is reported.
    """

    name: str
    path: str
    fps: float
    observations: np.ndarray
    raw_std17: np.ndarray
    retargeted_coco: np.ndarray
    valid: np.ndarray
    retarget_residual_mm: float
    image_size: tuple[float, float] = IMAGE_SIZE
    retargeted_std17: np.ndarray | None = None

    @property
    def source(self) -> str:
        """The corpus source the sequence comes from (its folder's name)."""
        return source_of(self.path)


def evaluation_rig(body: BodyModel, shape: torch.Tensor, source: str) -> KeypointRig:
    """The float64 std17 rig a fit of ``source`` is scored with: the source's joint convention when one is shipped
    for this body model, else the model's own bone heads."""
    rig = body.keypoint_rig(torch.as_tensor(shape, dtype=torch.float64), "std17", shape_derivatives=False).to(torch.float64)
    convention = convention_for(rig, source)
    return rig if convention is None else apply_convention(rig, convention)


def _view_rotations(T: int, rng: np.random.Generator, moving: bool) -> np.ndarray:
    """``(T, 3, 3)`` camera-frame rotations: azimuth about the vertical (y) axis, then elevation about x."""
    azimuth = rng.uniform(0, 2 * math.pi) + (np.linspace(0, rng.uniform(-0.5, 0.5), T) if moving else np.zeros(T))
    elevation = np.deg2rad(rng.uniform(0, 30))
    yaw = np.zeros((T, 3))
    yaw[:, 1] = azimuth
    pitch = np.array([-elevation, 0.0, 0.0])  # looking down at the person: rotate the world up-and-away
    R = rotvec_to_rotmat(torch.from_numpy(pitch)).numpy() @ rotvec_to_rotmat(torch.from_numpy(yaw)).numpy()
    return R


def make_benchmark_clip(
    body: BodyModel,
    path: Path,
    observation: str = "detector",
    fps: float = 10.0,
    seed: int = 0,
    moving_camera: bool = True,
    max_frames: int | None = None,
    noise: DetectorNoise = DetectorNoise(),
) -> BenchmarkClip:
    """Build one benchmark clip from a shared-format npz sequence (see the module docstring)."""
    if observation not in ("gt", "detector"):
        raise ValueError(f"observation must be 'gt' or 'detector', got {observation!r}")
    motion = read_npz(Path(path))
    raw, glitch, out_fps = camera_targets(motion, fps, max_frames)
    target = retarget(body, motion, fps=fps, max_frames=max_frames)
    T = target.num_frames
    rng = np.random.default_rng(seed)
    R = _view_rotations(T, rng, moving_camera)
    centre = np.nanmean(target.translation, 0)
    distance = rng.uniform(3.5, 7.0)
    focal = rng.uniform(900, 1600)
    place = np.array([0.0, 0.0, distance])
    principal = np.array(IMAGE_SIZE) / 2 + rng.uniform(-80, 80, size=2)
    # Re-view the world: X' = R (X - centre) + place, for the raw joints and the retargeted body alike.
    offset = place - np.einsum("tij,j->ti", R, centre)
    raw_view, coco, std17 = view_retargeted(body, target, raw, R, offset, source_of(path))
    projected = focal * coco[..., :2] / coco[..., 2:] + principal
    if observation == "gt":
        obs = gt_observations(projected)
    else:
        obs = detector_observations(projected, coco[..., 2], rng, noise)
    return BenchmarkClip(
        name=Path(path).stem, path=str(path), fps=out_fps, observations=obs, raw_std17=raw_view,
        retargeted_coco=coco, valid=target.valid & ~glitch[:T], retarget_residual_mm=_residual(target, glitch),
        retargeted_std17=std17,
    )  # fmt: skip


def view_retargeted(
    body: BodyModel, target, raw: np.ndarray, R: np.ndarray, offset: np.ndarray, source: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The raw joints ``(T, 17, 3)``, the retargeted body's COCO-17 keypoints and its std17 in ``source``'s
    convention (:func:`evaluation_rig`), all moved by ``X' = R X + offset`` (``R (T, 3, 3)``, ``offset (T, 3)``,
    from the retargeting's camera frame to the viewing camera's), metres."""
    raw_view = np.einsum("tij,tkj->tki", R, raw) + offset[:, None]
    pose = target.pose.copy()
    root = rotvec_to_rotmat(torch.from_numpy(pose[:, 0])).numpy()
    pose[:, 0] = rotmat_to_rotvec(torch.from_numpy(R @ root)).numpy()
    translation = np.einsum("tij,tj->ti", R, target.translation) + offset
    rig = body.keypoint_rig(torch.as_tensor(target.shape, dtype=torch.float64), "coco17", shape_derivatives=False)
    coco = rig_keypoints(rig.to(torch.float64), torch.from_numpy(pose), torch.from_numpy(translation)).numpy()
    std17 = rig_keypoints(evaluation_rig(body, torch.as_tensor(target.shape), source), torch.from_numpy(pose),
                          torch.from_numpy(translation)).numpy()  # fmt: skip
    return raw_view, coco, std17


def _residual(target, glitch: np.ndarray) -> float:
    valid = target.valid & ~glitch[: target.num_frames]
    residual = target.residual_mm[valid][:, list(LIMB12_STD17)]
    return float(np.nanmedian(residual)) if residual.size else float("nan")


def _row_errors(body: BodyModel, params: BodyParams, clip: BenchmarkClip, coco_fit: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame errors of one row's fit (mm), limb joints vs the raw motion and COCO-17 vs the retargeted body."""
    rig = evaluation_rig(body, params.shape, clip.source)
    std17 = rig_keypoints(rig, params.pose.to(torch.float64)).numpy()
    limbs = list(LIMB12_STD17)
    # Aligned on the hips' midpoint: both skeletons define hips, while the mocap pelvis sits several cm
    # from the body model's root (a pelvis alignment would charge that definition gap to every joint).
    centred = lambda X: X - X[:, STD17_HIPS].mean(1, keepdims=True)  # noqa: E731
    gt, pred = centred(clip.raw_std17), centred(std17)
    valid = np.repeat(clip.valid[:, None], len(limbs), 1)
    truth = pred * np.nan if clip.retargeted_std17 is None else centred(clip.retargeted_std17)
    hips = [11, 12]
    coco_gt = clip.retargeted_coco - clip.retargeted_coco[:, hips].mean(1, keepdims=True)
    coco_pred = coco_fit - coco_fit[:, hips].mean(1, keepdims=True)
    return {
        "mpjpe": 1000 * metrics.mpjpe(pred[:, limbs], gt[:, limbs], valid, align="none"),
        "pa_mpjpe": 1000 * metrics.pa_mpjpe(pred[:, limbs], gt[:, limbs], valid),
        "accel": 1000 * metrics.acceleration_error(pred[:, limbs], gt[:, limbs], valid, align="none"),
        "ordinal": (pred[:, limbs], gt[:, limbs], valid),
        "mpjpe_vs_retargeted": 1000 * metrics.mpjpe(coco_pred, coco_gt, np.repeat(clip.valid[:, None], 17, 1), align="none"),
        "floor_mpjpe": 1000 * metrics.mpjpe(truth[:, limbs], gt[:, limbs], valid, align="none"),
        "floor_pa_mpjpe": 1000 * metrics.pa_mpjpe(truth[:, limbs], gt[:, limbs], valid),
    }


def _summaries(per_frame: Sequence[dict], seconds: float, frames: int) -> dict[str, float]:
    cat = lambda k: np.concatenate([p[k] for p in per_frame])  # noqa: E731
    correct = compared = 0
    for p in per_frame:
        counts = metrics.ordinal_depth_counts(*p["ordinal"])
        correct, compared = correct + counts.correct, compared + counts.compared
    return {
        "mpjpe_mm": float(np.nanmean(cat("mpjpe"))),
        "pa_mpjpe_mm": float(np.nanmean(cat("pa_mpjpe"))),
        "accel_mm": float(np.nanmean(cat("accel"))),
        "ordinal_depth_acc": float(correct / compared) if compared else float("nan"),
        "ms_per_frame": 1000 * seconds / max(frames, 1),
        "frames": int(sum(np.isfinite(p["mpjpe"]).sum() for p in per_frame)),
        "mpjpe_vs_retargeted_mm": float(np.nanmean(cat("mpjpe_vs_retargeted"))),
        "floor_mpjpe_mm": float(np.nanmean(cat("floor_mpjpe"))),
        "floor_pa_mpjpe_mm": float(np.nanmean(cat("floor_pa_mpjpe"))),
    }


def run_rows(
    body: BodyModel,
    clip: BenchmarkClip,
    initialise: Callable[[BodyModel, torch.Tensor], BodyParams],
    prior: GaussianMixture | None,
    rows: Sequence[str] = ROWS,
    weights: EnergyWeights = PRESETS["h36m"],
    solver: SolverConfig = SolverConfig(),
    focal_px: float | None = None,
) -> tuple[dict[str, dict], dict[str, np.ndarray]]:
    """Every row on one clip: ``({row: summary}, {row: per-frame MPJPE mm})``; ``focal_px``: fit with a
    perspective camera of that focal length about the image centre (None: weak perspective). With
    ``weights.init_trust_m`` set, ``initialise`` must be a :class:`bundlebody.init.lifter.LifterInitialiser`."""
    keypoints = torch.from_numpy(clip.observations)
    t0 = time.perf_counter()
    init, trust = initialise_with_trust(initialise, body, keypoints, weights)
    init_seconds = time.perf_counter() - t0
    out, curves = {}, {}
    for row in rows:
        if row == "init":
            result = fit_keypoints(body, keypoints, clip.image_size, weights, "none", solver, init, prior, "h36m", focal_px=focal_px)
            seconds = init_seconds
        else:
            t0 = time.perf_counter()
            w = weights.with_terms(ROW_TERMS[row])
            result = fit_keypoints(body, keypoints, clip.image_size, w, "lm", solver, init, prior, "h36m", focal_px=focal_px, init_weights=trust)
            seconds = time.perf_counter() - t0 + init_seconds
        errors = _row_errors(body, result.params, clip, result.keypoints_3d.numpy())
        out[row] = _summaries([errors], seconds, clip.observations.shape[0])
        curves[row] = errors["mpjpe"]
    return out, curves


def average_rows(per_sequence: Sequence[dict[str, dict]]) -> dict[str, dict]:
    """Frame-weighted averages of every row's metrics over sequences."""
    rows = per_sequence[0].keys()
    out = {}
    for row in rows:
        frames = np.array([s[row]["frames"] for s in per_sequence], dtype=float)
        total = frames.sum()
        avg = {}
        for key in per_sequence[0][row]:
            if key == "frames":
                avg[key] = int(total)
            else:
                vals = np.array([s[row][key] for s in per_sequence], dtype=float)
                avg[key] = float(np.nansum(vals * frames) / total) if total else float("nan")
        out[row] = avg
    return out


def run_benchmark(
    body: BodyModel,
    files,
    initialise: Callable[[BodyModel, torch.Tensor], BodyParams],
    prior: GaussianMixture | None,
    observation: str = "detector",
    fps: float = 10.0,
    seed: int = 0,
    rows: Sequence[str] = ROWS,
    weights: EnergyWeights = PRESETS["h36m"],
    solver: SolverConfig = SolverConfig(),
    max_frames: int | None = 300,
    focal_px: float | None = None,
    write_observations_to: Path | None = None,
) -> list[dict]:
    """``bundlebody benchmark mocap``: each sequence file of ``files`` (an iterable, e.g. a progress bar) made into
    a clip and run through ``rows``; with ``write_observations_to``, each clip's 2D observations are also written
    there (:func:`write_observations`). Returns per sequence ``{"path", "frames", "retarget_residual_mm", "rows"}``."""
    sequences = []
    for f in files:
        clip = make_benchmark_clip(body, f, observation, fps, seed, max_frames=max_frames)
        if write_observations_to is not None:
            write_observations(clip, write_observations_to)
        result, _ = run_rows(body, clip, initialise, prior, rows, weights, solver, focal_px=focal_px)
        sequences.append({"path": str(f), "frames": int(clip.observations.shape[0]),
                          "retarget_residual_mm": clip.retarget_residual_mm, "rows": result})  # fmt: skip
    return sequences


def format_table(rows: dict, title: str) -> str:
    """The benchmark table as text, with each row's change against ``init``."""
    lines = [title, f"{'row':<14}{'MPJPE':>9}{'PA-MPJPE':>10}{'accel':>8}{'ord.depth':>10}{'ms/frame':>10}{'vs init':>18}"]
    base = rows.get("init")
    for name, r in rows.items():
        delta = ""
        if base is not None and name != "init":
            delta = f"{100 * (r['mpjpe_mm'] / base['mpjpe_mm'] - 1):+.1f}% / {100 * (r['pa_mpjpe_mm'] / base['pa_mpjpe_mm'] - 1):+.1f}%"
        lines.append(
            f"{name:<14}{r['mpjpe_mm']:9.1f}{r['pa_mpjpe_mm']:10.1f}{r['accel_mm']:8.1f}{r['ordinal_depth_acc']:10.3f}{r['ms_per_frame']:10.1f}{delta:>18}"
        )
    first = next(iter(rows.values()), {})
    if "floor_mpjpe_mm" in first:
        lines.append(f"{'(floor)':<14}{first['floor_mpjpe_mm']:9.1f}{first['floor_pa_mpjpe_mm']:10.1f}"
                     "   the retargeted truth scored the same way (joint conventions)")  # fmt: skip
    return "\n".join(lines)


def observation_sequence(clip: BenchmarkClip):
    """The clip's 2D observations (the detections the benchmark fits) as a one-person ``KeypointSequence``
    with its image size and frame rate; frames where every keypoint was dropped have nobody."""
    from bundlebody.io.keypoints import KeypointSequence

    obs = np.asarray(clip.observations, dtype=np.float64)
    seen = obs[..., 2] > 0
    people = seen.any(1).astype(np.int64)
    scores = np.where(seen, obs[..., 2], 0.0).sum(1) / np.maximum(seen.sum(1), 1)
    kp = np.where(people[:, None, None] > 0, obs, 0.0)
    size = np.array([int(round(clip.image_size[0])), int(round(clip.image_size[1]))], np.int64)
    return KeypointSequence(kp[:, None], scores[:, None] * people[:, None], people, image_size=size, fps=float(clip.fps), source=clip.path)


def write_observations(clip: BenchmarkClip, folder: Path) -> Path:
    """Write ``folder/<clip name>.json``: bundlebody's keypoint JSON (a COCO-17 person per frame, with
    ``image_size`` and ``fps``, which a COCO results list has no place for), read by ``fit`` and
    ``dataset build`` like any keypoint file. The 3D truth is not written: an unlabelled pool."""
    from bundlebody.io.keypoints import write_keypoints_json

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return write_keypoints_json(folder / f"{clip.name}.json", observation_sequence(clip))


def expand_paths(paths: Sequence[Path]) -> list[Path]:
    """Files as given, folders expanded to their ``*.npz`` files (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        out.extend(sorted(p.glob("*.npz")) if p.is_dir() else [p])
    return out


__all__ = ["ROWS", "BenchmarkClip", "evaluation_rig", "format_table", "make_benchmark_clip", "run_benchmark", "run_rows", "average_rows",
           "expand_paths", "observation_sequence",
           "write_observations"]  # fmt: skip
