"""Synthetic, random SMPL-format model files for tests: the official key layout, never a real SMPL file.

``write_chumpy_pickle`` writes a pickle whose stream references ``chumpy.ch.Ch``,
``chumpy.reordering.Select`` and ``scipy.sparse._csc.csc_matrix`` like the official files do. The fake
chumpy classes live in throwaway modules that are registered in ``sys.modules`` only while pickling, so
the loader under test runs without any chumpy.
"""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import numpy as np
import scipy.sparse as sp

SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

# A plausible rest skeleton in SMPL axes (Y up, facing +Z, the body's left is +X), metres.
REST_JOINTS_SMPL = np.array(
    [
        [0.00, 0.00, 0.00], [0.06, -0.09, 0.00], [-0.06, -0.09, 0.00], [0.00, 0.11, -0.02],
        [0.10, -0.47, 0.00], [-0.10, -0.47, 0.00], [0.00, 0.25, 0.00], [0.09, -0.87, -0.04],
        [-0.09, -0.87, -0.04], [0.00, 0.31, 0.02], [0.11, -0.93, 0.08], [-0.11, -0.93, 0.08],
        [0.00, 0.52, 0.00], [0.08, 0.43, 0.00], [-0.08, 0.43, 0.00], [0.00, 0.60, 0.05],
        [0.18, 0.46, 0.00], [-0.18, 0.46, 0.00], [0.44, 0.44, -0.02], [-0.44, 0.44, -0.02],
        [0.70, 0.45, 0.00], [-0.70, 0.45, 0.00], [0.78, 0.44, -0.01], [-0.78, 0.44, -0.01],
    ]
)  # fmt: skip

# Face points of the synthetic mesh: vertices 0..4, placed on the head.
FACE_IDS = {"nose": 0, "left_eye": 1, "right_eye": 2, "left_ear": 3, "right_ear": 4}
_FACE_POINTS = np.array(
    [[0.0, 0.62, 0.12], [0.03, 0.66, 0.10], [-0.03, 0.66, 0.10], [0.07, 0.63, 0.0], [-0.07, 0.63, 0.0]]
)


def skeleton(joint_count: int) -> tuple[tuple[int, ...], np.ndarray]:
    """Parents and rest joints of a 24 (SMPL), 52 (SMPL-H) or 55 (SMPL-X) joint skeleton."""
    parents, joints = list(SMPL_PARENTS[:22]), [j for j in REST_JOINTS_SMPL[:22]]
    if joint_count == 24:
        return SMPL_PARENTS, REST_JOINTS_SMPL.copy()
    if joint_count == 55:  # jaw, left eye, right eye
        parents += [15, 15, 15]
        joints += [np.array([0.0, 0.57, 0.04]), np.array([0.03, 0.65, 0.08]), np.array([-0.03, 0.65, 0.08])]
    elif joint_count != 52:
        raise ValueError(joint_count)
    for side, wrist in ((1.0, 20), (-1.0, 21)):  # index, middle, pinky, ring, thumb; 3 joints each
        for finger, z in enumerate((0.03, 0.01, -0.03, -0.01, 0.05)):
            for segment in range(3):
                parents.append(wrist if segment == 0 else len(parents) - 1)
                joints.append(np.array([side * (0.78 + 0.03 * segment), 0.44, z]))
    return tuple(parents), np.array(joints)


