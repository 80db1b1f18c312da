"""Helpers of the clients suite (imported by its conftest and tests; not a test module)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
CLIENTS = Path(os.environ.get("BUNDLEBODY_CLIENTS_DIR", REPO / ".clients"))
INSTALL_HINT = "run .ci/install_clients.sh"


def _skip(reason: str):
    print(f"\nSKIP: {reason}")
    pytest.skip(reason)


def run(cmd: list[str], timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run a client; on failure the assertion message carries its output."""
    full_env = dict(os.environ, **(env or {}))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=full_env)
    assert proc.returncode == 0, f"{cmd[0]} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


def screenshot(chromium: dict, page: Path, out: Path, **options) -> dict:
    """Screenshot ``page`` into ``out`` (``screenshot.js`` options); returns its JSON report."""
    proc = run(chromium["cmd"] + [str(page), str(out), json.dumps(options)], timeout=240, env=chromium["env"])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def load_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB")).astype(np.int16)
