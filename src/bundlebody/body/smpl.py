"""SMPL, SMPL-H and SMPL-X from a user's own model file, without chumpy and without the smplx package.

Files read: the official SMPL ``.pkl`` (a Python-2 pickle holding ``chumpy`` objects and a scipy sparse
``J_regressor``), "cleaned" pickles of plain arrays, and ``.npz`` files (SMPL-H/SMPL-X as distributed, or
converted SMPL). The family is told by the joint count: 24 SMPL, 52 SMPL-H, 55 SMPL-X. Never ship or
commit such files; their licence is the user's.

Model axes are SMPL's own: Y up, the body faces +Z, its left is +X. ``model_to_camera = diag(1, -1, -1)``
maps them to the camera frame (x right, y down, z forward), so the zero pose faces the camera upright.
The root rotation is applied in camera axes (``M_0 = R(theta_0) @ C``); every other bone's rotation is
local, in SMPL axes (SMPL's own "local-ref" chain, whose rest orientations are all the identity).

The full ``forward`` is the complete SMPL: ``v = v_template + shapedirs . beta``, ``J = J_regressor v``,
pose correctives ``posedirs . (R_j - I)`` of the non-root joints, forward kinematics, linear blend
skinning. The fast path (``keypoint_rig``) is linear blend skinning of the rest shape only: it **omits
the pose correctives**, so it equals ``forward`` exactly where the correctives vanish (zero ``posedirs``
or zero pose) and for keypoints that are joints; on mesh-vertex keypoints (nose, eyes, ears) it differs
by the skinned corrective of those vertices, typically millimetres.

Keypoints: COCO-17 takes nose/eyes/ears from the usual mesh vertices and the limb points from the SMPL
joints (SMPL's hip joints sit a little inside and below COCO's hips); std17 takes every point from the
SMPL joints (toes = the foot joints, neck_base = neck, head = head joint). Both are approximations of
the annotated / mocap points, not learned regressors.
"""

from __future__ import annotations

import builtins
import collections
import io
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from bundlebody.body.model import COCO17_NAMES, STD17_NAMES, BodyOutput, KeypointRig
from bundlebody.body.rig import LbsRigInputs, build_keypoint_rig, depth_levels, forward_kinematics
from bundlebody.body.rotations import rotvec_to_rotmat
from bundlebody.errors import BundleBodyError

# --------------------------------------------------------------------------------------------------
# Skeletons and keypoint definitions
# --------------------------------------------------------------------------------------------------

SMPL_BODY_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)  # fmt: skip
"""The 22 body joints shared by SMPL, SMPL-H and SMPL-X, in file order."""

_HAND = tuple(f"{finger}{i}" for finger in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3))
_HANDS = tuple(f"left_{j}" for j in _HAND) + tuple(f"right_{j}" for j in _HAND)

JOINT_NAMES: dict[str, tuple[str, ...]] = {
    "smpl": SMPL_BODY_JOINT_NAMES + ("left_hand", "right_hand"),
    "smplh": SMPL_BODY_JOINT_NAMES + _HANDS,
    "smplx": SMPL_BODY_JOINT_NAMES + ("jaw", "left_eyeball", "right_eyeball") + _HANDS,
}
"""Bone names of each family (the order of the joints in its files)."""

FAMILY_BY_JOINT_COUNT: dict[int, str] = {24: "smpl", 52: "smplh", 55: "smplx"}

FACE_VERTEX_IDS: dict[str, dict[str, int]] = {
    "smpl": {"nose": 332, "left_eye": 2800, "right_eye": 6260, "left_ear": 583, "right_ear": 4071},
    "smplh": {"nose": 332, "left_eye": 2800, "right_eye": 6260, "left_ear": 583, "right_ear": 4071},
    "smplx": {"nose": 9120, "left_eye": 9448, "right_eye": 9929, "left_ear": 6, "right_ear": 616},
}
"""Commonly used mesh vertices for COCO's face points (SMPL-H shares SMPL's mesh topology)."""

_COCO17_JOINTS: dict[str, str] = {
    "left_shoulder": "left_shoulder", "right_shoulder": "right_shoulder",
    "left_elbow": "left_elbow", "right_elbow": "right_elbow",
    "left_wrist": "left_wrist", "right_wrist": "right_wrist",
    "left_hip": "left_hip", "right_hip": "right_hip",
    "left_knee": "left_knee", "right_knee": "right_knee",
    "left_ankle": "left_ankle", "right_ankle": "right_ankle",
}  # fmt: skip

_STD17_JOINTS: dict[str, str] = {
    "pelvis": "pelvis", "l_hip": "left_hip", "l_knee": "left_knee", "l_ankle": "left_ankle",
    "l_toe": "left_foot", "r_hip": "right_hip", "r_knee": "right_knee", "r_ankle": "right_ankle",
    "r_toe": "right_foot", "neck_base": "neck", "head": "head", "l_shoulder": "left_shoulder",
    "l_elbow": "left_elbow", "l_wrist": "left_wrist", "r_shoulder": "right_shoulder",
    "r_elbow": "right_elbow", "r_wrist": "right_wrist",
}  # fmt: skip

