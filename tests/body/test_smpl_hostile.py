"""Crafted SMPL model files (pickles and npz object arrays) must not create, write, truncate or run anything.

Each payload names a global that, called by an ordinary unpickler, touches the disk (numpy.memmap in every
mode, numpy.save, numpy.lib.format.open_memmap, ndarray.tofile through _reconstruct of a subclass, ...). The
loader must end in a one-line BundleBodyError or drop the key, and the folder must be byte-for-byte as before.
"""

from __future__ import annotations

import io
import pickle
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smpl_synthetic import dense_arrays, synthetic_arrays  # noqa: E402

from bundlebody.body.smpl import MAX_MODEL_BYTES, load_smpl_arrays  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402


class _Call:
    """Pickles as ``func(*args)`` (then ``obj.__setstate__(state)`` when a state is given)."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _payloads(target: Path, victim: Path, site: Path) -> dict[str, object]:
    from numpy._core.multiarray import _reconstruct

    return {
        "memmap_create": _Call(np.memmap, (str(target), np.uint8, "w+", 0, (64,))),
        "memmap_truncate": _Call(np.memmap, (str(victim), np.uint8, "w+", 0, (4,))),
        "memmap_clobber": _Call(np.memmap, (str(victim), np.uint8, "r+", 0, (4,)),
                                (1, (4,), np.dtype(np.uint8), False, b"EVIL")),  # fmt: skip
        "memmap_pth": _Call(np.memmap, (str(site / "evil.pth"), np.uint8, "w+", 0, (32,)),
                            (1, (32,), np.dtype(np.uint8), False, b"import os; os.system('true')  #\n"[:32])),  # fmt: skip
        "reconstruct_memmap": _Call(_reconstruct, (np.memmap, (0,), b"b")),
        "open_memmap": _Call(np.lib.format.open_memmap, (str(target), "w+", np.uint8, (8,))),
        "numpy_save": _Call(np.save, (str(target), np.arange(3))),
        "savetxt": _Call(np.savetxt, (str(victim), np.arange(3))),
        "fromfile": _Call(np.fromfile, (str(victim),)),
        "numpy_load": _Call(np.load, (str(victim),)),
        "bytearray_bomb": _Call(bytearray, (1 << 40,)),
        "dtype_of_memmap": _Call(np.dtype, (np.memmap,)),
        "getattr": _Call(getattr, (_Call(np.dtype, ("f8",)), "newbyteorder")),
        "open": _Call(open, (str(target), "w")),
    }


@pytest.fixture(scope="module")
def base():
    return dense_arrays(synthetic_arrays(24))


@pytest.mark.parametrize("key", ["weights", "extra"])
@pytest.mark.parametrize(
    "payload",
    ["memmap_create", "memmap_truncate", "memmap_clobber", "memmap_pth", "reconstruct_memmap", "open_memmap",
     "numpy_save", "savetxt", "fromfile", "numpy_load", "bytearray_bomb", "dtype_of_memmap", "getattr", "open"],
)  # fmt: skip
@pytest.mark.parametrize("protocol", [2, 5])
def test_pickle_payloads_touch_nothing(base, tmp_path, payload, key, protocol):
    """A payload is a one-line error naming the file, or (in a key the model does not need) dropped."""
    site = tmp_path / "site-packages"
    site.mkdir()
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"precious data, must stay")
    target = tmp_path / "created.bin"
    model = tmp_path / "model.pkl"
    model.write_bytes(pickle.dumps({**base, key: _payloads(target, victim, site)[payload]}, protocol=protocol))
    before = _snapshot(tmp_path)
    try:
        loaded = load_smpl_arrays(model)
    except BundleBodyError as error:  # the whole file refused (a refused call stops the unpickler) ...
        assert str(error).startswith(str(model)) and "\n" not in str(error)
        assert "refused" in str(error) or "cannot be read" in str(error)
    else:  # ... or the inert placeholder dropped with its key; a required key never loads
        assert key == "extra" and "extra" not in loaded and loaded["weights"].shape == base["weights"].shape
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("payload", ["memmap_create", "memmap_clobber", "memmap_pth", "reconstruct_memmap", "numpy_save"])
def test_npz_object_array_payloads_touch_nothing(base, tmp_path, payload):
    """An object array inside a model .npz goes through the same allow-list."""
    site = tmp_path / "site-packages"
    site.mkdir()
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"precious data, must stay")
    target = tmp_path / "created.bin"
    model = tmp_path / "model.npz"
    evil = np.empty((), dtype=object)
    evil[()] = _payloads(target, victim, site)[payload]
    np.savez(model, **{k: (np.array(v) if isinstance(v, str) else v) for k, v in base.items() if k != "weights"}, weights=evil)
    before = _snapshot(tmp_path)
    with pytest.raises(BundleBodyError, match=r"model\.npz"):
        load_smpl_arrays(model)
    assert _snapshot(tmp_path) == before


def test_plain_numpy_pickles_still_load(tmp_path):
    """What the allow-list lets through: arrays of every plain dtype, scalars, object arrays, bytes, protocols 2-5."""
    content = {
        "f8": np.arange(6.0).reshape(2, 3), "f4_fortran": np.asfortranarray(np.ones((3, 2), np.float32)),
        "i8": np.arange(4), "u4": np.arange(3, dtype=np.uint32), "bool": np.array([True, False]),
        "scalar": np.float64(2.5), "strings": np.array(["a", "bc"]), "text": "lbs", "raw": b"xy",
    }  # fmt: skip
    for protocol in (2, 3, 4, 5):
        path = tmp_path / f"plain{protocol}.pkl"
        path.write_bytes(pickle.dumps(content, protocol=protocol))
        got = load_smpl_arrays(path)
        for name in ("f8", "f4_fortran", "i8", "u4", "bool", "strings"):
            np.testing.assert_array_equal(got[name], content[name], err_msg=f"protocol {protocol} {name}")
            assert got[name].dtype == content[name].dtype
        assert float(got["scalar"]) == 2.5 and got["text"] == "lbs" and got["raw"] == "xy"


def test_reconstruct_of_a_non_empty_shape_is_refused(base, tmp_path):
    """numpy pickles always reconstruct (0,)-shaped arrays; a huge declared shape could allocate."""
    from numpy._core.multiarray import _reconstruct

    model = tmp_path / "model.pkl"
    model.write_bytes(pickle.dumps({**base, "weights": _Call(_reconstruct, (np.ndarray, (1 << 40,), b"b"))}, protocol=2))
    with pytest.raises(BundleBodyError, match="elements is more than a model file holds"):
        load_smpl_arrays(model)


def test_zip_bomb_npz_is_refused_before_decompressing(tmp_path):
    """A small npz whose member declares more than a model file holds is refused from its directory."""
    model = tmp_path / "bomb.npz"
    with zipfile.ZipFile(model, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("weights.npy", "w", force_zip64=True) as member:
            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (MAX_MODEL_BYTES // 8 + 1,)})
            member.write(header.getvalue())
            chunk = bytes(1 << 20)
            for _ in range(MAX_MODEL_BYTES // len(chunk) + 1):
                member.write(chunk)
    assert model.stat().st_size < 8 << 20
    with pytest.raises(BundleBodyError, match=r"bomb\.npz.*more than a model file holds"):
        load_smpl_arrays(model)


def test_npy_header_declaring_a_huge_array_is_refused(tmp_path):
    model = tmp_path / "huge.npz"
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (1 << 36,)})
    with zipfile.ZipFile(model, "w") as zf:
        zf.writestr("weights.npy", header.getvalue() + bytes(64))
    with pytest.raises(BundleBodyError, match=r"huge\.npz.*elements is more than a model file holds"):
        load_smpl_arrays(model)


def test_the_payloads_are_real(tmp_path):
    """The same streams, loaded by an ordinary unpickler, do create, truncate and clobber files."""
    site = tmp_path / "site"
    site.mkdir()
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"precious data, must stay")
    target = tmp_path / "created.bin"
    payloads = _payloads(target, victim, site)
    pickle.loads(pickle.dumps(payloads["memmap_create"], protocol=2))
    assert target.exists()
    pickle.loads(pickle.dumps(payloads["memmap_truncate"], protocol=2))
    assert victim.stat().st_size == 4
    pickle.loads(pickle.dumps(payloads["memmap_pth"], protocol=2))
    assert (site / "evil.pth").exists()


def test_model_import_writes_a_plain_npz_that_loads_identically(base, tmp_path):
    """``bundlebody model import``: a chumpy-era pickle becomes an npz without object arrays, same arrays."""
    from typer.testing import CliRunner

    from bundlebody.cli import app

    source = tmp_path / "model.pkl"
    source.write_bytes(pickle.dumps({**base, "junk": _Call(np.memmap, (str(tmp_path / "x"), np.uint8, "w+", 0, (4,)))}, protocol=2))
    out = tmp_path / "model.npz"
    result = CliRunner().invoke(app, ["model", "import", str(source), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert not (tmp_path / "x").exists()
    with np.load(out, allow_pickle=False) as converted:
        assert "junk" not in converted.files
        for key in ("v_template", "shapedirs", "weights", "J_regressor", "kintree_table", "f"):
            np.testing.assert_array_equal(converted[key], np.asarray(base[key]), err_msg=key)
    bad = tmp_path / "notes.pkl"
    bad.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3))}, protocol=2))
    result = CliRunner().invoke(app, ["model", "import", str(bad), "--out", str(tmp_path / "bad.npz")])
    assert result.exit_code == 2 and "missing key" in result.output and not (tmp_path / "bad.npz").exists()
