"""Reading ``.npz`` files from users without trusting them: bounded memory, no pickles, one kind of error.

``np.load`` trusts a file's own sizes: a zip member that declares gigabytes (a "zip bomb" of a few MB), or a
4 KB ``.npy`` header that declares a 570 GiB array, is allocated before anything checks it, and a text file
named ``.npz`` is reported as "pickled data". :func:`read_npz` checks everything it can *before* it allocates:

* the path is a regular file (a folder, a FIFO, ``/dev/zero`` are refused by ``os.stat`` before opening);
* the file is a zip archive (its end-of-central-directory record) with at most ``MAX_MEMBERS`` members and
  a central directory of at most ``MAX_DIRECTORY_BYTES``;
* each member read is stored or deflated (not encrypted), and its declared uncompressed size is at most
  ``max_member_bytes`` (zipfile never inflates past the declared size, so this bounds the memory);
* each ``.npy`` header is version 1 or 2, its dtype is a plain numeric / bool / unicode type (never
  ``object``: nothing is unpickled), and its ``shape x itemsize`` fits in the member; the caller's
  ``check(key, shape, dtype)`` runs on the header, before the data is read.

Every failure raises :class:`~bundlebody.errors.BundleBodyError` naming the file (and the key).
"""

from __future__ import annotations

import math
import os
import stat
import struct
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from bundlebody.errors import BundleBodyError

__all__ = ["MAX_MEMBERS", "MAX_DIRECTORY_BYTES", "check_regular_file", "read_npz"]

MAX_MEMBERS = 256
"""At most this many members in an npz (bundlebody's own files have fewer than 64)."""
MAX_DIRECTORY_BYTES = 1 << 20
"""At most 1 MiB of zip central directory (about 10,000 members' worth)."""
_CHUNK_BYTES = 1 << 24
_NPY_MAGIC = b"\x93NUMPY"
_EOCD = b"PK\x05\x06"
_EOCD64_LOCATOR = b"PK\x06\x07"
_EOCD64 = b"PK\x06\x06"

HeaderCheck = Callable[[str, tuple, np.dtype], None]


def check_regular_file(path: str | os.PathLike[str], what: str = "file") -> os.stat_result:
    """``os.stat`` the path (following links) and refuse anything but a regular file, before it is opened.

    A FIFO would block ``open`` forever and ``/dev/zero`` would be read without end, so this runs first.
    """
    where = os.fspath(path)
    try:
        info = os.stat(where)
    except FileNotFoundError:
        raise BundleBodyError(f"{what} not found", where=where) from None
    except OSError as error:
        raise BundleBodyError(f"cannot read the {what}: {error.strerror or error}", where=where) from None
    if stat.S_ISDIR(info.st_mode):
        raise BundleBodyError(f"is a folder, expected a {what}", where=where)
    if not stat.S_ISREG(info.st_mode):
        kind = (
            "a FIFO (named pipe)" if stat.S_ISFIFO(info.st_mode)
            else "a device" if stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode)
            else "a socket" if stat.S_ISSOCK(info.st_mode)
            else "not a regular file"
        )  # fmt: skip
        raise BundleBodyError(f"is {kind}, expected a regular {what}", where=where)
    return info


