"""Hostile inputs for the reader fuzz tests: seeded mutators of real, valid files.

Every generator takes a ``random.Random`` (Hypothesis's ``st.randoms()`` in the bounded tests, a seeded one
in the long runs) and returns the bytes of one input. The inputs start from a valid file of the format and
break it the ways real files break and hostile files are built: wrong JSON types and values (NaN, huge and
long numbers, strings, nesting), truncation, flipped and inserted bytes, zip members replaced by arrays of
other dtypes and shapes, npy headers that lie about their shape or dtype, zip sizes that lie.
"""

from __future__ import annotations

import io
import json
import math
import random
import struct
import zipfile

import numpy as np

from bundlebody.body.model import COCO17_NAMES

# ----------------------------------------------------------------------------------------------- values

NASTY_NUMBERS = [
    math.nan, math.inf, -math.inf, 1e300, -1e300, -1e30, 1e30, 1e39, 5e-324, -0.0, 0, 1, -1, 2**31, 2**63,
    -(2**63), 2**64, 10**9, 10**6, 199_999, 200_000, 1.5, 0.5, 1e-50, 65535, 65536, 70000, 3.0,
]  # fmt: skip
NASTY_VALUES = NASTY_NUMBERS + [True, False, None, "", "many", "1e300", "nan", [], {}, [1, 2], {"a": 1}, [[[]]]]
LONG_NUMBER_TEXT = ["1" * 400, "9" * 5000, "-" + "7" * 320, "1." + "0" * 500 + "1", "1e99999", "-1e-99999", "0" * 300]


def nasty(rng: random.Random):
    return rng.choice(NASTY_VALUES)


def maybe(rng: random.Random, valid, p: float = 0.8):
    """``valid`` (a value or a zero-argument function) with probability p, else a nasty value."""
    if rng.random() < p:
        return valid() if callable(valid) else valid
    return nasty(rng)


# ----------------------------------------------------------------------------------------------- bytes


