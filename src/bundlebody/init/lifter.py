"""The per-frame initialiser ("the lifter"): COCO-17 2D keypoints -> Anny pose, shape and weak-perspective camera.

It replaces the paper's HMR initialisation (an image network) with a small network on keypoints only,
trained on free mocap (``bundlebody.training.lifter``). Per frame:

* **Input** ``(17, 3)`` ``[x, y, conf]`` px, *box-normalised* (``box_normalise``): the box is the extent
  of the confident keypoints (``conf >= BOX_CONFIDENCE``, or every detected one when fewer than two are
  confident), centre ``c`` = its midpoint, scale ``b`` = its larger side; each detected keypoint becomes
  ``[(x - c) / b, (y - c) / b, conf]`` (coordinates clipped to +-``INPUT_CLIP``), missing ones (conf 0 or
  non-finite) become zeros. The features are therefore exactly invariant to translating and scaling the
  keypoints.
* **Network** (``LifterNet``): a pre-norm residual MLP (``Linear(51, W)``, ``blocks`` x
  ``[LayerNorm, Linear(W, W), GELU, Linear(W, W)]`` + skip, ``LayerNorm``, ``Linear(W, 105)``), float32.
* **Output**: the 16 optimised bones' rotations in 6D (Zhou et al.; bone 0 in camera axes, the others in
  Anny's world-aligned local axes, as ``bundlebody.body.model`` says; predicted as offsets from the
  identity), the 6 unconstrained shape values (offsets from the training mean) and the weak-perspective
  camera in box units ``[log s_box, tx_box, ty_box]``, with ``x_box = s_box X[:2] + t_box``. In image
  pixels (``x = s X[:2] + t``): ``s = b s_box``, ``t = c + b t_box``.

``Lifter.predict`` turns a clip ``(T, 17, 3)`` into ``BodyParams``: the clip's shape is the per-dimension
median of the per-frame shapes of the frames it could use; poses and cameras are per frame; frames with
fewer than two detected keypoints (nothing to normalise by) copy the nearest usable frame's pose and
camera, as ``rest_initialisation`` does for cameras.

The weights file (``bundlebody/data/lifter.pt``) is a ``torch.save`` dict: ``format``, ``version``,
``config`` (network sizes), ``bones``, ``shape_names``, ``shape_mean``, ``log_scale_mean``,
``state_dict`` (float32) and ``provenance`` (the text of ``lifter.txt``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bundlebody.body.anny import ANNY_OPTIMISED_BONES
from bundlebody.body.rotations import rotmat_to_rotvec, sixd_to_rotmat
from bundlebody.errors import BundleBodyError
from bundlebody.solve.problem import BodyParams, nearest_valid_frames

FORMAT = "bundlebody-lifter"
VERSION = 1
KEYPOINTS = 17
BOX_CONFIDENCE = 0.1
"""Keypoints at or above this confidence define the person's box (see ``box_normalise``)."""
INPUT_CLIP = 3.0
"""Box-normalised coordinates are clipped to +- this (outliers far outside the box)."""
ANNY_SHAPE_NAMES = ("gender", "age", "muscle", "weight", "height", "proportions")
IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
LIFTER_FILE = "lifter.pt"


# ------------------------------------------------------------------------------------ normalisation
@dataclass(frozen=True)
class NormalisedKeypoints:
    """Box-normalised keypoints of T frames.

    Attributes:
        features: ``(T, 17, 3)`` ``[(x - c) / b, (y - c) / b, conf]``, zeros for missing keypoints.
        centre: ``(T, 2)`` box centre ``c``, px.
        scale: ``(T,)`` box scale ``b`` (the box's larger side), px; 1 where the frame is not usable.
        usable: ``(T,)`` bool: at least two detected keypoints with a non-zero extent.
    """

    features: torch.Tensor
    centre: torch.Tensor
    scale: torch.Tensor
    usable: torch.Tensor