MODEL_TO_CAMERA = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
"""SMPL axes (Y up, facing +Z) -> camera axes (y down, z forward): a rotation by pi about x."""

REQUIRED_KEYS: tuple[str, ...] = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")

# SMPL-X keeps its expression basis in the same ``shapedirs`` array, after the shape basis.
_SMPLX_SHAPE_SPACE, _SMPLX_EXPRESSION_SPACE = 300, 100

# --------------------------------------------------------------------------------------------------
# Loading (no chumpy, no smplx)
# --------------------------------------------------------------------------------------------------


class _Unreadable(Exception):
    """A value in the file that cannot be turned into an array (reported with its key)."""


class _Placeholder:
    """Stands in for a class named by the pickle; it records its constructor arguments and state."""

    global_name = "?"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._args = args

    def __setstate__(self, state: Any) -> None:
        self._state = state

    @property
    def state(self) -> Any:
        return getattr(self, "_state", None)


class _Chumpy(_Placeholder):
    """A chumpy object: ``Ch`` keeps its value in state ``'x'``; ``Select`` picks ``a.ravel()[idxs]``."""

    def to_numpy(self) -> np.ndarray:
        s = self.state
        if not isinstance(s, dict):
            raise _Unreadable(f"{self.global_name} object without a state dict")
        if "x" in s:
            return _plain_array(s["x"])
        if "a" in s and "idxs" in s:
            out = _plain_array(s["a"]).reshape(-1)[np.asarray(s["idxs"], dtype=np.int64).reshape(-1)]
            return out.reshape(tuple(s["preferred_shape"])) if s.get("preferred_shape") is not None else out
        raise _Unreadable(f"unsupported chumpy object {self.global_name} (state keys {sorted(s)})")


class _Sparse(_Placeholder):
    """A scipy sparse matrix, rebuilt from its pickled state (works for old and new scipy layouts)."""

    def to_numpy(self) -> np.ndarray:
        import scipy.sparse as sp

        s = self.state
        if isinstance(s, tuple) and len(s) == 2 and isinstance(s[0], dict):  # (dict, slots)
            s = {**s[0], **(s[1] or {})}
        if not isinstance(s, dict):
            raise _Unreadable(f"{self.global_name} object without a state dict")
        shape = tuple(int(n) for n in (s.get("_shape") or s.get("shape") or ()))
        fmt = self.global_name.rsplit(".", 1)[-1][:3]
        if len(shape) != 2:
            raise _Unreadable(f"{self.global_name} object without a 2D shape")
        _shape_elements(shape, self.global_name)  # densified below: bounded before allocating
        if fmt in ("csc", "csr") and all(k in s for k in ("data", "indices", "indptr")):
            cls = sp.csc_matrix if fmt == "csc" else sp.csr_matrix
            parts = (np.asarray(s["data"]), np.asarray(s["indices"]), np.asarray(s["indptr"]))
            return cls(parts, shape=shape).toarray()
        if fmt == "coo" and "data" in s:
            coords = s.get("coords") or (s.get("row"), s.get("col"))
            return sp.coo_matrix((np.asarray(s["data"]), tuple(np.asarray(c) for c in coords)), shape=shape).toarray()
        raise _Unreadable(f"unsupported sparse matrix {self.global_name} (state keys {sorted(s)})")


# The pickle allow-list. A pickle stream can call any global the unpickler hands it (REDUCE, NEWOBJ,
# BUILD), so only exactly what real SMPL-family files need is handed out, and every callable among it is a
# wrapper that checks its arguments: ndarray reconstruction of plain ``ndarray`` only (never ``memmap`` or
# another subclass, whose constructors open files), dtypes from their text code, scalars and buffers from
# bytes, ``copyreg._reconstructor`` only onto ``object`` (old scipy sparse pickles), ``bytes`` / ``bytearray``
# only from existing data (never from a size: ``bytearray(10**12)`` would allocate). chumpy objects and
# sparse matrices become inert placeholders; any other global becomes an inert placeholder too, so a key
# holding one is reported as unreadable. Nothing here can open a file, import a module or run code.

MAX_ARRAY_ELEMENTS = 1 << 26
"""Largest array a model file may hold, elements (67M; SMPL-X's largest, posedirs, has 15M)."""
MAX_MODEL_BYTES = 1 << 30
"""Largest model file, and largest total decompressed size of an npz's arrays, bytes (1 GiB)."""


class _NdarrayName:
    """Stands for ``numpy.ndarray`` in a stream: only ``_reconstruct`` may use it (it is not the class)."""


