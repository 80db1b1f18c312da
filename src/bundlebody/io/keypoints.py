"""2D keypoint input: one in-memory type, readers for common detector outputs, and bundlebody's own files.

Everything becomes a :class:`KeypointSequence` of COCO-17 keypoints (``COCO17_NAMES``) in **pixels**,
x right, y down, origin at the image's top-left corner, with confidences in ``[0, 1]``.

Sanitisation (one place, :func:`sanitize_keypoints`, applied by ``KeypointSequence`` itself, so every
reader and every hand-built sequence goes through it):

* a keypoint with any NaN/inf (or a value beyond float32 range) in x, y or c gets c = 0 and x = y = 0;
* c is clipped to ``[0, 1]`` (values above 1 count as 1, negative values as 0);
* a keypoint with c = 0 is *missing* and has x = y = 0. No NaN ever leaves this module;
* a keypoint *far outside the image* -- ``|x| > 10 W`` or ``|y| > 10 H`` for a known image size ``W x H``,
  else ``|x|`` or ``|y|`` beyond ``MAX_COORDINATE_PX`` (1e6 px) -- is an invalid detection: it becomes
  missing (c = 0), and one warning per sequence says how many there were (a detector's garbage value at
  x = -1e30 with c = 0.99 would otherwise dominate the whole fit).

Keypoints, scores and people counts must be real numbers: strings, complex numbers, booleans and Python
objects are refused (a one-line :class:`~bundlebody.errors.BundleBodyError`), never converted.

Person scores are sanitised the same way (non-finite -> 0, clipped to ``[0, 1]``); padding slots
(``p >= people[t]``) are all zeros.

Limits, checked *before* anything large is allocated (a file beyond them is refused with a one-line
error naming the file and the field):

* at most ``MAX_FRAMES`` = 200,000 frames (a COCO ``image_id`` is a frame index, so it must be below
  that; about 1.9 hours at 30 fps), and at most ``MAX_PERSON_SLOTS`` = 1,000,000 person slots ``T x P``
  (``P`` is the most people in any frame: e.g. 200,000 frames of 5 people, or 10,000 frames of 100);
* a JSON file (COCO results, bundlebody JSON) of at most ``MAX_JSON_BYTES`` = 64 MB (about 130,000
  frames of one person), an OpenPose frame file of at most 8 MB, numbers of at most 100 characters;
  longer clips belong in bundlebody's ``.npz`` (what ``bundlebody detect`` writes);
* an image size of at most ``MAX_IMAGE_SIDE`` = 100,000 px a side;
* inputs must be regular files (a FIFO, a device such as ``/dev/zero``, or a folder where a file is
  expected is refused before it is opened); an ``.npz`` is read by :func:`bundlebody.io.npz.read_npz`
  (declared sizes and array headers checked before reading, no pickles).

Supported inputs (:func:`read_keypoints` picks by path):

* a **folder** of OpenPose ``*_keypoints.json`` files (BODY_25 or COCO-18 layout);
* a ``.json`` **list** of COCO keypoint results;
* a ``.json`` **object** with ``"format": "bundlebody-keypoints"`` (bundlebody's JSON format);
* a ``.npz`` file written by :func:`write_keypoints_npz` (bundlebody's binary format).

Choices made where the inputs are ambiguous:

* **COCO visibility flags.** The third number of each COCO keypoint is read as a confidence and
  clipped to ``[0, 1]``, whatever the file. For ground-truth-style flags this gives v=2 (visible) -> 1,
  v=1 (labelled but occluded: the position is still annotated) -> 1, v=0 (not labelled) -> 0 (missing).
  A missing ``"score"`` (or ``null``) is replaced by the mean confidence of the entry's 17 keypoints.
* **Empty inputs are not errors.** An empty COCO results list (a detector that found nobody) gives a
  sequence with ``T = 0`` frames (or ``T = frames`` empty frames when ``frames`` is given) and
  ``P = 0``; a frame without entries, or an OpenPose frame with ``"people": []``, has no people.
  Deciding that zero frames is too few is the caller's job.
* **OpenPose frame order.** Files are sorted by the number just before ``_keypoints.json`` in their
  name (``video_000000000012_keypoints.json`` -> 12); the i-th file in that order is frame i (gaps in
  the numbering are *not* filled with empty frames -- OpenPose writes a file for every frame, even one
  without people). Two files with the same number, or a name without a number, are errors. Pixel
  coordinates (OpenPose's default ``--keypoint_scale 0``) are assumed. A person's score is the mean
  confidence of its 17 COCO keypoints after mapping and sanitisation.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from bundlebody.body.model import COCO17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import atomic_save_npz, atomic_write_json
from bundlebody.io.npz import check_regular_file, read_npz

log = logging.getLogger(__name__)

__all__ = [
    "BODY25_TO_COCO17",
    "COCO18_TO_COCO17",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "KeypointSequence",
    "MAX_COORDINATE_PX",
    "MAX_FRAMES",
    "MAX_IMAGE_SIDE",
    "MAX_JSON_BYTES",
    "MAX_PERSON_SLOTS",
    "SUPPORTED_FORMATS",
    "read_coco_results",
    "read_keypoints",
    "read_keypoints_json",
    "read_keypoints_npz",
    "read_openpose_folder",
    "sanitize_keypoints",
    "sanitize_scores",
    "write_keypoints",
    "write_keypoints_json",
    "write_keypoints_npz",
]

NUM_KEYPOINTS = len(COCO17_NAMES)  # 17
FORMAT_NAME = "bundlebody-keypoints"
"""The ``"format"`` value of bundlebody's JSON keypoint files."""
FORMAT_VERSION = 1
"""Version of bundlebody's keypoint formats (``"version"`` in JSON, ``format_version`` in npz)."""

