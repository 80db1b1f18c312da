"""``bundlebody dataset build | stats | show`` (bundlebody.cli_dataset) through typer's CliRunner: every bad
option of ``build`` is a one-line error with exit code 2 before anything is written (tests/dataset/test_engine.py
covers --workers, --clip-seconds, --enorm-threshold nan, --lifter folder and --detect-every with yolo); and, on a
dataset built from an unreadable video (one failed row: no clip to fit, so no Ray cluster starts), ``stats``
prints the counts and writes the histogram and ``show`` names the clip it cannot show and why."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bundlebody.cli import app
from cli_output import one_line_error

runner = CliRunner()


@pytest.fixture(scope="module")
def junk_inputs(tmp_path_factory) -> Path:
    """A folder holding one file named like a video that is not one: every clip fails before any fit."""
    folder = tmp_path_factory.mktemp("inputs")
    (folder / "junk.mp4").write_bytes(b"this is not a video file")
    return folder


@pytest.fixture(scope="module")
def failed_dataset(junk_inputs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("datasets") / "D"
    result = runner.invoke(app, ["dataset", "build", str(junk_inputs), "--out", str(out), "--clip-seconds", "1", "--quiet"])
    assert result.exit_code == 0, result.output
    assert "1 clips (1 failed), 0 of 0 tracks selected, 0 inlier frames" in result.output
    return out



def _bad_files(tmp_path: Path) -> dict[str, Path]:
    junk_npz = tmp_path / "junk.npz"
    junk_npz.write_bytes(b"PK\x03\x04 not really a zip")
    junk_pt = tmp_path / "junk.pt"
    junk_pt.write_bytes(b"not a torch file")
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[solver\nmax_iterations = 3\n")
    return {"npz": junk_npz, "pt": junk_pt, "toml": bad_toml}


BAD_OPTIONS = [
    (["--backend", "openpose"], ["--backend", "unknown backend 'openpose' (blazepose | yolo)"]),
    (["--detect-every", "20000"], ["--detect-every", "10,000"]),
    (["--detect-every", "-1"], ["--detect-every", "got -1"]),
    (["--clip-seconds", "0"], ["--clip-seconds", "must be > 0, got 0.0"]),
    (["--workers", "-3"], ["--workers", "must be >= 1, got -3"]),
    (["--max-people", "0"], ["selection", "max_people must be >= 1, got 0"]),
    (["--min-track-frames", "0"], ["selection", "min_track_frames must be >= 1, got 0"]),
    (["--enorm-threshold", "-0.5"], ["selection", "enorm_threshold must be a finite number >= 0"]),
    (["--preset", "coco"], ["--preset", "unknown preset 'coco'"]),
    (["--prior", "{tmp}/nope.npz"], ["--prior", "nope.npz", "not a file"]),
    (["--prior", "{npz}"], ["junk.npz"]),
    (["--lifter", "{pt}"], ["junk.pt"]),
    (["--config", "{tmp}/missing.toml"], ["missing.toml", "settings file not found"]),
    (["--config", "{toml}"], ["bad.toml", "not valid TOML"]),
    (["--config", "{tmp}"], ["is a folder, expected a TOML settings file"]),
]


@pytest.mark.parametrize("extra, needles", BAD_OPTIONS, ids=[" ".join(e[0]).split("/")[0] for e in BAD_OPTIONS])
def test_a_bad_build_option_is_one_line_and_nothing_is_written(junk_inputs, tmp_path, extra, needles):
    files = _bad_files(tmp_path)
    extra = [a.format(tmp=tmp_path, **files) for a in extra]
    out = tmp_path / "D"
    result = runner.invoke(app, ["dataset", "build", str(junk_inputs), "--out", str(out), "--quiet", *extra])
    one_line_error(result, *needles)
    assert not out.exists()  # refused before the dataset folder is created


def test_an_out_path_that_is_a_file_or_a_foreign_folder_is_refused_and_left_alone(junk_inputs, tmp_path):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me")
    one_line_error(runner.invoke(app, ["dataset", "build", str(junk_inputs), "--out", str(a_file), "--quiet"]),
                    f"--out {a_file}", "exists and is not a folder")  # fmt: skip
    assert a_file.read_text() == "keep me"
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "a.jpg").write_bytes(b"x")
    one_line_error(runner.invoke(app, ["dataset", "build", str(junk_inputs), "--out", str(foreign), "--quiet"]),
                    f"--out {foreign}", "not a bundlebody dataset (refusing to write into it)")  # fmt: skip
    assert sorted(p.name for p in foreign.iterdir()) == ["a.jpg"]


def test_a_missing_input_is_named(junk_inputs, tmp_path):
    missing = tmp_path / "nowhere.mp4"
    one_line_error(runner.invoke(app, ["dataset", "build", str(junk_inputs), str(missing), "--out", str(tmp_path / "D"), "--quiet"]),
                    f"{missing}: no such file or folder")  # fmt: skip


def test_a_missing_input_leaves_no_dataset_folder_behind(tmp_path):
    out = tmp_path / "D"
    result = runner.invoke(app, ["dataset", "build", str(tmp_path / "nowhere.mp4"), "--out", str(out), "--quiet"])
    assert result.exit_code == 2
    assert not out.exists()


def test_a_bad_focal_is_refused_before_any_work(tmp_path):
    empty = tmp_path / "no_inputs"
    empty.mkdir()
    out = tmp_path / "D"
    result = runner.invoke(app, ["dataset", "build", str(empty), "--out", str(out), "--quiet", "--focal", "banana"])
    one_line_error(result, "--focal")
    assert not out.exists()


# ---------------------------------------------------------------------------------- stats, show


def test_stats_prints_the_counts_and_writes_the_histogram(failed_dataset, tmp_path):
    plot = tmp_path / "hist.png"
    result = runner.invoke(app, ["dataset", "stats", str(failed_dataset), "--plot", str(plot)])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0].startswith(f"dataset {failed_dataset}")
    counts = {line.rsplit(None, 1)[0].strip(): line.rsplit(None, 1)[1] for line in lines[1:8]}
    assert counts["videos (clips)"] == "1" and counts["videos failed"] == "1" and counts["selected tracks"] == "0"
    assert "junk.mp4: not a readable video file" in result.output
    assert lines[-1] == f"wrote {plot}" and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((failed_dataset / "dataset.json").read_text())
    assert summary["counts"]["videos_failed"] == 1
    default = runner.invoke(app, ["dataset", "stats", str(failed_dataset)])
    assert default.exit_code == 0 and (failed_dataset / "enorm_histogram.png").is_file()


def test_stats_of_a_folder_that_is_not_a_dataset_is_one_line(tmp_path):
    one_line_error(runner.invoke(app, ["dataset", "stats", str(tmp_path)]), "not a compiled bundlebody dataset")
    one_line_error(runner.invoke(app, ["dataset", "stats", str(tmp_path / "missing")]), str(tmp_path / "missing"))


def test_show_names_an_unknown_clip_and_why_a_failed_clip_has_nothing_to_show(failed_dataset, tmp_path):
    import pyarrow.parquet as pq

    video_id = pq.read_table(failed_dataset / "clips.parquet", columns=["video_id"]).column("video_id")[0].as_py()
    text = one_line_error(runner.invoke(app, ["dataset", "show", str(failed_dataset), "walk-0000"]), str(failed_dataset))
    assert "no clip 'walk-0000' in this dataset" in text and video_id in text  # an example of a real id
    out = tmp_path / "page.html"
    text = one_line_error(runner.invoke(app, ["dataset", "show", str(failed_dataset), video_id, "--out", str(out)]))
    assert f"clip {video_id!r} has no fitted track (failed" in text and "not a readable video file" in text
    assert not out.exists()
    one_line_error(runner.invoke(app, ["dataset", "show", str(tmp_path / "missing"), "x"]), str(tmp_path / "missing"))


def test_the_dataset_group_lists_its_commands():
    result = runner.invoke(app, ["dataset", "--help"])
    assert result.exit_code == 0
    for command in ("build", "stats", "show"):
        assert command in result.output
