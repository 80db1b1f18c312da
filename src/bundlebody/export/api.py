"""Reading a fits file for export, and the one entry point every format goes through (``export_fits``).

``load_clip`` checks what the exporters need beyond ``read_fits`` (format, version and the required
keys): the extra keys ``body_model``, ``bone_names`` and ``image_size``, a non-empty track, consistent
array shapes and finite values, each error naming the file and key. ``--decimate N`` keeps frames
``0, N, 2N, ...`` of every per-frame array and divides the frame rate by N; nothing is interpolated or
smoothed. An unknown frame rate (``fps`` NaN) is taken as 30 fps and reported as assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from bundlebody.errors import BundleBodyError
from bundlebody.export.root_motion import UP_AXES, default_focal, field_of_view_deg, root_translation
from bundlebody.io.fits import read_fits

FORMATS = ("bvh", "gltf", "glb", "npz", "smpl", "csv")
DEFAULT_FPS = 30.0

PER_FRAME_KEYS = (
    "pose", "pose_init", "camera", "camera_init", "keypoints3d", "keypoints3d_init",
    "keypoints2d", "observed2d", "energy_total", "observed",
)  # fmt: skip
"""Per-frame arrays of the fits format (plus every ``energy_<term>``): the ones ``--decimate`` thins."""

EXPORT_KEYS = ("body_model", "bone_names", "image_size")
"""Keys the exporters need that ``read_fits`` does not require."""


@dataclass(frozen=True)
class Clip:
    """A fits file ready for export (per-frame arrays already decimated).

    Attributes:
        path: the fits file.
        data: every array of the file, per-frame ones decimated.
        frame_index: ``(T,)`` the original frame number of each exported frame.
        fps: frames per second of the exported frames (the file's, or 30 if unknown, divided by ``decimate``).
        fps_assumed: True when the file had no frame rate and 30 fps was assumed.
        focal: the focal length (px) used for the root motion.
        image_size: ``(W, H)`` px.
        body_model: the fit's body model name (``"anny"``, ``"smpl"``, ``"smplh"``, ``"smplx"``).
        decimate: the decimation factor.
        root_translation: ``(T, 3)`` root translation, camera frame, metres (``root_motion``).
        notes: things the user should be told (assumptions made).
    """

    path: Path
    data: dict[str, np.ndarray]
    frame_index: np.ndarray
    fps: float
    fps_assumed: bool
    focal: float
    image_size: tuple[float, float]
    body_model: str
    decimate: int
    root_translation: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return int(self.frame_index.shape[0])

    @property
    def first_frame(self) -> int:
        """The video frame of the fit's frame 0 (a track's span start; 0 for a keypoint fit)."""
        return int(self.data["first_frame"]) if "first_frame" in self.data else 0

    @property
    def pose(self) -> np.ndarray:
        return np.asarray(self.data["pose"], dtype=np.float64)

    @property
    def shape(self) -> np.ndarray:
        return np.asarray(self.data["shape"], dtype=np.float64)

    @property
    def bone_names(self) -> tuple[str, ...]:
        return tuple(str(b) for b in self.data["bone_names"])

    @property
    def times(self) -> np.ndarray:
        """``(T,)`` seconds of each exported frame from the clip's first frame."""
        return self.frame_index / (self.fps * self.decimate)


def _is_per_frame(key: str) -> bool:
    return key in PER_FRAME_KEYS or key.startswith("energy_") and key != "energy_norm"


