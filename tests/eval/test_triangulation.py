"""Multi-view triangulation and the Qualisys calibration reader (bundlebody.eval.triangulation)."""

from __future__ import annotations

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.eval.triangulation import (
    PinholeCamera,
    projection_matrices,
    read_qualisys_calibration,
    reprojection_errors,
    triangulate_dlt,
    triangulate_robust,
)


def look_at(centre, target, focal=1500.0, size=(1088, 1920), distortion=None) -> PinholeCamera:
    """A camera at ``centre`` looking at ``target`` (world z up), OpenCV axes."""
    centre, target = np.asarray(centre, float), np.asarray(target, float)
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1]])
    return PinholeCamera("synthetic", size, K, R, -R @ centre, np.zeros(5) if distortion is None else distortion)


@pytest.fixture
def rig():
    cams = [look_at(c, [0, 0, 1]) for c in ([4, 0, 1.5], [0, 4, 1.2], [-4, 0.5, 1.8], [0.3, -4, 1.0])]
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 1.8], size=(50, 3))
    x = np.stack([c.project(X) for c in cams])
    return cams, projection_matrices(cams), X, x


def test_dlt_exact(rig):
    cams, P, X, x = rig
    Y = triangulate_dlt(x, np.ones(x.shape[:2]), P)
    np.testing.assert_allclose(Y, X, atol=1e-9)
    np.testing.assert_allclose(reprojection_errors(Y, x, P), 0.0, atol=1e-6)
    # float32 pixels: still sub-millimetre
    Y32 = triangulate_dlt(x.astype(np.float32), np.ones(x.shape[:2], np.float32), P)
    assert np.abs(Y32 - X).max() < 1e-3


def test_dlt_weights_and_missing(rig):
    cams, P, X, x = rig
    noisy = x.copy()
    noisy[0] += 30.0  # view 0 is off by 30 px
    w = np.ones(x.shape[:2])
    err_equal = np.linalg.norm(triangulate_dlt(noisy, w, P) - X, axis=-1).mean()
    w[0] = 0.01
    err_down = np.linalg.norm(triangulate_dlt(noisy, w, P) - X, axis=-1).mean()
    assert err_down < 0.05 * err_equal
    w[0] = 0.0  # weight 0 = the view is ignored: exact again
    np.testing.assert_allclose(triangulate_dlt(noisy, w, P), X, atol=1e-9)
    # fewer than two views -> NaN; a NaN pixel is a missing observation
    w = np.ones(x.shape[:2])
    w[1:, 0] = 0.0
    x2 = x.copy()
    x2[:3, 1] = np.nan
    Y = triangulate_dlt(x2, w, P)
    assert np.isnan(Y[0]).all() and np.isnan(Y[1]).all()
    np.testing.assert_allclose(Y[2:], X[2:], atol=1e-9)


def test_robust_rejects_outlier_view(rig):
    cams, P, X, x = rig
    bad = x.copy()
    bad[2, :25] += np.array([80.0, -60.0])  # view 2 wrong for the first half
    conf = np.full(x.shape[:2], 0.9)
    r = triangulate_robust(bad, conf, P, max_error_px=5.0)
    np.testing.assert_allclose(r.points, X, atol=1e-9)
    assert (r.views[:25] == 3).all() and (r.views[25:] == 4).all()
    assert not r.used[2, :25].any() and r.used[2, 25:].all()
    assert np.nanmax(r.error_px) < 1e-6
    # the plain DLT is pulled off by the outlier
    assert np.linalg.norm(triangulate_dlt(bad, conf, P)[:25] - X[:25], axis=-1).min() > 0.005


def test_robust_confidence_and_too_few_views(rig):
    cams, P, X, x = rig
    conf = np.full(x.shape[:2], 0.9)
    conf[:3, 0] = 0.1  # point 0: only one confident view
    conf[:2, 1] = 0.2  # point 1: two views left
    r = triangulate_robust(x, conf, P, min_confidence=0.3)
    assert np.isnan(r.points[0]).all() and r.views[0] == 0 and np.isnan(r.error_px[0]) and not r.used[:, 0].any()
    assert r.views[1] == 2 and r.used[2:, 1].all()
    np.testing.assert_allclose(r.points[1:], X[1:], atol=1e-8)
    # two views that disagree beyond the threshold: no consistent subset -> NaN
    bad = x.copy()
    bad[2:, 1] += 50.0
    bad[2, 1, 1] -= 100.0
    r = triangulate_robust(bad, conf, P, max_error_px=2.0)
    assert np.isnan(r.points[1]).all() and r.views[1] == 0


