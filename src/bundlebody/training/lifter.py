"""Training the lifter (``bundlebody.init.lifter``) on retargeted free mocap seen through virtual cameras.

Data (never stored: every batch is synthesised on the fly from a seeded generator, so the data order is
deterministic):

* **Poses and shapes**: the retargeted corpus of ``bundlebody.training.prior`` (same sources, sampling, cache
  and the same fixed split: only ``not is_held_out`` sequences are used for training), restricted to the
  licence-clean CMU sources + AIST++ (``CMU_SOURCES``; no HDM05, so the weights stay under the CMU terms
  + CC BY 4.0) and to valid, well-retargeted frames (``pose_vectors``' rule). Every frame is also used
  mirrored (Anny's skeleton is symmetric to a fraction of a millimetre). Each arm and leg chain is taken from another random
  frame with probability ``limb_mix`` (new combinations of limb poses), and non-root bones get a small
  random rotation (``pose_jitter``). The long ``cmu_daz_retargeted`` sequences are retargeted whole for
  training (``TRAIN_SETTINGS``; the prior keeps their first 150 frames). Each sample's body is its own sequence's retargeted shape (probability
  ``own_shape``) or one of the *shape anchors*: the training sequences' shapes plus ``random_shapes``
  draws from a Gaussian around them (widened), for which exact keypoint rigs are precomputed.
* **Virtual cameras**: azimuth uniform on the full circle (the root rotated about the camera's vertical
  y axis), elevation -10..+40 deg (camera above the subject = positive), roll +-10 deg, root depth
  2.5..12 m, focal length 400..2500 px, the root off the optical axis by up to ``off_axis`` (tangent),
  principal point anywhere. The COCO-17 keypoints (exact rig of the sample's shape) are projected by the
  pinhole model; the target weak-perspective camera is ``s = f / z_root`` and ``t`` = the projected root
  (exact for the root, approximate elsewhere).
* **Detector-like noise** (``detector_noise``): confidences drawn high for visible keypoints and lower
  for occluded ones (a keypoint behind the torso, the face of a subject facing away, the far ear, the far
  shoulder/hip in profile; in ``occlusion_blind`` of the frames occlusion is ignored, so the network
  cannot lean on confidences alone to tell front from back), a per-frame quality factor; Gaussian jitter of 1-4 % of the box size per
  frame, larger at low confidence; dropout below a per-frame detector threshold plus random dropout;
  left/right swaps (whole body or one limb) in ``swap_frames`` of the frames; outliers (``outliers`` of
  the keypoints moved uniformly within the box, with middling confidence); truncation by the image edge.

Loss (per sample): root-centred 3D keypoints (COCO-17 and std17 together) L1 through the rig's
kinematics with the predicted pose and shape + the 2D reprojection (predicted weak-perspective camera,
box units) L1 of the clean COCO-17 projections + small parameter losses (rotation matrices, shape,
camera). The predicted shape enters the keypoints through a **linear approximation around the
sample's own (anchor) shape**: ``heads(s) = heads(a) + dheads(a) (s - a)``, the same for the offsets,
with the exact rig and its shape Jacobian at the anchor precomputed (``keypoint_rig(a)``); it is exact
at the true shape and first-order accurate near it, and costs no rig build per batch. The kinematics
(``batched_keypoints``) are the body models' own (``body.rig.forward_kinematics``) with one rig per
sample (a test checks that the two agree).

Evaluation (``evaluate``): the held-out sequences of the same split, each seen by ``eval_cameras``
fixed virtual cameras with the noise on, predicted clip by clip with ``Lifter.predict``; MPJPE and
PA-MPJPE (mm) of the 12 limb joints (``LIMB12_STD17``) of the model's std17 (``keypoint_rig(shape,
"std17")`` with the predicted clip shape and poses), root-centred, against the *raw* mocap std17 seen
by the same camera (root-centred on its own pelvis). The retargeted truth itself (the "oracle") and the
rest pose are scored the same way for reference.

Rebuild the shipped file with ``bundlebody init train`` (``bundlebody.training.cli``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from bundlebody.body.anny import ANNY_OPTIMISED_BONES
from bundlebody.body.model import COCO17_FLIP, LIMB12_STD17
from bundlebody.body.rig import forward_kinematics
from bundlebody.body.rotations import rotmat_to_rotvec, rotvec_to_rotmat
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.errors import BundleBodyError
from bundlebody.init.lifter import (
    Lifter,
    LifterNet,
    box_normalise,
    mirror_rotations,
    parameter_count,
    save_lifter,
)

log = logging.getLogger(__name__)


TRAIN_SOURCES: tuple[str, ...] = (
    "cmu_bvh11", "cmu_usc_csci520", "cmu_isaacgymenvs_fbx", "cmu_convseq2seq", "cmu_daz_retargeted", "aistpp",
)  # fmt: skip
"""The prior's ``CMU_SOURCES``: CMU terms + CC BY 4.0 (AIST++). HDM05 (share-alike) is only evaluated on."""
EXTRA_EVAL_SOURCES: tuple[str, ...] = ("hdm05",)
TRAIN_SETTINGS: dict[str, tuple[float, int]] = {"cmu_daz_retargeted": (10.0, 1000)}
"""Training-only sampling overrides ``(fps, max frames)``: the prior keeps 150 frames of each (long)
cmu_daz_retargeted sequence; the lifter retargets them whole (cached separately, same key scheme)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides the shipped weights (written into the provenance)."""

    seed: int = 0
    steps: int = 7000
    batch: int = 512
    lr: float = 1e-3
    lr_final: float = 2e-5
    warmup: int = 200
    weight_decay: float = 1e-4
    width: int = 512
    blocks: int = 4
    threads: int = 1
    # data
    random_shapes: int = 384
    random_shape_widen: float = 1.5
    own_shape: float = 0.5
    pose_jitter: float = 0.05  # rad, per rotation-vector component of every non-root bone
    limb_mix: float = 0.15  # per limb (arm or leg chain): probability of taking it from another frame
    azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    elevation_deg: tuple[float, float] = (-10.0, 40.0)
    roll_deg: tuple[float, float] = (-10.0, 10.0)
    distance_m: tuple[float, float] = (2.5, 12.0)
    focal_px: tuple[float, float] = (400.0, 2500.0)
    off_axis: tuple[float, float] = (0.3, 0.2)  # max |X/Z|, |Y/Z| of the root
    # noise
    jitter_box: tuple[float, float] = (0.01, 0.04)
    threshold: tuple[float, float] = (0.0, 0.3)
    random_dropout: float = 0.02
    swap_frames: float = 0.03
    outliers: float = 0.02
    truncate_bottom: float = 0.06
    truncate_top: float = 0.02
    truncate_side: float = 0.02
    occlusion_blind: float = 0.15  # frames whose occluded keypoints get visible-like confidences
    # loss weights
    w_3d: float = 1.0
    w_2d: float = 1.0
    w_rot: float = 0.05
    w_shape: float = 0.02
    w_camera: float = 0.2
    # evaluation
    eval_cameras: int = 4
    eval_seed: int = 1234


# ------------------------------------------------------------------------------------------- corpus
@dataclass
class Sequence_:
    """One retargeted corpus sequence, reduced to what training or evaluation needs."""

    entry: object  # training.corpus.SequenceEntry
    pose: np.ndarray  # (F, B, 3) kept frames
    shape: np.ndarray  # (S,)
    frames: np.ndarray  # (F,) indices of the kept frames in the retargeted sequence
    raw_std17: np.ndarray | None = None  # (F, 17, 3) raw mocap std17, camera frame at zero root rotation


def kept_frames(result, max_residual_mm: float | None = None) -> np.ndarray:
    """Indices of the valid, well-retargeted frames (``training.prior.pose_vectors``' rule)."""
    from bundlebody.motion.retarget import CORE15_STD17
    from bundlebody.training.corpus import MAX_FRAME_RESIDUAL_MM

    limit = MAX_FRAME_RESIDUAL_MM if max_residual_mm is None else max_residual_mm
    r = result.residual_mm[:, list(CORE15_STD17)]
    with np.errstate(invalid="ignore"):
        good = result.valid & (np.nanmean(r, axis=1) < limit)
    return np.flatnonzero(good)


