"""One whole-video fitting problem: observations, initialisation, weights, and the total energy (eq. 1).

Internally 2D quantities are in *reference pixels*: image pixels times ``reference_image_size /
max(width, height)``, so the paper's weights (tuned on ~450 px frames) mean the same on any video. The
camera ``[s, tx, ty]`` stays in image pixels at the interface; its temporal term uses normalised units
(divided by half the reference size, as HMR's camera).
"""

from __future__ import annotations

import math

from dataclasses import dataclass, replace

import torch

from bundlebody.body.model import BodyModel, KeypointRig
from bundlebody.body.rig import rig_keypoints
from bundlebody.camera import project
from bundlebody.config import EnergyWeights
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.energy.robust import Robust
from bundlebody.errors import BundleBodyError
from bundlebody.frames import nearest_frames
from bundlebody.solve.residuals import Block, PriorTerm, Term, Terms, reprojection_block, reprojection_error

TERM_NAMES = ("E_R", "E_I", "E_J", "E_T3d", "E_T2d", "E_Tcam")
"""Per-frame energy terms, in the order they are reported."""


@dataclass(frozen=True)
class BodyParams:
    """The unknowns of one clip.

    Attributes:
        shape: ``(S,)`` unconstrained shape, one for the clip.
        pose: ``(T, B, 3)`` axis-angle of the optimised bones (root = global rotation, camera axes).
        camera: ``(T, 3)`` weak-perspective ``[s px/m, tx px, ty px]``: ``x = s X[:2] + t``.
    """

    shape: torch.Tensor
    pose: torch.Tensor
    camera: torch.Tensor

    @property
    def frames(self) -> int:
        return int(self.pose.shape[0])

    def to(self, dtype: torch.dtype) -> "BodyParams":
        return BodyParams(self.shape.to(dtype), self.pose.to(dtype), self.camera.to(dtype))

    def detach(self) -> "BodyParams":
        return BodyParams(self.shape.detach().clone(), self.pose.detach().clone(), self.camera.detach().clone())


@dataclass(frozen=True)
class Problem:
    """Everything the energy needs, in solver units (float64, reference pixels).

    Attributes:
        body: the body model.
        keypoints_2d: ``(T, K, 2)`` detections, reference px.
        confidences: ``(T, K)`` in [0, 1] (0 = missing).
        init: the initial estimate (its camera in reference px).
        keypoints_3d_init: ``(T, K, 3)`` m, the initial estimate's keypoints (X~ of eq. 8).
        weights: energy weights.
        prior: the joint-angle GMM over the non-root optimised bones, or None (E_J then off).
        pixel_scale: reference px per image px.
        image_size: ``(width, height)`` image px.
        candidates_2d: ``(T, P, K, 3)`` [x, y, conf] reference px: every detection of the frame, for the
            robust variant's inner min over people (paper §4); None: only ``keypoints_2d`` is fitted.
        candidates_3d_init: ``(T, Q, K, 3)`` m: initial keypoints of every candidate (inner min of E_I);
            None: only ``keypoints_3d_init``.
        focal: focal length, reference px, for perspective projection (:func:`bundlebody.camera.project`);
            None: weak perspective (the paper's camera).
        principal: ``(2,)`` principal point, reference px (the image centre), used with ``focal``.
        init_weights: ``(T, K)`` in [0, 1]: how far E_I trusts each initial keypoint (e.g. the lifter's own
            agreement with its mirrored prediction, :func:`bundlebody.init.lifter.keypoint_trust`); None: 1. In a
            frame whose inner min of E_I picks another person's estimate the weights are 1.
    """

    body: BodyModel
    keypoints_2d: torch.Tensor
    confidences: torch.Tensor
    init: BodyParams
    keypoints_3d_init: torch.Tensor
    weights: EnergyWeights
    prior: GaussianMixture | None
    pixel_scale: float
    image_size: tuple[float, float]
    candidates_2d: torch.Tensor | None = None
    candidates_3d_init: torch.Tensor | None = None
    focal: float | None = None
    principal: torch.Tensor | None = None
    init_weights: torch.Tensor | None = None

    @property
    def frames(self) -> int:
        return int(self.keypoints_2d.shape[0])

    @property
    def camera_unit(self) -> float:
        """Reference px per normalised camera unit (half the reference image size)."""
        return 0.5 * self.weights.reference_image_size

    def robust_functions(self) -> dict[str, Robust]:
        return robust_functions(self.weights)


