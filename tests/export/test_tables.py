"""``bundlebody.export.tables``: the CSV of 3D keypoints (columns, video frame numbers and times with a track
offset and ``--decimate``, world axes, the COCO-17 check), the project npz copy (every key kept, the export
keys added), the SMPL-family check, and the SMPL-style arrays of an SMPL-H fit (the hand joints at zero,
and a textbook SMPL forward of ``poses``/``betas``/``trans`` reproducing the body model in the ``--up``
world), all on hand-built ``Clip`` objects, with atomic writes.

``tests/export/test_export.py`` runs the same writers end to end from real fits files (SMPL, Anny).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smpl_synthetic import FACE_IDS, dense_arrays, synthetic_arrays  # noqa: E402

from bundlebody.body.model import COCO17_NAMES  # noqa: E402
from bundlebody.body.rotations import rotvec_to_rotmat  # noqa: E402
from bundlebody.body.smpl import SmplBody  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.export.api import Clip  # noqa: E402
from bundlebody.export.root_motion import camera_to_world  # noqa: E402
from bundlebody.export.tables import (  # noqa: E402
    check_smpl_family,
    csv_text,
    keypoints_world,
    smpl_arrays,
    write_csv,
    write_npz_copy,
    write_smpl_npz,
)


def _clip(
    tmp_path: Path,
    frames: int = 4,
    *,
    first_frame: int | None = None,
    decimate: int = 1,
    fps: float = 25.0,
    body_model: str = "anny",
    bones: tuple[str, ...] = ("root", "spine"),
    shape_dim: int = 3,
    seed: int = 0,
    names=COCO17_NAMES,
) -> Clip:
    """A Clip as ``load_clip`` would give it: ``frames`` exported frames, fit frames ``0, d, 2d, ...``."""
    rng = np.random.default_rng(seed)
    data = {
        "keypoints3d": rng.normal(0.0, 0.4, (frames, 17, 3)).astype(np.float32),
        "keypoint_names": np.array(names),
        "pose": rng.normal(0.0, 0.3, (frames, len(bones), 3)).astype(np.float32),
        "shape": rng.normal(0.0, 0.5, shape_dim).astype(np.float32),
        "bone_names": np.array(bones),
        "camera": np.tile([200.0, 320.0, 240.0], (frames, 1)),
        "fps": np.array(fps, dtype=np.float64),
        "body_model": np.array(body_model),
    }
    if first_frame is not None:
        data["first_frame"] = np.array(first_frame, dtype=np.int64)
    translation = rng.normal(0.0, 0.3, (frames, 3)) + [0.0, 0.0, 4.0]
    return Clip(
        path=tmp_path / "fits.npz",
        data=data,
        frame_index=np.arange(0, frames * decimate, decimate),
        fps=fps,
        fps_assumed=False,
        focal=640.0,
        image_size=(640.0, 480.0),
        body_model=body_model,
        decimate=decimate,
        root_translation=translation,
    )


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=np.float64)


# --------------------------------------------------------------------------------------------- keypoints


def test_keypoints_world_adds_the_root_translation_to_every_keypoint(tmp_path):
    clip = _clip(tmp_path)
    points = keypoints_world(clip)
    np.testing.assert_allclose(points - clip.root_translation[:, None], clip.data["keypoints3d"], atol=1e-6)
    # one hand-checked point: camera (1, 2, 3) is (1, -2, -3) Y up and (1, 3, -2) Z up
    clip.data["keypoints3d"][0, 0] = [1.0, 2.0, 3.0]
    clip.root_translation[0] = 0.0
    np.testing.assert_allclose(keypoints_world(clip, "y")[0, 0], [1.0, -2.0, -3.0])
    np.testing.assert_allclose(keypoints_world(clip, "z")[0, 0], [1.0, 3.0, -2.0])


@pytest.mark.parametrize("up", ["y", "z"])
def test_keypoints_world_keeps_distances_and_rotates_by_camera_to_world(tmp_path, up):
    clip = _clip(tmp_path, seed=1)
    camera, world = keypoints_world(clip), keypoints_world(clip, up)
    np.testing.assert_allclose(world, camera @ camera_to_world(up).T, atol=1e-12)
    bones = lambda p: np.linalg.norm(p[:, 5] - p[:, 7], axis=-1)  # noqa: E731  shoulder to elbow
    np.testing.assert_allclose(bones(world), bones(camera), atol=1e-12)


# --------------------------------------------------------------------------------------------------- CSV


def test_csv_header_is_frame_time_and_coco17_xyz(tmp_path):
    header, values = _read_csv(write_csv(tmp_path / "k.csv", _clip(tmp_path)))
    expected = ["frame", "time_s"] + [f"{name}_{axis}" for name in COCO17_NAMES for axis in "xyz"]
    assert header == expected and len(header) == 53
    assert values.shape == (4, 53)


def test_csv_values_are_the_world_keypoints_to_six_decimals(tmp_path):
    clip = _clip(tmp_path, seed=2)
    for up in (None, "y", "z"):
        _, values = _read_csv(write_csv(tmp_path / f"k_{up}.csv", clip, up=up))
        np.testing.assert_allclose(values[:, 2:].reshape(-1, 17, 3), keypoints_world(clip, up), atol=5e-7)


def test_csv_frames_are_video_frames_with_the_track_offset_and_decimation(tmp_path):
    # a track starting at video frame 100, exported with --decimate 3 from a 30 fps fit (fps 10 after it)
    clip = _clip(tmp_path, frames=4, first_frame=100, decimate=3, fps=10.0)
    _, values = _read_csv(write_csv(tmp_path / "k.csv", clip))
    np.testing.assert_array_equal(values[:, 0], [100, 103, 106, 109])
    np.testing.assert_allclose(values[:, 1], np.array([100, 103, 106, 109]) / 30.0, atol=1e-6)


def test_csv_of_a_keypoint_fit_starts_at_frame_zero(tmp_path):
    _, values = _read_csv(write_csv(tmp_path / "k.csv", _clip(tmp_path, frames=3, fps=25.0)))
    np.testing.assert_array_equal(values[:, 0], [0, 1, 2])
    np.testing.assert_allclose(values[:, 1], [0.0, 0.04, 0.08], atol=1e-9)


def test_csv_text_and_write_csv_agree(tmp_path):
    clip = _clip(tmp_path, seed=3)
    path = write_csv(tmp_path / "sub" / "k.csv", clip, up="z")
    assert path == tmp_path / "sub" / "k.csv"
    assert path.read_text() == csv_text(clip, "z")


def test_csv_refuses_keypoints_that_are_not_coco17_naming_the_file(tmp_path):
    names = list(COCO17_NAMES)
    names[1], names[2] = names[2], names[1]  # left/right eyes swapped: not COCO order
    clip = _clip(tmp_path, names=names)
    with pytest.raises(BundleBodyError, match=r"fits\.npz: key 'keypoint_names' is not COCO-17"):
        csv_text(clip)


def test_failed_csv_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    out = tmp_path / "k.csv"
    out.write_text("old\n")
    clip = _clip(tmp_path, names=["joint"] * 17)
    with pytest.raises(BundleBodyError, match="keypoint_names"):
        write_csv(out, clip)
    assert out.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.csv"]


# ------------------------------------------------------------------------------------------- npz copy


def test_npz_copy_keeps_every_key_and_adds_the_export_keys(tmp_path):
    clip = _clip(tmp_path, frames=5, first_frame=40, decimate=2, seed=4)
    path = write_npz_copy(tmp_path / "copy.npz", clip)
    with np.load(path, allow_pickle=False) as z:
        back = {k: z[k] for k in z.files}
    assert set(back) == set(clip.data) | {"export_root_translation", "export_focal_px", "export_frame_index"}
    for key, value in clip.data.items():
        np.testing.assert_array_equal(back[key], value, err_msg=key)
    np.testing.assert_array_equal(back["export_root_translation"], clip.root_translation.astype(np.float32))
    assert back["export_root_translation"].dtype == np.float32
    assert float(back["export_focal_px"]) == 640.0
    np.testing.assert_array_equal(back["export_frame_index"], [40, 42, 44, 46, 48])
    assert back["export_frame_index"].dtype == np.int64


def test_npz_copy_is_written_to_exactly_the_given_name(tmp_path):
    path = write_npz_copy(tmp_path / "copy.export", _clip(tmp_path))
    assert path == tmp_path / "copy.export" and sorted(p.name for p in tmp_path.iterdir()) == ["copy.export"]


# ------------------------------------------------------------------------------------------ SMPL family


@pytest.mark.parametrize("model", ["smpl", "smplh", "smplx", "SMPL-X"])
def test_smpl_family_fits_pass_the_check(tmp_path, model):
    check_smpl_family(_clip(tmp_path, body_model=model))


def test_anny_fits_have_no_smpl_style_npz_and_the_error_names_the_model_and_file(tmp_path):
    clip = _clip(tmp_path, body_model="anny")
    with pytest.raises(BundleBodyError, match=r"fits\.npz: SMPL-style npz not available.*'anny'.*--format npz"):
        check_smpl_family(clip)
    out = tmp_path / "s.npz"
    with pytest.raises(BundleBodyError, match="'anny'"):
        write_smpl_npz(out, clip, body=None)
    assert not out.exists()


@pytest.fixture(scope="module")
def smplh():
    """A synthetic SMPL-H (52 joints, 22 optimised) without pose correctives, and its arrays."""
    arrays = dense_arrays(synthetic_arrays(52, pose_correctives=False), betas=10)
    body = SmplBody.from_arrays(arrays, face_vertex_ids=FACE_IDS, dtype=torch.float64)
    return body, arrays


def _smplh_clip(tmp_path: Path, body, seed: int = 5) -> Clip:
    return _clip(
        tmp_path, frames=3, body_model="smplh", bones=tuple(body.optimised_bones), shape_dim=body.shape_dim, seed=seed
    )


def _textbook_smpl_vertices(arrays: dict, poses: np.ndarray, betas: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """SMPL as published: ``v = sum_j w_j (G_j (v_shaped - J_j) + p_j) + trans``, every joint's own rotation."""
    parents = [int(p) for p in arrays["kintree_table"][0].astype(np.int64)]
    parents[0] = -1
    v_shaped = arrays["v_template"] + arrays["shapedirs"][:, :, : betas.shape[0]] @ betas
    J = arrays["J_regressor"] @ v_shaped
    T, n = poses.shape[0], J.shape[0]
    R = rotvec_to_rotmat(torch.as_tensor(poses.reshape(T, n, 3))).numpy()
    out = np.zeros((T,) + v_shaped.shape)
    for t in range(T):
        G, p = np.zeros((n, 3, 3)), np.zeros((n, 3))
        for j in range(n):
            if parents[j] < 0:
                G[j], p[j] = R[t, j], J[j]
            else:
                G[j], p[j] = G[parents[j]] @ R[t, j], p[parents[j]] + G[parents[j]] @ (J[j] - J[parents[j]])
        per_joint = np.einsum("jab,vjb->vja", G, v_shaped[:, None] - J[None]) + p[None]  # (V, J, 3)
        out[t] = np.einsum("vj,vja->va", arrays["weights"], per_joint) + trans[t]
    return out


