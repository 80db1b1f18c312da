"""Motion capture in: one ``Motion`` type (Z-up world, metres) and readers for npz, BVH and ASF/AMC.

``read_motion(path)`` picks the reader by extension. Every reader converts the files' Y-up axes to
bundlebody's Z-up world once, with ``Y_UP_TO_Z_UP`` (+90 degrees about +X), and raises a
``BundleBodyError`` naming the file (and line, for text formats) on a bad or truncated file.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from bundlebody.errors import BundleBodyError
from bundlebody.motion.asf import STD17_ASF, read_asf_amc
from bundlebody.motion.bvh import STD17_MAPS, UNITS, read_bvh
from bundlebody.motion.npz import read_npz
from bundlebody.motion.types import (
    Y_UP_TO_Z_UP,
    Motion,
    glitch_mask_from_std17,
    quat_y_up_to_z_up,
    y_up_to_z_up,
)

__all__ = [
    "Motion",
    "Y_UP_TO_Z_UP",
    "STD17_ASF",
    "STD17_MAPS",
    "UNITS",
    "find_asf",
    "glitch_mask_from_std17",
    "quat_y_up_to_z_up",
    "read_asf_amc",
    "read_bvh",
    "read_motion",
    "read_npz",
    "y_up_to_z_up",
]


def _tokens(stem: str) -> list[str]:
    return [t.lower() for t in re.split(r"[_\-. ]+", stem) if t]


def find_asf(amc_path: str | Path) -> Path:
    """The ASF skeleton of an AMC motion, from the AMC's own folder.

    A ``.asf`` with the AMC's stem wins; otherwise the ASF whose name shares the longest run of
    leading name tokens (split at ``_``/``-``) with the AMC, at least the first (the subject):
    ``07_05-walk.amc`` -> ``07-walk.asf``, ``HDM_bd_03-03_01_120.amc`` -> ``HDM_bd.asf``. A tie or no
    match raises a BundleBodyError listing the candidates (pass the ASF explicitly then).
    """
    amc_path = Path(amc_path)
    folder = amc_path.parent
    same = amc_path.with_suffix(".asf")
    if same.is_file():
        return same
    candidates = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".asf") if folder.is_dir() else []
    want = _tokens(amc_path.stem)

    def score(p: Path) -> int:
        n = 0
        for a, b in zip(want, _tokens(p.stem)):
            if a != b:
                break
            n += 1
        return n

    scored = sorted(((score(p), p) for p in candidates), key=lambda sp: -sp[0])
    if not scored or scored[0][0] == 0:
        raise BundleBodyError(
            f"no ASF skeleton found for it in {folder} (candidates: {[p.name for p in candidates]}); pass asf=",
            where=str(amc_path),
        )
    if len(scored) > 1 and scored[1][0] == scored[0][0]:
        tied = [p.name for s, p in scored if s == scored[0][0]]
        raise BundleBodyError(f"ambiguous ASF skeleton, candidates {tied}; pass asf=", where=str(amc_path))
    return scored[0][1]


def read_motion(path: str | Path, *, asf: str | Path | None = None, **kwargs: Any) -> Motion:
    """Read ``.npz`` (corpus format), ``.bvh`` or ``.amc`` (+ its ``.asf``: ``asf=`` or ``find_asf``).

    Extra keyword arguments go to the reader (``scale``, ``unit``, ``max_frames``, ...).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".npz":
        if set(kwargs) - {"max_frames"}:
            raise BundleBodyError(f"read_npz takes only max_frames, got {sorted(kwargs)}", where=str(path))
        return read_npz(path, **kwargs)
    if ext == ".bvh":
        return read_bvh(path, **kwargs)
    if ext == ".amc":
        if not path.is_file():
            raise BundleBodyError("no such file", where=str(path))
        return read_asf_amc(Path(asf) if asf is not None else find_asf(path), path, **kwargs)
    if ext == ".asf":
        raise BundleBodyError("an ASF file is a skeleton without motion; read its .amc instead", where=str(path))
    raise BundleBodyError(f"unknown motion file type {ext!r} (expected .npz, .bvh or .amc)", where=str(path))