def _zip_directory(path: Path, size: int) -> tuple[int, int]:
    """(members, central directory bytes) from the end-of-central-directory record, or a BundleBodyError."""
    where = str(path)
    tail_size = min(size, 22 + 65535)
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(size - tail_size)
        tail = f.read(tail_size)
        at = tail.rfind(_EOCD)
        if at < 0 or len(tail) - at < 22:
            if head.startswith(_NPY_MAGIC):
                raise BundleBodyError("is a single .npy array, not an .npz archive", where=where)
            raise BundleBodyError("not an .npz file (not a zip archive)", where=where)
        _, _, _, _, members, directory, _, _ = struct.unpack("<4s4H2LH", tail[at : at + 22])
        if members == 0xFFFF or directory == 0xFFFFFFFF:  # zip64: the real counts are in the zip64 record
            locator_at = size - tail_size + at - 20
            if locator_at < 0:
                raise BundleBodyError("not a readable .npz file (broken zip64 directory)", where=where)
            f.seek(locator_at)
            locator = f.read(20)
            if len(locator) != 20 or locator[:4] != _EOCD64_LOCATOR:
                raise BundleBodyError("not a readable .npz file (broken zip64 directory)", where=where)
            (offset,) = struct.unpack("<Q", locator[8:16])
            if offset > size - 56:
                raise BundleBodyError("not a readable .npz file (broken zip64 directory)", where=where)
            f.seek(offset)
            record = f.read(56)
            if len(record) != 56 or record[:4] != _EOCD64:
                raise BundleBodyError("not a readable .npz file (broken zip64 directory)", where=where)
            members, directory = struct.unpack("<QQ", record[32:48])
    return int(members), int(directory)


MAX_EMPTY_OUTER = 2**20
"""An empty member's non-zero dimensions may multiply to at most this (found by the reader fuzz)."""


def _read_header(member, where: str, key: str) -> tuple[tuple, bool, np.dtype]:
    try:
        version = np.lib.format.read_magic(member)
    except Exception:  # noqa: BLE001 - numpy's parser of untrusted bytes: any failure means "not an array"
        raise BundleBodyError(f"{key!r} is not a numpy array (.npy) member", where=where) from None
    try:
        with warnings.catch_warnings():  # numpy's literal_eval of a mangled header warns about escapes
            warnings.simplefilter("ignore")
            shape, fortran, dtype = _header(member, version, where, key)
    except BundleBodyError:
        raise
    except Exception as error:  # noqa: BLE001 - ValueError, SyntaxError, tokenize errors... from numpy's parser
        raise BundleBodyError(f"{key!r} has a broken .npy header ({type(error).__name__})", where=where) from None
    if not isinstance(shape, tuple) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise BundleBodyError(f"{key!r} has a broken .npy header (shape {shape!r})", where=where)
    if math.prod(n for n in shape if n) > MAX_EMPTY_OUTER and 0 in shape:
        # No data, yet printing or iterating it walks every outer index: (10^8, 1000, 17, 0).tolist() took 24 GB.
        raise BundleBodyError(f"{key!r} is an empty array of shape {shape}", where=where)
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise BundleBodyError(f"{key!r} holds Python objects; only numeric and text arrays are read", where=where)
    if dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in "biufcUS" or dtype.itemsize == 0:
        raise BundleBodyError(f"{key!r} has an unsupported dtype {dtype}", where=where)
    return shape, bool(fortran), dtype


def _header(member, version, where: str, key: str):
    """numpy's own parser of a version 1 or 2 header (a Python-literal dict, read with ``literal_eval``)."""
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(member, max_header_size=10000)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(member, max_header_size=10000)
    raise BundleBodyError(f"{key!r}: unsupported .npy version {version}", where=where)