def robust_functions(w: EnergyWeights) -> dict[str, Robust]:
    """The robust function of each kind of residual under weights ``w``: ``2d`` (E_R: Huber, or the paper's
    hinge), ``2d_temporal``, ``3d``, ``camera``, ``shape``."""
    hinge = w.reprojection == "hinge"
    return {
        "2d": Robust(w.hinge_huber_px, w.hinge_px) if hinge else Robust(w.huber_2d),
        "2d_temporal": Robust(w.huber_2d),
        "3d": Robust(w.huber_3d),
        "camera": Robust(w.huber_camera),
        "shape": Robust(w.huber_shape),
    }


def nearest_valid_frames(valid: torch.Tensor) -> torch.Tensor:
    """``(T,)`` bool -> ``(T,)`` int64: each frame's nearest frame where ``valid`` holds (itself if it does;
    the earlier one on a tie; :func:`bundlebody.frames.nearest_frames`). The paper initialises skipped
    frames from the nearest non-skipped frame. Raises if no frame is valid."""
    nearest = nearest_frames(valid.detach().cpu().numpy())
    if nearest.size == 0 or nearest[0] < 0:
        raise BundleBodyError("no frame has any detected keypoint", where="keypoints")
    return torch.from_numpy(nearest).to(valid.device)


def make_problem(
    body: BodyModel,
    keypoints_2d: torch.Tensor,
    confidences: torch.Tensor,
    init: BodyParams,
    weights: EnergyWeights,
    image_size: tuple[float, float],
    prior: GaussianMixture | None = None,
    candidates: torch.Tensor | None = None,
    candidate_inits: list[BodyParams] | None = None,
    focal_px: float | None = None,
    candidate_init_frames: torch.Tensor | None = None,
    init_weights: torch.Tensor | None = None,
) -> Problem:
    """Build a Problem from image-pixel inputs: ``keypoints_2d (T, K, 2)`` px, ``confidences (T, K)``,
    ``init`` with its camera in image px. Missing or non-finite keypoints get confidence 0.

    ``candidates (T, P, K, 3)`` [x, y, conf] px: all detections of each frame (zero-padded), for the inner
    min of the robust reprojection term; ``candidate_inits``: further initial estimates whose keypoints
    enter the inner min of E_I (each with the clip's frames), ``candidate_init_frames (T, Q)`` bool the frames
    each one is an estimate of somebody in (elsewhere it stands for ``init``; default: every frame);
    ``focal_px``: the camera's focal length in image px for perspective projection about the image centre
    (None: weak perspective); ``init_weights (T, K)`` in [0, 1]: E_I's weight of each initial keypoint (None: 1)."""
    T = keypoints_2d.shape[0]
    if T == 0:
        raise BundleBodyError("the clip has no frames", where="keypoints")
    if init.pose.shape[0] != T or init.camera.shape != (T, 3):
        raise BundleBodyError(f"initialisation has {init.pose.shape[0]} frames, keypoints have {T}", where="init")
    kp = keypoints_2d.to(torch.float64)
    conf = confidences.to(torch.float64).clone()
    bad = ~torch.isfinite(kp).all(-1) | ~torch.isfinite(conf)
    conf[bad] = 0.0
    conf = conf.clamp(0.0, 1.0)
    kp = torch.where(bad[..., None], torch.zeros_like(kp), kp)
    longest = float(max(image_size))
    if not longest > 0:
        raise BundleBodyError(f"image size must be positive, got {image_size}", where="image_size")
    scale = weights.reference_image_size / longest
    if focal_px is not None and not (math.isfinite(focal_px) and focal_px > 0):
        raise BundleBodyError(f"focal length must be a positive number of pixels, got {focal_px}", where="focal")
    init64 = init.to(torch.float64)
    init_ref = replace(init64, camera=init64.camera * scale)
    if prior is not None and prior.dim != 3 * (len(body.optimised_bones) - 1):
        raise BundleBodyError(
            f"pose prior has dimension {prior.dim}, the body model's non-root optimised bones need "
            f"{3 * (len(body.optimised_bones) - 1)}",
            where="prior",
        )
    rig = body.keypoint_rig(init64.shape, "coco17", shape_derivatives=False).to(torch.float64)
    X_init = rig_keypoints(rig, init64.pose)
    cand_2d = cand_3d = None
    if candidates is not None:
        cand = candidates.to(torch.float64).clone()
        if cand.ndim != 4 or cand.shape[0] != T or cand.shape[2:] != kp.shape[1:2] + (3,):
            raise BundleBodyError(f"candidates must be (T, P, {kp.shape[1]}, 3), got {tuple(cand.shape)}", where="candidates")
        bad_c = ~torch.isfinite(cand).all(-1)
        cand[bad_c] = 0.0
        cand[..., 2] = cand[..., 2].clamp(0.0, 1.0)
        cand[..., :2] *= scale
        cand_2d = cand
    if candidate_inits:
        extra = [rig_keypoints(body.keypoint_rig(c.shape.to(torch.float64), "coco17", shape_derivatives=False).to(torch.float64),
                               c.pose.to(torch.float64)) for c in candidate_inits]  # fmt: skip
        cand_3d = torch.stack([X_init, *extra], 1)
        if candidate_init_frames is not None:
            mask = torch.as_tensor(candidate_init_frames, dtype=torch.bool)
            if mask.shape != (T, len(candidate_inits)):
                raise BundleBodyError(f"candidate_init_frames must be ({T}, {len(candidate_inits)}), got {tuple(mask.shape)}",
                                      where="candidate_init_frames")  # fmt: skip
            cand_3d[:, 1:] = torch.where(mask[:, :, None, None], cand_3d[:, 1:], X_init[:, None])
    trust = None
    if init_weights is not None:
        trust = torch.as_tensor(init_weights, dtype=torch.float64)
        if trust.shape != kp.shape[:2]:
            raise BundleBodyError(f"init_weights must be {tuple(kp.shape[:2])}, got {tuple(trust.shape)}", where="init_weights")
        if not bool(torch.isfinite(trust).all()) or bool((trust < 0).any()) or bool((trust > 1).any()):
            raise BundleBodyError("init_weights must be finite numbers in [0, 1]", where="init_weights")
    return Problem(
        body=body,
        keypoints_2d=kp * scale,
        confidences=conf,
        init=init_ref,
        keypoints_3d_init=X_init,
        weights=weights,
        prior=prior,
        pixel_scale=scale,
        image_size=(float(image_size[0]), float(image_size[1])),
        candidates_2d=cand_2d,
        candidates_3d_init=cand_3d,
        focal=None if focal_px is None else float(focal_px) * scale,
        principal=None if focal_px is None else torch.tensor([image_size[0], image_size[1]], dtype=torch.float64) * (0.5 * scale),
        init_weights=trust,
    )