@pytest.mark.parametrize("up", ["y", "z"])
def test_smpl_style_arrays_reproduce_the_body_model_with_a_textbook_smpl(tmp_path, smplh, up):
    body, arrays = smplh
    clip = _smplh_clip(tmp_path, body)
    out = smpl_arrays(clip, body, up=up)
    T = clip.frames
    assert out["poses"].shape == (T, 156) and out["trans"].shape == (T, 3) and out["betas"].shape == (10,)
    assert str(out["surface_model_type"]) == "smplh" and str(out["up_axis"]) == up
    assert float(out["mocap_framerate"]) == 25.0
    np.testing.assert_allclose(out["betas"], clip.shape)  # SMPL betas are the unconstrained shape
    # the joints the fit does not optimise (the hands) are at rest; the body joints are the fit's own
    poses = out["poses"].reshape(T, 52, 3)
    np.testing.assert_array_equal(poses[:, 22:], 0.0)
    np.testing.assert_allclose(poses[:, 1:22], clip.pose[:, 1:], atol=1e-7)
    with torch.no_grad():
        truth = body.forward(
            torch.as_tensor(clip.shape), torch.as_tensor(clip.pose, dtype=torch.float64),
            torch.as_tensor(clip.root_translation),
        ).vertices.numpy()  # fmt: skip
    textbook = _textbook_smpl_vertices(arrays, out["poses"], out["betas"], out["trans"])
    np.testing.assert_allclose(textbook, truth @ camera_to_world(up).T, atol=1e-9)