SUPPORTED_FORMATS = (
    "a folder of OpenPose *_keypoints.json files (BODY_25 or COCO-18)",
    "a .json list of COCO keypoint results",
    f'a .json object with "format": "{FORMAT_NAME}"',
    "a .npz file written by bundlebody (write_keypoints_npz)",
)

# OpenPose layouts (https://github.com/CMU-Perceptual-Computing-Lab/openpose, doc/02_output.md).
# Left/right are the person's own left/right, as in COCO.
#   BODY_25: 0 Nose, 1 Neck, 2 RShoulder, 3 RElbow, 4 RWrist, 5 LShoulder, 6 LElbow, 7 LWrist, 8 MidHip,
#            9 RHip, 10 RKnee, 11 RAnkle, 12 LHip, 13 LKnee, 14 LAnkle, 15 REye, 16 LEye, 17 REar,
#            18 LEar, 19 LBigToe, 20 LSmallToe, 21 LHeel, 22 RBigToe, 23 RSmallToe, 24 RHeel
#   COCO-18: 0 Nose, 1 Neck, 2 RShoulder, 3 RElbow, 4 RWrist, 5 LShoulder, 6 LElbow, 7 LWrist, 8 RHip,
#            9 RKnee, 10 RAnkle, 11 LHip, 12 LKnee, 13 LAnkle, 14 REye, 15 LEye, 16 REar, 17 LEar
# Neck, MidHip and the feet have no COCO-17 counterpart and are dropped.
BODY25_TO_COCO17: tuple[int, ...] = (0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11)
"""For each COCO-17 keypoint (in ``COCO17_NAMES`` order), its index in OpenPose BODY_25."""
COCO18_TO_COCO17: tuple[int, ...] = (0, 15, 14, 17, 16, 5, 2, 6, 3, 7, 4, 11, 8, 12, 9, 13, 10)
"""For each COCO-17 keypoint (in ``COCO17_NAMES`` order), its index in OpenPose COCO-18."""

_OPENPOSE_LAYOUTS = {75: ("BODY_25", BODY25_TO_COCO17), 54: ("COCO-18", COCO18_TO_COCO17)}
_FLOAT32_MAX = float(np.finfo(np.float32).max)

MAX_FRAMES = 200_000
"""Most frames a keypoint file may hold (a COCO ``image_id`` must be below it)."""
MAX_PERSON_SLOTS = 1_000_000
"""Most person slots ``T x P`` of a sequence (its keypoints: 204 MB of float32)."""
MAX_JSON_BYTES = 64_000_000
"""Largest JSON keypoint file read: parsed JSON takes up to ~14x its size in memory (measured: 99 MB of
COCO results peaked at 1.6 GB resident), so this keeps a read under 1.5 GB."""
MAX_OPENPOSE_FRAME_BYTES = 8_000_000
"""Largest OpenPose per-frame JSON file read (one frame of 100 people with face and hands is ~1 MB)."""
MAX_IMAGE_SIDE = 100_000
"""Largest image width or height, px."""
MAX_COORDINATE_PX = 1e6
"""Without an image size, a keypoint with ``|x|`` or ``|y|`` beyond this is invalid (missing)."""
FAR_OUTSIDE_FACTOR = 10.0
"""With an image size ``W x H``, a keypoint with ``|x| > 10 W`` or ``|y| > 10 H`` is invalid (missing)."""
_MAX_NUMBER_CHARS = 100
_SANITIZE_ROWS = 1 << 16  # keypoints sanitised per slice: float64 scratch stays ~1.5 MB for any clip


# --------------------------------------------------------------------------------------------------
# Sanitisation


def sanitize_keypoints(keypoints: Any) -> np.ndarray:
    """``(..., 3)`` [x, y, c] -> a sanitised float32 copy (see the module docstring for the rules).

    Raises ValueError for a shape without a last axis of 3, or values that are not real numbers.
    """
    a = np.asarray(keypoints)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"keypoints must be real numbers, got dtype {a.dtype}")
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"keypoints must have a last axis of 3 ([x, y, c]), got shape {a.shape}")
    out = np.empty(a.shape, dtype=np.float32)
    rows, out_rows = a.reshape(-1, 3), out.reshape(-1, 3)
    for start in range(0, rows.shape[0], _SANITIZE_ROWS):
        part = np.array(rows[start : start + _SANITIZE_ROWS], dtype=np.float64)
        bad = ~np.all(np.isfinite(part) & (np.abs(part) <= _FLOAT32_MAX), axis=-1)
        part[:, 2] = np.clip(part[:, 2], 0.0, 1.0)
        part[bad] = 0.0
        cast = part.astype(np.float32)
        cast[cast[:, 2] == 0] = 0.0  # after the cast, so a c that underflows float32 counts as missing too
        out_rows[start : start + _SANITIZE_ROWS] = cast
    return out


