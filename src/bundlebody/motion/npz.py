"""Reader for the shared mocap corpus's npz files (``shared/data/mocap/npz/<source>/<seq>.npz``).

The format (the corpus README): ``joints3d (F, J, 3)`` float32 metres **Y up**, ``joint_names (J,)``,
``parents (J,)``, optional ``local_quat_xyzw (F, J, 4)`` (Y-up axes), ``std17 (F, 17, 3)`` +
``std17_names``, ``glitch_mask (F,)``, ``fps`` and scalar strings (subject, trial, source, licence,
...). ``read_npz`` converts positions and rotations to the Z-up world (``types.Y_UP_TO_Z_UP``) and
keeps every other field in ``Motion.metadata`` (``floor_y_p05`` stays the file's Y-up value).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from bundlebody.body.model import STD17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.io.npz import read_npz as read_safely
from bundlebody.motion.types import Motion, glitch_mask_from_std17, quat_y_up_to_z_up, y_up_to_z_up

MAX_MEMBER_BYTES = 1 << 30
"""Most bytes one array of a motion file may declare (ten minutes of 120 fps mocap with 100 joints: ~230 MB)."""
MAX_FILE_BYTES = 4 << 30
"""Most bytes all its arrays may declare together."""
_ARRAY_FIELDS = ("joints3d", "joint_names", "parents", "local_quat_xyzw", "std17", "std17_names", "glitch_mask", "fps")


def _text(arrays: dict, key: str, default: str, where: str) -> str:
    """A one-value text field, lower-cased (``default`` when absent)."""
    if key not in arrays:
        return default
    value = arrays[key]
    if value.size != 1:
        raise BundleBodyError(f"field {key!r} must be one value, got shape {value.shape}", where=where)
    return str(value.reshape(()).item()).lower()


def _numbers(arrays: dict, key: str, where: str, dtype=np.float64, default=None) -> np.ndarray:
    """A numeric field as ``dtype`` (text or complex values are a one-line error naming the field)."""
    value = arrays.get(key, default)
    if value is None:
        raise BundleBodyError(f"missing field {key!r}", where=where)
    value = np.asarray(value)
    if value.dtype.kind not in "biuf":
        raise BundleBodyError(f"field {key!r} must hold real numbers, got dtype {value.dtype}", where=where)
    kind = np.dtype(dtype).kind
    if kind in "iub" and value.dtype.kind == "f" and not (np.isfinite(value) & (value == np.round(value))).all():
        raise BundleBodyError(f"field {key!r} must hold whole numbers", where=where)
    if kind in "iu" and value.size and (np.abs(value) > 2**31).any():
        raise BundleBodyError(f"field {key!r} holds numbers out of range", where=where)
    with np.errstate(all="ignore"):  # a long double beyond float64 becomes inf, which the checks downstream see
        return value.astype(dtype)


def _scalar(value: np.ndarray):
    """0-d fields become Python scalars; any other extra array is kept (read-only)."""
    if value.ndim == 0:
        return value.item()
    value.setflags(write=False)
    return value


def _fix_undecimated_std17(path: Path, joints: np.ndarray, std17: np.ndarray, mask: np.ndarray | None):
    """Repair a file whose std17/glitch_mask were left at the original rate when joints3d was decimated.

    Tier-B files of the corpus (``cmu_daz_retargeted``) say "Downsampled by k" and keep ``std17`` and
    ``glitch_mask`` at k times the frames of ``joints3d``. The repair (``std17[::k]``, a frame is a
    glitch if any of its k source frames was) is only accepted when every picked std17 joint equals one
    of the joints3d joints on every frame, which proves the decimation; otherwise this raises.
    """
    F, S = len(joints), len(std17)
    k = round(S / F) if F else 0
    if k < 2 or -(-S // k) != F:
        raise BundleBodyError(f"std17 has {S} frames but joints3d has {F}", where=str(path))
    picked = std17[::k][:F]
    err = np.linalg.norm(joints[:, :, None, :] - picked[:, None, :, :], axis=-1)  # (F, J, 17)
    err = np.where(np.isnan(err), np.inf, err)
    best = err.min(axis=1)  # (F, 17)
    valid = ~np.all(np.isnan(picked), axis=(0, 2))
    if not np.all(best[:, valid].max(axis=0) < 1e-4):
        raise BundleBodyError(f"std17 has {S} frames but joints3d has {F}, and std17[::{k}] is not joints3d", where=str(path))
    fixed_mask = None
    if mask is not None and len(mask) == S:
        padded = np.zeros(F * k, dtype=bool)
        padded[:S] = mask
        fixed_mask = padded.reshape(F, k).any(axis=1)
    return picked, fixed_mask, k


def read_npz(path: str | Path, *, max_frames: int | None = None) -> Motion:
    """Read one corpus npz file into a Z-up ``Motion`` (only its first ``max_frames`` frames if given).

    Raises:
        BundleBodyError: naming the file (and the field) when it is missing, not a readable npz, lacks
            ``joints3d``/``fps``, or its fields disagree in shape.
    """
    path = Path(path)
    where = str(path)
    # A user's file: regular files only (a FIFO or a device is named as such), sizes checked before anything is
    # inflated (io.npz), no pickles.
    arrays = read_safely(path, (), every_member=True, max_member_bytes=MAX_MEMBER_BYTES, max_total_bytes=MAX_FILE_BYTES,
                         what="motion file")  # fmt: skip
    for key in ("joints3d", "fps"):
        if key not in arrays:
            raise BundleBodyError(f"missing field {key!r}", where=where)

    joints = _numbers(arrays, "joints3d", where)
    if joints.ndim != 3 or joints.shape[-1] != 3 or joints.shape[0] < 1:
        raise BundleBodyError(f"field 'joints3d' must be (F, J, 3), got {joints.shape}", where=where)
    F, J, _ = joints.shape
    up = _text(arrays, "up_axis", "y", where)
    if up not in ("y", "z"):
        raise BundleBodyError(f"field 'up_axis' is {up!r}; only 'y' or 'z' are understood", where=where)
    units = _text(arrays, "units", "metres", where)
    if units not in ("metres", "meters", "m"):
        raise BundleBodyError(f"field 'units' is {units!r}; only metres are understood", where=where)
    convert = y_up_to_z_up if up == "y" else (lambda a: a)

    names = [str(n) for n in arrays.get("joint_names", np.array([f"joint_{j}" for j in range(J)]))]
    if len(names) != J:
        raise BundleBodyError(f"field 'joint_names' has {len(names)} names for {J} joints", where=where)
    parents = _numbers(arrays, "parents", where, np.int64, np.full(J, -1)).reshape(-1)
    if parents.shape != (J,):
        raise BundleBodyError(f"field 'parents' must be ({J},), got {parents.shape}", where=where)
    rate = _numbers(arrays, "fps", where)
    if rate.size != 1:
        raise BundleBodyError(f"field 'fps' must be one number, got shape {rate.shape}", where=where)
    fps = float(rate.reshape(()))

    meta: dict = {"path": where, "fk_convention": None}
    rot = None
    if "local_quat_xyzw" in arrays:
        q = _numbers(arrays, "local_quat_xyzw", where)
        if q.shape != (F, J, 4):
            raise BundleBodyError(f"field 'local_quat_xyzw' must be {(F, J, 4)}, got {q.shape}", where=where)
        rot = quat_y_up_to_z_up(q) if up == "y" else q

    mask = _numbers(arrays, "glitch_mask", where, bool).reshape(-1) if "glitch_mask" in arrays else None
    std = None
    if "std17" in arrays:
        raw = _numbers(arrays, "std17", where)
        if raw.ndim != 3 or raw.shape[-1] != 3:
            raise BundleBodyError(f"field 'std17' must be (F, 17, 3), got {raw.shape}", where=where)
        std_names = [str(n) for n in arrays.get("std17_names", np.array(STD17_NAMES))]
        if len(std_names) != raw.shape[1]:
            raise BundleBodyError(f"field 'std17_names' has {len(std_names)} names for {raw.shape[1]} joints", where=where)
        if len(raw) != F:
            raw, fixed, k = _fix_undecimated_std17(path, joints, raw, mask)
            if mask is not None and len(mask) != F:
                mask = fixed
            meta["repaired"] = f"std17 and glitch_mask were at {k}x the joints3d frames; decimated by {k}"
            warnings.warn(f"{where}: {meta['repaired']}", stacklevel=2)
        std = np.full((F, len(STD17_NAMES), 3), np.nan)
        for k_std, nm in enumerate(STD17_NAMES):
            if nm in std_names:
                std[:, k_std] = raw[:, std_names.index(nm)]
        std = convert(std)
    if mask is not None and mask.shape != (F,):
        raise BundleBodyError(f"field 'glitch_mask' must be ({F},), got {mask.shape}", where=where)
    if mask is None and std is not None:
        mask = glitch_mask_from_std17(std, fps)

    for key, value in arrays.items():
        if key not in _ARRAY_FIELDS:
            meta[key] = _scalar(value)
    meta.setdefault("units", "metres")
    meta["file_up_axis"] = up
    meta["up_axis"] = "z"
    motion = Motion(
        joints=convert(joints),
        fps=fps,
        joint_names=tuple(names),
        parents=parents,
        local_rotations=rot,
        std17=std,
        glitch_mask=mask,
        source=str(meta.get("source", "npz")),
        name=str(meta.get("trial", path.stem)),
        subject=str(meta.get("subject", "")),
        metadata=meta,
    )
    return motion if max_frames is None else motion.frames(0, max(1, int(max_frames)))
