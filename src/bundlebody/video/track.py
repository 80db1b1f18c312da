"""Tracking people through per-frame detections by shortest paths (Arnab et al. 2019, section 4).

The paper ("Initialisation by tracking"): *"We select bounding boxes by computing the shortest path
from the start to the end of the video: distances between detected people in subsequent frames are
equal to the mean-squared-error in pixels between detected keypoints. As there may be missing person
detections, we allow the shortest-path algorithm to skip frames with a penalty of 100 pixels."* Skipped
frames are later initialised from the nearest non-skipped frame (:func:`nearest_tracked_frames`,
:func:`fill_skipped`).

**The graph.** Nodes are the detections of every frame, plus a source before frame 0 and a sink after
the last frame. A path visits at most one detection per frame, in frame order; each frame it does not
visit is *skipped*. Costs, all in **squared reference pixels** (the energy's unit: image px times
``reference_image_size / longest image side``, 450 / 1920 for a 1080p video; see
:class:`bundlebody.config.EnergyWeights`), so the paper's 100 px -- measured on its ~450-px frames -- means
the same on every video:

* an edge between detection ``a`` in frame ``s`` and detection ``b`` in frame ``t > s`` costs
  ``MSE(a, b) + (t - s - 1) * skip_cost_px**2``, where ``MSE`` is the mean over the keypoints confident
  (``conf > min_confidence``) in both of the squared distance ``(dx**2 + dy**2)``; two detections
  with no such keypoint in common are not connected;
* the source -> (frame ``t``) edge costs ``t * skip_cost_px**2`` (frames ``0 .. t-1`` skipped), the
  (frame ``t``) -> sink edge ``(T - 1 - t) * skip_cost_px**2``; the empty path costs ``T *
  skip_cost_px**2``.

So the paper's penalty of 100 pixels enters the squared-distance cost as ``100**2 = 10^4 px^2`` per
skipped frame: skipping one frame costs as much as a step whose keypoints move 100 px (root mean
square) -- a step that moves more than ``skip_cost_px * sqrt(k + 1)`` is dearer than skipping ``k``
frames around it. As in the paper, a gap may be as long as the clip (``max_skip=None``, the default); an
integer ``max_skip`` bounds the consecutive frames skipped between two detections of a track. The dynamic
programme still looks back only as far as a gap can pay: a gap of ``k`` frames costs at least ``k *
skip_cost_px**2``, so once that exceeds every cost already found for the frame, no earlier frame can win
(an exact cut, not a heuristic). ``max_step_px`` (off by default, as in the paper) additionally removes
edges whose RMS keypoint distance (reference px) exceeds it, which stops a track from jumping to another
person when its own leaves the picture.

**Stray detections.** A track may start and end anywhere, so a path may pick up an isolated detection
(another person, a false positive) long before its person appears or after they leave, which would
stretch the track's span over frames where nobody is there. :func:`prune_strays` cuts such ends: while the
first (last) *run* of the path -- detections at most ``isolation_gap`` skipped frames apart -- has fewer
than ``min_run`` detections and is followed (preceded) by a gap of more than ``isolation_gap`` frames, it
is dropped (its detections stay available to other tracks).

**Several people.** :func:`track_people` finds the best (cheapest) path, prunes its strays, removes its
detections, and repeats while the next path still has at least ``min_length`` detections (or
``max_tracks`` are found).
Each path is found by dynamic programming over the frames, ``O(T * L * P^2 * 17)`` with ``L`` the frames
looked back (a few on real video: the cut above).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from bundlebody.errors import BundleBodyError
from bundlebody.frames import nearest_frames
from bundlebody.io.keypoints import KeypointSequence

TRACKER_VERSION = 3
"""Bumped whenever the tracker's defaults or costs change what it returns (2: costs in reference px, gaps of any
length; 3: videos' gaps bounded at ``MAX_GAP_SECONDS``); the data engine's settings hash covers it, so a resumed
build never mixes tracks of two versions."""
MAX_GAP_SECONDS = 10.0
"""Longest gap a video's track may bridge (:func:`gap_frames`). The paper bounds none, on Kinetics clips of
10 s, where this bound never binds; on a long video an unbounded gap makes every frame look back to the
start (on vtest.avi, 795 frames and six people, tracking took 26 s unbounded)."""


def gap_frames(fps: float | None) -> int | None:
    """``max_skip`` for a clip at ``fps``: ``MAX_GAP_SECONDS`` of frames; None (no bound) when fps is unknown."""
    if fps is None or not (np.isfinite(fps) and fps > 0):
        return None
    return max(1, int(round(MAX_GAP_SECONDS * float(fps))))

__all__ = [
    "MAX_GAP_SECONDS",
    "TRACKER_VERSION",
    "Track",
    "gap_frames",
    "candidate_detections",
    "fill_skipped",
    "keypoint_distances",
    "nearest_tracked_frames",
    "prune_strays",
    "reference_scale",
    "shortest_path_track",
    "track_keypoints",
    "track_people",
    "track_sequence",
]


@dataclass(frozen=True, eq=False)
class Track:
    """One person's path through a clip.

    Attributes:
        indices: ``(T,)`` int64: the chosen detection (person slot) in each frame, ``-1`` where the
            frame is skipped.
        cost: the path's total cost in reference px^2 (step MSEs plus ``skip_cost_px**2`` per skipped frame).
    """

    indices: np.ndarray
    cost: float

    def __post_init__(self) -> None:
        idx = np.asarray(self.indices, dtype=np.int64).reshape(-1).copy()
        idx[idx < 0] = -1
        idx.setflags(write=False)
        object.__setattr__(self, "indices", idx)
        object.__setattr__(self, "cost", float(self.cost))

    @property
    def num_frames(self) -> int:
        """T (tracked plus skipped frames)."""
        return int(self.indices.shape[0])

    @property
    def frames(self) -> np.ndarray:
        """The frames the track has a detection in."""
        return np.flatnonzero(self.indices >= 0)

    @property
    def length(self) -> int:
        """Number of frames with a detection."""
        return int((self.indices >= 0).sum())

    @property
    def first(self) -> int:
        """First tracked frame (-1 for an empty track)."""
        f = self.frames
        return int(f[0]) if f.size else -1

    @property
    def last(self) -> int:
        """Last tracked frame (-1 for an empty track)."""
        f = self.frames
        return int(f[-1]) if f.size else -1


def _as_arrays(detections) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """KeypointSequence | sequence of Detections -> keypoints (T, P, 17, 3), people (T,), image size or None."""
    if isinstance(detections, KeypointSequence):
        return detections.keypoints.astype(np.float64), detections.people.astype(np.int64), detections.image_size
    frames = list(detections)
    t = len(frames)
    p = max((len(d) for d in frames), default=0)
    kp = np.zeros((t, p, 17, 3), np.float64)
    people = np.zeros(t, np.int64)
    for i, d in enumerate(frames):
        n = len(d)
        people[i] = n
        if n:
            kp[i, :n] = d.keypoints
    return kp, people, None


def reference_scale(image_size, reference_image_size: float | None = 450.0) -> float:
    """Reference px per image px: ``reference_image_size / max(image_size)`` (the energy's unit, see
    :class:`bundlebody.config.EnergyWeights`); 1 when either is None (costs then in image px)."""
    if image_size is None or reference_image_size is None:
        return 1.0
    longest = float(max(float(image_size[0]), float(image_size[1])))
    if not (np.isfinite(longest) and longest > 0):
        raise BundleBodyError(f"image size must be positive, got {list(image_size)}", where="tracking")
    return float(reference_image_size) / longest


def keypoint_distances(a: np.ndarray, b: np.ndarray, min_confidence: float = 0.3) -> np.ndarray:
    """``(Pa, 17, 3)`` x ``(Pb, 17, 3)`` -> ``(Pa, Pb)`` mean squared keypoint distance in px^2 over the
    keypoints with ``conf > min_confidence`` in both; ``inf`` where they share none."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    both = (a[:, None, :, 2] > min_confidence) & (b[None, :, :, 2] > min_confidence)
    d2 = ((a[:, None, :, :2] - b[None, :, :, :2]) ** 2).sum(-1)
    n = both.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mse = np.where(n > 0, (d2 * both).sum(-1) / np.maximum(n, 1), np.inf)
    return mse


