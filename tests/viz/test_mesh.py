"""viz/mesh.py: the drawn mesh sits where the fit's keypoints are, normals, chunked skinning, and the overlay."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bundlebody.body.rig import rig_keypoints
from bundlebody.camera import project
from bundlebody.viz.mesh import MeshFrames, TrackBody, screen_points, vertex_normals


def sphere(n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere of radius 1 (poles and rings), outward-wound."""
    rings = [np.array([[np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)] for ph in np.linspace(0, 2 * np.pi, n, endpoint=False)])
             for th in np.linspace(0, np.pi, n)[1:-1]]  # fmt: skip
    points = np.concatenate([[[0, 0, 1]], *rings, [[0, 0, -1]]])
    faces = []
    m = len(rings)
    for j in range(n):
        faces.append((0, 1 + j, 1 + (j + 1) % n))
        faces.append((len(points) - 1, 1 + (m - 1) * n + (j + 1) % n, 1 + (m - 1) * n + j))
    for i in range(m - 1):
        for j in range(n):
            a, b = 1 + i * n + j, 1 + i * n + (j + 1) % n
            faces += [(a, a + n, b), (b, a + n, b + n)]
    faces = np.array(faces)
    tri = points[faces]
    outward = (np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri.mean(1)).sum(1) > 0
    faces[~outward] = faces[~outward][:, ::-1]
    return points, faces


def test_vertex_normals_of_a_sphere_point_outwards_and_batch():
    points, faces = sphere()
    normals = vertex_normals(points, faces)
    assert (np.sum(normals * points, 1) > 0.99).all()
    moved = np.stack([points, points * 2 + 1])
    np.testing.assert_allclose(vertex_normals(moved, faces), np.stack([normals, normals]), atol=1e-12)


@pytest.mark.parametrize("focal", [None, 900.0])
def test_the_mesh_is_placed_where_the_solver_puts_the_keypoints(anny64, focal):
    """The mesh's own regressed COCO-17 keypoints, projected as the overlay projects the mesh, are the solver's
    fast-path keypoints projected with the fit's camera: the body is drawn exactly where the fit is."""
    body = anny64
    g = torch.Generator().manual_seed(0)
    T = 5
    shape = 0.3 * torch.randn(body.shape_dim, generator=g, dtype=body.dtype)
    pose = 0.3 * torch.randn(T, len(body.optimised_bones), 3, generator=g, dtype=body.dtype)
    camera = torch.tensor([[600.0 + 40 * t, 320.0 - 5 * t, 260.0 + 3 * t] for t in range(T)], dtype=body.dtype)
    size = (640.0, 480.0)
    rig = body.keypoint_rig(shape, "coco17", shape_derivatives=False)
    principal = torch.tensor([320.0, 240.0], dtype=body.dtype)
    expected = project(rig_keypoints(rig, pose), camera, focal, principal if focal else None)
    out = body.forward(shape, pose, torch.zeros(T, 3, dtype=body.dtype))
    drawn = screen_points(out.keypoints, camera, size, focal)
    np.testing.assert_allclose(drawn[..., :2].numpy(), expected.numpy(), atol=1e-6)
    assert (drawn[..., 2] > 0).all()  # in front of the camera: f / s is about 1 m here
    # chunked skinning gives the same meshes as one pass, frame by frame, and nothing outside the span
    track = TrackBody(shape.numpy(), pose.numpy(), camera.numpy(), first_frame=3, image_size=size, focal_px=focal)
    frames = MeshFrames(body, [track], scale=0.5, chunk=2)
    whole = screen_points(out.vertices, camera, size, focal, scale=0.5).numpy()
    assert frames.at(2, [(255, 0, 0)], [True]) == [None] and frames.at(3 + T, [(255, 0, 0)], [True]) == [None]
    for t in range(T):
        mesh = frames.at(3 + t, [(255, 0, 0)], [t != 2])[0]
        np.testing.assert_allclose(mesh.points, whole[t], atol=1e-6)
        assert mesh.observed == (t != 2) and mesh.faces.shape == (len(body.faces), 3)