@dataclass(frozen=True)
class EnergyBreakdown:
    """Per-frame energies ``terms[name] (T,)`` (see TERM_NAMES), and the keypoints they came from.

    Attributes:
        terms: per-frame energy of each term (zero where a term is switched off).
        keypoints_3d: ``(T, K, 3)`` m, camera frame.
        keypoints_2d: ``(T, K, 2)`` reference px.
        reprojection_untruncated: ``(T,)`` the unweighted reprojection error before the truncation at tau_R.
        initialisation_untruncated: ``(T,)`` the unweighted initialisation error before the truncation at tau_I.
        detected_2d, confidences: ``(T, K, 2)``, ``(T, K)`` the detection each frame is matched to (the inner
            min over candidates, or the tracked detection).
        init_3d: ``(T, K, 3)`` the initial keypoints each frame is matched to in E_I.
        residuals: the terms as built (:class:`bundlebody.solve.residuals.Terms`), for the solver.
        rig: the keypoint rig of ``params.shape`` the keypoints came from (LM's trials build it with its shape
            derivatives, so that an accepted trial's linearisation does not build it again).
    """

    terms: dict[str, torch.Tensor]
    keypoints_3d: torch.Tensor
    keypoints_2d: torch.Tensor
    reprojection_untruncated: torch.Tensor
    initialisation_untruncated: torch.Tensor
    detected_2d: torch.Tensor
    confidences: torch.Tensor
    init_3d: torch.Tensor
    residuals: Terms | None = None
    rig: KeypointRig | None = None

    @property
    def per_frame(self) -> torch.Tensor:
        return sum(self.terms.values())

    @property
    def total(self) -> torch.Tensor:
        return self.per_frame.sum()