def test_distortion_round_trip():
    cam = look_at([4, 0, 1.5], [0, 0, 1], distortion=np.array([-0.046, 0.14, 0.0, 0.0006, 0.0007]))
    rng = np.random.default_rng(1)
    X = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 2.0], size=(100, 3))
    ideal = cam.project(X, distort=False)
    seen = cam.project(X)
    assert np.abs(seen - ideal).max() > 1.0  # the distortion does something
    np.testing.assert_allclose(cam.undistort_pixels(seen), ideal, atol=1e-6)


def test_input_shapes_are_checked(rig):
    cams, P, X, x = rig
    with pytest.raises(ValueError, match="projections"):
        triangulate_dlt(x, np.ones(x.shape[:2]), P[:, :2])
    with pytest.raises(ValueError, match="confidences"):
        triangulate_dlt(x, np.ones(3), P)
    with pytest.raises(ValueError, match="min_views"):
        triangulate_robust(x, np.ones(x.shape[:2]), P, min_views=1)


def _calibration(shared_data):
    path = shared_data / "videos" / "pose2sim" / "Demo_SinglePerson" / "calibration" / "Calib.qca.txt"
    if not path.exists():
        pytest.skip(f"no Pose2Sim calibration at {path}")
    return path


def test_shipped_calibration_parses(shared_data):
    cams = read_qualisys_calibration(_calibration(shared_data))
    assert list(cams) == ["cam01", "cam02", "cam03", "cam04"]
    c = cams["cam01"]
    assert c.size == (1088, 1920)
    np.testing.assert_allclose(c.K[0, 0], 107599.671875 / 64)
    np.testing.assert_allclose(c.K[0, 2], 34110.316406 / 64)
    np.testing.assert_allclose(c.K[1, 2], 60680.792969 / 64)
    np.testing.assert_allclose(c.centre, [1.4602323709212087, -1.9091590482454608, 1.8965058524092062])
    np.testing.assert_allclose(c.distortion, [-0.046183, 0.139983, 0.0, 0.000608, 0.00069])
    for cam in cams.values():
        np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(cam.R) > 0
        # every camera looks down, toward the capture volume around the world origin
        assert cam.to_camera(np.array([0.0, 0.0, 1.0]))[2] > 1.0
        assert cam.R[2, 2] < 0  # viewing direction has a downward (world -z) component


def test_calibration_reprojection_round_trip(shared_data):
    cams = list(read_qualisys_calibration(_calibration(shared_data)).values())
    P = projection_matrices(cams)
    rng = np.random.default_rng(2)
    X = rng.uniform([-1.2, -0.3, 0.1], [-0.5, 0.4, 1.7], size=(40, 3))  # where the demo's subject stands
    seen = np.stack([c.project(X) for c in cams])
    for c, uv in zip(cams, seen):  # in every image
        assert (uv >= 0).all() and (uv[:, 0] < c.size[0]).all() and (uv[:, 1] < c.size[1]).all()
    ideal = np.stack([c.undistort_pixels(uv) for c, uv in zip(cams, seen)])
    Y = triangulate_dlt(ideal, np.ones(ideal.shape[:2]), P)
    np.testing.assert_allclose(Y, X, atol=1e-6)


@pytest.mark.parametrize(
    "text, match",
    [
        ("not xml at all <", "not a Qualisys XML"),
        ("<calibration><cameras/></calibration>", "no <camera>"),
        ('<calibration><cameras><camera serial="c1"><fov_video left="0" top="0" right="9" bottom="9"/></camera></cameras></calibration>', "camera c1: no <transform>"),
    ],
)
def test_malformed_calibration_names_the_file(tmp_path, text, match):
    path = tmp_path / "broken.qca.txt"
    path.write_text(text)
    with pytest.raises(BundleBodyError, match=match) as info:
        read_qualisys_calibration(path)
    assert str(path) in str(info.value)


