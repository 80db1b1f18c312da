"""The shared mocap corpus as training data: its index, the fixed train / held-out split, each source's
sampling and licence, and its sequences retargeted onto the body model (cached).

Everything fitted on free mocap (the pose priors, the lifter, the joint conventions) reads the corpus through
here, so they share one split: a sequence held out of one is held out of all (``is_held_out``).
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from bundlebody.config import cache_root
from bundlebody.errors import BundleBodyError
from bundlebody.motion.npz import read_npz
from bundlebody.motion.retarget import Retargeted, retarget

log = logging.getLogger(__name__)

RETARGET_VERSION = "rt3"
"""Part of every cache key: bump it when retargeting changes (rt2: canonical rotation vectors, norm <= pi; rt3: the
project's one Levenberg-Marquardt loop in place of retargeting's own)."""

MAX_FRAME_RESIDUAL_MM = 40.0  # frames whose mean core-15 residual exceeds this are left out

CMU_SOURCES = ("cmu_bvh11", "cmu_usc_csci520", "cmu_isaacgymenvs_fbx", "cmu_convseq2seq", "cmu_daz_retargeted", "aistpp")
HDM05_SOURCES = ("hdm05",)

# Per source: (fps, max frames per sequence, keep every k-th sequence). Cheap enough to rebuild both
# priors in a few minutes on two CPU cores.
SOURCE_SETTINGS: dict[str, tuple[float, int, int]] = {
    "cmu_bvh11": (30.0, 600, 1),
    "cmu_usc_csci520": (30.0, 600, 1),
    "cmu_isaacgymenvs_fbx": (30.0, 600, 1),
    "aistpp": (30.0, 600, 1),
    "cmu_convseq2seq": (10.0, 300, 1),
    "cmu_daz_retargeted": (10.0, 150, 1),
    "hdm05": (10.0, 300, 2),
}

# The fixed evaluation split: all cmu_convseq2seq ``test_*`` files, and one subject of every other
# source (one sequence for single-subject cmu_bvh11). CMU subject 09 is held out in both CSCI-520 and
# the IsaacGymEnvs FBX set. AIST++ has a single sequence and stays in training.
HELD_OUT_SUBJECTS: dict[str, tuple[str, ...]] = {
    "cmu_usc_csci520": ("cmu_09",),
    "cmu_isaacgymenvs_fbx": ("cmu_09",),
    "hdm05": ("hdm05_dg",),
    "cmu_daz_retargeted": ("cmu_unknown_martial",),
}
HELD_OUT_TRIALS: dict[str, tuple[str, ...]] = {"cmu_bvh11": ("131_02",)}

LICENCES = {
    "cmu_bvh11": "CMU mocap terms",
    "cmu_usc_csci520": "CMU mocap terms",
    "cmu_isaacgymenvs_fbx": "CMU mocap terms",
    "cmu_convseq2seq": "CMU mocap terms",
    "cmu_daz_retargeted": "CMU mocap terms",
    "aistpp": "CC BY 4.0 (AIST++ annotations, Google LLC)",
    "hdm05": "CC BY-SA 3.0 (HDM05, Mueller et al. 2007)",
}


@dataclass(frozen=True)
class SequenceEntry:
    """One corpus row: ``file`` relative to the mocap folder."""

    file: str
    source: str
    subject: str
    trial: str
    frames: int
    fps: float

    @property
    def stem(self) -> str:
        return Path(self.file).stem


def read_index(mocap_dir: Path) -> list[SequenceEntry]:
    """The corpus ``index.csv`` rows."""
    path = Path(mocap_dir) / "index.csv"
    if not path.is_file():
        raise BundleBodyError("mocap index not found", where=str(path))
    with open(path, newline="") as f:
        return [
            SequenceEntry(r["file"], r["source"], r["subject"], r["trial"], int(r["frames"]), float(r["fps"]))
            for r in csv.DictReader(f)
        ]


def is_held_out(entry: SequenceEntry) -> bool:
    """The fixed evaluation split (see ``HELD_OUT_SUBJECTS``)."""
    if entry.source == "cmu_convseq2seq":
        return entry.stem.startswith("test_")
    if entry.subject in HELD_OUT_SUBJECTS.get(entry.source, ()):
        return True
    return entry.trial in HELD_OUT_TRIALS.get(entry.source, ())


def select_sequences(entries: Sequence[SequenceEntry], sources: Iterable[str]) -> list[SequenceEntry]:
    """The rows of ``sources``, thinned by each source's sequence stride (sorted by file name)."""
    out = []
    for source in sources:
        rows = sorted((e for e in entries if e.source == source), key=lambda e: e.file)
        stride = SOURCE_SETTINGS.get(source, (30.0, 600, 1))[2]
        out.extend(rows[::stride])
    return out


def retargeted_cache_path(entry: SequenceEntry, fps: float, max_frames: int) -> Path:
    return cache_root() / "retargeted" / f"{entry.source}__{entry.stem}__{RETARGET_VERSION}_{fps:g}fps_{max_frames}.npz"


def retarget_entry(body, mocap_dir: Path, entry: SequenceEntry, use_cache: bool = True) -> Retargeted:
    """Retarget one corpus sequence with its source's settings (cached)."""
    fps, max_frames, _ = SOURCE_SETTINGS.get(entry.source, (30.0, 600, 1))
    path = retargeted_cache_path(entry, fps, max_frames)
    if use_cache and path.is_file():
        try:
            return Retargeted.load(path)
        except BundleBodyError:
            log.warning("re-retargeting damaged cache file %s", path)
    motion = read_npz(Path(mocap_dir) / entry.file)
    result = retarget(body, motion, fps=min(fps, motion.fps), max_frames=max_frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    result.save(path)
    return result
