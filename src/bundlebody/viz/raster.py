"""A small z-buffer triangle rasteriser (NumPy, its inner loop compiled by numba), and a shaded drawing of several meshes over one image.

Why not a library: the renderers that fit a CPU-only machine without a display (moderngl or pyrender on
EGL / OSMesa, Open3D's offscreen renderer, VTK) all need a system OpenGL driver that a plain
``pip install`` cannot bring, and the overlay is drawn on every machine that fits a video (CI, servers,
laptops). The bodies drawn here are ~27K-triangle meshes a few hundred pixels tall, whose triangles cover a
few pixels each, so a plain scan of each triangle's bounding box, compiled by numba, is enough (a few ms per
frame).

Conventions: a screen point is ``[x px, y px, depth]`` (x right, y down, image pixel centres at integer
coordinates, depth along the optical axis in metres, larger is farther); an image is ``(H, W, 3)`` uint8 RGB.
Depth is interpolated linearly in screen space (it only orders surfaces). Pure functions, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np

@dataclass(frozen=True)
class Raster:
    """What the nearest surface is at each pixel.

    Attributes:
        depth: ``(H, W)`` float32 depth of the nearest surface, +inf where none.
        face: ``(H, W)`` int64 index of its triangle, -1 where none.
        weights: ``(H, W, 3)`` float32 barycentric weights of the pixel centre in that triangle (0 where none).
    """

    depth: np.ndarray
    face: np.ndarray
    weights: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """``(H, W)`` bool: pixels with a surface."""
        return self.face >= 0


def rasterise(points: np.ndarray, faces: np.ndarray, width: int, height: int, cull_back: bool = True) -> Raster:
    """Rasterise triangles with a z-buffer.

    Args:
        points: ``(V, 3)`` screen points ``[x px, y px, depth]``.
        faces: ``(F, 3)`` vertex indices; a triangle faces the viewer when its corners run counter-clockwise
            as drawn on the screen (OpenGL's convention), as an outward-wound mesh seen from outside does.
        width, height: image size, px.
        cull_back: drop triangles facing away (exact for closed meshes; halves the work).

    A pixel belongs to a triangle when its centre is inside it or on an edge; triangles with a corner at or
    behind depth 0, degenerate ones and non-finite ones are skipped.
    """
    depth, face, wb, wc = _raster_flat(points, faces, width, height, cull_back)
    weights = np.stack([1.0 - wb - wc, wb, wc], -1)
    weights[face < 0] = 0.0
    width, height = int(width), int(height)
    return Raster(depth.reshape(height, width), face.reshape(height, width), weights.reshape(height, width, 3))


def _raster_flat(points, faces, width: int, height: int, cull_back: bool = True):
    """:func:`rasterise` on flat ``(H * W,)`` buffers: depth, face, and the weights of corners b and c."""
    points = np.asarray(points, np.float64)
    faces = np.asarray(faces, np.int64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (V, 3) [x, y, depth], got {points.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(points)):
        raise ValueError(f"faces index vertices 0..{len(points) - 1}, got {faces.min()}..{faces.max()}")
    width, height = int(width), int(height)
    if width < 0 or height < 0:
        raise ValueError(f"image size must be non-negative, got {width} x {height}")
    depth = np.full(height * width, np.inf, np.float32)
    face = np.full(height * width, -1, np.int64)
    wb = np.zeros(height * width, np.float32)
    wc = np.zeros(height * width, np.float32)
    if faces.size and width > 0 and height > 0:
        with np.errstate(invalid="ignore", over="ignore"):
            _scan(points, faces, bool(cull_back), width, height, depth, face, wb, wc)
    return depth, face, wb, wc


@numba.njit(cache=True, nogil=True)
def _scan(points, faces, cull_back, width, height, depth, face, wb, wc) -> None:  # pragma: no cover - compiled
    """For each drawable triangle, test every pixel centre of its box and keep the nearest inside ones."""
    for i in range(faces.shape[0]):
        a, b, c = faces[i, 0], faces[i, 1], faces[i, 2]
        ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
        e1x, e1y, e1z = points[b, 0] - ax, points[b, 1] - ay, points[b, 2] - az
        e2x, e2y, e2z = points[c, 0] - ax, points[c, 1] - ay, points[c, 2] - az
        area = e1x * e2y - e1y * e2x  # < 0 in y-down pixels: counter-clockwise as drawn, facing the viewer
        if not (np.isfinite(area) and np.isfinite(az + e1z + e2z)) or area == 0.0 or (cull_back and area > 0.0):
            continue
        if az <= 0.0 or az + e1z <= 0.0 or az + e2z <= 0.0:
            continue
        # The pixel box, clipped in floating point first (a huge coordinate never reaches an int).
        x0f = max(0.0, np.ceil(min(ax, ax + e1x, ax + e2x)))
        x1f = min(width - 1.0, np.floor(max(ax, ax + e1x, ax + e2x)))
        y0f = max(0.0, np.ceil(min(ay, ay + e1y, ay + e2y)))
        y1f = min(height - 1.0, np.floor(max(ay, ay + e1y, ay + e2y)))
        if x1f < x0f or y1f < y0f:
            continue
        x0, x1, y0, y1 = int(x0f), int(x1f), int(y0f), int(y1f)
        inv = 1.0 / area
        for y in range(y0, y1 + 1):
            dy = y - ay
            for x in range(x0, x1 + 1):
                dx = x - ax
                beta = (dx * e2y - dy * e2x) * inv  # barycentric weight of corner b
                gamma = (dy * e1x - dx * e1y) * inv  # ... of corner c
                if beta >= -1e-9 and gamma >= -1e-9 and beta + gamma <= 1.0 + 1e-9:
                    z = az + beta * e1z + gamma * e2z
                    p = y * width + x
                    if z < depth[p]:
                        depth[p] = z
                        face[p] = i
                        wb[p] = beta
                        wc[p] = gamma


@dataclass(frozen=True)
class ScreenMesh:
    """One body to draw.

    Attributes:
        points: ``(V, 3)`` screen points ``[x px, y px, depth m]``.
        normals: ``(V, 3)`` unit vertex normals in the camera frame (z forward: facing the viewer is -z).
        faces: ``(F, 3)`` vertex indices (outward-wound).
        colour: RGB 0-255.
        observed: False for a frame the fit bridges without a detection: drawn faint and hatched.
    """

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    colour: tuple[int, int, int]
    observed: bool = True


@numba.njit(cache=True, nogil=True)
def _composite(out, face, wb, wc, faces, normals, mesh_of_vertex, tint, observed, width, x0, y0, opacity, gap_on, gap_off,
               hatch) -> None:  # pragma: no cover - compiled  # fmt: skip
    """Blend the shaded surface into ``out`` ``(H * W, 3)`` uint8 at every covered pixel (``out`` the image's
    window whose top-left pixel is ``(x0, y0)``: the hatching follows the image's own pixel grid)."""
    for p in range(face.shape[0]):
        f = face[p]
        if f < 0:
            continue
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        beta, gamma = wb[p], wc[p]
        alpha_w = 1.0 - beta - gamma
        nx = alpha_w * normals[a, 0] + beta * normals[b, 0] + gamma * normals[c, 0]
        ny = alpha_w * normals[a, 1] + beta * normals[b, 1] + gamma * normals[c, 1]
        nz = alpha_w * normals[a, 2] + beta * normals[b, 2] + gamma * normals[c, 2]
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        facing = min(max(-nz / norm, 0.0), 1.0) if norm > 1e-12 else 0.0
        light = 0.35 + 0.65 * facing
        m = mesh_of_vertex[a]
        if observed[m]:
            alpha = opacity
        else:
            y, x = divmod(p, width)
            x, y = x + x0, y + y0
            alpha = gap_on if ((x + y) // hatch) % 2 == 0 else gap_off
        for k in range(3):
            value = out[p, k] * (1.0 - alpha) + tint[m, k] * light * alpha + 0.5
            out[p, k] = np.uint8(min(max(value, 0.0), 255.0))


OPACITY = 0.85
"""Opacity of a body on an observed frame."""
GAP_OPACITY = (0.55, 0.15)
"""Opacity of a body on a frame without a detection: alternating diagonal stripes (hatched)."""
HATCH_PX = 4
"""Stripe width of the hatching, px."""


def draw_meshes(image: np.ndarray, meshes: Sequence[ScreenMesh]) -> np.ndarray:
    """Shade every mesh over ``image`` ``(H, W, 3)`` uint8, nearest surface in front; returns a new image.

    One z-buffer for all meshes, so people occlude each other by depth. Shading is Lambertian with the light
    at the camera, smooth (vertex normals interpolated), over a light tint of each mesh's colour.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got {image.shape}")
    if not meshes:
        return image.copy()
    height, width = image.shape[:2]
    offsets = np.cumsum([0] + [len(m.points) for m in meshes])
    points = np.concatenate([m.points for m in meshes]).astype(np.float64)
    faces = np.concatenate([np.asarray(m.faces, np.int64) + o for m, o in zip(meshes, offsets[:-1])])
    out = np.ascontiguousarray(image).copy()
    window = _window(points, width, height)
    if window is None:  # nothing drawable inside the image
        return out
    x0, y0, x1, y1 = window  # only the pixels the bodies can reach are rasterised (the same pixels, exactly)
    points[:, 0] -= x0
    points[:, 1] -= y0
    _, face, wb, wc = _raster_flat(points, faces, x1 - x0, y1 - y0)
    normals = np.concatenate([m.normals for m in meshes]).astype(np.float64)
    mesh_of_vertex = np.repeat(np.arange(len(meshes)), np.diff(offsets))
    tint = np.array([[0.55 * c + 0.45 * 235 for c in m.colour] for m in meshes], np.float64)
    observed = np.array([m.observed for m in meshes], np.bool_)
    part = np.ascontiguousarray(out[y0:y1, x0:x1])
    _composite(part.reshape(-1, 3), face, wb, wc, faces, normals, mesh_of_vertex, tint, observed, x1 - x0, x0, y0,
               OPACITY, GAP_OPACITY[0], GAP_OPACITY[1], HATCH_PX)  # fmt: skip
    out[y0:y1, x0:x1] = part
    return out


def _window(points: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """The image's pixels ``[x0, x1) x [y0, y1)`` that a triangle over ``points`` ``(V, 3)`` can cover: the
    pixel centres inside the finite points' bounding box (a drawn triangle's corners are all finite), clipped to
    the image; None when there are none."""
    finite = np.isfinite(points).all(1)
    if not finite.any():
        return None
    low, high = points[finite, :2].min(0), points[finite, :2].max(0)
    x0, y0 = (int(np.clip(np.ceil(v), 0, size)) for v, size in zip(low, (width, height)))
    x1, y1 = (int(np.clip(np.floor(v) + 1, 0, size)) for v, size in zip(high, (width, height)))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


__all__ = ["Raster", "ScreenMesh", "draw_meshes", "rasterise"]