def _shape_elements(shape: Any, what: str) -> int:
    if not isinstance(shape, tuple) or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n for n in shape):
        raise _Unreadable(f"{what}: shape {shape!r} is not a tuple of sizes")
    count = 1
    for n in shape:
        count *= n
    if count > MAX_ARRAY_ELEMENTS:
        raise _Unreadable(f"{what}: {count} elements is more than a model file holds ({MAX_ARRAY_ELEMENTS})")
    return count


def _safe_reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    """numpy's ``_reconstruct(ndarray, (0,), b'b')``: an empty plain array that ``__setstate__`` then fills."""
    if subtype is not _NdarrayName:
        raise _Unreadable(f"array reconstruction of {getattr(subtype, 'global_name', type(subtype).__name__)} refused")
    if _shape_elements(shape, "array") > 1:
        raise _Unreadable("array reconstruction with a non-empty shape refused")
    return np.ndarray.__new__(np.ndarray, shape, dtype=_safe_dtype(dtype))


def _safe_dtype(code: Any, align: Any = False, copy: Any = False) -> np.dtype:
    """``numpy.dtype(code)`` for a text code (``'f8'``, ``'<i4'``, ``'O'``, ``b'b'``)."""
    if isinstance(code, np.dtype):
        return code
    if isinstance(code, bytes):
        code = code.decode("latin1")
    if not isinstance(code, str) or len(code) > 16:
        raise _Unreadable(f"dtype from {type(code).__name__} refused")
    try:
        return np.dtype(code)
    except TypeError as error:
        raise _Unreadable(f"dtype {code!r}: {error}") from None


def _safe_scalar(dtype: Any, data: Any = None) -> Any:
    """numpy's ``scalar(dtype, bytes)``: a numpy scalar from its raw bytes."""
    if not isinstance(dtype, np.dtype) or dtype.hasobject or not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise _Unreadable("numpy scalar from anything but its raw bytes refused")
    return np.frombuffer(data, dtype=dtype)[0]


def _safe_frombuffer(buffer: Any, dtype: Any, shape: Any, order: Any = "C") -> np.ndarray:
    """numpy's ``_frombuffer`` (pickle protocol 5): an array over bytes held in the stream."""
    if isinstance(buffer, pickle.PickleBuffer):
        buffer = bytes(buffer.raw())
    if not isinstance(buffer, (bytes, bytearray)) or not isinstance(dtype, np.dtype) or dtype.hasobject or order not in ("C", "F"):
        raise _Unreadable("array from a buffer refused (not bytes of a plain dtype)")
    _shape_elements(shape, "array")
    try:
        return np.frombuffer(buffer, dtype=dtype).reshape(shape, order=order).copy()
    except ValueError as error:
        raise _Unreadable(f"array from a buffer: {error}") from None


def _safe_copyreg_reconstructor(cls: Any, base: Any, state: Any) -> Any:
    """``copyreg._reconstructor(cls, object, None)``, as old pickles of scipy sparse matrices use it."""
    if base is not object or not (isinstance(cls, type) and issubclass(cls, _Placeholder)):
        raise _Unreadable("copyreg reconstruction outside placeholders refused")
    return cls()


def _safe_bytes(*args: Any) -> bytes:
    if len(args) > 2 or (args and not isinstance(args[0], (str, bytes, list))):
        raise _Unreadable("bytes from anything but data refused")
    if args and isinstance(args[0], list) and len(args[0]) > MAX_MODEL_BYTES:
        raise _Unreadable("bytes longer than a model file refused")
    return bytes(*args)


def _safe_bytearray(*args: Any) -> bytearray:
    return bytearray(_safe_bytes(*args))


