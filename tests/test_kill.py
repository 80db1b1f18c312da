"""One result, all or nothing: a real SIGKILL at each write step leaves the old result intact or the new one
complete; a rerun leaves only its own files; two runs into one --out cannot mix (issue 14).

The child process pauses at a named write step (``BUNDLEBODY_PAUSE_AT``, ``bundlebody.io.atomic.checkpoint``),
says so on stderr, and is killed there with SIGKILL.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from synthetic_people import sequence, two_people, write_video

from bundlebody.cli import app
from bundlebody.io.fits import read_fits
from bundlebody.io.keypoints import write_keypoints

runner = CliRunner()
FRAMES = 24
pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    root = tmp_path_factory.mktemp("kill")
    video = write_video(root / "walk.mp4", FRAMES)
    two = write_keypoints(root / "two.npz", two_people(FRAMES))
    one = write_keypoints(root / "one.npz", sequence(FRAMES, [dict(frames=range(FRAMES), x0=300, dx=1)], image_size=(640, 480)))
    return video, two, one


def _video_args(video, detections, out):
    return ["fit", str(video), "--detections", str(detections), "--out", str(out), "--max-iters", "2", "--quiet"]


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (relative path -> sha256); hidden siblings are not inside it."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _complete_video_result(folder: Path, tracks: int) -> None:
    summary = json.loads((folder / "summary.json").read_text())
    assert len(summary["tracks"]) == tracks
    names = {p.name for p in folder.iterdir()}
    assert names == {"summary.json", "detections.npz", "overlay.mp4", "contact_sheet.png", "tracks"}
    assert sorted(p.name for p in (folder / "tracks").iterdir()) == [str(t["id"]) for t in summary["tracks"]]
    for t in summary["tracks"]:
        read_fits(folder / t["fits"])
        assert json.loads((folder / t["fits"]).with_name("summary.json").read_text())["track"]["id"] == t["id"]


def _spawn(args, pause_at: str | None):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if pause_at:
        env["BUNDLEBODY_PAUSE_AT"] = pause_at
    code = "import sys; from bundlebody.cli import app; sys.argv = ['bundlebody'] + sys.argv[1:]; app()"
    return subprocess.Popen([sys.executable, "-c", code, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_paused(child, step: str, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = child.stderr.readline()
        if f"paused at {step}" in line:
            return
        if not line and child.poll() is not None:
            raise AssertionError(f"child exited ({child.returncode}) before {step}: {child.stdout.read()}")
    child.kill()
    raise AssertionError(f"child never reached {step}")


def _kill(child) -> None:
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    child.stdout.close()
    child.stderr.close()


@pytest.fixture(scope="module")
def old_result(clip, tmp_path_factory):
    """A finished one-person result, the 'old' one each kill test tries to replace with a two-person run."""
    video, _, one = clip
    out = tmp_path_factory.mktemp("old") / "out"
    result = runner.invoke(app, _video_args(video, one, out))
    assert result.exit_code == 0, result.output
    _complete_video_result(out, 1)
    return out


# Two steps in the default run (before and after the swap); all of them with -m slow (each is a child process).
STEPS = [pytest.param("video-detections", marks=pytest.mark.slow), "video-track", pytest.param("video-overlay", marks=pytest.mark.slow),
         pytest.param("video-summary", marks=pytest.mark.slow), pytest.param("folder-staged", marks=pytest.mark.slow), "folder-swapped"]  # fmt: skip


@pytest.mark.parametrize("step", STEPS)
def test_sigkill_at_each_video_write_step_leaves_the_old_or_the_new_result(clip, old_result, tmp_path, step):
    import shutil

    video, two, _ = clip
    out = tmp_path / "out"
    shutil.copytree(old_result, out)
    before = _snapshot(out)
    child = _spawn(_video_args(video, two, out), step)
    _wait_paused(child, step)
    _kill(child)
    after = _snapshot(out)
    if step == "folder-swapped":  # killed after the atomic exchange: the new result is complete
        assert after != before
        _complete_video_result(out, 2)
    else:
        assert after == before  # killed before: the old result, byte for byte
    # the next run cleans the dead run's hidden folder and leaves only its own files
    result = runner.invoke(app, _video_args(video, two, out))
    assert result.exit_code == 0, result.output
    _complete_video_result(out, 2)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.") and not p.name.endswith(".lock")] == []


@pytest.mark.parametrize("step", ["fit-npz-written", pytest.param("folder-staged", marks=pytest.mark.slow), "folder-swapped"])
def test_sigkill_at_each_write_fit_step_leaves_the_old_or_the_new_pair(clip, tmp_path, step):
    _, _, one = clip  # a one-person keypoint file: fits.npz and summary.json (several people: the video layout)
    out = tmp_path / "fit"
    first = runner.invoke(app, ["fit", str(one), "--out", str(out), "--solver", "none", "--quiet"])
    assert first.exit_code == 0, first.output
    before = _snapshot(out)
    child = _spawn(["fit", str(one), "--out", str(out), "--solver", "none", "--focal", "700", "--quiet"], step)
    _wait_paused(child, step)
    _kill(child)
    after = _snapshot(out)
    assert set(after) == {"fits.npz", "summary.json"}
    focal = float(read_fits(out / "fits.npz")["focal_px"])
    summary_focal = json.loads((out / "summary.json").read_text())["focal_px"]
    if step == "folder-swapped":
        assert focal == 700.0 and summary_focal == 700.0
    else:
        assert after == before and np.isnan(focal) and summary_focal is None


def test_a_second_video_into_an_old_out_leaves_only_its_own_files(clip, old_result, tmp_path):

    video, two, one = clip
    out = tmp_path / "out"
    result = runner.invoke(app, _video_args(video, two, out))
    assert result.exit_code == 0, result.output
    _complete_video_result(out, 2)
    (out / "report.html").write_text("an old report")  # a report of the old result: replaced with it
    result = runner.invoke(app, _video_args(video, one, out))
    assert result.exit_code == 0, result.output
    _complete_video_result(out, 1)  # tracks/1 of the two-person run is gone
    assert not (out / "tracks" / "1").exists() and not (out / "report.html").exists()


def test_an_out_holding_other_files_is_refused_not_emptied(clip, tmp_path):
    video, _, one = clip
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    result = runner.invoke(app, _video_args(video, one, out))
    assert result.exit_code != 0 and "thesis.tex" in result.output and str(out) in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert [p.name for p in out.iterdir()] == ["thesis.tex"]


def test_two_runs_into_one_out_cannot_mix(clip, tmp_path):
    video, two, one = clip
    out = tmp_path / "out"
    child = _spawn(_video_args(video, two, out), "video-track")
    try:
        _wait_paused(child, "video-track")
        result = runner.invoke(app, _video_args(video, one, out))
        assert result.exit_code != 0
        line = result.output.strip()
        assert len(line.splitlines()) == 1 and "another bundlebody run" in line and str(out) in line
        assert not out.exists()  # the first run has not committed, the second wrote nothing
    finally:
        _kill(child)