def _drop_far_outside(kp: np.ndarray, image_size: np.ndarray | None, where: str | None) -> None:
    """Make keypoints far outside the image missing, in place (``kp``: sanitised ``(T, P, 17, 3)``)."""
    if kp.size == 0:
        return
    if image_size is None:
        limit_x = limit_y = MAX_COORDINATE_PX
        rule = f"beyond {MAX_COORDINATE_PX:g} px (no image size is known)"
    else:
        limit_x, limit_y = FAR_OUTSIDE_FACTOR * float(image_size[0]), FAR_OUTSIDE_FACTOR * float(image_size[1])
        rule = f"more than {FAR_OUTSIDE_FACTOR:g}x the image size ({int(image_size[0])} x {int(image_size[1])}) from its origin"
    far = (kp[..., 2] > 0) & ((np.abs(kp[..., 0]) > limit_x) | (np.abs(kp[..., 1]) > limit_y))
    count = int(np.count_nonzero(far))
    if not count:
        return
    t, p, k = (int(i[0]) for i in np.nonzero(far))
    x, y = float(kp[t, p, k, 0]), float(kp[t, p, k, 1])
    kp[far] = 0.0
    log.warning(
        "%s%d keypoint(s) lie %s and are treated as missing (first: frame %d, person %d, %s at x=%g, y=%g)",
        f"{where}: " if where else "", count, rule, t, p, COCO17_NAMES[k], x, y,
    )


def _shown(value: Any) -> str:
    """A value for an error message: arrays as plain lists, so 1e300 reads as 1e+300."""
    return repr(value.tolist()) if isinstance(value, np.ndarray) else repr(value)


def sanitize_scores(scores: Any) -> np.ndarray:
    """Person scores -> a float32 copy with non-finite values set to 0 and the rest clipped to [0, 1]."""
    s = np.asarray(scores)
    if s.dtype.kind not in "fiu":
        raise ValueError(f"scores must be real numbers, got dtype {s.dtype}")
    s = np.array(s, dtype=np.float64)
    s[~np.isfinite(s)] = 0.0
    return np.clip(s, 0.0, 1.0).astype(np.float32)


_KIND_NAMES = {"U": "text", "S": "bytes", "c": "complex numbers", "b": "booleans", "O": "Python objects", "V": "raw bytes"}


# --------------------------------------------------------------------------------------------------
# The in-memory type


