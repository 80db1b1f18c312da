"""`bundlebody view` and `bundlebody report` without a browser: the files they write, and bad input.

The pages are checked as files: written atomically, self-contained (no http/https anywhere except the one
XML namespace name inside three.js, which is never fetched; images are data: URLs), with the expected
sections, and the viewer's embedded data equal to the fit's (keypoints, root motion) and to the GLB
export byte for byte. Rendering them is the clients suite's job (tests/clients, headless Chromium).
"""

from __future__ import annotations

import base64
import io
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from npz_files import rewrite_npz  # noqa: E402

from bundlebody.cli import app  # noqa: E402
from bundlebody.config import PRESETS  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence  # noqa: E402
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.io.fits import write_fit  # noqa: E402
from bundlebody.viz import report as report_mod  # noqa: E402
from bundlebody.viz import viewer as viewer_mod  # noqa: E402

runner = CliRunner()
T_FRAMES = 7
URL = re.compile(r"https?://[^\s\"'<>)]*", re.IGNORECASE)


def _fit_file(body, directory: Path, frames: int, seed: int, preset: str = "h36m", fps: float | None = 25.0) -> Path:
    poses = smooth_pose_sequence(frames, len(body.optimised_bones), torch.Generator().manual_seed(seed))
    clip = make_clip(body, poses, seed=seed)
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(body, keypoints, clip.image_size, PRESETS[preset], "none", init=clip.init, preset=preset)
    npz, _ = write_fit(directory, fit, body, fps=fps)
    return npz


@pytest.fixture(scope="module")
def fits_a(tmp_path_factory, anny32) -> Path:
    return _fit_file(anny32, tmp_path_factory.mktemp("runs") / "walk", T_FRAMES, seed=3)


@pytest.fixture(scope="module")
def fits_robust(tmp_path_factory, anny32) -> Path:
    """A fit with the robust (kinetics) settings: tau_R is set, so the report has an inlier count."""
    return _fit_file(anny32, tmp_path_factory.mktemp("robust") / "clip", 5, seed=4, preset="kinetics", fps=None)


def _urls(text: str) -> set[str]:
    return set(URL.findall(text))


def _embedded(text: str) -> dict:
    match = re.search(r'<script type="application/json" id="bb-data">(.*?)</script>', text, re.S)
    assert match, "no embedded data"
    return json.loads(match.group(1))


def _no_temp_files(folder: Path) -> None:
    assert not list(folder.glob(".*.tmp")), list(folder.glob(".*.tmp"))


# ------------------------------------------------------------------------------------------------- viewer


def test_viewer_page_is_self_contained_and_carries_the_fit(fits_a, anny32, tmp_path):
    from bundlebody.export.api import load_clip
    from bundlebody.export.gltf import build_gltf, glb_bytes
    from bundlebody.export.root_motion import camera_to_world
    from bundlebody.export.tables import keypoints_world

    out = tmp_path / "page.html"
    out.write_text("old page")
    result = viewer_mod.write_viewer([fits_a], out, body_for=lambda clip: anny32)
    assert result.path == out
    _no_temp_files(tmp_path)
    text = out.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    # self-contained: no URL but the XHTML namespace name inside three.js; no src/href to anything but data:
    assert _urls(text) <= set(viewer_mod.ALLOWED_URLS), _urls(text) - set(viewer_mod.ALLOWED_URLS)
    assert not re.search(r"""\b(?:src|href)\s*=\s*["'](?!data:|#)""", text)
    assert "@import" not in text and "<link" not in text
    # three.js is inline, with its MIT licence notice
    assert "three.js 0.187.0" in text and "The MIT License" in text and "Permission is hereby granted" in text
    assert "three.js authors" in text
    for section in ('id="view"', 'id="scrub"', 'id="play"', 'id="show-mesh"', 'id="show-skeleton"', 'id="show-camera"'):
        assert section in text, section
    data = _embedded(text)
    assert len(data["tracks"]) == 1 and data["edges"] and len(data["keypoint_names"]) == 17
    track = data["tracks"][0]
    clip = load_clip(fits_a)
    assert track["frames"] == T_FRAMES and track["fps"] == 25.0 and track["name"] == "walk/fits.npz"
    kp = np.frombuffer(base64.b64decode(track["keypoints"]), dtype="<f4").reshape(T_FRAMES, 17, 3)
    np.testing.assert_allclose(kp, keypoints_world(clip, "y"), atol=1e-6)
    root = np.frombuffer(base64.b64decode(track["root"]), dtype="<f4").reshape(T_FRAMES, 3)
    np.testing.assert_allclose(root, clip.root_translation @ camera_to_world("y").T, atol=1e-6)
    np.testing.assert_allclose(track["times"], np.arange(T_FRAMES) / 25.0, atol=1e-6)
    assert track["focal"] == clip.focal and track["image_size"] == list(clip.image_size)
    glb = base64.b64decode(track["glb"])
    assert glb == glb_bytes(*build_gltf(clip, anny32))  # the mesh is exactly the GLB export
    assert "assumed focal length" in " ".join(track["notes"])


