"""The fits file: version 2 keys (first_frame, observed), old files still read, hostile values refused in one
line, and write_fit all or nothing (issue 14)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from npz_files import rewrite_npz
from synthetic_people import person

from bundlebody.cli import app
from bundlebody.config import PRESETS
from bundlebody.errors import BundleBodyError
from bundlebody.fitting import fit_keypoints
from bundlebody.io.fits import FORMAT_VERSION, read_fits, write_fit

runner = CliRunner()


@pytest.fixture(scope="module")
def small_fit(anny32):
    keypoints = torch.from_numpy(np.stack([person(320 + 2 * t, 260.0, phase=0.3 * t) for t in range(6)]))
    keypoints[2, :, 2] = 0.0  # a frame without a detection
    return fit_keypoints(anny32, keypoints, (640.0, 480.0), PRESETS["h36m"], "none")


@pytest.fixture()
def fits_path(small_fit, anny32, tmp_path):
    npz, _ = write_fit(tmp_path / "fit", small_fit, anny32, fps=10.0)
    return npz


def _rewrite(path, **changes):
    return rewrite_npz(path, path.with_name("changed.npz"), **changes)


def test_version_2_marks_observed_frames_and_first_frame(fits_path):
    data = read_fits(fits_path)
    assert int(data["format_version"]) == FORMAT_VERSION == 2
    assert int(data["first_frame"]) == 0
    np.testing.assert_array_equal(data["observed"], [True, True, False, True, True, True])


def test_write_fit_records_a_span(small_fit, anny32, tmp_path):
    observed = np.array([1, 0, 0, 1, 1, 1], bool)
    npz, summary = write_fit(tmp_path / "span", small_fit, anny32, observed=observed, first_frame=38)
    data = read_fits(npz)
    assert int(data["first_frame"]) == 38 and data["observed"].tolist() == observed.tolist()
    assert json.loads(summary.read_text())["first_frame"] == 38


def test_version_1_files_are_still_read(fits_path):
    old = _rewrite(fits_path, format_version=np.array(1), first_frame=None, observed=None)
    data = read_fits(old)
    assert int(data["first_frame"]) == 0
    np.testing.assert_array_equal(data["observed"], [True, True, False, True, True, True])


@pytest.mark.parametrize(
    "key, value",
    [("format_version", np.array("1")), ("fps", np.array("ten")), ("focal_px", np.array("wide")), ("E_norm", np.array("low")),
     ("fps", np.array([10.0, 20.0])), ("camera", np.zeros((6, 3), complex)), ("first_frame", np.array(-3)),
     ("observed", np.ones(5, bool)), ("keypoints3d", np.zeros((5, 17, 3))), ("fps", np.array(-10.0))],
)
@pytest.mark.parametrize("command", ["export", "view", "report"])
def test_hostile_values_give_a_one_line_error_in_every_reader(fits_path, key, value, command, tmp_path):
    bad = _rewrite(fits_path, **{key: value})
    with pytest.raises(BundleBodyError, match=key):
        read_fits(bad)
    args = {"export": ["export", str(bad), "--format", "csv", "--out", str(tmp_path / "x.csv")],
            "view": ["view", str(bad), "--no-mesh", "--out", str(tmp_path / "x.html")],
            "report": ["report", str(bad), "--out", str(tmp_path / "r.html")]}[command]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code != 0 and result.exception is None or isinstance(result.exception, SystemExit), result.exception
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "changed.npz" in lines[0], result.output
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "x.html").exists() and not (tmp_path / "r.html").exists()


def test_unsupported_version_names_what_is_read(fits_path):
    with pytest.raises(BundleBodyError, match="reads versions 1, 2"):
        read_fits(_rewrite(fits_path, format_version=np.array(7)))


def test_a_summary_that_cannot_be_serialised_leaves_the_old_pair(small_fit, anny32, tmp_path):
    folder = tmp_path / "fit"
    npz, summary = write_fit(folder, small_fit, anny32, fps=10.0)
    before = (npz.read_bytes(), summary.read_text())
    with pytest.raises(BundleBodyError, match="nothing was written"):  # e.g. a NaN that reached the settings
        write_fit(folder, small_fit, anny32, fps=25.0, extra_summary={"prior_weight": float("nan")})
    assert (npz.read_bytes(), summary.read_text()) == before
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")) == ["fit"]


def test_write_fit_replaces_the_whole_pair_and_refuses_foreign_folders(small_fit, anny32, tmp_path):
    folder = tmp_path / "fit"
    write_fit(folder, small_fit, anny32, fps=10.0)
    write_fit(folder, small_fit, anny32, fps=25.0)
    assert float(read_fits(folder / "fits.npz")["fps"]) == 25.0
    assert sorted(p.name for p in folder.iterdir()) == ["fits.npz", "summary.json"]
    (folder / "fits.bvh").write_text("an export of the old fit")  # derived from the old fit: replaced with it
    write_fit(folder, small_fit, anny32, fps=10.0)
    assert sorted(p.name for p in folder.iterdir()) == ["fits.npz", "summary.json"]
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(BundleBodyError, match="notes.txt"):
        write_fit(folder, small_fit, anny32)
    assert (folder / "notes.txt").read_text() == "mine"
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(BundleBodyError, match="not a folder"):
        write_fit(a_file, small_fit, anny32)
    with pytest.raises(BundleBodyError, match="is a file"):
        write_fit(a_file / "below", small_fit, anny32)


def test_a_second_writer_fails_while_the_first_holds_the_lock(small_fit, anny32, tmp_path):
    from bundlebody.io.atomic import ResultFolder

    folder = tmp_path / "fit"
    with ResultFolder(folder, {"fits.npz", "summary.json"}):
        with pytest.raises(BundleBodyError, match="another bundlebody run") as error:
            write_fit(folder, small_fit, anny32)
        assert str(folder) in str(error.value)
