"""``bundlebody.viz.report``: which frames are overlaid, which files a report covers and where it goes,
the numbers in a section (checked against the fits file by hand), the index table, and bad fits files.

The fits files come from the real pipeline on a small synthetic SMPL-format model (``tests/smpl_synthetic.py``,
``fit_keypoints(solver="none")`` -> ``write_fit``) and are rewritten key by key for the variants. What
``test_viewer_report.py`` already checks (sections, images, inliers with tau_R, a folder, the CLI) is not
repeated here.
"""

from __future__ import annotations

import html
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from npz_files import npz_arrays, rewrite_npz  # noqa: E402

from smpl_synthetic import synthetic_smpl_body  # noqa: E402

from bundlebody.config import PRESETS  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence  # noqa: E402
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.io.fits import write_fit  # noqa: E402
from bundlebody.viz import report as report_mod  # noqa: E402

T_FRAMES = 6


def _fit(body, directory: Path, seed: int) -> Path:
    poses = smooth_pose_sequence(T_FRAMES, len(body.optimised_bones), torch.Generator().manual_seed(seed))
    clip = make_clip(body, poses, seed=seed, image_size=(640.0, 480.0))
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(body, keypoints, clip.image_size, PRESETS["h36m"], "none", init=clip.init)
    npz, _ = write_fit(directory, fit, body, fps=25.0)
    return npz


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    return synthetic_smpl_body(tmp_path_factory.mktemp("smpl_model"), 24)


@pytest.fixture(scope="module")
def fits_a(tmp_path_factory, body) -> Path:
    return _fit(body, tmp_path_factory.mktemp("runs") / "walk", seed=1)


@pytest.fixture(scope="module")
def fits_b(tmp_path_factory, body) -> Path:
    return _fit(body, tmp_path_factory.mktemp("runs") / "jump", seed=2)


def _facts(section: str) -> dict[str, str]:
    table = re.search(r'<table class="facts">(.*?)</table>', section, re.S).group(1)
    return {html.unescape(k): html.unescape(v) for k, v in re.findall(r"<tr><th>(.*?)</th><td>(.*?)</td></tr>", table)}


# ------------------------------------------------------------------------------------------ overlay_frames


@pytest.mark.parametrize(
    ("T", "e_r", "expected"),
    [
        (10, None, [0, 3, 6, 9]),
        (10, [0, 0, 0, 0, 0, 0, 0, 5.0, 0, 0], [0, 3, 6, 7, 9]),
        (10, [0, 0, 0, 0, 0, 0, 9.0, 0, 0, 0], [0, 3, 6, 9]),  # the worst is already a third
        (10, [np.nan] * 4 + [2.0] + [np.nan] * 5, [0, 3, 4, 6, 9]),  # NaN frames are not the worst
        (10, [np.nan] * 10, [0, 3, 6, 9]),
        (3, None, [0, 1, 2]),
        (2, [1.0, 0.0], [0, 1]),
        (1, [3.0], [0]),
        (0, None, []),
    ],
)
def test_overlay_frames_are_first_thirds_last_and_the_worst(T, e_r, expected):
    picks = report_mod.overlay_frames(T, None if e_r is None else np.array(e_r, dtype=float))
    assert picks == expected
    assert len(picks) <= report_mod.MAX_OVERLAYS


# --------------------------------------------------------------------------------- find_fits, the output


def test_find_fits_keeps_the_order_given_and_searches_a_hidden_folder_named_explicitly(fits_a, fits_b, tmp_path):
    hidden = tmp_path / ".runs"
    inside = rewrite_npz(fits_a, hidden / "x" / "fits.npz")
    assert report_mod.find_fits([fits_b, hidden, str(fits_a)]) == [fits_b, inside, fits_a]
    with pytest.raises(BundleBodyError, match="no fits file or folder given"):
        report_mod.find_fits([])


def test_default_report_output_for_a_file_a_folder_and_several(tmp_path):
    (tmp_path / "runs").mkdir()
    assert report_mod.default_report_output([tmp_path / "runs"]) == tmp_path / "runs" / "report.html"
    assert report_mod.default_report_output([tmp_path / "walk.npz"]) == tmp_path / "walk.report.html"
    assert report_mod.default_report_output([tmp_path / "walk"]) == tmp_path / "walk.report.html"
    assert report_mod.default_report_output([tmp_path / "a.npz", tmp_path / "b.npz"]) == Path("report.html")


def test_a_folder_as_out_gets_report_html_inside_and_the_title_is_escaped(fits_a, tmp_path):
    out = tmp_path / "reports"
    out.mkdir()
    result = report_mod.write_report([fits_a], out, title="<walk> & co")
    assert result.path == out / "report.html" and result.fits == [fits_a]
    text = result.path.read_text(encoding="utf-8")
    assert "<title>&lt;walk&gt; &amp; co</title>" in text and "<h1>&lt;walk&gt; &amp; co</h1>" in text
    assert "<walk>" not in text
    default = report_mod.write_report([fits_a], tmp_path / "d.html").path.read_text(encoding="utf-8")
    assert f"<title>{html.escape('bundlebody report: ' + str(fits_a))}</title>" in default


# ---------------------------------------------------------------------------------------- one fit's numbers