def box_normalise(keypoints: torch.Tensor | np.ndarray) -> NormalisedKeypoints:
    """``(..., 17, 3)`` ``[x, y, conf]`` px -> box-normalised features (see the module docstring).

    Non-finite coordinates or confidences count as missing; confidences are clipped to [0, 1].
    Differentiable in the coordinates almost everywhere (the box is a min/max); used both for training
    and for inference, so the two see the same normalisation.
    """
    kp = torch.as_tensor(keypoints)
    if not kp.is_floating_point():
        kp = kp.to(torch.float64)
    if kp.shape[-2:] != (KEYPOINTS, 3):
        raise BundleBodyError(f"keypoints must be (..., 17, 3) [x, y, conf], got {tuple(kp.shape)}", where="keypoints")
    xy = kp[..., :2]
    conf = kp[..., 2]
    finite = torch.isfinite(xy).all(-1) & torch.isfinite(conf)
    conf = torch.where(finite, conf, torch.zeros_like(conf)).clamp(0.0, 1.0)
    xy = torch.where(finite[..., None], xy, torch.zeros_like(xy))
    seen = conf > 0
    strong = conf >= BOX_CONFIDENCE
    use_strong = strong.sum(-1, keepdim=True) >= 2
    box = torch.where(use_strong, strong, seen)
    big = torch.finfo(xy.dtype).max
    lo = torch.where(box[..., None], xy, torch.full_like(xy, big)).amin(-2)
    hi = torch.where(box[..., None], xy, torch.full_like(xy, -big)).amax(-2)
    has_box = box.sum(-1) >= 2
    lo = torch.where(has_box[..., None], lo, torch.zeros_like(lo))
    hi = torch.where(has_box[..., None], hi, torch.zeros_like(hi))
    centre = 0.5 * (lo + hi)
    extent = (hi - lo).amax(-1)
    usable = has_box & (extent > 0)
    scale = torch.where(usable, extent, torch.ones_like(extent))
    rel = ((xy - centre[..., None, :]) / scale[..., None, None]).clamp(-INPUT_CLIP, INPUT_CLIP)
    rel = torch.where(seen[..., None] & usable[..., None, None], rel, torch.zeros_like(rel))
    c = torch.where(seen & usable[..., None], conf, torch.zeros_like(conf))
    return NormalisedKeypoints(torch.cat([rel, c[..., None]], -1), centre, scale, usable)


def flip_features(features: torch.Tensor) -> torch.Tensor:
    """Box-normalised features of the mirrored image (x -> -x, left/right keypoints swapped)."""
    from bundlebody.body.model import COCO17_FLIP

    out = features[..., list(COCO17_FLIP), :].clone()
    out[..., 0] = -out[..., 0]
    return out


# ------------------------------------------------------------------------------------------ network
class _Block(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(nn.functional.gelu(self.fc1(self.norm(x))))


@dataclass(frozen=True)
class LifterOutput:
    """Raw per-frame network output, decoded (float32, box units).

    Attributes:
        rotations: ``(N, B, 3, 3)`` bone rotations (bone 0 in camera axes).
        shape: ``(N, S)`` unconstrained shape.
        log_scale: ``(N,)`` log of the weak-perspective scale in box units.
        translation: ``(N, 2)`` weak-perspective translation in box units.
    """

    rotations: torch.Tensor
    shape: torch.Tensor
    log_scale: torch.Tensor
    translation: torch.Tensor


class LifterNet(nn.Module):
    """The residual MLP (see the module docstring). ``forward(features (N, 17, 3)) -> LifterOutput``."""

    def __init__(self, width: int = 512, blocks: int = 4, bones: int = 16, shape_dim: int = 6) -> None:
        super().__init__()
        self.width, self.blocks_count, self.bones, self.shape_dim = width, blocks, bones, shape_dim
        self.inp = nn.Linear(3 * KEYPOINTS, width)
        self.blocks = nn.ModuleList(_Block(width) for _ in range(blocks))
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, 6 * bones + shape_dim + 3)
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("identity6", torch.tensor(IDENTITY_6D).repeat(bones, 1))
        self.register_buffer("shape_mean", torch.zeros(shape_dim))
        self.register_buffer("log_scale_mean", torch.zeros(()))

    def forward(self, features: torch.Tensor) -> LifterOutput:
        x = self.inp(features.reshape(features.shape[0], -1))
        for block in self.blocks:
            x = block(x)
        y = self.out(self.norm(x))
        B, S = self.bones, self.shape_dim
        sixd = y[:, : 6 * B].reshape(-1, B, 6) + self.identity6
        return LifterOutput(
            rotations=sixd_to_rotmat(sixd),
            shape=y[:, 6 * B : 6 * B + S] + self.shape_mean,
            log_scale=y[:, 6 * B + S] + self.log_scale_mean,
            translation=y[:, 6 * B + S + 1 : 6 * B + S + 3],
        )


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


