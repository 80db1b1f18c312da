"""``bundlebody.export.api`` beyond tests/export/test_export.py (which reads every format back): the output
names (``default_output``, ``smpl_output_for``), ``load_clip``'s ``--decimate`` bookkeeping (which arrays are
thinned, frame numbers, times, fps) and its refusals naming the file and key, and ``export_fits``'s choices
(a folder as ``--out``, the format's case, notes, a body model that is needed but not given)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from npz_files import npz_arrays, rewrite_npz  # noqa: E402

from bundlebody.config import PRESETS  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence  # noqa: E402
from bundlebody.export.api import FORMATS, default_output, export_fits, load_clip, smpl_output_for  # noqa: E402
from bundlebody.export.root_motion import root_translation  # noqa: E402
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.io.fits import write_fit  # noqa: E402

T_FRAMES = 7
FPS = 25.0


@pytest.fixture(scope="module")
def fits(tmp_path_factory, anny32) -> Path:
    """A real 7-frame Anny fits file at 25 fps (synthetic clip, ``fit_keypoints(solver="none")``)."""
    g = torch.Generator().manual_seed(4)
    clip = make_clip(anny32, smooth_pose_sequence(T_FRAMES, len(anny32.optimised_bones), g), seed=4)
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(anny32, keypoints, clip.image_size, PRESETS["h36m"], "none", init=clip.init)
    npz, _ = write_fit(tmp_path_factory.mktemp("fit"), fit, anny32, fps=FPS)
    return npz


# ------------------------------------------------------------------------------------------ output names


@pytest.mark.parametrize(
    "name, fmt, expected",
    [("fits.npz", "bvh", "fits.bvh"), ("fits.npz", "glb", "fits.glb"), ("fits.npz", "gltf", "fits.gltf"),
     ("fits.npz", "csv", "fits.csv"), ("fits.npz", "npz", "fits.export.npz"), ("fits.npz", "smpl", "fits.smpl.npz"),
     ("track_3", "bvh", "track_3.bvh"), ("a.b.npz", "csv", "a.b.csv")],
)  # fmt: skip
def test_default_output_sits_next_to_the_fits_named_after_it(name, fmt, expected):
    assert default_output(Path("/runs/t/") / name, fmt) == Path("/runs/t") / expected


@pytest.mark.parametrize("name, expected", [("x.npz", "x.smpl.npz"), ("x.export.npz", "x.smpl.npz"), ("x", "x.smpl.npz"),
                                            ("x.export", "x.smpl.npz"), ("my.export.copy.npz", "my.export.copy.smpl.npz")])  # fmt: skip
def test_smpl_output_for_drops_the_npz_and_export_suffixes(name, expected):
    assert smpl_output_for(Path("/out") / name) == Path("/out") / expected


def test_every_format_has_a_default_output_with_its_own_suffix():
    names = {fmt: default_output(Path("f.npz"), fmt).name for fmt in FORMATS}
    assert len(set(names.values())) == len(FORMATS)  # no two formats overwrite each other by default
    for fmt, name in names.items():
        assert name.endswith(".npz" if fmt in ("npz", "smpl") else f".{fmt}")


# -------------------------------------------------------------------------------------------- decimation


def test_decimate_thins_per_frame_arrays_only_and_keeps_the_timing(fits):
    raw = npz_arrays(fits)
    clip = load_clip(fits, decimate=3)
    assert clip.frame_index.tolist() == [0, 3, 6] and clip.frames == 3 and clip.decimate == 3
    assert clip.fps == pytest.approx(FPS / 3) and not clip.fps_assumed
    assert float(clip.data["fps"]) == pytest.approx(FPS / 3)
    np.testing.assert_allclose(clip.times, [0.0, 3 / FPS, 6 / FPS])  # seconds of the original frames
    energies = [k for k in raw if k.startswith("energy_") and k != "energy_norm"]
    assert energies  # energy_total and the per-term ones
    for key in ("pose", "pose_init", "camera", "camera_init", "keypoints3d", "keypoints3d_init", "keypoints2d", "observed2d", "observed", *energies):
        np.testing.assert_array_equal(clip.data[key], raw[key][::3], err_msg=key)
    for key in ("shape", "bone_names", "image_size", "E_norm", "keypoint_names", "body_model"):
        np.testing.assert_array_equal(clip.data[key], raw[key], err_msg=key)
    np.testing.assert_allclose(clip.root_translation, root_translation(raw["camera"][::3], clip.image_size, clip.focal))
    assert clip.first_frame == int(raw.get("first_frame", 0))


def test_decimate_by_more_than_the_frames_keeps_frame_zero(fits):
    clip = load_clip(fits, decimate=100)
    assert clip.frame_index.tolist() == [0] and clip.pose.shape[0] == 1 and clip.root_translation.shape == (1, 3)


def test_a_late_track_keeps_its_first_frame_and_numpy_integers_decimate(fits, tmp_path):
    late = rewrite_npz(fits, tmp_path / "late.npz", first_frame=np.array(120))
    clip = load_clip(late, decimate=np.int64(2))
    assert clip.first_frame == 120 and clip.frame_index.tolist() == [0, 2, 4, 6]


@pytest.mark.parametrize("bad", [0, -1, True, 2.0, "2", None])
def test_decimate_must_be_a_whole_number_of_at_least_one(fits, bad):
    with pytest.raises(BundleBodyError, match=r"^--decimate: --decimate must be a whole number >= 1, got"):
        load_clip(fits, decimate=bad)


# ------------------------------------------------------------------------------------------------ refusals


def test_inconsistent_shapes_are_refused_naming_file_and_key(fits, tmp_path):
    raw = npz_arrays(fits)
    cases = {
        "flat_pose": ({"pose": raw["pose"].reshape(T_FRAMES, -1)}, r"key 'pose' must be \(T, B, 3\)"),
        "short_camera": ({"camera": raw["camera"][:-1]}, rf"key 'camera' has shape \({T_FRAMES - 1}, 3\), expected \({T_FRAMES}, 3\)"),
        "keypoints": ({"keypoints3d": raw["keypoints3d"][:, :12]}, r"key 'keypoints3d' has shape .*expected \(7, 17, 3\)"),
        "bones": ({"bone_names": raw["bone_names"][:-1]}, r"key 'bone_names' has shape"),
        "image": ({"image_size": np.array([640.0, 480.0, 1.0])}, r"key 'image_size' has shape \(3,\), expected \(2,\)"),
    }
    for name, (changes, match) in cases.items():
        path = rewrite_npz(fits, tmp_path / f"{name}.npz", **changes)
        with pytest.raises(BundleBodyError, match=rf"{name}\.npz: {match}"):
            load_clip(path)


def test_non_finite_values_name_the_key_and_the_first_bad_frame(fits, tmp_path):
    raw = npz_arrays(fits)
    pose = raw["pose"].copy()
    pose[5, 2, 1] = np.inf
    with pytest.raises(BundleBodyError, match=r"pose_inf\.npz: key 'pose' holds non-finite values \(first at index 5\)"):
        load_clip(rewrite_npz(fits, tmp_path / "pose_inf.npz", pose=pose))
    keypoints = raw["keypoints3d"].copy()
    keypoints[2, 16, 0] = np.nan
    keypoints[4, 0, 0] = np.nan
    with pytest.raises(BundleBodyError, match=r"key 'keypoints3d' holds non-finite values \(first at index 2\)"):
        load_clip(rewrite_npz(fits, tmp_path / "kp_nan.npz", keypoints3d=keypoints))
    shape = raw["shape"].copy()
    shape[-1] = np.nan
    with pytest.raises(BundleBodyError, match=rf"key 'shape' holds non-finite values \(first at index {shape.size - 1}\)"):
        load_clip(rewrite_npz(fits, tmp_path / "shape_nan.npz", shape=shape))


@pytest.mark.parametrize("size", [[0.0, 480.0], [640.0, -1.0], [np.nan, 480.0], [np.inf, 480.0]])
def test_image_size_must_be_two_positive_finite_sizes(fits, tmp_path, size):
    path = rewrite_npz(fits, tmp_path / "size.npz", image_size=np.array(size))
    with pytest.raises(BundleBodyError, match=r"size\.npz: key 'image_size' must be two positive sizes in px"):
        load_clip(path)


@pytest.mark.parametrize("focal", [0.0, -500.0, float("nan"), float("inf")])
def test_a_bad_focal_length_names_the_option(fits, focal):
    with pytest.raises(BundleBodyError, match=r"^--focal: the focal length must be a positive number of pixels"):
        load_clip(fits, focal=focal)


def test_a_camera_with_no_scale_is_refused_naming_the_fits_file(fits, tmp_path):
    raw = npz_arrays(fits)
    camera = raw["camera"].copy()
    camera[3, 0] = 0.0  # a zero weak-perspective scale: no depth for the root
    path = rewrite_npz(fits, tmp_path / "flat.npz", camera=camera)
    with pytest.raises(BundleBodyError, match=r"flat\.npz: camera: frame 3: camera .* has no positive finite scale") as info:
        load_clip(path)
    assert info.value.where == str(path)


def test_a_camera_with_no_scale_is_named_by_its_frame_in_the_file_when_decimating(fits, tmp_path):
    camera = npz_arrays(fits)["camera"].copy()
    camera[6, 0] = 0.0
    path = rewrite_npz(fits, tmp_path / "flat6.npz", camera=camera)
    with pytest.raises(BundleBodyError, match=r"flat6\.npz: camera: frame 6:"):
        load_clip(path, decimate=3)


def test_an_unknown_frame_rate_is_assumed_and_said_once(fits, tmp_path):
    for name, fps in (("nan.npz", np.array(np.nan)), ("none.npz", None)):
        clip = load_clip(rewrite_npz(fits, tmp_path / name, fps=fps), decimate=2)
        assert clip.fps_assumed and clip.fps == 15.0, name
        assert [n for n in clip.notes if "assumed 30 fps" in n] == [f"{tmp_path / name}: no frame rate in the file, assumed 30 fps"]
        if fps is not None:
            assert np.isnan(clip.data["fps"])  # the file's unknown rate is not replaced by the assumption


# ----------------------------------------------------------------------------------------------- export_fits


def test_a_folder_as_out_gets_the_default_name_inside_it(fits, tmp_path):
    folder = tmp_path / "exports"
    folder.mkdir()
    result = export_fits(fits, "CSV", folder)  # the format's case does not matter
    assert result.paths == [folder / default_output(fits, "csv").name] and result.paths[0].is_file()
    assert any("camera frame" in n for n in result.notes)
    assert not any("is written as" in n for n in result.notes)


def test_no_out_writes_next_to_the_fits_file(fits, tmp_path):
    copy = rewrite_npz(fits, tmp_path / "walk.npz")
    result = export_fits(copy, "csv", up="z")
    assert result.paths == [tmp_path / "walk.csv"] and (tmp_path / "walk.csv").is_file()
    assert any("z-up world" in n for n in result.notes)


def test_an_unusual_file_name_is_written_as_asked_and_noted(fits, tmp_path):
    out = tmp_path / "motion.txt"
    result = export_fits(fits, "csv", out)
    assert result.paths == [out] and out.read_text().startswith("frame,")
    assert f"{out} is written as csv (the usual name ends in .csv)" in result.notes


@pytest.mark.parametrize("fmt", ["bvh", "gltf", "glb"])
def test_a_format_that_needs_the_body_model_refuses_without_one_and_writes_nothing(fits, tmp_path, fmt):
    out = tmp_path / f"o.{fmt}"
    with pytest.raises(BundleBodyError, match=rf"fits\.npz: exporting {fmt} needs the body model 'anny'"):
        export_fits(fits, fmt, out)
    assert not out.exists()


def test_an_unknown_up_axis_is_refused_before_reading(tmp_path):
    with pytest.raises(BundleBodyError, match=r"^--up: unknown up axis 'x' \(choose from"):
        export_fits(tmp_path / "never_read.npz", "csv", up="x")
    with pytest.raises(BundleBodyError, match=r"^--format: unknown export format 'fbx' \(choose from bvh, gltf, glb, npz, smpl, csv\)"):
        export_fits(tmp_path / "never_read.npz", "fbx")


def test_npz_of_an_anny_fit_needs_no_body_and_writes_only_the_copy(fits, tmp_path):
    out = tmp_path / "copy.npz"
    result = export_fits(fits, "npz", out, body_for=lambda clip: pytest.fail("an Anny fit has no SMPL-style npz"))
    assert result.paths == [out] and not smpl_output_for(out).exists()
    back = npz_arrays(out)
    np.testing.assert_array_equal(back["pose"], npz_arrays(fits)["pose"])