def mutate_bytes(rng: random.Random, data: bytes, rounds: int | None = None) -> bytes:
    """A few byte-level edits: flips, deletions, duplications, insertions, truncation, interesting tokens."""
    out = bytearray(data)
    for _ in range(rounds if rounds is not None else rng.randint(1, 4)):
        if not out:
            out += bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
            continue
        kind = rng.randrange(7)
        i = rng.randrange(len(out))
        if kind == 0:
            out[i] ^= 1 << rng.randrange(8)
        elif kind == 1:
            del out[i : i + rng.randint(1, 64)]
        elif kind == 2:
            j = rng.randrange(len(out))
            out[i:i] = out[j : j + rng.randint(1, 64)]
        elif kind == 3:
            out[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif kind == 4:
            del out[rng.randrange(len(out) + 1) :]
        elif kind == 5:
            out[i:i] = rng.choice([b"\xff\xff\xff\xff", b"\x00" * 8, b"\x7f\xff\xff\xff", b"NaN", b"-", b"[", b"{", b'"', b"\x93NUMPY"])
        else:
            out[i : i + 1] = bytes([rng.choice([0, 0x7F, 0x80, 0xFF, ord("9"), ord("e")])])
    return bytes(out)


def mutate_text(rng: random.Random, text: str) -> str:
    """Text-level edits of JSON/TOML: replace a number by a long one, cut, nest, change a token."""
    choice = rng.randrange(6)
    digits = [i for i, c in enumerate(text) if c.isdigit()]
    if choice == 0 and digits:
        i = rng.choice(digits)
        j = i
        while j < len(text) and (text[j].isdigit() or text[j] in ".eE+-"):
            j += 1
        return text[:i] + rng.choice(LONG_NUMBER_TEXT) + text[j:]
    if choice == 1:
        return text[: rng.randrange(len(text) + 1)]
    if choice == 2:
        depth = rng.choice([10, 1000, 100_000])
        i = rng.randrange(len(text) + 1)
        return text[:i] + "[" * depth + "]" * depth + text[i:]
    if choice == 3:
        i = rng.randrange(len(text) + 1)
        return text[:i] + rng.choice(["NaN", "Infinity", "-Infinity", "null", "true", '"x"', ",", ":", "\x00", "\ud800", "é"]) + text[i:]
    if choice == 4:
        return text.replace("1", rng.choice(["1e400", "-1", "1.0", "true", '"1"']), rng.randint(1, 5))
    return mutate_bytes(rng, text.encode("utf-8", "surrogatepass")).decode("utf-8", "replace")


def finish_json(rng: random.Random, doc) -> bytes:
    """Serialise (NaN allowed, as Python writes it) and sometimes break the text or the bytes."""
    text = json.dumps(doc, allow_nan=True)
    r = rng.random()
    if r < 0.25:
        text = mutate_text(rng, text)
    elif r < 0.35:
        return mutate_bytes(rng, text.encode())
    return text.encode("utf-8", "surrogatepass")


# ----------------------------------------------------------------------------------------------- JSON formats


def _triple(rng: random.Random) -> list:
    return [maybe(rng, lambda: rng.uniform(-50, 700), 0.95), maybe(rng, lambda: rng.uniform(-50, 500), 0.95), maybe(rng, lambda: rng.random(), 0.9)]


def _flat_keypoints(rng: random.Random, count: int) -> list:
    values = [v for _ in range(count) for v in _triple(rng)]
    r = rng.random()
    if r < 0.05:
        values = values[: rng.randrange(len(values) + 1)]
    elif r < 0.08:
        values = values + [1.0] * rng.randint(1, 6)
    elif r < 0.1:
        return nasty(rng)
    return values


def coco_results(rng: random.Random) -> bytes:
    entries = []
    for _ in range(rng.randint(0, 6)):
        entry = {
            "image_id": maybe(rng, lambda: rng.randint(0, 30), 0.85),
            "category_id": maybe(rng, 1, 0.9),
            "keypoints": _flat_keypoints(rng, 17),
            "score": maybe(rng, lambda: rng.random(), 0.85),
        }
        for key in list(entry):
            if rng.random() < 0.04:
                del entry[key]
        if rng.random() < 0.05:
            entry[rng.choice(["bbox", "id", "", "image_id "])] = nasty(rng)
        entries.append(entry if rng.random() > 0.03 else nasty(rng))
    doc = entries if rng.random() > 0.05 else nasty(rng)
    return finish_json(rng, doc)


def own_json(rng: random.Random) -> bytes:
    names = list(COCO17_NAMES)
    if rng.random() < 0.05:
        names = names[:-1] if rng.random() < 0.5 else names[::-1]
    frames = []
    for _ in range(rng.randint(0, 5)):
        people = []
        for _ in range(rng.randint(0, 3)):
            rows = [_triple(rng) if rng.random() > 0.03 else maybe(rng, [None, None, None], 0.5) for _ in range(17)]
            if rng.random() < 0.05:
                rows = rows[: rng.randrange(18)]
            person = {"keypoints": rows, "score": maybe(rng, lambda: rng.random(), 0.85)}
            if rng.random() < 0.05:
                del person["score"]
            people.append(person if rng.random() > 0.03 else nasty(rng))
        frames.append({"people": people} if rng.random() > 0.05 else maybe(rng, {"people": nasty(rng)}, 0.5))
    doc = {
        "format": maybe(rng, "bundlebody-keypoints", 0.95),
        "version": maybe(rng, 1, 0.9),
        "keypoint_names": names if rng.random() > 0.05 else nasty(rng),
        "fps": maybe(rng, lambda: rng.choice([None, 30.0, 25, 59.94]), 0.8),
        "image_size": maybe(rng, lambda: rng.choice([None, [640, 480], [1920, 1080], [1e300, 1e300], [0, 5], [640.5, 480], [-1, 2]]), 0.85),
        "frames": frames if rng.random() > 0.03 else nasty(rng),
    }
    for key in list(doc):
        if rng.random() < 0.03:
            del doc[key]
    return finish_json(rng, doc)


def openpose_frame(rng: random.Random) -> bytes:
    people = []
    for _ in range(rng.randint(0, 3)):
        count = rng.choice([25, 25, 18, 17, 24])
        key = rng.choice(["pose_keypoints_2d"] * 8 + ["pose_keypoints", "face_keypoints_2d"])
        person = {key: _flat_keypoints(rng, count), "person_id": [-1]}
        people.append(person if rng.random() > 0.03 else nasty(rng))
    doc = {"version": 1.3, "people": people if rng.random() > 0.03 else nasty(rng)}
    if rng.random() < 0.03:
        del doc["people"]
    return finish_json(rng, doc if rng.random() > 0.02 else nasty(rng))


def openpose_names(rng: random.Random, count: int) -> list[str]:
    """File names for an OpenPose folder: numbered, sometimes duplicated numbers or no number."""
    names = [f"clip_{i:012d}_keypoints.json" for i in range(count)]
    if count and rng.random() < 0.05:
        names[-1] = names[0].replace("clip_", "Clip_")  # same number twice
    if count and rng.random() < 0.03:
        names[-1] = "clip_x_keypoints.json"
    if count and rng.random() < 0.03:
        names[-1] = f"clip_{'9' * 200}_keypoints.json"
    return names


# ----------------------------------------------------------------------------------------------- TOML

_ENERGY_KEYS = ["lambda_R", "lambda_I", "lambda_J", "tau_R", "huber_2d", "reprojection", "use_prior", "hinge_px",
                "reference_image_size", "camera_translation_cap", "lambda_bogus"]  # fmt: skip
_SOLVER_KEYS = ["max_iterations", "relative_tolerance", "threads", "initial_damping", "exact_switch", "exact_curvature_floor", "max_iters"]
_TOML_VALUES = ["1", "0", "-1", "0.5", "1e300", "nan", "inf", "-inf", '"many"', '"hinge"', '"huber"', "true", "false",
                "[1, 2]", "{a = 1}", "1979-05-27", "9223372036854775807", "-9223372036854775808", "1_000", "0x10",
                '"""x"""', "3.0", "100"]  # fmt: skip


_PRESET_VALUES = ['"h36m"', '"kinetics"', '"coco"', "3", "true", "[]"]


def toml_settings(rng: random.Random) -> bytes:
    lines = []
    if rng.random() < 0.5:
        lines.append("preset = " + rng.choice(_PRESET_VALUES))
    if rng.random() < 0.1:
        lines.append(f"energy = {rng.choice(_TOML_VALUES)}")
    for table, keys in (("energy", _ENERGY_KEYS), ("solver", _SOLVER_KEYS)):
        if rng.random() < 0.7:
            lines.append(f"[{table}]" if rng.random() > 0.05 else f"[[{table}]]")
            for _ in range(rng.randint(0, 4)):
                lines.append(f"{rng.choice(keys)} = {rng.choice(_TOML_VALUES)}")
    if rng.random() < 0.05:
        lines.append(f"[{rng.choice(['x', 'energy.sub', 'solver'])}]")
    text = "\n".join(lines) + "\n"
    r = rng.random()
    if r < 0.2:
        text = mutate_text(rng, text)
    elif r < 0.3:
        return mutate_bytes(rng, text.encode())
    return text.encode("utf-8", "surrogatepass")


# ----------------------------------------------------------------------------------------------- npz

_DTYPES = ["<f4", "<f8", ">f8", "<f2", "<i8", "<i4", "|u1", "|b1", "<c16", "<U5", "<U32", "|S4", "<m8[s]", "<M8[D]"]
_HEADER_LIES = [
    "{'descr': '<f4', 'fortran_order': False, 'shape': (100000000, 1000, 17, 3), }",
    "{'descr': '<f8', 'fortran_order': False, 'shape': (10000000000000000000,), }",
    "{'descr': '<f8', 'fortran_order': False, 'shape': (-1, 17, 3), }",
    "{'descr': '|O', 'fortran_order': False, 'shape': (3,), }",
    "{'descr': '<U0', 'fortran_order': False, 'shape': (1000000000000,), }",
    "{'descr': 'V100', 'fortran_order': False, 'shape': (2,), }",
    "{'descr': [('a', '<f8')], 'fortran_order': False, 'shape': (2,), }",
    "{'descr': ('<f8', (1000, 1000)), 'fortran_order': False, 'shape': (1000,), }",
    "{'descr': '<f8', 'fortran_order': 7, 'shape': (2,), }",
    "{'descr': '<f8', 'shape': (2,), }",
    "{'descr': '<f8', 'fortran_order': False, 'shape': 5, }",
    "{'descr': 'xyz', 'fortran_order': False, 'shape': (2,), }",
    "{'descr': '<f8', 'fortran_order': False, 'shape': (2,), 'extra': __import__('os'), }",
    "[1, 2, 3]",
    "{'descr': '<f8', 'fortran_order': False, 'shape': (1e3,), }",
    "{'descr': '<f8', 'fortran_order': False, 'shape': (2, ",
]  # fmt: skip


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=array.dtype.hasobject)
    return buf.getvalue()


