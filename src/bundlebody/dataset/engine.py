"""The data engine's driver, on Ray: one task per clip (one CPU, one torch thread each), Ray's own retries
for a worker that dies, results committed as they finish, resumable after any crash.

``build(inputs, out, settings, rule)``: discover the inputs, skip every clip whose result is already
committed under these settings (``results/<video_id>__<hash>``), run the rest on Ray (a local cluster
started here with ``workers`` CPUs and stopped after, or the cluster at ``address``), commit each result as it
arrives, then compile the dataset's tables (:func:`bundlebody.dataset.store.compile_dataset`).

On a cluster every node must read the inputs at the same paths; only the driver writes (results travel
back through Ray's object store), so the dataset folder need only be on the driver's disk.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from bundlebody.dataset import store
from bundlebody.dataset.inputs import Clip, Input, discover, make_input, split_clips
from bundlebody.dataset.job import BuildSettings, ClipResult, failure, result_key, run_clip
from bundlebody.dataset.selection import SelectionRule
from bundlebody.errors import BundleBodyError

MAX_RETRIES = 3
"""Ray retries of a clip whose worker died (a crash, the OOM killer, a lost node); then it is a failed row."""
_TEST_ENV = ("BUNDLEBODY_TEST_KILL_WORKER", "BUNDLEBODY_TEST_KILL_CLIP")


@dataclass
class Progress:
    """What the driver has seen so far (for the progress bar)."""

    total: int = 0
    done: int = 0
    failed: int = 0
    skipped: int = 0
    frames: int = 0
    started: float = field(default_factory=time.perf_counter)

    @property
    def frames_per_second(self) -> float:
        return self.frames / max(time.perf_counter() - self.started, 1e-9)


def plan(paths: list[Path], settings: BuildSettings) -> tuple[list[Clip], list[ClipResult]]:
    """The clips to fit, and a failed result for every input that cannot even be read or split."""
    clips: list[Clip] = []
    failures: list[ClipResult] = []
    for path in discover(paths):
        try:
            item = make_input(path)
        except BundleBodyError as error:
            item = Input(path=path, kind="video" if path.suffix else "keypoints",
                         fingerprint=hashlib.blake2b(str(path).encode(), digest_size=16).hexdigest())  # fmt: skip
            failures.append(failure(Clip(item), settings, str(error)))
            continue
        if settings.clip_seconds is None:
            clips.append(Clip(item))
            continue
        try:
            frames, fps = _length(item)
        except BundleBodyError as error:
            failures.append(failure(Clip(item), settings, str(error)))
            continue
        clips.extend(split_clips(item, frames, fps, settings.clip_seconds))
    return clips, failures


def _length(item: Input) -> tuple[int | None, float | None]:
    if item.kind == "video":
        from bundlebody.video.decode import count_frames, probe

        info = probe(item.path)
        return (info.declared_frames or count_frames(item.path)), info.fps
    from bundlebody.io.keypoints import read_keypoints

    sequence = read_keypoints(item.path)
    return sequence.num_frames, sequence.fps


def _task(clip: Clip, settings: BuildSettings) -> ClipResult:
    """The Ray task: one clip on one thread."""
    import torch

    torch.set_num_threads(1)
    return run_clip(clip, settings)


def _start_ray(workers: int | None, address: str | None):
    import ray

    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    env.update({k: os.environ[k] for k in _TEST_ENV if k in os.environ})
    options = dict(runtime_env={"env_vars": env}, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        if address:
            ray.init(address=address, **options)
        else:
            # Ray turns token authentication on for a local cluster and says so as a warning (through the
            # progress bar): keep it on, without the notice.
            import logging

            logging.getLogger("ray._private.authentication.authentication_token_setup").setLevel(logging.ERROR)
            # Ray starts its workers at niceness 15, so any other job on the machine starves the build
            # (measured: 0.3 frames/s beside two training runs on 2 cores, against 39 alone); the build is
            # the job the user asked for. RAY_worker_niceness set by the user wins.
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(num_cpus=workers or os.cpu_count() or 1, **options)
    except (ConnectionError, ValueError, RuntimeError) as error:
        raise BundleBodyError(f"cannot start or reach Ray: {error}", where=f"--address {address}" if address else "ray") from None
    return ray


def build(
    paths: list[Path],
    out: Path,
    settings: BuildSettings,
    rule: SelectionRule,
    workers: int | None = None,
    address: str | None = None,
    keep_rejected: bool = False,
    retry_failed: bool = False,
    progress: Callable[[Progress], None] | None = None,
) -> store.Compiled:
    """Build (or resume) the dataset ``out`` from ``paths``; returns what was compiled."""
    out = Path(out)
    discover(paths)  # a missing or mistyped input is refused before OUT is made
    store.prepare(out)
    clips, unreadable = plan(paths, settings)
    state = Progress()
    committed = store.committed_keys(out)
    for result in unreadable:
        if result.key not in committed:
            store.commit(out, result)
        state.failed += 1
    todo: list[Clip] = []
    for clip in clips:
        key = result_key(clip, settings)
        if key in committed and not (retry_failed and _failed(out, key)):
            state.skipped += 1
        else:
            todo.append(clip)
    state.total = len(clips) + len(unreadable)
    keys = {result_key(c, settings) for c in clips} | {r.key for r in unreadable}
    report = progress or (lambda s: None)
    report(state)
    if todo:
        _run(todo, out, settings, workers, address, state, report)
    return store.compile_dataset(out, sorted(keys), rule, settings.identity(), keep_rejected)


def _failed(out: Path, key: str) -> bool:
    import pyarrow.parquet as pq

    reasons = pq.read_table(store.results_dir(out) / key / "clips.parquet", columns=["reason"]).column("reason").to_pylist()
    return "failed" in reasons


def _run(todo: list[Clip], out: Path, settings: BuildSettings, workers: int | None, address: str | None, state: Progress,
         report: Callable[[Progress], None]) -> None:  # fmt: skip
    ray = _start_ray(workers, address)
    try:
        remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_task)
        capacity = max(1, int(ray.cluster_resources().get("CPU", 1)))
        queue = list(reversed(todo))
        running: dict = {}
        while queue or running:
            while queue and len(running) < 2 * capacity:  # a bounded window: 100k clips are not all in flight
                clip = queue.pop()
                running[remote.remote(clip, settings)] = clip
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                clip = running.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as error:  # noqa: BLE001 - the worker died MAX_RETRIES + 1 times
                    result = failure(clip, settings, f"worker died {MAX_RETRIES + 1} times ({type(error).__name__})")
                store.commit(out, result)
                state.done += 1
                if any(r["reason"] == "failed" for r in result.clip_rows):
                    state.failed += 1
                first = result.clip_rows[0]
                if first["clip_stop"] is not None:
                    state.frames += int(first["clip_stop"]) - int(first["clip_start"])
                report(state)
    finally:
        ray.shutdown()


__all__ = ["MAX_RETRIES", "Progress", "build", "plan"]
