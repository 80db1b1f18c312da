"""From 2D keypoints of one person to a fitted clip: initialise, build the problem, solve, package a Fit.

This is the one place that strings the core together; the CLI and the demo call it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bundlebody.body.model import BodyModel
from bundlebody.body.rig import rig_keypoints
from bundlebody.camera import fit_weak_perspective
from bundlebody.config import EnergyWeights, SolverConfig
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.errors import BundleBodyError
from bundlebody.solve.levenberg_marquardt import SolveReport
from bundlebody.solve.lm import solve_lm
from bundlebody.solve.problem import BodyParams, Problem, energy, make_problem, nearest_valid_frames

SOLVERS = ("lm", "lbfgs", "none")


@dataclass(frozen=True)
class Fit:
    """A fitted clip (image pixels, metres, camera frame).

    Attributes:
        params: the fitted unknowns (camera in image px).
        init: the initialisation (camera in image px).
        keypoints_3d: ``(T, 17, 3)`` fitted COCO-17 keypoints, camera-aligned frame, root-centred, m.
        keypoints_3d_init: ``(T, 17, 3)`` the same for the initialisation.
        keypoints_2d: ``(T, 17, 2)`` fitted projections, image px.
        observed_2d: ``(T, 17, 3)`` the detections [x, y, conf] that were fitted, image px.
        energy_terms: per-frame energy of each term ``{name: (T,)}`` (see TERM_NAMES).
        energy_norm: E_norm of eq. 9 (total energy over the 3D trajectory length).
        report: the solver's report.
        solver, preset: names used.
        weights, solver_config: the settings.
        image_size: (width, height) px.
        focal_px: the focal length the fit projected with, image px (None: weak perspective).
    """

    params: BodyParams
    init: BodyParams
    keypoints_3d: torch.Tensor
    keypoints_3d_init: torch.Tensor
    keypoints_2d: torch.Tensor
    observed_2d: torch.Tensor
    energy_terms: dict[str, torch.Tensor]
    energy_norm: float
    report: SolveReport
    solver: str
    preset: str
    weights: EnergyWeights
    solver_config: SolverConfig
    image_size: tuple[float, float]
    body_model: str
    focal_px: float | None = None

    @property
    def frames(self) -> int:
        return int(self.keypoints_3d.shape[0])

    @property
    def energy_total(self) -> float:
        return float(sum(v.sum() for v in self.energy_terms.values()))


def trajectory_length(keypoints_3d: torch.Tensor) -> torch.Tensor:
    """Denominator of E_norm (eq. 9): ``sum_t sum_i ||X_t,i - X_t-1,i||`` (m), keypoints ``(T, K, 3)``."""
    return (keypoints_3d[1:] - keypoints_3d[:-1]).norm(dim=-1).sum()


def rest_initialisation(body: BodyModel, keypoints: torch.Tensor) -> BodyParams:
    """The documented neutral start: default shape, reference pose (upright, facing the camera, arms in
    Anny's A-pose), and per frame the weak-perspective camera that best fits that pose to the detections.

    Frames without detections take the nearest detected frame's camera (or a centred default).
    ``keypoints (T, 17, 3)`` [x, y, conf] px.
    """
    T = keypoints.shape[0]
    shape = torch.zeros(body.shape_dim, dtype=torch.float64)
    pose = torch.zeros(T, len(body.optimised_bones), 3, dtype=torch.float64)
    rig = body.keypoint_rig(shape, "coco17", shape_derivatives=False).to(torch.float64)
    X = rig_keypoints(rig, pose)
    conf = keypoints[..., 2].to(torch.float64)
    camera = fit_weak_perspective(X, keypoints[..., :2].to(torch.float64).nan_to_num(0.0), conf, default_scale=1.0)
    return BodyParams(shape, pose, _fill_missing_cameras(camera, conf.sum(-1) > 0))


def read_initialisation(path, frames: int, bones: int, shape_dim: int) -> BodyParams:
    """An initialisation npz (``pose (T, B, 3)``, ``camera (T, 3)`` image px, ``shape (S,)``; a fits.npz has them),
    read as a user's file: :func:`bundlebody.io.npz.read_npz` (sizes checked against the expected shapes before
    anything is read, no pickles), every value finite. Raises BundleBodyError naming the file and the key."""
    import numpy as np

    from bundlebody.io.npz import read_npz

    where = str(path)
    expected = {"pose": (frames, bones, 3), "camera": (frames, 3), "shape": (shape_dim,)}

    def check(key: str, shape: tuple, dtype) -> None:
        if key in expected and (dtype.kind not in "fiu" or tuple(shape) != expected[key]):
            raise BundleBodyError(f"{key!r} has shape {tuple(shape)} ({dtype}), expected {expected[key]} numbers", where=where)

    data = read_npz(path, tuple(expected), max_member_bytes=8 * frames * bones * 3 + 4096, check=check, what="initialisation file")
    for key, values in data.items():
        if not np.isfinite(values).all():
            raise BundleBodyError(f"{key!r} has non-finite values", where=where)
    as_t = lambda k: torch.from_numpy(np.asarray(data[k], dtype=np.float64))  # noqa: E731
    return BodyParams(as_t("shape"), as_t("pose"), as_t("camera"))


def positive_camera_scale(init: BodyParams) -> BodyParams:
    """``init`` with every frame whose camera scale is not positive and finite (a degenerate closed-form fit,
    a hand-made init file) given the camera of the nearest frame whose scale is; unchanged if none is bad.
    A camera scale ``s <= 0`` puts the body behind a perspective camera and cannot be exported."""
    s = init.camera[:, 0]
    good = torch.isfinite(init.camera).all(-1) & (s > 0)
    if bool(good.all()):
        return init
    if not bool(good.any()):
        raise BundleBodyError("the initialisation has no frame with a positive camera scale", where="init")
    return BodyParams(init.shape, init.pose, init.camera[nearest_valid_frames(good)].clone())


def _fill_missing_cameras(camera: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """Frames with no detection copy the nearest frame that has one (paper §4: nearest non-skipped frame)."""
    return camera[nearest_valid_frames(seen)].clone()


def initialise_with_trust(
    initialise, body: BodyModel, keypoints: torch.Tensor, weights: EnergyWeights
) -> tuple[BodyParams, torch.Tensor | None]:
    """``initialise(body, keypoints)`` for one clip (``keypoints (T, 17, 3)`` image px), and E_I's weight of each of
    its keypoints ``(T, 17)`` under ``weights.init_trust_m`` (None when that is off): the ``init`` and
    ``init_weights`` of :func:`fit_keypoints`. Only the lifter's initialiser
    (:class:`bundlebody.init.lifter.LifterInitialiser`) can say how sure it is; with any other and the setting on,
    raises naming the setting."""
    init = initialise(body, keypoints)
    if weights.init_trust_m is None:
        return init, None
    trust = getattr(initialise, "trust", None)
    if trust is None:
        raise BundleBodyError("weighs E_I by the lifter's own doubt, so it needs the lifter's initialisation (--init lifter)",
                              where="init_trust_m")  # fmt: skip
    return init, trust(body, keypoints, init, weights.init_trust_m)


def fit_keypoints(
    body: BodyModel,
    keypoints: torch.Tensor,
    image_size: tuple[float, float],
    weights: EnergyWeights,
    solver: str = "lm",
    solver_config: SolverConfig = SolverConfig(),
    init: BodyParams | None = None,
    prior: GaussianMixture | None = None,
    preset: str = "custom",
    progress=None,
    candidates: torch.Tensor | None = None,
    focal_px: float | None = None,
    candidate_inits: list[BodyParams] | None = None,
    candidate_init_frames: torch.Tensor | None = None,
    init_weights: torch.Tensor | None = None,
) -> Fit:
    """Fit one person's clip. ``keypoints (T, 17, 3)`` [x, y, conf] image px (conf 0 = missing).

    ``candidates (T, P, 17, 3)``: all detections of each frame, for the robust energy's inner min over people.
    ``candidate_inits``, ``candidate_init_frames (T, Q)``: the other people's initial estimates, for E_I's
    inner min (:func:`bundlebody.solve.problem.make_problem`).
    ``focal_px``: project with a perspective camera of this focal length (image px) about the image centre
    (:func:`bundlebody.camera.project`); None: weak perspective, as the paper.
    ``init_weights (T, 17)`` in [0, 1]: E_I's weight of each initial keypoint (None: 1; e.g.
    :func:`bundlebody.init.lifter.keypoint_trust` of the lifter's flip disagreement).
    """
    if keypoints.ndim != 3 or keypoints.shape[1:] != (17, 3):
        raise BundleBodyError(f"keypoints must be (T, 17, 3), got {tuple(keypoints.shape)}", where="keypoints")
    if solver not in SOLVERS:
        raise BundleBodyError(f"unknown solver {solver!r} (choose from {', '.join(SOLVERS)})", where="--solver")
    keypoints = keypoints.to(torch.float64)
    if init is None:
        init = rest_initialisation(body, keypoints)
    init = positive_camera_scale(init)
    problem = make_problem(body, keypoints[..., :2], keypoints[..., 2], init, weights, image_size, prior=prior, candidates=candidates,
                           focal_px=focal_px, candidate_inits=candidate_inits, candidate_init_frames=candidate_init_frames,
                           init_weights=init_weights)  # fmt: skip
    if solver == "lm":
        params, report = solve_lm(problem, config=solver_config, progress=progress)
    elif solver == "lbfgs":
        from bundlebody.solve.lbfgs import solve_lbfgs

        params, report = solve_lbfgs(problem, config=solver_config)
    else:
        params, report = problem.init, SolveReport(solver="none", stop_reason="--solver none: initialisation kept")
    return package_fit(problem, params, report, solver, preset, solver_config, body.name)


def package_fit(
    problem: Problem, params: BodyParams, report: SolveReport, solver: str, preset: str, config: SolverConfig, body_name: str
) -> Fit:
    """Evaluate everything a Fit reports at ``params`` (solver units) and convert back to image pixels."""
    rig = problem.body.keypoint_rig(params.shape, "coco17", shape_derivatives=False).to(torch.float64)
    breakdown = energy(problem, params, rig)
    if report.solver == "none":
        report.initial_energy = report.final_energy = float(breakdown.total)
    to_px = 1.0 / problem.pixel_scale
    length = float(trajectory_length(breakdown.keypoints_3d))
    total = float(breakdown.total)
    observed = torch.cat([breakdown.detected_2d * to_px, breakdown.confidences[..., None]], -1)
    return Fit(
        params=BodyParams(params.shape, params.pose, params.camera * to_px),
        init=BodyParams(problem.init.shape, problem.init.pose, problem.init.camera * to_px),
        keypoints_3d=breakdown.keypoints_3d,
        keypoints_3d_init=problem.keypoints_3d_init,
        keypoints_2d=breakdown.keypoints_2d * to_px,
        observed_2d=observed,
        energy_terms={k: v.detach() for k, v in breakdown.terms.items()},
        energy_norm=total / length if length > 0 else float("inf"),
        report=report,
        solver=solver,
        preset=preset,
        weights=problem.weights,
        solver_config=config,
        image_size=problem.image_size,
        body_model=body_name,
        focal_px=None if problem.focal is None else problem.focal / problem.pixel_scale,
    )

