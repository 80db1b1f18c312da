"""The mocap corpus's joint definitions, learned per source (:mod:`bundlebody.body.conventions`), and their files.

Each source of the shared corpus has its own skeleton (CMU's generic subject-02 skeleton, HDM05's ASF
actors, ...), so its std17 "knee" or "shoulder" is not the body model's bone head: without a convention, the
retargeted truth itself is 21-41 mm (limb joints, hips aligned) from the raw joints. A source's convention
is fitted on the retargeted *training* sequences of the fixed split only (``scripts/fit_conventions.py``),
and the benchmarks score a fit's std17 through the convention of the clip's source.

Shipped files (package data, each with a ``.txt`` provenance note):

* ``std17_conventions_cmu.npz``: the CMU sources (CMU terms). AIST++ has none: its one sequence is what the
  real-camera check scores.
* ``std17_conventions_hdm05.npz``: HDM05, fitted on actors bd, bk, mm (**CC BY-SA 3.0**, kept apart).
"""

from __future__ import annotations

import functools
import math
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from bundlebody.body.conventions import KeypointConvention, convention_bones
from bundlebody.body.rig import pose_rig, rig_keypoints
from bundlebody.errors import BundleBodyError

FORMAT_VERSION = 1
CONVENTION_FILES: tuple[str, ...] = ("std17_conventions_cmu.npz", "std17_conventions_hdm05.npz")
MAX_CONVENTIONS = 256
MAX_KEYPOINTS = 1024


def source_of(path: str | Path) -> str:
    """The corpus source of a sequence file: its folder's name (``npz/<source>/<sequence>.npz``)."""
    return Path(path).parent.name