def test_smpl_style_npz_round_trips_through_np_load(tmp_path, smplh):
    body, _ = smplh
    clip = _smplh_clip(tmp_path, body, seed=6)
    path = write_smpl_npz(tmp_path / "s.npz", clip, body, up="z")
    expected = smpl_arrays(clip, body, up="z")
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == set(expected)
        for key, value in expected.items():
            np.testing.assert_array_equal(z[key], value, err_msg=key)


def test_smpl_style_arrays_refuse_a_body_model_that_is_not_the_fits(tmp_path, smplh):
    body, _ = smplh
    wrong_bones = _clip(tmp_path, body_model="smplh", bones=tuple(body.optimised_bones[:5]), shape_dim=body.shape_dim)
    with pytest.raises(BundleBodyError, match=r"fits\.npz: the fit's bones .* do not match the body model 'smplh'"):
        smpl_arrays(wrong_bones, body)
    wrong_shape = _clip(tmp_path, body_model="smplh", bones=tuple(body.optimised_bones), shape_dim=4)
    with pytest.raises(BundleBodyError, match=r"fits\.npz: the fit's shape has 4 parameters.*'smplh' has 10"):
        smpl_arrays(wrong_shape, body)
    with pytest.raises(BundleBodyError, match=r"--up: unknown up axis 'x'"):
        smpl_arrays(_smplh_clip(tmp_path, body), body, up="x")
