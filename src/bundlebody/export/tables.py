"""Table exports: CSV of 3D keypoints, the project npz copy, and a SMPL-style npz for SMPL-family fits.

**CSV** (``--format csv``): a header and one row per exported frame,
``frame, time_s, <name>_x, <name>_y, <name>_z, ...`` for the 17 COCO keypoints in COCO order and
spelling (53 columns). ``frame`` is the original (video) frame number: a video track's ``first_frame`` plus the fit's frame
(``--decimate`` keeps its numbering), ``time_s = frame / fps``. Metres, the fit's ``keypoints3d`` plus the recovered root translation, in the
camera frame (x right, y down, z forward) unless ``--up y|z`` asks for a world (``root_motion``).

**npz** (``--format npz``): a copy of the fits file with every key (per-frame arrays thinned by
``--decimate``, ``fps`` divided by it; the clip-level scalars such as ``E_norm`` still describe the whole
fit), plus ``export_root_translation`` ``(T, 3)`` (camera frame, m), ``export_focal_px`` and
``export_frame_index`` ``(T,)`` (video frame numbers, from the track's ``first_frame``). It reads back with ``bundlebody.io.fits.read_fits``.

**SMPL-style npz** (``--format smpl``, and beside the copy for SMPL-family fits): the AMASS-style keys
``poses (T, 3 J)`` (axis-angle of all J joints of the family in its joint order, 72 / 156 / 165; joints the
fit does not optimise are 0), ``betas (S,)``, ``trans (T, 3)``, ``mocap_framerate``, plus
``surface_model_type`` and ``up_axis``. The world is ``--up`` (Y up: SMPL's own axes, the body facing +Z;
Z up: as AMASS). With ``G = A D_0 C`` the root's world orientation (``A`` camera -> world, ``C`` model ->
camera) and ``J_0`` the rest pelvis of the betas, SMPL's ``v = G (v_posed - J_0) + J_0 + trans`` puts
the pelvis at the recovered root position ``A t``: ``trans = A t - J_0``. Anny fits have no SMPL
parameters: asking for them is an error that names the body model.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from bundlebody.body.model import COCO17_NAMES
from bundlebody.body.rotations import rotmat_to_rotvec, rotvec_to_rotmat
from bundlebody.errors import BundleBodyError
from bundlebody.export.root_motion import camera_to_world
from bundlebody.export.skeleton import check_body, optimised_indices
from bundlebody.io.atomic import atomic_save_npz, atomic_write_text

SMPL_FAMILY_PREFIX = "smpl"


def keypoints_world(clip, up: str | None = None) -> np.ndarray:
    """``(T, 17, 3)`` COCO keypoints with the root translation, camera frame (``up`` None) or the ``up`` world."""
    points = np.asarray(clip.data["keypoints3d"], dtype=np.float64) + clip.root_translation[:, None, :]
    return points if up is None else points @ camera_to_world(up).T


def csv_text(clip, up: str | None = None) -> str:
    names = [str(n) for n in clip.data["keypoint_names"]]
    if tuple(names) != COCO17_NAMES:
        raise BundleBodyError(f"key 'keypoint_names' is not COCO-17 ({names[:3]}...)", where=str(clip.path))
    header = ["frame", "time_s"] + [f"{n}_{a}" for n in names for a in "xyz"]
    points = keypoints_world(clip, up).reshape(clip.frames, -1)
    out = io.StringIO()
    out.write(",".join(header) + "\n")
    first = clip.first_frame
    for frame, row in zip(clip.frame_index, points):
        out.write(f"{first + int(frame)},{(first + int(frame)) / (clip.fps * clip.decimate):.6f}," + ",".join(f"{v:.6f}" for v in row) + "\n")
    return out.getvalue()


def write_csv(path: str | Path, clip, up: str | None = None) -> Path:
    """Write the keypoint CSV (module docstring) atomically; returns the path."""
    return atomic_write_text(path, csv_text(clip, up))


def write_npz_copy(path: str | Path, clip) -> Path:
    """Write the project npz copy (module docstring) atomically; returns the path."""
    arrays = dict(clip.data)
    arrays["export_root_translation"] = clip.root_translation.astype(np.float32)
    arrays["export_focal_px"] = np.array(clip.focal, dtype=np.float64)
    arrays["export_frame_index"] = (clip.first_frame + clip.frame_index).astype(np.int64)
    return atomic_save_npz(path, **arrays)


def check_smpl_family(clip) -> None:
    """BundleBodyError unless the clip was fitted with an SMPL-family model."""
    if not clip.body_model.lower().startswith(SMPL_FAMILY_PREFIX):
        raise BundleBodyError(
            f"SMPL-style npz not available: this fit used the body model {clip.body_model!r}, which has no SMPL "
            "poses/betas (only SMPL, SMPL-H and SMPL-X fits do); use --format npz, bvh, glb or csv",
            where=str(clip.path),
        )


def smpl_arrays(clip, body, up: str = "y") -> dict[str, np.ndarray]:
    """The SMPL-style arrays of an SMPL-family clip (module docstring)."""
    check_smpl_family(clip)
    check_body(clip, body)
    A = camera_to_world(up)
    C = np.asarray(body.model_to_camera, dtype=np.float64)
    pose = torch.as_tensor(clip.pose, dtype=torch.float64)
    D0 = rotvec_to_rotmat(pose[:, 0]).numpy()
    G = torch.as_tensor(A @ D0 @ C)
    T = clip.frames
    J = len(body.bone_names)
    poses = np.zeros((T, J, 3))
    idx = optimised_indices(body)
    poses[:, idx] = clip.pose
    poses[:, idx[0]] = rotmat_to_rotvec(G).numpy()
    with torch.no_grad():
        j0 = body.rest_joints(torch.as_tensor(clip.shape, dtype=body.dtype))[idx[0]].double().numpy()
    trans = clip.root_translation @ A.T - j0
    return {
        "poses": poses.reshape(T, 3 * J),
        "betas": np.asarray(body.native_shape(torch.as_tensor(clip.shape)).numpy(), dtype=np.float64),
        "trans": trans,
        "mocap_framerate": np.array(clip.fps, dtype=np.float64),
        "surface_model_type": np.array(clip.body_model),
        "up_axis": np.array(up),
    }


def write_smpl_npz(path: str | Path, clip, body, up: str = "y") -> Path:
    """Write the SMPL-style npz atomically; returns the path."""
    return atomic_save_npz(path, **smpl_arrays(clip, body, up))