# ------------------------------------------------------------------------------------------- lifter
class Lifter:
    """A trained lifter: ``predict(keypoints (T, 17, 3) px) -> BodyParams`` (float64, camera in px).

    Args:
        net: the trained network.
        bones: the optimised bones it predicts (Anny's, in order).
        shape_names: the shape parameters it predicts.
        provenance: where the weights came from (the text of ``lifter.txt``).
        flip_average: also run the mirrored input and average the two (test-time augmentation).
    """

    def __init__(
        self,
        net: LifterNet,
        bones: tuple[str, ...] = ANNY_OPTIMISED_BONES,
        shape_names: tuple[str, ...] = ANNY_SHAPE_NAMES,
        provenance: str = "",
        flip_average: bool = True,
    ) -> None:
        self.net = net.eval()
        self.bones = tuple(bones)
        self.shape_names = tuple(shape_names)
        self.provenance = provenance
        self.flip_average = flip_average

    def check_body(self, body) -> None:
        """Raise BundleBodyError unless ``body`` has the bones and shape parameters the lifter predicts."""
        if tuple(body.optimised_bones) != self.bones or tuple(body.shape_names) != self.shape_names:
            raise BundleBodyError(
                f"the lifter predicts {self.bones} / shape {self.shape_names}; body model {body.name!r} has "
                f"{tuple(body.optimised_bones)} / {tuple(body.shape_names)}",
                where="lifter",
            )

    @torch.no_grad()
    def run(self, features: torch.Tensor, chunk: int = 4096) -> LifterOutput:
        """The network on ``(N, 17, 3)`` box-normalised features (float32, chunked), flip-averaged if set."""
        outs = []
        for i in range(0, features.shape[0], chunk):
            f = features[i : i + chunk].to(torch.float32)
            o = self.net(f)
            if self.flip_average:
                o = _average(o, mirror_output(self.net(flip_features(f))))
            outs.append(o)
        if not outs:
            B, S = len(self.bones), len(self.shape_names)
            return LifterOutput(torch.zeros(0, B, 3, 3), torch.zeros(0, S), torch.zeros(0), torch.zeros(0, 2))
        return LifterOutput(*(torch.cat([getattr(o, k) for o in outs]) for k in ("rotations", "shape", "log_scale", "translation")))

    def predict_frames(self, keypoints: torch.Tensor | np.ndarray) -> tuple[BodyParams, torch.Tensor, torch.Tensor]:
        """Per-frame predictions without filling: ``(BodyParams with shape (T, S), per-frame shapes, usable (T,))``.

        The returned BodyParams' ``shape`` is per frame ``(T, S)`` (not a clip shape); unusable frames
        hold whatever the network gives for all-zero features.
        """
        kp = torch.as_tensor(keypoints)
        if kp.ndim != 3 or kp.shape[1:] != (KEYPOINTS, 3):
            raise BundleBodyError(f"keypoints must be (T, 17, 3) [x, y, conf], got {tuple(kp.shape)}", where="keypoints")
        norm = box_normalise(kp.to(torch.float64))
        out = self.run(norm.features)
        T = kp.shape[0]
        pose = rotmat_to_rotvec(out.rotations.to(torch.float64)).reshape(T, len(self.bones), 3)
        s = torch.exp(out.log_scale.to(torch.float64)) * norm.scale
        t = norm.centre + norm.scale[:, None] * out.translation.to(torch.float64)
        camera = torch.cat([s[:, None], t], -1)
        shape = out.shape.to(torch.float64)
        return BodyParams(shape, pose, camera), shape, norm.usable

    @torch.no_grad()
    def flip_disagreement(self, keypoints: torch.Tensor | np.ndarray, rig) -> torch.Tensor:
        """``(T, 17)`` m: for each COCO-17 keypoint, how far the network's pose for the image lies from its pose
        for the mirrored image (mapped back), both posed on ``rig`` (a float64 COCO-17 ``KeypointRig`` at the
        clip's shape) and centred on their hips' midpoint. Frames the lifter cannot use take their nearest usable
        frame's value, as :meth:`predict` fills their poses. The lifter's own estimate of its error: on HDM05
        clips it never trained on the frame's mean ranks its PA-MPJPE with Spearman 0.60 (detector-like noise; 0.70 exact 2D)
        (docs/RESULTS.md, "Trusting the lifter per keypoint")."""
        from bundlebody.body.rig import rig_keypoints

        kp = torch.as_tensor(keypoints)
        if kp.ndim != 3 or kp.shape[1:] != (KEYPOINTS, 3):
            raise BundleBodyError(f"keypoints must be (T, 17, 3) [x, y, conf], got {tuple(kp.shape)}", where="keypoints")
        norm = box_normalise(kp.to(torch.float64))
        if not bool(norm.usable.any()):
            raise BundleBodyError("no frame has two or more detected keypoints", where="keypoints")
        features = norm.features.to(torch.float32)
        poses = []
        for out in (self.net(features), mirror_output(self.net(flip_features(features)))):
            X = rig_keypoints(rig, rotmat_to_rotvec(out.rotations.to(torch.float64)))
            poses.append(X - X[:, [11, 12]].mean(1, keepdim=True))  # COCO-17 hips
        return (poses[0] - poses[1]).norm(dim=-1)[nearest_valid_frames(norm.usable)]

    def predict(self, keypoints: torch.Tensor | np.ndarray) -> BodyParams:
        """``(T, 17, 3)`` ``[x, y, conf]`` px -> BodyParams (clip shape, per-frame pose and px camera), float64.

        Raises BundleBodyError if no frame has two detected keypoints.
        """
        frames, shapes, usable = self.predict_frames(keypoints)
        if not bool(usable.any()):
            raise BundleBodyError("no frame has two or more detected keypoints", where="keypoints")
        nearest = nearest_valid_frames(usable)
        shape = shapes[usable].median(0).values
        return BodyParams(shape.clone(), frames.pose[nearest].clone(), frames.camera[nearest].clone())