class _Graph:
    """Distances between detections of two frames, in reference px^2, computed when the dynamic programme
    first asks for them and kept for the next track's pass."""

    def __init__(self, kp: np.ndarray, people: np.ndarray, max_skip: int | None, min_confidence: float, max_step_px,
                 scale: float = 1.0):  # fmt: skip
        self.kp, self.people = kp, people
        self.max_skip = None if max_skip is None else int(max_skip)
        self.T = int(people.shape[0])
        self.min_confidence, self.scale2 = float(min_confidence), float(scale) ** 2
        self.gate = None if max_step_px is None else float(max_step_px) ** 2
        self._dist: dict[tuple[int, int], np.ndarray] = {}

    def distance(self, s: int, t: int) -> np.ndarray | None:
        """``(P_s, P_t)`` squared RMS keypoint distance (``inf``: not connected), None if a frame is empty."""
        if self.people[s] == 0 or self.people[t] == 0:
            return None
        d = self._dist.get((s, t))
        if d is None:
            d = keypoint_distances(self.kp[s, : self.people[s]], self.kp[t, : self.people[t]], self.min_confidence) * self.scale2
            if self.gate is not None:
                d = np.where(d > self.gate, np.inf, d)
            self._dist[(s, t)] = d
        return d


def _shortest(graph: _Graph, available: list[np.ndarray], skip2: float) -> Track:
    """The cheapest source-to-sink path using only available detections (see the module docstring)."""
    T = graph.T
    best: list[np.ndarray] = []
    back: list[tuple[np.ndarray, np.ndarray]] = []
    floor = np.full(T, np.inf)  # floor[s]: the cheapest way to reach any detection of frames 0..s
    for t in range(T):
        n = int(graph.people[t])
        cost = np.full(n, t * skip2)
        prev_t = np.full(n, -1, np.int64)
        prev_j = np.full(n, -1, np.int64)
        k = 0
        while n and t - k - 1 >= 0:
            k += 1
            s = t - k
            if graph.max_skip is not None and k > graph.max_skip + 1:
                break
            if floor[s] + (k - 1) * skip2 >= cost.max():
                break  # every edge from frame s or earlier costs at least this: none can win (module docstring)
            d = graph.distance(s, t)
            if d is None or not np.isfinite(best[s]).any():
                continue
            cand = best[s][:, None] + d + (k - 1) * skip2
            j = np.argmin(cand, axis=0)
            c = cand[j, np.arange(n)]
            better = c < cost
            cost = np.where(better, c, cost)
            prev_t = np.where(better, s, prev_t)
            prev_j = np.where(better, j, prev_j)
        cost = np.where(available[t], cost, np.inf)
        best.append(cost)
        back.append((prev_t, prev_j))
        here = float(cost.min()) if n else np.inf
        floor[t] = min(here, floor[t - 1]) if t else here

    total, end = T * skip2, None
    for t in range(T):
        if best[t].size:
            j = int(np.argmin(best[t]))
            c = best[t][j] + (T - 1 - t) * skip2
            if c < total:
                total, end = c, (t, j)
    indices = np.full(T, -1, np.int64)
    while end is not None:
        t, j = end
        indices[t] = j
        pt, pj = int(back[t][0][j]), int(back[t][1][j])
        end = (pt, pj) if pt >= 0 else None
    return Track(indices, total)