def load_clip(path: str | Path, decimate: int = 1, focal: float | None = None) -> Clip:
    """Read and check ``path`` (a fits.npz) for export; see the module docstring."""
    path = Path(path)
    where = str(path)
    if isinstance(decimate, bool) or not isinstance(decimate, (int, np.integer)) or decimate < 1:
        raise BundleBodyError(f"--decimate must be a whole number >= 1, got {decimate!r}", where="--decimate")
    data = read_fits(path)
    for key in EXPORT_KEYS:
        if key not in data:
            raise BundleBodyError(f"missing key {key!r} (needed for export)", where=where)
    pose = np.asarray(data["pose"])
    if pose.ndim != 3 or pose.shape[-1] != 3:
        raise BundleBodyError(f"key 'pose' must be (T, B, 3), got {pose.shape}", where=where)
    T, B = pose.shape[:2]
    if T == 0:
        raise BundleBodyError("empty track: key 'pose' has 0 frames, nothing to export", where=where)
    expected = {"camera": (T, 3), "keypoints3d": (T, 17, 3), "bone_names": (B,), "image_size": (2,)}
    for key, shape in expected.items():
        if tuple(np.shape(data[key])) != shape:
            raise BundleBodyError(f"key {key!r} has shape {tuple(np.shape(data[key]))}, expected {shape}", where=where)
    for key in ("pose", "camera", "keypoints3d", "shape"):
        values = np.asarray(data[key], dtype=np.float64)
        if not np.isfinite(values).all():
            bad = np.flatnonzero(~np.isfinite(values.reshape(values.shape[0], -1)).all(1))[0] if values.ndim else 0
            raise BundleBodyError(f"key {key!r} holds non-finite values (first at index {int(bad)})", where=where)
    image_size = tuple(float(v) for v in np.asarray(data["image_size"], dtype=np.float64))
    if not all(math.isfinite(v) and v > 0 for v in image_size):
        raise BundleBodyError(f"key 'image_size' must be two positive sizes in px, got {image_size}", where=where)
    notes: list[str] = []
    fps_file = float(data["fps"]) if "fps" in data else float("nan")
    fps_assumed = not (math.isfinite(fps_file) and fps_file > 0)
    if fps_assumed:
        fps_file = DEFAULT_FPS
        notes.append(f"{where}: no frame rate in the file, assumed {DEFAULT_FPS:g} fps")
    frames = np.arange(0, T, int(decimate))
    out = {}
    for key, value in data.items():
        out[key] = value[frames] if _is_per_frame(key) and np.ndim(value) >= 1 and len(value) == T else value
    if "fps" in out:
        out["fps"] = np.array(np.nan if fps_assumed else fps_file / int(decimate), dtype=np.float64)
    fitted = float(np.asarray(data["focal_px"])) if "focal_px" in data else math.nan
    if focal is None and math.isfinite(fitted):
        f = fitted  # the fit was perspective: its camera has this focal length
        notes.append(f"root depth from the fit's own focal length, {f:g} px")
    else:
        f = default_focal(image_size) if focal is None else float(focal)
        if focal is None:
            notes.append(
                f"root depth from an assumed focal length of {f:g} px (the image's longest side, "
                f"{field_of_view_deg(f, max(image_size)):.1f} degree field of view); pass --focal PX if you know it"
            )
    if not (math.isfinite(f) and f > 0):
        raise BundleBodyError(f"the focal length must be a positive number of pixels, got {focal}", where="--focal")
    try:
        translation = root_translation(out["camera"], image_size, f, frame_numbers=frames)
    except BundleBodyError as error:
        raise BundleBodyError(str(error), where=where) from None
    return Clip(
        path=path,
        data=out,
        frame_index=frames,
        fps=fps_file / int(decimate),
        fps_assumed=fps_assumed,
        focal=f,
        image_size=image_size,  # type: ignore[arg-type]
        body_model=str(data["body_model"]),
        decimate=int(decimate),
        root_translation=translation,
        notes=notes,
    )


def default_output(fits_path: Path, fmt: str) -> Path:
    """Where ``fmt`` goes when no ``--out`` is given: next to the fits file, named after it."""
    stem = fits_path.name[:-4] if fits_path.name.endswith(".npz") else fits_path.name
    suffix = {"npz": ".export.npz", "smpl": ".smpl.npz"}.get(fmt, f".{fmt}")
    return fits_path.with_name(stem + suffix)


