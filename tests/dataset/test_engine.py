"""The data engine end to end on a real Ray cluster: resume after a SIGKILLed driver and a SIGKILLed worker
gives exactly the rows of an uninterrupted run; --address reaches a cluster started with `ray start --head`;
a corrupt input is one failed row; the Parquet files open with pandas."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synthetic_people import sequence  # noqa: E402

from bundlebody.dataset.schema import TIMING_COLUMNS  # noqa: E402
from bundlebody.io.keypoints import write_keypoints_npz  # noqa: E402

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """Five one-person clips (one in a subfolder, one listed by a manifest), a crowd, a corrupt video."""
    folder = tmp_path_factory.mktemp("inputs")
    (folder / "sub").mkdir()
    for i in range(4):
        people = [dict(frames=range(30), x0=150 + 30 * i, dx=2 + i)]
        write_keypoints_npz(folder / ("sub" if i == 3 else ".") / f"walk{i}.npz", sequence(30, people))
    write_keypoints_npz(folder / "crowd.npz", sequence(30, [dict(frames=range(30), x0=60 + 70 * k) for k in range(8)]))
    (folder / "broken.mp4").write_bytes(b"this is not a video")
    elsewhere = tmp_path_factory.mktemp("listed")
    write_keypoints_npz(elsewhere / "walk_listed.npz", sequence(30, [dict(frames=range(30), x0=300, dx=-2)]))
    (folder / "more.txt").write_text(f"# a manifest\n{elsewhere / 'walk_listed.npz'}  # absolute path\n")
    return folder


def _build(inputs: Path, out: Path, *extra: str, env: dict | None = None, wait: bool = True):
    command = [str(BIN / "bundlebody"), "dataset", "build", str(inputs), str(inputs / "more.txt"), "--out", str(out), "--quiet",
               "--enorm-threshold", "5", *extra]  # the engine is under test here, not the calibrated threshold
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    if not wait:
        return subprocess.Popen(command, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    done = subprocess.run(command, env=full_env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


def _rows(dataset: Path) -> tuple[list[dict], list[dict]]:
    clips = pq.read_table(dataset / "clips.parquet").drop_columns(list(TIMING_COLUMNS)).to_pylist()
    frames = pq.read_table(dataset / "frames").to_pylist()
    key = lambda r: (r["video_id"], r["track_id"], r.get("frame", 0))  # noqa: E731
    return sorted(clips, key=key), sorted(frames, key=key)


def _same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for name in x:
            u, v = x[name], y[name]
            if isinstance(u, float) and np.isnan(u):
                assert isinstance(v, float) and np.isnan(v), name
            else:
                assert u == v, (name, x["video_id"], u, v)


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "D"
    _build(inputs, out, "--workers", "2")
    return out


def test_uninterrupted_build(reference):
    import pandas as pd

    clips = pd.read_parquet(reference / "clips.parquet")
    frames = pd.read_parquet(reference / "frames")
    assert len(clips) == 7 and set(clips.reason) == {"selected", "crowded", "failed"}
    broken = clips[clips.source.str.endswith("broken.mp4")]
    assert len(broken) == 1 and broken.reason.iloc[0] == "failed" and "not a readable video" in broken.message.iloc[0]
    assert (clips[clips.reason == "crowded"].max_people == 8).all()
    selected = clips[clips.selected]
    assert len(selected) == 5 and (selected.tracked_frames == 30).all()
    assert len(frames) == 150 and set(frames.video_id) == set(selected.video_id)
    assert frames.keypoints_3d.iloc[0].shape == (51,) and frames.camera.iloc[0].shape == (3,)
    assert (frames.camera.map(lambda c: c[0]) > 0).all()
    meta = pq.read_schema(next((reference / "frames").glob("part-*.parquet"))).metadata
    assert meta[b"bundlebody.schema_version"] == b"1" and b"bone_names" in meta
    import json

    summary = json.loads((reference / "dataset.json").read_text())
    assert summary["counts"]["videos"] == 7 and summary["counts"]["inlier_frames"] == int(frames.inlier.sum())
    assert summary["counts"]["selected_videos"] == 5 and summary["counts"]["frames_in_selected_tracks"] == 150


def test_driver_sigkill_then_resume_gives_the_same_rows(inputs, reference, tmp_path):
    out = tmp_path / "D"
    process = _build(inputs, out, "--workers", "1", wait=False)
    deadline = time.time() + 300
    while time.time() < deadline and process.poll() is None:
        done = [p for p in (out / "results").glob("*") if not p.name.startswith(".")] if (out / "results").exists() else []
        if len(done) >= 3:  # the failed and crowded inputs, and at least one fitted clip
            break
        time.sleep(0.2)
    assert process.poll() is None, "the build finished before it could be killed"
    os.kill(process.pid, signal.SIGKILL)  # the driver only (its Ray processes are left to notice)
    process.wait()
    assert not (out / "dataset.json").exists()
    _build(inputs, out, "--workers", "2")
    _same(_rows(out)[0], _rows(reference)[0])
    _same(_rows(out)[1], _rows(reference)[1])
    again = _build(inputs, out, "--workers", "2")  # everything committed: nothing is fitted again
    assert "7 clips" in again.stdout
    _same(_rows(out)[1], _rows(reference)[1])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_address_cluster_and_a_sigkilled_worker(inputs, reference, tmp_path):
    """A cluster from `ray start --head`; one worker SIGKILLs itself on a clip: Ray retries it, rows match."""
    port = _free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "BUNDLEBODY_TEST_KILL_WORKER": str(tmp_path / "killed"),
           "BUNDLEBODY_TEST_KILL_CLIP": "walk1", "RAY_AUTH_MODE": "disabled"}  # fmt: skip
    started = subprocess.run([str(BIN / "ray"), "start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                              "--disable-usage-stats"], env=env, capture_output=True, text=True, timeout=180)  # fmt: skip
    assert started.returncode == 0, started.stdout + started.stderr
    try:
        out = tmp_path / "D"
        _build(inputs, out, "--address", f"127.0.0.1:{port}", env={k: env[k] for k in env if k.startswith(("BUNDLEBODY", "RAY"))})
        assert (tmp_path / "killed").exists(), "the worker hook never fired"
        _same(_rows(out)[0], _rows(reference)[0])
        _same(_rows(out)[1], _rows(reference)[1])
    finally:
        subprocess.run([str(BIN / "ray"), "stop", "--force"], capture_output=True, timeout=120)


def test_bad_options_are_one_line_errors(inputs, tmp_path):
    for extra, text in ((["--workers", "0"], "--workers"), (["--clip-seconds", "-1"], "--clip-seconds"),
                        (["--enorm-threshold", "nan"], "enorm_threshold"), (["--lifter", str(tmp_path)], "--lifter"),
                        (["--detect-every", "0"], "--detect-every"), (["--detect-every", "5", "--backend", "yolo"], "--detect-every")):  # fmt: skip
        done = subprocess.run([str(BIN / "bundlebody"), "dataset", "build", str(inputs), "--out", str(tmp_path / "D"), *extra],
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert done.returncode == 2 and text in done.stderr and "Traceback" not in done.stderr, done.stderr
    (tmp_path / "file").write_text("x")
    done = subprocess.run([str(BIN / "bundlebody"), "dataset", "build", str(inputs), "--out", str(tmp_path / "file")],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 2 and "not a folder" in done.stderr
    done = subprocess.run([str(BIN / "bundlebody"), "dataset", "stats", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "not a compiled bundlebody dataset" in done.stderr
