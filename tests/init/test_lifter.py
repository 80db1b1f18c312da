"""The lifter (bundlebody.init): shipped weights, inference, box normalisation (its training: tests/training)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bundlebody.body.anny import ANNY_OPTIMISED_BONES
from bundlebody.body.rig import rig_keypoints
from bundlebody.errors import BundleBodyError
from bundlebody.eval.metrics import pa_mpjpe
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
from bundlebody.fitting import rest_initialisation
from bundlebody.init.lifter import box_normalise, default_lifter_path, flip_features, load_lifter

B = len(ANNY_OPTIMISED_BONES)


@pytest.fixture(scope="module")
def clip(anny64):
    g = torch.Generator().manual_seed(3)
    poses = smooth_pose_sequence(40, B, g)
    return make_clip(anny64, poses, seed=5)


def _keypoints(clip) -> torch.Tensor:
    return torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)


def _errors(body, params, truth):
    """Root-centred COCO-17 MPJPE and PA-MPJPE (mm) of ``params`` against ``truth (T, 17, 3)``."""
    rig = body.keypoint_rig(params.shape.to(torch.float64), "coco17", shape_derivatives=False).to(torch.float64)
    X = rig_keypoints(rig, params.pose.to(torch.float64))
    mid = lambda P: 0.5 * (P[:, 11:12] + P[:, 12:13])  # noqa: E731  (mid-hip)
    mpjpe = 1000 * float(((X - mid(X)) - (truth - mid(truth))).norm(dim=-1).mean())
    pa = 1000 * float(np.mean(pa_mpjpe(X.numpy(), truth.numpy())))
    return mpjpe, pa


def test_shipped_weights_load_and_predict(anny64, clip):
    path = default_lifter_path()
    assert path.is_file() and path.stat().st_size < 16_000_000
    text = path.with_suffix(".txt").read_text()
    assert "Licence" in text and "Held-out" in text and "PA-MPJPE" in text
    lifter = load_lifter()
    lifter.check_body(anny64)
    assert lifter.provenance == text
    params = lifter.predict(_keypoints(clip))
    T = clip.keypoints_2d.shape[0]
    assert params.shape.shape == (anny64.shape_dim,)
    assert params.pose.shape == (T, B, 3)
    assert params.camera.shape == (T, 3)
    for t in (params.shape, params.pose, params.camera):
        assert t.dtype == torch.float64 and bool(torch.isfinite(t).all())
    assert bool((params.camera[:, 0] > 0).all())
    # The camera is in image pixels: the predicted keypoints land near the detections.
    rig = anny64.keypoint_rig(params.shape, "coco17", shape_derivatives=False).to(torch.float64)
    x = params.camera[:, None, :1] * rig_keypoints(rig, params.pose)[..., :2] + params.camera[:, None, 1:]
    seen = clip.confidences > 0
    err = (x - clip.keypoints_2d).norm(dim=-1)[seen]
    height = float((clip.keypoints_2d[..., 1].amax(1) - clip.keypoints_2d[..., 1].amin(1)).mean())
    assert float(err.median()) < 0.1 * height


def test_better_than_rest_initialisation(anny64, clip):
    """3D keypoint error (mid-hip-centred) beats the rest pose on the default synthetic clip. Its poses are
    the rest A-pose plus small sinusoids, so the rest pose's *shape* of the body is already close there
    (PA-MPJPE about 39 vs the lifter's 46 mm); on a livelier clip the lifter wins on both."""
    kp = _keypoints(clip)
    lifted = _errors(anny64, load_lifter().predict(kp), clip.keypoints_3d)
    rest = _errors(anny64, rest_initialisation(anny64, kp), clip.keypoints_3d)
    assert lifted[0] < 0.85 * rest[0], (lifted, rest)
    g = torch.Generator().manual_seed(4)
    lively = make_clip(anny64, smooth_pose_sequence(40, B, g, amplitude=0.6), seed=5)
    kp = _keypoints(lively)
    lifted = _errors(anny64, load_lifter().predict(kp), lively.keypoints_3d)
    rest = _errors(anny64, rest_initialisation(anny64, kp), lively.keypoints_3d)
    assert lifted[0] < 0.8 * rest[0] and lifted[1] < 0.8 * rest[1], (lifted, rest)


def test_empty_frames_copy_the_nearest_predicted_frame(clip):
    kp = _keypoints(clip).clone()
    lifter = load_lifter()
    full, _, usable = lifter.predict_frames(kp)
    assert bool(usable.all())
    kp[[0, 3, 4], :, 2] = 0.0
    kp[7, :, 2] = 0.0
    kp[7, 5, 2] = 0.9  # a single keypoint is nothing to normalise by either
    kp[4, :, :2] = float("nan")  # missing coordinates are ignored with conf 0
    params = lifter.predict(kp)
    assert bool(torch.isfinite(params.pose).all() and torch.isfinite(params.camera).all())
    for frame, source in ((0, 1), (3, 2), (4, 5), (7, 6)):
        assert torch.equal(params.pose[frame], params.pose[source])
        assert torch.equal(params.camera[frame], params.camera[source])
    assert torch.allclose(params.pose[2], full.pose[2], atol=1e-6)  # untouched frames predict as before
    kp[:, :, 2] = 0.0
    with pytest.raises(BundleBodyError, match="keypoints"):
        lifter.predict(kp)


def test_corrupt_weights_name_the_file(tmp_path):
    data = default_lifter_path().read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a weights file" * 100)
    other = tmp_path / "other.pt"
    torch.save({"format": "something else"}, other)
    for path in (truncated, garbage, other, tmp_path / "missing.pt"):
        with pytest.raises(BundleBodyError) as info:
            load_lifter(path)
        assert str(path) in str(info.value)


def test_box_normalisation_is_invariant_to_translation_and_scale():
    g = torch.Generator().manual_seed(0)
    kp = torch.rand(6, 17, 3, generator=g, dtype=torch.float64)
    kp[..., :2] = 300 * kp[..., :2] + 50
    kp[:, 3, 2] = 0.0  # missing
    kp[:, 4, 2] = 0.05  # detected but below the box threshold
    kp[1, :, 2] = 0.0
    kp[1, :3, 2] = 0.04  # only weak keypoints: they make the box
    a = box_normalise(kp)
    moved = kp.clone()
    moved[..., :2] = 2.7 * kp[..., :2] + torch.tensor([-500.0, 1234.0], dtype=torch.float64)
    moved[:, 3, :2] = float("nan")
    b = box_normalise(moved)
    assert torch.allclose(a.features, b.features, atol=1e-9)
    assert torch.allclose(b.scale, 2.7 * a.scale)
    assert torch.allclose(b.centre, 2.7 * a.centre + torch.tensor([-500.0, 1234.0], dtype=torch.float64))
    assert bool((a.features[:, 3] == 0).all())  # missing keypoints are zeros
    assert bool(a.usable.all())
    box = a.features[0, [k for k in range(17) if k not in (3, 4)], :2]  # the box keypoints' larger side is 1
    assert float((box.amax(0) - box.amin(0)).max()) == pytest.approx(1.0)
    assert float(box.abs().max()) == pytest.approx(0.5)
    # Mirroring twice is the identity.
    assert torch.equal(flip_features(flip_features(a.features)), a.features)


def test_flip_disagreement_is_mirror_symmetric_and_fills_like_predict(anny64, clip):
    """The lifter's self-estimate of its error: mirroring the image mirrors it (keypoint k of the mirrored image
    reads keypoint flip(k) of the original, to Anny's sub-mm asymmetry), frames the lifter cannot use copy their
    nearest usable frame's, and the trust made from it is 1 at no disagreement and 1/2 at the scale."""
    from bundlebody.body.model import COCO17_FLIP
    from bundlebody.init.lifter import keypoint_trust

    lifter = load_lifter()
    rig = anny64.keypoint_rig(torch.zeros(anny64.shape_dim, dtype=torch.float64), "coco17", shape_derivatives=False).to(torch.float64)
    kp = _keypoints(clip).to(torch.float64)
    d = lifter.flip_disagreement(kp, rig)
    assert d.shape == (kp.shape[0], 17) and d.dtype == torch.float64
    assert bool((d >= 0).all()) and 0.005 < float(d.mean()) < 0.3  # a real network disagrees a little with itself
    mirrored = kp[:, list(COCO17_FLIP)].clone()
    mirrored[..., 0] = 1000.0 - mirrored[..., 0]
    d_mirrored = lifter.flip_disagreement(mirrored, rig)
    assert torch.allclose(d_mirrored, d[:, list(COCO17_FLIP)], atol=2e-3)
    assert not torch.allclose(d, d[:, list(COCO17_FLIP)], atol=2e-3)  # the check above is not trivially true

    holes = kp.clone()
    holes[[0, 5], :, 2] = 0.0
    d_holes = lifter.flip_disagreement(holes, rig)
    assert torch.equal(d_holes[0], d_holes[1]) and torch.equal(d_holes[5], d_holes[4])
    assert torch.allclose(d_holes[2], d[2], atol=1e-9)
    holes[:, :, 2] = 0.0
    with pytest.raises(BundleBodyError, match="no frame"):
        lifter.flip_disagreement(holes, rig)

    trust = keypoint_trust(torch.tensor([0.0, 0.03, 0.09]), 0.03)
    assert torch.allclose(trust, torch.tensor([1.0, 0.5, 0.1]))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(BundleBodyError, match="trust scale"):
            keypoint_trust(trust, bad)


def test_lifter_initialiser_predicts_and_says_how_sure_it_is(anny64, clip):
    from bundlebody.init.lifter import LifterInitialiser, keypoint_trust

    kp = _keypoints(clip).to(torch.float64)
    initialise = LifterInitialiser()
    init = initialise(anny64, kp)
    expected = load_lifter().predict(kp)
    assert torch.equal(init.pose, expected.pose) and torch.equal(init.shape, expected.shape)
    rig = anny64.keypoint_rig(init.shape, "coco17", shape_derivatives=False).to(torch.float64)
    trust = initialise.trust(anny64, kp, init, 0.03)
    assert torch.equal(trust, keypoint_trust(load_lifter().flip_disagreement(kp, rig), 0.03))
    assert trust.shape == (kp.shape[0], 17) and bool(((trust > 0) & (trust <= 1)).all()) and float(trust.min()) < 0.99
    with pytest.raises(BundleBodyError, match="lifter weights not found"):
        LifterInitialiser(default_lifter_path().with_name("missing.pt"))(anny64, kp)
