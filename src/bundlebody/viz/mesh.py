"""The fitted bodies as screen meshes, frame by frame: what the overlay shades over the video.

A track's body is its fitted shape, per-frame pose and per-frame camera (image px) over the frames it spans;
its mesh is the body model's skinned mesh, root at the origin as in the fit, projected with the fit's own
camera (:func:`bundlebody.camera.project`, perspective when the fit had a focal length). Depth is the
perspective depth of each vertex, ``f / s + Z`` (with the default focal length standing in for a
weak-perspective fit), so nearer people cover farther ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numba
import numpy as np
import torch

from bundlebody.body.model import BodyModel
from bundlebody.camera import default_focal, project
from bundlebody.viz.raster import ScreenMesh

CHUNK_FRAMES = 32
"""Frames of one track skinned at once (~5 MB of vertices each for Anny)."""


@dataclass(frozen=True)
class TrackBody:
    """One track's fitted body over its span.

    Attributes:
        shape: ``(S,)`` unconstrained shape.
        pose: ``(T, B, 3)`` axis-angle of the body model's optimised bones.
        camera: ``(T, 3)`` ``[s px/m, tx px, ty px]`` in image px.
        first_frame: the video frame of the span's first frame.
        image_size: ``(width, height)`` px of the image the camera is in.
        focal_px: the fit's focal length, px (None: weak perspective).
    """

    shape: np.ndarray
    pose: np.ndarray
    camera: np.ndarray
    first_frame: int
    image_size: tuple[float, float]
    focal_px: float | None = None

    @property
    def frames(self) -> int:
        return int(self.pose.shape[0])

    @classmethod
    def from_fit(cls, fit, first_frame: int = 0) -> "TrackBody":
        """From a :class:`bundlebody.fitting.Fit`."""
        p = fit.params
        return cls(p.shape.detach().numpy(), p.pose.detach().numpy(), p.camera.detach().numpy(), int(first_frame),
                   tuple(float(v) for v in fit.image_size), fit.focal_px)  # fmt: skip

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "TrackBody":
        """From the arrays of a ``fits.npz`` (:func:`bundlebody.io.fits.read_fits`, already checked)."""
        focal = float(arrays["focal_px"])
        return cls(np.asarray(arrays["shape"]), np.asarray(arrays["pose"]), np.asarray(arrays["camera"]),
                   int(arrays["first_frame"]), tuple(float(v) for v in np.asarray(arrays["image_size"]).ravel()[:2]),
                   focal if np.isfinite(focal) else None)  # fmt: skip


def screen_points(vertices: torch.Tensor, camera: torch.Tensor, image_size: tuple[float, float],
                  focal_px: float | None, scale: float = 1.0) -> torch.Tensor:  # fmt: skip
    """``(T, V, 3)`` root-relative camera-frame vertices (m) and ``(T, 3)`` cameras (image px) -> ``(T, V, 3)``
    screen points ``[x px, y px, depth m]`` in an image scaled by ``scale``."""
    principal = torch.tensor([image_size[0] / 2.0, image_size[1] / 2.0], dtype=vertices.dtype)
    xy = project(vertices, camera, focal_px, principal if focal_px is not None else None) * scale
    f = default_focal(image_size) if focal_px is None else focal_px
    depth = f / camera[:, None, 0:1].clamp_min(1e-6) + vertices[..., 2:3]
    return torch.cat([xy, depth], -1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(..., V, 3)`` vertices, ``(F, 3)`` faces -> ``(..., V, 3)`` unit area-weighted vertex normals (float64)."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.ascontiguousarray(faces, np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[-2]):
        raise ValueError(f"faces index vertices 0..{vertices.shape[-2] - 1}, got {faces.min()}..{faces.max()}")
    flat = np.ascontiguousarray(vertices.reshape(-1, *vertices.shape[-2:]))
    out = np.zeros_like(flat)
    for k in range(len(flat)):
        _accumulate_normals(flat[k], faces, out[k])
    out /= np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)
    return out.reshape(vertices.shape)


@numba.njit(cache=True, nogil=True)
def _accumulate_normals(vertices, faces, out) -> None:  # pragma: no cover - compiled
    """``out[v] += (b - a) x (c - a)`` for every face (a, b, c) touching v."""
    for i in range(faces.shape[0]):
        a, b, c = faces[i, 0], faces[i, 1], faces[i, 2]
        e1x, e1y, e1z = vertices[b, 0] - vertices[a, 0], vertices[b, 1] - vertices[a, 1], vertices[b, 2] - vertices[a, 2]
        e2x, e2y, e2z = vertices[c, 0] - vertices[a, 0], vertices[c, 1] - vertices[a, 1], vertices[c, 2] - vertices[a, 2]
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        for v in (a, b, c):
            out[v, 0] += nx
            out[v, 1] += ny
            out[v, 2] += nz


class MeshFrames:
    """The screen meshes of several tracks at each video frame, skinned a chunk of frames at a time.

    Frames are asked for in increasing order (as a video is written); each track keeps one chunk (~10 MB for
    Anny) while it is in view, none outside its span.
    """

    def __init__(self, body: BodyModel, tracks: Sequence[TrackBody], scale: float = 1.0, chunk: int = CHUNK_FRAMES):
        self.body, self.tracks, self.scale, self.chunk = body, list(tracks), float(scale), int(chunk)
        self.faces = body_faces(body)
        self._cached: list[tuple[int, np.ndarray, np.ndarray] | None] = [None] * len(self.tracks)

    def at(self, t: int, colours: Sequence[tuple[int, int, int]], observed: Sequence[bool]) -> list[ScreenMesh | None]:
        """Each track's mesh at video frame ``t`` (None outside its span)."""
        meshes: list[ScreenMesh | None] = []
        for k, track in enumerate(self.tracks):
            local = t - track.first_frame
            if not 0 <= local < track.frames:
                self._cached[k] = None  # a finished track holds no memory (a crowd's tracks come and go)
                meshes.append(None)
                continue
            points, normals = self._frame(k, local)
            meshes.append(ScreenMesh(points, normals, self.faces, colours[k], bool(observed[k])))
        return meshes

    def _frame(self, k: int, local: int) -> tuple[np.ndarray, np.ndarray]:
        cached = self._cached[k]
        if cached is None or not cached[0] <= local < cached[0] + len(cached[1]):
            start = (local // self.chunk) * self.chunk
            cached = (start, *self._skin(self.tracks[k], start, min(start + self.chunk, self.tracks[k].frames)))
            self._cached[k] = cached
        return cached[1][local - cached[0]], cached[2][local - cached[0]]

    def _skin(self, track: TrackBody, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        dtype = self.body.dtype
        pose = torch.as_tensor(track.pose[start:stop], dtype=dtype)
        with torch.no_grad():
            out = self.body.forward(torch.as_tensor(track.shape, dtype=dtype), pose, torch.zeros(stop - start, 3, dtype=dtype))
            camera = torch.as_tensor(track.camera[start:stop], dtype=out.vertices.dtype)
            points = screen_points(out.vertices, camera, track.image_size, track.focal_px, self.scale)
        vertices = out.vertices.numpy()
        return points.numpy().astype(np.float64), vertex_normals(vertices, self.faces).astype(np.float32)


def body_faces(body: BodyModel) -> np.ndarray:
    """The body model's ``(F, 3)`` triangles (skins one rest frame)."""
    faces = getattr(body, "faces", None)
    if faces is None:
        dtype = body.dtype
        out = body.forward(torch.zeros(body.shape_dim, dtype=dtype), torch.zeros(1, len(body.optimised_bones), 3, dtype=dtype))
        faces = out.faces
    return np.asarray(faces.numpy() if isinstance(faces, torch.Tensor) else faces, np.int64)


__all__ = ["CHUNK_FRAMES", "MeshFrames", "TrackBody", "body_faces", "screen_points", "vertex_normals"]
