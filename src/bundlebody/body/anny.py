"""The default body model: Anny (``anny==0.6.2``, Apache-2.0 code, CC0 MakeHuman assets), offline.

What this adapter adds to Anny itself:

* the BodyModel protocol (camera frame, axis-angle pose of the optimised bones, one shape per clip);
* shape sliders reparameterised by a sigmoid (``native = sigmoid(shape)``), so the solver never sits on
  Anny's [0, 1] clamp;
* COCO-17 from Anny's own vertex regressor, ``std17`` from bone heads;
* the fast keypoint path (``keypoint_rig``): the regressor pushed through the skinning weights and the
  phenotype blendshape basis once, at construction, so a rig for any shape costs a few small tensor
  products and never touches the 13,718-vertex mesh.

Anny is Z up, facing -Y, A-pose rest, metres. Its "local-ref" pose parameterisation is the chain
``M_c = M_p D_c``, ``h_c = h_p + M_p (q_c - q_p)`` of ``bundlebody.body.rig``, with the root's world
pose ``[U_0^T D_0 | U_0^T d_0]`` (``U``: reference bone orientations).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
from typing import Mapping

import torch

from bundlebody.body.model import COCO17_NAMES, STD17_NAMES, BodyOutput, KeypointRig
from bundlebody.body.rig import LbsRigInputs, build_keypoint_rig
from bundlebody.body.rotations import rotvec_to_rotmat
from bundlebody.body.anny_cache import anny_cache_dir, anny_cache_ready, configure_anny_cache
from bundlebody.config import cache_root
from bundlebody.errors import BundleBodyError

log = logging.getLogger(__name__)
_RIG_BASIS_LOCK = threading.Lock()

# Model axes (Z up, facing -Y, +X = subject's left) -> camera axes (x right, y down, z forward) for a
# person upright and facing the camera: X -> x, Y -> z, Z -> -y.
ANNY_TO_CAMERA = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)

# The bones the solver optimises (16): root, hips, knees, three spine segments, neck, head, clavicles,
# shoulders, elbows. Wrists and feet are left out because no COCO-17 keypoint lies beyond them: their
# rotations are unobservable from 2D keypoints (null directions of the normal equations). Twist bones,
# feet, toes, hands, fingers and eyes keep their reference orientation.
ANNY_OPTIMISED_BONES: tuple[str, ...] = (
    "root",
    "upperleg01.L", "lowerleg01.L",
    "upperleg01.R", "lowerleg01.R",
    "spine04", "spine02", "spine01",
    "neck01", "head",
    "clavicle.L", "upperarm01.L", "lowerarm01.L",
    "clavicle.R", "upperarm01.R", "lowerarm01.R",
)  # fmt: skip

# std17 joints as Anny bone heads (see the shared mocap README for the source-side definitions).
ANNY_STD17_BONES: tuple[str, ...] = (
    "root", "upperleg01.L", "lowerleg01.L", "foot.L", "toe3-1.L",
    "upperleg01.R", "lowerleg01.R", "foot.R", "toe3-1.R",
    "neck01", "head",
    "upperarm01.L", "lowerarm01.L", "wrist.L",
    "upperarm01.R", "lowerarm01.R", "wrist.R",
)  # fmt: skip


def _logit(p: torch.Tensor) -> torch.Tensor:
    return torch.log(p) - torch.log1p(-p)


class AnnyBody:
    """Anny behind the BodyModel protocol (see ``bundlebody.body.model``).

    Args:
        dtype: float dtype of every output (float32 by default).
        skinning: ``"warp"`` (fastest on CPU, needs warp-lang) or ``"lbs"`` (dense torch), or None
            for Anny's own choice.
    """

    name = "anny"

    def __init__(self, dtype: torch.dtype = torch.float32, skinning: str | None = None) -> None:
        self.dtype = dtype
        self._anny = _load_anny(skinning, dtype)  # the full forward runs in ``dtype``
        self._anny64 = _load_anny(skinning, torch.float64)  # the rig precomputation runs in float64
        m = self._anny
        self.bone_names: tuple[str, ...] = tuple(m.bone_labels)
        self.bone_parents: tuple[int, ...] = tuple(int(p) for p in m.bone_parents)
        self.optimised_bones = ANNY_OPTIMISED_BONES
        self._optimised_index = tuple(self.bone_names.index(b) for b in ANNY_OPTIMISED_BONES)
        self.shape_names: tuple[str, ...] = tuple(m.phenotype_labels)
        S = len(self.shape_names)
        self.native_shape_range = (torch.zeros(S, dtype=dtype), torch.ones(S, dtype=dtype))
        self.keypoint_sets: Mapping[str, tuple[str, ...]] = {"coco17": COCO17_NAMES, "std17": STD17_NAMES}
        self.faces = m.get_triangular_faces().to(torch.long)
        self.vertex_count = int(m.template_vertices.shape[0])
        self._std17_bones = tuple(self.bone_names.index(b) for b in ANNY_STD17_BONES)
        self._parent_index = torch.tensor([max(p, 0) for p in self.bone_parents])  # root -> itself (zero offset)
        self._path_matrix = _path_matrix(self.bone_parents)
        self._coco = _coco_regressor(m)
        self._coco64 = _coco_regressor(self._anny64)

    # ----------------------------------------------------------------------------------------- shape
    @property
    def shape_dim(self) -> int:
        return len(self.shape_names)

    def native_shape(self, shape: torch.Tensor) -> torch.Tensor:
        """Unconstrained ``(..., 6)`` -> phenotype sliders in (0, 1)."""
        return torch.sigmoid(shape)

    def shape_from_native(self, native: torch.Tensor) -> torch.Tensor:
        """Phenotype sliders -> unconstrained shape (sliders clipped to [1e-4, 1 - 1e-4] first)."""
        return _logit(torch.as_tensor(native, dtype=torch.float64).clamp(1e-4, 1 - 1e-4)).to(self.dtype)

    # -------------------------------------------------------------------------------- full forward
    def anny_pose_parameters(self, pose: torch.Tensor, translation: torch.Tensor | None) -> torch.Tensor:
        """Our ``pose (T, B, 3)`` and camera-frame ``translation (T, 3)`` -> Anny's ``(T, 104, 4, 4)`` deltas."""
        m = self._anny
        T = pose.shape[0]
        if pose.shape[1:] != (len(self.optimised_bones), 3):
            raise BundleBodyError(
                f"pose must be (T, {len(self.optimised_bones)}, 3) axis-angle, got {tuple(pose.shape)}", where="pose"
            )
        dtype = m.dtype
        R = rotvec_to_rotmat(pose.to(dtype))  # (T, B, 3, 3)
        C = ANNY_TO_CAMERA.to(dtype)
        U0 = m.reference_bone_orientations[0].to(dtype)
        deltas = torch.eye(4, dtype=dtype).repeat(T, len(self.bone_names), 1, 1)
        idx = torch.tensor(self._optimised_index)
        deltas[:, idx, :3, :3] = R
        # Root: camera-frame orientation R C = C (U_0^T D_0)  =>  D_0 = U_0 C^T R C.
        deltas[:, 0, :3, :3] = U0 @ C.T @ R[:, 0] @ C
        if translation is not None:
            # Camera-frame root head t = C U_0^T d_0  =>  d_0 = U_0 C^T t.
            deltas[:, 0, :3, 3] = (U0 @ C.T @ translation.to(dtype)[..., None]).squeeze(-1)
        return deltas

    def forward(
        self,
        shape: torch.Tensor,
        pose: torch.Tensor,
        translation: torch.Tensor | None = None,
        keypoint_set: str = "coco17",
    ) -> BodyOutput:
        """Anny's own full forward (skinned mesh) and regressed keypoints, in the camera frame."""
        m = self._anny
        out = m(
            pose_parameters=self.anny_pose_parameters(pose, translation),
            phenotype_kwargs=self.native_shape(shape.to(m.dtype))[None],
        )
        C = ANNY_TO_CAMERA.to(m.dtype)
        vertices = out["vertices"] @ C.T
        if keypoint_set == "coco17":
            keypoints = self._coco(out)[:, :17] @ C.T
        elif keypoint_set == "std17":
            keypoints = out["bone_poses"][:, list(self._std17_bones), :3, 3] @ C.T
        else:
            raise BundleBodyError(f"unknown keypoint set {keypoint_set!r} (have {sorted(self.keypoint_sets)})")
        return BodyOutput(vertices=vertices.to(self.dtype), faces=self.faces, keypoints=keypoints.to(self.dtype))

    # ------------------------------------------------------------------------------------ fast path
    def keypoint_rig(
        self,
        shape: torch.Tensor,
        keypoint_set: str = "coco17",
        shape_derivatives: bool = True,
        differentiable: bool = False,
    ) -> KeypointRig:
        """The fast keypoint path for ``shape (6,)`` (unconstrained), float64, with d/d shape if asked
        (``differentiable=True``: tensors that keep their autograd graph to ``shape``)."""
        self._check_rig_keypoint_set(keypoint_set)
        basis = self._rig_basis(keypoint_set)
        rig = build_keypoint_rig(
            functools.partial(self._rig_inputs, basis),
            shape if differentiable else shape.to(torch.float64),
            self._optimised_index,
            ANNY_TO_CAMERA,
            self.keypoint_sets[keypoint_set],
            shape_derivatives=shape_derivatives,
            differentiable=differentiable,
            with_tangents=functools.partial(self._rig_inputs_with_tangents, basis),
        )
        return rig  # float64, as computed: callers cast with ``rig.to(dtype)`` where they want to

    def prepare(self, keypoint_set: str = "coco17") -> None:
        """Build the keypoint rig's shape-independent part now (``_rig_basis``), or read it from bundlebody's cache:
        ~7 s on a 2-core machine the first time, a file read after that. ``load_body`` calls it while the model
        loads, so a run's first fit is not charged for it (``fit VIDEO``'s stage times count the fit without it)."""
        self._check_rig_keypoint_set(keypoint_set)
        self._rig_basis(keypoint_set)

    def _check_rig_keypoint_set(self, keypoint_set: str) -> None:
        if keypoint_set not in self.keypoint_sets:
            raise BundleBodyError(f"unknown keypoint set {keypoint_set!r} (have {sorted(self.keypoint_sets)})")

    @functools.lru_cache(maxsize=4)
    def _rig_basis(self, keypoint_set: str) -> dict[str, torch.Tensor]:
        """Shape-independent precomputation (float64), computed once and kept in bundlebody's cache.

        ``point_weights (K, F)``: c_kc = sum_v A_kv w_vc.  ``moments0 (K, F, 3)`` and ``moments (A, K, F, 3)``:
        p_kc = sum_v A_kv w_vc v_rest = moments0 + sum_a coeff_a moments[a].
        """
        if keypoint_set == "std17":
            return self._compute_rig_basis(keypoint_set)
        from importlib.metadata import version

        path = cache_root() / f"anny-{version('anny')}-rig-basis-{keypoint_set}.pt"
        with _RIG_BASIS_LOCK:  # tracks are fitted on several threads: the first builds and writes it, the rest read it
            if path.exists():
                try:
                    return torch.load(path, weights_only=True)
                except Exception:  # a damaged cache file is rebuilt, never trusted
                    log.warning("rebuilding damaged cache file %s", path)
            basis = self._compute_rig_basis(keypoint_set)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}-{threading.get_ident()}")
            torch.save(basis, tmp)
            os.replace(tmp, path)
            return basis

    def _compute_rig_basis(self, keypoint_set: str) -> dict[str, torch.Tensor]:
        m = self._anny64
        F = len(self.bone_names)
        if keypoint_set == "std17":
            K = len(self._std17_bones)
            weights = torch.zeros(K, F, dtype=torch.float64)
            weights[torch.arange(K), torch.tensor(self._std17_bones)] = 1.0
            return {"point_weights": weights, "bone_points": torch.tensor(self._std17_bones)}
        A = self._coco64.regression_weights[:17]  # (K, V)
        idx = m.vertex_bone_indices.to(torch.long)  # (V, 9)
        w = m.vertex_bone_weights.to(torch.float64)  # (V, 9)
        K = A.shape[0]
        used = (A != 0).any(0)  # only vertices some keypoint uses
        A_u, idx_u, w_u = A[:, used], idx[used], w[used]
        Aw = A_u[:, :, None] * w_u[None]  # (K, Vu, 9)
        flat_bone = idx_u.reshape(-1)  # (Vu*9,)
        point_weights = torch.zeros(K, F, dtype=torch.float64).index_add_(1, flat_bone, Aw.reshape(K, -1))
        template = m.template_vertices.to(torch.float64)[used]  # (Vu, 3)
        blend = m.blendshapes.to(torch.float64)[:, used]  # (A, Vu, 3)

        def moments_of(points: torch.Tensor) -> torch.Tensor:  # (..., Vu, 3) -> (..., K, F, 3)
            contrib = Aw[..., None] * points[..., None, :, None, :]  # (..., K, Vu, 9, 3)
            lead = contrib.shape[:-4]
            flat = contrib.reshape(*lead, K, -1, 3)
            out = torch.zeros(*lead, K, F, 3, dtype=torch.float64)
            return out.index_add_(-2, flat_bone, flat)

        moments0 = moments_of(template)
        moments = torch.cat([moments_of(blend[a : a + 8]) for a in range(0, blend.shape[0], 8)], 0)
        return {"point_weights": point_weights, "moments0": moments0, "moments": moments}

    def _rig_inputs(self, basis: dict[str, torch.Tensor], shape: torch.Tensor) -> LbsRigInputs:
        """LbsRigInputs of the full skeleton for unconstrained ``shape (6,)`` (float64, differentiable)."""
        coeffs = _blendshape_coefficients(self._anny64, torch.sigmoid(shape)[None])[0]  # (A,)
        return self._rig_inputs_at(basis, coeffs, _rest_orientations(self._anny64, coeffs))[0]

    def _rig_inputs_with_tangents(
        self, basis: dict[str, torch.Tensor], shape: torch.Tensor
    ) -> tuple[LbsRigInputs, torch.Tensor, torch.Tensor]:
        """LbsRigInputs at ``shape (6,)`` and their exact derivatives by the shape, in closed form:
        ``(inputs, d reference_heads (S, F, 3), d point_offsets (S, K, F, 3))`` (see ``rig.RigInputsWithTangents``).

        Forward-mode autodiff through Anny's phenotype code gives the same numbers about 4x slower
        (it is many tiny operations); the tests compare both.
        """
        m = self._anny64
        coeffs, d_coeffs = _blendshape_coefficients_and_derivatives(m, self.shape_names, shape)
        rest_R, d_rest_R = _rest_orientations_and_derivatives(m, coeffs, d_coeffs)
        inputs, tangents = self._rig_inputs_at(basis, coeffs, rest_R, d_coeffs, d_rest_R)
        assert tangents is not None
        return inputs, tangents[0], tangents[1]

    def _rig_inputs_at(
        self,
        basis: dict[str, torch.Tensor],
        coeffs: torch.Tensor,
        rest_R: torch.Tensor,
        d_coeffs: torch.Tensor | None = None,
        d_rest_R: torch.Tensor | None = None,
    ) -> tuple[LbsRigInputs, tuple[torch.Tensor, torch.Tensor] | None]:
        """LbsRigInputs from blendshape coefficients ``(A,)`` and rest orientations ``(F, 3, 3)``; with their
        tangents ``d_coeffs (S, A)`` and ``d_rest_R (S, F, 3, 3)`` also the inputs' tangents (``q`` and ``r``
        are bilinear in coefficients and orientations, so each tangent is two products)."""
        m = self._anny64
        f64 = torch.float64
        heads_basis = m.bone_heads_blendshapes.to(f64)
        heads = m.template_bone_heads.to(f64) + torch.einsum("a,afx->fx", coeffs, heads_basis)
        U = m.reference_bone_orientations.to(f64)
        A_rest_to_ref = U @ rest_R.transpose(-1, -2)  # (F, 3, 3)
        # Reference heads: q_c = q_p + A_p (h_c - h_p), A_0 taken as I (Anny's kinematics), i.e. the sum of
        # the rotated bone offsets along each bone's path from the root: one product with the path matrix.
        parents = self.bone_parents
        A_chain = torch.cat([torch.eye(3, dtype=f64)[None], A_rest_to_ref[1:]], 0)
        par = self._parent_index
        bone_vectors = heads - heads[par]  # (F, 3); root row is 0
        offsets_ref = (A_chain[par] @ bone_vectors[..., None]).squeeze(-1)
        q = self._path_matrix @ offsets_ref
        c_kc = basis["point_weights"]
        if "bone_points" in basis:  # keypoints at bone heads: c = 1 on the bone, no offset
            lever = None
            offsets = torch.zeros(*c_kc.shape, 3, dtype=f64)
        else:
            p_kc = basis["moments0"] + torch.einsum("a,akfx->kfx", coeffs, basis["moments"])
            # r_kc = U_c R_c^T (p_kc - c_kc h_c): the skinning transform's linear part is M_c U_c R_c^T.
            lever = p_kc - c_kc[..., None] * heads[None]
            offsets = torch.einsum("fxy,kfy->kfx", A_rest_to_ref, lever)
        # Only head differences enter the chain; put the root's head at the rig's origin.
        inputs = LbsRigInputs(parents=parents, reference_heads=q - q[0], point_weights=c_kc, point_offsets=offsets)
        if d_coeffs is None or d_rest_R is None:
            return inputs, None
        d_heads = torch.einsum("sa,afx->sfx", d_coeffs, heads_basis)
        d_A = U @ d_rest_R.transpose(-1, -2)  # (S, F, 3, 3)
        d_A_chain = torch.cat([torch.zeros_like(d_A[:, :1]), d_A[:, 1:]], 1)
        d_vectors = d_heads - d_heads[:, par]
        d_offsets_ref = (d_A_chain[:, par] @ bone_vectors[..., None]).squeeze(-1) + (A_chain[par] @ d_vectors[..., None]).squeeze(-1)
        d_q = torch.einsum("cf,sfx->scx", self._path_matrix, d_offsets_ref)
        if lever is None:
            d_offsets = torch.zeros(d_coeffs.shape[0], *offsets.shape, dtype=f64)
        else:
            d_lever = torch.einsum("sa,akfx->skfx", d_coeffs, basis["moments"]) - c_kc[..., None] * d_heads[:, None]
            d_offsets = torch.einsum("sfxy,kfy->skfx", d_A, lever) + torch.einsum("fxy,skfy->skfx", A_rest_to_ref, d_lever)
        return inputs, (d_q - d_q[:, :1], d_offsets)