def lying_npy(rng: random.Random) -> bytes:
    """An npy member whose header is not what its data is (huge shapes, objects, broken dicts)."""
    header = rng.choice(_HEADER_LIES)
    if rng.random() < 0.5:
        header = mutate_text(rng, header)
    body = header.encode("latin1", "replace")[:60000]
    pad = 64 - (10 + len(body) + 1) % 64
    body += b" " * pad + b"\n"
    version = rng.choice([b"\x01\x00", b"\x01\x00", b"\x02\x00", b"\x03\x00", b"\x09\x09"])
    length = struct.pack("<H", len(body)) if version == b"\x01\x00" else struct.pack("<I", len(body))
    if rng.random() < 0.1:
        length = struct.pack("<H", rng.choice([0, 65535, len(body) + 100]))
    return b"\x93NUMPY" + version + length + body + bytes(rng.randrange(256) for _ in range(rng.randint(0, 256)))


def random_array(rng: random.Random, like: np.ndarray) -> np.ndarray:
    """An array of another dtype and/or shape than ``like`` (sometimes the same shape, sometimes values)."""
    kind = rng.randrange(6)
    shape = like.shape
    if kind == 0:
        shape = tuple(rng.choice([0, 1, 2, 3, 17]) for _ in range(rng.randint(0, 4)))
    elif kind == 1 and like.ndim:
        shape = tuple(n if rng.random() < 0.7 else rng.choice([0, 1, n + 1]) for n in like.shape)
    dtype = np.dtype(rng.choice(_DTYPES)) if kind != 2 else like.dtype
    if kind == 5:
        a = np.empty(shape, dtype=object)
        a.flat[:] = [rng.choice(NASTY_VALUES) for _ in range(a.size)]
        return a
    values = np.array([rng.choice(NASTY_NUMBERS) if rng.random() < 0.3 else rng.uniform(-10, 700) for _ in range(int(np.prod(shape)))])
    with np.errstate(all="ignore"):
        try:
            return np.nan_to_num(values, nan=0, posinf=1, neginf=-1).astype(dtype).reshape(shape) if dtype.kind in "iubmM" else values.astype(dtype).reshape(shape)
        except (ValueError, TypeError, OverflowError):
            return np.zeros(shape, dtype)


