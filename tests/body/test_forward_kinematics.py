"""body/rig.forward_kinematics, the one chain every body model and training use, against the recursion
written bone by bone."""

from __future__ import annotations

import torch

from bundlebody.body.rig import depth_levels, forward_kinematics
from bundlebody.body.rotations import rotvec_to_rotmat


def test_the_chain_matches_the_bone_by_bone_recursion_with_shared_or_per_frame_heads():
    g = torch.Generator().manual_seed(0)
    parents = [-1, 0, 1, 1, 0, 4, 2, 6]
    T, B = 5, len(parents)
    D = rotvec_to_rotmat(torch.randn(T, B, 3, generator=g, dtype=torch.float64))
    heads = torch.randn(B, 3, generator=g, dtype=torch.float64)
    C = rotvec_to_rotmat(torch.tensor([0.3, -1.0, 0.2], dtype=torch.float64))
    translation = torch.randn(T, 3, generator=g, dtype=torch.float64)
    M, G, H = forward_kinematics(D, heads, parents, C, translation)
    for t in range(T):
        m, h = [D[t, 0] @ C], [translation[t]]
        for b in range(1, B):
            p = parents[b]
            h.append(h[p] + m[p] @ (heads[b] - heads[p]))
            m.append(m[p] @ D[t, b])
        torch.testing.assert_close(M[t], torch.stack(m), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(H[t], torch.stack(h), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(G[:, 0], D[:, 0])
    torch.testing.assert_close(G[:, 1:], M[:, 1:])
    same = forward_kinematics(D, heads.expand(T, B, 3), torch.tensor(parents), C, translation, depth_levels(parents))
    for a, b in zip((M, G, H), same):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert [lv.tolist() for lv in depth_levels(parents)] == [[0], [1, 4], [2, 3, 5], [6], [7]]
    _, _, at_origin = forward_kinematics(D, heads, parents, C)
    torch.testing.assert_close(at_origin[:, 0], torch.zeros(T, 3, dtype=torch.float64))
