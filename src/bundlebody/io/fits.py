"""The documented fits file (``fits.npz``) and its JSON summary (``summary.json``): writing and reading.

``fits.npz`` keys (T frames, K = 17 COCO keypoints, B optimised bones, S shape parameters):

- ``format``: "bundlebody-fits", ``format_version``: 2, ``bundlebody_version``, ``body_model``.
- ``first_frame`` int: the source frame index of the fit's frame 0 (a video track is fitted over its own
  span, first to last detection; 0 for a keypoint file). ``observed`` (T,) bool: the fitted person has a
  detection in that frame (a track's gap frames are False: their pose is the temporal terms' bridge, not
  a measurement).
- ``keypoint_names`` (17,): COCO order and spelling. ``bone_names`` (B,): the optimised bones.
- ``shape`` (S,): unconstrained shape; ``shape_native`` (S,): the model's own shape parameters
  (Anny: phenotype sliders in [0, 1]); ``shape_names`` (S,).
- ``pose`` (T, B, 3) axis-angle rad (root = global rotation, camera axes); ``camera`` (T, 3)
  [s px/m, tx px, ty px]: weak perspective ``x = s X[:2] + t`` when ``focal_px`` is NaN, else the
  perspective camera of ``bundlebody.camera.project`` (root at depth ``focal_px / s``, principal point
  the image centre).
- ``focal_px`` scalar: the focal length the fit projected with, px (NaN: weak perspective).
- ``keypoints3d`` / ``keypoints3d_init`` (T, 17, 3) m, camera-aligned frame (x right, y down,
  z away from the camera), root-centred; ``keypoints2d`` (T, 17, 2) px; ``observed2d`` (T, 17, 3)
  [x, y, conf] px (the detections fitted).
- ``pose_init``, ``camera_init``, ``shape_init``: the initialisation.
- ``energy_<term>`` (T,) per-frame energy of every term (E_R, E_I, E_J, E_T3d, E_T2d, E_Tcam);
  ``energy_total`` (T,); ``E_norm`` scalar (eq. 9).
- ``image_size`` (2,) px; ``fps`` scalar (NaN when unknown); ``settings_json``: the energy and
  solver settings used, as JSON text; ``solver``, ``preset``.

Version 1 files (no ``first_frame``, ``observed``) are still read: :func:`read_fits` fills ``first_frame``
0 and ``observed`` from ``observed2d`` (a frame with any confident keypoint). :func:`read_fits` checks the
format, the version, the required keys, that numbers are numbers (a string ``fps`` or a complex camera is a
one-line error naming the key) and that per-frame arrays agree on T.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bundlebody._version import __version__
from bundlebody.config import settings_dict
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import ResultFolder, atomic_save_npz, atomic_write_text, checkpoint

FORMAT = "bundlebody-fits"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
MAX_MEMBER_BYTES = 1 << 30
"""Most bytes one array of a fits file may declare (an hour at 60 fps takes under 100 MB per array)."""
MAX_FILE_BYTES = 4 << 30
"""Most bytes all the arrays of a fits file may declare together."""
FIT_FILES = {"fits.npz", "summary.json"}
"""What :func:`write_fit` puts in its folder."""
FIT_FOLDER_NAMES = FIT_FILES | {"demo.png", "report.html", "fits.view.html", "fits.report.html", "fits.bvh", "fits.gltf", "fits.glb",
                                "fits.csv", "fits.export.npz", "fits.smpl.npz"}  # fmt: skip
"""What a :func:`write_fit` folder may hold when it is written again: the fit, and the default outputs of
``demo --mocap``, ``export``, ``view`` and ``report`` made from it (replaced with it: they describe the old fit)."""
REQUIRED_KEYS = ("format", "format_version", "keypoints3d", "keypoints3d_init", "keypoints2d", "keypoint_names",
                 "shape", "pose", "camera", "E_norm")  # fmt: skip


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)


def fit_arrays(fit, body, fps: float | None = None, observed: np.ndarray | None = None, first_frame: int = 0) -> dict[str, np.ndarray]:
    """Every array of the fits file for a ``bundlebody.fitting.Fit``.

    ``observed`` (T,) bool: frames with a detection of the person (default: frames whose fitted detection
    has a confident keypoint); ``first_frame``: the source frame of the fit's frame 0.
    """
    from bundlebody.body.model import COCO17_NAMES

    if observed is None:
        observed = (_np(fit.observed_2d)[..., 2] > 0).any(-1)
    observed = np.asarray(observed, dtype=bool).reshape(-1)
    if observed.shape != (fit.frames,):
        raise ValueError(f"observed has {observed.shape[0]} frames, the fit {fit.frames}")

    total = sum(_np(v) for v in fit.energy_terms.values())
    arrays = {
        "format": np.array(FORMAT),
        "format_version": np.array(FORMAT_VERSION),
        "first_frame": np.array(int(first_frame), dtype=np.int64),
        "observed": observed,
        "bundlebody_version": np.array(__version__),
        "body_model": np.array(fit.body_model),
        "keypoint_names": np.array(COCO17_NAMES),
        "bone_names": np.array(body.optimised_bones),
        "shape_names": np.array(body.shape_names),
        "shape": _np(fit.params.shape).astype(np.float32),
        "shape_native": _np(body.native_shape(fit.params.shape)).astype(np.float32),
        "shape_init": _np(fit.init.shape).astype(np.float32),
        "pose": _np(fit.params.pose).astype(np.float32),
        "pose_init": _np(fit.init.pose).astype(np.float32),
        "camera": _np(fit.params.camera).astype(np.float32),
        "camera_init": _np(fit.init.camera).astype(np.float32),
        "keypoints3d": _np(fit.keypoints_3d).astype(np.float32),
        "keypoints3d_init": _np(fit.keypoints_3d_init).astype(np.float32),
        "keypoints2d": _np(fit.keypoints_2d).astype(np.float32),
        "observed2d": _np(fit.observed_2d).astype(np.float32),
        "energy_total": total.astype(np.float64),
        "E_norm": np.array(fit.energy_norm, dtype=np.float64),
        "image_size": np.array(fit.image_size, dtype=np.float32),
        "focal_px": np.array(np.nan if fit.focal_px is None else fit.focal_px, dtype=np.float64),
        "fps": np.array(np.nan if fps is None else fps, dtype=np.float64),
        "settings_json": np.array(json.dumps(settings_dict(fit.weights, fit.solver_config))),
        "solver": np.array(fit.solver),
        "preset": np.array(fit.preset),
    }
    for name, values in fit.energy_terms.items():
        arrays[f"energy_{name}"] = _np(values).astype(np.float64)
    return arrays


def fit_summary(fit, extra: dict | None = None) -> dict:
    """The JSON summary of a fit (``summary.json``)."""
    report = fit.report
    e_norm = fit.energy_norm if np.isfinite(fit.energy_norm) else None
    summary = {
        "bundlebody_version": __version__,
        "frames": fit.frames,
        "energy_total": fit.energy_total,
        "energy_terms": {name: float(v.sum()) for name, v in fit.energy_terms.items()},
        "E_norm": e_norm,
        "iterations": len(report.iterations),
        "accepted_steps": report.accepted,
        "rejected_steps": report.rejected,
        "initial_energy": report.initial_energy,
        "stop_reason": report.stop_reason,
        "solve_seconds": report.seconds,
        "solver": fit.solver,
        "preset": fit.preset,
        "body_model": fit.body_model,
        "focal_px": fit.focal_px,
        "settings": settings_dict(fit.weights, fit.solver_config),
    }
    summary.update(extra or {})
    return summary


def fit_files(fit, body, fps: float | None = None, extra_summary: dict | None = None, observed: np.ndarray | None = None,
              first_frame: int = 0) -> tuple[dict[str, np.ndarray], str]:  # fmt: skip
    """The fits arrays and the summary's JSON text, both built before anything is written (a summary that
    cannot be serialised, e.g. NaN in the settings, raises ``ValueError`` here and nothing is touched)."""
    from bundlebody.io.atomic import _json_default

    arrays = fit_arrays(fit, body, fps, observed, first_frame)
    summary = fit_summary(fit, extra_summary)
    summary.setdefault("first_frame", int(first_frame))
    summary.setdefault("observed_frames", int(np.asarray(arrays["observed"]).sum()))
    text = json.dumps(summary, indent=2, ensure_ascii=False, allow_nan=False, default=_json_default) + "\n"
    return arrays, text


def write_fit_files(directory: Path, arrays: dict[str, np.ndarray], summary_text: str) -> tuple[Path, Path]:
    """Write ``fits.npz`` then ``summary.json`` into ``directory`` (a folder nobody else sees yet: a staging
    folder; each file is still written to a temporary name and renamed)."""
    directory = Path(directory)
    npz, summary = directory / "fits.npz", directory / "summary.json"
    atomic_save_npz(npz, **arrays)
    checkpoint("fit-npz-written")
    atomic_write_text(summary, summary_text)
    return npz, summary


def write_fit(directory: Path, fit, body, fps: float | None = None, extra_summary: dict | None = None,
              observed: np.ndarray | None = None, first_frame: int = 0) -> tuple[Path, Path]:  # fmt: skip
    """Write ``directory/fits.npz`` and ``directory/summary.json`` as one result; returns both paths.

    All or nothing: both are serialised first, written into a hidden sibling folder and swapped into place
    (:class:`bundlebody.io.atomic.ResultFolder`): a reader sees the old pair or the new pair, never one of
    each, and a second run into the same folder fails with a one-line error while the first holds it. The
    folder may hold only these two files and what bundlebody derives from them by default
    (``FIT_FOLDER_NAMES``, replaced with them); anything else is refused, never deleted.
    """
    directory = Path(directory)
    try:
        arrays, text = fit_files(fit, body, fps, extra_summary, observed, first_frame)
    except ValueError as error:
        raise BundleBodyError(f"the fit's summary cannot be written ({error}); nothing was written", where=str(directory)) from None
    with ResultFolder(directory, FIT_FOLDER_NAMES) as staging:
        write_fit_files(staging, arrays, text)
    return directory / "fits.npz", directory / "summary.json"


_SCALARS = {"format_version": "a whole number", "fps": "a number", "focal_px": "a number", "E_norm": "a number"}
_NUMERIC = ("keypoints3d", "keypoints3d_init", "keypoints2d", "shape", "pose", "camera", "observed2d", "pose_init",
            "camera_init", "shape_init", "shape_native", "energy_total", "image_size", "first_frame", "observed")  # fmt: skip
_PER_FRAME = {"keypoints3d": (17, 3), "keypoints3d_init": (17, 3), "keypoints2d": (17, 2), "observed2d": (17, 3), "camera": (3,),
              "pose_init": None, "camera_init": (3,), "energy_total": (), "observed": ()}  # fmt: skip


def _is_real(value: np.ndarray) -> bool:
    return value.dtype.kind in "biuf"


def _scalar(data: dict, key: str, where: str) -> float:
    value = np.asarray(data[key])
    if value.shape != () or not _is_real(value) or value.dtype.kind == "b":
        shown = repr(value.item()) if value.size == 1 and value.dtype.kind in "USO" else f"{value.dtype} {value.shape}"
        raise BundleBodyError(f"key {key!r} must be {_SCALARS.get(key, 'a number')}, got {shown}", where=where)
    return float(value)


def _check_fits(data: dict[str, np.ndarray], where: str) -> None:
    """Numbers are numbers, scalars are scalars, per-frame arrays agree on T (module docstring)."""
    for key in ("fps", "focal_px", "E_norm"):
        if key in data:
            number = _scalar(data, key, where)
            if key != "E_norm" and np.isfinite(number) and number <= 0:
                raise BundleBodyError(f"key {key!r} must be positive (or NaN: unknown), got {number:g}", where=where)
    for key in _NUMERIC:
        if key in data and not _is_real(np.asarray(data[key])):
            raise BundleBodyError(f"key {key!r} must hold real numbers, got dtype {np.asarray(data[key]).dtype}", where=where)
    for key in [k for k in data if k.startswith("energy_")]:
        if not _is_real(np.asarray(data[key])):
            raise BundleBodyError(f"key {key!r} must hold real numbers, got dtype {np.asarray(data[key]).dtype}", where=where)
    names = np.asarray(data["keypoint_names"])
    if names.dtype.kind != "U" or names.shape != (17,):
        raise BundleBodyError(f"key 'keypoint_names' must be 17 names, got {names.dtype} {names.shape}", where=where)
    pose = np.asarray(data["pose"])
    if pose.ndim != 3 or pose.shape[-1] != 3:
        raise BundleBodyError(f"key 'pose' must be (T, B, 3), got {pose.shape}", where=where)
    T = pose.shape[0]
    if T == 0:
        raise BundleBodyError("empty track: key 'pose' has 0 frames, nothing to read", where=where)
    if np.asarray(data["shape"]).ndim != 1:
        raise BundleBodyError(f"key 'shape' must be (S,), got {np.asarray(data['shape']).shape}", where=where)
    for key, tail in _PER_FRAME.items():
        if key not in data:
            continue
        shape = np.shape(data[key])
        expected = (T, *pose.shape[1:]) if tail is None else (T, *tail)
        if shape != expected:
            raise BundleBodyError(f"key {key!r} has shape {shape}, expected {expected} (T = {T} from 'pose')", where=where)
    first = np.asarray(data["first_frame"])
    if first.shape != () or first.dtype.kind not in "iu" or int(first) < 0:
        raise BundleBodyError(f"key 'first_frame' must be a whole number >= 0, got {first!r}", where=where)


def read_fits(path: Path) -> dict[str, np.ndarray]:
    """Read a fits file, checking its format, version, keys and their types (errors name the file and key).

    A version 1 file gets ``first_frame`` (0) and ``observed`` (frames with a confident fitted detection).
    """
    from bundlebody.io.npz import read_npz

    path = Path(path)
    # A user's file: sizes checked before anything is inflated (io.npz), no pickles.
    data = read_npz(path, (), every_member=True, max_member_bytes=MAX_MEMBER_BYTES, max_total_bytes=MAX_FILE_BYTES,
                    what="fits file")  # fmt: skip
    if str(data.get("format", "")) != FORMAT:
        raise BundleBodyError(f"not a bundlebody fits file (format {str(data.get('format', 'missing'))!r})", where=str(path))
    if "format_version" not in data:
        raise BundleBodyError("missing key 'format_version'", where=str(path))
    raw = _scalar(data, "format_version", str(path))
    if not float(raw).is_integer() or int(raw) not in READABLE_VERSIONS:
        raise BundleBodyError(
            f"fits format version {raw:g}, this bundlebody ({__version__}) reads versions "
            f"{', '.join(str(v) for v in READABLE_VERSIONS)}",
            where=str(path),
        )
    version = int(raw)
    for key in REQUIRED_KEYS:
        if key not in data:
            raise BundleBodyError(f"missing key {key!r}", where=str(path))
    if version >= 2:
        for key in ("first_frame", "observed"):
            if key not in data:
                raise BundleBodyError(f"missing key {key!r} (format version {version})", where=str(path))
    else:
        data["first_frame"] = np.array(0, dtype=np.int64)
    _check_fits(data, str(path))
    if version < 2:
        observed2d = data.get("observed2d")
        T = np.shape(data["pose"])[0]
        data["observed"] = (np.asarray(observed2d)[..., 2] > 0).any(-1) if observed2d is not None else np.ones(T, bool)
    data["observed"] = np.asarray(data["observed"]).astype(bool)
    return data
