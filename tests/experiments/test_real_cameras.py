"""The real-camera helpers of ``bundlebody.experiments.real_cameras``: the AIST++ calibration reader
(``read_aist_setting``: values, Rodrigues rotations, refusals naming the file and camera) and the radial
distortion projection (``project``) against hand-worked numbers. ``aist_view_clips`` is exercised end to end
in tests/experiments/test_mocap_benchmark.py."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bundlebody.errors import BundleBodyError
from bundlebody.experiments.real_cameras import RealCamera, project, read_aist_setting


def _camera(**changes) -> dict:
    camera = {
        "name": "c01", "size": [1920, 1080], "matrix": [[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]],
        "distortions": [-0.1, 0.01, 0.0, 0.0, 0.0], "rotation": [0.0, 0.0, math.pi / 2], "translation": [10.0, -20.0, 300.0],
    }  # fmt: skip
    camera.update(changes)
    return camera


def _write(tmp_path: Path, cameras, name: str = "setting.json") -> Path:
    path = tmp_path / name
    path.write_text(cameras if isinstance(cameras, str) else json.dumps(cameras))
    return path


def _pinhole(f: float = 1000.0, k1: float = 0.0, k2: float = 0.0, cx: float = 960.0, cy: float = 540.0, fy: float | None = None) -> RealCamera:
    K = np.array([[f, 0.0, cx], [0.0, f if fy is None else fy, cy], [0.0, 0.0, 1.0]])
    return RealCamera("c", (1920, 1080), K, (k1, k2), np.eye(3), np.zeros(3))


# ----------------------------------------------------------------------------------------- the reader


def test_a_hand_written_camera_reads_back_field_by_field(tmp_path):
    cameras = read_aist_setting(_write(tmp_path, [_camera(), _camera(name="c02", rotation=[0.0, 0.0, 0.0])]))
    assert [c.name for c in cameras] == ["c01", "c02"]
    c = cameras[0]
    assert c.size == (1920, 1080) and c.radial == (-0.1, 0.01)
    np.testing.assert_array_equal(c.K, [[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(c.t, [10.0, -20.0, 300.0])  # the file's units (cm), not rescaled
    # a quarter turn about +z: x -> y, y -> -x
    np.testing.assert_allclose(c.R, [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(cameras[1].R, np.eye(3), atol=0)


def test_real_aist_setting_matches_the_file_and_an_independent_rodrigues(shared_data):
    path = shared_data / "mocap" / "raw" / "aistpp" / "setting1.json"
    raw = json.loads(path.read_text())
    cameras = read_aist_setting(path)
    assert [c.name for c in cameras] == [f"c0{i}" for i in range(1, 10)]
    for c, r in zip(cameras, raw):
        assert c.size == (1920, 1080) == tuple(r["size"])
        np.testing.assert_array_equal(c.K, r["matrix"])
        assert c.radial == (r["distortions"][0], r["distortions"][1])
        np.testing.assert_array_equal(c.t, r["translation"])
        np.testing.assert_allclose(c.R, Rotation.from_rotvec(r["rotation"]).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(c.R @ c.R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(c.R) == pytest.approx(1.0)
        # every camera stands 0.5 - 10 m from the dance floor's origin (translation in cm)
        centre_m = -c.R.T @ c.t / 100.0
        assert 0.5 < np.linalg.norm(centre_m) < 10.0
    assert cameras[0].K[0, 0] == pytest.approx(1310.486088045505) and cameras[0].radial[0] == pytest.approx(-0.11413276507062059)


@pytest.mark.parametrize(
    "changes, missing",
    [({"matrix": None}, "matrix"), ({"distortions": [0.1]}, "needs at least k1, k2"), ({"rotation": [1.0, 2.0]}, r"must have shape \(3,\)"), ({"rotation": "abc"}, "")],
    ids=["no-matrix", "one-distortion", "two-rotation-values", "rotation-text"],
)
def test_a_bad_camera_names_the_file_and_the_camera_index(tmp_path, changes, missing):
    bad = _camera(**changes)
    bad = {k: v for k, v in bad.items() if v is not None}
    path = _write(tmp_path, [_camera(), bad])
    with pytest.raises(BundleBodyError, match=rf"setting\.json: camera 1: missing or bad field \(.*{missing}") as info:
        read_aist_setting(path)
    assert info.value.where == str(path)


def test_an_unreadable_or_malformed_file_is_named(tmp_path):
    with pytest.raises(BundleBodyError, match=r"nothing\.json: camera setting file not found"):
        read_aist_setting(tmp_path / "nothing.json")
    with pytest.raises(BundleBodyError, match=r"broken\.json: not a readable camera setting file"):
        read_aist_setting(_write(tmp_path, '[{"name": "c01",', "broken.json"))


@pytest.mark.parametrize("content", ["null", "5"])
def test_a_file_that_is_not_a_list_of_cameras_is_refused(tmp_path, content):
    with pytest.raises(BundleBodyError, match=r"setting\.json"):
        read_aist_setting(_write(tmp_path, content))


@pytest.mark.parametrize("changes", [{"size": [1920]}, {"matrix": [[1.0, 2.0]]}, {"translation": [1.0, 2.0]}], ids=["size", "matrix", "translation"])
def test_a_field_of_the_wrong_shape_is_refused(tmp_path, changes):
    with pytest.raises(BundleBodyError, match="camera 0"):
        read_aist_setting(_write(tmp_path, [_camera(**changes)]))


# ----------------------------------------------------------------------------------------- projection


def test_projection_with_radial_distortion_by_hand():
    camera = _pinhole(k1=-0.1, k2=0.01)
    # (0.4, 0.2, 2): normalised (0.2, 0.1), r^2 = 0.05, factor 1 - 0.1 * 0.05 + 0.01 * 0.0025 = 0.995025
    uv = project(camera, np.array([0.4, 0.2, 2.0]))
    np.testing.assert_allclose(uv, [960.0 + 199.005, 540.0 + 99.5025], atol=1e-9)
    # the optical axis lands on the principal point at any depth, whatever the distortion
    np.testing.assert_allclose(project(camera, np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 40.0]])), [[960.0, 540.0]] * 2, atol=1e-12)


def test_projection_uses_fx_fy_and_the_principal_point_separately():
    camera = _pinhole(f=800.0, fy=900.0, cx=100.0, cy=50.0)
    np.testing.assert_allclose(project(camera, np.array([1.0, -2.0, 4.0])), [100.0 + 200.0, 50.0 - 450.0], atol=1e-12)


def test_without_distortion_projection_is_the_pinhole_k_x_over_z():
    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, 1], [1, 1, 5], (4, 5, 3))  # any leading shape
    camera = _pinhole()
    homogeneous = X @ camera.K.T
    np.testing.assert_allclose(project(camera, X), homogeneous[..., :2] / homogeneous[..., 2:], atol=1e-9)


def test_radial_distortion_moves_points_along_their_radius_by_the_polynomial():
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, 2], [1, 1, 4], (50, 3))
    k1, k2 = -0.11413276507062059, 0.02  # the AIST++ c01 k1, with a k2
    ideal, seen = project(_pinhole(), X), project(_pinhole(k1=k1, k2=k2), X)
    centre = np.array([960.0, 540.0])
    r2 = ((X[:, :2] / X[:, 2:]) ** 2).sum(-1)
    np.testing.assert_allclose(seen - centre, (ideal - centre) * (1 + k1 * r2 + k2 * r2**2)[:, None], atol=1e-9)
    # barrel distortion (k1 < 0, small k2) pulls every point towards the centre
    assert np.all(np.linalg.norm(seen - centre, axis=-1) < np.linalg.norm(ideal - centre, axis=-1))