@dataclass(frozen=True, eq=False)
class KeypointSequence:
    """COCO-17 2D keypoints of up to ``P`` people in each of ``T`` frames.

    Construction copies, validates and sanitises every array (so a sequence is always clean); treat the
    arrays as read-only.

    Attributes:
        keypoints: ``(T, P, 17, 3)`` float32 ``[x, y, conf]``, pixels; ``P`` is the most people in any
            frame, and slots ``p >= people[t]`` are zeros.
        scores: ``(T, P)`` float32 person scores in ``[0, 1]`` (0 for padding).
        people: ``(T,)`` int64 number of people in each frame.
        image_size: ``(2,)`` int64 ``[width, height]`` in pixels, or None when unknown.
        fps: frames per second, or None when unknown.
        source: where the keypoints came from (a file or folder path; may be empty).
    """

    keypoints: np.ndarray
    scores: np.ndarray
    people: np.ndarray
    image_size: np.ndarray | None = None
    fps: float | None = None
    source: str = ""

    def __post_init__(self) -> None:
        source = os.fspath(self.source) if self.source is not None else ""
        where = source or None

        def fail(message: str) -> BundleBodyError:
            return BundleBodyError(message, where=where)

        try:
            kp = np.asarray(self.keypoints)
        except (TypeError, ValueError) as e:
            raise fail(f"keypoints must be numbers: {e}") from None
        if kp.dtype.kind not in "fiu":
            raise fail(f"keypoints must be real numbers, got dtype {kp.dtype} ({_KIND_NAMES.get(kp.dtype.kind, 'not numbers')})")
        if kp.ndim != 4 or kp.shape[2:] != (NUM_KEYPOINTS, 3):
            raise fail(f"keypoints must have shape (T, P, {NUM_KEYPOINTS}, 3), got {kp.shape}")
        t, p = kp.shape[:2]
        try:
            scores = np.asarray(self.scores)
        except (TypeError, ValueError) as e:
            raise fail(f"scores must be numbers: {e}") from None
        if scores.dtype.kind not in "fiu":
            raise fail(f"scores must be real numbers, got dtype {scores.dtype} ({_KIND_NAMES.get(scores.dtype.kind, 'not numbers')})")
        if scores.shape != (t, p):
            raise fail(f"scores must have shape (T, P) = ({t}, {p}), got {scores.shape}")
        people = np.asarray(self.people)
        if people.shape != (t,):
            raise fail(f"people must have shape (T,) = ({t},), got {people.shape}")
        if people.dtype.kind == "f":
            if t and not (np.all(np.isfinite(people)) and np.all(people == np.round(people))):
                raise fail(f"people must be integers, got values such as {people[~(np.isfinite(people) & (people == np.round(people)))][0]!r}")
            if t and (people.min() < 0 or people.max() > p):
                raise fail(f"people counts must lie in [0, P={p}], got values in [{people.min():g}, {people.max():g}]")
            people = people.astype(np.int64)
        if people.dtype.kind not in "iu":
            raise fail(f"people must be integers, got dtype {people.dtype}")
        if t and (people.min() < 0 or people.max() > p):
            raise fail(f"people counts must lie in [0, P={p}], got values in [{people.min()}, {people.max()}]")
        people = people.astype(np.int64)

        image_size = self.image_size
        if image_size is not None:
            try:
                raw = np.asarray(image_size)
                size = raw.astype(np.float64) if raw.dtype.kind in "fiu" else None
            except (TypeError, ValueError, OverflowError):
                size = None
            if size is None:
                raise fail(f"image_size must be [width, height] in pixels or None, got {_shown(image_size)}")
            if (
                size.shape != (2,)
                or not np.all(np.isfinite(size))
                or np.any(size <= 0)
                or np.any(size != np.round(size))
            ):
                raise fail(f"image_size must be [width, height], two positive integers, got {_shown(image_size)}")
            if np.any(size > MAX_IMAGE_SIDE):
                raise fail(f"image_size {_shown(image_size)} is beyond the {MAX_IMAGE_SIDE:,}-pixel limit of a side")
            image_size = size.astype(np.int64)

        kp = sanitize_keypoints(kp)
        scores = sanitize_scores(scores)
        padding = np.arange(p)[None, :] >= people[:, None]
        kp[padding] = 0.0
        scores[padding] = 0.0
        _drop_far_outside(kp, image_size, where)

        fps = self.fps
        if fps is not None:
            if isinstance(fps, (bool, np.bool_)):
                raise fail(f"fps must be a positive number or None, got {fps!r}")
            try:
                fps = float(fps)
            except (TypeError, ValueError):
                raise fail(f"fps must be a positive number or None, got {self.fps!r}") from None
            if not (math.isfinite(fps) and fps > 0):
                raise fail(f"fps must be a positive finite number or None, got {self.fps!r}")

        object.__setattr__(self, "keypoints", kp)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "people", people)
        object.__setattr__(self, "image_size", image_size)
        object.__setattr__(self, "fps", fps)
        object.__setattr__(self, "source", source)

    @classmethod
    def from_frames(
        cls,
        frames: Sequence[Sequence[tuple[Any, float]]],
        *,
        image_size: Any = None,
        fps: float | None = None,
        source: str | os.PathLike[str] = "",
    ) -> "KeypointSequence":
        """Build a sequence from per-frame lists of ``(keypoints (17, 3), score)`` pairs.

        Refuses (BundleBodyError) more than ``MAX_PERSON_SLOTS`` frames x most people, before allocating.
        """
        t = len(frames)
        p = max((len(f) for f in frames), default=0)
        if t * p > MAX_PERSON_SLOTS:
            raise BundleBodyError(
                f"{t:,} frames x {p:,} people (the most in one frame) is more than the {MAX_PERSON_SLOTS:,} "
                "person slots bundlebody holds in memory",
                where=os.fspath(source) or None,
            )
        # float32 from the start: a value beyond float32's range becomes inf here and is made missing by
        # sanitisation, exactly as it would be from float64.
        keypoints = np.zeros((t, p, NUM_KEYPOINTS, 3), dtype=np.float32)
        scores = np.zeros((t, p), dtype=np.float64)
        people = np.zeros(t, dtype=np.int64)
        with np.errstate(over="ignore"):
            for i, frame in enumerate(frames):
                people[i] = len(frame)
                for j, (kp, score) in enumerate(frame):
                    keypoints[i, j] = kp
                    scores[i, j] = score
        return cls(keypoints, scores, people, image_size=image_size, fps=fps, source=os.fspath(source))

    @property
    def num_frames(self) -> int:
        """T."""
        return int(self.keypoints.shape[0])

    @property
    def max_people(self) -> int:
        """P."""
        return int(self.keypoints.shape[1])

    def __len__(self) -> int:
        return self.num_frames

    def best_person_index(self) -> np.ndarray:
        """``(T,)`` int64 index of the highest-scoring person in each frame (first on ties), -1 if none."""
        t, p = self.scores.shape
        if p == 0:
            return np.full(t, -1, dtype=np.int64)
        real = np.arange(p)[None, :] < self.people[:, None]
        index = np.argmax(np.where(real, self.scores, -np.inf), axis=1).astype(np.int64)
        index[self.people == 0] = -1
        return index

    def frame_size(self) -> tuple[float, float]:
        """``(width, height)`` px: ``image_size`` when the file gave one, else the keypoints' extent plus 5%
        (every person, every frame). Raises a BundleBodyError naming the source if no keypoint is seen."""
        if self.image_size is not None:
            return float(self.image_size[0]), float(self.image_size[1])
        seen = self.keypoints[..., 2] > 0
        if not bool(seen.any()):
            raise BundleBodyError("no keypoint has a non-zero confidence", where=self.source or "keypoints")
        xy = self.keypoints[..., :2][seen].astype(np.float64)
        return float(xy[:, 0].max()) * 1.05 + 1.0, float(xy[:, 1].max()) * 1.05 + 1.0

    def best_person(self) -> np.ndarray:
        """``(T, 17, 3)`` float32 keypoints of the highest-scoring person per frame; zeros where nobody."""
        index = self.best_person_index()
        out = np.zeros((self.num_frames, NUM_KEYPOINTS, 3), dtype=np.float32)
        has = index >= 0
        out[has] = self.keypoints[np.flatnonzero(has), index[has]]
        return out


# --------------------------------------------------------------------------------------------------
# Parsing helpers


