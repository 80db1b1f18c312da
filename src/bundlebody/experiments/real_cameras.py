"""A camera-geometry check on real cameras: the AIST++ sequence and its real 9-camera calibration.

The sequence's real triangulated COCO-17 keypoints are projected into each real camera (pinhole with the
calibration's radial distortion), every keypoint observed (``gt``), and the ablation rows are fitted from
each view alone. Ground truth is the sequence's own std17 joints in that camera's frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bundlebody.body.model import BodyModel
from bundlebody.body.rotations import rotvec_to_rotmat
from bundlebody.errors import BundleBodyError
from bundlebody.experiments.mocap_benchmark import BenchmarkClip, _residual, view_retargeted
from bundlebody.motion.conventions import source_of
from bundlebody.eval.observations import gt_observations
from bundlebody.motion.npz import read_npz
from bundlebody.motion.retarget import camera_targets, retarget
from bundlebody.motion.types import Y_UP_TO_Z_UP
from bundlebody.body.anny import ANNY_TO_CAMERA


MAX_SETTING_BYTES = 1 << 20
"""Most bytes of a camera setting file read (AIST++'s hold nine cameras in ~4 kB)."""


@dataclass(frozen=True)
class RealCamera:
    """One calibrated camera (OpenCV convention: ``x_cam = R X_world + t``; world units of the file).

    Attributes:
        name: the camera's name. size: (width, height) px. K: (3, 3) intrinsics px.
        radial: (k1, k2) radial distortion. R: (3, 3). t: (3,) in the file's units.
    """

    name: str
    size: tuple[int, int]
    K: np.ndarray
    radial: tuple[float, float]
    R: np.ndarray
    t: np.ndarray


def read_aist_setting(path: Path) -> list[RealCamera]:
    """AIST++ ``setting*.json``: a list of cameras with ``matrix``, ``distortions``, Rodrigues ``rotation``, ``translation`` (cm)."""
    from bundlebody.io.npz import check_regular_file

    if check_regular_file(path, "camera setting file").st_size > MAX_SETTING_BYTES:
        raise BundleBodyError(f"larger than the {MAX_SETTING_BYTES:,} bytes a camera setting file may have", where=str(path))
    try:
        cams = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BundleBodyError(f"not a readable camera setting file ({error})", where=str(path)) from None
    if not isinstance(cams, list) or not cams:
        raise BundleBodyError("expected a non-empty list of cameras", where=str(path))
    out = []
    for i, c in enumerate(cams):
        try:
            fields = {"rotation": np.asarray(c["rotation"], float), "translation": np.asarray(c["translation"], float),
                      "matrix": np.asarray(c["matrix"], float), "size": np.asarray(c["size"], float),
                      "distortions": np.asarray(c["distortions"], float).reshape(-1)}  # fmt: skip
            shapes = {"rotation": (3,), "translation": (3,), "matrix": (3, 3), "size": (2,)}
            for key, shape in shapes.items():
                if fields[key].shape != shape:
                    raise ValueError(f"{key!r} must have shape {shape}, got {fields[key].shape}")
            if fields["distortions"].size < 2:
                raise ValueError(f"'distortions' needs at least k1, k2, got {fields['distortions'].size} values")
            for key, value in fields.items():
                if not np.isfinite(value).all():
                    raise ValueError(f"{key!r} has non-finite values")
            if (fields["size"] <= 0).any() or (fields["size"] != np.round(fields["size"])).any():
                raise ValueError(f"'size' must be two whole positive numbers, got {fields['size'].tolist()}")
            R = rotvec_to_rotmat(torch.from_numpy(fields["rotation"])).numpy()
            size = (int(fields["size"][0]), int(fields["size"][1]))
            out.append(RealCamera(str(c["name"]), size, fields["matrix"], (float(fields["distortions"][0]), float(fields["distortions"][1])),
                                  R, fields["translation"]))  # fmt: skip
        except (KeyError, IndexError, TypeError, ValueError) as error:
            raise BundleBodyError(f"camera {i}: missing or bad field ({error})", where=str(path)) from None
    return out


def project(camera: RealCamera, points_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points ``(..., 3)`` -> pixels ``(..., 2)`` with the camera's radial distortion."""
    xy = points_cam[..., :2] / points_cam[..., 2:]
    r2 = (xy * xy).sum(-1, keepdims=True)
    xy = xy * (1 + camera.radial[0] * r2 + camera.radial[1] * r2 * r2)
    return xy * np.array([camera.K[0, 0], camera.K[1, 1]]) + np.array([camera.K[0, 2], camera.K[1, 2]])


def aist_view_clips(body: BodyModel, npz_path: Path, setting_path: Path, fps: float = 10.0, world_scale: float = 100.0) -> list[tuple[RealCamera, BenchmarkClip]]:
    """One ``gt`` clip per real camera. ``world_scale``: file units per metre of the calibration (AIST++: cm)."""
    motion = read_npz(Path(npz_path))
    cameras = read_aist_setting(setting_path)
    raw, glitch, out_fps = camera_targets(motion, fps, None)  # std17 in the retargeting's frame (C . Y2Z . world)
    target = retarget(body, motion, fps=fps)
    T = target.num_frames
    M = ANNY_TO_CAMERA.numpy() @ Y_UP_TO_Z_UP  # Y-up world (metres) -> retargeting frame
    z_up = np.asarray(motion.resample(fps).joints if fps else motion.joints)[:T, :17]  # the real COCO-17 keypoints
    keypoints_world = z_up @ Y_UP_TO_Z_UP  # back to the file's Y-up world (the reader applied p @ Y2Z^T)
    clips = []
    for cam in cameras:
        R = np.repeat((cam.R @ M.T)[None], T, 0)
        offset = np.repeat((cam.t / world_scale)[None], T, 0)
        raw_view, coco, std17 = view_retargeted(body, target, raw, R, offset, source_of(npz_path))
        real_cam = keypoints_world @ cam.R.T + cam.t / world_scale
        obs = gt_observations(project(cam, real_cam))
        inside = (obs[..., 0] >= 0) & (obs[..., 0] < cam.size[0]) & (obs[..., 1] >= 0) & (obs[..., 1] < cam.size[1])
        obs[~inside] = 0.0  # keypoints outside the image are not observed
        obs[~np.isfinite(obs).all(-1)] = 0.0
        clips.append((cam, BenchmarkClip(
            name=f"{Path(npz_path).stem}:{cam.name}", path=str(npz_path), fps=out_fps, observations=obs,
            raw_std17=raw_view, retargeted_coco=coco, valid=target.valid & ~glitch[:T],
            retarget_residual_mm=_residual(target, glitch), image_size=(float(cam.size[0]), float(cam.size[1])),
            retargeted_std17=std17,
        )))  # fmt: skip
    return clips
