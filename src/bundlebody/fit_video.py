"""From a video file to 3D people: decode -> detect -> track -> initialise -> bundle-adjust every track.

Output layout (a contract other tools read):

- ``DIR/summary.json``: the video, its frames, fps and size, every track (id, first/last frame, tracked
  frames, ``E_norm``, inlier frames (:func:`inlier_frames`: the paper's test, reprojection error below
  ``tau_R``), its fits file) and the timings per stage;
- ``DIR/tracks/<id>/fits.npz`` and ``summary.json``: each track in the keypoint-input format;
- ``DIR/detections.npz``: every detection (bundlebody's keypoint format; reusable with ``--detections``);
- ``DIR/overlay.mp4``: the fitted skeletons drawn over the frames, one colour per track;
- ``DIR/contact_sheet.png``: a grid of overlay frames.

Every file is written to a temporary name and renamed, so an interrupted run leaves no partial file.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from bundlebody._version import __version__
from bundlebody.body.model import BodyModel
from bundlebody.camera import resolve_focal
from bundlebody.config import PRESETS, EnergyWeights, SolverConfig
from bundlebody.errors import BundleBodyError
from bundlebody.energy.robust import Robust
from bundlebody.energy.terms import reprojection_energy
from bundlebody.fitting import Fit, fit_keypoints
from bundlebody.io.atomic import atomic_write_json
from bundlebody.io.fits import write_fit
from bundlebody.io.keypoints import KeypointSequence
from bundlebody.prior.gmm import GaussianMixture
from bundlebody.video.track import Track

def inlier_frames(fit: Fit) -> np.ndarray:
    """``(T,)`` bool: frames with a detection whose fitted reprojection error passes the paper's in-the-wild
    test (section 4): the error ``e_R`` as the robust variant measures it (per coordinate the hinge, zero
    below ``hinge_px`` reference px, then L1; confidence-weighted; summed over keypoints) is below ``tau_R``.

    A fit made with the robust energy is tested with its own settings (then ``E_R = lambda_R min(e_R,
    tau_R)``, so this is "E_R not truncated"); any other fit with the ``kinetics`` preset's (5 px, tau_R =
    50), so every video summary selects frames by the same rule whichever weights fitted them.
    """
    w = fit.weights if fit.weights.tau_R is not None else PRESETS["kinetics"]
    assert w.tau_R is not None
    scale = w.reference_image_size / float(max(fit.image_size))
    rho = Robust(w.hinge_huber_px, w.hinge_px) if w.reprojection == "hinge" else Robust(w.huber_2d)
    observed = fit.observed_2d.to(torch.float64)
    e_r = reprojection_energy(fit.keypoints_2d.to(torch.float64) * scale, observed[..., :2] * scale, observed[..., 2], 1.0, rho)
    seen = (observed[..., 2] > 0).any(-1)
    return (seen & (e_r < w.tau_R)).numpy()


@dataclass(frozen=True)
class TrackFit:
    """One tracked person of a sequence and its bundle-adjusted fit (nothing written).

    Attributes:
        id: the track number (its folder ``tracks/<id>``).
        track: the tracker's path (:class:`bundlebody.video.track.Track`, over the whole sequence).
        first_frame: the sequence frame index of the fit's frame 0.
        fit: the :class:`bundlebody.fitting.Fit` over frames ``first_frame .. first_frame + fit.frames - 1``.
        observed: ``(fit.frames,)`` bool: the track has a detection in that frame.
        inliers: ``(fit.frames,)`` bool: the paper's inlier test (:func:`inlier_frames`).
        row: the track's row of the video summary (``summary.json``'s ``tracks``).
    """

    id: int
    track: Track
    first_frame: int
    fit: Fit
    observed: np.ndarray
    inliers: np.ndarray
    row: dict


def fit_people(
    sequence: KeypointSequence,
    image_size: tuple[float, float],
    body: BodyModel,
    weights: EnergyWeights,
    solver_config: SolverConfig = SolverConfig(),
    prior: GaussianMixture | None = None,
    preset: str = "h36m",
    min_track_length: int = 10,
    max_tracks: int | None = None,
    initialise: Callable | None = None,
    focal_px: float | None = None,
    status: Callable[[str, int, int], None] | None = None,
    timings: dict[str, float] | None = None,
) -> list[TrackFit]:
    """Track every person of sequence and bundle-adjust each track; writes nothing.

    ``image_size`` (width, height) px; ``focal_px``: a perspective camera's focal length px (None: weak
    perspective); ``initialise(body, keypoints (T, 17, 3)) -> BodyParams`` defaults to the shipped lifter;
    ``status("fit", done, total)`` reports progress per track; ``timings``, if given, gets ``track_s`` and
    ``fit_s`` (seconds).
    """
    from bundlebody.video.track import candidate_detections, track_keypoints, track_people

    report = status or (lambda stage, done, total: None)
    timings = {} if timings is None else timings
    T = sequence.num_frames
    t0 = time.perf_counter()
    if T == 0:
        tracks = []
    elif T == 1:
        tracks = _single_frame_tracks(sequence)
    else:
        tracks = track_people(sequence, min_length=min(min_track_length, T), max_tracks=max_tracks)
    timings["track_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if initialise is None:
        from bundlebody.init.lifter import lifter_initialisation as initialise
    people: list[TrackFit] = []
    for number, track in enumerate(tracks):
        report("fit", number, len(tracks))
        keypoints = torch.from_numpy(track_keypoints(sequence, track)).to(torch.float64)
        init = initialise(body, keypoints)
        candidates = torch.from_numpy(candidate_detections(sequence, tracks, number)).to(torch.float64) if sequence.max_people > 0 else None
        fit = fit_keypoints(body, keypoints, image_size, weights, "lm", solver_config, init, prior, preset, candidates=candidates,
                            focal_px=focal_px)  # fmt: skip
        inliers = inlier_frames(fit)
        row = {
            "id": number,
            "first_frame": int(track.first),
            "last_frame": int(track.last),
            "tracked_frames": int(track.length),
            "path_cost_px2": float(track.cost),
            "E_norm": float(fit.energy_norm) if np.isfinite(fit.energy_norm) else None,
            "inlier_frames": int(inliers.sum()),
            "inlier_mask": inliers.astype(int).tolist(),
            "fits": str(Path("tracks") / f"{number}" / "fits.npz"),
        }
        people.append(TrackFit(id=number, track=track, first_frame=0, fit=fit, observed=track.indices >= 0, inliers=inliers, row=row))
    report("fit", len(tracks), len(tracks))
    timings["fit_s"] = time.perf_counter() - t0
    return people


def fit_video(
    video: Path,
    out: Path,
    body: BodyModel,
    weights: EnergyWeights,
    solver_config: SolverConfig = SolverConfig(),
    prior: GaussianMixture | None = None,
    preset: str = "h36m",
    detections: Path | None = None,
    backend: str = "blazepose",
    min_track_length: int = 10,
    max_tracks: int | None = None,
    initialise: Callable | None = None,
    status: Callable[[str, int, int], None] | None = None,
    max_frames: int | None = None,
    focal: str | float | None = "auto",
) -> dict:
    """Run the whole pipeline on ``video`` into ``out``; returns the summary written to ``out/summary.json``.

    ``status(stage, done, total)`` reports progress per stage (``detect``, ``fit``, ``render``).
    ``initialise(body, keypoints (T, 17, 3)) -> BodyParams`` defaults to the shipped lifter.
    ``max_frames``: only the video's first frames.
    ``focal``: the camera (:func:`bundlebody.camera.resolve_focal`): ``"auto"`` (perspective, focal length
    the video's longest side), a focal length in px, or None / ``"none"`` (weak perspective, as the paper).
    """
    from bundlebody.video.decode import probe
    from bundlebody.video.detect import detect_video, make_detector, read_detections, write_detections

    video, out = Path(video), Path(out)
    report = status or (lambda stage, done, total: None)
    info = probe(video)
    try:
        focal_px = resolve_focal(focal, (float(info.width), float(info.height)))
    except ValueError as error:
        raise BundleBodyError(str(error), where="--focal") from None
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if detections is not None:
        _, sequence = read_detections(detections)
        if max_frames is not None and sequence.num_frames > max_frames:
            from bundlebody.io.keypoints import KeypointSequence

            sequence = KeypointSequence(keypoints=sequence.keypoints[:max_frames], scores=sequence.scores[:max_frames],
                                        people=sequence.people[:max_frames], image_size=sequence.image_size,
                                        fps=sequence.fps, source=sequence.source)  # fmt: skip
    else:
        total = min(info.declared_frames or 0, max_frames or 10**9)
        detector = make_detector(backend)
        sequence = detect_video(video, detector, stop=max_frames, progress=lambda i, d: report("detect", i + 1, total))
    out.mkdir(parents=True, exist_ok=True)
    write_detections(out / "detections.npz", sequence)
    timings["detect_s"] = time.perf_counter() - t0
    T = sequence.num_frames
    image_size = (float(info.width), float(info.height))
    fps = info.fps

    people = fit_people(sequence, image_size, body, weights, solver_config, prior, preset, min_track_length, max_tracks,
                        initialise, focal_px, status=status, timings=timings)  # fmt: skip
    fits = [person.fit for person in people]
    track_rows = [person.row for person in people]
    for person in people:
        write_fit(out / "tracks" / f"{person.id}", person.fit, body, fps=fps, extra_summary={"input": str(video), "track": person.row})

    t0 = time.perf_counter()
    from bundlebody.viz.overlay import render_overlay

    render_overlay(video, out / "overlay.mp4", out / "contact_sheet.png", [f.keypoints_2d.numpy() for f in fits],
                   [f.observed_2d.numpy()[..., 2] for f in fits], fps=fps or 30.0,
                   progress=lambda i: report("render", i + 1, T))  # fmt: skip
    timings["render_s"] = time.perf_counter() - t0
    summary = {
        "bundlebody_version": __version__,
        "video": str(video),
        "frames": T,
        "fps": fps,
        "image_size": list(image_size),
        "preset": preset,
        "focal_px": focal_px,
        "tracks": track_rows,
        "timings": timings,
        "detections": "detections.npz",
        "overlay": "overlay.mp4",
        "contact_sheet": "contact_sheet.png",
    }
    atomic_write_json(out / "summary.json", summary)
    return summary


def _single_frame_tracks(sequence) -> list:
    """A one-frame video: every detected person is a one-frame track."""
    from bundlebody.video.track import Track

    return [Track(indices=np.array([p]), cost=0.0) for p in range(int(sequence.people[0]))] if sequence.num_frames else []


def is_video(path: Path) -> bool:
    """True for a file whose extension names a video container (the CLI's dispatch)."""
    return Path(path).suffix.lower() in {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".ogv"}


__all__ = ["TrackFit", "fit_people", "fit_video", "inlier_frames", "is_video"]