def test_a_fits_file_gives_the_same_body_as_its_fit(anny64):
    arrays = {"shape": np.zeros(anny64.shape_dim, np.float32), "pose": np.zeros((4, len(anny64.optimised_bones), 3), np.float32),
              "camera": np.tile(np.float32([500, 100, 90]), (4, 1)), "first_frame": np.array(7), "image_size": np.float32([200, 180]),
              "focal_px": np.array(np.nan)}  # fmt: skip
    track = TrackBody.from_arrays(arrays)
    assert track.focal_px is None and track.first_frame == 7 and track.frames == 4 and track.image_size == (200.0, 180.0)
    arrays["focal_px"] = np.array(640.0)
    assert TrackBody.from_arrays(arrays).focal_px == 640.0


def test_the_overlay_draws_the_mesh_by_default_and_the_skeleton_on_request(anny32, tmp_path):
    """render_overlay: the body's silhouette is shaded in the track's colour; 'skeleton' draws thin lines only;
    'both' adds the skeleton over the mesh; an unknown style is refused."""
    from synthetic_people import write_video

    from bundlebody.video.decode import iter_frames
    from bundlebody.viz.overlay import render_overlay

    body = anny32
    T = 4
    video = write_video(tmp_path / "v.mp4", T, size=(320, 240))
    pose = np.zeros((T, len(body.optimised_bones), 3), np.float32)
    pose[:, 0] = [np.pi, 0, 0]  # upright in camera axes (y down), facing the camera
    camera = np.tile(np.float32([120, 160, 120]), (T, 1))
    track = TrackBody(np.zeros(body.shape_dim, np.float32), pose, camera, 0, (320.0, 240.0), 320.0)
    out = body.forward(torch.zeros(body.shape_dim), torch.as_tensor(pose), torch.zeros(T, 3))
    keypoints = screen_points(out.keypoints, torch.as_tensor(camera), (320.0, 240.0), 320.0)[..., :2].numpy()
    frames = {}
    for style in ("mesh", "skeleton", "both"):
        render_overlay(video, tmp_path / f"{style}.mp4", tmp_path / f"{style}.png", [keypoints], [np.ones(T, bool)], fps=10,
                       body=body, bodies=[track], style=style)  # fmt: skip
        frames[style] = next(iter(iter_frames(tmp_path / f"{style}.mp4"))).astype(int)
    source = next(iter(iter_frames(video))).astype(int)
    silhouette = screen_points(out.vertices, torch.as_tensor(camera), (320.0, 240.0), 320.0)[0].numpy()
    x0, y0 = silhouette[:, :2].min(0)
    x1, y1 = silhouette[:, :2].max(0)
    box = (slice(int(y0), int(y1)), slice(int(x0), int(x1)))
    changed = {s: (np.abs(f - source).max(-1) > 40) for s, f in frames.items()}
    assert changed["mesh"][box].mean() > 0.25  # much of the box is body
    assert changed["skeleton"][box].mean() < changed["mesh"][box].mean() / 2  # lines are thin
    assert changed["both"][box].sum() > changed["mesh"][box].sum()
    outside = np.ones(source.shape[:2], bool)
    outside[int(y0) - 4 : int(y1) + 4, int(x0) - 4 : int(x1) + 4] = False
    assert changed["mesh"][outside].mean() < 0.01
    red = frames["mesh"][int((y0 + y1) / 2), int((x0 + x1) / 2)]
    assert red[0] > red[2] + 40  # the first track's colour (red)
    with pytest.raises(ValueError, match="overlay style must be one of mesh, skeleton, both"):
        render_overlay(video, tmp_path / "x.mp4", tmp_path / "x.png", [keypoints], [np.ones(T, bool)], fps=10, style="cube")
