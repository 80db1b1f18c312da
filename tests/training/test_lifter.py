"""The lifter's training pieces (training/lifter.py): batched kinematics, mirroring, deterministic synthesis."""

from __future__ import annotations

import torch

from bundlebody.body.anny import ANNY_OPTIMISED_BONES
from bundlebody.body.model import COCO17_FLIP
from bundlebody.body.rig import rig_keypoints
from bundlebody.body.rotations import rotmat_to_rotvec, rotvec_to_rotmat
from bundlebody.init.lifter import box_normalise, mirror_rotations
from bundlebody.training import lifter as train

B = len(ANNY_OPTIMISED_BONES)


def test_training_pieces(anny64):
    """The batched kinematics equal rig_keypoints, mirroring is exact, and data synthesis is deterministic."""
    cfg = train.TrainConfig()
    shapes = torch.tensor([[0.5, 0.2, 0.0, 0.0, 0.0, -0.5], [-0.5, 0.6, 0.3, -0.2, 0.4, 0.3]], dtype=torch.float64)
    anchors = train.build_anchors(anny64, shapes)
    g = torch.Generator().manual_seed(1)
    pose = 0.4 * torch.randn(8, B, 3, generator=g, dtype=torch.float64)
    R = rotvec_to_rotmat(pose).to(torch.float32)
    for a in range(2):
        rig = anny64.keypoint_rig(shapes[a], "coco17", shape_derivatives=False)
        got = train.anchor_keypoints(anchors, torch.full((8,), a), R)
        assert torch.allclose(got[:, :17].double(), rig_keypoints(rig, pose), atol=1e-5)
    # The linearised rig is exact at the anchor.
    same = train.anchor_keypoints(anchors, torch.zeros(8, dtype=torch.long), R, anchors.shapes[[0] * 8])
    assert torch.allclose(same, train.anchor_keypoints(anchors, torch.zeros(8, dtype=torch.long), R), atol=1e-6)
    # Mirror: the mirrored pose's keypoints are the mirrored keypoints.
    X = train.anchor_keypoints(anchors, torch.zeros(8, dtype=torch.long), R)[:, :17]
    Xm = train.anchor_keypoints(anchors, torch.zeros(8, dtype=torch.long), mirror_rotations(R))[:, :17]
    flipped = X[:, list(COCO17_FLIP)] * torch.tensor([-1.0, 1.0, 1.0])
    assert torch.allclose(Xm, flipped, atol=1e-3)  # Anny is symmetric to ~0.2 mm
    assert torch.allclose(rotmat_to_rotvec(mirror_rotations(mirror_rotations(R)).double()), pose, atol=1e-4)
    # Synthesis is deterministic given the seed, and the target camera is exact for the root.
    own = torch.zeros(8, dtype=torch.long)
    out = []
    for _ in range(2):
        gen = torch.Generator().manual_seed(7)
        out.append(train.synthesise(R, own, anchors, torch.arange(8), gen, cfg))
    (b1, d1, cam), (b2, d2, _) = out
    assert torch.equal(d1, d2) and torch.equal(b1.features, b2.features)
    assert d1.shape == (8, 17, 3) and bool(((d1[..., 2] >= 0) & (d1[..., 2] <= 1)).all())
    root_px = cam.focal[:, None] * cam.root[:, :2] / cam.root[:, 2:] + cam.principal
    norm = box_normalise(d1)
    t_px = norm.centre + norm.scale[:, None] * b1.translation
    assert torch.allclose(t_px, root_px, atol=1e-3)
