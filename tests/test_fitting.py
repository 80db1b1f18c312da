"""fitting.py: the initialisation file reader, E_norm's denominator, the rest initialisation, camera-scale repair."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import torch

from bundlebody.errors import BundleBodyError
from bundlebody.fitting import positive_camera_scale, read_initialisation, rest_initialisation, trajectory_length
from bundlebody.solve.problem import BodyParams

T, B, S = 5, 16, 6


def _arrays():
    rng = np.random.default_rng(0)
    return {"pose": rng.normal(size=(T, B, 3)), "camera": rng.normal(size=(T, 3)), "shape": rng.normal(size=S), "other": np.arange(3)}


def test_initialisation_file_round_trip_and_refusals(tmp_path):
    good = tmp_path / "init.npz"
    arrays = _arrays()
    np.savez(good, **arrays)
    params = read_initialisation(good, T, B, S)
    np.testing.assert_array_equal(params.pose.numpy(), arrays["pose"])
    np.testing.assert_array_equal(params.camera.numpy(), arrays["camera"])
    assert params.shape.dtype == torch.float64
    cases = [
        ({"pose": arrays["pose"][:4]}, "'pose' has shape (4, 16, 3)"),
        ({"camera": np.full((T, 3), np.nan)}, "'camera' has non-finite values"),
        ({"shape": np.array(["a"] * S)}, "'shape' has shape"),
    ]
    for change, message in cases:
        bad = tmp_path / "bad.npz"
        np.savez(bad, **{**arrays, **change})
        with pytest.raises(BundleBodyError, match=message.replace("(", r"\(").replace(")", r"\)")) as error:
            read_initialisation(bad, T, B, S)
        assert str(bad) in str(error.value)
    missing = {k: v for k, v in arrays.items() if k != "camera"}
    np.savez(tmp_path / "missing.npz", **missing)
    with pytest.raises(BundleBodyError, match="camera"):
        read_initialisation(tmp_path / "missing.npz", T, B, S)
    with pytest.raises(BundleBodyError, match="not found"):
        read_initialisation(tmp_path / "nope.npz", T, B, S)
    # a member that declares far more than the expected pose is refused before it is inflated
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        buf = io.BytesIO()
        np.save(buf, np.zeros((T * 1000, B, 3)))
        z.writestr("pose.npy", buf.getvalue())
        for key in ("camera", "shape"):
            buf = io.BytesIO()
            np.save(buf, arrays[key])
            z.writestr(f"{key}.npy", buf.getvalue())
    with pytest.raises(BundleBodyError, match="bomb.npz"):
        read_initialisation(bomb, T, B, S)


def test_trajectory_length_is_the_summed_keypoint_steps():
    X = torch.zeros(3, 2, 3, dtype=torch.float64)
    X[1, 0, 0] = 3.0
    X[1, 0, 1] = 4.0  # a 5 m step of keypoint 0, then back; keypoint 1 still
    assert float(trajectory_length(X)) == pytest.approx(10.0)
    assert float(trajectory_length(X[:1])) == 0.0


def test_rest_initialisation_fits_each_frames_camera_and_fills_empty_frames(anny64):
    rig = anny64.keypoint_rig(torch.zeros(anny64.shape_dim, dtype=torch.float64), "coco17", shape_derivatives=False)
    from bundlebody.body.rig import rig_keypoints

    X = rig_keypoints(rig.to(torch.float64), torch.zeros(3, len(anny64.optimised_bones), 3, dtype=torch.float64))
    scale, shift = 300.0, torch.tensor([400.0, 250.0], dtype=torch.float64)
    keypoints = torch.cat([scale * X[..., :2] + shift, torch.ones(3, 17, 1, dtype=torch.float64)], -1)
    keypoints[1, :, 2] = 0.0  # nobody seen in frame 1
    init = rest_initialisation(anny64, keypoints)
    torch.testing.assert_close(init.camera[0], torch.tensor([scale, *shift.tolist()], dtype=torch.float64), rtol=1e-9, atol=1e-6)
    torch.testing.assert_close(init.camera[1], init.camera[0])  # the nearest seen frame's camera


def test_a_frame_without_a_positive_camera_scale_takes_its_nearest_good_frames_camera():
    pose = torch.zeros(3, B, 3, dtype=torch.float64)
    camera = torch.tensor([[200.0, 1.0, 2.0], [-200.0, 5.0, 6.0], [float("nan"), 0.0, 0.0]], dtype=torch.float64)
    fixed = positive_camera_scale(BodyParams(torch.zeros(S, dtype=torch.float64), pose, camera))
    torch.testing.assert_close(fixed.camera, camera[[0, 0, 0]])
    good = BodyParams(torch.zeros(S, dtype=torch.float64), pose, camera[[0, 0, 0]])
    assert positive_camera_scale(good) is good
    with pytest.raises(BundleBodyError, match="no frame with a positive camera scale"):
        positive_camera_scale(BodyParams(good.shape, pose, -camera[[0, 0, 0]]))


def test_initialise_with_trust_weighs_the_lifters_keypoints_only_when_asked(anny64):
    import dataclasses

    from bundlebody.body.rig import rig_keypoints
    from bundlebody.config import PRESETS
    from bundlebody.fitting import initialise_with_trust
    from bundlebody.init.lifter import LifterInitialiser, keypoint_trust, load_lifter

    rig = anny64.keypoint_rig(torch.zeros(anny64.shape_dim, dtype=torch.float64), "coco17", shape_derivatives=False).to(torch.float64)
    pose = 0.2 * torch.randn(4, len(anny64.optimised_bones), 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    X = rig_keypoints(rig, pose)
    keypoints = torch.cat([300.0 * X[..., :2] + 250.0, torch.ones(4, 17, 1, dtype=torch.float64)], -1)
    lifter = LifterInitialiser()
    off = PRESETS["h36m"]
    assert off.init_trust_m is None
    init, trust = initialise_with_trust(lifter, anny64, keypoints, off)
    assert trust is None
    torch.testing.assert_close(init.pose, lifter(anny64, keypoints).pose)
    on = dataclasses.replace(off, init_trust_m=0.03)
    init_on, trust_on = initialise_with_trust(lifter, anny64, keypoints, on)
    torch.testing.assert_close(init_on.pose, init.pose)
    assert trust_on.shape == (4, 17) and bool(((trust_on > 0) & (trust_on <= 1)).all())
    posed_rig = anny64.keypoint_rig(init.shape.to(torch.float64), "coco17", shape_derivatives=False).to(torch.float64)
    expected = keypoint_trust(load_lifter(None).flip_disagreement(keypoints, posed_rig), 0.03)
    torch.testing.assert_close(trust_on, expected)
    assert not torch.allclose(trust_on, torch.ones_like(trust_on))  # the lifter does doubt some keypoints
    with pytest.raises(BundleBodyError, match="lifter's initialisation") as error:
        initialise_with_trust(rest_initialisation, anny64, keypoints, on)
    assert error.value.where == "init_trust_m"