def prune_strays(track: Track, min_run: int = 5, isolation_gap: int = 5, graph: "_Graph | None" = None,
                 skip_cost_px: float = 100.0) -> Track:  # fmt: skip
    """``track`` without isolated runs at its ends (module docstring); the cost is the kept path's (when
    ``graph`` is given; else the original cost)."""
    frames = track.frames
    if frames.size == 0:
        return track
    gaps = np.diff(frames) - 1  # skipped frames between consecutive detections
    breaks = np.flatnonzero(gaps > isolation_gap)  # a run ends at frames[b] for each b in breaks
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks + 1, [frames.size]])  # runs are frames[starts[i]:ends[i]]
    lo, hi = 0, len(starts) - 1
    while lo < hi and ends[lo] - starts[lo] < min_run:
        lo += 1
    while hi > lo and ends[hi] - starts[hi] < min_run:
        hi -= 1
    if lo == 0 and hi == len(starts) - 1:
        return track
    keep = frames[starts[lo] : ends[hi]]
    indices = np.full(track.num_frames, -1, np.int64)
    indices[keep] = track.indices[keep]
    cost = track.cost if graph is None else _path_cost(graph, indices, float(skip_cost_px) ** 2)
    return Track(indices, cost)


def _path_cost(graph: "_Graph", indices: np.ndarray, skip2: float) -> float:
    """The cost of a path (module docstring) whose consecutive detections are edges of ``graph``."""
    frames = np.flatnonzero(indices >= 0)
    if frames.size == 0:
        return graph.T * skip2
    cost = frames[0] * skip2 + (graph.T - 1 - frames[-1]) * skip2
    for s, t in zip(frames[:-1], frames[1:]):
        d = graph.distance(int(s), int(t))
        step = float(d[indices[s], indices[t]]) if d is not None else np.inf
        cost += step + (t - s - 1) * skip2
    return float(cost)