def _path_matrix(parents: tuple[int, ...]) -> torch.Tensor:
    """``(F, F)`` float64 with ``[c, b] = 1`` when bone b lies on the path from the root to bone c (c included)."""
    F = len(parents)
    P = torch.zeros(F, F, dtype=torch.float64)
    for c in range(F):
        b = c
        while b > 0:
            P[c, b] = 1.0
            b = parents[b]
    return P


def _blendshape_coefficients(m, phenotypes: torch.Tensor) -> torch.Tensor:
    """Anny's phenotype -> blendshape coefficients (no local changes, no facial actions)."""
    empty = torch.zeros(phenotypes.shape[0], 0, dtype=phenotypes.dtype)
    return m._get_phenotype_blendshape_coefficients(phenotypes, empty, empty).to(torch.float64)


def _blendshape_coefficients_and_derivatives(
    m, labels: tuple[str, ...], shape: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Blendshape coefficients ``(A,)`` at unconstrained ``shape (S,)`` and their exact derivatives ``(S, A)``.

    Anny's phenotype weights are piecewise linear in each slider (linear interpolation between anchors)
    and the coefficients are products of one weight per slider, so along one slider the coefficients are
    exactly linear inside an anchor cell. The derivative by slider i is therefore the divided difference
    to a probe point halfway to the farther edge of the cell that holds the slider (the cell Anny's own
    autograd uses: ``searchsorted(side="left")``), exact up to rounding; one batched call evaluates all.
    """
    import bisect

    p = torch.sigmoid(shape.to(torch.float64))
    S = p.shape[0]
    probes = p.expand(S + 1, S).clone()
    steps, clamped = [], []
    for i, (label, value) in enumerate(zip(labels, p.tolist())):
        anchors = m.anchors[label].tolist()
        clamped.append(not anchors[0] <= value <= anchors[-1])  # Anny clamps: the slider has no effect there
        value = min(max(value, anchors[0]), anchors[-1])
        k = min(max(bisect.bisect_left(anchors, value), 1), len(anchors) - 1)
        lower, upper = anchors[k - 1], anchors[k]
        target = (value + lower) / 2 if value - lower >= upper - value else (value + upper) / 2
        steps.append(target - value)
        probes[i + 1, i] = target
    c = _blendshape_coefficients(m, probes)  # (S + 1, A)
    d_native = (c[1:] - c[0]) / torch.tensor(steps, dtype=torch.float64)[:, None]
    d_native[torch.tensor(clamped, dtype=torch.bool)] = 0.0
    return c[0], d_native * (p * (1 - p))[:, None]


def _rest_orientations_and_derivatives(m, coeffs: torch.Tensor, d_coeffs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest orientations ``(F, 3, 3)`` (as ``_rest_orientations``) and their derivatives ``(S, F, 3, 3)``
    along the coefficient tangents ``d_coeffs (S, A)``.

    ``R`` is the rotation of the polar decomposition of ``M`` (special Procrustes). With the signed SVD
    ``M = U' diag(s') V^T`` and ``R = U' V^T``, a change ``dM`` gives ``dR = U' W V^T`` with the skew
    ``W_ij = (X_ij - X_ji) / (s'_i + s'_j)``, ``X = U'^T dM V``.
    """
    f64 = torch.float64
    R = _rest_orientations(m, coeffs)  # the values exactly as the derivative-free path computes them
    basis = m.bone_orientation_blendshapes.to(f64)
    M = m.bone_template_orientation_matrices.to(f64) + torch.einsum("a,afij->fij", coeffs, basis)
    dM = torch.einsum("sa,afij->sfij", d_coeffs, basis)
    U, sv, Vh = torch.linalg.svd(M)
    sign = torch.sign(torch.linalg.det(U @ Vh))  # -1 where the nearest orthogonal matrix is a reflection
    U = torch.cat([U[..., :2], U[..., 2:] * sign[:, None, None]], -1)
    sv = torch.cat([sv[:, :2], sv[:, 2:] * sign[:, None]], -1)
    X = U.transpose(-1, -2) @ dM @ Vh.transpose(-1, -2)  # (S, F, 3, 3)
    W = (X - X.transpose(-1, -2)) / (sv[:, :, None] + sv[:, None, :])  # diagonal: 0 / (2 s) = 0
    dR = U @ W @ Vh
    if m.root_identity_orientation:
        dR = torch.cat([torch.zeros_like(dR[:, :1]), dR[:, 1:]], 1)
    return R, dR


def _rest_orientations(m, coeffs: torch.Tensor) -> torch.Tensor:
    """Rest bone orientations ``(F, 3, 3)`` for blendshape coefficients, as Anny's "cached" rest model computes them."""
    import roma

    if m.bone_orientation != "cached" or m.rest_orientation_refiner is not None:
        raise BundleBodyError(f"unsupported Anny bone orientation mode {m.bone_orientation!r}")
    M = m.bone_template_orientation_matrices.to(torch.float64) + torch.einsum(
        "a,afij->fij", coeffs, m.bone_orientation_blendshapes.to(torch.float64)
    )
    R = roma.special_procrustes(M)
    if m.root_identity_orientation:
        R = torch.cat([torch.eye(3, dtype=R.dtype)[None], R[1:]], 0)
    return R


def _coco_regressor(m):
    import anny

    return anny.KeypointsRegressor.coco(m)


def _init_warp_quietly() -> None:
    """Initialise warp (Anny's CPU skinning) without its messages: keep the terminal for our own output.

    warp's Python greeting is INFO (``quiet`` on older releases, ``log_level`` on newer ones, 1.20 here), but
    its native library also prints "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver" with C
    ``fprintf`` on every machine without a GPU, which no setting turns off. bundlebody never runs warp on a
    GPU, so file descriptor 2 points at /dev/null for the duration of ``warp.init()`` (a one-off, ~1 s).
    """
    try:
        import warp
    except ImportError:
        return
    warp.config.quiet = True
    if hasattr(warp, "LOG_WARNING"):
        warp.config.log_level = warp.LOG_WARNING
    import sys

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no real stderr (embedded interpreters): nothing to hide
        warp.init()
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, 2)
            warp.init()
        finally:
            os.dup2(saved, 2)
            os.close(devnull)
    finally:
        os.close(saved)


@functools.lru_cache(maxsize=4)
def _load_anny(skinning: str | None, dtype: torch.dtype):
    """Build (or load from bundlebody's cache) Anny's default model in ``dtype``."""
    import warnings

    _init_warp_quietly()
    configure_anny_cache()
    first_build = not anny_cache_ready()
    if first_build:
        log.warning("Building the Anny body model once (a few minutes); later runs load it in under a second.")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import anny

        try:
            model = anny.Anny().to(dtype)
        except Exception as error:  # a truncated or corrupt cache file surfaces here
            raise BundleBodyError(
                f"could not build the Anny body model ({type(error).__name__}: {error}); "
                f"delete the cache folder {anny_cache_dir()} and retry",
                where=str(anny_cache_dir()),
            ) from error
    if skinning is not None:
        model.set_skinning_method(skinning)
    if first_build:
        from bundlebody.body.anny_cache import prune_anny_cache

        prune_anny_cache()
    if not math.isfinite(float(model.template_vertices.sum())):
        raise BundleBodyError("Anny model data is corrupt (non-finite vertices); delete the cache and retry")
    return model
