"""The engine's inputs: video files, keypoint files, folders searched recursively, and manifests.

A **manifest** is a text file (``.txt``, ``.lst``, ``.manifest``) with one path per line (relative paths are
relative to the manifest's folder; ``#`` starts a comment). In a **folder**, every video (by extension), every
``.json`` / ``.npz`` keypoint file and every OpenPose folder (a folder holding ``*_keypoints.json`` files) is an
input; hidden files and folders are skipped. Each input is identified by its **fingerprint** (BLAKE2b of its
bytes; of its JSON files' names and bytes for an OpenPose folder), so a moved or renamed file is the same
input, and an edited one is a new input.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

from bundlebody.errors import BundleBodyError

VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".ogv"})
KEYPOINT_SUFFIXES = frozenset({".json", ".npz"})
MANIFEST_SUFFIXES = frozenset({".txt", ".lst", ".manifest"})
MAX_INPUTS = 10_000_000
"""Most inputs one build takes (a bound on the driver's memory: each input costs a few hundred bytes)."""


@dataclass(frozen=True)
class Input:
    """One video or keypoint input. ``kind``: ``"video"`` or ``"keypoints"``; ``fingerprint``: hex BLAKE2b."""

    path: Path
    kind: str
    fingerprint: str

    @property
    def name(self) -> str:
        """A readable id: the file's stem (letters, digits, ``-_.`` only) and 12 hex digits of its fingerprint."""
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.path.stem if self.path.suffix else self.path.name)[:40] or "input"
        return f"{stem}-{self.fingerprint[:12]}"


@dataclass(frozen=True)
class Clip:
    """A part of an input: frames ``start <= i < stop`` (``stop`` None: to the end). ``index``: its number."""

    input: Input
    index: int = 0
    start: int = 0
    stop: int | None = None

    @property
    def video_id(self) -> str:
        """The clip's id in the dataset (``clips.parquet``'s ``video_id``)."""
        return self.input.name if self.stop is None and self.start == 0 else f"{self.input.name}-c{self.index:04d}"


def _is_openpose_folder(path: Path) -> bool:
    try:
        return any(entry.name.endswith("_keypoints.json") for entry in os.scandir(path) if entry.is_file())
    except OSError:
        return False


def _kind(path: Path) -> str | None:
    if path.is_dir():
        return "keypoints" if _is_openpose_folder(path) else None
    suffix = path.suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        return "video"
    if suffix in KEYPOINT_SUFFIXES:
        return "keypoints"
    return None


def _walk(folder: Path) -> list[Path]:
    """Every input below ``folder``, sorted; an OpenPose folder is one input (not searched further)."""
    found: list[Path] = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        root_path = Path(root)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        keep = []
        for d in dirs:
            if _is_openpose_folder(root_path / d):
                found.append(root_path / d)
            else:
                keep.append(d)
        dirs[:] = keep
        for name in sorted(files):
            if not name.startswith(".") and Path(name).suffix.lower() in VIDEO_SUFFIXES | KEYPOINT_SUFFIXES:
                found.append(root_path / name)
        if len(found) > MAX_INPUTS:
            raise BundleBodyError(f"more than {MAX_INPUTS} inputs", where=str(folder))
    return sorted(found)


def _manifest(path: Path) -> list[Path]:
    if path.stat().st_size > 1 << 30:
        raise BundleBodyError("a manifest larger than 1 GiB", where=str(path))
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise BundleBodyError(f"cannot read the manifest: {error}", where=str(path)) from None
    out = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        entry = Path(line).expanduser()
        out.append(entry if entry.is_absolute() else path.parent / entry)
    return out


def discover(paths: list[Path]) -> list[Path]:
    """Expand files, folders and manifests into input paths (sorted within each folder, duplicates dropped)."""
    out: list[Path] = []
    seen: set[str] = set()

    def add(path: Path, where: str) -> None:
        if not path.exists():
            raise BundleBodyError("no such file or folder", where=where)
        if path.is_dir() and not _is_openpose_folder(path):
            candidates = _walk(path)
        elif path.is_file() and path.suffix.lower() in MANIFEST_SUFFIXES:
            for entry in _manifest(path):
                add(entry, f"{path}: {entry}")
            return
        elif _kind(path) is None:
            raise BundleBodyError("not a video, keypoint file, OpenPose folder, folder or manifest", where=where)
        else:
            candidates = [path]
        for candidate in candidates:
            key = os.path.realpath(candidate)
            if key not in seen:
                seen.add(key)
                out.append(candidate)

    for path in paths:
        add(Path(path), str(path))
    return out


def fingerprint(path: Path) -> str:
    """Hex BLAKE2b-128 of a file's bytes, or of an OpenPose folder's JSON file names and bytes.

    Only regular files are read (a FIFO or device named as an input would block or never end).
    """
    digest = hashlib.blake2b(digest_size=16)
    files = sorted(p for p in path.iterdir() if p.name.endswith(".json")) if path.is_dir() else [path]
    for file in files:
        mode = os.stat(file).st_mode
        if not stat.S_ISREG(mode):
            raise BundleBodyError("not a regular file", where=str(file))
        if path.is_dir():
            digest.update(file.name.encode() + b"\0")
        with open(file, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


def make_input(path: Path) -> Input:
    """The :class:`Input` of a discovered path (raises ``BundleBodyError`` when it cannot be read)."""
    kind = _kind(path)
    if kind is None:
        raise BundleBodyError("not a video or keypoint input", where=str(path))
    try:
        return Input(path=path, kind=kind, fingerprint=fingerprint(path))
    except OSError as error:
        raise BundleBodyError(f"cannot read: {error.strerror or error}", where=str(path)) from None


def split_clips(item: Input, frames: int | None, fps: float | None, clip_seconds: float | None) -> list[Clip]:
    """The clips of an input of ``frames`` frames at ``fps``: the whole input without ``clip_seconds`` (or
    when its length or rate is unknown), else consecutive clips of ``round(clip_seconds * fps)`` frames
    (the last one shorter; a last piece under half a clip is merged into the one before)."""
    if clip_seconds is None or not frames or not fps:
        return [Clip(item)]
    size = max(1, int(round(clip_seconds * fps)))
    if frames <= size:
        return [Clip(item)]
    starts = list(range(0, frames, size))
    if len(starts) > 1 and frames - starts[-1] < size / 2:
        starts.pop()
    stops = starts[1:] + [frames]
    return [Clip(item, k, start, stop) for k, (start, stop) in enumerate(zip(starts, stops))]


__all__ = ["Clip", "Input", "discover", "fingerprint", "make_input", "split_clips"]
