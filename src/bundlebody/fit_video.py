"""From a video file to 3D people: decode -> detect -> track -> initialise -> bundle-adjust every track.

Output layout (a contract other tools read):

- ``DIR/summary.json``: the video, its frames, fps and size, every track (id, first/last frame (its span),
  ``frames`` (the span's length), tracked frames (with a detection), ``E_norm``, inlier frames
  (:func:`inlier_frames`: the paper's test, reprojection error below ``tau_R``, over the span), its fits
  file) and the timings per stage;
- ``DIR/tracks/<id>/fits.npz`` and ``summary.json``: each track in the keypoint-input format, over its
  span only (``first_frame``, and ``observed`` marking the gap frames without a detection);
- ``DIR/detections.npz``: every detection (bundlebody's keypoint format; reusable with ``--detections``);
- ``DIR/overlay.mp4``: the fitted skeletons drawn over the frames, one colour per track;
- ``DIR/contact_sheet.png``: a grid of overlay frames.

The folder is one result: it is built in a hidden sibling folder and swapped into place at the end, under
a lock (``fit_video``), so an interrupted run leaves the old result, never a mix.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from bundlebody._version import __version__
from bundlebody.body.model import BodyModel
from bundlebody.camera import resolve_focal
from bundlebody.config import EnergyWeights, SolverConfig
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.errors import BundleBodyError
from bundlebody.fitting import Fit, fit_keypoints, initialise_with_trust
from bundlebody.io.atomic import atomic_write_json
from bundlebody.io.keypoints import KeypointSequence
from bundlebody.video.track import Track

def inlier_frames(fit: Fit) -> np.ndarray:
    """``(T,)`` bool: the paper's inlier test on a fit (:func:`bundlebody.dataset.selection.inlier_mask`)."""
    from bundlebody.dataset.selection import inlier_mask

    return inlier_mask(fit.keypoints_2d.numpy(), fit.observed_2d.numpy(), fit.image_size, fit.weights)