def keypoint_trust(disagreement: torch.Tensor, scale_m: float) -> torch.Tensor:
    """E_I's weight of each initial keypoint from the lifter's flip disagreement ``d`` (m, any shape):
    ``1 / (1 + (d / scale_m)^2)``, in (0, 1], 1/2 at ``d = scale_m``
    (:func:`bundlebody.solve.problem.make_problem`'s ``init_weights``)."""
    if not (math.isfinite(scale_m) and scale_m > 0):
        raise BundleBodyError(f"the trust scale must be a positive number of metres, got {scale_m}", where="scale_m")
    return 1.0 / (1.0 + (disagreement / scale_m) ** 2)


def _average(a: LifterOutput, b: LifterOutput) -> LifterOutput:
    """Mean of two outputs (rotations: chordal mean, re-orthonormalised by SVD)."""
    u, _, vt = torch.linalg.svd(a.rotations + b.rotations)
    d = torch.sign(torch.linalg.det(u @ vt))
    fix = torch.ones(*d.shape, 3, dtype=d.dtype)
    fix[..., 2] = d
    R = u @ (fix[..., None] * vt)
    return LifterOutput(R, 0.5 * (a.shape + b.shape), 0.5 * (a.log_scale + b.log_scale), 0.5 * (a.translation + b.translation))


BONE_FLIP: tuple[int, ...] = tuple(
    ANNY_OPTIMISED_BONES.index(b.replace(".L", ".X").replace(".R", ".L").replace(".X", ".R")) for b in ANNY_OPTIMISED_BONES
)
"""Index of each optimised bone's left/right mirror."""

_MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))


def mirror_rotations(R: torch.Tensor) -> torch.Tensor:
    """``(..., B, 3, 3)`` rotations of a pose -> those of its mirror image (x -> -x, left/right bones swapped).

    Anny's skeleton is left/right symmetric about model X = 0 (camera x = 0) to a fraction of a millimetre
    (keypoints of a mirrored pose match the mirrored keypoints within ~0.2 mm), so
    ``D' = S D S`` with ``S = diag(-1, 1, 1)`` (a rotation vector ``(x, y, z)`` becomes ``(x, -y, -z)``).
    """
    S = _MIRROR.to(R.dtype)
    return (S @ R @ S)[..., list(BONE_FLIP), :, :]


def mirror_output(o: LifterOutput) -> LifterOutput:
    """The output for the mirrored image, mapped back to the original image (shape is symmetric)."""
    t = o.translation.clone()
    t[:, 0] = -t[:, 0]
    return LifterOutput(mirror_rotations(o.rotations), o.shape, o.log_scale, t)


