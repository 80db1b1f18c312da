"""``bundlebody.body.model``: the keypoint tables every model shares (COCO-17 and std17 names, their
left/right flip tables as involutions mapping left names to right names, the 12 limb joints) and
``KeypointRig`` on a hand-built two-bone rig (sizes, ``to`` casting every float tensor and nothing else, the
documented keypoint formula ``x_k = sum_b w_kb head_b + M_b offset_kb`` checked by hand), and the
``BodyModel`` protocol and shared keypoint sets on a synthetic SMPL model.

The models' own rigs and forward passes are checked in ``tests/body/test_anny.py`` and ``test_smpl.py``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smpl_synthetic import FACE_IDS, dense_arrays, synthetic_arrays  # noqa: E402

from bundlebody.body.model import (  # noqa: E402
    COCO17_FLIP,
    COCO17_NAMES,
    LIMB12_STD17,
    STD17_FLIP,
    STD17_NAMES,
    BodyModel,
    KeypointRig,
)
from bundlebody.body.rig import rig_keypoints  # noqa: E402


def _mirror_name(name: str) -> str:
    for a, b in (("left_", "right_"), ("right_", "left_"), ("l_", "r_"), ("r_", "l_")):
        if name.startswith(a):
            return b + name[len(a) :]
    return name


@pytest.mark.parametrize("names, flip", [(COCO17_NAMES, COCO17_FLIP), (STD17_NAMES, STD17_FLIP)], ids=["coco17", "std17"])
def test_flip_table_is_an_involution_mapping_left_names_to_right_names(names, flip):
    assert len(names) == len(flip) == 17 and len(set(names)) == 17
    assert sorted(flip) == list(range(17))  # a permutation
    assert [flip[flip[i]] for i in range(17)] == list(range(17))  # mirroring twice is the identity
    for i, j in enumerate(flip):
        assert names[j] == _mirror_name(names[i]), (names[i], names[j])


def test_coco17_is_in_coco_order():
    assert COCO17_NAMES[:5] == ("nose", "left_eye", "right_eye", "left_ear", "right_ear")
    assert COCO17_NAMES[-2:] == ("left_ankle", "right_ankle")
    # COCO alternates left, right from the eyes on
    assert all(COCO17_NAMES[k].startswith("left_") and COCO17_NAMES[k + 1].startswith("right_") for k in range(1, 17, 2))


def test_limb12_is_the_shoulders_elbows_wrists_hips_knees_ankles():
    limbs = [STD17_NAMES[i] for i in LIMB12_STD17]
    assert limbs == ["l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
                     "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle"]  # fmt: skip
    # closed under mirroring: a left/right swap of a pose keeps the same 12 joints
    assert sorted(STD17_FLIP[i] for i in LIMB12_STD17) == sorted(LIMB12_STD17)


def _two_bone_rig(dtype=torch.float64, derivatives: bool = True) -> KeypointRig:
    """A root at the origin and a child 1 m up (model axes, z up); keypoint 0 on the root, 1 half on each."""
    S = 2
    return KeypointRig(
        parents=torch.tensor([-1, 0]),
        heads=torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=dtype),
        weights=torch.tensor([[1.0, 0.0], [0.5, 0.5]], dtype=dtype),
        offsets=torch.tensor([[[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]], [[0.0, 0.2, 0.0], [0.0, 0.0, 0.3]]], dtype=dtype),
        model_to_camera=torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=dtype),  # z up -> -y
        d_heads=torch.ones(2, 3, S, dtype=dtype) if derivatives else None,
        d_offsets=torch.ones(2, 2, 3, S, dtype=dtype) if derivatives else None,
        names=("a", "b"),
    )


def test_rig_sizes():
    rig = _two_bone_rig()
    assert rig.bone_count == 2 and rig.shape_dim == 2
    assert _two_bone_rig(derivatives=False).shape_dim == 0


def test_rig_to_casts_every_float_tensor_and_keeps_the_rest():
    rig = _two_bone_rig(torch.float64)
    cast = rig.to(torch.float32)
    for name in ("heads", "weights", "offsets", "model_to_camera", "d_heads", "d_offsets"):
        tensor = getattr(cast, name)
        assert tensor.dtype == torch.float32, name
        torch.testing.assert_close(tensor, getattr(rig, name).float(), rtol=0, atol=0)
    assert cast.parents.dtype == torch.int64 and cast.parents.tolist() == [-1, 0]
    assert cast.names == ("a", "b")
    assert rig.heads.dtype == torch.float64  # the original is unchanged
    no_shape = _two_bone_rig(derivatives=False).to(torch.float32)
    assert no_shape.d_heads is None and no_shape.d_offsets is None and no_shape.heads.dtype == torch.float32


def test_rig_keypoints_follow_the_documented_blend_by_hand():
    rig = _two_bone_rig()
    C = rig.model_to_camera
    v = lambda *xyz: torch.tensor(xyz, dtype=torch.float64)  # noqa: E731
    # zero pose: x_k = sum_b w_kb C head_b + C offset_kb (every bone at its rest orientation C)
    rest = rig_keypoints(rig, torch.zeros(1, 2, 3, dtype=torch.float64))[0]
    torch.testing.assert_close(rest[0], C @ v(0.1, 0.0, 0.0))
    torch.testing.assert_close(rest[1], 0.5 * C @ rig.heads[1] + C @ v(0.0, 0.2, 0.0) + C @ v(0.0, 0.0, 0.3))
    # bend the child 90 degrees about the model x axis: its offset (0, 0, 0.3) turns to (0, -0.3, 0)
    pose = torch.zeros(1, 2, 3, dtype=torch.float64)
    pose[0, 1, 0] = math.pi / 2
    bent = rig_keypoints(rig, pose)[0]
    torch.testing.assert_close(bent[0], rest[0])  # the root keypoint does not move
    torch.testing.assert_close(bent[1], rest[1] - C @ v(0.0, 0.0, 0.3) + C @ v(0.0, -0.3, 0.0))


def test_a_cast_rig_gives_the_same_keypoints_to_float32_precision():
    rig = _two_bone_rig()
    pose = torch.tensor([[[0.3, -0.2, 0.1], [0.5, 0.4, -0.6]]], dtype=torch.float64)
    translation = torch.tensor([[0.1, -0.2, 3.0]], dtype=torch.float64)
    exact = rig_keypoints(rig, pose, translation)
    single = rig_keypoints(rig.to(torch.float32), pose.float(), translation.float())
    assert single.dtype == torch.float32
    torch.testing.assert_close(single.double(), exact, atol=1e-6, rtol=0)


def test_the_smpl_body_satisfies_the_protocol_with_the_shared_keypoint_sets():
    from bundlebody.body.smpl import SmplBody

    body = SmplBody.from_arrays(dense_arrays(synthetic_arrays(24)), face_vertex_ids=FACE_IDS)
    assert isinstance(body, BodyModel)
    assert body.keypoint_sets["coco17"] == COCO17_NAMES and body.keypoint_sets["std17"] == STD17_NAMES
    rig = body.keypoint_rig(torch.zeros(body.shape_dim))
    assert rig.names == COCO17_NAMES and rig.bone_count == len(body.optimised_bones)
    assert all(int(p) < b for b, p in enumerate(rig.parents))  # parents come before children
    torch.testing.assert_close(rig.weights.sum(1), torch.ones(17))  # rows sum to 1
