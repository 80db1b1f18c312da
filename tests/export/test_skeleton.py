"""``export.skeleton``: the optimised skeleton of a fit in an export world, and its skinning weights.

``tests/export/test_export.py`` checks the exported BVH/glTF files against the body models. Here the
module's own outputs are checked directly: the local rotations and offsets chain (``G_c = G_p L_c``,
``p_c = p_p + G_p offset_c``) to the fit's posed heads; a zero pose is the rest skeleton; linear blend
skinning of the rest mesh with ``folded_vertex_weights`` and those transforms reproduces the body model's
own forward pass (exactly for an SMPL-H model without pose correctives, whose hand joints fold onto the
wrists); the folding against a brute-force walk up the tree; end sites on the std17 points they are named
after; ``top_influences`` against a brute-force top-k; and ``check_body`` refusing another model's fit.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from npz_files import rewrite_npz  # noqa: E402
from smpl_synthetic import synthetic_smpl_body  # noqa: E402

from bundlebody.config import PRESETS  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence  # noqa: E402
from bundlebody.export.api import load_clip  # noqa: E402
from bundlebody.export.root_motion import camera_to_world  # noqa: E402
from bundlebody.export.skeleton import (  # noqa: E402
    SkeletonMotion,
    check_body,
    folded_vertex_weights,
    optimised_indices,
    rest_mesh,
    skeleton_motion,
    top_influences,
)
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.io.fits import write_fit  # noqa: E402


def _fits(body, directory: Path, frames: int, seed: int) -> Path:
    poses = smooth_pose_sequence(frames, len(body.optimised_bones), torch.Generator().manual_seed(seed))
    clip = make_clip(body, poses, seed=seed)
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(body, keypoints, clip.image_size, PRESETS["h36m"], "none", init=clip.init)
    return write_fit(directory, fit, body, fps=25.0)[0]


@pytest.fixture(scope="module")
def anny_fits(tmp_path_factory, anny32) -> Path:
    return _fits(anny32, tmp_path_factory.mktemp("anny_fit"), 4, seed=3)


@pytest.fixture(scope="module")
def smplh_body(tmp_path_factory):
    """A synthetic SMPL-H model (52 joints, 22 optimised, dense weights) with no pose correctives: pure LBS."""
    return synthetic_smpl_body(tmp_path_factory.mktemp("smplh"), 52, pose_correctives=False)


@pytest.fixture(scope="module")
def smplh_fits(tmp_path_factory, smplh_body) -> Path:
    return _fits(smplh_body, tmp_path_factory.mktemp("smplh_fit"), 3, seed=5)


def _world_rotations(skel: SkeletonMotion) -> np.ndarray:
    """``G_c = G_p L_c`` down the tree (parents come first)."""
    G = np.zeros_like(skel.local_rotations)
    for b, p in enumerate(skel.parents):
        G[:, b] = skel.local_rotations[:, b] if p < 0 else G[:, p] @ skel.local_rotations[:, b]
    return G


def _chained_heads(skel: SkeletonMotion) -> np.ndarray:
    G = _world_rotations(skel)
    P = np.zeros_like(skel.heads)
    for b, p in enumerate(skel.parents):
        P[:, b] = skel.root_positions if p < 0 else P[:, p] + np.einsum("tij,j->ti", G[:, p], skel.offsets[b])
    return P


def _skin(skel: SkeletonMotion, body, shape: np.ndarray) -> np.ndarray:
    """Posed world vertices by linear blend skinning of the rest mesh with every folded weight."""
    vertices, _ = rest_mesh(body, shape)
    rest = vertices @ skel.to_world.T
    W = folded_vertex_weights(body)
    G = _world_rotations(skel)
    return np.einsum("vb,tbij,vbj->tvi", W, G, rest[:, None] - skel.rest_heads[None]) + np.einsum("vb,tbi->tvi", W, skel.heads)


def _forward_world(body, clip, up: str) -> np.ndarray:
    with torch.no_grad():
        out = body.forward(torch.as_tensor(clip.shape, dtype=body.dtype), torch.as_tensor(clip.pose, dtype=body.dtype),
                           torch.as_tensor(clip.root_translation, dtype=body.dtype))  # fmt: skip
    return out.vertices.double().numpy() @ camera_to_world(up).T


# -------------------------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("model", ["anny", "smplh"])
@pytest.mark.parametrize("up", ["y", "z"])
def test_local_rotations_and_offsets_chain_to_the_posed_heads(request, model, up):
    body = request.getfixturevalue("anny32" if model == "anny" else "smplh_body")
    clip = load_clip(request.getfixturevalue(f"{model}_fits"))
    skel = skeleton_motion(clip, body, up)
    T, B = clip.pose.shape[:2]
    assert skel.names == tuple(body.optimised_bones) and skel.up == up and skel.local_rotations.shape == (T, B, 3, 3)
    np.testing.assert_allclose(skel.to_world, camera_to_world(up), atol=0)
    for R in (skel.model_to_world, *skel.local_rotations.reshape(-1, 3, 3)):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(_chained_heads(skel), skel.heads, atol=1e-9)
    np.testing.assert_allclose(skel.heads[:, 0], skel.root_positions, atol=1e-12)
    np.testing.assert_allclose(skel.root_positions, clip.root_translation @ camera_to_world(up).T, atol=1e-12)
    # the rest skeleton: root at the origin, each offset the difference of the rest heads
    assert np.abs(skel.offsets[0]).max() == 0 and np.abs(skel.rest_heads[0]).max() < 1e-12
    parents = np.maximum(skel.parents, 0)
    np.testing.assert_allclose(skel.offsets[1:], (skel.rest_heads - skel.rest_heads[parents])[1:], atol=1e-12)


def test_zero_pose_is_the_rest_skeleton_carried_by_the_root(anny32, anny_fits, tmp_path):
    clip = load_clip(anny_fits)
    still = load_clip(rewrite_npz(anny_fits, tmp_path / "still.npz", pose=np.zeros_like(clip.pose)))
    skel = skeleton_motion(still, anny32, "y")
    np.testing.assert_allclose(skel.local_rotations, np.broadcast_to(np.eye(3), skel.local_rotations.shape), atol=1e-12)
    np.testing.assert_allclose(skel.heads, skel.root_positions[:, None] + skel.rest_heads[None], atol=1e-9)
    moving = skeleton_motion(clip, anny32, "y")
    np.testing.assert_allclose(moving.rest_heads, skel.rest_heads, atol=0)  # the rest skeleton depends on the shape only
    assert np.abs(moving.heads - skel.heads).max() > 0.05


def test_the_tree_orders(anny32, anny_fits):
    skel = skeleton_motion(load_clip(anny_fits), anny32, "y")
    B = len(skel.names)
    assert skel.parents[0] == -1 and all(0 <= p < b for b, p in enumerate(skel.parents) if b)
    kids = skel.children
    assert sorted(c for cs in kids for c in cs) == list(range(1, B))
    assert all(skel.parents[c] == b for b, cs in enumerate(kids) for c in cs)
    order = skel.depth_first()
    assert sorted(order) == list(range(B)) and order[0] == 0
    position = {b: i for i, b in enumerate(order)}

    def subtree(b: int) -> set[int]:
        return {b}.union(*(subtree(c) for c in kids[b]))

    for b in range(B):  # depth first: every subtree is one contiguous run, its root first
        span = sorted(position[x] for x in subtree(b))
        assert span == list(range(position[b], position[b] + len(span)))


def test_end_sites_sit_on_the_std17_points_or_the_mesh_tip(anny32, anny_fits):
    clip = load_clip(anny_fits)
    skel = skeleton_motion(clip, anny32, "y")
    leaves = {b for b, kids in enumerate(skel.children) if not kids}
    assert set(skel.end_sites) == set(skel.end_site_names) == leaves
    B = len(anny32.optimised_bones)
    with torch.no_grad():
        rest = anny32.forward(torch.as_tensor(clip.shape, dtype=anny32.dtype), torch.zeros(1, B, 3, dtype=anny32.dtype),
                              keypoint_set="std17").keypoints[0].double().numpy() @ skel.to_world.T  # fmt: skip
    names = list(anny32.keypoint_sets["std17"])
    on_points = 0
    for leaf, what in skel.end_site_names.items():
        site = skel.end_sites[leaf]
        assert np.linalg.norm(site) >= 0.01, (skel.names[leaf], site)
        if what == "mesh tip":  # along the bone, at least 5 cm
            bone = skel.rest_heads[leaf] - skel.rest_heads[skel.parents[leaf]]
            assert site @ bone / (np.linalg.norm(site) * np.linalg.norm(bone)) == pytest.approx(1.0, abs=1e-9)
            assert np.linalg.norm(site) >= 0.05
        else:
            np.testing.assert_allclose(skel.rest_heads[leaf] + site, rest[names.index(what)], atol=2e-5)
            on_points += 1
    assert on_points == 4  # ankles and wrists
    assert sorted(w for w in skel.end_site_names.values() if w != "mesh tip") == ["l_ankle", "l_wrist", "r_ankle", "r_wrist"]


# ---------------------------------------------------------------------------------------------- skinning


def test_skinning_with_the_folded_weights_reproduces_an_lbs_model_exactly(smplh_body, smplh_fits):
    clip = load_clip(smplh_fits)
    skel = skeleton_motion(clip, smplh_body, "z")
    np.testing.assert_allclose(_skin(skel, smplh_body, clip.shape), _forward_world(smplh_body, clip, "z"), atol=1e-9)


def test_skinning_with_the_folded_weights_reproduces_anny(anny32, anny_fits):
    clip = load_clip(anny_fits)
    skel = skeleton_motion(clip, anny32, "y")
    error = np.linalg.norm(_skin(skel, anny32, clip.shape) - _forward_world(anny32, clip, "y"), axis=-1)
    assert error.mean() < 1e-4 and error.max() < 2e-3, (error.mean(), error.max())  # float32 model


def test_folded_weights_match_a_walk_up_the_tree(smplh_body):
    W = folded_vertex_weights(smplh_body)
    dense = smplh_body._weights.double().numpy()  # (V, 52): the model's own weights on its full skeleton
    optimised = optimised_indices(smplh_body)
    assert optimised == list(range(22)) and W.shape == (dense.shape[0], 22)
    expected = np.zeros_like(W)
    for joint in range(dense.shape[1]):
        owner = joint
        while owner not in optimised:  # a hand joint: up to its wrist
            owner = smplh_body.bone_parents[owner]
        expected[:, optimised.index(owner)] += dense[:, joint]
    expected /= expected.sum(1, keepdims=True)
    np.testing.assert_allclose(W, expected, atol=1e-12)
    wrists = [smplh_body.bone_names.index(n) for n in ("left_wrist", "right_wrist")]
    assert (W[:, wrists].sum(1) > dense[:, wrists].sum(1) / dense.sum(1) + 1e-6).mean() > 0.5  # the hands fold onto them


def test_folded_weights_of_anny_match_a_walk_up_its_full_skeleton(anny32):
    W = folded_vertex_weights(anny32)
    indices = anny32._anny.vertex_bone_indices.long().numpy()  # (V, n) the model's own sparse skinning
    weights = anny32._anny.vertex_bone_weights.double().numpy()
    optimised = optimised_indices(anny32)
    assert [anny32.bone_names[i] for i in optimised] == list(anny32.optimised_bones)
    owner = {}
    for bone in range(len(anny32.bone_names)):
        up = bone
        while up not in optimised:
            up = anny32.bone_parents[up]
        owner[bone] = optimised.index(up)
    expected = np.zeros_like(W)
    for v, (idx, w) in enumerate(zip(indices, weights)):
        for b, x in zip(idx, w):
            expected[v, owner[int(b)]] += x
    expected /= expected.sum(1, keepdims=True)
    np.testing.assert_allclose(W, expected, atol=1e-12)
    assert (W >= 0).all() and (W.max(0) > 0.4).all()  # every optimised bone leads some vertex


def _random_weights(rows: int = 2000, columns: int = 20, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = rng.dirichlet(np.full(columns, 0.3), size=rows)
    w[: rows // 4, 3:] = 0.0  # a quarter with at most three influences
    w[rows // 4 : rows // 2, 2:] = 0.0  # and a quarter with two
    w[-10:, 5] = 1e-9  # a negligible influence among them
    return w / w.sum(1, keepdims=True)


@pytest.mark.parametrize("count", [4, 2])
def test_top_influences_keeps_the_largest_and_renormalises(count):
    w = _random_weights()
    index, weight = top_influences(w, count)
    assert index.shape == weight.shape == (len(w), count) and weight.dtype == np.float32 and index.dtype == np.int64
    for row in range(len(w)):
        live = weight[row] > 0
        nonzero = np.flatnonzero(w[row] > 1e-7)
        k = min(count, len(nonzero))
        assert live.sum() == k
        top = np.argsort(-w[row], kind="stable")[:k]
        assert set(index[row, live]) == set(top)  # the k largest, each named once
        expected = w[row, index[row, live]] / w[row, top].sum()
        np.testing.assert_allclose(weight[row, live], expected, rtol=1e-6, atol=1e-7)
        assert (index[row, ~live] == 0).all()  # unused slots: joint 0, weight 0
    assert np.abs(weight.sum(1, dtype=np.float32) - 1).max() <= 2 * np.finfo(np.float32).eps


def test_top_influences_rows_sum_exactly_to_one_in_float32():
    row = np.array([[0.000713369687445172, 0.6628483304808755, 0.3168534881030067, 0.019584811728672637]])
    _, weight = top_influences(row, 4)
    w = weight[0]
    assert ((w[0] + w[1]) + w[2]) + w[3] == np.float32(1.0)  # 0.99999994
    _, many = top_influences(_random_weights(), 4)
    assert (many.sum(1, dtype=np.float32) == np.float32(1.0)).all()


# -------------------------------------------------------------------------------------------- check_body


def test_check_body_refuses_another_models_fit(anny32, smplh_body, anny_fits, smplh_fits, tmp_path):
    clip = load_clip(anny_fits)
    check_body(clip, anny32)  # its own model: fine
    with pytest.raises(BundleBodyError, match=r"the fit's bones \['root', .*do not match the body model 'smplh' \(22 bones") as info:
        check_body(clip, smplh_body)
    assert str(anny_fits) in str(info.value)
    with pytest.raises(BundleBodyError, match="do not match the body model 'anny'"):
        skeleton_motion(load_clip(smplh_fits), anny32)
    renamed = list(anny32.optimised_bones)
    renamed[5] = "spine99"
    bad = rewrite_npz(anny_fits, tmp_path / "renamed.npz", bone_names=np.array(renamed))
    with pytest.raises(BundleBodyError, match="do not match") as info:
        check_body(load_clip(bad), anny32)
    assert str(bad) in str(info.value)
    short = rewrite_npz(anny_fits, tmp_path / "short.npz", shape=clip.shape[:-1])
    S = anny32.shape_dim
    with pytest.raises(BundleBodyError, match=rf"the fit's shape has {S - 1} parameters, the body model 'anny' has {S}") as info:
        check_body(load_clip(short), anny32)
    assert str(short) in str(info.value)
