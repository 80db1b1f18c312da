"""The BlazePose model files: where they come from, where they are kept, how they are checked.

The two TFLite files (Apache-2.0, by Google) are taken, unchanged, from the **mediapipe 0.10.21
wheel on PyPI** -- the last release that bundles them -- and never from a model hub:

* ``mediapipe/modules/pose_detection/pose_detection.tflite`` (2,959,046 bytes): the person detector;
* ``mediapipe/modules/pose_landmark/pose_landmark_full.tflite`` (6,440,512 bytes): the 39-landmark model.

On first use :func:`blazepose_model_files` runs ``python -m pip download --no-deps mediapipe==0.10.21``
(one fixed wheel, ``cp311 manylinux_2_28_x86_64``, 35.6 MB, whatever the local platform: the model files
are the same in every wheel) into a temporary folder, extracts the two files into
``<cache>/models/mediapipe-0.10.21/`` (``<cache>`` is :func:`bundlebody.config.cache_root`,
``$BUNDLEBODY_CACHE_DIR`` or ``~/.cache/bundlebody``), checks their size and SHA-256 and deletes the wheel.
mediapipe itself is never installed (it needs numpy < 2).

Where the machine cannot run pip, either

* set ``BUNDLEBODY_MEDIAPIPE_WHEEL`` to a downloaded ``mediapipe-0.10.21-*.whl`` file, or
* set ``BUNDLEBODY_BLAZEPOSE_DIR`` to a folder holding the two ``.tflite`` files

(both are checked the same way). Every failure is a :class:`~bundlebody.errors.BundleBodyError` that
says what to do.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from bundlebody.config import cache_root
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import atomic_write_bytes

__all__ = [
    "MEDIAPIPE_VERSION",
    "ModelFile",
    "POSE_DETECTION",
    "POSE_LANDMARK_FULL",
    "blazepose_model_files",
    "blazepose_models_ready",
    "models_dir",
]

MEDIAPIPE_VERSION = "0.10.21"
"""The mediapipe release whose wheel the model files come from."""
_WHEEL_TAGS = ("--platform", "manylinux_2_28_x86_64", "--python-version", "3.11", "--implementation", "cp", "--abi", "cp311")
_PIP_TIMEOUT_S = 900


@dataclass(frozen=True)
class ModelFile:
    """One model file: its name in the cache, its path inside the wheel, its size and SHA-256."""

    name: str
    member: str
    size: int
    sha256: str


POSE_DETECTION = ModelFile(
    "pose_detection.tflite",
    "mediapipe/modules/pose_detection/pose_detection.tflite",
    2_959_046,
    "9ba9dd3d42efaaba86b4ff0122b06f29c4122e756b329d89dca1e297fd8f866c",
)
POSE_LANDMARK_FULL = ModelFile(
    "pose_landmark_full.tflite",
    "mediapipe/modules/pose_landmark/pose_landmark_full.tflite",
    6_440_512,
    "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f",
)
_FILES = {"detector": POSE_DETECTION, "landmarks": POSE_LANDMARK_FULL}


def models_dir() -> Path:
    """The cache folder of the BlazePose files (not created here)."""
    return cache_root() / "models" / f"mediapipe-{MEDIAPIPE_VERSION}"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_ok(path: Path, spec: ModelFile) -> bool:
    try:
        if path.stat().st_size != spec.size:
            return False
        return _sha256(path.read_bytes()) == spec.sha256
    except OSError:
        return False


def _check_bytes(data: bytes, spec: ModelFile, where: str) -> None:
    if len(data) != spec.size or _sha256(data) != spec.sha256:
        raise BundleBodyError(
            f"{spec.member} has {len(data)} bytes / sha256 {_sha256(data)[:16]}..., expected {spec.size} bytes / "
            f"sha256 {spec.sha256[:16]}... (not the mediapipe {MEDIAPIPE_VERSION} wheel, or a damaged download)",
            where=where,
        )


def blazepose_models_ready() -> bool:
    """True when both files are in the cache (or in ``$BUNDLEBODY_BLAZEPOSE_DIR``) and check out."""
    folder = Path(os.environ["BUNDLEBODY_BLAZEPOSE_DIR"]) if os.environ.get("BUNDLEBODY_BLAZEPOSE_DIR") else models_dir()
    return all(_file_ok(folder / spec.name, spec) for spec in _FILES.values())


def _extract(wheel: Path, target: Path) -> None:
    where = str(wheel)
    try:
        with zipfile.ZipFile(wheel) as z:
            blobs = {}
            for spec in _FILES.values():
                try:
                    blobs[spec.name] = z.read(spec.member)
                except KeyError:
                    raise BundleBodyError(f"the wheel has no {spec.member}", where=where) from None
    except (zipfile.BadZipFile, OSError) as e:
        raise BundleBodyError(f"not a readable wheel (zip) file: {e}", where=where) from None
    for spec in _FILES.values():
        _check_bytes(blobs[spec.name], spec, where)
    target.mkdir(parents=True, exist_ok=True)
    for spec in _FILES.values():
        atomic_write_bytes(target / spec.name, blobs[spec.name])


def _pip_download(folder: Path, quiet: bool) -> Path:
    command = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", *_WHEEL_TAGS,
               "--disable-pip-version-check", "-d", str(folder), f"mediapipe=={MEDIAPIPE_VERSION}"]  # fmt: skip
    if not quiet:
        sys.stderr.write(
            f"downloading the BlazePose model files once (mediapipe {MEDIAPIPE_VERSION} wheel from PyPI, 36 MB)...\n"
        )
    how = (
        f"Fix: download the wheel yourself (pip download --no-deps mediapipe=={MEDIAPIPE_VERSION}) and set "
        "BUNDLEBODY_MEDIAPIPE_WHEEL=<the .whl>, or set BUNDLEBODY_BLAZEPOSE_DIR to a folder with "
        f"{POSE_DETECTION.name} and {POSE_LANDMARK_FULL.name}"
    )
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=_PIP_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise BundleBodyError(f"could not run pip download: {e}. {how}", where="BlazePose model files") from None
    wheels = sorted(folder.glob(f"mediapipe-{MEDIAPIPE_VERSION}-*.whl"))
    if done.returncode != 0 or not wheels:
        tail = " ".join((done.stderr or done.stdout or "").strip().splitlines()[-3:])
        raise BundleBodyError(
            f"`pip download mediapipe=={MEDIAPIPE_VERSION}` failed (exit {done.returncode}): {tail}. {how}",
            where="BlazePose model files",
        )
    return wheels[0]


def blazepose_model_files(*, download: bool = True, quiet: bool = False) -> dict[str, Path]:
    """Paths of the checked BlazePose files: ``{"detector": ..., "landmarks": ...}``.

    Looks in ``$BUNDLEBODY_BLAZEPOSE_DIR`` (if set: only there), else in the cache; fills the cache
    from ``$BUNDLEBODY_MEDIAPIPE_WHEEL`` or, with ``download=True``, from ``pip download``.

    Raises:
        BundleBodyError: files missing or wrong, the download failed, or ``download=False`` and the
            cache is empty -- the message says how to fix it.
    """
    override = os.environ.get("BUNDLEBODY_BLAZEPOSE_DIR")
    if override:
        folder = Path(override)
        for spec in _FILES.values():
            path = folder / spec.name
            if not path.is_file():
                raise BundleBodyError(f"missing {spec.name} (set by BUNDLEBODY_BLAZEPOSE_DIR)", where=str(folder))
            _check_bytes(path.read_bytes(), spec, str(path))
        return {key: folder / spec.name for key, spec in _FILES.items()}

    folder = models_dir()
    paths = {key: folder / spec.name for key, spec in _FILES.items()}
    if all(_file_ok(paths[key], spec) for key, spec in _FILES.items()):
        return paths
    wheel_env = os.environ.get("BUNDLEBODY_MEDIAPIPE_WHEEL")
    if wheel_env:
        wheel = Path(wheel_env)
        if not wheel.is_file():
            raise BundleBodyError("no such wheel file (set by BUNDLEBODY_MEDIAPIPE_WHEEL)", where=str(wheel))
        _extract(wheel, folder)
        return paths
    if not download:
        raise BundleBodyError(
            f"the BlazePose model files are not in the cache yet; they are fetched once from the mediapipe "
            f"{MEDIAPIPE_VERSION} wheel on PyPI on first use (allow the download), or set BUNDLEBODY_MEDIAPIPE_WHEEL",
            where=str(folder),
        )
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".mediapipe-wheel-", dir=folder.parent))
    try:
        _extract(_pip_download(tmp, quiet), folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return paths