def _safe_encode(text: Any, encoding: Any = "utf-8") -> bytes:
    """``_codecs.encode(str, 'latin1')``: how protocol-2 pickles of Python 3 store bytes."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1", "utf-8", "utf8"):
        raise _Unreadable("codec call refused")
    return text.encode(encoding)


_SAFE_BUILTINS = frozenset("object set frozenset slice complex list dict tuple int float str bool".split())
_ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy._core.multiarray", "_reconstruct"): _safe_reconstruct,
    ("numpy._core.multiarray", "scalar"): _safe_scalar,
    ("numpy._core.numeric", "_frombuffer"): _safe_frombuffer,
    ("numpy", "ndarray"): _NdarrayName,
    ("numpy._core.multiarray", "ndarray"): _NdarrayName,
    ("numpy", "dtype"): _safe_dtype,
    ("numpy._core.multiarray", "dtype"): _safe_dtype,
    ("copy_reg", "_reconstructor"): _safe_copyreg_reconstructor,
    ("copyreg", "_reconstructor"): _safe_copyreg_reconstructor,
    ("_codecs", "encode"): _safe_encode,
    ("__builtin__", "bytes"): _safe_bytes,
    ("builtins", "bytes"): _safe_bytes,
    ("__builtin__", "bytearray"): _safe_bytearray,
    ("builtins", "bytearray"): _safe_bytearray,
    **{(module, name): getattr(builtins, name) for module in ("__builtin__", "builtins") for name in _SAFE_BUILTINS},
    ("__builtin__", "unicode"): str,
    ("__builtin__", "long"): int,
    ("collections", "OrderedDict"): collections.OrderedDict,
}
"""Every global a model pickle may name, and what it gets instead (module names in numpy 2's spelling)."""
_placeholder_classes: dict[tuple[str, str], type] = {}


def _placeholder_class(base: type, module: str, name: str) -> type:
    key = (module, name)
    if key not in _placeholder_classes:
        _placeholder_classes[key] = type(name, (base,), {"global_name": f"{module}.{name}"})
    return _placeholder_classes[key]


class _ModelUnpickler(pickle.Unpickler):
    """Unpickles model files with no chumpy installed, and without running, opening or importing anything.

    Globals resolve through ``_ALLOWED_GLOBALS`` (``numpy.core`` is read as numpy 2's ``numpy._core``);
    chumpy classes and scipy sparse matrices become placeholders that keep their state; any other global
    becomes an inert placeholder, so a key holding one is reported as unreadable.
    """

    def find_class(self, module: str, name: str) -> Any:
        root = module.split(".")[0]
        if root == "chumpy":
            return _placeholder_class(_Chumpy, module, name)
        if module.startswith("scipy.sparse") and name.endswith(("_matrix", "_array")):
            return _placeholder_class(_Sparse, module, name)
        if module == "numpy.core" or module.startswith("numpy.core."):
            module = "numpy._core" + module[len("numpy.core") :]
        allowed = _ALLOWED_GLOBALS.get((module, name))
        if allowed is not None:
            return allowed
        return _placeholder_class(_Placeholder, module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("persistent ids are not allowed in a model file")


def _plain_array(value: Any) -> np.ndarray:
    if isinstance(value, (_Chumpy, _Sparse)):
        return value.to_numpy()
    if isinstance(value, _Placeholder):
        raise _Unreadable(f"unsupported object {value.global_name}")
    if hasattr(value, "toarray"):  # a real scipy sparse matrix
        return np.asarray(value.toarray())
    if isinstance(value, np.ndarray) and value.dtype == object and value.shape == ():
        return _plain_array(value.item())
    return np.asarray(value)


def _plain_value(value: Any) -> Any:
    """Strings stay strings (``bs_style``, ``bs_type``); everything else becomes a numpy array."""
    if isinstance(value, bytes):
        return value.decode("latin1")
    if isinstance(value, str):
        return value
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "SU":
        return _plain_value(value.item())
    return _plain_array(value)


def _read_pickle(path: Path) -> Any:
    with open(path, "rb") as fh:
        return _ModelUnpickler(io.BytesIO(fh.read(MAX_MODEL_BYTES + 1)), encoding="latin1").load()


def _read_npz(path: Path) -> dict[str, Any]:
    """Every array of an npz; object arrays go through the safe unpickler instead of ``np.load``'s pickle."""
    out: dict[str, Any] = {}
    with zipfile.ZipFile(path) as zf:
        members = [info for info in zf.infolist() if info.filename.endswith(".npy")]
        declared = sum(info.file_size for info in members)
        if declared > MAX_MODEL_BYTES:  # a zip bomb is refused before anything is decompressed
            raise ValueError(f"its arrays declare {declared} bytes uncompressed, more than a model file holds ({MAX_MODEL_BYTES})")
        for info in members:
            member = info.filename
            with zf.open(info) as stream:  # read at most the declared size, whatever the stream says
                fh = io.BytesIO(stream.read(info.file_size + 1))
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            else:  # 2.0 and 3.0 share the layout (3.0 only allows utf-8 field names)
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            if _shape_elements(tuple(shape), member) * dtype.itemsize > len(fh.getvalue()) and not dtype.hasobject:
                raise ValueError(f"{member} declares shape {tuple(shape)} but holds fewer bytes")
            if dtype.hasobject:
                value = _ModelUnpickler(fh, encoding="latin1").load()
            else:
                fh.seek(0)
                value = np.lib.format.read_array(fh, allow_pickle=False)
            out[member[: -len(".npy")]] = value
    if not out:
        raise ValueError("a zip file without .npy arrays")
    return out


def load_smpl_arrays(path: str | Path) -> dict[str, Any]:
    """Every key of an SMPL-family ``.pkl`` / ``.npz`` as plain numpy arrays (strings stay strings).

    chumpy objects are evaluated, sparse matrices densified. Keys whose value cannot be read are left
    out, unless they are among ``REQUIRED_KEYS`` (then a ``BundleBodyError`` names the key).
    Raises ``BundleBodyError`` naming the file when it is missing or is not a pickle or npz.
    """
    path = Path(path)
    where = str(path)
    if not path.exists():
        raise BundleBodyError("SMPL model file not found", where=where)
    if not path.is_file():
        raise BundleBodyError("SMPL model path is not a file", where=where)
    if path.stat().st_size > MAX_MODEL_BYTES:
        raise BundleBodyError(f"{path.stat().st_size} bytes is more than a model file holds ({MAX_MODEL_BYTES})", where=where)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as error:
        raise BundleBodyError(f"cannot read SMPL model file: {error}", where=where) from error
    is_zip = magic[:2] == b"PK"
    try:
        raw = _read_npz(path) if is_zip else _read_pickle(path)
    except Exception as error:  # noqa: BLE001 - any failure here means "not a model file"
        kind = "npz" if is_zip else "pickle"
        raise BundleBodyError(
            f"not a readable SMPL model file (expected a .pkl or .npz; reading it as {kind} failed: "
            f"{type(error).__name__}: {error})",
            where=where,
        ) from error
    if not isinstance(raw, Mapping):
        raise BundleBodyError(
            f"not an SMPL model file: it holds a value of type {type(raw).__name__}, not a dict of arrays", where=where
        )
    arrays: dict[str, Any] = {}
    for key, value in raw.items():
        key = key.decode("latin1") if isinstance(key, bytes) else str(key)
        try:
            arrays[key] = _plain_value(value)
        except (_Unreadable, ValueError, TypeError, IndexError, KeyError, AttributeError) as error:
            if key in REQUIRED_KEYS:
                raise BundleBodyError(f"key {key!r} cannot be read: {error}", where=where) from error
    return arrays


# --------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SmplData:
    """A validated SMPL-family model in float64 numpy (model axes, metres).

    Attributes:
        family: ``"smpl"``, ``"smplh"`` or ``"smplx"``.
        v_template: ``(N, 3)`` rest mesh.
        shapedirs: ``(N, 3, S)`` the shape basis only (SMPL-X expression directions removed).
        posedirs: ``(N, 3, 9 (J - 1))`` pose-corrective basis.
        j_regressor: ``(J, N)`` joints from vertices.
        weights: ``(N, J)`` skinning weights.
        parents: ``(J,)`` parent of each joint, -1 for the root, parents first.
        faces: ``(F, 3)`` int64.
    """

    family: str
    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    j_regressor: np.ndarray
    weights: np.ndarray
    parents: tuple[int, ...]
    faces: np.ndarray


def validate_smpl_arrays(arrays: Mapping[str, Any], where: str = "<arrays>") -> SmplData:
    """Check keys and shapes of loaded model arrays; ``BundleBodyError`` naming ``where`` and the key otherwise."""
    for key in REQUIRED_KEYS:
        if key not in arrays:
            present = ", ".join(sorted(arrays)) or "none"
            raise BundleBodyError(f"missing key {key!r} (keys present: {present})", where=where)

    def floats(key: str) -> np.ndarray:
        try:
            return np.asarray(arrays[key], dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise BundleBodyError(f"key {key!r} is not a numeric array: {error}", where=where) from error

    def expect(key: str, value: np.ndarray, ok: bool, expected: str) -> None:
        if not ok:
            raise BundleBodyError(f"key {key!r} has shape {tuple(value.shape)}, expected {expected}", where=where)

    v_template = floats("v_template")
    ok = v_template.ndim == 2 and v_template.shape[1] == 3 and len(v_template) > 0
    expect("v_template", v_template, ok, "(N, 3)")
    N = v_template.shape[0]
    j_regressor = floats("J_regressor")
    expect("J_regressor", j_regressor, j_regressor.ndim == 2 and j_regressor.shape[1] == N, f"(J, {N})")
    J = j_regressor.shape[0]
    if J not in FAMILY_BY_JOINT_COUNT:
        raise BundleBodyError(
            f"key 'J_regressor' has {J} joints; expected 24 (SMPL), 52 (SMPL-H) or 55 (SMPL-X)", where=where
        )
    family = FAMILY_BY_JOINT_COUNT[J]
    shapedirs = floats("shapedirs")
    ok = shapedirs.ndim == 3 and shapedirs.shape[:2] == (N, 3) and shapedirs.shape[2] > 0
    expect("shapedirs", shapedirs, ok, f"({N}, 3, S)")
    posedirs = floats("posedirs")
    P = 9 * (J - 1)
    if posedirs.shape == (3 * N, P):
        posedirs = posedirs.reshape(N, 3, P)
    expect("posedirs", posedirs, posedirs.shape == (N, 3, P), f"({N}, 3, {P})")
    weights = floats("weights")
    expect("weights", weights, weights.shape == (N, J), f"({N}, {J})")
    kintree = arrays["kintree_table"]
    try:
        kintree = np.asarray(kintree).astype(np.int64)
    except (TypeError, ValueError) as error:
        raise BundleBodyError(f"key 'kintree_table' is not an integer array: {error}", where=where) from error
    expect("kintree_table", kintree, kintree.shape == (2, J), f"(2, {J})")
    faces = np.asarray(arrays["f"])
    ok = faces.ndim == 2 and faces.shape[1] == 3 and np.issubdtype(faces.dtype, np.integer)
    expect("f", faces, ok, "(F, 3) integers")
    faces = faces.astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= N):
        raise BundleBodyError(f"key 'f' has vertex indices outside [0, {N})", where=where)
    parents = _parents_from_kintree(kintree, where)
    if family == "smplx":
        S = shapedirs.shape[2]
        shapedirs = shapedirs[:, :, : _SMPLX_SHAPE_SPACE if S >= _SMPLX_SHAPE_SPACE + _SMPLX_EXPRESSION_SPACE else 10]
    return SmplData(
        family=family,
        v_template=v_template,
        shapedirs=shapedirs,
        posedirs=posedirs,
        j_regressor=j_regressor,
        weights=weights,
        parents=parents,
        faces=faces,
    )


def _parents_from_kintree(kintree: np.ndarray, where: str) -> tuple[int, ...]:
    """Row 0 holds parent ids, row 1 joint ids; the root's parent is 4294967295 (or -1) in SMPL files."""
    J = kintree.shape[1]
    slot = {int(joint_id): i for i, joint_id in enumerate(kintree[1])}
    if len(slot) != J:
        raise BundleBodyError("key 'kintree_table' repeats a joint id in its second row", where=where)
    parents: list[int] = []
    for i in range(J):
        parent = int(kintree[0, i])
        if i == 0:
            if parent in slot:
                raise BundleBodyError("key 'kintree_table': the first joint must be the root", where=where)
            parents.append(-1)
            continue
        if parent not in slot or slot[parent] >= i:
            raise BundleBodyError(
                f"key 'kintree_table': joint {i} has parent id {parent}, which is not an earlier joint", where=where
            )
        parents.append(slot[parent])
    return tuple(parents)


# --------------------------------------------------------------------------------------------------
# The body model
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _KeypointSpec:
    """One keypoint set, ready for both paths (K keypoints; vertex or joint each)."""

    names: tuple[str, ...]
    gather: torch.Tensor  # (K,) index into cat(vertices (N), joints (J))
    is_vertex: torch.Tensor  # (K, 1) 1.0 for mesh-vertex keypoints
    point_weights: torch.Tensor  # (K, J) skinning weights of the vertex, or one-hot on the joint
    v_template: torch.Tensor  # (K, 3) rest position of the vertex (0 for joints)
    shapedirs: torch.Tensor  # (K, 3, S)


class SmplBody:
    """SMPL / SMPL-H / SMPL-X as a ``BodyModel`` (see the module docstring for axes and the fast path).

    Args:
        path: the user's model file (``.pkl`` with or without chumpy objects, or ``.npz``).
        num_betas: shape coefficients used (at most what the file has: 10 or 300 for SMPL, 10 or 16 for
            SMPL-H, 10 or 300 for SMPL-X); ``shape_dim`` says how many were kept.
        dtype: float32 (default) or float64; inputs are cast to it.
        face_vertex_ids: mesh vertices for ``nose``, ``left_eye``, ``right_eye``, ``left_ear``,
            ``right_ear`` (override the family's usual ids, e.g. for a non-standard topology).

    Pose: SMPL optimises all 24 joints; SMPL-H and SMPL-X optimise the 22 body joints and keep the hands,
    jaw and eyes at rest (flat hands, closed jaw).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        num_betas: int = 10,
        dtype: torch.dtype = torch.float32,
        face_vertex_ids: Mapping[str, int] | None = None,
    ) -> None:
        data = validate_smpl_arrays(load_smpl_arrays(path), str(path))
        self._setup(data, str(path), num_betas, dtype, face_vertex_ids)

    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, Any],
        *,
        source: str = "<arrays>",
        num_betas: int = 10,
        dtype: torch.dtype = torch.float32,
        face_vertex_ids: Mapping[str, int] | None = None,
    ) -> "SmplBody":
        """The model from already-loaded arrays (the official key layout); ``source`` names them in errors."""
        body = cls.__new__(cls)
        body._setup(validate_smpl_arrays(arrays, source), source, num_betas, dtype, face_vertex_ids)
        return body

    def _setup(
        self,
        data: SmplData,
        source: str,
        num_betas: int,
        dtype: torch.dtype,
        face_vertex_ids: Mapping[str, int] | None,
    ) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, not {dtype}")
        if num_betas < 1:
            raise ValueError(f"num_betas must be at least 1, not {num_betas}")
        self.source = source
        self.family = data.family
        self.name = data.family
        self.dtype = dtype
        self.bone_names: tuple[str, ...] = JOINT_NAMES[data.family]
        self.bone_parents: tuple[int, ...] = data.parents
        B = 24 if data.family == "smpl" else 22
        self.optimised_bones: tuple[str, ...] = self.bone_names[:B]
        S = min(num_betas, data.shapedirs.shape[2])
        self.shape_names: tuple[str, ...] = tuple(f"beta{i}" for i in range(S))
        inf = torch.full((S,), float("inf"), dtype=dtype)
        self.native_shape_range: tuple[torch.Tensor, torch.Tensor] = (-inf, inf.clone())
        self.keypoint_sets: dict[str, tuple[str, ...]] = {"coco17": COCO17_NAMES, "std17": STD17_NAMES}
        N = self.vertex_count = data.v_template.shape[0]

        as_t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
        shapedirs = data.shapedirs[:, :, :S]
        self._v_template = as_t(data.v_template)  # (N, 3)
        self._shapedirs = as_t(shapedirs)  # (N, 3, S)
        # Only the optimised non-root joints ever rotate, so only their corrective columns are kept
        # (exact: a joint at rest contributes R - I = 0). Flattening: joint-major, then row-major 3x3.
        self._posedirs = as_t(data.posedirs.reshape(N * 3, -1)[:, : 9 * (B - 1)].T)  # (9 (B-1), 3N)
        self._weights = as_t(data.weights)  # (N, J)
        self._j_template = as_t(data.j_regressor @ data.v_template)  # (J, 3)
        self._j_shapedirs = as_t(np.einsum("jv,vxs->jxs", data.j_regressor, shapedirs))  # (J, 3, S)
        self.faces = torch.as_tensor(data.faces, dtype=torch.long)
        self.model_to_camera = torch.tensor(MODEL_TO_CAMERA, dtype=dtype)
        self._levels = depth_levels(data.parents)

        face_ids = dict(FACE_VERTEX_IDS[data.family])
        if face_vertex_ids is not None:
            unknown = set(face_vertex_ids) - set(face_ids)
            if unknown:
                raise ValueError(f"face_vertex_ids has unknown names {sorted(unknown)}; known: {sorted(face_ids)}")
            face_ids.update({k: int(v) for k, v in face_vertex_ids.items()})
        for point, vid in face_ids.items():
            if not 0 <= vid < N:
                raise BundleBodyError(
                    f"the {point!r} keypoint uses vertex {vid}, outside this {N}-vertex mesh "
                    "(a non-standard topology: pass face_vertex_ids)",
                    where=source,
                )
        joint = {name: i for i, name in enumerate(self.bone_names)}
        coco = [("vertex", face_ids[n]) if n in face_ids else ("joint", joint[_COCO17_JOINTS[n]]) for n in COCO17_NAMES]
        std = [("joint", joint[_STD17_JOINTS[n]]) for n in STD17_NAMES]
        self._specs = {
            "coco17": self._make_spec(COCO17_NAMES, coco, data.weights, data.v_template, shapedirs),
            "std17": self._make_spec(STD17_NAMES, std, data.weights, data.v_template, shapedirs),
        }

    def _make_spec(
        self,
        names: tuple[str, ...],
        points: list[tuple[str, int]],
        weights: np.ndarray,
        v_template: np.ndarray,
        shapedirs: np.ndarray,
    ) -> _KeypointSpec:
        N, J = weights.shape
        K, S = len(points), shapedirs.shape[2]
        gather, is_vertex = np.zeros(K, np.int64), np.zeros((K, 1))
        point_weights, vt, sd = np.zeros((K, J)), np.zeros((K, 3)), np.zeros((K, 3, S))
        for k, (kind, index) in enumerate(points):
            if kind == "vertex":
                gather[k], is_vertex[k] = index, 1.0
                point_weights[k], vt[k], sd[k] = weights[index], v_template[index], shapedirs[index]
            else:
                gather[k] = N + index
                point_weights[k, index] = 1.0
        as_t = lambda a: torch.as_tensor(a, dtype=self.dtype)  # noqa: E731
        return _KeypointSpec(
            names=names,
            gather=torch.as_tensor(gather),
            is_vertex=as_t(is_vertex),
            point_weights=as_t(point_weights),
            v_template=as_t(vt),
            shapedirs=as_t(sd),
        )

    def __repr__(self) -> str:
        return (
            f"SmplBody({self.family}, {self.vertex_count} vertices, {self.shape_dim} betas, {self.dtype}, "
            f"from {self.source})"
        )

    # ------------------------------------------------------------------ protocol

    @property
    def shape_dim(self) -> int:
        return len(self.shape_names)

    def native_shape(self, shape: torch.Tensor) -> torch.Tensor:
        """``(..., S)`` -> ``(..., S)`` betas: the identity (SMPL betas are unbounded)."""
        return shape

    def shape_from_native(self, native: torch.Tensor) -> torch.Tensor:
        """``(..., S)`` betas -> ``(..., S)`` unconstrained shape: the identity."""
        return native

    def _spec(self, keypoint_set: str) -> _KeypointSpec:
        if keypoint_set not in self._specs:
            raise BundleBodyError(
                f"unknown keypoint set {keypoint_set!r}; {self.family} has {sorted(self._specs)}", where="keypoint_set"
            )
        return self._specs[keypoint_set]

    def _check_inputs(self, shape: torch.Tensor, pose: torch.Tensor | None = None) -> None:
        if tuple(shape.shape) != (self.shape_dim,):
            raise ValueError(f"shape must be ({self.shape_dim},), got {tuple(shape.shape)}")
        B = len(self.optimised_bones)
        if pose is not None and (pose.ndim != 3 or tuple(pose.shape[1:]) != (B, 3)):
            raise ValueError(f"pose must be (T, {B}, 3), got {tuple(pose.shape)}")

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """``(J, 3)`` rest joints ``J_regressor (v_template + shapedirs beta)`` of betas ``(S,)``, model axes, m."""
        return self._j_template + self._j_shapedirs @ shape.to(self.dtype)

    def forward(
        self,
        shape: torch.Tensor,
        pose: torch.Tensor,
        translation: torch.Tensor | None = None,
        keypoint_set: str = "coco17",
    ) -> BodyOutput:
        """Full SMPL with pose correctives: ``shape (S,)``, ``pose (T, B, 3)``, ``translation (T, 3)`` -> camera frame.

        Differentiable in every input. Vertices ``(T, N, 3)`` and keypoints ``(T, K, 3)`` in metres.
        """
        spec = self._spec(keypoint_set)
        shape, pose = shape.to(self.dtype), pose.to(self.dtype)
        self._check_inputs(shape, pose)
        T, B = pose.shape[:2]
        N, J = self._weights.shape
        v_shaped = self._v_template + self._shapedirs @ shape  # (N, 3)
        joints = self.rest_joints(shape)  # (J, 3)
        D = rotvec_to_rotmat(pose)  # (T, B, 3, 3)
        eye = torch.eye(3, dtype=self.dtype)
        if B > 1:
            features = (D[:, 1:] - eye).reshape(T, 9 * (B - 1))
            v_posed = v_shaped + (features @ self._posedirs).reshape(T, N, 3)
        else:
            v_posed = v_shaped.expand(T, N, 3)
        M, H = self._kinematics(D, joints, translation)  # (T, J, 3, 3), (T, J, 3)
        # T_c(x) = M_c (x - J_c) + H_c, blended per vertex with the skinning weights.
        offset = H - (M @ joints[:, :, None]).squeeze(-1)  # (T, J, 3)
        blended = (self._weights @ M.reshape(T, J, 9)).reshape(T, N, 3, 3)
        vertices = (blended @ v_posed[..., None]).squeeze(-1) + self._weights @ offset
        keypoints = torch.cat((vertices, H), dim=1)[:, spec.gather]
        return BodyOutput(vertices=vertices, faces=self.faces, keypoints=keypoints)

    def _kinematics(
        self, D: torch.Tensor, joints: torch.Tensor, translation: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Orientations ``M (T, J, 3, 3)`` (model -> camera axes) and heads ``H (T, J, 3)`` of all joints.

        ``M_0 = D_0 C``, ``H_0 = translation``; ``M_c = M_p D_c``, ``H_c = H_p + M_p (J_c - J_p)``;
        joints past the optimised ones keep their rest orientation (``D_c = I``).
        """
        T, B = D.shape[:2]
        J = joints.shape[0]
        if J > B:
            D = torch.cat((D, torch.eye(3, dtype=D.dtype).expand(T, J - B, 3, 3)), dim=1)
        M, _, H = forward_kinematics(D, joints, self.bone_parents, self.model_to_camera, translation, self._levels)
        return M, H

    def keypoint_rig(
        self,
        shape: torch.Tensor,
        keypoint_set: str = "coco17",
        shape_derivatives: bool = True,
        differentiable: bool = False,
    ) -> KeypointRig:
        """The fast path for betas ``(S,)``: LBS of the rest shape, **without pose correctives** (module docstring).

        ``differentiable=True`` keeps the rig's autograd graph back to ``shape`` (no ``d_*`` tensors then).
        """
        spec = self._spec(keypoint_set)
        shape = shape.to(self.dtype)
        self._check_inputs(shape)
        return build_keypoint_rig(
            lambda s: self._rig_inputs(spec, s),
            shape,
            tuple(range(len(self.optimised_bones))),
            self.model_to_camera,
            spec.names,
            shape_derivatives=shape_derivatives,
            differentiable=differentiable,
        )

    def _rig_inputs(self, spec: _KeypointSpec, shape: torch.Tensor) -> LbsRigInputs:
        """Every rest orientation is the identity, so heads are the rest joints and ``r_kc = w_kc (v_k - J_c)``."""
        joints = self._j_template + self._j_shapedirs @ shape  # (J, 3)
        points = spec.v_template + spec.shapedirs @ shape  # (K, 3)
        offsets = (spec.is_vertex * spec.point_weights)[..., None] * (points[:, None, :] - joints[None])
        return LbsRigInputs(
            parents=self.bone_parents, reference_heads=joints, point_weights=spec.point_weights, point_offsets=offsets
        )