def read_npz(
    path: str | os.PathLike[str],
    keys: Iterable[str],
    *,
    optional: Iterable[str] = (),
    max_member_bytes: int,
    check: HeaderCheck | None = None,
    what: str = "file",
    every_member: bool = False,
    max_total_bytes: int | None = None,
) -> dict[str, np.ndarray]:
    """Read the arrays ``keys`` (all required) and ``optional`` (when present) from an npz, safely.

    ``check(key, shape, dtype)`` may raise BundleBodyError on a header, before its data is read.
    ``every_member``: also read every other ``.npy`` member (a format with open-ended keys); ``max_total_bytes``:
    refuse an archive whose members to be read declare more than this in all, before any is read.
    Returns writable arrays. Raises BundleBodyError naming the file for every problem (see module docstring).
    """
    path = Path(path)
    where = str(path)
    info = check_regular_file(path, what)
    if info.st_size < 22:
        raise BundleBodyError("not an .npz file (too short to be a zip archive)", where=where)
    try:
        members, directory = _zip_directory(path, info.st_size)
    except OSError as error:
        raise BundleBodyError(f"cannot read the {what}: {error.strerror or error}", where=where) from None
    if members > MAX_MEMBERS or directory > MAX_DIRECTORY_BYTES:
        raise BundleBodyError(
            f"the archive lists {members} members in a {directory}-byte directory "
            f"(at most {MAX_MEMBERS} members and {MAX_DIRECTORY_BYTES} bytes are read)",
            where=where,
        )
    wanted = [(k, True) for k in keys] + [(k, False) for k in optional]
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            missing = [k for k, required in wanted if required and f"{k}.npy" not in names]
            if missing:
                raise BundleBodyError(f"not a {what}: missing {', '.join(map(repr, missing))}", where=where)
            if every_member:
                listed = {k for k, _ in wanted}
                wanted += [(n[:-4], False) for n in sorted(names) if n.endswith(".npy") and n[:-4] not in listed]
            if max_total_bytes is not None:
                total = sum(archive.getinfo(f"{k}.npy").file_size for k, _ in wanted if f"{k}.npy" in names)
                if total > max_total_bytes:
                    raise BundleBodyError(f"the {what}'s arrays declare {total:,} bytes in all, more than the "
                                          f"{max_total_bytes:,} bytes bundlebody reads", where=where)  # fmt: skip
            for key, _ in wanted:
                name = f"{key}.npy"
                if name not in names:
                    continue
                out[key] = _read_member(archive, archive.getinfo(name), key, where, max_member_bytes, check)
    except BundleBodyError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, zlib.error, struct.error, NotImplementedError,
            RuntimeError, ValueError, OverflowError, UnicodeDecodeError) as error:  # fmt: skip
        raise BundleBodyError(f"not a readable .npz file ({type(error).__name__}: {error})", where=where) from None
    except OSError as error:
        raise BundleBodyError(f"cannot read the {what}: {error.strerror or error}", where=where) from None
    return out


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, key: str, where: str, limit: int, check) -> np.ndarray:
    if info.flag_bits & 0x1:
        raise BundleBodyError(f"{key!r} is encrypted", where=where)
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise BundleBodyError(f"{key!r} uses an unsupported zip compression ({info.compress_type})", where=where)
    if info.file_size > limit:
        raise BundleBodyError(
            f"{key!r} declares {info.file_size:,} bytes uncompressed, more than the {limit:,}-byte limit "
            "(a damaged file, or far more data than bundlebody reads)",
            where=where,
        )
    with archive.open(info) as member:
        shape, fortran, dtype = _read_header(member, where, key)
        if check is not None:
            check(key, shape, dtype)
        count = math.prod(shape)
        nbytes = count * dtype.itemsize
        header_bytes = member.tell()
        if header_bytes + nbytes > info.file_size:
            raise BundleBodyError(
                f"{key!r} declares shape {shape} of {dtype} ({nbytes:,} bytes) but the member holds "
                f"{max(info.file_size - header_bytes, 0):,} bytes",
                where=where,
            )
        array = np.empty(count, dtype=dtype)
        if nbytes:
            raw = array.view(np.uint8)  # filled in slices: never a second copy of a large array in memory
            done = 0
            while done < nbytes:
                chunk = member.read(min(_CHUNK_BYTES, nbytes - done))
                if not chunk:
                    raise BundleBodyError(f"{key!r} is truncated ({done:,} of {nbytes:,} bytes)", where=where)
                raw[done : done + len(chunk)] = np.frombuffer(chunk, dtype=np.uint8)
                done += len(chunk)
    if dtype.kind == "U" and count:  # numpy does not check code points; str() of one past U+10FFFF fails later
        points = array.view(np.dtype("u4").newbyteorder(dtype.byteorder))  # UCS-4, in the file's byte order
        if int(points.max(initial=0)) > 0x10FFFF:
            raise BundleBodyError(f"{key!r} holds text that is not valid Unicode", where=where)
    return array.reshape(shape, order="F" if fortran else "C")