def synthetic_arrays(
    joint_count: int = 24, n_vertices: int = 500, n_shape: int = 300, seed: int = 0, pose_correctives: bool = True
) -> dict[str, np.ndarray | str]:
    """Random model arrays in the official layout; ``shapedirs`` has all ``n_shape`` columns here.

    The mesh is a cloud of vertices along the bones (vertices 0..4 on the face, see ``FACE_IDS``); the
    skinning weights are dense (every bone moves every vertex a little), so skinning is fully tested.
    ``pose_correctives=False`` gives zero ``posedirs`` (there the fast path must equal the full model).
    """
    rng = np.random.default_rng(seed)
    parents, rest = skeleton(joint_count)
    J, N = joint_count, n_vertices
    owner = np.arange(N) % J
    owner[:5] = 15  # the face vertices belong to the head
    children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(J)}
    tip = np.array([rest[children[j][0]] if children[j] else rest[j] for j in range(J)])
    u = rng.uniform(0.0, 1.0, (N, 1))
    v_template = rest[owner] + u * (tip[owner] - rest[owner]) + rng.normal(0.0, 0.03, (N, 3))
    v_template[:5] = _FACE_POINTS
    weights = 0.03 * rng.uniform(size=(N, J))
    weights[np.arange(N), owner] += 1.0
    weights /= weights.sum(1, keepdims=True)
    rows, cols, vals = [], [], []
    for j in range(J):  # each joint is the mean of a few of its own vertices
        mine = np.flatnonzero(owner == j)[5 if j == 15 else 0 :][:6]
        rows += [j] * len(mine)
        cols += list(mine)
        vals += [1.0 / len(mine)] * len(mine)
    j_regressor = sp.csc_matrix((vals, (rows, cols)), shape=(J, N))
    scale = 0.02 / np.sqrt(1.0 + np.arange(n_shape))  # decaying, like a PCA basis
    shapedirs = rng.normal(0.0, 1.0, (N, 3, n_shape)) * scale
    posedirs = rng.normal(0.0, 0.003, (N, 3, 9 * (J - 1))) if pose_correctives else np.zeros((N, 3, 9 * (J - 1)))
    kintree = np.array([[4294967295, *parents[1:]], np.arange(J)], dtype=np.uint32)
    faces = rng.integers(0, N, (2 * N, 3)).astype(np.uint32)
    return {
        "v_template": v_template,
        "shapedirs": shapedirs,
        "posedirs": posedirs,
        "J_regressor": j_regressor,
        "J_regressor_prior": j_regressor.copy(),
        "weights": weights,
        "weights_prior": weights.copy(),
        "kintree_table": kintree,
        "f": faces,
        "J": j_regressor @ v_template,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def dense_arrays(arrays: dict, betas: int = 10) -> dict:
    """What a loader must give for ``arrays`` written with ``betas`` shape columns (all dense numpy)."""
    out = {k: (v.toarray() if sp.issparse(v) else v) for k, v in arrays.items()}
    out["shapedirs"] = np.ascontiguousarray(out["shapedirs"][:, :, :betas])
    return out


class _FakeChumpy:
    """Registers throwaway ``chumpy``, ``chumpy.ch``, ``chumpy.reordering`` modules while pickling."""

    NAMES = ("chumpy", "chumpy.ch", "chumpy.reordering")

    def __enter__(self):
        if any(name in sys.modules for name in self.NAMES):
            raise RuntimeError("a chumpy module is already imported; the synthetic writer needs its own")
        root, ch, reordering = (types.ModuleType(name) for name in self.NAMES)

        class Ch:
            def __init__(self, x):
                self.x = np.asarray(x)
                # some of the bookkeeping real chumpy objects carry in their pickled state
                self._dirty_vars = set()
                self._itr = None
                self._depends_on_deps = {}

        class Select:
            def __init__(self, a, idxs, preferred_shape):
                self.a = a
                self.idxs = idxs
                self.preferred_shape = preferred_shape
                self._dirty_vars = set()
                self._itr = None

        for cls, module in ((Ch, ch), (Select, reordering)):
            cls.__module__ = module.__name__
            cls.__qualname__ = cls.__name__
            setattr(module, cls.__name__, cls)
        root.ch, root.reordering = ch, reordering
        for module in (root, ch, reordering):
            sys.modules[module.__name__] = module
        self.Ch, self.Select = Ch, Select
        return self

    def __exit__(self, *exc):
        for name in self.NAMES:
            sys.modules.pop(name, None)
        return False


def write_chumpy_pickle(
    arrays: dict, path: Path, betas: int = 10, python2_names: bool = False, drop: tuple[str, ...] = ()
) -> Path:
    """Write ``arrays`` like an official SMPL ``.pkl``: chumpy Ch arrays, shapedirs a Select of the full basis.

    ``python2_names`` rewrites the module names in the stream to the ones Python-2 era files use
    (``numpy.core.multiarray``, ``scipy.sparse.csc``). ``drop`` leaves keys out (to test errors).
    """
    with _FakeChumpy() as fake:
        full = fake.Ch(arrays["shapedirs"])
        N = arrays["shapedirs"].shape[0]
        idxs = np.arange(full.x.size).reshape(full.x.shape)[:, :, :betas].ravel()
        content = {
            "v_template": fake.Ch(arrays["v_template"]),
            "shapedirs": fake.Select(full, idxs, (N, 3, betas)),
            "posedirs": fake.Ch(arrays["posedirs"]),
            "J_regressor": arrays["J_regressor"],
            "J_regressor_prior": arrays["J_regressor_prior"],
            "weights": fake.Ch(arrays["weights"]),
            "weights_prior": fake.Ch(arrays["weights_prior"]),
            "kintree_table": arrays["kintree_table"],
            "f": arrays["f"],
            "J": fake.Ch(arrays["J"]),
            "bs_style": arrays["bs_style"],
            "bs_type": arrays["bs_type"],
        }
        for key in drop:
            content.pop(key)
        stream = pickle.dumps(content, protocol=2)
    for module in (b"chumpy.ch", b"chumpy.reordering", b"scipy.sparse._csc"):
        assert b"c" + module + b"\n" in stream, module
    if python2_names:
        stream = stream.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
        stream = stream.replace(b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n")
    Path(path).write_bytes(stream)
    return Path(path)


def write_npz(arrays: dict, path: Path, betas: int = 10, drop: tuple[str, ...] = ()) -> Path:
    """Write ``arrays`` as an ``.npz`` of plain arrays (J_regressor dense, as in distributed npz files)."""
    content = {k: v for k, v in dense_arrays(arrays, betas).items() if k not in drop}
    content = {k: (np.array(v) if isinstance(v, str) else v) for k, v in content.items()}
    np.savez(path, **content)
    return Path(path)


def synthetic_smpl_body(folder: Path, joints: int = 24, **kw):
    """A ``SmplBody`` (float64, the test face ids) read from a synthetic ``joints``-joint model written as npz in
    ``folder`` (``kw`` goes to :func:`synthetic_arrays`)."""
    import torch

    from bundlebody.body.smpl import SmplBody

    path = write_npz(synthetic_arrays(joints, **kw), Path(folder) / f"smpl{joints}.npz")
    return SmplBody(path, face_vertex_ids=FACE_IDS, dtype=torch.float64)
