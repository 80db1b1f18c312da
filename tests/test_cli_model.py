"""``bundlebody.cli_model``: ``convert_model_file`` and ``bundlebody model import``.

Model files are synthetic (``tests/smpl_synthetic.py``: random arrays in the official SMPL layout, written
as a chumpy-era pickle or a plain npz), never a real SMPL file. Checked: the converted npz holds plain
arrays only, equal to the loader's reading of the source, and builds the same body; what is returned and
printed matches what is written; non-SMPL, hostile and unreadable inputs end in one ``error:`` line with
exit code 2, run nothing and leave the output path as it was. (``tests/body/test_smpl_hostile.py`` covers
the unpickler's payloads one by one.)
"""

from __future__ import annotations

import os
import pickle
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parent))

from smpl_synthetic import FACE_IDS, dense_arrays, synthetic_arrays, write_chumpy_pickle, write_npz  # noqa: E402

from bundlebody.body.smpl import SmplBody, load_smpl_arrays  # noqa: E402
from bundlebody.cli import app  # noqa: E402
from bundlebody.cli_model import convert_model_file  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from cli_output import one_line_error  # noqa: E402

runner = CliRunner()


class _Call:
    """Pickles as ``func(*args)``: what a hostile model file would run under an ordinary unpickler."""

    def __init__(self, func, args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


@pytest.fixture(scope="module")
def arrays():
    return synthetic_arrays(24, n_vertices=300, n_shape=20, seed=4)


@pytest.fixture(scope="module")
def pkl(tmp_path_factory, arrays) -> Path:
    return write_chumpy_pickle(arrays, tmp_path_factory.mktemp("model") / "model.pkl")



def _import(source: Path, out: Path):
    return runner.invoke(app, ["model", "import", str(source), "--out", str(out)])


# ------------------------------------------------------------------------------------- convert_model_file


def test_a_chumpy_pickle_becomes_plain_arrays_equal_to_the_loaders(pkl, tmp_path):
    out = tmp_path / "model.npz"
    shapes = convert_model_file(pkl, out)
    loaded = load_smpl_arrays(pkl)
    with np.load(out, allow_pickle=False) as z:  # nothing pickled: loads without allow_pickle
        assert sorted(z.files) == sorted(shapes) == sorted(loaded)
        for key in z.files:
            assert not z[key].dtype.hasobject, key
            assert tuple(z[key].shape) == shapes[key], key
            np.testing.assert_array_equal(z[key], np.asarray(loaded[key]), err_msg=key)
        assert str(z["bs_style"]) == "lbs" and str(z["bs_type"]) == "lrotmin"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]  # written atomically, nothing beside it


def test_the_converted_file_builds_the_same_body_as_the_pickle(pkl, tmp_path):
    out = tmp_path / "model.npz"
    convert_model_file(pkl, out)
    a = SmplBody(pkl, face_vertex_ids=FACE_IDS, dtype=torch.float64)
    b = SmplBody(out, face_vertex_ids=FACE_IDS, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    shape = torch.randn(a.shape_dim, generator=g, dtype=torch.float64)
    pose = 0.3 * torch.randn(2, len(a.optimised_bones), 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        va, vb = a.forward(shape, pose), b.forward(shape, pose)
    torch.testing.assert_close(va.vertices, vb.vertices, rtol=0, atol=0)
    torch.testing.assert_close(va.keypoints, vb.keypoints, rtol=0, atol=0)


def test_an_npz_source_keeps_its_arrays_and_drops_keys_that_are_not_names(arrays, tmp_path):
    source = write_npz(arrays, tmp_path / "src.npz")
    with np.load(source) as z:
        content = {k: z[k] for k in z.files}
    content["not a name"] = np.arange(3)
    content["1st"] = np.arange(2)
    np.savez(source, **content)
    out = tmp_path / "out.npz"
    shapes = convert_model_file(source, out)
    assert "not a name" not in shapes and "1st" not in shapes
    with np.load(out, allow_pickle=False) as z:
        assert sorted(z.files) == sorted(shapes)
        dense = dense_arrays(arrays)
        for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f"):
            np.testing.assert_array_equal(z[key], dense[key], err_msg=key)


def test_an_existing_folder_as_out_is_refused(pkl, tmp_path):
    folder = tmp_path / "out.npz"
    folder.mkdir()
    with pytest.raises(BundleBodyError, match=r"out\.npz: exists and is not a file"):
        convert_model_file(pkl, folder)
    assert folder.is_dir() and not any(folder.iterdir())
    one_line_error(_import(pkl, folder), "exists and is not a file")


# ------------------------------------------------------------------------------------- bundlebody model import


def test_cli_import_says_what_it_wrote(pkl, tmp_path):
    out = tmp_path / "model.npz"
    out.write_bytes(b"an older conversion")
    result = _import(pkl, out)
    assert result.exit_code == 0, result.output
    with np.load(out, allow_pickle=False) as z:
        keys = sorted(z.files)
    assert result.output.strip() == f"wrote {out} ({len(keys)} arrays; {', '.join(keys)})"


def _hostile_sources(folder: Path, arrays: dict) -> dict[str, tuple[Path, str]]:
    base = dense_arrays(arrays)
    marker = folder / "pwned"
    sources = {
        "os_system": ({**base, "v_template": _Call(os.system, (f"touch {marker}",))}, "'v_template' cannot be read"),
        "eval": ({**base, "weights": _Call(eval, (f"open({str(marker)!r}, 'w')",))}, "'weights' cannot be read"),
        "a_list": ([base["v_template"], base["f"]], "holds a value of type list, not a dict of arrays"),
        "a_number": (42, "not a dict of arrays"),
        "not_smpl": ({"vertices": base["v_template"], "faces": base["f"]}, "missing key 'v_template'"),
        "bad_shape": ({**base, "weights": base["weights"][:, :5]}, "key 'weights' has shape"),
    }
    out = {}
    for name, (obj, fragment) in sources.items():
        path = folder / f"{name}.pkl"
        path.write_bytes(pickle.dumps(obj, protocol=2))
        out[name] = (path, fragment)
    garbage = folder / "garbage.pkl"
    garbage.write_bytes(b"\x80\x02}q\x00(X\x01\x00\x00\x00a" + bytes(range(200)))  # a pickle cut and scrambled
    out["garbage"] = (garbage, "not a readable SMPL model file")
    broken_zip = folder / "broken.npz"
    with zipfile.ZipFile(broken_zip, "w") as z:
        z.writestr("notes.txt", "no arrays")
    out["broken_zip"] = (broken_zip, "not a readable SMPL model file")
    out["missing"] = (folder / "absent.pkl", "SMPL model file not found")
    return out


@pytest.mark.parametrize("name", ["os_system", "eval", "a_list", "a_number", "not_smpl", "bad_shape", "garbage", "broken_zip", "missing"])
def test_cli_import_refuses_non_smpl_and_hostile_files_in_one_line(arrays, tmp_path, name):
    sources = tmp_path / "sources"
    sources.mkdir()
    source, fragment = _hostile_sources(sources, arrays)[name]
    out = tmp_path / "out" / "model.npz"
    out.parent.mkdir()
    out.write_bytes(b"previous conversion")
    line = one_line_error(_import(source, out), fragment, source.name)
    assert "Traceback" not in line
    assert not (sources / "pwned").exists()  # nothing in the file ran
    assert out.read_bytes() == b"previous conversion"  # the old output is untouched
    assert sorted(p.name for p in out.parent.iterdir()) == ["model.npz"]
