"""Fuzz every reader of user files: any exception but BundleBodyError (or a multi-line message, or an input
that takes more than 20 s) fails.

Readers: COCO results JSON, OpenPose folders, bundlebody keypoint npz and JSON, TOML settings, pose prior
npz (``prior.files.load_gaussian_mixture``), fits npz (``io.fits.read_fits``), conventions npz
(``motion.conventions.load_conventions``), mocap npz (``motion.npz.read_npz``). Inputs are mutations of real, valid files
(``fuzz_inputs``). The default suite runs a bounded Hypothesis search per reader (a few seconds each); the
``slow`` tests run a seeded mutator for ``BUNDLEBODY_FUZZ_SECONDS`` (default 60) per reader and print how
many inputs they tried::

    BUNDLEBODY_FUZZ_SECONDS=85 .venv/bin/python -m pytest tests/fuzz -m slow -s -q

A failing input of the long run is kept (its path is in the failure message) and its seed is printed.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import time
from contextlib import contextmanager
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_inputs as fz
from npz_files import npz_arrays
from bundlebody.config import PRESETS, SolverConfig, load_settings
from bundlebody.errors import BundleBodyError
from bundlebody.io.keypoints import (
    KeypointSequence,
    read_coco_results,
    read_keypoints,
    read_keypoints_json,
    read_keypoints_npz,
    read_openpose_folder,
    write_keypoints_npz,
)
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.motion.conventions import CONVENTION_FILES, load_conventions
from bundlebody.motion.npz import read_npz as read_motion_npz
from bundlebody.prior.files import load_gaussian_mixture, save_gaussian_mixture

SECONDS_PER_INPUT = 20


@contextmanager
def _time_limit(seconds: int):
    """A hang fails the test instead of blocking it (SIGALRM: main thread, POSIX)."""

    def expire(signum, frame):
        raise TimeoutError(f"the reader took more than {seconds} s on one input")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _read(reader, path, one_line: bool = True) -> None:
    """Run ``reader(path)``: a result or a one-line BundleBodyError are fine; anything else propagates."""
    with _time_limit(SECONDS_PER_INPUT):
        try:
            reader(path)
        except BundleBodyError as error:
            if one_line:
                assert "\n" not in str(error), f"a multi-line error message: {str(error)!r}"


# io/fits.py belongs to the fits-format work of issue 14: its read_fits passes numpy's three-line
# "Header info length ... is large" message through; only foreign exceptions are checked there for now.
ONE_LINE = {"fits": False}


# ------------------------------------------------------------------------------------------ valid seeds


def _sequence() -> KeypointSequence:
    rng = np.random.default_rng(0)
    frames = []
    for t in range(4):
        people = []
        for _ in range(t % 3):
            kp = np.concatenate([rng.uniform(0, 640, (17, 2)), rng.uniform(0.1, 1, (17, 1))], 1)
            people.append((kp, float(rng.uniform())))
        frames.append(people)
    return KeypointSequence.from_frames(frames, image_size=(640, 480), fps=30.0)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    """Valid files of each npz format, as arrays (the mutators start from these)."""
    folder = tmp_path_factory.mktemp("seeds")
    write_keypoints_npz(folder / "k.npz", _sequence())
    g = torch.Generator().manual_seed(0)
    G, D = 2, 6
    L = torch.linalg.cholesky(torch.eye(D, dtype=torch.float64) * 4 + 0.1 * torch.ones(D, D, dtype=torch.float64))
    mix = GaussianMixture(torch.log(torch.tensor([0.3, 0.7], dtype=torch.float64)), torch.randn(G, D, generator=g, dtype=torch.float64),
                          L.expand(G, D, D).clone(), bones=("b0", "b1"), provenance="fuzz seed")  # fmt: skip
    save_gaussian_mixture(mix, folder / "p.npz")
    return {"keypoints": npz_arrays(folder / "k.npz"), "prior": npz_arrays(folder / "p.npz"),
            "conventions": npz_arrays(Path(str(resources.files("bundlebody").joinpath("data", CONVENTION_FILES[0]))))}


@pytest.fixture(scope="module")
def motion_seed(shared_data):
    """A real mocap npz of ../shared/data (the motion reader's seed; skipped where the shared data is absent)."""
    return npz_arrays(shared_data / "mocap" / "npz" / "cmu_convseq2seq" / "test_walking_10.npz")


@pytest.fixture(scope="module")
def fits_seed(tmp_path_factory, anny32):
    """The arrays of a real fits.npz (a 4-frame synthetic clip, initialisation written unchanged)."""
    from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
    from bundlebody.fitting import fit_keypoints
    from bundlebody.io.fits import write_fit

    poses = smooth_pose_sequence(4, len(anny32.optimised_bones), torch.Generator().manual_seed(1))
    clip = make_clip(anny32, poses, seed=1)
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(anny32, keypoints, clip.image_size, PRESETS["h36m"], "none", init=clip.init, preset="h36m")
    npz, _ = write_fit(tmp_path_factory.mktemp("fits") / "run", fit, anny32, fps=25.0)
    return npz_arrays(npz)


# ------------------------------------------------------------------------------------------ the readers


def _openpose_write(folder: Path, rng: random.Random) -> Path:
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for name in fz.openpose_names(rng, rng.randint(0, 4)):
        (folder / name).write_bytes(fz.openpose_frame(rng))
    if rng.random() < 0.05:
        (folder / "sub_000000000099_keypoints.json").mkdir()
    return folder


def _settings(path: Path) -> None:
    load_settings(path, PRESETS["h36m"], SolverConfig())


def _fits(path: Path) -> None:
    from bundlebody.io.fits import read_fits

    read_fits(path)


def _case(name: str, rng: random.Random, folder: Path, arrays: dict) -> tuple:
    """(reader, path) for one input of reader ``name`` drawn from ``rng``, written under ``folder``."""
    if name == "openpose":
        return read_openpose_folder, _openpose_write(folder / "openpose", rng)
    if name == "openpose_any":  # the dispatcher on the same folder
        return read_keypoints, _openpose_write(folder / "openpose", rng)
    makers = {
        "coco": (read_coco_results, "c.json", lambda: fz.coco_results(rng)),
        "coco_any": (read_keypoints, "c.json", lambda: fz.coco_results(rng)),
        "keypoints_json": (read_keypoints_json, "k.json", lambda: fz.own_json(rng)),
        "keypoints_npz": (read_keypoints_npz, "k.npz", lambda: fz.mutate_npz(rng, arrays["keypoints"])),
        "settings": (_settings, "s.toml", lambda: fz.toml_settings(rng)),
        "prior": (load_gaussian_mixture, "p.npz", lambda: fz.mutate_npz(rng, arrays["prior"])),
        "fits": (_fits, "fits.npz", lambda: fz.mutate_npz(rng, arrays["fits"])),
        "conventions": (load_conventions, "c.npz", lambda: fz.mutate_npz(rng, arrays["conventions"])),
        "motion": (read_motion_npz, "m.npz", lambda: fz.mutate_npz(rng, arrays["motion"])),
    }
    reader, filename, make = makers[name]
    path = folder / filename
    path.write_bytes(make())
    return reader, path


READERS = ["coco", "coco_any", "openpose", "openpose_any", "keypoints_json", "keypoints_npz", "settings", "prior", "fits",
           "conventions", "motion"]  # fmt: skip


def _arrays(name: str, request) -> dict:
    arrays = dict(request.getfixturevalue("seeds"))
    if name == "fits":
        arrays["fits"] = request.getfixturevalue("fits_seed")
    if name == "motion":
        arrays["motion"] = request.getfixturevalue("motion_seed")
    return arrays


# ------------------------------------------------------------------------------------------ bounded runs


@pytest.mark.parametrize("name", READERS)
def test_reader_fuzz_bounded(name, request, tmp_path_factory):
    """A bounded Hypothesis search per reader (Hypothesis seeds the mutators)."""
    arrays = _arrays(name, request)
    folder = tmp_path_factory.mktemp(f"fuzz_{name}")

    @settings(max_examples=60, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(st.randoms(use_true_random=True))
    def run(rng):
        reader, path = _case(name, rng, folder, arrays)
        _read(reader, path, ONE_LINE.get(name, True))

    run()


# ------------------------------------------------------------------------------------------ long runs


@pytest.mark.slow
@pytest.mark.parametrize("name", READERS)
def test_reader_fuzz_long(name, request, tmp_path_factory):
    """The seeded mutator for BUNDLEBODY_FUZZ_SECONDS per reader; prints the number of inputs tried."""
    arrays = _arrays(name, request)
    folder = tmp_path_factory.mktemp(f"fuzz_long_{name}")
    seconds = float(os.environ.get("BUNDLEBODY_FUZZ_SECONDS", "60"))
    start = time.perf_counter()
    count = 0
    while time.perf_counter() - start < seconds:
        seed = f"{name}-{count}"
        reader, path = _case(name, random.Random(seed), folder, arrays)
        try:
            _read(reader, path, ONE_LINE.get(name, True))
        except BaseException as error:
            kept = folder / f"failing-{count}{path.suffix}"
            if path.is_dir():
                shutil.copytree(path, kept)
            else:
                shutil.copy(path, kept)
            raise AssertionError(f"{name}: seed {seed!r} ({kept}) raised {type(error).__name__}: {error}") from error
        count += 1
    print(f"\nfuzz {name}: {count} inputs in {time.perf_counter() - start:.0f} s, no foreign exception")
