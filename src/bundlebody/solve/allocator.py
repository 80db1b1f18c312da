"""Keep the solvers' freed memory in the process instead of handing it back to the kernel after every iteration.

Each LM iteration allocates and frees the same few dozen large tensors (at T = 250 the frame blocks ``(T, 51, 51)``
and the keypoint Jacobians are ~5 MB each). glibc's malloc serves blocks that large with ``mmap`` or trims them
off the heap's top once freed, so every iteration faults the same pages in again and the kernel zeroes them:
about a quarter of the assembly's time on the solver benchmark (``docs/RESULTS.md``, section 3). Raising the
mmap threshold to 64 MiB and the trim threshold to 256 MiB (``mallopt``) keeps that memory in the heap for the
next iteration. The cost: the process keeps up to 256 MiB of freed heap (per malloc arena) it would have returned.

Process-wide and one-way, so it is applied once, by the solvers, and only on glibc; set
``BUNDLEBODY_KEEP_FREED_MEMORY=0`` to leave the allocator as it is (the solver benchmark's baseline).
"""

from __future__ import annotations

import ctypes
import os
import platform
import threading

MMAP_THRESHOLD_BYTES = 64 << 20
TRIM_THRESHOLD_BYTES = 256 << 20
ENV = "BUNDLEBODY_KEEP_FREED_MEMORY"
_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3
_applied: bool | None = None
_lock = threading.Lock()  # fit VIDEO solves tracks on two threads


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds (once per process); True when they are set now or were already.

    False (and nothing changed) off glibc, when ``mallopt`` refuses, or when ``BUNDLEBODY_KEEP_FREED_MEMORY`` is
    ``0``. The result of the first call is kept: later calls change nothing.
    """
    global _applied
    with _lock:
        if _applied is None:
            _applied = _set_thresholds()
        return _applied


def _set_thresholds() -> bool:
    if os.environ.get(ENV, "1").strip() == "0" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # The mmap threshold first: setting either turns off glibc's own adjustment of both.
    return mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
