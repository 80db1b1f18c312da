"""Atomic file writes: a reader sees either the old file or the complete new one, never a partial file.

Every writer here serialises into a temporary file in the *same directory* as the target (so the final
rename never crosses a file system), flushes and ``fsync``s it, then ``os.replace``s it onto the target
and (best effort) ``fsync``s the directory. If anything raises before the rename -- serialisation,
a full disk, ``KeyboardInterrupt`` -- the temporary file is removed and the old target, if any, is left
untouched. Parent directories are created as needed.

:class:`ResultFolder` does the same for a whole output folder: a run writes into a fresh sibling folder
and swaps it into place at the end (an atomic exchange where the platform has one), under a lock, so a
reader sees the old result or the complete new one and two runs into one folder cannot mix.

Temporary files are named ``.<target name>.<random>.tmp`` and are created with mode ``0o666`` minus the
process umask, so the final file gets the same permissions an ordinary ``open(path, "w")`` would give.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_save_npz", "ResultFolder", "checkpoint"]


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



# ---------------------------------------------------------------------------------------------- folders

KILL_POINT_ENV = "BUNDLEBODY_PAUSE_AT"
"""Test hook: a process whose environment names a checkpoint here prints ``paused at <name>`` to stderr
and sleeps there, so a test can SIGKILL it at exactly that write step (tests/test_kill.py)."""


def checkpoint(name: str) -> None:
    """A named write step (see ``KILL_POINT_ENV``); a no-op unless a test asks to pause there."""
    if os.environ.get(KILL_POINT_ENV) == name:
        sys.stderr.write(f"paused at {name}\n")
        sys.stderr.flush()
        time.sleep(3600)


def _rename_exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), exchange) == 0:
        return True
    errno = ctypes.get_errno()
    import errno as errnos

    if errno in (errnos.EINVAL, errnos.ENOSYS, errnos.ENOTSUP, errnos.EOPNOTSUPP, errnos.EXDEV):
        return False
    raise OSError(errno, os.strerror(errno), str(b))


class ResultFolder:
    """Write a whole output folder all-or-nothing.

    ``with ResultFolder(target, own_names) as staging: ...write into staging...`` builds the result in a
    fresh hidden sibling folder ``.<name>.<random>.tmp``; on a clean exit it replaces ``target`` as a whole
    (an atomic exchange on Linux; elsewhere two renames, undone by the next run if it was interrupted) and
    removes the old result. If the block raises (or the process dies) ``target`` is untouched. Files of an
    earlier result never survive beside the new ones.

    ``target`` must be new, empty, or hold only names in ``own_names`` (what this kind of result writes;
    ``nested`` maps a folder name in it to the names its subfolders may hold): a folder holding anything
    else is refused (a one-line :class:`BundleBodyError`) rather than deleted. A lock (``fcntl.flock`` on
    the sibling ``.<name>.lock``, released by the kernel when the process dies) makes a second run into the
    same folder fail at once with an error naming it. Every error names the folder.
    """

    def __init__(self, target: str | os.PathLike[str], own_names: set[str], nested: dict[str, set[str]] | None = None,
                 option: str = "--out") -> None:  # fmt: skip
        self.target = Path(os.path.abspath(os.fspath(target)))
        self.own_names, self.nested, self.option = set(own_names), dict(nested or {}), option
        self.staging: Path | None = None
        self._lock_fd: int | None = None

    def _error(self, message: str):
        from bundlebody.errors import BundleBodyError

        return BundleBodyError(message, where=f"{self.option} {self.target}")

    def _check_target(self) -> None:
        target = self.target
        for parent in target.parents:
            if parent.exists() and not parent.is_dir():
                raise self._error(f"{parent} is a file, not a folder")
        if target.exists() or target.is_symlink():
            if target.is_symlink() or not target.is_dir():
                raise self._error("exists and is not a folder")
            entries = sorted(p.name for p in target.iterdir())
            foreign = [n for n in entries if n not in self.own_names]
            for name, allowed in self.nested.items():
                sub = target / name
                if sub.is_dir():
                    for child in sorted(sub.iterdir()):
                        if not child.is_dir() or child.is_symlink():  # the nested folder holds folders only (one per item)
                            foreign.append(f"{name}/{child.name}")
                            continue
                        foreign += [f"{name}/{child.name}/{c.name}" for c in sorted(child.iterdir()) if c.name not in allowed]
            if foreign:
                raise self._error(
                    f"holds files this command did not write ({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); "
                    "the folder is replaced as a whole, so choose a new or empty folder"
                )

    def _lock(self) -> None:
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(parent / f".{self.target.name}.lock", os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as error:
            raise self._error(f"cannot write there ({error.strerror or error})") from None
        try:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - no fcntl (Windows): no lock
            pass
        except OSError:
            os.close(fd)
            raise self._error("another bundlebody run is writing this folder (its lock is held); wait for it or choose another --out") from None
        self._lock_fd = fd

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def _siblings(self, kind: str) -> list[Path]:
        prefix = f".{self.target.name}."
        return [p for p in self.target.parent.glob(f"{glob_escape(prefix)}*.{kind}") if p.is_dir()]

    def _recover(self) -> None:
        """Under the lock: undo an interrupted two-rename swap, and delete temporary folders of dead runs."""
        old = self._siblings("old")
        if old and not self.target.exists():
            os.rename(old[0], self.target)
            old = old[1:]
        for stale in old + self._siblings("tmp"):
            shutil.rmtree(stale, ignore_errors=True)

    def __enter__(self) -> Path:
        self._check_target()
        self._lock()
        try:
            self._recover()
            self._check_target()  # again, under the lock
            self.staging = self.target.with_name(f".{self.target.name}.{secrets.token_hex(6)}.tmp")
            os.mkdir(self.staging)
        except BaseException as error:
            self._unlock()
            if isinstance(error, OSError):
                raise self._error(f"cannot write there ({error.strerror or error})") from None
            raise
        return self.staging

    def __exit__(self, exc_type, exc, tb) -> None:
        staging = self.staging
        assert staging is not None
        try:
            if exc_type is not None:
                shutil.rmtree(staging, ignore_errors=True)
                return
            checkpoint("folder-staged")
            self._commit(staging)
        finally:
            self._unlock()

    def _commit(self, staging: Path) -> None:
        target = self.target
        _fsync_dir(staging)
        if not target.exists():
            os.rename(staging, target)
        elif not any(target.iterdir()):
            os.rename(staging, target)  # POSIX rename replaces an empty folder
        elif _rename_exchange(staging, target):
            checkpoint("folder-swapped")
            shutil.rmtree(staging, ignore_errors=True)  # now holds the old result
        else:
            old = target.with_name(f".{target.name}.{secrets.token_hex(6)}.old")
            os.rename(target, old)
            checkpoint("folder-half-swapped")
            os.rename(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        _fsync_dir(target.parent)


def glob_escape(text: str) -> str:
    """``text`` with glob metacharacters escaped (for a folder name used as a pattern)."""
    import glob

    return glob.escape(text)