def convention_sample(body, retargeted, raw: np.ndarray, glitch: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One retargeted sequence as :func:`bundlebody.body.conventions.fit_convention` takes it: ``(orientations
    (N, B, 3, 3), the model's std17 (N, 17, 3), the raw std17 (N, 17, 3))`` on its valid frames, camera frame, m.
    The model's keypoints are its own bone heads (the retargeting's per-sequence offsets are not used)."""
    T = retargeted.num_frames
    raw = np.asarray(raw, dtype=np.float64)[:T]
    if raw.shape[0] != T:
        raise BundleBodyError(f"raw motion has {raw.shape[0]} frames, its retargeting {T}", where="convention sample")
    valid = np.asarray(retargeted.valid, bool) & ~np.asarray(glitch, bool)[:T]
    rig = body.keypoint_rig(torch.as_tensor(retargeted.shape, dtype=torch.float64), "std17", shape_derivatives=False)
    rig = rig.to(torch.float64)
    pose = torch.from_numpy(np.asarray(retargeted.pose, np.float64)[valid])
    translation = torch.from_numpy(np.asarray(retargeted.translation, np.float64)[valid])
    orientations = pose_rig(rig, pose, translation).orientations.numpy()
    keypoints = rig_keypoints(rig, pose, translation).numpy()
    return orientations, keypoints, raw[valid]


def save_conventions(path: Path, conventions: dict[str, KeypointConvention], provenance: str) -> None:
    """Write conventions (one keypoint set, one rig) to ``path`` (atomic) and its ``.txt`` provenance."""
    from bundlebody.io.atomic import atomic_save_npz, atomic_write_text

    names = sorted(conventions)
    sets = {conventions[n].keypoint_set for n in names}
    if len(sets) != 1:
        raise BundleBodyError(f"one keypoint set per file, got {sorted(sets)}", where=str(path))
    atomic_save_npz(
        Path(path),
        format_version=np.array(FORMAT_VERSION),
        names=np.array(names, dtype=str),
        keypoint_set=np.array(sets.pop()),
        bones=np.stack([conventions[n].bones for n in names]).astype(np.int64),
        offsets=np.stack([conventions[n].offsets for n in names]).astype(np.float64),
        frames=np.array([conventions[n].frames for n in names], dtype=np.int64),
        provenance=np.array(provenance),
    )
    atomic_write_text(Path(path).with_suffix(".txt"), provenance.rstrip("\n") + "\n")


def load_conventions(path: Path) -> dict[str, KeypointConvention]:
    """Read a conventions npz (hostile-file safe: :func:`bundlebody.io.npz.read_npz`, sizes and kinds checked
    on the headers, offsets finite and under a metre). Raises BundleBodyError naming the file."""
    from bundlebody.io.npz import read_npz

    where = str(path)
    numeric = {"format_version", "bones", "offsets", "frames"}

    def check(key: str, shape: tuple, dtype: np.dtype) -> None:
        if key in numeric and dtype.kind not in "fiu":
            raise BundleBodyError(f"{key!r} must hold numbers, got dtype {dtype}", where=where)
        if key in ("names", "keypoint_set", "provenance") and dtype.kind != "U":
            raise BundleBodyError(f"{key!r} must hold text, got dtype {dtype}", where=where)
        if math.prod(shape) > MAX_CONVENTIONS * MAX_KEYPOINTS * 6:
            raise BundleBodyError(f"{key!r} has shape {shape}, more than a conventions file holds", where=where)

    data = read_npz(path, ("names", "keypoint_set", "bones", "offsets", "frames"), optional=("format_version", "provenance"),
                    max_member_bytes=MAX_CONVENTIONS * MAX_KEYPOINTS * 6 * 8 + 4096, check=check,
                    what="keypoint conventions file")  # fmt: skip
    names, bones, offsets, frames = data["names"], data["bones"], data["offsets"], data["frames"]
    N = names.shape[0] if names.ndim == 1 else -1
    if N < 0 or bones.ndim != 3 or bones.shape[0] != N or bones.shape[2] != 2 or offsets.shape != bones.shape[:2] + (2, 3) \
            or frames.shape != (N,) or data["keypoint_set"].ndim != 0:  # fmt: skip
        raise BundleBodyError(
            f"inconsistent shapes: names {names.shape}, bones {bones.shape}, offsets {offsets.shape}, frames {frames.shape}",
            where=where,
        )
    if not np.isfinite(offsets).all() or np.abs(offsets).max(initial=0.0) > 1.0:
        raise BundleBodyError("offsets must be finite and under 1 m", where=where)
    if (bones < -1).any() or (bones >= MAX_KEYPOINTS).any() or (bones != np.round(bones)).any():
        raise BundleBodyError("bone indices must be whole numbers from -1", where=where)
    if not np.isfinite(frames).all() or (frames < 0).any() or (frames > 2**62).any() or (frames != np.round(frames)).any():
        raise BundleBodyError("frame counts must be whole numbers from 0", where=where)
    kset = str(data["keypoint_set"])
    return {
        str(n): KeypointConvention(str(n), kset, bones[i].astype(np.int64), offsets[i].astype(np.float64), int(frames[i]))
        for i, n in enumerate(names)
    }


@functools.lru_cache(maxsize=1)
def shipped_conventions() -> dict[str, KeypointConvention]:
    """Every shipped source's std17 convention for Anny, by source name (empty where a file is missing)."""
    out: dict[str, KeypointConvention] = {}
    for name in CONVENTION_FILES:
        path = Path(str(resources.files("bundlebody").joinpath("data", name)))
        if path.is_file():
            out.update(load_conventions(path))
    return out


def convention_for(rig, source: str) -> KeypointConvention | None:
    """The shipped convention of ``source`` if it was fitted for ``rig`` (a std17 rig: its keypoints carried by the
    same bones), else None (scored on the model's own joints: another body model, or a source without one)."""
    convention = shipped_conventions().get(source)
    if convention is None:
        return None
    bones = convention_bones(rig)
    return convention if bones.shape == convention.bones.shape and np.array_equal(bones, convention.bones) else None


__all__ = ["CONVENTION_FILES", "convention_for", "convention_sample", "load_conventions", "save_conventions",
           "shipped_conventions", "source_of"]  # fmt: skip
