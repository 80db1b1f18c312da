"""Where Anny's built model data lives, and keeping only what is needed.

Anny's first build writes ~790 MB of intermediate files; afterwards only the compact model file
(``build_compact_model_data_*.safetensors``, ~51 MB) is read. bundlebody keeps its own cache folder
(``$BUNDLEBODY_CACHE_DIR``, default ``~/.cache/bundlebody``) and deletes the rest after a build.
"""

from __future__ import annotations

import os
from pathlib import Path

from bundlebody.config import cache_root

ANNY_DATA_VERSION = "v14"
_KEEP_PREFIX = "build_compact_model_data_"


def anny_cache_dir() -> Path:
    """The folder handed to Anny as its cache (Anny adds its own data-version subfolder)."""
    return Path(os.environ.get("ANNY_CACHE_DIR", cache_root() / "anny"))


def configure_anny_cache() -> Path:
    """Point Anny at our cache folder (call before building a model); returns the folder."""
    import anny.paths

    path = anny_cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    anny.paths.set_anny_cache_path(path)
    return path


def anny_cache_files() -> list[Path]:
    """Every file currently in Anny's cache folder."""
    root = anny_cache_dir()
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


def anny_cache_ready() -> bool:
    """True when the compact model file exists, i.e. building Anny will be a sub-second load."""
    return any(p.name.startswith(_KEEP_PREFIX) for p in anny_cache_files())


def prune_anny_cache() -> int:
    """Delete every cache file except the compact model data; returns the bytes freed."""
    freed = 0
    if not anny_cache_ready():
        return 0
    for p in anny_cache_files():
        if not p.name.startswith(_KEEP_PREFIX) and p.suffix == ".safetensors":
            freed += p.stat().st_size
            p.unlink()
    return freed


def cache_size_bytes() -> int:
    return sum(p.stat().st_size for p in anny_cache_files())
