"""The documented fits file (``fits.npz``) and its JSON summary (``summary.json``): writing and reading.

``fits.npz`` keys (T frames, K = 17 COCO keypoints, B optimised bones, S shape parameters):

- ``format``: "bundlebody-fits", ``format_version``: 1, ``bundlebody_version``, ``body_model``.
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
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bundlebody._version import __version__
from bundlebody.config import settings_dict
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import atomic_save_npz, atomic_write_json

FORMAT = "bundlebody-fits"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "keypoints3d", "keypoints3d_init", "keypoints2d", "keypoint_names",
                 "shape", "pose", "camera", "E_norm")  # fmt: skip


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)


def fit_arrays(fit, body, fps: float | None = None) -> dict[str, np.ndarray]:
    """Every array of the fits file for a ``bundlebody.fitting.Fit``."""
    from bundlebody.body.model import COCO17_NAMES

    total = sum(_np(v) for v in fit.energy_terms.values())
    arrays = {
        "format": np.array(FORMAT),
        "format_version": np.array(FORMAT_VERSION),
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


def write_fit(directory: Path, fit, body, fps: float | None = None, extra_summary: dict | None = None) -> tuple[Path, Path]:
    """Write ``directory/fits.npz`` and ``directory/summary.json`` atomically; returns both paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    npz, summary = directory / "fits.npz", directory / "summary.json"
    atomic_save_npz(npz, **fit_arrays(fit, body, fps))
    atomic_write_json(summary, fit_summary(fit, extra_summary))
    return npz, summary


def read_fits(path: Path) -> dict[str, np.ndarray]:
    """Read a fits file, checking its format, version and required keys (errors name the file and key)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise BundleBodyError("fits file not found", where=str(path)) from None
    except Exception as error:
        raise BundleBodyError(f"not a readable fits npz ({error})", where=str(path)) from None
    if str(data.get("format", "")) != FORMAT:
        raise BundleBodyError(f"not a bundlebody fits file (format {str(data.get('format', 'missing'))!r})", where=str(path))
    version = int(data["format_version"])
    if version != FORMAT_VERSION:
        raise BundleBodyError(
            f"fits format version {version}, this bundlebody ({__version__}) reads version {FORMAT_VERSION}",
            where=str(path),
        )
    for key in REQUIRED_KEYS:
        if key not in data:
            raise BundleBodyError(f"missing key {key!r}", where=str(path))
    return data