FIT_WORKERS = 2
"""Tracks bundle-adjusted side by side (threads: the solver's tensor and LAPACK work releases the GIL, and each
track's fit is independent of the others', so the fits are the same for any number): both cores of the reference
machine. The data engine, which already runs one clip per core, uses one."""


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
    solver: str = "lm",
    workers: int = FIT_WORKERS,
) -> list[TrackFit]:
    """Track every person of sequence and bundle-adjust each track; writes nothing.

    Each track is fitted over its own span (its first to last detection), never over frames before the
    person appears or after they leave. Frames of a gap inside the span (``observed`` False) have no
    observation: they start from the nearest detected frame's initialisation (paper section 4) and are
    bridged by the temporal terms. With the robust energy (paper section 4) the detections other tracks leave
    unclaimed are offered, on the track's own frames only, to E_R's inner min when ``tau_R`` truncates it
    and, through their initialisations, to E_I's when ``tau_I`` does (eq. 10-11); without a truncation
    there is no inner min (the paper's section 3 energy), so a bystander or a false positive cannot pull a
    fit at full weight. Every returned fit has a positive camera scale on every frame
    (checked; a :class:`BundleBodyError` names the track otherwise).

    ``image_size`` (width, height) px; ``focal_px``: a perspective camera's focal length px (None: weak
    perspective); ``initialise(body, keypoints (T, 17, 3)) -> BodyParams`` defaults to the shipped lifter;
    ``status("fit", done, total)`` reports progress per track; ``timings``, if given, gets ``track_s`` and
    ``fit_s`` (seconds); ``solver``: ``lm`` | ``lbfgs`` | ``none`` (:func:`bundlebody.fitting.fit_keypoints`);
    ``workers``: tracks fitted side by side (:data:`FIT_WORKERS`; the fits do not depend on it).
    """
    from bundlebody.video.track import candidate_detections, gap_frames, track_keypoints, track_people

    report = status or (lambda stage, done, total: None)
    timings = {} if timings is None else timings
    T = sequence.num_frames
    t0 = time.perf_counter()
    if T == 0:
        tracks = []
    elif T == 1:
        tracks = _single_frame_tracks(sequence)
    else:
        tracks = track_people(sequence, min_length=min(min_track_length, T), max_tracks=max_tracks, image_size=image_size,
                              reference_image_size=weights.reference_image_size, max_skip=gap_frames(sequence.fps))  # fmt: skip
    timings["track_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if initialise is None and tracks:
        from bundlebody.init.lifter import LifterInitialiser

        initialise = LifterInitialiser()

    def fit_track(number: int) -> TrackFit:
        track = tracks[number]
        span = slice(track.first, track.last + 1)
        observed = track.indices[span] >= 0
        keypoints = torch.from_numpy(track_keypoints(sequence, track)[span]).to(torch.float64)
        try:
            init, trust = initialise_with_trust(initialise, body, keypoints, weights)
        except BundleBodyError as error:  # name the person and the input, not just "keypoints"
            raise BundleBodyError(f"track {number} (frames {track.first}-{track.last}): {error}", where=sequence.source or None) from None
        candidates = others = other_frames = None
        if sequence.max_people > 1 and weights.robust:
            offered = candidate_detections(sequence, tracks, number)[span]
            offered[~observed, :, :, 2] = 0.0  # a gap frame is a gap: no other person's detection stands in for it
            if weights.tau_R is not None:  # the inner min of E_R only with its truncation (paper eq. 10)
                candidates = torch.from_numpy(offered).to(torch.float64)
            if weights.tau_I is not None:  # and of E_I over the other people's initialisations (eq. 11)
                others, other_frames = _other_initialisations(body, initialise, offered, track.indices[span])
        fit = fit_keypoints(body, keypoints, image_size, weights, solver, solver_config, init, prior, preset, candidates=candidates,
                            focal_px=focal_px, candidate_inits=others, candidate_init_frames=other_frames, init_weights=trust)  # fmt: skip
        _check_camera(fit, number, track.first)
        inliers = inlier_frames(fit) & observed
        row = {
            "id": number,
            "first_frame": int(track.first),
            "last_frame": int(track.last),
            "frames": int(fit.frames),
            "tracked_frames": int(track.length),
            "path_cost_px2": float(track.cost),
            "E_norm": float(fit.energy_norm) if np.isfinite(fit.energy_norm) else None,
            "inlier_frames": int(inliers.sum()),
            "inlier_mask": inliers.astype(int).tolist(),
            "fits": str(Path("tracks") / f"{number}" / "fits.npz"),
        }
        return TrackFit(id=number, track=track, first_frame=int(track.first), fit=fit, observed=observed, inliers=inliers, row=row)

    people = _map_tracks(fit_track, [t.last + 1 - t.first for t in tracks], workers, lambda done: report("fit", done, len(tracks)))
    timings["fit_s"] = time.perf_counter() - t0
    return people


def _map_tracks(fit_track: Callable[[int], TrackFit], sizes: Sequence[int], workers: int,
                progress: Callable[[int], None]) -> list[TrackFit]:  # fmt: skip
    """``[fit_track(i) for i in range(len(sizes))]``, on up to ``workers`` threads, the largest ``sizes`` (frames)
    started first so the threads end together; ``progress(done)`` after each. The first failing track (in track
    order) raises its error, once every started fit has ended."""
    count = len(sizes)
    progress(0)
    if workers <= 1 or count <= 1:
        people = []
        for number in range(count):
            people.append(fit_track(number))
            progress(number + 1)
        return people
    from concurrent.futures import ThreadPoolExecutor, as_completed

    with ThreadPoolExecutor(min(workers, count), thread_name_prefix="fit") as pool:
        order = sorted(range(count), key=lambda i: -sizes[i])
        started = {number: pool.submit(fit_track, number) for number in order}
        futures = [started[number] for number in range(count)]
        try:
            for done, future in enumerate(as_completed(futures), 1):
                if future.exception() is not None:
                    break  # no new fit starts; the running ones end
                progress(done)
        finally:  # also on an interrupt: the fits not yet started never start
            for future in futures:
                future.cancel()
    failed = [f.exception() for f in futures if not f.cancelled() and f.exception() is not None]
    if failed:
        raise failed[0]
    return [future.result() for future in futures]


def _other_initialisations(body: BodyModel, initialise: Callable, offered: np.ndarray, own: np.ndarray):
    """The per-frame initialisations of the other people a track may be matched to in E_I's inner min (paper
    eq. 11: ``X~^{t,p}`` for every detection ``p`` of frame ``t``): the initialiser run on each slot of the
    unclaimed detections ``offered (T, P, 17, 3)`` except the track's own (``own (T,)``, -1 in gaps).

    Returns ``(inits, frames)``: one :class:`BodyParams` per slot that has a detection somewhere, and ``(T,
    Q)`` bool the frames it estimates somebody in (elsewhere the initialiser filled it from a nearby
    frame); ``(None, None)`` when nobody else is there."""
    others = offered.copy()
    frames = np.flatnonzero(own >= 0)
    others[frames, own[frames], :, 2] = 0.0
    present = (others[..., 2] > 0).any(-1)  # (T, P)
    slots = [q for q in range(others.shape[1]) if present[:, q].any()]
    if not slots:
        return None, None
    inits = [initialise(body, torch.from_numpy(others[:, q]).to(torch.float64)) for q in slots]
    return inits, torch.from_numpy(present[:, slots])


def _check_camera(fit: Fit, number: int, first_frame: int) -> None:
    """A fit is valid where it is defined: camera scale positive and finite on every frame."""
    s = fit.params.camera[:, 0]
    bad = torch.nonzero(~(torch.isfinite(s) & (s > 0))).reshape(-1)
    if bad.numel():
        frame = first_frame + int(bad[0])
        raise BundleBodyError(f"track {number}: the fitted camera scale is {float(s[bad[0]]):.3g} (not positive) at frame {frame}",
                              where="fit")  # fmt: skip


OUTPUT_NAMES = {"summary.json", "detections.npz", "overlay.mp4", "contact_sheet.png", "tracks", "report.html", "view.html"}
"""What a ``fit VIDEO`` output folder may hold: its own files and the default outputs of ``report`` / ``view``
on it (replaced with the result, since they describe the old one)."""
TRACK_NAMES = {"fits.npz", "summary.json", "fits.view.html", "fits.report.html", "fits.bvh", "fits.gltf", "fits.glb",
               "fits.csv", "fits.export.npz", "fits.smpl.npz"}  # fmt: skip
"""What ``tracks/<id>/`` may hold: the fit and the default outputs of ``export`` / ``view`` / ``report`` on it."""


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
    overlay: bool = True,
    detect_every: int | None = None,
    overlay_style: str = "mesh",
    detector=None,
) -> dict:
    """Run the whole pipeline on ``video`` into ``out``; returns the summary written to ``out/summary.json``.

    ``out`` is one result, all or nothing: everything is written into a hidden sibling folder and swapped
    into place at the end (:class:`bundlebody.io.atomic.ResultFolder`), under a lock, so an interrupted run
    leaves the old result intact, a new run leaves no file of an old one, and a second run into the same
    ``out`` fails at once. ``out`` must be new, empty or an earlier result (see ``OUTPUT_NAMES``).

    ``status(stage, done, total)`` reports progress per stage (``detect``, ``fit``, ``render``).
    ``initialise(body, keypoints (T, 17, 3)) -> BodyParams`` defaults to the shipped lifter.
    ``max_frames``: only the video's first frames.
    ``focal``: the camera (:func:`bundlebody.camera.resolve_focal`): ``"auto"`` (perspective, focal length
    the video's longest side), a focal length in px, or None / ``"none"`` (weak perspective, as the paper).
    ``overlay``: False skips drawing ``overlay.mp4`` and ``contact_sheet.png`` (the summary then names neither);
    ``overlay_style``: what they show (:data:`bundlebody.viz.overlay.STYLES`: the fitted meshes by default).
    ``detect_every``: BlazePose's person detector on every N-th frame, people followed by their landmarks in
    between (None: its default, :data:`bundlebody.video.blazepose.DEFAULT_DETECT_EVERY`; 1: every frame).
    ``detector``: a ready :class:`bundlebody.video.detections.Detector` to use instead of making one from
    ``backend`` and ``detect_every``.
    """
    from bundlebody.io.atomic import ResultFolder, checkpoint
    from bundlebody.video.decode import probe
    from bundlebody.video.detect import detect_video, make_detector, read_detections, write_detections

    from bundlebody.viz.overlay import STYLES

    if overlay_style not in STYLES:
        raise BundleBodyError(f"overlay style must be one of {', '.join(STYLES)}, got {overlay_style!r}", where="--overlay-style")
    video, out = Path(video), Path(out)
    report = status or (lambda stage, done, total: None)
    info = probe(video)
    try:
        focal_px = resolve_focal(focal, (float(info.width), float(info.height)))
    except ValueError as error:
        raise BundleBodyError(str(error), where="--focal") from None
    timings: dict[str, float] = {}
    sequence = None
    if detections is not None:
        _, sequence = read_detections(detections)
        if max_frames is not None and sequence.num_frames > max_frames:
            sequence = KeypointSequence(keypoints=sequence.keypoints[:max_frames], scores=sequence.scores[:max_frames],
                                        people=sequence.people[:max_frames], image_size=sequence.image_size,
                                        fps=sequence.fps, source=sequence.source)  # fmt: skip
    with ResultFolder(out, OUTPUT_NAMES, {"tracks": TRACK_NAMES}) as staging:
        t0 = time.perf_counter()
        if sequence is None:
            total = min(info.declared_frames or 0, max_frames or 10**9)
            if detector is None:
                detector = make_detector(backend, **({} if detect_every is None else {"detect_every": int(detect_every)}))
            sequence = detect_video(video, detector, stop=max_frames, progress=lambda i, d: report("detect", i + 1, total))
        write_detections(staging / "detections.npz", sequence)
        checkpoint("video-detections")
        timings["detect_s"] = time.perf_counter() - t0
        T = sequence.num_frames
        image_size = (float(info.width), float(info.height))
        fps = info.fps

        people = fit_people(sequence, image_size, body, weights, solver_config, prior, preset, min_track_length, max_tracks,
                            initialise, focal_px, status=status, timings=timings)  # fmt: skip
        track_rows = _write_tracks(staging, people, body, fps, str(video), out)

        if overlay:
            t0 = time.perf_counter()
            from bundlebody.viz.mesh import TrackBody
            from bundlebody.viz.overlay import render_overlay

            render_overlay(video, staging / "overlay.mp4", staging / "contact_sheet.png", [p.fit.keypoints_2d.numpy() for p in people],
                           [p.observed for p in people], fps=fps or 30.0, progress=lambda i: report("render", i + 1, T),
                           first_frames=[p.first_frame for p in people], frames=T, body=body,
                           bodies=[TrackBody.from_fit(p.fit, p.first_frame) for p in people], style=overlay_style)  # fmt: skip
            timings["render_s"] = time.perf_counter() - t0
            checkpoint("video-overlay")
        summary = {
            "bundlebody_version": __version__,
            "video": str(video),
            "frames": T,
            "fps": fps,
            "image_size": list(image_size),
            "preset": preset,
            "focal_px": focal_px,
            "detect_every": getattr(detector, "detect_every", None) if detections is None else None,
            "tracks": track_rows,
            "timings": timings,
            "detections": "detections.npz",
            "overlay": "overlay.mp4" if overlay else None,
            "overlay_style": overlay_style if overlay else None,
            "contact_sheet": "contact_sheet.png" if overlay else None,
        }
        try:
            atomic_write_json(staging / "summary.json", summary)
        except ValueError as error:
            raise BundleBodyError(f"the summary cannot be written ({error}); nothing was written", where=str(out)) from None
        checkpoint("video-summary")
    return summary


