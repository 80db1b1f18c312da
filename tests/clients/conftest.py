"""Checks by real clients (``pytest -m clients tests/clients``): Blender, the Khronos glTF-Validator, Chromium.

The clients come from ``.ci/install_clients.sh`` (apt: blender, chromium, python3-numpy; npm, into the
git-ignored ``.clients/``: gltf-validator, playwright-core). A test whose client cannot be found is
skipped with the reason (``pytest -rs`` prints it); nothing is installed from here.

One real fit serves every test: the shipped demo (CMU walk retargeted onto Anny, a virtual camera with
detector-like noise, the LM solve), written by ``bundlebody.demo.run_demo``; the BVH and GLB are written
by ``export_fits`` as ``bundlebody export`` does. Screenshots are kept in ``.clients/artifacts/`` (or
``$BUNDLEBODY_CLIENTS_ARTIFACTS``) for a person to look at.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from _clients import CLIENTS, HERE, INSTALL_HINT, _skip

# -------------------------------------------------------------------------------------------------- clients


@pytest.fixture(scope="session")
def blender() -> str:
    exe = os.environ.get("BLENDER") or shutil.which("blender")
    if not exe:
        _skip(f"blender not found on PATH ({INSTALL_HINT}: apt-get install blender)")
    return exe


@pytest.fixture(scope="session")
def blender_has_numpy(blender) -> None:
    """Blender's glTF importer needs numpy in Blender's Python (Debian: python3-numpy, not a declared dependency)."""
    proc = subprocess.run([blender, "--background", "--factory-startup", "--python-expr", "import numpy"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    if "No module named 'numpy'" in proc.stdout + proc.stderr:
        _skip(f"Blender's Python has no numpy, its glTF importer cannot run ({INSTALL_HINT}: apt-get install python3-numpy)")


@pytest.fixture(scope="session")
def node() -> str:
    exe = shutil.which("node")
    if not exe:
        _skip(f"node not found on PATH (needed for gltf-validator and playwright-core; {INSTALL_HINT})")
    return exe


def _node_package(name: str) -> Path:
    package = CLIENTS / "node_modules" / name / "package.json"
    if not package.is_file():
        _skip(f"npm package {name} not found in {CLIENTS} ({INSTALL_HINT})")
    return CLIENTS / "node_modules"


@pytest.fixture(scope="session")
def gltf_validator(node) -> dict:
    """How to run the Khronos validator: ``[node, validate_gltf.js]`` and the environment for it."""
    modules = _node_package("gltf-validator")
    return {"cmd": [node, str(HERE / "validate_gltf.js")], "env": {"NODE_PATH": str(modules)}}


@pytest.fixture(scope="session")
def chromium(node) -> dict:
    """How to take a screenshot: ``[node, screenshot.js]`` and the environment (system Chromium via playwright-core)."""
    exe = os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not exe:
        _skip(f"chromium not found on PATH ({INSTALL_HINT}: apt-get install chromium)")
    modules = _node_package("playwright-core")
    return {"cmd": [node, str(HERE / "screenshot.js")], "env": {"NODE_PATH": str(modules), "CHROMIUM": exe}}


@pytest.fixture(scope="session")
def artifacts() -> Path:
    folder = Path(os.environ.get("BUNDLEBODY_CLIENTS_ARTIFACTS", CLIENTS / "artifacts"))
    folder.mkdir(parents=True, exist_ok=True)
    ignore = CLIENTS / ".gitignore"
    if folder.is_relative_to(CLIENTS) and not ignore.exists():
        ignore.write_text("# installed by .ci/install_clients.sh; never committed\n*\n")
    return folder


# ------------------------------------------------------------------------------------------------ the fit


@pytest.fixture(scope="session")
def demo_fit(tmp_path_factory, anny32) -> Path:
    """The mocap demo's real fit (``bundlebody demo --mocap``): 120 frames of a CMU walk, LM solve."""
    from bundlebody.demo import run_demo
    from bundlebody.prior.files import load_pose_prior

    out = tmp_path_factory.mktemp("demo")
    run_demo(anny32, out, prior=load_pose_prior("cmu"))
    return out / "fits.npz"


@pytest.fixture(scope="session")
def pose2sim_fit(tmp_path_factory, anny32) -> Path:
    """A real fit of a Pose2Sim clip (the shipped demo video, as ``bundlebody demo`` runs it): detection,
    tracking, lifter, robust bundle adjustment; the first track's fits file (its first 40 frames)."""
    from importlib import resources

    from bundlebody.config import PRESETS
    from bundlebody.fit_video import fit_video
    from bundlebody.prior.files import load_pose_prior

    out = tmp_path_factory.mktemp("pose2sim")
    clip = resources.files("bundlebody.demo_data").joinpath("pose2sim_single_cam01.mp4")
    with resources.as_file(clip) as video:
        fit_video(Path(video), out, anny32, PRESETS["kinetics"], prior=load_pose_prior("cmu"), max_frames=40)
    return out / "tracks" / "0" / "fits.npz"


@pytest.fixture(scope="session")
def demo_exports(tmp_path_factory, pose2sim_fit, anny32) -> dict[str, Path]:
    """A Pose2Sim clip's fit exported as BVH (Y up, cm), GLB, and glTF + bin (every 3rd frame)."""
    from bundlebody.export.api import export_fits

    out = tmp_path_factory.mktemp("exports")
    paths = {}
    for fmt, name, kw in (("bvh", "demo.bvh", {}), ("glb", "demo.glb", {}), ("gltf", "demo.gltf", {"decimate": 3})):
        result = export_fits(pose2sim_fit, fmt, out / name, body_for=lambda clip: anny32, **kw)
        paths[fmt] = result.paths[0]
    return paths
