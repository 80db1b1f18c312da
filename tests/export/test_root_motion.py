"""``bundlebody.export.root_motion``: the world axes of exports (proper rotations, the documented facing and up
directions), the field of view of a focal length, and the root translation of a weak-perspective camera
(pinhole reprojection, the image centre, the focal length setting depth only, errors naming the frame or option).

``tests/export/test_export.py`` checks the exporters that use these; here they are checked on their own.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.export.root_motion import (
    CAMERA_TO_WORLD,
    UP_AXES,
    camera_to_world,
    field_of_view_deg,
    root_translation,
)


@pytest.mark.parametrize("up", UP_AXES)
def test_camera_to_world_is_a_proper_rotation(up):
    A = camera_to_world(up)
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(A) == pytest.approx(1.0)  # never a mirror
    # x right stays x right in both worlds
    np.testing.assert_array_equal(A @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "up, up_vector, facing",
    [
        ("y", [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),  # Y up, a person facing the camera faces +Z
        ("z", [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]),  # Z up, a person facing the camera faces -Y (Blender's front)
    ],
)
def test_world_up_and_facing_directions_are_the_documented_ones(up, up_vector, facing):
    A = camera_to_world(up)
    # "up" in the camera frame is -y (image y points down); facing the camera is -z (z points away).
    np.testing.assert_array_equal(A @ [0.0, -1.0, 0.0], up_vector)
    np.testing.assert_array_equal(A @ [0.0, 0.0, -1.0], facing)


def test_the_two_worlds_differ_by_a_quarter_turn_about_x():
    # (x, -y, -z) -> (x, z, -y) is the rotation +90 degrees about x: Y-up to Z-up.
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(Rx @ camera_to_world("y"), camera_to_world("z"), atol=1e-15)


def test_camera_to_world_returns_a_copy_and_the_table_is_read_only():
    A = camera_to_world("y")
    A[:] = 0.0
    np.testing.assert_array_equal(camera_to_world("y"), np.diag([1.0, -1.0, -1.0]))
    for matrix in CAMERA_TO_WORLD.values():
        with pytest.raises(ValueError):
            matrix[0, 0] = 2.0


@pytest.mark.parametrize("up", ["x", "Y", "", "-y"])
def test_unknown_up_axis_names_the_option_and_the_choices(up):
    with pytest.raises(BundleBodyError, match=r"^--up: unknown up axis .*choose from y, z"):
        camera_to_world(up)


def test_field_of_view_matches_the_pinhole_formula():
    # f equal to the side: 2 atan(1/2) = 53.13 degrees (the default focal length's field of view)
    assert field_of_view_deg(1920.0, 1920.0) == pytest.approx(53.130102354, abs=1e-8)
    # f half the side: a right angle; the field of view narrows as f grows
    assert field_of_view_deg(500.0, 1000.0) == pytest.approx(90.0)
    assert field_of_view_deg(1000.0, 1000.0) > field_of_view_deg(2000.0, 1000.0)
    # inverse: f = (side / 2) / tan(fov / 2)
    fov = field_of_view_deg(1234.5, 640.0)
    assert 320.0 / math.tan(math.radians(fov) / 2) == pytest.approx(1234.5)


def test_root_translation_uses_the_image_centre_of_a_non_square_image():
    size = (640.0, 480.0)
    # a body drawn at the image centre sits on the optical axis
    t = root_translation(np.array([[320.0, 320.0, 240.0]]), size, focal=800.0)
    np.testing.assert_allclose(t, [[0.0, 0.0, 2.5]], atol=1e-12)
    # 100 px right and 50 px up of the centre at 200 px/m: 0.5 m right, 0.25 m up (y down), any focal
    for focal in (400.0, 800.0, 3000.0):
        t = root_translation(np.array([[200.0, 420.0, 190.0]]), size, focal=focal)
        np.testing.assert_allclose(t[0, :2], [0.5, -0.25], atol=1e-12)
        assert t[0, 2] == pytest.approx(focal / 200.0)


def test_default_focal_is_the_longest_image_side():
    camera = np.array([[150.0, 10.0, 700.0], [300.0, 500.0, 20.0]])
    for size in [(480.0, 1280.0), (1280.0, 480.0)]:
        np.testing.assert_allclose(root_translation(camera, size), root_translation(camera, size, focal=1280.0))


def test_a_larger_body_is_proportionally_closer():
    camera = np.array([[100.0, 300.0, 200.0], [110.0, 300.0, 200.0], [50.0, 300.0, 200.0]])
    z = root_translation(camera, (600.0, 400.0), focal=600.0)[:, 2]
    np.testing.assert_allclose(z * camera[:, 0], 600.0)  # z = f / s
    assert z[1] == pytest.approx(z[0] / 1.1) and z[2] == pytest.approx(2 * z[0])


@pytest.mark.parametrize("shape", [(3,), (2, 2), (2, 4), (1, 2, 3)])
def test_camera_of_the_wrong_shape_is_refused(shape):
    with pytest.raises(BundleBodyError, match=r"camera: camera must be \(T, 3\)"):
        root_translation(np.ones(shape), (640, 480))


@pytest.mark.parametrize("bad", [np.nan, np.inf, 0.0, -5.0])
def test_a_frame_without_a_positive_finite_scale_is_named(bad):
    camera = np.array([[200.0, 1.0, 1.0], [200.0, 1.0, 1.0], [bad, 1.0, 1.0], [0.0, 1.0, 1.0]])
    with pytest.raises(BundleBodyError, match=r"frame 2: camera .* no positive finite scale"):
        root_translation(camera, (640, 480))


def test_a_non_finite_offset_is_refused_too():
    camera = np.array([[200.0, 1.0, 1.0], [200.0, np.nan, 1.0]])
    with pytest.raises(BundleBodyError, match="frame 1"):
        root_translation(camera, (640, 480))


@pytest.mark.parametrize("focal", [0.0, -100.0, math.nan, math.inf])
def test_a_bad_focal_length_names_the_option(focal):
    with pytest.raises(BundleBodyError, match=r"^--focal: the focal length must be a positive number"):
        root_translation(np.array([[200.0, 1.0, 1.0]]), (640, 480), focal=focal)


def test_an_empty_clip_gives_an_empty_translation():
    assert root_translation(np.zeros((0, 3)), (640, 480)).shape == (0, 3)