def _check(skip_cost_px: float, max_skip: int | None, min_length: int) -> None:
    if not (np.isfinite(skip_cost_px) and skip_cost_px > 0):
        raise BundleBodyError(f"skip_cost_px must be a positive number, got {skip_cost_px!r}", where="tracking")
    if max_skip is not None and (isinstance(max_skip, bool) or int(max_skip) != max_skip or max_skip < 0):
        raise BundleBodyError(f"max_skip must be an integer >= 0 or None, got {max_skip!r}", where="tracking")
    if int(min_length) != min_length or min_length < 1:
        raise BundleBodyError(f"min_length must be an integer >= 1, got {min_length!r}", where="tracking")


def shortest_path_track(
    detections: KeypointSequence | Sequence,
    *,
    skip_cost_px: float = 100.0,
    max_skip: int | None = None,
    min_confidence: float = 0.3,
    max_step_px: float | None = None,
    image_size=None,
    reference_image_size: float | None = 450.0,
) -> Track:
    """The single cheapest track through ``detections`` (a KeypointSequence or per-frame Detections); the
    arguments as :func:`track_people`'s."""
    _check(skip_cost_px, max_skip, 1)
    kp, people, size = _as_arrays(detections)
    scale = reference_scale(size if image_size is None else image_size, reference_image_size)
    graph = _Graph(kp, people, max_skip, min_confidence, max_step_px, scale)
    available = [np.ones(int(n), bool) for n in people]
    return _shortest(graph, available, float(skip_cost_px) ** 2)


def track_people(
    detections: KeypointSequence | Sequence,
    *,
    skip_cost_px: float = 100.0,
    max_skip: int | None = None,
    min_confidence: float = 0.3,
    min_length: int = 10,
    max_tracks: int | None = None,
    max_step_px: float | None = None,
    min_run: int = 5,
    isolation_gap: int = 5,
    image_size=None,
    reference_image_size: float | None = 450.0,
) -> list[Track]:
    """Every person worth tracking: best track, remove its detections, repeat (module docstring).

    Args:
        detections: a :class:`KeypointSequence` or a sequence of per-frame ``Detections``.
        skip_cost_px: the paper's skip penalty, reference px (enters the cost squared, per skipped frame).
        max_skip: most consecutive frames a track may skip between two of its detections (None: no bound,
            as the paper).
        min_confidence: keypoints at or below this confidence do not count in distances.
        min_length: stop when the next best track has fewer detections than this.
        max_tracks: stop after this many tracks (None: no limit).
        max_step_px: drop steps whose RMS keypoint distance exceeds this, reference px (None: no gate, as
            the paper).
        min_run, isolation_gap: stray pruning (:func:`prune_strays`; ``min_run`` 1 turns it off).
        image_size: ``(width, height)`` image px (default: the KeypointSequence's own; None and unknown: costs
            in image px).
        reference_image_size: the energy's reference size (px) the costs are measured in; None: image px.
    Returns:
        The tracks, cheapest (first found) first; they never share a detection.
    """
    _check(skip_cost_px, max_skip, min_length)
    for name, value in (("min_run", min_run), ("isolation_gap", isolation_gap)):
        if isinstance(value, bool) or int(value) != value or value < 0:
            raise BundleBodyError(f"{name} must be a whole number >= 0, got {value!r}", where="tracking")
    kp, people, size = _as_arrays(detections)
    scale = reference_scale(size if image_size is None else image_size, reference_image_size)
    graph = _Graph(kp, people, max_skip, min_confidence, max_step_px, scale)
    available = [np.ones(int(n), bool) for n in people]
    tracks: list[Track] = []
    while max_tracks is None or len(tracks) < max_tracks:
        if not any(a.any() for a in available):
            break
        found = _shortest(graph, available, float(skip_cost_px) ** 2)
        if found.length < min_length:
            break
        track = prune_strays(found, min_run, isolation_gap, graph, skip_cost_px)
        used = track if track.length >= min_length else found  # too short once pruned: spend it, no track
        for t in used.frames:
            available[t][used.indices[t]] = False
        if track.length >= min_length:
            tracks.append(track)
    return tracks