def _write_tracks(staging: Path, people: list[TrackFit], body: BodyModel, fps: float | None, source: str, out: Path) -> list[dict]:
    """Each person's ``tracks/<id>/fits.npz`` and ``summary.json`` into the staging folder; their summary rows."""
    from bundlebody.io.atomic import checkpoint
    from bundlebody.io.fits import fit_files, write_fit_files

    for person in people:
        try:
            arrays, text = fit_files(person.fit, body, fps, {"input": source, "track": person.row}, person.observed, person.first_frame)
        except ValueError as error:
            raise BundleBodyError(f"track {person.id}: its summary cannot be written ({error}); nothing was written", where=str(out)) from None
        write_fit_files(staging / "tracks" / f"{person.id}", arrays, text)
        checkpoint("video-track")
    return [person.row for person in people]


KEYPOINT_OUTPUT_NAMES = {"summary.json", "detections.npz", "tracks", "report.html", "view.html"}
"""What ``fit KEYPOINTS`` writes for a file with several people per frame (the video layout without the video)."""


def fit_keypoint_people(
    sequence: KeypointSequence,
    out: Path,
    body: BodyModel,
    weights: EnergyWeights,
    image_size: tuple[float, float],
    solver_config: SolverConfig = SolverConfig(),
    prior: GaussianMixture | None = None,
    preset: str = "h36m",
    solver: str = "lm",
    initialise: Callable | None = None,
    focal_px: float | None = None,
    min_track_length: int = 10,
    status: Callable[[str, int, int], None] | None = None,
) -> dict:
    """A keypoint file with several people per frame, tracked and fitted like a video's detections
    (:func:`fit_people`) into ``out``: ``summary.json`` (as ``fit VIDEO``'s, without the video's files),
    ``detections.npz`` (the input, in bundlebody's format) and ``tracks/<id>/``. All or nothing, as
    :func:`fit_video`. Returns the summary."""
    from bundlebody.io.atomic import ResultFolder
    from bundlebody.io.keypoints import write_keypoints

    out = Path(out)
    timings: dict[str, float] = {}
    with ResultFolder(out, KEYPOINT_OUTPUT_NAMES, {"tracks": TRACK_NAMES}) as staging:
        write_keypoints(staging / "detections.npz", sequence)
        people = fit_people(sequence, image_size, body, weights, solver_config, prior, preset, min_track_length, None, initialise,
                            focal_px, status=status, timings=timings, solver=solver)  # fmt: skip
        summary = {
            "bundlebody_version": __version__,
            "input": sequence.source,
            "frames": sequence.num_frames,
            "fps": sequence.fps,
            "image_size": list(image_size),
            "preset": preset,
            "focal_px": focal_px,
            "tracks": _write_tracks(staging, people, body, sequence.fps, sequence.source, out),
            "timings": timings,
            "detections": "detections.npz",
        }
        try:
            atomic_write_json(staging / "summary.json", summary)
        except ValueError as error:
            raise BundleBodyError(f"the summary cannot be written ({error}); nothing was written", where=str(out)) from None
    return summary


def _single_frame_tracks(sequence) -> list:
    """A one-frame video: every detected person is a one-frame track."""
    from bundlebody.video.track import Track

    return [Track(indices=np.array([p]), cost=0.0) for p in range(int(sequence.people[0]))] if sequence.num_frames else []


def is_video(path: Path) -> bool:
    """True for a file whose extension names a video container (the CLI's dispatch)."""
    return Path(path).suffix.lower() in {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".ogv"}


__all__ = ["TrackFit", "fit_keypoint_people", "fit_people", "fit_video", "inlier_frames", "is_video"]