def _read_motion(mocap_dir: Path, entry):
    import warnings

    from bundlebody.motion.npz import read_npz

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the corpus's documented std17 repair warns
        return read_npz(Path(mocap_dir) / entry.file)


def retarget_with(body, mocap_dir: Path, entry, fps: float, max_frames: int):
    """``training.corpus.retarget_entry`` with other sampling settings (cached under the same scheme and key)."""
    from bundlebody.motion.retarget import Retargeted, retarget
    from bundlebody.training.corpus import retargeted_cache_path

    path = retargeted_cache_path(entry, fps, max_frames)
    if path.is_file():
        try:
            return Retargeted.load(path)
        except BundleBodyError:
            log.warning("re-retargeting damaged cache file %s", path)
    motion = _read_motion(mocap_dir, entry)
    result = retarget(body, motion, fps=min(fps, motion.fps), max_frames=max_frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    result.save(path)
    return result


def load_corpus(
    body,
    mocap_dir: Path,
    sources: Sequence[str],
    held_out: bool,
    raw: bool = False,
    progress: Callable[[str], None] | None = None,
    settings: dict[str, tuple[float, int]] | None = None,
) -> list[Sequence_]:
    """The retargeted sequences of ``sources`` on one side of the fixed split (``training.corpus.is_held_out``),
    retargeting (and caching) any that are not cached yet; with ``raw``, also the raw std17 targets.
    ``settings`` overrides the prior's ``(fps, max frames)`` per source (the sequence choice is the prior's)."""
    from bundlebody.motion.retarget import camera_targets
    from bundlebody.training.corpus import SOURCE_SETTINGS, is_held_out, read_index, retarget_entry, select_sequences

    entries = [e for e in select_sequences(read_index(mocap_dir), sources) if is_held_out(e) == held_out]
    out = []
    for i, e in enumerate(entries):
        fps, max_frames, _ = SOURCE_SETTINGS.get(e.source, (30.0, 600, 1))
        if settings and e.source in settings:
            fps, max_frames = settings[e.source]
            r = retarget_with(body, mocap_dir, e, fps, max_frames)
        else:
            r = retarget_entry(body, mocap_dir, e)
        keep = kept_frames(r)
        if keep.size == 0:
            continue
        seq = Sequence_(e, r.pose[keep].astype(np.float64), r.shape.astype(np.float64), keep)
        if raw:
            motion = _read_motion(mocap_dir, e)
            X, _, _ = camera_targets(motion, fps=min(fps, motion.fps), max_frames=max_frames)
            if X.shape[0] != r.num_frames:
                raise BundleBodyError(f"raw motion has {X.shape[0]} frames, its retargeting {r.num_frames}", where=e.file)
            seq.raw_std17 = X[keep]
        out.append(seq)
        if progress is not None and (i % 40 == 0 or i == len(entries) - 1):
            progress(f"loaded {i + 1}/{len(entries)} {'held-out' if held_out else 'training'} sequences")
    return out


# ------------------------------------------------------------------------------------------ anchors
@dataclass(frozen=True)
class Anchors:
    """Exact keypoint rigs (COCO-17 then std17: K = 34) of A shapes, with their shape Jacobians (float32).

    Attributes:
        shapes: ``(A, S)``; heads ``(A, B, 3)``; d_heads ``(A, B, 3, S)``; offsets ``(A, K, B, 3)``;
        d_offsets ``(A, K, B, 3, S)``; weights ``(K, B)`` (shape-independent); parents ``(B,)``;
        model_to_camera ``(3, 3)``.
    """

    shapes: torch.Tensor
    heads: torch.Tensor
    d_heads: torch.Tensor
    offsets: torch.Tensor
    d_offsets: torch.Tensor
    weights: torch.Tensor
    parents: tuple[int, ...]
    model_to_camera: torch.Tensor


def build_anchors(body, shapes: torch.Tensor) -> Anchors:
    """Rigs of ``shapes (A, S)`` (``body.keypoint_rig`` with shape derivatives, coco17 + std17)."""
    heads, dh, offs, do = [], [], [], []
    weights = parents = C = None
    for s in shapes.to(torch.float64):
        rc = body.keypoint_rig(s, "coco17")
        rs = body.keypoint_rig(s, "std17")
        heads.append(rc.heads)
        dh.append(rc.d_heads)
        offs.append(torch.cat([rc.offsets, rs.offsets]))
        do.append(torch.cat([rc.d_offsets, rs.d_offsets]))
        if weights is None:
            weights = torch.cat([rc.weights, rs.weights])
            parents = tuple(int(p) for p in rc.parents)
            C = rc.model_to_camera
    f = torch.float32
    return Anchors(
        shapes.to(f), torch.stack(heads).to(f), torch.stack(dh).to(f), torch.stack(offs).to(f), torch.stack(do).to(f),
        weights.to(f), parents, C.to(f),
    )  # fmt: skip


def batched_keypoints(
    rotations: torch.Tensor,
    heads: torch.Tensor,
    offsets: torch.Tensor,
    weights: torch.Tensor,
    parents: Sequence[int],
    model_to_camera: torch.Tensor,
) -> torch.Tensor:
    """``rig_keypoints`` with one rig per sample: ``rotations (N, B, 3, 3)`` (each bone's ``D``), ``heads
    (N, B, 3)``, ``offsets (N, K, B, 3)``, ``weights (K, B)`` -> root-centred keypoints ``(N, K, 3)``.

    ``M_0 = D_0 C``, ``h_0 = 0``; ``M_b = M_p D_b``, ``h_b = h_p + M_p (q_b - q_p)``; ``x_k = sum_b w_kb h_b + M_b r_kb``.
    """
    Ms, _, Hs = forward_kinematics(rotations, heads, parents, model_to_camera)
    return torch.einsum("kb,nbx->nkx", weights, Hs) + torch.einsum("nbxy,nkby->nkx", Ms, offsets)


def anchor_keypoints(anchors: Anchors, idx: torch.Tensor, rotations: torch.Tensor, shape: torch.Tensor | None = None) -> torch.Tensor:
    """Keypoints ``(N, 34, 3)`` of anchors ``idx (N,)`` posed by ``rotations``; with ``shape (N, S)``,
    the rig linearised around each anchor is evaluated at that shape instead."""
    heads = anchors.heads[idx]
    offsets = anchors.offsets[idx]
    if shape is not None:
        ds = shape - anchors.shapes[idx]
        heads = heads + torch.einsum("nbxs,ns->nbx", anchors.d_heads[idx], ds)
        offsets = offsets + torch.einsum("nkbxs,ns->nkbx", anchors.d_offsets[idx], ds)
    return batched_keypoints(rotations, heads, offsets, anchors.weights, anchors.parents, anchors.model_to_camera)


# ----------------------------------------------------------------------------------- virtual camera
def _uniform(g: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


def _axis_rot(axis: int, angle: torch.Tensor) -> torch.Tensor:
    v = torch.zeros(angle.shape[0], 3)
    v[:, axis] = angle
    return rotvec_to_rotmat(v)


@dataclass(frozen=True)
class VirtualCamera:
    """``rotation (N, 3, 3)`` applied to the body (about the root), ``root (N, 3)`` camera-frame root
    position (m), ``focal (N,)`` px, ``principal (N, 2)`` px."""

    rotation: torch.Tensor
    root: torch.Tensor
    focal: torch.Tensor
    principal: torch.Tensor


def sample_cameras(g: torch.Generator, n: int, cfg: TrainConfig) -> VirtualCamera:
    d2r = math.pi / 180.0
    az = _uniform(g, n, *cfg.azimuth_deg) * d2r
    el = _uniform(g, n, *cfg.elevation_deg) * d2r
    roll = _uniform(g, n, *cfg.roll_deg) * d2r
    R = _axis_rot(2, roll) @ _axis_rot(0, el) @ _axis_rot(1, az)
    z = _uniform(g, n, *cfg.distance_m)
    ux = _uniform(g, n, -cfg.off_axis[0], cfg.off_axis[0])
    uy = _uniform(g, n, -cfg.off_axis[1], cfg.off_axis[1])
    root = torch.stack([ux * z, uy * z, z], -1)
    f = _uniform(g, n, *cfg.focal_px)
    principal = torch.stack([_uniform(g, n, 200.0, 1000.0), _uniform(g, n, 150.0, 600.0)], -1)
    return VirtualCamera(R, root, f, principal)


def project(points: torch.Tensor, cam: VirtualCamera) -> torch.Tensor:
    """Root-centred camera-frame ``points (N, K, 3)`` placed at ``cam.root`` -> pinhole pixels ``(N, K, 2)``."""
    X = points + cam.root[:, None]
    z = X[..., 2:].clamp_min(0.05)
    return cam.focal[:, None, None] * X[..., :2] / z + cam.principal[:, None]


# ------------------------------------------------------------------------------------------- noise
_TORSO = (5, 6, 12, 11)  # l_shoulder, r_shoulder, r_hip, l_hip (a quad, in order)
_LIMBS = (7, 8, 9, 10, 13, 14, 15, 16)
_SWAP_PAIRS = ((7, 8), (9, 10), (13, 14), (15, 16), (5, 6), (11, 12), (1, 2), (3, 4))


def occlusion_mask(x: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """``(N, 17)`` bool: a crude self-occlusion test from the 2D keypoints ``x`` and their camera-frame depths.

    Occluded: a limb keypoint inside the (slightly dilated) torso quad and behind the torso; the nose and
    eyes of a subject facing away (nose behind the ears); the far ear (> 6 cm behind the other); the far
    shoulder or hip when it is > 20 cm behind its partner (profile views).
    """
    z = X[..., 2]
    quad = x[:, list(_TORSO)]  # (N, 4, 2)
    centre = quad.mean(1, keepdim=True)
    quad = centre + 1.15 * (quad - centre)
    a, b = quad, quad.roll(-1, 1)
    edge = b - a  # (N, 4, 2)
    rel = x[:, :, None, :] - a[:, None]  # (N, 17, 4, 2)
    cross = edge[:, None, :, 0] * rel[..., 1] - edge[:, None, :, 1] * rel[..., 0]  # (N, 17, 4)
    inside = (cross >= 0).all(-1) | (cross <= 0).all(-1)
    torso_z = z[:, list(_TORSO)].mean(1, keepdim=True)
    occ = torch.zeros_like(inside)
    limbs = list(_LIMBS)
    occ[:, limbs] = inside[:, limbs] & (z[:, limbs] > torso_z + 0.05)
    ears = z[:, 3:5].mean(1)
    away = z[:, 0] > ears
    occ[:, 0] |= away
    occ[:, 1] |= away
    occ[:, 2] |= away
    occ[:, 3] |= z[:, 3] > z[:, 4] + 0.06
    occ[:, 4] |= z[:, 4] > z[:, 3] + 0.06
    for l, r in ((5, 6), (11, 12)):
        occ[:, l] |= z[:, l] > z[:, r] + 0.2
        occ[:, r] |= z[:, r] > z[:, l] + 0.2
    return occ


def detector_noise(x: torch.Tensor, X: torch.Tensor, g: torch.Generator, cfg: TrainConfig) -> torch.Tensor:
    """Clean pixels ``x (N, 17, 2)`` and camera-frame keypoints ``X (N, 17, 3)`` -> detections ``(N, 17, 3)``
    ``[x, y, conf]`` with detector-like noise (see the module docstring); dropped keypoints are ``[0, 0, 0]``."""
    N, K = x.shape[:2]
    lo, hi = x.amin(1), x.amax(1)  # (N, 2)
    size = (hi - lo).amax(-1).clamp_min(1.0)  # (N,)
    occ = occlusion_mask(x, X) & ~(torch.rand(N, generator=g) < cfg.occlusion_blind)[:, None]
    u = torch.rand(N, K, generator=g)
    quality = _uniform(g, N, 0.75, 1.0)[:, None]
    conf = torch.where(occ, 0.05 + 0.5 * u, quality * (0.6 + 0.4 * u.pow(0.4)))
    sigma = _uniform(g, N, *cfg.jitter_box) * size
    noisy = x + (sigma[:, None, None] * (0.6 + 0.8 * (1.0 - conf))[..., None]) * torch.randn(N, K, 2, generator=g)
    # Left/right swaps: half of the chosen frames the whole body, the others one pair.
    swap = torch.rand(N, generator=g) < cfg.swap_frames
    whole = swap & (torch.rand(N, generator=g) < 0.5)
    flip = list(COCO17_FLIP)
    noisy = torch.where(whole[:, None, None], noisy[:, flip], noisy)
    conf = torch.where(whole[:, None], conf[:, flip], conf)
    pair = torch.randint(len(_SWAP_PAIRS), (N,), generator=g)
    one = swap & ~whole
    for i, (l, r) in enumerate(_SWAP_PAIRS):
        m = (one & (pair == i))[:, None]
        nl, nr = noisy[:, l].clone(), noisy[:, r].clone()
        noisy[:, l] = torch.where(m, nr, nl)
        noisy[:, r] = torch.where(m, nl, nr)
    # Outliers: moved anywhere in the box, middling confidence.
    out = torch.rand(N, K, generator=g) < cfg.outliers
    anywhere = lo[:, None] + (hi - lo)[:, None] * torch.rand(N, K, 2, generator=g)
    noisy = torch.where(out[..., None], anywhere, noisy)
    conf = torch.where(out, 0.1 + 0.6 * torch.rand(N, K, generator=g), conf)
    # Dropout: below the frame's detector threshold, plus at random.
    thr = _uniform(g, N, *cfg.threshold)[:, None]
    drop = (conf < thr) | (torch.rand(N, K, generator=g) < cfg.random_dropout)
    # Truncation by the image edge (bottom: legs; top: head; side).
    h = (hi - lo)[:, 1]
    w = (hi - lo)[:, 0]
    bottom = (torch.rand(N, generator=g) < cfg.truncate_bottom)[:, None]
    cut = (lo[:, 1] + _uniform(g, N, 0.45, 0.95) * h)[:, None]
    drop |= bottom & (x[..., 1] > cut)
    top = (torch.rand(N, generator=g) < cfg.truncate_top)[:, None]
    cut = (lo[:, 1] + _uniform(g, N, 0.05, 0.3) * h)[:, None]
    drop |= top & (x[..., 1] < cut)
    side = (torch.rand(N, generator=g) < cfg.truncate_side)[:, None]
    cut = (lo[:, 0] + _uniform(g, N, 0.3, 0.8) * w)[:, None]
    drop |= side & (x[..., 0] > cut)
    conf = torch.where(drop, torch.zeros_like(conf), conf).clamp(0.0, 1.0)
    noisy = torch.where(drop[..., None], torch.zeros_like(noisy), noisy)
    return torch.cat([noisy, conf[..., None]], -1)


# ------------------------------------------------------------------------------------------- batches
_LIMB_CHAINS: tuple[list[int], ...] = tuple(
    [ANNY_OPTIMISED_BONES.index(b) for b in chain]
    for chain in (
        ("clavicle.L", "upperarm01.L", "lowerarm01.L"),
        ("clavicle.R", "upperarm01.R", "lowerarm01.R"),
        ("upperleg01.L", "lowerleg01.L"),
        ("upperleg01.R", "lowerleg01.R"),
    )
)
"""The optimised bones of each arm and leg (taken together from another frame by ``limb_mix``)."""

@dataclass
class TrainData:
    """Training frames (with their mirrors) as rotation matrices, and the shape anchors."""

    rotations: torch.Tensor  # (N, B, 3, 3) float32
    own_anchor: torch.Tensor  # (N,) int64
    anchors: Anchors
    sequences: int
    source_frames: dict[str, int]


def prepare_train_data(body, sequences: Sequence[Sequence_], cfg: TrainConfig) -> TrainData:
    g = torch.Generator().manual_seed(cfg.seed + 17)
    seq_shapes = torch.from_numpy(np.stack([s.shape for s in sequences]))
    mean, std = seq_shapes.mean(0), seq_shapes.std(0)
    spread = torch.maximum(cfg.random_shape_widen * std, torch.full_like(std, 0.3))
    lo, hi = seq_shapes.amin(0) - 0.5, seq_shapes.amax(0) + 0.5
    extra = mean + spread * torch.randn(cfg.random_shapes, seq_shapes.shape[1], generator=g, dtype=torch.float64)
    extra = torch.maximum(torch.minimum(extra, hi), lo)
    anchors = build_anchors(body, torch.cat([seq_shapes, extra]))
    rots, own = [], []
    counts: dict[str, int] = {}
    for i, s in enumerate(sequences):
        R = rotvec_to_rotmat(torch.from_numpy(s.pose)).to(torch.float32)
        rots += [R, mirror_rotations(R)]
        own += [torch.full((2 * len(R),), i, dtype=torch.long)]
        counts[s.entry.source] = counts.get(s.entry.source, 0) + len(R)
    return TrainData(torch.cat(rots), torch.cat(own), anchors, len(sequences), counts)


@dataclass
class Batch:
    features: torch.Tensor  # (N, 17, 3) box-normalised detections
    usable: torch.Tensor  # (N,) bool
    rotations: torch.Tensor  # (N, B, 3, 3) true
    anchor: torch.Tensor  # (N,)
    shape: torch.Tensor  # (N, S)
    keypoints: torch.Tensor  # (N, 34, 3) true, root-centred, camera frame
    clean_2d: torch.Tensor  # (N, 17, 2) box units
    log_scale: torch.Tensor  # (N,) box units
    translation: torch.Tensor  # (N, 2) box units


def synthesise(
    data_rotations: torch.Tensor, own_anchor: torch.Tensor, anchors: Anchors, idx: torch.Tensor, g: torch.Generator, cfg: TrainConfig, noise: bool = True
) -> tuple[Batch, torch.Tensor, VirtualCamera]:
    """One batch of frames ``idx`` seen by random cameras. Returns the batch, the detections (px) and the cameras."""
    N = idx.shape[0]
    R = data_rotations[idx].clone()
    A = anchors.shapes.shape[0]
    anchor = torch.where(torch.rand(N, generator=g) < cfg.own_shape, own_anchor[idx], torch.randint(A, (N,), generator=g))
    for chain in _LIMB_CHAINS:
        mix = torch.rand(N, generator=g) < cfg.limb_mix
        donor = data_rotations[torch.randint(data_rotations.shape[0], (N,), generator=g)]
        R[:, chain] = torch.where(mix[:, None, None, None], donor[:, chain], R[:, chain])
    if cfg.pose_jitter > 0:
        jit = cfg.pose_jitter * torch.randn(N, R.shape[1] - 1, 3, generator=g)
        R[:, 1:] = R[:, 1:] @ rotvec_to_rotmat(jit)
    cam = sample_cameras(g, N, cfg)
    R[:, 0] = cam.rotation @ R[:, 0]
    X = anchor_keypoints(anchors, anchor, R)  # (N, 34, 3)
    x = project(X[:, :17], cam)
    detections = detector_noise(x, X[:, :17] + cam.root[:, None], g, cfg) if noise else torch.cat([x, torch.ones(N, 17, 1)], -1)
    norm = box_normalise(detections)
    scale = norm.scale[:, None]
    s = cam.focal / cam.root[:, 2]
    t = cam.focal[:, None] * cam.root[:, :2] / cam.root[:, 2:] + cam.principal
    batch = Batch(
        features=norm.features.to(torch.float32),
        usable=norm.usable,
        rotations=R,
        anchor=anchor,
        shape=anchors.shapes[anchor],
        keypoints=X,
        clean_2d=(x - norm.centre[:, None]) / scale[..., None],
        log_scale=torch.log(s / norm.scale),
        translation=(t - norm.centre) / scale,
    )
    return batch, detections, cam


def losses(net: LifterNet, batch: Batch, anchors: Anchors, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    out = net(batch.features)
    w = batch.usable.to(torch.float32)
    denom = w.sum().clamp_min(1.0)

    def mean(per_sample: torch.Tensor) -> torch.Tensor:
        return (per_sample * w).sum() / denom

    Xp = anchor_keypoints(anchors, batch.anchor, out.rotations, out.shape)
    l3d = (Xp - batch.keypoints).abs().mean((1, 2))
    x2 = torch.exp(out.log_scale)[:, None, None] * Xp[:, :17, :2] + out.translation[:, None]
    l2d = (x2 - batch.clean_2d).abs().mean((1, 2))
    lrot = (out.rotations - batch.rotations).pow(2).sum((-1, -2)).mean(1)
    lshape = (out.shape - batch.shape).pow(2).mean(1)
    lcam = (out.log_scale - batch.log_scale).abs() + (out.translation - batch.translation).abs().sum(1)
    terms = {"3d": mean(l3d), "2d": mean(l2d), "rot": mean(lrot), "shape": mean(lshape), "camera": mean(lcam)}
    terms["total"] = (
        cfg.w_3d * terms["3d"] + cfg.w_2d * terms["2d"] + cfg.w_rot * terms["rot"] + cfg.w_shape * terms["shape"]
        + cfg.w_camera * terms["camera"]
    )  # fmt: skip
    return terms


def _lr(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * min(p, 1.0)))


def _optimiser(net: LifterNet, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on the weight matrices only (not on biases and norms)."""
    decay = [p for p in net.parameters() if p.ndim >= 2]
    no_decay = [p for p in net.parameters() if p.ndim < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)


class _StepLog:
    """Running means of each step's figures, flushed every ``every`` steps (and at the last) into a
    history row ``{"step", "seconds", figure: mean}``."""

    def __init__(self, steps: int, every: int) -> None:
        self.steps, self.every, self.start = steps, every, time.perf_counter()
        self.history: list[dict] = []
        self._running: dict[str, float] = {}
        self._count = 0

    def add(self, step: int, record: dict[str, float]) -> dict | None:
        """Add step ``step``'s figures; the averaged row when this step flushes, else None."""
        for k, v in record.items():
            self._running[k] = self._running.get(k, 0.0) + v
        self._count += 1
        if (step + 1) % self.every and step + 1 != self.steps:
            return None
        avg = {k: v / self._count for k, v in self._running.items()}
        self._running, self._count = {}, 0
        row = {"step": step + 1, "seconds": round(time.perf_counter() - self.start, 1), **{k: round(v, 5) for k, v in avg.items()}}
        self.history.append(row)
        return {**avg, "seconds": time.perf_counter() - self.start}

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.start


def train_network(data: TrainData, cfg: TrainConfig, progress: Callable[[str], None] | None = None) -> tuple[LifterNet, dict]:
    """The training loop (AdamW, warmup + cosine learning rate, fixed seeds)."""
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    net = LifterNet(cfg.width, cfg.blocks, len(ANNY_OPTIMISED_BONES), data.anchors.shapes.shape[1])
    with torch.no_grad():
        net.shape_mean.copy_(data.anchors.shapes[data.own_anchor].mean(0))
        probe, _, _ = synthesise(data.rotations, data.own_anchor, data.anchors, torch.randint(len(data.rotations), (4096,), generator=g), g, cfg)
        net.log_scale_mean.copy_(probe.log_scale.mean())
    opt = _optimiser(net, cfg)
    n = len(data.rotations)
    log = _StepLog(cfg.steps, 250)
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = _lr(step, cfg)
        idx = torch.randint(n, (cfg.batch,), generator=g)
        with torch.no_grad():
            batch, _, _ = synthesise(data.rotations, data.own_anchor, data.anchors, idx, g, cfg)
        terms = losses(net, batch, data.anchors, cfg)
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        terms = {k: v.detach() for k, v in terms.items()}
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        avg = log.add(step, {k: v.item() for k, v in terms.items()})
        if avg is not None and progress is not None:
            elapsed = avg["seconds"]
            progress(
                f"[{elapsed:6.0f} s] step {step + 1}/{cfg.steps} lr {_lr(step, cfg):.2e} loss {avg['total']:.4f} "
                f"(3d {1000 * avg['3d']:.1f} mm, 2d {avg['2d']:.4f} box, rot {avg['rot']:.3f}, shape {avg['shape']:.3f}, cam {avg['camera']:.3f})"
            )
    net.eval()
    return net, {"seconds": log.seconds, "history": log.history, "samples": cfg.steps * cfg.batch}


# ---------------------------------------------------------------------------------------- evaluation
@dataclass
class EvalResult:
    """Frame-weighted mean errors (mm) of the 12 limb joints, per method and per source."""

    frames: int = 0
    sums: dict[str, dict[str, float]] = field(default_factory=dict)  # method -> metric -> sum over frames
    by_source: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    source_frames: dict[str, int] = field(default_factory=dict)

    def add(self, source: str, method: str, errors: dict[str, np.ndarray]) -> None:
        for target in (self.sums.setdefault(method, {}), self.by_source.setdefault(source, {}).setdefault(method, {})):
            for k, v in errors.items():
                target[k] = target.get(k, 0.0) + float(np.nansum(v))

    def mean(self, method: str, source: str | None = None) -> dict[str, float]:
        sums = self.sums[method] if source is None else self.by_source[source][method]
        n = self.frames if source is None else self.source_frames[source]
        return {k: v / max(n, 1) for k, v in sums.items()}


def limb_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame errors (mm) of the 12 limb joints of std17 ``(F, 17, 3)``: ``mpjpe`` with both root-centred
    (each on its own pelvis, std17 joint 0), ``mpjpe_mean`` with both centred on the 12 joints' centroid,
    ``pa_mpjpe`` after a similarity alignment."""
    from bundlebody.eval.metrics import mpjpe, pa_mpjpe

    limbs = list(LIMB12_STD17)
    p = pred - pred[:, :1]
    q = gt - gt[:, :1]
    return {
        "mpjpe": 1000.0 * mpjpe(p[:, limbs], q[:, limbs], align="none"),
        "mpjpe_mean": 1000.0 * mpjpe(p[:, limbs], q[:, limbs], align="mean"),
        "pa_mpjpe": 1000.0 * pa_mpjpe(p[:, limbs], q[:, limbs]),
    }


def evaluate(lifter: Lifter, body, sequences: Sequence[Sequence_], cfg: TrainConfig, noise: bool = True) -> EvalResult:
    """Held-out errors (see the module docstring): lifter, the retargeted truth ("oracle") and the rest pose."""
    from bundlebody.body.rig import rig_keypoints

    g = torch.Generator().manual_seed(cfg.eval_seed)
    res = EvalResult()
    B = len(ANNY_OPTIMISED_BONES)
    rest_rig = body.keypoint_rig(torch.zeros(body.shape_dim, dtype=torch.float64), "std17", shape_derivatives=False)
    for seq in sequences:
        assert seq.raw_std17 is not None
        F = len(seq.pose)
        shape = torch.from_numpy(seq.shape)
        anchors = build_anchors(body, shape[None])
        R0 = rotvec_to_rotmat(torch.from_numpy(seq.pose)).to(torch.float32)
        rig_true = body.keypoint_rig(shape, "std17", shape_derivatives=False).to(torch.float64)
        for _ in range(cfg.eval_cameras):
            one = sample_cameras(g, 1, cfg)
            cam = VirtualCamera(
                one.rotation.expand(F, 3, 3), one.root.expand(F, 3), one.focal.expand(F), one.principal.expand(F, 2)
            )
            R = R0.clone()
            R[:, 0] = cam.rotation @ R[:, 0]
            idx = torch.zeros(F, dtype=torch.long)
            X = anchor_keypoints(anchors, idx, R)
            x = project(X[:, :17], cam)
            det = detector_noise(x, X[:, :17] + cam.root[:, None], g, cfg) if noise else torch.cat([x, torch.ones(F, 17, 1)], -1)
            gt = seq.raw_std17 @ cam.rotation[0].to(torch.float64).numpy().T
            params = lifter.predict(det)
            rig = body.keypoint_rig(params.shape, "std17", shape_derivatives=False).to(torch.float64)
            pred = rig_keypoints(rig, params.pose).numpy()
            oracle = rig_keypoints(rig_true, torch.from_numpy(seq.pose).clone().to(torch.float64)).numpy() @ cam.rotation[0].double().numpy().T
            rest = rig_keypoints(rest_rig.to(torch.float64), torch.zeros(F, B, 3, dtype=torch.float64)).numpy()
            src = seq.entry.source
            res.frames += F
            res.source_frames[src] = res.source_frames.get(src, 0) + F
            for method, p in (("lifter", pred), ("oracle", oracle), ("rest", rest)):
                res.add(src, method, limb_errors(p, gt))
    return res


# --------------------------------------------------------------------------------------- provenance
def provenance_text(
    cfg: TrainConfig,
    data: TrainData,
    train_seqs: Sequence[Sequence_],
    held: Sequence[Sequence_],
    extra: Sequence[Sequence_],
    net: LifterNet,
    info: dict,
    evals: dict[str, EvalResult],
    total_seconds: float,
    command: str,
) -> str:
    from bundlebody.training.corpus import HELD_OUT_SUBJECTS, HELD_OUT_TRIALS, RETARGET_VERSION, SOURCE_SETTINGS

    L = [
        "bundlebody lifter: per-frame COCO-17 2D keypoints -> Anny pose, shape and weak-perspective camera",
        "",
        "Licence of this file: CMU Graphics Lab Motion Capture Database terms (free for research and commercial",
        "use; do not resell the data) + CC BY 4.0 (AIST++ annotations, Google LLC). Trained only on CMU sources and",
        "AIST++; no HDM05, SMPL, AMASS, Human3.6M or NC data; no image data.",
        "",
        f"Network: residual MLP, input 17x[x, y, conf] box-normalised, width {cfg.width}, {cfg.blocks} pre-norm residual",
        f"blocks (LayerNorm, Linear, GELU, Linear), output 16x6D rotations + 6 shape + 3 camera; {parameter_count(net):,}",
        "parameters, float32. Inference averages the prediction with that of the mirrored input.",
        "",
        "Data: bundlebody.training.prior's retargeted corpus (retarget version "
        f"{RETARGET_VERSION}), sources {', '.join(TRAIN_SOURCES)};",
        "per-source training sampling (fps, max frames per sequence, every k-th sequence): "
        + "; ".join(
            f"{s} {TRAIN_SETTINGS.get(s, SOURCE_SETTINGS[s])[0]:g}/{TRAIN_SETTINGS.get(s, SOURCE_SETTINGS[s])[1]}/{SOURCE_SETTINGS[s][2]}"
            for s in TRAIN_SOURCES
        )
        + " (held-out sequences: the prior's sampling);",
        "frames kept: valid with mean core-15 retargeting residual < 40 mm; every frame also mirrored; each limb chain",
        f"taken from another frame with probability {cfg.limb_mix:g}; non-root bones jittered by {cfg.pose_jitter:g} rad.",
        f"Training: {len(train_seqs)} sequences, {sum(data.source_frames.values())} frames ("
        + ", ".join(f"{k} {v}" for k, v in sorted(data.source_frames.items())) + f"), x2 mirrored; {data.anchors.shapes.shape[0]}",
        f"shape anchors ({len(train_seqs)} sequence shapes + {cfg.random_shapes} random).",
        "Split (fixed, bundlebody.training.prior.is_held_out): held out = all cmu_convseq2seq test_* files; subjects "
        + "; ".join(f"{s}: {', '.join(v)}" for s, v in HELD_OUT_SUBJECTS.items())
        + "; trials " + "; ".join(f"{s}: {', '.join(v)}" for s, v in HELD_OUT_TRIALS.items()) + ".",
        f"Held-out sequences evaluated: {len(held)} CMU ({sum(len(s.pose) for s in held)} frames) + {len(extra)} HDM05 "
        f"({sum(len(s.pose) for s in extra)} frames; HDM05 is never trained on).",
        "",
        "Virtual cameras: azimuth full circle (root about camera y), elevation "
        f"{cfg.elevation_deg[0]:g}..{cfg.elevation_deg[1]:g} deg, roll {cfg.roll_deg[0]:g}..{cfg.roll_deg[1]:g} deg, root depth "
        f"{cfg.distance_m[0]:g}..{cfg.distance_m[1]:g} m, focal {cfg.focal_px[0]:g}..{cfg.focal_px[1]:g} px, root off-axis tangent <= "
        f"{cfg.off_axis[0]:g} / {cfg.off_axis[1]:g}; pinhole projection; target camera s = f / z_root, t = projected root.",
        f"Detector noise: jitter {100 * cfg.jitter_box[0]:g}-{100 * cfg.jitter_box[1]:g} % of the box (more at low confidence), "
        f"confidences high if visible and 0.05-0.55 if self-occluded (occlusion ignored in {100 * cfg.occlusion_blind:g} % of frames), dropout",
        f"below a per-frame threshold {cfg.threshold[0]:g}-{cfg.threshold[1]:g} + {100 * cfg.random_dropout:g} % at random, "
        f"left/right swaps in {100 * cfg.swap_frames:g} % of frames, {100 * cfg.outliers:g} % outlier keypoints, "
        f"truncation (bottom {100 * cfg.truncate_bottom:g} %, top {100 * cfg.truncate_top:g} %, side {100 * cfg.truncate_side:g} % of frames).",
        "Loss: L1 of root-centred COCO-17 + std17 keypoints (m; predicted shape through the rig linearised at the",
        "sample's true shape) + L1 of the 2D reprojection (box units) + small rotation / shape / camera losses.",
        "",
        "Config: " + ", ".join(f"{k}={v}" for k, v in asdict(cfg).items()),
        f"Training: {info['samples']:,} synthesised samples ({cfg.steps} steps x {cfg.batch}), "
        f"{info['seconds'] / 60:.1f} min training, {total_seconds / 60:.1f} min in all, torch.set_num_threads({cfg.threads}).",
        "",
        "Held-out evaluation (mean over frames; mm; 12 limb joints of std17, root-centred; model std17 of the",
        "prediction against the RAW mocap std17 seen by the same camera; "
        f"{cfg.eval_cameras} fixed virtual cameras per sequence, seed {cfg.eval_seed}).",
        "MPJPE centres both on their own pelvis; the mocap pelvis sits ~10 cm from Anny's root head (the",
        "retargeting's fitted joint-definition offset), which is why even the retargeted truth scores ~85 mm",
        "there; 'centroid-aligned' centres both on the 12 joints' mean instead. PA-MPJPE is unaffected.",
    ]
    for label, res in evals.items():
        L.append(f"  {label} ({res.frames} frames):")
        for method, desc in (("lifter", "lifter"), ("oracle", "retargeted truth (floor)"), ("rest", "rest pose")):
            m = res.mean(method)
            L.append(f"    {desc:26s} MPJPE {m['mpjpe']:6.1f}  PA-MPJPE {m['pa_mpjpe']:6.1f}  (MPJPE centroid-aligned {m['mpjpe_mean']:6.1f})")
        for src in sorted(res.by_source):
            m = res.mean("lifter", src)
            L.append(f"      {src:24s} ({res.source_frames[src]:5d} frames) lifter MPJPE {m['mpjpe']:6.1f}  PA-MPJPE {m['pa_mpjpe']:6.1f}")
    L += ["", f"Rebuild: {command}", "", "Training sequences:"]
    L += [f"  {s.entry.file} ({len(s.pose)} frames)" for s in train_seqs]
    L += ["Held-out sequences:"]
    L += [f"  {s.entry.file} ({len(s.pose)} frames)" for s in list(held) + list(extra)]
    L += ["", "Training curve (every 250 steps): step, seconds, total, 3d (m), 2d (box)"]
    L += [f"  {h['step']} {h['seconds']} {h['total']} {h['3d']} {h['2d']}" for h in info["history"]]
    return "\n".join(L) + "\n"


def train_lifter(
    mocap_dir: Path,
    out: Path,
    cfg: TrainConfig = TrainConfig(),
    body=None,
    progress: Callable[[str], None] | None = print,
    command: str = "bundlebody init train",
) -> dict:
    """Load the corpus, train, evaluate on the held-out split, write ``out`` (+ ``.txt``). Returns a summary."""
    from bundlebody.body.anny import AnnyBody

    t0 = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    mocap_dir, out = Path(mocap_dir), Path(out)
    body = AnnyBody(dtype=torch.float64) if body is None else body
    train_seqs = load_corpus(body, mocap_dir, TRAIN_SOURCES, held_out=False, progress=progress, settings=TRAIN_SETTINGS)
    held = load_corpus(body, mocap_dir, TRAIN_SOURCES, held_out=True, raw=True, progress=progress)
    extra = load_corpus(body, mocap_dir, EXTRA_EVAL_SOURCES, held_out=True, raw=True, progress=progress)
    train_files = {s.entry.file for s in train_seqs}
    if train_files & {s.entry.file for s in list(held) + list(extra)}:
        raise BundleBodyError("a held-out sequence is in the training set", where=str(mocap_dir))
    data = prepare_train_data(body, train_seqs, cfg)
    if progress is not None:
        progress(
            f"[{time.perf_counter() - t0:6.0f} s] {len(train_seqs)} training sequences, {len(data.rotations)} frames with mirrors, "
            f"{data.anchors.shapes.shape[0]} shape anchors; training {cfg.steps} steps x {cfg.batch}"
        )
    net, info = train_network(data, cfg, progress)
    lifter = Lifter(net)
    evals = {"CMU held-out, noisy detections": evaluate(lifter, body, held, cfg)}
    evals["CMU held-out, clean keypoints"] = evaluate(lifter, body, held, cfg, noise=False)
    if extra:
        evals["HDM05 held-out (unseen dataset), noisy"] = evaluate(lifter, body, extra, cfg)
    total = time.perf_counter() - t0
    text = provenance_text(cfg, data, train_seqs, held, extra, net, info, evals, total, command)
    save_lifter(net, out, text)
    out.with_suffix(".txt").write_text(text)
    summary = {
        "parameters": parameter_count(net),
        "samples": info["samples"],
        "train_seconds": round(info["seconds"], 1),
        "total_seconds": round(total, 1),
        "file_bytes": out.stat().st_size,
        "eval": {k: {m: v.mean(m) for m in ("lifter", "oracle", "rest")} for k, v in evals.items()},
    }
    if progress is not None:
        for k, v in evals.items():
            m = v.mean("lifter")
            progress(f"{k}: lifter MPJPE {m['mpjpe']:.1f} mm, PA-MPJPE {m['pa_mpjpe']:.1f} mm ({v.frames} frames)")
    return summary


# ------------------------------------------------------------------------- pseudo-labels (issue 13)
# Weak supervision (the paper's section 5 and Tables 2 / 4): fine-tune a trained lifter on the data
# engine's bundle-adjusted frames (``bundlebody.training.pseudo_labels``), with the mocap corpus replayed
# under its own losses. On the pseudo-labels: the real detection is the input, the fit's COCO-17 3D
# keypoints the target through a Procrustes-aligned loss only (``loss="pa"``: no absolute 3D, no joint
# angles, no shape or camera targets), plus the 2D reprojection of the predicted keypoints onto the
# detection (box units, keypoints with confidence > 0). ``loss="full"`` adds the root-centred 3D L1.
@dataclass(frozen=True)
class PseudoConfig:
    """How the pseudo-labels enter fine-tuning (written into the provenance)."""

    loss: str = "pa"  # pa | full
    batch: int = 256  # pseudo-labelled samples per step (next to cfg.batch mocap samples)
    w_pa: float = 1.0
    w_full: float = 1.0  # only with loss="full"
    w_2d: float = 1.0
    mirror: float = 0.5  # probability that a pseudo sample is used mirrored
    w_teacher: float = 0.0  # keep the bone rotations near the starting lifter's on pseudo samples (0: off)
    w_prior: float = 0.0  # the pose prior's NLL of the non-root bone rotations on pseudo samples (0: off)


FINETUNE_CONFIG = dict(steps=800, batch=512, lr=2e-4, lr_final=1e-5, warmup=50)
"""``TrainConfig`` changes for fine-tuning (``bundlebody init train --pseudo-labels`` defaults). ``batch``: the
synthesised mocap samples per step, next to ``PseudoConfig.batch`` pseudo-labelled ones; 512 rather than 256
made every held-out set better or no worse over 3 seeds, with one round of pseudo-labels and with two (less
forgetting of the base's training motion; docs/RESULTS.md, 'Weak supervision'), for ~1.3x the time."""
FINETUNE_SETTINGS: dict[str, tuple[float, int]] | None = None
"""Mocap replay during fine-tuning samples the corpus as the prior does (cmu_daz_retargeted: the first
150 frames at 10 fps, retargeted once by ``bundlebody prior fit`` and cached) rather than the full-length
training settings (``TRAIN_SETTINGS``), so fine-tuning needs no long retargeting pass."""


@dataclass
class PseudoData:
    """Pseudo-labelled frames ready for batches (float32): features ``(N, 17, 3)``, usable ``(N,)``,
    target ``(N, 17, 3)`` (COCO-17, m), anchor ``(N,)`` (index into the extended anchors)."""

    features: torch.Tensor
    usable: torch.Tensor
    target: torch.Tensor
    anchor: torch.Tensor


def extend_anchors(a: Anchors, b: Anchors) -> Anchors:
    """The anchors of ``a`` followed by those of ``b`` (same rig layout)."""
    cat = lambda x, y: torch.cat([x, y])  # noqa: E731
    return Anchors(cat(a.shapes, b.shapes), cat(a.heads, b.heads), cat(a.d_heads, b.d_heads), cat(a.offsets, b.offsets),
                   cat(a.d_offsets, b.d_offsets), a.weights, a.parents, a.model_to_camera)  # fmt: skip


def prepare_pseudo_data(body, labels, data: TrainData) -> tuple[PseudoData, TrainData]:
    """Box-normalise the detections, and add one shape anchor per pseudo-labelled track (its fitted shape)
    to ``data.anchors`` (returned as a new TrainData)."""
    track_shapes = np.zeros((len(labels.tracks), labels.shape.shape[1]), np.float64)
    track_shapes[labels.track] = labels.shape
    extra = build_anchors(body, torch.from_numpy(track_shapes))
    offset = data.anchors.shapes.shape[0]
    data = TrainData(data.rotations, data.own_anchor, extend_anchors(data.anchors, extra), data.sequences, data.source_frames)
    norm = box_normalise(torch.from_numpy(labels.keypoints_2d).to(torch.float64))
    pseudo = PseudoData(norm.features.to(torch.float32), norm.usable, torch.from_numpy(labels.keypoints_3d).to(torch.float32),
                        torch.from_numpy(labels.track) + offset)  # fmt: skip
    return pseudo, data


def pseudo_losses(net: LifterNet, pseudo: PseudoData, idx: torch.Tensor, anchors: Anchors, pcfg: PseudoConfig, g: torch.Generator,
                  teacher: LifterNet | None = None, prior: GaussianMixture | None = None) -> dict[str, torch.Tensor]:  # fmt: skip
    """The pseudo-label terms of one batch ``idx``: ``pa`` (m), ``2d`` (box), ``full`` (m, root-centred L1), and with a
    ``teacher`` (the starting lifter, frozen) ``teacher``: the mean squared Frobenius distance of the non-root bone
    rotations to the teacher's. The PA keypoint loss leaves what no keypoint sees (a bone's twist) free to drift
    from where the base put it, off the pose prior's manifold; this term holds it there. With a ``prior`` (the
    joint-angle GMM bundle adjustment's E_J uses), ``prior``: the mean of its negative log-likelihood above its floor
    (nats, >= 0) of the predicted non-root rotations: it asks only that the pose be likely, not that it stay put."""
    from bundlebody.init.lifter import flip_features
    from bundlebody.training.pseudo_labels import pa_keypoint_loss

    features, target = pseudo.features[idx], pseudo.target[idx]
    mirror = torch.rand(idx.shape[0], generator=g) < pcfg.mirror
    if bool(mirror.any()):
        flip = list(COCO17_FLIP)
        mirrored = target[:, flip] * torch.tensor([-1.0, 1.0, 1.0])
        features = torch.where(mirror[:, None, None], flip_features(features), features)
        target = torch.where(mirror[:, None, None], mirrored, target)
    out = net(features)
    w = pseudo.usable[idx].to(torch.float32)
    denom = w.sum().clamp_min(1.0)
    Xp = anchor_keypoints(anchors, pseudo.anchor[idx], out.rotations, out.shape)[:, :17]
    lpa = pa_keypoint_loss(Xp, target)
    seen = (features[..., 2] > 0).to(torch.float32)
    x2 = torch.exp(out.log_scale)[:, None, None] * Xp[..., :2] + out.translation[:, None]
    l2d = ((x2 - features[..., :2]).abs().sum(-1) * seen).sum(1) / (2 * seen.sum(1)).clamp_min(1.0)
    lfull = (Xp - target).abs().mean((1, 2))
    mean = lambda v: (v * w).sum() / denom  # noqa: E731
    terms = {"pa": mean(lpa), "2d": mean(l2d), "full": mean(lfull)}
    terms["total"] = pcfg.w_pa * terms["pa"] + pcfg.w_2d * terms["2d"] + (pcfg.w_full * terms["full"] if pcfg.loss == "full" else 0.0)
    if teacher is not None:
        with torch.no_grad():
            held = teacher(features).rotations[:, 1:]
        terms["teacher"] = mean((out.rotations[:, 1:] - held).pow(2).sum((-1, -2)).mean(1))
        terms["total"] = terms["total"] + pcfg.w_teacher * terms["teacher"]
    if prior is not None:
        x = rotmat_to_rotvec(out.rotations[:, 1:].to(torch.float64)).flatten(1)
        terms["prior"] = mean((prior.negative_log_likelihood(x) - prior.nll_floor).to(torch.float32))
        terms["total"] = terms["total"] + pcfg.w_prior * terms["prior"]
    return terms


def load_net(path: Path) -> LifterNet:
    """The network of a lifter file, trainable (a copy; ``load_lifter``'s cache is left alone)."""
    import copy

    from bundlebody.init.lifter import load_lifter

    net = copy.deepcopy(load_lifter(path).net)
    net.train()
    return net


def finetune_network(
    data: TrainData,
    pseudo: PseudoData,
    net: LifterNet,
    cfg: TrainConfig,
    pcfg: PseudoConfig,
    progress: Callable[[str], None] | None = None,
    prior: GaussianMixture | None = None,
) -> tuple[LifterNet, dict]:
    """Fine-tune ``net``: every step ``cfg.batch`` synthesised mocap samples under ``losses`` plus
    ``pcfg.batch`` pseudo-labelled frames under ``pseudo_losses`` (AdamW, warmup + cosine, fixed seeds);
    ``prior``: the pose prior of ``pcfg.w_prior`` (needed when that is on)."""
    if pcfg.loss not in ("pa", "full"):
        raise BundleBodyError(f"must be pa or full, got {pcfg.loss!r}", where="--pseudo-loss")
    if pcfg.w_prior > 0 and (prior is None or prior.dim != 3 * (net.bones - 1)):
        raise BundleBodyError(f"needs a pose prior over the lifter's {net.bones - 1} non-root bones", where="w_prior")
    prior = prior if pcfg.w_prior > 0 else None
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    net.train()
    opt = _optimiser(net, cfg)
    teacher = None
    if pcfg.w_teacher > 0:
        import copy

        teacher = copy.deepcopy(net).eval().requires_grad_(False)
    n, m = len(data.rotations), len(pseudo.features)
    log = _StepLog(cfg.steps, max(1, min(250, cfg.steps // 8)))
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = _lr(step, cfg)
        idx = torch.randint(n, (cfg.batch,), generator=g)
        with torch.no_grad():
            batch, _, _ = synthesise(data.rotations, data.own_anchor, data.anchors, idx, g, cfg)
        terms = losses(net, batch, data.anchors, cfg)
        pterms = pseudo_losses(net, pseudo, torch.randint(m, (pcfg.batch,), generator=g), data.anchors, pcfg, g, teacher, prior)
        total = terms["total"] + pterms["total"]
        if not math.isfinite(total.item()):  # an enormous weight: stop before the network's weights turn NaN
            raise BundleBodyError(f"the fine-tuning loss is {total.item()} at step {step + 1} (pseudo-label weights {pcfg.w_pa:g}, "
                                  f"teacher {pcfg.w_teacher:g}, prior {pcfg.w_prior:g}): lower them", where="fine-tuning")  # fmt: skip
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        record = {"total": total.item(), "3d": terms["3d"].item(), "2d": terms["2d"].item(), "pseudo_pa": pterms["pa"].item(),
                  "pseudo_2d": pterms["2d"].item(), "pseudo_full": pterms["full"].item()}  # fmt: skip
        avg = log.add(step, record)
        if avg is not None and progress is not None:
            elapsed = avg["seconds"]
            progress(
                f"[{elapsed:6.0f} s] step {step + 1}/{cfg.steps} lr {_lr(step, cfg):.2e} loss {avg['total']:.4f} (mocap 3d "
                f"{1000 * avg['3d']:.1f} mm, 2d {avg['2d']:.4f}; pseudo PA {1000 * avg['pseudo_pa']:.1f} mm, 2d {avg['pseudo_2d']:.4f}, "
                f"full {1000 * avg['pseudo_full']:.1f} mm)"
            )
    net.eval()
    return net, {"seconds": log.seconds, "history": log.history, "samples": cfg.steps * cfg.batch,
                 "pseudo_samples": cfg.steps * pcfg.batch}  # fmt: skip


def finetune_provenance(base: Path, base_text: str, cfg: TrainConfig, pcfg: PseudoConfig, labels, data: TrainData, info: dict,
                        evals: dict[str, EvalResult], total_seconds: float, command: str) -> str:  # fmt: skip
    """The ``.txt`` of a fine-tuned lifter: the pseudo-label datasets and their counts, the settings, the
    held-out figures, then the base lifter's own provenance (indented)."""
    L = [
        "bundlebody lifter: per-frame COCO-17 2D keypoints -> Anny pose, shape and weak-perspective camera",
        "",
        f"Fine-tuned from {base} on the data engine's pseudo-labels (bundlebody init train --pseudo-labels).",
        "Licence of this file: the base lifter's (below) and that of every dataset's inputs listed here.",
        "",
        f"Pseudo-labels: {len(labels)} frames of {len(labels.tracks)} tracks from {len(labels.counts)} dataset(s); loss "
        + ("Procrustes-aligned COCO-17 3D (PA only: no absolute 3D, no joint angles)" if pcfg.loss == "pa" else "PA + root-centred 3D L1 (full)")
        + " + 2D reprojection onto the detection (box units).",
        *[f"  {line}" for line in labels.describe().splitlines()],
        "Input: the detections (keypoints_2d); target: the bundle-adjusted keypoints_3d; each track's fitted shape is a rig",
        f"anchor; mirrored with probability {pcfg.mirror:g}.",
        "Mocap replay: bundlebody.training.prior's corpus (the prior's sampling), the base training's synthesis and losses.",
        "",
        "Pseudo config: " + ", ".join(f"{k}={v}" for k, v in asdict(pcfg).items()),
        "Config: " + ", ".join(f"{k}={v}" for k, v in asdict(cfg).items()),
        f"Fine-tuning: {cfg.steps} steps x ({cfg.batch} mocap + {pcfg.batch} pseudo-labelled samples), {info['seconds'] / 60:.1f} min "
        f"training, {total_seconds / 60:.1f} min in all, torch.set_num_threads({cfg.threads}).",
        "",
        f"Held-out evaluation (as the base's: 12 limb joints of std17 vs the raw mocap; {cfg.eval_cameras} cameras per sequence, seed {cfg.eval_seed}):",
    ]
    for label, res in evals.items():
        mm = res.mean("lifter")
        L.append(f"  {label} ({res.frames} frames): lifter MPJPE {mm['mpjpe']:6.1f}  PA-MPJPE {mm['pa_mpjpe']:6.1f}")
    L += ["", f"Rebuild: {command}", "", "Curve: step, seconds, total, mocap 3d (m), mocap 2d, pseudo PA (m), pseudo 2d, pseudo full (m)"]
    L += [f"  {h['step']} {h['seconds']} {h['total']} {h['3d']} {h['2d']} {h['pseudo_pa']} {h['pseudo_2d']} {h['pseudo_full']}" for h in info["history"]]
    L += ["", "Base lifter's provenance:"] + [f"| {line}" for line in base_text.splitlines()]
    return "\n".join(L) + "\n"


def finetune_lifter(
    mocap_dir: Path,
    out: Path,
    labels,
    cfg: TrainConfig | None = None,
    pcfg: PseudoConfig = PseudoConfig(),
    init_from: Path | None = None,
    body=None,
    progress: Callable[[str], None] | None = print,
    command: str = "bundlebody init train --pseudo-labels ...",
    evaluate_held_out: bool = True,
) -> dict:
    """Fine-tune the lifter ``init_from`` (default: the shipped one) on ``labels``
    (``pseudo_labels.PseudoLabels``) with the mocap corpus replayed; evaluate on the held-out split;
    write ``out`` (+ ``.txt``). Returns a summary."""
    from dataclasses import replace

    from bundlebody.body.anny import AnnyBody
    from bundlebody.init.lifter import default_lifter_path, load_lifter

    t0 = time.perf_counter()
    cfg = replace(TrainConfig(), **FINETUNE_CONFIG) if cfg is None else cfg
    torch.set_num_threads(cfg.threads)
    mocap_dir, out = Path(mocap_dir), Path(out)
    base = default_lifter_path() if init_from is None else Path(init_from)
    base_text = load_lifter(base).provenance
    net = load_net(base)
    body = AnnyBody(dtype=torch.float64) if body is None else body
    train_seqs = load_corpus(body, mocap_dir, TRAIN_SOURCES, held_out=False, progress=progress, settings=FINETUNE_SETTINGS)
    data = prepare_train_data(body, train_seqs, cfg)
    pseudo, data = prepare_pseudo_data(body, labels, data)
    if progress is not None:
        progress(f"[{time.perf_counter() - t0:6.0f} s] {len(train_seqs)} mocap sequences ({len(data.rotations)} frames with mirrors), "
                 f"{len(pseudo.features)} pseudo-labelled frames of {len(labels.tracks)} tracks; fine-tuning {cfg.steps} steps")  # fmt: skip
    prior = None
    if pcfg.w_prior > 0:
        from bundlebody.prior.files import load_pose_prior

        prior = load_pose_prior(bones=tuple(body.optimised_bones[1:]))
    net, info = finetune_network(data, pseudo, net, cfg, pcfg, progress, prior)
    evals: dict[str, EvalResult] = {}
    if evaluate_held_out:
        held = load_corpus(body, mocap_dir, TRAIN_SOURCES, held_out=True, raw=True, progress=progress)
        extra = load_corpus(body, mocap_dir, EXTRA_EVAL_SOURCES, held_out=True, raw=True, progress=progress)
        lifter = Lifter(net)
        evals["CMU held-out, noisy detections"] = evaluate(lifter, body, held, cfg)
        if extra:
            evals["HDM05 held-out (unseen dataset), noisy"] = evaluate(lifter, body, extra, cfg)
    total = time.perf_counter() - t0
    text = finetune_provenance(base, base_text, cfg, pcfg, labels, data, info, evals, total, command)
    save_lifter(net, out, text)
    out.with_suffix(".txt").write_text(text)
    summary = {
        "base": str(base), "pseudo_frames": len(labels), "pseudo_tracks": len(labels.tracks), "datasets": labels.counts,
        "train_seconds": round(info["seconds"], 1), "total_seconds": round(total, 1), "history": info["history"],
        "eval": {k: v.mean("lifter") for k, v in evals.items()},
    }  # fmt: skip
    if progress is not None:
        for k, v in evals.items():
            mm = v.mean("lifter")
            progress(f"{k}: lifter MPJPE {mm['mpjpe']:.1f} mm, PA-MPJPE {mm['pa_mpjpe']:.1f} mm ({v.frames} frames)")
    return summary