def nearest_tracked_frames(track: Track | np.ndarray) -> np.ndarray:
    """``(T,)`` int64: for each frame, the nearest frame where the track has a detection (itself when it
    has one; on a tie, the earlier frame); all ``-1`` for an empty track."""
    idx = track.indices if isinstance(track, Track) else np.asarray(track, np.int64)
    return nearest_frames(idx >= 0)


def fill_skipped(values: np.ndarray, track: Track | np.ndarray) -> np.ndarray:
    """A copy of per-frame ``values`` ``(T, ...)`` (e.g. an initial pose per frame) where every skipped frame
    takes the value of its nearest tracked frame (:func:`nearest_tracked_frames`)."""
    values = np.asarray(values)
    source = nearest_tracked_frames(track)
    if values.shape[0] != source.shape[0]:
        raise BundleBodyError(f"values have {values.shape[0]} frames, the track {source.shape[0]}", where="fill_skipped")
    if (source < 0).any():
        raise BundleBodyError("the track has no tracked frame to copy from", where="fill_skipped")
    return values[source].copy()


def candidate_detections(detections: KeypointSequence, tracks: Sequence[Track], number: int) -> np.ndarray:
    """``(T, P, 17, 3)`` float32: the detections track ``number`` may be matched to in the robust energy's inner
    min over people (paper section 4): every detection of each frame except those another track claims there
    (their confidences set to 0). A detection is one person, and the tracks never share one, so a frame
    the track skipped (its person occluded or missed) is not fitted to the person standing in front.
    """
    if not 0 <= number < len(tracks):
        raise BundleBodyError(f"track {number} of {len(tracks)}", where="candidate_detections")
    out = np.array(detections.keypoints, dtype=np.float32, copy=True)
    for other, track in enumerate(tracks):
        if track.num_frames != detections.num_frames:
            raise BundleBodyError(f"track {other} has {track.num_frames} frames, the detections {detections.num_frames}",
                                  where="candidate_detections")  # fmt: skip
        if other != number:
            f = track.frames
            out[f, track.indices[f], :, 2] = 0.0
    return out


def track_keypoints(detections: KeypointSequence, track: Track) -> np.ndarray:
    """``(T, 17, 3)`` float32: the track's keypoints; skipped frames are zeros (no observation)."""
    if track.num_frames != detections.num_frames:
        raise BundleBodyError(
            f"the track has {track.num_frames} frames, the detections {detections.num_frames}", where="track_keypoints"
        )
    out = np.zeros((track.num_frames, 17, 3), np.float32)
    f = track.frames
    out[f] = detections.keypoints[f, track.indices[f]]
    return out


def track_sequence(detections: KeypointSequence, track: Track) -> KeypointSequence:
    """One person's :class:`KeypointSequence` (``P = 1``; skipped frames have nobody), ready for fitting."""
    kp = track_keypoints(detections, track)
    has = track.indices >= 0
    scores = np.zeros((track.num_frames, 1), np.float32)
    f = track.frames
    scores[f, 0] = detections.scores[f, track.indices[f]]
    return KeypointSequence(
        kp[:, None], scores, has.astype(np.int64), image_size=detections.image_size, fps=detections.fps,
        source=detections.source,
    )
