"""Test helper: an npz file's arrays, and a copy of it with some keys changed or dropped (to make bad files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def npz_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of the npz at ``path`` (no pickles)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def rewrite_npz(src: Path, dst: Path, **changes) -> Path:
    """``src``'s arrays with ``changes`` applied (a value of None drops the key) written to ``dst`` (folders made)."""
    data = npz_arrays(src)
    for key, value in changes.items():
        if value is None:
            data.pop(key, None)
        else:
            data[key] = value
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    np.savez(dst, **data)
    return Path(dst)
