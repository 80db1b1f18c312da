"""``bundlebody.body.anny_cache``: where Anny's model data lives, when it counts as built, and what pruning keeps.

Every test points the cache at a temporary folder holding small stand-in files (no Anny build: the first one
takes minutes); the real cache of this machine is only read, to check the data version and the file Anny
actually loads. A truncated or damaged compact file in the real layout is refused by Anny with a clear error
(``test_anny.py::test_corrupt_cache_file_gives_a_clear_error``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bundlebody.body import anny_cache

COMPACT = "build_compact_model_data_0123456789abcdef0123456789abcdef.safetensors"


@pytest.fixture()
def cache(tmp_path, monkeypatch) -> Path:
    """An empty Anny cache under a temporary ``$BUNDLEBODY_CACHE_DIR``."""
    monkeypatch.delenv("ANNY_CACHE_DIR", raising=False)
    monkeypatch.setenv("BUNDLEBODY_CACHE_DIR", str(tmp_path / "bb"))
    return tmp_path / "bb" / "anny"


def _file(path: Path, size: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x01" * size)
    return path


def test_the_cache_folder_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("ANNY_CACHE_DIR", raising=False)
    monkeypatch.setenv("BUNDLEBODY_CACHE_DIR", str(tmp_path / "bb"))
    assert anny_cache.anny_cache_dir() == tmp_path / "bb" / "anny"
    monkeypatch.setenv("ANNY_CACHE_DIR", str(tmp_path / "own"))  # Anny's own variable wins
    assert anny_cache.anny_cache_dir() == tmp_path / "own"
    assert not (tmp_path / "own").exists() and not (tmp_path / "bb").exists()  # asking creates nothing


def test_a_missing_or_empty_cache_is_not_ready(cache):
    assert anny_cache.anny_cache_files() == [] and not anny_cache.anny_cache_ready()
    assert anny_cache.cache_size_bytes() == 0
    cache.mkdir(parents=True)
    assert anny_cache.anny_cache_files() == [] and not anny_cache.anny_cache_ready()


def test_files_are_listed_recursively_sorted_and_sized(cache):
    b = _file(cache / "v14" / "b.safetensors", 7)
    a = _file(cache / "v14" / "a.safetensors", 11)
    c = _file(cache / "other" / "deep" / "c.txt", 5)
    (cache / "v14" / "empty_folder").mkdir()
    assert anny_cache.anny_cache_files() == sorted([a, b, c])
    assert anny_cache.cache_size_bytes() == 23
    assert not anny_cache.anny_cache_ready()


def test_ready_only_with_the_compact_model_file(cache):
    _file(cache / "v14" / "build_model_data_ffff.safetensors", 10)
    assert not anny_cache.anny_cache_ready()
    _file(cache / "v14" / COMPACT, 10)
    assert anny_cache.anny_cache_ready()


def test_prune_keeps_the_compact_file_and_returns_the_bytes_freed(cache):
    compact = _file(cache / "v14" / COMPACT, 100)
    big = _file(cache / "v14" / "build_model_data_ffff.safetensors", 300)
    rig = _file(cache / "v14" / "build_rig_data_eeee.safetensors", 40)
    notes = _file(cache / "README.txt", 9)  # not Anny's model data: left alone
    assert anny_cache.prune_anny_cache() == 340
    assert anny_cache.anny_cache_files() == sorted([compact, notes])
    assert compact.read_bytes() == b"\x01" * 100
    assert not big.exists() and not rig.exists()
    assert anny_cache.prune_anny_cache() == 0  # nothing left to free
    assert anny_cache.anny_cache_ready()


def test_prune_deletes_nothing_before_the_compact_file_exists(cache):
    files = [_file(cache / "v14" / "build_model_data_ffff.safetensors", 300), _file(cache / "v14" / "x.safetensors", 3)]
    assert anny_cache.prune_anny_cache() == 0
    assert all(p.exists() for p in files)


def test_configure_points_anny_at_the_folder_and_creates_it(cache):
    import anny.paths

    before = anny.paths.get_anny_cache_path()
    try:
        assert anny_cache.configure_anny_cache() == cache
        assert cache.is_dir()
        assert Path(anny.paths.get_anny_cache_path()) == cache
    finally:
        anny.paths.set_anny_cache_path(before)


def test_the_data_version_is_anny_s_and_the_real_cache_holds_its_compact_file():
    from anny.models import model_data

    assert anny_cache.ANNY_DATA_VERSION == f"v{model_data.CURRENT_DATA_VERSION}"
    real = [p for p in anny_cache.anny_cache_files() if p.name.startswith("build_compact_model_data_")]
    if not real:
        pytest.skip("Anny has not been built on this machine")
    assert any(p.parent.name == anny_cache.ANNY_DATA_VERSION for p in real)
    assert all(p.suffix == ".safetensors" and p.stat().st_size > 1_000_000 for p in real)