def test_viewer_tracks_colours_mesh_off_video_and_decimation(fits_a, anny32, tmp_path):
    other = rewrite_npz(fits_a, tmp_path / "other" / "fits.npz")
    result = viewer_mod.write_viewer([fits_a, other, fits_a], tmp_path / "three.html", mesh=False, video="clip.mp4", max_frames=3)
    data = _embedded(result.path.read_text(encoding="utf-8"))
    tracks = data["tracks"]
    assert [t["name"] for t in tracks] == ["walk/fits.npz", "other/fits.npz", "walk/fits.npz (3)"]
    assert len({t["color"] for t in tracks}) == 3
    assert all(t["glb"] is None for t in tracks)
    assert all(t["decimate"] == 3 and t["frames"] == 3 and t["frame_index"] == [0, 3, 6] for t in tracks)
    assert any("every 3th frame" in n for n in result.notes)
    assert viewer_mod.VIDEO_NOTE in data["notes"] and viewer_mod.VIDEO_NOTE in result.notes
    # a mesh that cannot be had (no body model) leaves a skeleton-only track and says why
    def no_body(clip):
        raise BundleBodyError("pass its model file with --model PATH", where="--model")

    result = viewer_mod.write_viewer([fits_a], tmp_path / "nobody.html", body_for=no_body)
    track = _embedded(result.path.read_text(encoding="utf-8"))["tracks"][0]
    assert track["glb"] is None and any("no mesh" in n and "--model" in n for n in track["notes"])
    assert viewer_mod.default_view_output([fits_a]) == fits_a.with_name("fits.view.html")


def test_viewer_bad_input_is_a_clear_error_and_leaves_the_old_page(fits_a, tmp_path):
    out = tmp_path / "page.html"
    out.write_text("old page")
    with pytest.raises(BundleBodyError, match=r"nothing\.npz.*not found"):
        viewer_mod.write_viewer([tmp_path / "nothing.npz"], out, mesh=False)
    v3 = rewrite_npz(fits_a, tmp_path / "v3.npz", format_version=np.array(3))  # a version from the future
    with pytest.raises(BundleBodyError, match=r"v3\.npz.*version 3"):
        viewer_mod.write_viewer([fits_a, v3], out, mesh=False)
    with pytest.raises(BundleBodyError, match="no fits file"):
        viewer_mod.write_viewer([], out, mesh=False)
    with pytest.raises(BundleBodyError, match="--decimate"):
        viewer_mod.write_viewer([fits_a], out, mesh=False, decimate=0)
    assert out.read_text() == "old page"
    _no_temp_files(tmp_path)


def test_cli_view(fits_a, tmp_path):
    out = tmp_path / "cli.html"
    ok = runner.invoke(app, ["view", str(fits_a), "--no-mesh", "--video", "clip.mp4", "--out", str(out)])
    assert ok.exit_code == 0, ok.output
    assert f"wrote {out}" in ok.output and "--video is not supported yet" in ok.output
    assert _embedded(out.read_text(encoding="utf-8"))["tracks"][0]["frames"] == T_FRAMES
    bad = runner.invoke(app, ["view", str(tmp_path / "missing.npz"), "--no-mesh"])
    assert bad.exit_code == 2 and "not found" in bad.output
    helptext = runner.invoke(app, ["view", "--help"])
    assert helptext.exit_code == 0 and "NOT SUPPORTED YET" in helptext.output


# ------------------------------------------------------------------------------------------------- report


def _images(text: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)]


def test_report_of_one_fit(fits_a, tmp_path):
    from PIL import Image

    out = tmp_path / "one.html"
    result = report_mod.write_report([fits_a], out)
    assert result.path == out and result.fits == [fits_a]
    _no_temp_files(tmp_path)
    text = out.read_text(encoding="utf-8")
    assert not _urls(text), _urls(text)  # nothing external at all
    assert "<link" not in text and "<script" not in text
    for section in ("Per-frame energy terms", "Inlier frames", "Keypoint confidence", "Overlay frames", "E_norm (eq. 9)"):
        assert section in text, section
    assert "settings have no tau_R" in text  # h36m: no robust truncation, so no inlier split
    pngs = _images(text)
    assert len(pngs) == 4
    for png in pngs:
        with Image.open(io.BytesIO(png)) as image:
            assert image.format == "PNG" and image.width > 300
    assert len(re.findall(r'<img ', text)) == 4
    assert report_mod.default_report_output([fits_a]) == fits_a.with_name("fits.report.html")