def test_bad_field_names_file_and_camera(tmp_path, shared_data):
    text = _calibration(shared_data).read_text().replace('focalLengthU="107599.671875"', 'focalLengthU="abc"')
    path = tmp_path / "bad.qca.txt"
    path.write_text(text)
    with pytest.raises(BundleBodyError, match="camera cam01.*focalLengthU='abc'") as info:
        read_qualisys_calibration(path)
    assert str(path) in str(info.value)
    with pytest.raises(BundleBodyError, match="cannot read"):
        read_qualisys_calibration(tmp_path / "missing.qca.txt")


@pytest.mark.slow
def test_pose2sim_check_end_to_end(shared_data, tmp_path):
    """The whole check on the first frames of the single-person demo (BlazePose on 4 views, one cam01 fit)."""
    from bundlebody.experiments.pose2sim_check import run_check

    root = shared_data / "videos" / "pose2sim"
    if not (root / "Demo_SinglePerson").exists():
        pytest.skip("no Pose2Sim demo")
    result = run_check("single", tmp_path, root, max_frames=12)
    ref = result["reference"]
    assert ref["frames"] == 12 and ref["people_per_frame_mean"] >= 1
    assert ref["median_reprojection_px"] < 25
    matched = [t for t in result["tracks"] if t["status"] == "matched"]
    assert matched
    for t in matched:
        for row in ("init", "ba"):
            assert 0 < t["body"][row]["pa_mpjpe_mm"] < 300
    assert (tmp_path / "single" / "detections_12" / "cam01.npz").exists()
    # fitted as bundlebody fit VIDEO does by default, and the pooled change comes with its interval
    assert result["preset"] == "h36m" and result["focal_px"] == 1920.0
    change = result["clip_scores"]["pa_change_mm"]
    assert change["low"] <= change["mean"] <= change["high"] and change["level"] == 0.95
    # --lifter: fitted apart (its own cache folder), and the shipped weights under another name score the same
    import shutil

    from bundlebody.init.lifter import default_lifter_path

    copy = tmp_path / "copy.pt"
    shutil.copy(default_lifter_path(), copy)
    again = run_check("single", tmp_path, root, max_frames=12, lifter=copy)
    assert (tmp_path / "single" / "fit_h36m_fauto_12_lifter-copy" / "summary.json").exists()
    assert again["clip_scores"]["ba"]["pa_mpjpe_mm"] == pytest.approx(result["clip_scores"]["ba"]["pa_mpjpe_mm"], rel=1e-9)
    with pytest.raises(BundleBodyError, match="missing.pt"):
        run_check("single", tmp_path, root, max_frames=12, lifter=tmp_path / "missing.pt")


def test_a_track_that_starts_late_is_matched_on_its_own_frames():
    """``match_reference(first_frame=f)``: a fit covering frames f.. is compared with the reference at the
    same clip frames (the Pose2Sim check assumed every fit started at frame 0)."""
    from bundlebody.experiments.pose2sim_check import Reference, match_reference
    from bundlebody.eval.triangulation import PinholeCamera

    camera = PinholeCamera("cam", (1000, 1000), K=np.array([[1000.0, 0, 500], [0, 1000.0, 500], [0, 0, 1]]), R=np.eye(3),
                           t=np.array([0.0, 0.0, 4.0]))
    T, rng = 10, np.random.default_rng(0)
    body = rng.uniform(-0.5, 0.5, (17, 3))
    points = np.full((T, 2, 17, 3), np.nan)
    for t in range(T):  # person 0 walks right, person 1 stands 1.5 m to the left
        points[t, 0] = body + [0.1 * t, 0, 0]
        points[t, 1] = body + [-1.5, 0, 0]
    reference = Reference(points, np.zeros((T, 2, 17)), np.full((T, 2, 17), 2), np.zeros((T, 2, 4), np.int64))
    first = 6
    observed = np.concatenate([camera.project(points[first:, 0].reshape(-1, 3)).reshape(T - first, 17, 2),
                               np.ones((T - first, 17, 1))], -1)  # fmt: skip
    matched, index = match_reference(reference, camera, observed, first_frame=first)
    assert index.tolist() == [0] * (T - first)
    np.testing.assert_allclose(matched, points[first:, 0])
    _, unaligned = match_reference(reference, camera, observed)  # read as if it started at frame 0
    assert not (unaligned == 0).all()