def build_terms(problem: Problem, params: BodyParams, keypoints_3d: torch.Tensor, keypoints_2d: torch.Tensor) -> Terms:
    """Every switched-on term of eq. 1 at ``params`` (solver units), given its keypoints ``X (T, K, 3)`` m and
    their projections ``x (T, K, 2)`` reference px: the one place each term is defined (as the residual blocks
    of :mod:`bundlebody.solve.residuals`), read by the energy and by the solver."""
    w = problem.weights
    rho = problem.robust_functions()
    X, x = keypoints_3d, keypoints_2d
    T = problem.frames
    out: list[Term | PriorTerm] = []
    detected, confidence = problem.keypoints_2d, problem.confidences
    if w.use_reprojection:
        if problem.candidates_2d is not None:
            # Robust variant (paper §4): inner min over the frame's detections; a frame with none keeps the tracked one.
            cand = problem.candidates_2d
            per = reprojection_error(x[:, None], cand[..., :2], cand[..., 2], rho["2d"]).detach()  # (T, P)
            per = torch.where(cand[..., 2].sum(-1) > 0, per, torch.full_like(per, float("inf")))
            best = per.argmin(1)
            has = torch.isfinite(per.min(1).values)
            picked = cand[torch.arange(T), best]
            detected = torch.where(has[:, None, None], picked[..., :2], detected)
            confidence = torch.where(has[:, None], picked[..., 2], confidence)
        # The frame's *unweighted* error is truncated at tau_R (pixels), then weighted.
        out.append(Term("E_R", (reprojection_block(x, detected, confidence, rho["2d"]),), w.lambda_R, T, w.tau_R))
    init_3d = problem.keypoints_3d_init
    if w.use_prior:
        one = X.new_ones(())
        trust = one if problem.init_weights is None else problem.init_weights.repeat_interleave(3, dim=1)  # (T, 3K)
        if problem.candidates_3d_init is not None:  # inner min of E_I over the initial estimates (eq. 11)
            per = rho["3d"].value(X[:, None] - problem.candidates_3d_init).sum((-1, -2)).detach()  # (T, Q)
            chosen = per.argmin(1)
            init_3d = problem.candidates_3d_init[torch.arange(T), chosen]
            if problem.init_weights is not None:  # the trust is the track's own estimate's: 1 where another is nearer
                trust = torch.where((chosen == 0)[:, None], trust, one)
        points = Block("points", (X - init_3d).reshape(T, -1), trust, rho["3d"])
        shape = Block("shape", (params.shape - problem.init.shape)[None], one * w.lambda_beta, rho["shape"])
        out.append(Term("E_I", (points, shape), w.lambda_I, T, w.tau_I))  # eq. 8, truncated at tau_I as a whole
        if problem.prior is not None:
            out.append(PriorTerm("E_J", params.pose[:, 1:].reshape(T, -1), problem.prior, w.lambda_J))
    if w.use_temporal and T > 1:
        one = X.new_ones(())
        out.append(Term("E_T3d", (Block("points_pair", (X[1:] - X[:-1]).reshape(T - 1, -1), one, rho["3d"]),), w.lambda_1, T))
        out.append(Term("E_T2d", (Block("image_pair", (x[1:] - x[:-1]).reshape(T - 1, -1), one, rho["2d_temporal"]),), w.lambda_2, T))
        unit = problem.camera_unit
        cap = None
        if w.camera_translation_cap is not None:  # each translation component's penalty capped (paper §4)
            limit = w.camera_translation_cap * problem.image_size[0] * problem.pixel_scale / unit
            capped = rho["camera"].value(torch.tensor(limit, dtype=X.dtype))
            cap = torch.stack([torch.tensor(float("inf"), dtype=X.dtype), capped, capped])
        scale_weight = 1.0 if w.penalise_camera_scale else 0.0
        weight = torch.tensor([scale_weight, 1.0, 1.0], dtype=X.dtype)
        rows = (params.camera[1:] - params.camera[:-1]) / unit
        out.append(Term("E_Tcam", (Block("camera_pair", rows, weight, rho["camera"], cap),), w.lambda_3, T))
    return Terms(tuple(out), detected, confidence, init_3d)


def energy(problem: Problem, params: BodyParams, rig: KeypointRig, keypoints_3d: torch.Tensor | None = None) -> EnergyBreakdown:
    """The total energy of eq. 1 per frame and per term, for ``params`` (solver units) and its shape's ``rig``.

    Each term is defined once, by :func:`build_terms`. ``keypoints_3d (T, K, 3)``: the rig's
    keypoints at ``params.pose`` when the caller already has them. Differentiable in ``params`` (and in the
    rig, when it was built differentiably from the shape).
    """
    X = rig_keypoints(rig, params.pose) if keypoints_3d is None else keypoints_3d
    x = project(X, params.camera, problem.focal, problem.principal)
    T = problem.frames
    built = build_terms(problem, params, X, x)
    zero = torch.zeros(T, dtype=X.dtype)
    out: dict[str, torch.Tensor] = {name: zero for name in TERM_NAMES}
    for term in built.terms:
        out[term.name] = term.per_frame
    e_r, e_i = (built.get(name) for name in ("E_R", "E_I"))
    return EnergyBreakdown(
        terms=out, keypoints_3d=X, keypoints_2d=x,
        reprojection_untruncated=zero if e_r is None else e_r.inner,
        initialisation_untruncated=zero if e_i is None else e_i.inner,
        detected_2d=built.detected_2d, confidences=built.confidences, init_3d=built.init_3d, residuals=built, rig=rig,
    )  # fmt: skip
