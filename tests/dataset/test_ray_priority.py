"""A local cluster's workers run at the driver's priority, not Ray's niceness 15 (which let any other job on
the machine starve a build: 0.3 frames/s beside two training runs on 2 cores)."""

from __future__ import annotations

import os
import subprocess
import sys

CODE = """
import os
from bundlebody.dataset.engine import _start_ray
ray = _start_ray(1, None)
nice = ray.remote(lambda: os.nice(0))
print("niceness", ray.get(nice.remote()), os.nice(0))
ray.shutdown()
"""


def _run(extra_env: dict[str, str]) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "RAY_worker_niceness"} | extra_env
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    return [line for line in out.stdout.splitlines() if line.startswith("niceness")][-1].split()


def test_local_workers_run_at_the_drivers_priority():
    _, worker, driver = _run({})
    assert worker == driver


def test_users_ray_worker_niceness_wins():
    _, worker, driver = _run({"RAY_worker_niceness": "7"})
    assert int(worker) == int(driver) + 7 or int(worker) == 7