def _load_json(path: Path, limit: int | None = None) -> Any:
    """Parse a JSON file, turning every way it can fail into a BundleBodyError naming the file."""
    where = str(path)
    limit = MAX_JSON_BYTES if limit is None else limit
    info = check_regular_file(path, "JSON file")
    if info.st_size > limit:
        raise BundleBodyError(
            f"the JSON file is {info.st_size:,} bytes, more than the {limit:,}-byte limit "
            "(for longer clips use bundlebody's .npz keypoint format)",
            where=where,
        )
    try:
        with open(path, "rb") as f:
            raw = f.read(limit + 1)  # the size may have changed since stat
    except OSError as e:
        raise BundleBodyError(f"cannot read the file: {e.strerror or e}", where=where) from None
    if len(raw) > limit:
        raise BundleBodyError(f"the JSON file is more than the {limit:,}-byte limit", where=where)

    def number(text: str, convert):
        if len(text) > _MAX_NUMBER_CHARS:
            raise BundleBodyError(
                f"not usable JSON: a number of {len(text)} characters ({text[:12]}...); at most "
                f"{_MAX_NUMBER_CHARS} are read",
                where=where,
            )
        return convert(text)

    try:
        return json.loads(raw, parse_int=lambda t: number(t, int), parse_float=lambda t: number(t, float))
    except json.JSONDecodeError as e:
        raise BundleBodyError(f"not valid JSON: {e.msg} at line {e.lineno}, column {e.colno}", where=where) from None
    except UnicodeDecodeError:
        raise BundleBodyError("not valid JSON: the file is not UTF-8 text", where=where) from None
    except RecursionError:
        raise BundleBodyError("not valid JSON: nested too deeply", where=where) from None


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _numbers(values: Any, what: str, where: str) -> np.ndarray:
    """A flat JSON list of numbers (``null`` allowed, read as NaN) -> float64 array."""
    if not isinstance(values, list):
        raise BundleBodyError(f"{what} must be a list of numbers, got {_json_type(values)}", where=where)
    for k, v in enumerate(values):
        if v is not None and not _is_number(v):
            raise BundleBodyError(f"{what}[{k}] is {v!r}, not a number", where=where)
    return np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64).reshape(-1)


def _json_type(v: Any) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}
    return names.get(type(v), "a number" if _is_number(v) else type(v).__name__)


def _default_score(kp: np.ndarray) -> float:
    """Mean confidence of one person's 17 keypoints (after sanitisation)."""
    return float(sanitize_keypoints(kp)[:, 2].mean())


def _compact(kp: np.ndarray) -> np.ndarray:
    """A person's keypoints as float32 while a file is read (from_frames stores float32 anyway; a value
    beyond float32's range becomes inf and is made missing, as it would be from float64)."""
    with np.errstate(over="ignore"):
        return kp.astype(np.float32)


def _score(value: Any, kp: np.ndarray, what: str, where: str) -> float:
    if value is None:
        return _default_score(kp)
    if not _is_number(value):
        raise BundleBodyError(f"{what} is {value!r}, not a number", where=where)
    return float(value)


# --------------------------------------------------------------------------------------------------
# COCO keypoint results


def read_coco_results(path: str | os.PathLike[str], frames: int | None = None) -> KeypointSequence:
    """Read a COCO keypoint-results JSON list (``image_id`` = frame index, one entry per person).

    Args:
        path: the ``.json`` file: ``[{"image_id": int, "category_id": 1, "keypoints": [x, y, c] * 17,
            "score": s}, ...]``.
        frames: number of frames T; defaults to the largest ``image_id`` + 1 (0 for an empty list).
            Frames without entries have no people.

    Raises:
        BundleBodyError: naming the file, the entry index and the field at fault.
    """
    path = Path(path)
    return _coco_from_data(_load_json(path), path, frames)


def _coco_from_data(data: Any, path: Path, frames: int | None) -> KeypointSequence:
    where = str(path)
    if not isinstance(data, list):
        raise BundleBodyError(
            f"expected a list of COCO keypoint results, got {_json_type(data)}", where=where
        )
    if frames is not None and (not isinstance(frames, (int, np.integer)) or isinstance(frames, bool) or frames < 0):
        raise BundleBodyError(f"frames must be a non-negative integer, got {frames!r}", where=where)
    if frames is not None and frames > MAX_FRAMES:
        raise BundleBodyError(f"frames {frames:,} is more than the {MAX_FRAMES:,}-frame limit", where=where)

    per_frame: dict[int, list[tuple[np.ndarray, float]]] = {}
    for i, entry in enumerate(data):
        if not isinstance(entry, dict):
            raise BundleBodyError(f"entry {i} must be an object, got {_json_type(entry)}", where=where)
        if "image_id" not in entry:
            raise BundleBodyError(f"entry {i} has no 'image_id' (the frame index)", where=where)
        image_id = entry["image_id"]
        if not isinstance(image_id, int) or isinstance(image_id, bool) or image_id < 0:
            raise BundleBodyError(
                f"entry {i}: 'image_id' must be a frame index (an integer >= 0), got {image_id!r}", where=where
            )
        if frames is not None and image_id >= frames:
            raise BundleBodyError(
                f"entry {i}: 'image_id' {image_id} is beyond the last frame ({frames} frames given)", where=where
            )
        if image_id >= MAX_FRAMES:
            raise BundleBodyError(
                f"entry {i}: 'image_id' {image_id} is beyond the {MAX_FRAMES:,}-frame limit (image_id is the "
                "frame index, counted from 0)",
                where=where,
            )
        category = entry.get("category_id", 1)
        if category != 1 or isinstance(category, bool):
            raise BundleBodyError(
                f"entry {i}: 'category_id' is {category!r}; only person results (category_id 1) are supported",
                where=where,
            )
        if "keypoints" not in entry:
            raise BundleBodyError(f"entry {i} has no 'keypoints'", where=where)
        values = _numbers(entry["keypoints"], f"entry {i}: 'keypoints'", where)
        if values.size != NUM_KEYPOINTS * 3:
            raise BundleBodyError(
                f"entry {i}: 'keypoints' has {values.size} numbers, expected {NUM_KEYPOINTS * 3} "
                f"({NUM_KEYPOINTS} keypoints x [x, y, c])",
                where=where,
            )
        kp = values.reshape(NUM_KEYPOINTS, 3)
        score = _score(entry.get("score"), kp, f"entry {i}: 'score'", where)
        per_frame.setdefault(image_id, []).append((_compact(kp), score))

    t = frames if frames is not None else (max(per_frame) + 1 if per_frame else 0)
    return KeypointSequence.from_frames([per_frame.get(f, []) for f in range(int(t))], source=where)