def zip_bytes(members: dict[str, bytes], rng: random.Random) -> bytes:
    buf = io.BytesIO()
    compression = rng.choice([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_DEFLATED])
    with zipfile.ZipFile(buf, "w", compression=compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buf.getvalue()


def lie_about_sizes(rng: random.Random, data: bytes) -> bytes:
    """Rewrite declared sizes in the zip's central directory / local headers (zip-bomb shapes)."""
    out = bytearray(data)
    for signature, offset in ((b"PK\x01\x02", 24), (b"PK\x03\x04", 22), (b"PK\x01\x02", 20), (b"PK\x05\x06", 10), (b"PK\x05\x06", 12)):
        at = out.find(signature)
        while at >= 0 and rng.random() < 0.6:
            width = 2 if signature == b"PK\x05\x06" and offset == 10 else 4
            value = rng.choice([0, 1, 2**31, 2**32 - 1, 3_700_000_000, 10**9]) % (2 ** (8 * width))
            out[at + offset : at + offset + width] = value.to_bytes(width, "little")
            at = out.find(signature, at + 4)
    return bytes(out)


def mutate_npz(rng: random.Random, arrays: dict[str, np.ndarray]) -> bytes:
    """A valid npz's arrays with some replaced, dropped, lying or mangled, then sometimes zip-level damage."""
    members = {}
    for key, value in arrays.items():
        r = rng.random()
        if r < 0.05:
            continue  # dropped
        if r < 0.17:
            members[f"{key}.npy"] = npy_bytes(random_array(rng, value))
        elif r < 0.22:
            members[f"{key}.npy"] = lying_npy(rng)
        elif r < 0.27:
            members[f"{key}.npy"] = mutate_bytes(rng, npy_bytes(value))
        else:
            members[f"{key}.npy"] = npy_bytes(value)
    if rng.random() < 0.05:
        members[rng.choice(["extra.npy", "../evil.npy", "x"])] = npy_bytes(np.zeros(3))
    data = zip_bytes(members, rng)
    r = rng.random()
    if r < 0.1:
        data = lie_about_sizes(rng, data)
    elif r < 0.2:
        data = mutate_bytes(rng, data)
    elif r < 0.23:
        data = rng.choice([b"", b"hello, a text file named .npz\n", npy_bytes(np.zeros(3)), b"PK\x05\x06" + b"\x00" * 18])
    return data
