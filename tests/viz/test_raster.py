"""viz/raster.py: the z-buffer against a brute-force per-pixel answer, culling, hostile triangles, shading."""

from __future__ import annotations

import numpy as np
import pytest

from bundlebody.viz.raster import ScreenMesh, draw_meshes, rasterise


def brute_force(points: np.ndarray, faces: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel centre against every triangle: the nearest inside one's depth and index."""
    ys, xs = np.mgrid[0:height, 0:width]
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    depth = np.full(len(p), np.inf)
    face = np.full(len(p), -1)
    for i, (a, b, c) in enumerate(points[faces]):
        m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        beta, gamma = np.linalg.solve(m, (p - a[:2]).T)
        inside = (beta >= 0) & (gamma >= 0) & (beta + gamma <= 1)
        z = a[2] + beta * (b[2] - a[2]) + gamma * (c[2] - a[2])
        nearer = inside & (z < depth)
        depth[nearer], face[nearer] = z[nearer], i
    return depth.reshape(height, width), face.reshape(height, width)


def test_the_z_buffer_matches_brute_force_on_random_triangles():
    rng = np.random.default_rng(0)
    width, height = 37, 23
    points = np.column_stack([rng.uniform(-5, width + 5, 60), rng.uniform(-5, height + 5, 60), rng.uniform(1, 9, 60)])
    faces = rng.integers(0, 60, size=(40, 3))
    raster = rasterise(points, faces, width, height, cull_back=False)
    depth, face = brute_force(points, faces, width, height)
    np.testing.assert_array_equal(raster.face, face)
    np.testing.assert_allclose(raster.depth[np.isfinite(depth)], depth[np.isfinite(depth)], rtol=1e-6)
    assert np.isinf(raster.depth[face < 0]).all()
    # the barycentric weights reproduce the pixel centre
    ys, xs = np.nonzero(raster.covered)
    corners = points[faces[raster.face[ys, xs]]][..., :2]  # (N, 3, 2)
    np.testing.assert_allclose((raster.weights[ys, xs, :, None] * corners).sum(1), np.column_stack([xs, ys]), atol=1e-4)  # float32 weights


def cube(centre, half: float, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """An outward-wound closed cube in camera axes (x right, y down, z forward), seen in pixels 1:1."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = []
    for a, b, c, d in quads:
        for tri in ((a, b, c), (a, c, d)):
            p = corners[list(tri)]
            outward = np.cross(p[1] - p[0], p[2] - p[0]) @ p.mean(0) > 0
            faces.append(tri if outward else tri[::-1])
    points = corners * [half, half, half * 0.01] + [centre[0], centre[1], depth]
    return points, np.array(faces)


def test_culling_keeps_every_visible_pixel_of_a_closed_mesh_and_drops_faces_turned_away():
    points, faces = cube((20, 15), 8.3, 5.0)
    both = rasterise(points, faces, 40, 30, cull_back=False)
    culled = rasterise(points, faces, 40, 30)
    np.testing.assert_array_equal(culled.depth, both.depth)
    assert culled.covered.sum() > 200
    front = points[faces[culled.face[culled.covered]]][:, :, 2].mean(1)
    assert (front < 5.0).all()  # only the near side of the cube is drawn
    away = rasterise(points, faces[:, ::-1], 40, 30)  # the same cube wound inside out: its far side shows
    assert (points[faces[:, ::-1][away.face[away.covered]]][:, :, 2].mean(1) > 5.0).all()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e300, -1e300])
def test_hostile_coordinates_are_skipped_not_crashed_on(bad):
    points = np.array([[0, 0, 1], [10, 0, 1], [0, 10, 1], [5, 5, 1]], float)
    faces = np.array([[0, 2, 1], [3, 2, 1]])
    points[3, 0] = bad
    raster = rasterise(points, faces, 12, 12, cull_back=False)
    assert raster.covered.sum() > 40 and np.isfinite(raster.depth[raster.covered]).all()
    behind = points.copy()
    behind[:, 2] = [-1, 1, 1, 1]
    assert not rasterise(behind, faces[:1], 12, 12, cull_back=False).covered.any()  # a corner behind the camera


def test_bad_arguments_name_what_is_wrong():
    with pytest.raises(ValueError, match="points must be"):
        rasterise(np.zeros((3, 2)), np.zeros((1, 3), int), 4, 4)
    with pytest.raises(ValueError, match="faces index vertices 0..2"):
        rasterise(np.zeros((3, 3)), np.array([[0, 1, 3]]), 4, 4)
    with pytest.raises(ValueError, match="image must be"):
        draw_meshes(np.zeros((4, 4)), [])
    assert rasterise(np.zeros((3, 3)), np.zeros((0, 3), int), 0, 0).face.shape == (0, 0)


def flat_mesh(centre, half, depth, colour, observed=True) -> ScreenMesh:
    points, faces = cube(centre, half, depth)
    normals = np.tile([0.0, 0.0, -1.0], (len(points), 1))  # facing the camera: fully lit
    return ScreenMesh(points, normals, faces, colour, observed)


def test_the_nearer_body_covers_the_farther_in_either_order_and_gaps_are_hatched():
    image = np.zeros((30, 40, 3), np.uint8)
    near, far = flat_mesh((15, 15), 8.3, 3.0, (255, 0, 0)), flat_mesh((25, 15), 8.3, 6.0, (0, 0, 255))
    for order in ([near, far], [far, near]):
        out = draw_meshes(image, order)
        assert out[15, 20, 0] > 150 and out[15, 20, 2] < 120  # the overlap is red: the near one
        assert out[15, 30, 2] > 150  # the far one where it is alone
    assert not draw_meshes(image, [near]).copy()[0:3, 35:40].any()  # nothing outside the bodies
    gap = draw_meshes(image, [flat_mesh((20, 15), 8.3, 3.0, (255, 0, 0), observed=False)])
    solid = draw_meshes(image, [flat_mesh((20, 15), 8.3, 3.0, (255, 0, 0))])
    row = gap[15, 13:27, 0].astype(int)
    assert row.max() - row.min() > 60  # stripes: alternating strong and faint
    assert (row < solid[15, 13:27, 0]).all()  # and fainter than an observed frame everywhere
    np.testing.assert_array_equal(draw_meshes(image, []), image)


def test_only_the_bodies_window_is_drawn_and_it_matches_a_larger_image_pixel_for_pixel():
    """draw_meshes rasterises only the bodies' bounding window: bodies cut by the image's edges (left, right,
    top, bottom), one hatched, must look exactly as the same bodies drawn on an image padded by 8 px on every
    side (where nothing is cut; the hatching keeps its phase: x + y moves by 16) and cropped back."""
    rng = np.random.default_rng(3)
    image = rng.integers(0, 255, size=(30, 40, 3), dtype=np.uint8)
    meshes = [flat_mesh((2, 15), 6.3, 3.0, (255, 0, 0)), flat_mesh((37.5, 27.2), 5.1, 4.0, (0, 0, 255), observed=False),
              flat_mesh((20.25, 1.7), 4.4, 5.0, (0, 200, 0))]  # fmt: skip
    pad = 8
    padded = np.zeros((30 + 2 * pad, 40 + 2 * pad, 3), np.uint8)
    padded[pad:-pad, pad:-pad] = image
    shifted = [ScreenMesh(m.points + [pad, pad, 0.0], m.normals, m.faces, m.colour, m.observed) for m in meshes]
    out = draw_meshes(image, meshes)
    np.testing.assert_array_equal(out, draw_meshes(padded, shifted)[pad:-pad, pad:-pad])
    assert (out != image).any(axis=2).sum() > 200  # something was drawn
    off_screen = [flat_mesh((-50, 15), 6.3, 3.0, (255, 0, 0)), flat_mesh((20, 15), 6.3, -3.0, (255, 0, 0))]
    np.testing.assert_array_equal(draw_meshes(image, off_screen[:1]), image)  # entirely outside: nothing
    nan = ScreenMesh(np.full((8, 3), np.nan), meshes[0].normals, meshes[0].faces, (1, 2, 3))
    np.testing.assert_array_equal(draw_meshes(image, [nan]), image)
    np.testing.assert_array_equal(draw_meshes(image, off_screen[1:]), image)  # behind the camera