# --------------------------------------------------------------------------------------------------
# OpenPose folders

_OPENPOSE_NAME = re.compile(r"(\d+)_keypoints\.json$")


def read_openpose_folder(path: str | os.PathLike[str]) -> KeypointSequence:
    """Read a folder of per-frame OpenPose ``*_keypoints.json`` files (BODY_25 or COCO-18 people).

    Files are ordered by the frame number in their names (see the module docstring); other files in
    the folder are ignored. Each person's ``pose_keypoints_2d`` (or the pre-1.2 ``pose_keypoints``) is
    mapped to COCO-17 with ``BODY25_TO_COCO17`` (75 numbers) or ``COCO18_TO_COCO17`` (54 numbers); its
    score is the mean confidence of the 17 mapped keypoints.

    Raises:
        BundleBodyError: naming the folder or the file, and the person and field at fault.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise BundleBodyError(
            "not a folder (expected a folder of OpenPose *_keypoints.json files)" if folder.exists() else "folder not found",
            where=str(folder),
        )
    files = []
    try:
        for f in folder.iterdir():  # counted as listed: a folder of millions of files stops at the limit
            if f.name.endswith("_keypoints.json"):
                files.append(f)  # folders, FIFOs and devices with this name are refused when read
                if len(files) > MAX_FRAMES:
                    raise BundleBodyError(
                        f"more than {MAX_FRAMES:,} *_keypoints.json files (the frame limit)", where=str(folder)
                    )
    except OSError as e:
        raise BundleBodyError(f"cannot list the folder: {e.strerror or e}", where=str(folder)) from None
    if not files:
        raise BundleBodyError("no OpenPose *_keypoints.json files in this folder", where=str(folder))
    numbered: list[tuple[int, Path]] = []
    for f in files:
        match = _OPENPOSE_NAME.search(f.name)
        if match is None:
            raise BundleBodyError(
                "cannot find a frame number in the file name (expected e.g. video_000000000012_keypoints.json)",
                where=str(f),
            )
        numbered.append((int(match.group(1)), f))
    numbered.sort(key=lambda nf: (nf[0], nf[1].name))
    for (n0, f0), (n1, f1) in zip(numbered, numbered[1:]):
        if n0 == n1:
            raise BundleBodyError(f"frame number {n0} appears in two files: {f0.name} and {f1.name}", where=str(folder))

    frames = [_openpose_frame(f) for _, f in numbered]
    return KeypointSequence.from_frames(frames, source=str(folder))


def _openpose_frame(file: Path) -> list[tuple[np.ndarray, float]]:
    where = str(file)
    data = _load_json(file, MAX_OPENPOSE_FRAME_BYTES)
    if not isinstance(data, dict) or "people" not in data:
        raise BundleBodyError('expected an OpenPose object with a "people" list', where=where)
    people = data["people"]
    if not isinstance(people, list):
        raise BundleBodyError(f"'people' must be a list, got {_json_type(people)}", where=where)
    out = []
    for j, person in enumerate(people):
        if not isinstance(person, dict):
            raise BundleBodyError(f"person {j} must be an object, got {_json_type(person)}", where=where)
        key = "pose_keypoints_2d" if "pose_keypoints_2d" in person else "pose_keypoints"
        if key not in person:
            raise BundleBodyError(f"person {j} has no 'pose_keypoints_2d'", where=where)
        values = _numbers(person[key], f"person {j}: '{key}'", where)
        layout = _OPENPOSE_LAYOUTS.get(values.size)
        if layout is None:
            raise BundleBodyError(
                f"person {j}: '{key}' has {values.size} numbers, expected 75 (BODY_25) or 54 (COCO-18)",
                where=where,
            )
        kp = values.reshape(-1, 3)[list(layout[1])]
        out.append((_compact(kp), _default_score(kp)))
    return out


# --------------------------------------------------------------------------------------------------
# bundlebody's own formats


def _check_version(version: Any, field: str, where: str) -> None:
    if not _is_number(version) or not math.isfinite(version) or version != int(version):
        raise BundleBodyError(f"'{field}' must be an integer, got {version!r}", where=where)
    if int(version) != FORMAT_VERSION:
        newer = " (written by a newer bundlebody?)" if int(version) > FORMAT_VERSION else ""
        raise BundleBodyError(
            f"unsupported '{field}' {int(version)}{newer}; this bundlebody reads version {FORMAT_VERSION}", where=where
        )


def _check_names(names: Any, where: str) -> None:
    if list(names) != list(COCO17_NAMES):
        raise BundleBodyError(
            f"'keypoint_names' must be the COCO-17 names {list(COCO17_NAMES)}, got {list(names)}", where=where
        )


def write_keypoints_npz(path: str | os.PathLike[str], seq: KeypointSequence) -> Path:
    """Write ``seq`` atomically as bundlebody's npz format (version 1); returns the path.

    Keys: ``keypoints (T, P, 17, 3)`` float32, ``scores (T, P)`` float32, ``people (T,)`` int64,
    ``image_size`` int64 ``(2,)`` or ``(0,)`` when unknown, ``fps`` float64 ``()`` or ``(0,)`` when
    unknown, ``format_version`` int64 ``()`` = 1, ``keypoint_names (17,)`` str (``COCO17_NAMES``).
    """
    return atomic_save_npz(
        path,
        keypoints=seq.keypoints.astype(np.float32),
        scores=seq.scores.astype(np.float32),
        people=seq.people.astype(np.int64),
        image_size=np.zeros(0, np.int64) if seq.image_size is None else np.asarray(seq.image_size, np.int64),
        fps=np.zeros(0, np.float64) if seq.fps is None else np.asarray(seq.fps, np.float64),
        format_version=np.asarray(FORMAT_VERSION, np.int64),
        keypoint_names=np.asarray(COCO17_NAMES, dtype=str),
    )


_NPZ_KEYS = ("keypoints", "scores", "people", "image_size", "fps", "format_version", "keypoint_names")
_NPZ_MEMBER_BYTES = MAX_PERSON_SLOTS * NUM_KEYPOINTS * 3 * 8 + 4096  # float64 keypoints at the slot limit
_NPZ_ELEMENTS = {"scores": MAX_PERSON_SLOTS, "people": MAX_FRAMES, "image_size": 2, "fps": 1, "format_version": 1,
                 "keypoint_names": 64}  # fmt: skip


def _check_npz_header(key: str, shape: tuple, dtype: np.dtype, where: str) -> None:
    """Refuse a keypoint npz member by its header alone: wrong kind of values, or more of them than allowed."""
    text = key == "keypoint_names"
    if (dtype.kind != "U") if text else (dtype.kind not in "fiu"):
        want = "text" if text else "real numbers"
        raise BundleBodyError(
            f"'{key}' must hold {want}, got dtype {dtype} ({_KIND_NAMES.get(dtype.kind, 'numbers')})", where=where
        )
    if key == "keypoints":
        if len(shape) != 4 or shape[2:] != (NUM_KEYPOINTS, 3):
            raise BundleBodyError(f"'keypoints' must have shape (T, P, {NUM_KEYPOINTS}, 3), got {shape}", where=where)
        if shape[0] > MAX_FRAMES:
            raise BundleBodyError(f"'keypoints' has {shape[0]:,} frames, more than the {MAX_FRAMES:,}-frame limit", where=where)
        if shape[0] * shape[1] > MAX_PERSON_SLOTS:
            raise BundleBodyError(
                f"'keypoints' has {shape[0]:,} frames x {shape[1]:,} people, more than the {MAX_PERSON_SLOTS:,} "
                "person slots bundlebody holds in memory",
                where=where,
            )
    elif text and len(shape) != 1:
        raise BundleBodyError(f"'keypoint_names' must be a list of strings, got shape {shape}", where=where)
    elif math.prod(shape) > _NPZ_ELEMENTS[key]:
        raise BundleBodyError(f"'{key}' has shape {shape}, far more values than it can hold", where=where)


def read_keypoints_npz(path: str | os.PathLike[str]) -> KeypointSequence:
    """Read a file written by :func:`write_keypoints_npz` (checks the version and keypoint names)."""
    path = Path(path)
    where = str(path)
    arrays = read_npz(
        path, _NPZ_KEYS, max_member_bytes=_NPZ_MEMBER_BYTES, what="bundlebody keypoint file",
        check=lambda key, shape, dtype: _check_npz_header(key, shape, dtype, where),
    )  # fmt: skip

    version = arrays["format_version"]
    if version.shape != () or version.dtype.kind not in "iuf":
        raise BundleBodyError(f"'format_version' must be one integer, got shape {version.shape} of {version.dtype}", where=where)
    _check_version(version.item(), "format_version", where)
    names = arrays["keypoint_names"]
    if names.dtype.kind != "U" or names.ndim != 1:
        raise BundleBodyError(f"'keypoint_names' must be a list of strings, got shape {names.shape} of {names.dtype}", where=where)
    _check_names(names.tolist(), where)
    image_size = arrays["image_size"]
    fps = arrays["fps"]
    if fps.size > 1:
        raise BundleBodyError(f"'fps' must be one number or empty, got shape {fps.shape}", where=where)
    return KeypointSequence(
        keypoints=arrays["keypoints"],
        scores=arrays["scores"],
        people=arrays["people"],
        image_size=None if image_size.size == 0 else image_size,
        fps=None if fps.size == 0 else fps.reshape(()).item(),
        source=where,
    )


def _shortest_floats(a: np.ndarray) -> list:
    """float32 array -> nested Python floats that print with the fewest digits and read back exactly."""
    return np.asarray(a, dtype=np.float32).astype(str).astype(np.float64).tolist()


def write_keypoints_json(path: str | os.PathLike[str], seq: KeypointSequence) -> Path:
    """Write ``seq`` atomically as bundlebody's JSON format (version 1); returns the path.

    Only real people are written (no padding); numbers are the shortest decimals that read back to the
    same float32 values, so a JSON round trip is exact.
    """
    keypoints = _shortest_floats(seq.keypoints)
    scores = _shortest_floats(seq.scores)
    frames = [
        {"people": [{"keypoints": keypoints[t][j], "score": scores[t][j]} for j in range(int(seq.people[t]))]}
        for t in range(seq.num_frames)
    ]
    doc = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "keypoint_names": list(COCO17_NAMES),
        "fps": seq.fps,
        "image_size": None if seq.image_size is None else [int(v) for v in seq.image_size],
        "frames": frames,
    }
    return atomic_write_json(path, doc)


def read_keypoints_json(path: str | os.PathLike[str]) -> KeypointSequence:
    """Read a file written by :func:`write_keypoints_json` (checks format, version and keypoint names).

    A person's ``"score"`` may be omitted (the mean confidence of its keypoints is used) and keypoint
    values may be ``null`` (missing).
    """
    path = Path(path)
    return _own_json_from_data(_load_json(path), path)


def _own_json_from_data(data: Any, path: Path) -> KeypointSequence:
    where = str(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise BundleBodyError(f'not a bundlebody keypoint file (expected "format": "{FORMAT_NAME}")', where=where)
    if "version" not in data:
        raise BundleBodyError("missing 'version'", where=where)
    _check_version(data["version"], "version", where)
    names = data.get("keypoint_names")
    if not isinstance(names, list):
        raise BundleBodyError(f"'keypoint_names' must be a list of names, got {_json_type(names)}", where=where)
    _check_names(names, where)
    fps = data.get("fps")
    if fps is not None and not _is_number(fps):
        raise BundleBodyError(f"'fps' must be a number or null, got {fps!r}", where=where)
    image_size = data.get("image_size")
    if image_size is not None and not (
        isinstance(image_size, list) and len(image_size) == 2 and all(_is_number(v) for v in image_size)
    ):
        raise BundleBodyError(f"'image_size' must be [width, height] or null, got {image_size!r}", where=where)
    frames_data = data.get("frames")
    if not isinstance(frames_data, list):
        raise BundleBodyError(f"'frames' must be a list, got {_json_type(frames_data)}", where=where)

    frames: list[list[tuple[np.ndarray, float]]] = []
    for t, frame in enumerate(frames_data):
        if not isinstance(frame, dict) or not isinstance(frame.get("people"), list):
            raise BundleBodyError(f"frame {t} must be an object with a 'people' list", where=where)
        people = []
        for j, person in enumerate(frame["people"]):
            what = f"frame {t}, person {j}"
            if not isinstance(person, dict):
                raise BundleBodyError(f"{what} must be an object, got {_json_type(person)}", where=where)
            rows = person.get("keypoints")
            if not isinstance(rows, list) or len(rows) != NUM_KEYPOINTS:
                got = f"{len(rows)} entries" if isinstance(rows, list) else _json_type(rows)
                raise BundleBodyError(
                    f"{what}: 'keypoints' must be {NUM_KEYPOINTS} [x, y, c] triples, got {got}", where=where
                )
            kp = np.zeros((NUM_KEYPOINTS, 3), dtype=np.float64)
            for k, row in enumerate(rows):
                values = _numbers(row, f"{what}: 'keypoints'[{k}]", where)
                if values.size != 3:
                    raise BundleBodyError(
                        f"{what}: 'keypoints'[{k}] ({COCO17_NAMES[k]}) has {values.size} numbers, expected 3",
                        where=where,
                    )
                kp[k] = values
            people.append((_compact(kp), _score(person.get("score"), kp, f"{what}: 'score'", where)))
        frames.append(people)
    return KeypointSequence.from_frames(frames, image_size=image_size, fps=fps, source=where)


# --------------------------------------------------------------------------------------------------
# Dispatch


def _unsupported(where: str, what: str) -> BundleBodyError:
    listing = "; ".join(SUPPORTED_FORMATS)
    return BundleBodyError(f"{what}. Supported keypoint inputs: {listing}", where=where)


def read_keypoints(path: str | os.PathLike[str]) -> KeypointSequence:
    """Read 2D keypoints from any supported input, chosen by the path (see the module docstring).

    A folder is read as OpenPose output, a ``.npz`` as bundlebody's own file, and a ``.json`` by its
    content: a list is COCO keypoint results, an object with ``"format": "bundlebody-keypoints"`` is
    bundlebody's JSON.
    """
    path = Path(path)
    where = str(path)
    if path.is_dir():
        return read_openpose_folder(path)
    if not path.exists():
        raise BundleBodyError("no such file or folder", where=where)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return read_keypoints_npz(path)
    if suffix != ".json":
        raise _unsupported(where, f"unknown keypoint file type {suffix or '(no extension)'!r}")
    data = _load_json(path)
    if isinstance(data, list):
        return _coco_from_data(data, path, None)
    if isinstance(data, dict) and data.get("format") == FORMAT_NAME:
        return _own_json_from_data(data, path)
    if isinstance(data, dict) and "people" in data:
        raise _unsupported(
            where, "this looks like a single OpenPose frame; pass the folder holding all the *_keypoints.json files"
        )
    raise _unsupported(where, f"unrecognised JSON content ({_json_type(data)})")


def write_keypoints(path: str | os.PathLike[str], seq: KeypointSequence) -> Path:
    """Write ``seq`` as bundlebody's npz or JSON format, chosen by the suffix (``.npz`` / ``.json``)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".npz":
        return write_keypoints_npz(path, seq)
    if suffix == ".json":
        return write_keypoints_json(path, seq)
    raise BundleBodyError("keypoint files must end in .npz or .json", where=os.fspath(path))

