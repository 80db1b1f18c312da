"""One clip of the data engine, start to end, in memory: decode + detect (or read keypoints) -> track -> fit
every person -> the clip's rows. Nothing is written here: the driver commits what this returns
(:mod:`bundlebody.dataset.store`), so a worker needs no write access to the dataset.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bundlebody._version import __version__
from bundlebody.config import EnergyWeights, SolverConfig, preset
from bundlebody.dataset.inputs import Clip
from bundlebody.dataset.schema import ENERGY_TERMS
from bundlebody.errors import BundleBodyError
from bundlebody.video.blazepose import DEFAULT_DETECT_EVERY


@dataclass(frozen=True)
class BuildSettings:
    """Everything a clip's fit depends on (its hash names committed results; a change redoes them).

    ``focal``: ``"auto"`` / ``"none"`` / a focal length in px, or None for the input kind's default (videos
    ``auto``, keypoint files ``none``, as ``bundlebody fit``). ``max_people``: a clip with more detections in
    one frame is *crowded* and not fitted (the paper: 6). ``min_track_length``: the tracker's shortest track.
    ``clip_seconds``: split inputs into clips of this length (None: whole inputs). ``lifter`` / ``prior``:
    model files (None: the shipped ones). ``overlay``: also render each clip's overlay video.
    """

    preset: str = "h36m"
    weights: EnergyWeights = field(default_factory=lambda: preset("h36m"))
    solver: SolverConfig = field(default_factory=SolverConfig)
    focal: str | None = None
    backend: str = "blazepose"
    detect_every: int = DEFAULT_DETECT_EVERY
    max_people: int = 6
    min_track_length: int = 10
    clip_seconds: float | None = None
    lifter: str | None = None
    prior: str | None = None
    overlay: bool = False

    def identity(self) -> dict:
        """What the hash covers: these settings, the tracker's and bundlebody's versions, and the model files'
        fingerprints."""
        from bundlebody.config import settings_dict
        from bundlebody.dataset.inputs import fingerprint
        from bundlebody.init.lifter import default_lifter_path
        from bundlebody.prior.files import default_prior_path
        from bundlebody.video.track import TRACKER_VERSION

        own = {k: v for k, v in asdict(self).items() if k not in ("weights", "solver", "lifter", "prior", "overlay")}
        return {
            **own,
            "settings": settings_dict(self.weights, self.solver),
            "lifter": fingerprint(Path(self.lifter) if self.lifter else default_lifter_path()),
            "prior": fingerprint(Path(self.prior) if self.prior else default_prior_path()),
            "tracker_version": TRACKER_VERSION,
            "bundlebody_version": __version__,
        }

    @functools.cached_property
    def hash(self) -> str:
        text = json.dumps(self.identity(), sort_keys=True, default=str)
        return hashlib.blake2b(text.encode(), digest_size=8).hexdigest()


@dataclass(frozen=True)
class ClipResult:
    """What one clip produced. ``clip_rows``: ``clips.parquet`` rows (selection columns still unset);
    ``frames``: the ``frames`` table's columns for every track (numpy, one entry per row), or None;
    ``fits``: ``(track_id, fits arrays, summary text)`` per track (``tracks/<id>/`` of the committed result);
    ``overlay``: the overlay video's bytes, or None; ``metadata``: the frames table's metadata."""

    key: str
    clip_rows: list[dict]
    frames: dict[str, np.ndarray] | None = None
    fits: list[tuple[int, dict, str]] = field(default_factory=list)
    overlay: bytes | None = None
    metadata: dict = field(default_factory=dict)


def result_key(clip: Clip, settings: BuildSettings) -> str:
    """The committed result's folder name: the clip's id and the settings hash."""
    return f"{clip.video_id}__{settings.hash}"


@functools.lru_cache(maxsize=2)
def _models(prior: str | None):
    """The body model (its keypoint rig prepared, so no clip's fit time includes that) and pose prior, loaded once
    per worker process."""
    from bundlebody.body.anny import AnnyBody
    from bundlebody.prior.files import load_pose_prior

    body = AnnyBody()
    body.prepare()
    return body, load_pose_prior(prior or "cmu")


def _base_row(clip: Clip, settings: BuildSettings) -> dict:
    return {
        "video_id": clip.video_id, "source": str(clip.input.path), "fingerprint": clip.input.fingerprint, "kind": clip.input.kind,
        "clip_index": clip.index, "clip_start": clip.start, "clip_stop": clip.stop, "track_id": -1,
        "first_frame": None, "last_frame": None, "tracked_frames": 0, "inlier_frames": 0, "E_norm": float("nan"),
        "selected": False, "reason": "", "message": "", "max_people": 0, "fps": float("nan"),
        "image_width": float("nan"), "image_height": float("nan"), "settings_hash": settings.hash,
        "bundlebody_version": __version__, "decode_detect_s": 0.0, "track_s": 0.0, "fit_s": 0.0, "total_s": 0.0, "worker_peak_rss_mb": _peak_rss_mb(),
    }  # fmt: skip


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def failure(clip: Clip, settings: BuildSettings, message: str, seconds: float = 0.0) -> ClipResult:
    """The result of a clip that raised: one row with reason ``failed`` and the one-line message."""
    row = _base_row(clip, settings)
    row.update(reason="failed", message=" ".join(str(message).split())[:500], total_s=seconds)
    return ClipResult(key=result_key(clip, settings), clip_rows=[row])


def _sequence(clip: Clip, settings: BuildSettings):
    """The clip's detections: detected in the video, or read from the keypoint file (and cut to the clip)."""
    from bundlebody.io.keypoints import KeypointSequence, read_keypoints

    if clip.input.kind == "video":
        from bundlebody.video.detect import detect_video, make_detector

        # One model instance: the engine already runs a clip per core (the results do not depend on it).
        options = {"detect_every": settings.detect_every, "workers": 1} if settings.backend == "blazepose" else {}
        return detect_video(clip.input.path, make_detector(settings.backend, **options), start=clip.start, stop=clip.stop)
    sequence = read_keypoints(clip.input.path)
    if clip.start or clip.stop is not None:
        cut = slice(clip.start, clip.stop)
        sequence = KeypointSequence(keypoints=sequence.keypoints[cut], scores=sequence.scores[cut], people=sequence.people[cut],
                                    image_size=sequence.image_size, fps=sequence.fps, source=sequence.source)  # fmt: skip
    return sequence


def run_clip(clip: Clip, settings: BuildSettings) -> ClipResult:
    """Fit every person of one clip; a ``BundleBodyError`` (bad input) or any other exception is returned
    as a ``failed`` row, never raised (one clip never ends a run)."""
    began = time.perf_counter()
    try:
        return _run_clip(clip, settings, began)
    except Exception as error:  # noqa: BLE001 - a recorded failure with its one-line reason
        text = str(error) if isinstance(error, BundleBodyError) else f"{type(error).__name__}: {error}"
        return failure(clip, settings, text, time.perf_counter() - began)


def _run_clip(clip: Clip, settings: BuildSettings, began: float) -> ClipResult:
    from bundlebody.camera import resolve_focal
    from bundlebody.fit_video import fit_people
    from bundlebody.io.fits import fit_files

    _test_hook(clip)
    sequence = _sequence(clip, settings)
    detect_s = time.perf_counter() - began
    row = _base_row(clip, settings)
    T = sequence.num_frames
    if clip.stop is None:
        row["clip_stop"] = clip.start + T
    image_size = sequence.frame_size()
    fps = float(sequence.fps) if sequence.fps else float("nan")
    max_people = int(sequence.people.max()) if T else 0
    row.update(max_people=max_people, fps=fps, image_width=image_size[0], image_height=image_size[1], decode_detect_s=detect_s)
    key = result_key(clip, settings)
    if max_people > settings.max_people:
        row.update(reason="crowded", total_s=time.perf_counter() - began)
        return ClipResult(key=key, clip_rows=[row])
    if max_people == 0:
        row.update(reason="no people", total_s=time.perf_counter() - began)
        return ClipResult(key=key, clip_rows=[row])

    body, prior = _models(settings.prior)
    focal = settings.focal if settings.focal is not None else ("auto" if clip.input.kind == "video" else "none")
    try:
        focal_px = resolve_focal(focal, image_size)
    except ValueError as error:
        raise BundleBodyError(str(error), where="--focal") from None
    initialise = None
    if settings.lifter:
        from bundlebody.init.lifter import LifterInitialiser

        initialise = LifterInitialiser(settings.lifter)
    timings: dict[str, float] = {}
    people = fit_people(sequence, image_size, body, settings.weights, settings.solver, prior, settings.preset,
                        min_track_length=settings.min_track_length, initialise=initialise, focal_px=focal_px, timings=timings,
                        workers=1)  # fmt: skip  # the engine already runs one clip per core
    if not people:
        row.update(reason="no people", track_s=timings.get("track_s", 0.0), total_s=time.perf_counter() - began)
        return ClipResult(key=key, clip_rows=[row])

    rows, columns, fits = [], [], []
    for person in people:
        fit = person.fit
        first = clip.start + person.first_frame
        track_row = dict(row)
        enorm = float(fit.energy_norm)
        track_row.update(
            track_id=person.id, first_frame=clip.start + int(person.track.first), last_frame=clip.start + int(person.track.last),
            tracked_frames=int(person.track.length), inlier_frames=int(person.inliers.sum()),
            E_norm=enorm if math.isfinite(enorm) else float("nan"), track_s=timings.get("track_s", 0.0), fit_s=timings.get("fit_s", 0.0),
        )  # fmt: skip
        rows.append(track_row)
        columns.append(_frame_columns(clip.video_id, person, first, fps))
        arrays, text = fit_files(fit, body, fps if math.isfinite(fps) else None, {"input": str(clip.input.path), "track": person.row},
                                 observed=person.observed, first_frame=first)  # fmt: skip
        fits.append((person.id, arrays, text))
    frames = {name: np.concatenate([c[name] for c in columns]) for name in columns[0]}
    metadata = {"bone_names": list(body.optimised_bones), "shape_names": list(body.shape_names), "body_model": body.name,
                "energy_terms": list(ENERGY_TERMS)}  # fmt: skip
    overlay = _overlay(clip, people, fps, body) if settings.overlay and clip.input.kind == "video" else None
    total = time.perf_counter() - began
    for track_row in rows:
        track_row.update(total_s=total, worker_peak_rss_mb=_peak_rss_mb())
    return ClipResult(key=key, clip_rows=rows, frames=frames, fits=fits, overlay=overlay, metadata=metadata)


def _frame_columns(video_id: str, person, first: int, fps: float) -> dict[str, np.ndarray]:
    fit = person.fit
    T = fit.frames
    frame = first + np.arange(T, dtype=np.int32)
    observed2d = fit.observed_2d.numpy().astype(np.float32)
    out = {
        "video_id": np.array([video_id] * T, dtype=object),
        "track_id": np.full(T, person.id, np.int32),
        "frame": frame,
        "time_s": frame / fps if math.isfinite(fps) and fps > 0 else np.full(T, np.nan),
        "observed": np.asarray(person.observed, bool),
        "inlier": np.asarray(person.inliers, bool),
        "keypoints_2d": observed2d.reshape(T, -1),
        "fitted_2d": fit.keypoints_2d.numpy().astype(np.float32).reshape(T, -1),
        "keypoints_3d": fit.keypoints_3d.detach().numpy().astype(np.float32).reshape(T, -1),
        "pose": fit.params.pose.detach().numpy().astype(np.float32).reshape(T, -1),
        "shape": np.repeat(fit.params.shape.detach().numpy().astype(np.float32)[None], T, 0),
        "camera": fit.params.camera.detach().numpy().astype(np.float32),
        "focal_px": np.full(T, np.nan if fit.focal_px is None else fit.focal_px, np.float32),
    }
    for name in ENERGY_TERMS:
        values = fit.energy_terms.get(name)
        out[name] = np.zeros(T, np.float32) if values is None else values.detach().numpy().astype(np.float32)
    return out


def _overlay(clip: Clip, people, fps: float, body) -> bytes:
    """The clip's overlay video (every track's fitted mesh drawn over the frames it spans), as bytes."""
    from bundlebody.viz.mesh import TrackBody
    from bundlebody.viz.overlay import render_overlay

    with tempfile.TemporaryDirectory() as tmp:
        video, sheet = Path(tmp) / "overlay.mp4", Path(tmp) / "sheet.png"
        render_overlay(clip.input.path, video, sheet, [p.fit.keypoints_2d.numpy() for p in people], [p.observed for p in people],
                       fps=fps if math.isfinite(fps) else 30.0, first_frames=[clip.start + p.first_frame for p in people],
                       frames=clip.stop, body=body, bodies=[TrackBody.from_fit(p.fit, clip.start + p.first_frame) for p in people])  # fmt: skip
        return video.read_bytes()


def _test_hook(clip: Clip) -> None:
    """For the crash tests only: ``BUNDLEBODY_TEST_KILL_WORKER=<marker file>`` makes the first worker that
    reaches a clip whose id contains ``BUNDLEBODY_TEST_KILL_CLIP`` kill itself with SIGKILL (once: the marker
    file records it), as a crashed worker would die."""
    marker = os.environ.get("BUNDLEBODY_TEST_KILL_WORKER")
    if marker and os.environ.get("BUNDLEBODY_TEST_KILL_CLIP", "\0") in clip.video_id:
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.close(fd)
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


__all__ = ["BuildSettings", "ClipResult", "failure", "result_key", "run_clip"]
