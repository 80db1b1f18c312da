"""Shared test fixtures: one Anny model per test session, thread limits, the shared data folder."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def anny64():
    from bundlebody.body.anny import AnnyBody

    return AnnyBody(dtype=torch.float64)


@pytest.fixture(scope="session")
def anny32():
    from bundlebody.body.anny import AnnyBody

    return AnnyBody(dtype=torch.float32)
