"""``--lifter PATH`` where a lifter initialises, ``doctor``'s lifter line, ``benchmark mocap
--write-observations`` (an unlabelled pool made with the user's own commands) and ``init train
--pseudo-labels``'s refusals (issue 13 item 2)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from bundlebody.cli import app
from bundlebody.init.lifter import default_lifter_path
from bundlebody.io.fits import read_fits
from bundlebody.io.keypoints import read_keypoints

runner = CliRunner()
SEQUENCE = "mocap/npz/cmu_convseq2seq/test_walking_10.npz"


@pytest.fixture(scope="module")
def observations(shared_data, tmp_path_factory, anny32):
    """``benchmark mocap --rows init --write-observations``: one sequence's detector-like 2D, 20 frames."""
    folder = tmp_path_factory.mktemp("obs")
    report = folder / "report.json"
    result = runner.invoke(app, ["benchmark", "mocap", str(shared_data / SEQUENCE), "--rows", "init", "--max-frames", "20",
                                 "--quiet", "--json", str(report), "--write-observations", str(folder / "pool")])  # fmt: skip
    assert result.exit_code == 0, result.output
    return folder


def test_written_observations_are_the_benchmarks_clip(observations, shared_data, anny32):
    from bundlebody.experiments.mocap_benchmark import make_benchmark_clip

    written = observations / "pool" / "test_walking_10.json"
    assert written.is_file() and sorted(p.name for p in (observations / "pool").iterdir()) == ["test_walking_10.json"]
    seq = read_keypoints(written)
    clip = make_benchmark_clip(anny32, shared_data / SEQUENCE, "detector", 10.0, seed=0, max_frames=20)
    assert seq.num_frames == 20 and tuple(seq.image_size) == (1280, 720) and seq.fps == pytest.approx(10.0)
    kp = seq.best_person()
    seen = clip.observations[..., 2] > 0
    np.testing.assert_allclose(np.asarray(kp)[..., :2][seen], clip.observations[..., :2][seen], atol=1e-3)
    assert "keypoints_3d" not in written.read_text()  # an unlabelled pool: no truth in the file
    report = json.loads((observations / "report.json").read_text())
    assert report["lifter"] == "shipped"


def test_fit_with_a_given_lifter_equals_the_default(observations, tmp_path):
    keypoints = observations / "pool" / "test_walking_10.json"
    copy = tmp_path / "my_lifter.pt"
    shutil.copy(default_lifter_path(), copy)
    runs = {}
    for name, extra in (("default", []), ("given", ["--lifter", str(copy)])):
        out = tmp_path / name
        result = runner.invoke(app, ["fit", str(keypoints), "--out", str(out), "--max-iters", "3", "--quiet", *extra])
        assert result.exit_code == 0, result.output
        runs[name] = read_fits(out / "fits.npz")
    np.testing.assert_allclose(runs["given"]["pose"], runs["default"]["pose"], atol=1e-6)
    assert np.abs(runs["given"]["pose"]).max() > 0.05  # a real pose, not the rest pose


def test_bad_lifter_is_a_one_line_error_and_writes_nothing(observations, tmp_path):
    keypoints = observations / "pool" / "test_walking_10.json"
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a lifter")
    for extra, needle in ((["--lifter", str(tmp_path / "missing.pt")], "missing.pt"), (["--lifter", str(junk)], "junk.pt"),
                          (["--lifter", str(default_lifter_path()), "--init", "rest"], "--init")):  # fmt: skip
        out = tmp_path / "out"
        result = runner.invoke(app, ["fit", str(keypoints), "--out", str(out), "--quiet", *extra])
        assert result.exit_code != 0
        assert needle in result.output and "Traceback" not in result.output, result.output
        assert not out.exists()


def test_doctor_names_the_lifter_in_use():
    result = runner.invoke(app, ["doctor"])
    assert result.exit_code == 0
    assert f"lifter in use: {default_lifter_path()}" in result.output


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--pseudo-fraction", "0"], "--pseudo-fraction"),
        (["--pseudo-fraction", "1.5"], "--pseudo-fraction"),
        (["--pseudo-loss", "l2"], "--pseudo-loss"),
        (["--pseudo-weight", "0"], "--pseudo-weight"),
        (["--pseudo-weight", "nan"], "--pseudo-weight"),
        (["--out", str(default_lifter_path())], "shipped lifter"),
        (["--batch", "0"], "--batch"),  # an empty batch was a reshape traceback inside the network
        (["--batch", "100000"], "--batch"),
        (["--steps", "0"], "--steps"),
        (["--pseudo-teacher", "-1"], "--pseudo-teacher"),
        (["--pseudo-teacher", "inf"], "--pseudo-teacher"),
        (["--pseudo-prior", "-1"], "--pseudo-prior"),
        (["--pseudo-prior", "nan"], "--pseudo-prior"),
    ],
)
def test_init_train_refuses_bad_pseudo_label_options(tmp_path, extra, needle):
    fake = tmp_path / "not_a_dataset"
    fake.mkdir()
    args = ["init", "train", "--pseudo-labels", str(fake), "--out", str(tmp_path / "l.pt"), *extra]
    result = runner.invoke(app, args)
    assert result.exit_code != 0 and needle in result.output, result.output
    assert not (tmp_path / "l.pt").exists()


def test_init_train_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    fake = tmp_path / "not_a_dataset"
    fake.mkdir()
    result = runner.invoke(app, ["init", "train", "--pseudo-labels", str(fake), "--out", str(tmp_path / "l.pt")])
    assert result.exit_code != 0 and "not_a_dataset" in result.output and "Traceback" not in result.output, result.output


@pytest.mark.parametrize("option, suffix", [("--lifter", ".pt"), ("--prior", ".npz")])
def test_dataset_build_reads_lifter_and_prior_before_starting(observations, tmp_path, option, suffix):
    """A broken file is one error before the cluster starts, not one failed row per clip."""
    junk = tmp_path / f"junk{suffix}"
    junk.write_bytes(b"not a model file")
    out = tmp_path / "D"
    result = runner.invoke(app, ["dataset", "build", str(observations / "pool"), "--out", str(out), option, str(junk)])
    assert result.exit_code != 0 and junk.name in result.output and "Traceback" not in result.output, result.output
    assert not out.exists()