def smpl_output_for(npz_path: Path) -> Path:
    """The SMPL-style npz written beside a project npz copy (``x.npz`` -> ``x.smpl.npz``)."""
    name = npz_path.name
    stem = name[:-4] if name.endswith(".npz") else name
    if stem.endswith(".export"):
        stem = stem[: -len(".export")]
    return npz_path.with_name(stem + ".smpl.npz")


@dataclass
class ExportResult:
    """What ``export_fits`` wrote, and what to tell the user."""

    paths: list[Path]
    notes: list[str]


def export_fits(
    fits_path: str | Path,
    fmt: str,
    out: str | Path | None = None,
    up: str | None = None,
    focal: float | None = None,
    decimate: int = 1,
    body_for: Callable[[Clip], object] | None = None,
) -> ExportResult:
    """Export ``fits_path`` as ``fmt`` (one of ``FORMATS``) to ``out`` (default ``default_output``).

    ``up``: the world up axis, "y" or "z" (default "y"; CSV defaults to the camera frame; glTF is always
    Y up). ``body_for(clip)`` returns the body model the clip was fitted with; it is called only for the
    formats that need one (bvh, gltf, glb, smpl, and npz of an SMPL-family fit).
    """
    fits_path = Path(fits_path)
    fmt = str(fmt).lower()
    if fmt not in FORMATS:
        raise BundleBodyError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})", where="--format")
    if up is not None and up not in UP_AXES:
        raise BundleBodyError(f"unknown up axis {up!r} (choose from {', '.join(UP_AXES)})", where="--up")
    if fmt in ("gltf", "glb") and up not in (None, "y"):
        raise BundleBodyError("glTF is Y up by specification; --up z applies to bvh, smpl and csv only", where="--up")
    clip = load_clip(fits_path, decimate, focal)
    target = Path(out) if out is not None else default_output(fits_path, fmt)
    if target.is_dir():
        target = target / default_output(fits_path, fmt).name
    notes = list(clip.notes)
    expected = "npz" if fmt in ("npz", "smpl") else fmt
    if not target.name.lower().endswith("." + expected.lower()):
        notes.append(f"{target} is written as {fmt} (the usual name ends in .{expected})")
    world = up or "y"

    def body():
        if body_for is None:
            raise BundleBodyError(f"exporting {fmt} needs the body model {clip.body_model!r}", where=str(fits_path))
        return body_for(clip)

    if fmt == "bvh":
        from bundlebody.export.bvh import write_bvh

        paths = [write_bvh(target, clip, body(), up=world)]
    elif fmt in ("gltf", "glb"):
        from bundlebody.export.gltf import write_gltf

        paths = write_gltf(target, clip, body(), binary=fmt == "glb")
    elif fmt == "csv":
        from bundlebody.export.tables import write_csv

        paths = [write_csv(target, clip, up=up)]
        notes.append(f"CSV in the {'camera frame' if up is None else f'{up}-up world'}, metres, root translation included")
    elif fmt == "smpl":
        from bundlebody.export.tables import check_smpl_family, write_smpl_npz

        check_smpl_family(clip)
        paths = [write_smpl_npz(target, clip, body(), up=world)]
    else:  # npz
        from bundlebody.export.tables import check_smpl_family, write_npz_copy, write_smpl_npz

        paths = [write_npz_copy(target, clip)]
        try:
            check_smpl_family(clip)
        except BundleBodyError as error:
            notes.append(str(error))
        else:
            try:
                smpl_body = body()
            except BundleBodyError as error:  # the copy stands; say why the SMPL-style file is missing
                notes.append(f"SMPL-style npz not written: {error}")
            else:
                paths.append(write_smpl_npz(smpl_output_for(target), clip, smpl_body, up=world))
    return ExportResult(paths=paths, notes=notes)
