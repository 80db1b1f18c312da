"""Atomic file writes: a reader sees either the old file or the complete new one, never a partial file.

Every writer here serialises into a temporary file in the *same directory* as the target (so the final
rename never crosses a file system), flushes and ``fsync``s it, then ``os.replace``s it onto the target
and (best effort) ``fsync``s the directory. If anything raises before the rename -- serialisation,
a full disk, ``KeyboardInterrupt`` -- the temporary file is removed and the old target, if any, is left
untouched. Parent directories are created as needed.

Temporary files are named ``.<target name>.<random>.tmp`` and are created with mode ``0o666`` minus the
process umask, so the final file gets the same permissions an ordinary ``open(path, "w")`` would give.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_save_npz"]


def _open_temp(target: Path) -> tuple[Path, BinaryIO]:
    """Create and open a fresh temporary file next to ``target`` (exclusive create, umask honoured)."""
    for _ in range(100):
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        return tmp, os.fdopen(fd, "wb")
    raise FileExistsError(f"could not create a temporary file next to {target}")  # pragma: no cover


def _fsync_dir(directory: Path) -> None:
    """Make the rename durable where the platform allows it (a no-op where it does not)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows cannot open directories
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _atomic_write(path: str | os.PathLike[str], write: Callable[[BinaryIO], None]) -> Path:
    """Run ``write(file)`` on a temporary file and move it onto ``path`` only if it returns."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp, f = _open_temp(target)
    try:
        with f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(target.parent)
    return target


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes | bytearray | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    return _atomic_write(path, lambda f: f.write(data))  # type: ignore[arg-type]


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation); returns the path."""
    if not isinstance(text, str):
        raise TypeError(f"atomic_write_text needs a str, got {type(text).__name__}")
    return atomic_write_bytes(path, text.encode(encoding))


def _json_default(obj: Any) -> Any:
    """Let numpy scalars and arrays through ``json`` (as Python numbers and nested lists)."""
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as UTF-8 JSON (indent 2, keys in insertion order, trailing newline) atomically.

    The whole document is serialised before the file system is touched. It is strict JSON: NaN and
    infinities raise ``ValueError`` (write ``None`` instead). numpy scalars/arrays and paths are accepted.
    """
    text = json.dumps(obj, indent=2, sort_keys=False, ensure_ascii=False, allow_nan=False, default=_json_default)
    return atomic_write_text(path, text + "\n")


def atomic_save_npz(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """``np.savez_compressed(path, **arrays)`` atomically, to exactly ``path`` (no ``.npz`` is appended).

    Object arrays are refused (``allow_pickle=False``), so every file written here loads with
    ``np.load(path, allow_pickle=False)``.
    """

    def write(f: BinaryIO) -> None:
        # A file object (not a name) stops numpy from appending ".npz" to the temporary name.
        np.savez_compressed(f, allow_pickle=False, **arrays)

    return _atomic_write(path, write)

