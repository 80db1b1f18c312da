"""bundlebody.solve.allocator: freed memory stays in the process once the solvers set glibc's thresholds, and the
setting can be turned off. Each case runs in a fresh interpreter (the setting is process-wide and one-way)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the thresholds are glibc's")

# Fault in 48 MB (below the 64 MiB mmap threshold), free it, and print (set?, MB resident held after the free).
_CHILD = """
import numpy as np
from bundlebody.solve.allocator import keep_freed_memory
kept = keep_freed_memory() if {call} else False
again = keep_freed_memory() if {call} else False
def rss_mb():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 2**20
before = rss_mb()
block = np.ones(6_000_000)  # 48 MB, every page touched
del block
print(kept, again, round(rss_mb() - before, 1))
"""


def _run(call: bool, env_value: str | None = None) -> tuple[str, str, float]:
    env = dict(os.environ)
    env.pop("BUNDLEBODY_KEEP_FREED_MEMORY", None)
    if env_value is not None:
        env["BUNDLEBODY_KEEP_FREED_MEMORY"] = env_value
    out = subprocess.run([sys.executable, "-c", _CHILD.format(call=call)], env=env, capture_output=True, text=True, check=True)
    kept, again, held = out.stdout.split()
    return kept, again, float(held)


def test_freed_block_is_kept_only_after_the_thresholds_are_set():
    kept, again, held = _run(call=True)
    assert (kept, again) == ("True", "True")  # the second call reports the first's result
    assert held > 40.0  # the 48 MB stay resident for the next allocation
    _, _, held_default = _run(call=False)
    assert held_default < 8.0  # glibc's default: a block this large is mmapped and unmapped on free


def test_environment_turns_it_off():
    kept, again, held = _run(call=True, env_value="0")
    assert (kept, again) == ("False", "False")
    assert held < 8.0


def test_solvers_apply_it():
    """The LM loop sets it on its first call (the video solver and retargeting share that loop)."""
    child = (
        "import torch\n"
        "from bundlebody.solve import allocator\n"
        "from bundlebody.solve.blocks import ArrowSystem\n"
        "from bundlebody.solve.levenberg_marquardt import levenberg_marquardt\n"
        "assert allocator._applied is None\n"
        "class P:\n"
        "    def linearise(self, x, curvature, current):\n"
        "        e = type('E', (), {'total': float((x - 1) @ (x - 1))})()\n"
        "        s = ArrowSystem(2 * torch.eye(1)[None].double(), torch.zeros(0, 1, 1).double(), torch.zeros(1, 1, 0).double(),\n"
        "                        torch.zeros(0, 0).double(), (2 * (x - 1))[None], torch.zeros(0).double())\n"
        "        return s, e, {'jacobian_s': 0.0, 'assembly_s': 0.0}\n"
        "    def evaluate(self, x):\n"
        "        return type('E', (), {'total': float((x - 1) @ (x - 1))})()\n"
        "    def retract(self, x, dz, db):\n"
        "        return x + dz[0]\n"
        "levenberg_marquardt(P(), torch.zeros(1).double(), robust=False)\n"
        "print(allocator._applied)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "BUNDLEBODY_KEEP_FREED_MEMORY"}
    out = subprocess.run([sys.executable, "-c", child], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