# -------------------------------------------------------------------------------------------- files
def default_lifter_path() -> Path:
    """The shipped weights (``bundlebody/data/lifter.pt``)."""
    return Path(str(resources.files("bundlebody").joinpath("data", LIFTER_FILE)))


def lifter_payload(net: LifterNet, provenance: str) -> dict[str, Any]:
    """The dict that ``save_lifter`` writes."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": {"width": net.width, "blocks": net.blocks_count, "bones": net.bones, "shape_dim": net.shape_dim},
        "bones": list(ANNY_OPTIMISED_BONES),
        "shape_names": list(ANNY_SHAPE_NAMES),
        "state_dict": {k: v.detach().to(torch.float32).clone() for k, v in net.state_dict().items()},
        "provenance": provenance,
    }


def save_lifter(net: LifterNet, path: str | Path, provenance: str) -> Path:
    """Write the weights atomically (a temporary file, then a rename)."""
    import os

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(lifter_payload(net, provenance), tmp)
    os.replace(tmp, path)
    return path


def load_lifter(path: str | Path | None = None, flip_average: bool = True) -> Lifter:
    """Load a lifter (the shipped one by default). A missing, truncated or corrupt file, or one of another
    format, raises BundleBodyError naming the file."""
    path = default_lifter_path() if path is None else Path(path)
    return _load_cached(str(path), _stamp(path), flip_average)


def _stamp(path: Path) -> tuple[int, int]:
    try:
        st = path.stat()
    except OSError:
        raise BundleBodyError("lifter weights not found (rebuild: bundlebody init train)", where=str(path)) from None
    return (st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4)
def _load_cached(path: str, stamp: tuple[int, int], flip_average: bool) -> Lifter:
    hint = "rebuild it with `bundlebody init train`"
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise BundleBodyError(
            f"not a readable lifter weights file ({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}); {hint}",
            where=path,
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise BundleBodyError(f"not a bundlebody lifter weights file; {hint}", where=path)
    if payload.get("version") != VERSION:
        raise BundleBodyError(f"lifter weights version {payload.get('version')!r}, this bundlebody reads {VERSION}; {hint}", where=path)
    try:
        cfg = payload["config"]
        net = LifterNet(int(cfg["width"]), int(cfg["blocks"]), int(cfg["bones"]), int(cfg["shape_dim"]))
        net.load_state_dict(payload["state_dict"])
        bones, shape_names = tuple(payload["bones"]), tuple(payload["shape_names"])
    except Exception as error:
        raise BundleBodyError(f"lifter weights do not match the network ({type(error).__name__}: {error}); {hint}", where=path) from None
    if not all(bool(torch.isfinite(v).all()) for v in net.state_dict().values()):
        raise BundleBodyError(f"lifter weights are not finite; {hint}", where=path)
    return Lifter(net, bones, shape_names, str(payload.get("provenance", "")), flip_average=flip_average)


@dataclass(frozen=True)
class LifterInitialiser:
    """The lifter as a clip's initialiser: ``initialise(body, keypoints (T, 17, 3)) -> BodyParams``
    (:func:`lifter_initialisation`), and ``initialise.trust(body, keypoints, init, scale_m) -> (T, 17)``: E_I's
    weight of each keypoint of ``init`` from the lifter's flip disagreement (:func:`keypoint_trust`, posed at
    ``init``'s shape), read by :func:`bundlebody.fitting.initialise_with_trust`. ``path``: the weights (None: shipped)."""

    path: str | Path | None = None

    def __call__(self, body, keypoints: torch.Tensor) -> BodyParams:
        return lifter_initialisation(body, keypoints, self.path)

    def trust(self, body, keypoints: torch.Tensor, init: BodyParams, scale_m: float) -> torch.Tensor:
        rig = body.keypoint_rig(init.shape.to(torch.float64), "coco17", shape_derivatives=False).to(torch.float64)
        return keypoint_trust(load_lifter(self.path).flip_disagreement(keypoints, rig), scale_m)


def lifter_initialisation(body, keypoints: torch.Tensor, path: str | Path | None = None) -> BodyParams:
    """The lifter's initialisation of one clip (a drop-in for ``fitting.rest_initialisation``)."""
    lifter = load_lifter(path)
    lifter.check_body(body)
    return lifter.predict(keypoints)
