"""The option checks every command makes before any work (``bundlebody.cli_common``): each refuses bad input with
one error naming the option, and passes what is good."""

from __future__ import annotations

import pytest
import typer

from bundlebody.cli_common import (
    check_lifter,
    check_max_iters,
    check_out_dir,
    check_out_file,
    fail,
    focal_option,
    initialiser,
)
from bundlebody.errors import BundleBodyError


def test_fail_prints_one_line_and_exits_2(capsys):
    with pytest.raises(typer.Exit) as exit_info:
        fail(BundleBodyError("no frames", where="clip.json"))
    assert exit_info.value.exit_code == 2
    assert capsys.readouterr().err.strip().splitlines() == ["error: clip.json: no frames"]


def test_check_out_dir(tmp_path):
    check_out_dir(tmp_path / "new" / "deeper")  # creatable: fine, nothing made yet
    assert not (tmp_path / "new").exists()
    check_out_dir(tmp_path)  # an existing folder
    file = tmp_path / "a.txt"
    file.write_text("x")
    with pytest.raises(BundleBodyError, match="is not a folder") as error:
        check_out_dir(file, "--work")
    assert error.value.where == "--work"
    with pytest.raises(BundleBodyError, match="is a file, not a folder"):
        check_out_dir(file / "below")


def test_check_out_file(tmp_path):
    check_out_file(None)
    check_out_file(tmp_path / "sub" / "d.npz")
    with pytest.raises(BundleBodyError, match="is a folder; give a file name") as error:
        check_out_file(tmp_path, "--json")
    assert error.value.where == "--json"


@pytest.mark.parametrize("bad", [0, -3, 10**9 + 1])
def test_check_max_iters_refuses(bad):
    with pytest.raises(BundleBodyError, match="positive integer") as error:
        check_max_iters(bad)
    assert error.value.where == "--max-iters"


def test_check_max_iters_passes():
    for good in (None, 1, 10**9):
        check_max_iters(good)


def test_focal_option():
    assert focal_option("none", (640, 480)) is None
    assert focal_option("auto", (640, 480)) == 640.0
    assert focal_option("800", (640, 480)) == 800.0
    for bad in ("wide", "-5", "inf", "nan"):
        with pytest.raises(BundleBodyError, match="focal must be") as error:
            focal_option(bad, (640, 480))
        assert error.value.where == "--focal"


def test_initialiser_dispatch(tmp_path):
    from bundlebody.fitting import rest_initialisation
    from bundlebody.init.lifter import LifterInitialiser

    assert initialiser("rest") is rest_initialisation
    assert isinstance(initialiser("lifter"), LifterInitialiser)
    assert callable(initialiser(f"file:{tmp_path / 'init.npz'}"))  # read when called, checked there
    with pytest.raises(BundleBodyError, match="unknown initialisation 'smart'") as error:
        initialiser("smart")
    assert error.value.where == "--init"


def test_check_lifter(tmp_path):
    check_lifter(None)
    with pytest.raises(BundleBodyError, match="--init is 'rest'") as error:
        check_lifter(tmp_path / "l.pt", "rest")
    assert error.value.where == "--lifter"
    bad = tmp_path / "l.pt"
    bad.write_bytes(b"not a lifter")
    with pytest.raises(BundleBodyError):
        check_lifter(bad)