def test_section_numbers_agree_with_the_fits_file(fits_a):
    data = npz_arrays(fits_a)
    section, row = report_mod.fit_section(fits_a, "fit-1")
    facts = _facts(section)
    assert facts["file"] == str(fits_a) and facts["frames"] == str(T_FRAMES)
    assert facts["video frames"] == f"0 to {T_FRAMES - 1}" and facts["frame rate"] == "25 fps"
    assert facts["image size"] == "640 x 480 px" and facts["body model"] == "smpl"
    assert float(facts["E_norm (eq. 9)"]) == pytest.approx(float(data["E_norm"]), rel=1e-5)
    total = 0.0
    for term in report_mod.TERM_ORDER:
        values = data[f"energy_{term}"].astype(np.float64)
        assert float(facts[f"sum {term}"]) == pytest.approx(values.sum(), rel=1e-5, abs=1e-12), term
        total += values.sum()
    assert float(facts["sum of all terms"]) == pytest.approx(total, rel=1e-5)
    # mean 2D distance by brute force: per frame, the mean over the detected keypoints, then over frames
    observed, fitted = data["observed2d"].astype(np.float64), data["keypoints2d"].astype(np.float64)
    per_frame = []
    for t in range(T_FRAMES):
        seen = observed[t, :, 2] > 0
        per_frame.append(np.mean([np.linalg.norm(fitted[t, k] - observed[t, k, :2]) for k in np.flatnonzero(seen)]))
    assert row["mean_px"] == pytest.approx(np.mean(per_frame), rel=1e-9)
    assert facts["mean 2D distance to detections"] == f"{np.mean(per_frame):.2f} px"
    assert row["mean_conf"] == pytest.approx(observed[..., 2].mean(), rel=1e-9)
    assert row["frames"] == T_FRAMES and row["inliers"] is None and row["E_norm"] == float(data["E_norm"])
    assert facts["summary: stop_reason"] == "--solver none: initialisation kept"
    assert len(re.findall(r'<img alt="[^"]*" src="data:image/png;base64,', section)) == 4


def test_a_video_track_counts_its_detected_frames_and_numbers_frames_from_its_start(fits_a, tmp_path):
    observed = np.ones(T_FRAMES, bool)
    observed[[1, 4]] = False
    track = rewrite_npz(fits_a, tmp_path / "track.npz", first_frame=np.array(100), observed=observed)
    section, row = report_mod.fit_section(track, "fit-1")
    facts = _facts(section)
    assert facts["frames"] == f"{T_FRAMES - 2} with a detection, of {T_FRAMES} in the span"
    assert facts["video frames"] == f"100 to {100 + T_FRAMES - 1}"
    assert row["frames"] == T_FRAMES - 2
    assert "no summary.json beside the file" in section  # only fits.npz files have a summary beside them


def test_index_table_lists_every_fit_with_its_own_numbers(fits_a, fits_b, tmp_path):
    result = report_mod.write_report([fits_a, fits_b], tmp_path / "two.html")
    text = result.path.read_text(encoding="utf-8")
    index = re.search(r'<table class="index">(.*?)</table>', text, re.S).group(1)
    rows = re.findall(r'<tr><td><a href="#(fit-\d)">(.*?)</a></td><td>(\d+)</td><td>(.*?)</td>', index)
    assert [(r[0], html.unescape(r[1])) for r in rows] == [("fit-1", "walk/fits.npz"), ("fit-2", "jump/fits.npz")]
    for (_, _, frames, e_norm), path in zip(rows, (fits_a, fits_b)):
        assert int(frames) == T_FRAMES
        assert float(e_norm) == pytest.approx(float(npz_arrays(path)["E_norm"]), rel=1e-5)
    for path in (fits_a, fits_b):
        assert html.escape(str(path)) in text
    assert text.count("<section ") == 2 and '<section id="fit-1">' in text and '<section id="fit-2">' in text
    assert "2 fit(s)" in text


# ------------------------------------------------------------------------------------------ bad fits files


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"keypoints2d": np.zeros((T_FRAMES, 17, 3), np.float32)}, r"key 'keypoints2d' has shape \(6, 17, 3\), expected \(6, 17, 2\)"),
        ({"observed2d": np.zeros((T_FRAMES - 1, 17, 3), np.float32)}, r"key 'observed2d' has shape \(5, 17, 3\)"),
        ({"energy_E_R": np.zeros(T_FRAMES + 1)}, r"key 'energy_E_R' has shape \(7,\), expected \(6,\)"),
        ({"observed": np.ones(T_FRAMES + 2, bool)}, r"key 'observed' has shape \(8,\)"),
        ({"image_size": np.array([640.0, 0.0], np.float32)}, r"image_size' must be two positive sizes"),
        ({"image_size": np.array([640.0, np.nan], np.float32)}, r"image_size' must be two positive sizes"),
        ({"image_size": None}, r"missing key 'image_size'"),
    ],
)
def test_a_bad_fits_file_is_named_with_its_key_and_nothing_is_written(fits_a, tmp_path, change, message):
    bad = rewrite_npz(fits_a, tmp_path / "bad.npz", **change)
    out = tmp_path / "r.html"
    out.write_text("old report")
    with pytest.raises(BundleBodyError, match=r"bad\.npz.*" + message):
        report_mod.write_report([bad], out)
    assert out.read_text() == "old report"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npz", "r.html"]


def test_an_empty_track_is_refused(fits_a, tmp_path):
    data = npz_arrays(fits_a)
    empty = {k: (v[:0] if v.ndim and v.shape[0] == T_FRAMES and k not in ("image_size",) else v) for k, v in data.items()}
    path = tmp_path / "empty.npz"
    np.savez(path, **empty)
    with pytest.raises(BundleBodyError, match=r"empty\.npz.*(0 frames|empty)"):
        report_mod.write_report([path], tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()