def test_report_inliers_with_tau_r(fits_robust, tmp_path):
    from bundlebody.io.fits import read_fits

    data = read_fits(fits_robust)
    settings = json.loads(str(data["settings_json"]))["energy"]
    e_r = data["energy_E_R"] / settings["lambda_R"]
    expected = int((e_r < settings["tau_R"] * (1 - 1e-9)).sum())
    text = report_mod.write_report([fits_robust], tmp_path / "robust.html").path.read_text(encoding="utf-8")
    assert f"{expected} of 5 frames are inliers" in text
    assert f"tau_R = {settings['tau_R']:g}" in text


def test_report_uses_a_video_tracks_own_inlier_mask(fits_a, tmp_path):
    """An h36m fit has no tau_R; written by fit VIDEO its summary holds the paper's test on the result."""
    import shutil

    track = tmp_path / "tracks" / "0"
    track.mkdir(parents=True)
    shutil.copy(fits_a, track / "fits.npz")
    summary = json.loads(fits_a.with_name("summary.json").read_text())
    mask = [1] * T_FRAMES
    mask[2] = 0
    summary["track"] = {"id": 0, "inlier_frames": T_FRAMES - 1, "inlier_mask": mask}
    (track / "summary.json").write_text(json.dumps(summary))
    import html

    text = html.unescape(report_mod.write_report([track / "fits.npz"], tmp_path / "r.html").path.read_text(encoding="utf-8"))
    assert f"{T_FRAMES - 1} of {T_FRAMES} tracked frames are inliers by the paper's test" in text and "Outliers: 2." in text


def test_report_of_a_folder(fits_a, fits_robust, tmp_path):
    root = tmp_path / "all"
    rewrite_npz(fits_a, root / "a" / "fits.npz")
    rewrite_npz(fits_robust, root / "b" / "deeper" / "fits.npz")
    rewrite_npz(fits_a, root / ".hidden" / "fits.npz")  # hidden folders are skipped
    (root / "a" / "other.npz").write_bytes(b"not looked at")  # only files named fits.npz
    result = report_mod.write_report([root])
    assert result.path == root / "report.html"
    assert result.fits == [root / "a" / "fits.npz", root / "b" / "deeper" / "fits.npz"]
    text = result.path.read_text(encoding="utf-8")
    assert text.count("<section ") == 2 and 'href="#fit-1"' in text and 'href="#fit-2"' in text
    assert "a/fits.npz" in text and "deeper/fits.npz" in text
    assert len(_images(text)) == 8 and not _urls(text)


def test_report_bad_input(fits_a, tmp_path):
    out = tmp_path / "r.html"
    out.write_text("old report")
    with pytest.raises(BundleBodyError, match=r"nothing.*not found"):
        report_mod.write_report([tmp_path / "nothing"], out)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BundleBodyError, match=r"empty.*no fits\.npz found"):
        report_mod.write_report([tmp_path / "empty"], out)
    bad = tmp_path / "bad"
    rewrite_npz(fits_a, bad / "ok" / "fits.npz")
    rewrite_npz(fits_a, bad / "v3" / "fits.npz", format_version=np.array(3))
    with pytest.raises(BundleBodyError, match=r"v3/fits\.npz.*version 3"):
        report_mod.write_report([bad], out)
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(BundleBodyError, match=r"junk\.npz.*not an \.npz file"):
        report_mod.write_report([tmp_path / "junk.npz"], out)
    with pytest.raises(BundleBodyError, match=r"no_obs\.npz.*missing key 'observed2d'"):
        report_mod.write_report([rewrite_npz(fits_a, tmp_path / "no_obs.npz", observed2d=None)], out)
    assert out.read_text() == "old report"
    _no_temp_files(tmp_path)


def test_cli_report(fits_a, tmp_path):
    out = tmp_path / "cli_report.html"
    ok = runner.invoke(app, ["report", str(fits_a.parent), "--out", str(out)])
    assert ok.exit_code == 0, ok.output
    assert f"wrote {out} (1 fit(s)" in ok.output and "Overlay frames" in out.read_text(encoding="utf-8")
    bad = runner.invoke(app, ["report", str(tmp_path / "missing")])
    assert bad.exit_code == 2 and "not found" in bad.output
