"""3D pose error metrics: MPJPE, PA-MPJPE, acceleration error and ordinal-depth accuracy.

Pure numpy, float64 throughout. Every function takes

* ``pred`` ``(T, J, 3)``: predicted joints, camera frame (x right, y down, z forward), metres;
* ``gt`` ``(T, J, 3)``: ground-truth joints, same frame and units;
* ``valid`` ``(T, J)`` bool, optional: which ground-truth joints exist. A joint whose ground truth has
  any non-finite coordinate (NaN marks a missing joint) is invalid whatever ``valid`` says.

Invalid joints never contribute to a mean, an alignment or a pair. A frame with nothing left to measure
gives NaN, never 0. A non-finite *prediction* at a valid joint is not forgiven: that frame's error is
NaN, so failed predictions show up instead of being skipped.

Per-frame errors are in metres; :func:`summarise_errors` reports means over frames in millimetres.
Bad input (wrong rank, last dimension not 3, mismatched shapes, unknown options) raises ``ValueError``
naming the argument at fault.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Literal, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

Align = Literal["root", "none", "mean"]
_ALIGNS: tuple[str, ...] = ("root", "none", "mean")

__all__ = [
    "Align",
    "ErrorSummary",
    "OrdinalCounts",
    "acceleration_error",
    "mpjpe",
    "ordinal_depth_accuracy",
    "ordinal_depth_counts",
    "pa_mpjpe",
    "paired_difference",
    "proportion_error",
    "summarise",
    "summarise_errors",
]


# ---------------------------------------------------------------------------------------------------------
# Input checking
# ---------------------------------------------------------------------------------------------------------


def _as_points(x: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: must be a numeric array of shape (T, J, 3) ({e})") from None
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name}: must have shape (T, J, 3), got {a.shape}")
    return a


def _prepare(
    pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Checked float64 ``pred``, ``gt`` and the effective ``(T, J)`` mask (``valid`` and finite gt)."""
    p = _as_points(pred, "pred")
    g = _as_points(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"gt: shape {g.shape} does not match pred's {p.shape}")
    mask = np.isfinite(g).all(axis=-1)
    if valid is not None:
        v = np.asarray(valid)
        if v.dtype != np.bool_:
            raise ValueError(f"valid: must be a bool array, got dtype {v.dtype}")
        if v.shape != g.shape[:2]:
            raise ValueError(f"valid: must have shape (T, J) = {g.shape[:2]}, got {v.shape}")
        mask &= v
    return p, g, mask


def _check_align(align: str, root: int | None, joints: int) -> int | None:
    """Check ``align``/``root``; the root index made non-negative (None unless ``align == "root"``)."""
    if align not in _ALIGNS:
        raise ValueError(f"align: must be one of {_ALIGNS}, got {align!r}")
    if align == "root":
        if root is None:
            raise ValueError("root: align='root' needs a root joint index (or use align='mean')")
        if isinstance(root, bool) or not isinstance(root, (int, np.integer)):
            raise ValueError(f"root: must be an int joint index, got {root!r}")
        if not -joints <= int(root) < joints:
            raise ValueError(f"root: index {root} out of range for J={joints} joints")
        return int(root) % joints
    return None


def _masked_mean(values: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Mean of ``values`` ``(T, J)`` over the last axis where ``mask``; NaN where nothing is masked in.

    NaN values at masked-in places propagate (they are a failed prediction, not a missing joint).
    """
    total = np.where(mask, values, 0.0).sum(axis=-1)
    count = mask.sum(axis=-1)
    out = np.full(total.shape, np.nan)
    np.divide(total, count, out=out, where=count > 0)
    return out


def _centroid(x: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``(..., 3)`` mean of the masked-in points of ``x`` ``(..., J, 3)``; NaN where none are."""
    total = np.where(mask[..., None], x, 0.0).sum(axis=-2)
    count = mask.sum(axis=-1)[..., None]
    out = np.full(total.shape, np.nan)
    np.divide(total, count, out=out, where=count > 0)
    return out


def _aligned(
    p: NDArray[np.float64],
    g: NDArray[np.float64],
    mask: NDArray[np.bool_],
    align: str,
    root: int | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``pred`` and ``gt`` translated per frame as ``align`` says (frames that cannot be become NaN)."""
    if align == "none":
        return p, g
    if align == "root":
        assert root is not None
        r = int(root)
        root_ok = mask[:, r]
        pr = np.where(root_ok[:, None], p[:, r], np.nan)
        gr = np.where(root_ok[:, None], g[:, r], np.nan)
        return p - pr[:, None], g - gr[:, None]
    return p - _centroid(p, mask)[:, None], g - _centroid(g, mask)[:, None]


# ---------------------------------------------------------------------------------------------------------
# Position errors
# ---------------------------------------------------------------------------------------------------------


def mpjpe(
    pred: ArrayLike,
    gt: ArrayLike,
    valid: ArrayLike | None = None,
    align: Align = "root",
    root: int | None = 0,
) -> NDArray[np.float64]:
    """Mean per-joint position error of each frame.

    Args:
        pred: ``(T, J, 3)`` predicted joints, metres.
        gt: ``(T, J, 3)`` ground-truth joints, metres; NaN marks a missing joint.
        valid: ``(T, J)`` bool, optional extra mask of ground-truth joints to use.
        align: how each frame is translated before comparing (no rotation, no scale):

            * ``"root"``: subtract joint ``root`` from pred and from gt. The root itself then has zero
              error and still counts in the mean (the Human3.6M convention). A frame whose root is
              invalid gives NaN.
            * ``"mean"``: subtract the centroid of the frame's valid joints (the same joints for pred and
              gt); use this when the joint set has no root (e.g. limbs only).
            * ``"none"``: compare as given (absolute camera-frame error).
        root: root joint index, used only by ``align="root"`` (std17's pelvis is 0).

    Returns:
        ``(T,)`` metres: each frame's mean Euclidean error over its valid joints; NaN for frames with
        no valid joint (or, for ``"root"``, an invalid root).

    Raises:
        ValueError: bad shapes, ``valid`` not bool ``(T, J)``, unknown ``align``, bad ``root``.
    """
    p, g, mask = _prepare(pred, gt, valid)
    r = _check_align(align, root, p.shape[1])
    pa, ga = _aligned(p, g, mask, align, r)
    return _masked_mean(np.linalg.norm(pa - ga, axis=-1), mask)


def _similarity_align(
    p: NDArray[np.float64], g: NDArray[np.float64], mask: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """``pred`` mapped per frame by the similarity ``s R x + t`` that best fits it to ``gt`` (Umeyama).

    The fit minimises the sum of squared distances over each frame's masked-in joints, with ``R`` a
    proper rotation (det +1) and ``s >= 0``. Inputs at masked-out joints are ignored (may be NaN).
    """
    w = mask.astype(np.float64)[..., None]  # (T, J, 1)
    x = np.where(mask[..., None], p, 0.0)
    y = np.where(mask[..., None], g, 0.0)
    n = np.maximum(mask.sum(axis=1), 1).astype(np.float64)  # (T,)
    mu_x = x.sum(axis=1) / n[:, None]
    mu_y = y.sum(axis=1) / n[:, None]
    xc = (x - mu_x[:, None]) * w
    yc = (y - mu_y[:, None]) * w
    cov = np.einsum("tji,tjk->tik", yc, xc) / n[:, None, None]  # (T, 3, 3) = E[(y-mu_y)(x-mu_x)^T]
    u, sv, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    d = np.where(d == 0, 1.0, d)
    signs = np.stack([np.ones_like(d), np.ones_like(d), d], axis=-1)  # (T, 3)
    rot = np.einsum("tij,tj,tjk->tik", u, signs, vt)
    var_x = (xc**2).sum(axis=(1, 2)) / n
    trace = (sv * signs).sum(axis=-1)
    scale = np.zeros_like(var_x)
    np.divide(trace, var_x, out=scale, where=var_x > 0)
    return scale[:, None, None] * np.einsum("tik,tjk->tji", rot, p - mu_x[:, None]) + mu_y[:, None]


def pa_mpjpe(pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None) -> NDArray[np.float64]:
    """Mean per-joint position error of each frame after Procrustes alignment with scale.

    Each frame's prediction is mapped by the similarity transform ``s R x + t`` (``R`` a proper
    rotation, ``s >= 0``) that minimises the *sum of squared* joint distances to the ground truth over
    that frame's valid joints (Umeyama 1991: SVD of the cross-covariance, with the last singular
    direction flipped when ``det(U) det(V) < 0`` so that a reflection is never used). The reported error
    is then the mean Euclidean distance over the same joints, as in HMR-style papers. A mirrored
    prediction is therefore still penalised.

    Args:
        pred: ``(T, J, 3)`` predicted joints, metres.
        gt: ``(T, J, 3)`` ground-truth joints, metres; NaN marks a missing joint.
        valid: ``(T, J)`` bool, optional extra mask of ground-truth joints to use.

    Returns:
        ``(T,)`` metres; NaN for frames with no valid joint or a non-finite prediction at a valid joint.
        A frame with one valid joint gives 0 (translation alone fits it).

    Raises:
        ValueError: bad shapes or ``valid``.
    """
    p, g, mask = _prepare(pred, gt, valid)
    bad = (mask & ~np.isfinite(p).all(axis=-1)).any(axis=1)
    p_safe = np.where(bad[:, None, None], 0.0, p)
    aligned = _similarity_align(p_safe, g, mask)
    err = _masked_mean(np.linalg.norm(aligned - g, axis=-1), mask)
    err[bad] = np.nan
    return err


# ---------------------------------------------------------------------------------------------------------
# Temporal error
# ---------------------------------------------------------------------------------------------------------


def acceleration_error(
    pred: ArrayLike,
    gt: ArrayLike,
    valid: ArrayLike | None = None,
    align: Align = "root",
    root: int | None = 0,
) -> NDArray[np.float64]:
    """Mean per-joint error of the acceleration, by second differences, for each interior frame.

    The acceleration at frame ``t`` (``1 <= t <= T-2``) is ``x[t-1] - 2 x[t] + x[t+1]``, in
    **metres per frame²** (no fps involved; multiply by ``fps**2`` for m/s²). The error of a frame is
    the mean over joints of ``||a_pred - a_gt||``. Positions are first translated as in :func:`mpjpe`
    (``align``, ``root``), so global drift of the whole body is not counted under ``"root"`` or
    ``"mean"``. A joint counts at ``t`` only if it is valid in all three frames ``t-1, t, t+1``; for
    ``"mean"`` the centroid of each of the three frames uses that same joint set (so a joint dropping
    out does not fake a jump), for ``"root"`` the root must be valid in all three.

    Args:
        pred: ``(T, J, 3)`` predicted joints, metres, consecutive frames.
        gt: ``(T, J, 3)`` ground-truth joints, metres; NaN marks a missing joint.
        valid: ``(T, J)`` bool, optional extra mask of ground-truth joints to use.
        align: ``"root"``, ``"mean"`` or ``"none"``, as in :func:`mpjpe`.
        root: root joint index for ``align="root"``.

    Returns:
        ``(T-2,)`` metres/frame²; entry ``i`` belongs to frame ``i+1``. Empty when ``T < 3``; NaN for
        frames with no joint valid in all three frames.

    Raises:
        ValueError: bad shapes, ``valid``, ``align`` or ``root``.
    """
    p, g, mask = _prepare(pred, gt, valid)
    t, j = p.shape[:2]
    r = _check_align(align, root, j)
    if t < 3:
        return np.zeros(0)
    m = mask[:-2] & mask[1:-1] & mask[2:]  # (T-2, J)

    def second_difference(x: NDArray[np.float64]) -> NDArray[np.float64]:
        frames = (x[:-2], x[1:-1], x[2:])
        if align == "none":
            shifted = frames
        elif align == "root":
            assert r is not None
            root_ok = m[:, r][:, None, None]
            shifted = tuple(f - np.where(root_ok, f[:, r : r + 1], np.nan) for f in frames)
        else:
            shifted = tuple(f - _centroid(f, m)[:, None] for f in frames)
        return shifted[0] - 2.0 * shifted[1] + shifted[2]

    return _masked_mean(np.linalg.norm(second_difference(p) - second_difference(g), axis=-1), m)


# ---------------------------------------------------------------------------------------------------------
# Ordinal depth
# ---------------------------------------------------------------------------------------------------------


class OrdinalCounts(NamedTuple):
    """Joint pairs seen by :func:`ordinal_depth_counts`, pooled over all frames.

    Attributes:
        correct: compared pairs whose predicted depth order matches the ground truth.
        compared: pairs of valid joints whose ground-truth depth gap is at least ``ambiguous``.
        ambiguous: pairs of valid joints left out because their ground-truth gap is below it.
    """

    correct: int
    compared: int
    ambiguous: int

    @property
    def accuracy(self) -> float:
        """``correct / compared`` in [0, 1]; NaN if nothing was compared."""
        return self.correct / self.compared if self.compared else math.nan


def ordinal_depth_counts(
    pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None, ambiguous: float = 0.1
) -> OrdinalCounts:
    """Count the joint pairs whose front/behind order (camera z) the prediction gets right.

    For every frame and every unordered pair ``(i, k)`` of valid joints, the ground-truth gap is
    ``dz = gt_z[i] - gt_z[k]`` (z forward, so smaller z is in front). Pairs with ``|dz| < ambiguous``
    (and exact ties) are *ambiguous* and ignored, as the paper (Arnab et al. 2019, §5.4.3, after
    Pavlakos et al. 2018) ignores pairs its annotators labelled "ambiguous". A compared pair is correct
    when ``sign(pred_z[i] - pred_z[k]) == sign(dz)``; a predicted tie is wrong (no order was given).

    Threshold: the paper's labels come from people, who cannot tell the order of two joints at nearly
    the same depth; here the labels come from 3D ground truth, so "ambiguous" needs a depth tolerance.
    The default 0.1 m is about a limb's thickness, so joints closer in depth than that (such as two
    hips of a person facing the camera) are ones a human annotator would plausibly call ambiguous, and
    ground-truth noise of a centimetre or two cannot decide a pair. Pass 0 to compare every non-tied
    pair.

    The order is invariant to translating or positively scaling the prediction but not to rotating it,
    so ``pred`` is used as given in the camera frame (no alignment).

    Args:
        pred: ``(T, J, 3)`` predicted joints, camera frame, metres.
        gt: ``(T, J, 3)`` ground-truth joints, camera frame, metres; NaN marks a missing joint.
        valid: ``(T, J)`` bool, optional extra mask of ground-truth joints to use.
        ambiguous: depth gap in metres below which a ground-truth pair is ignored; finite and ``>= 0``.

    Returns:
        :class:`OrdinalCounts` pooled over all frames and pairs. A non-finite predicted depth makes its
        pairs wrong.

    Raises:
        ValueError: bad shapes or ``valid``, or a negative or non-finite ``ambiguous``.
    """
    p, g, mask = _prepare(pred, gt, valid)
    amb = float(ambiguous)
    if not math.isfinite(amb) or amb < 0:
        raise ValueError(f"ambiguous: must be a finite depth gap >= 0 metres, got {ambiguous!r}")
    j = p.shape[1]
    i_idx, k_idx = np.triu_indices(j, k=1)
    both = mask[:, i_idx] & mask[:, k_idx]  # (T, P)
    gz = np.where(mask, g[..., 2], 0.0)
    dz_gt = gz[:, i_idx] - gz[:, k_idx]
    dz_pred = p[:, i_idx, 2] - p[:, k_idx, 2]
    clear = both & (np.abs(dz_gt) >= amb) & (dz_gt != 0)
    with np.errstate(invalid="ignore"):
        right = clear & (np.sign(dz_pred) == np.sign(dz_gt))
    return OrdinalCounts(
        correct=int(right.sum()), compared=int(clear.sum()), ambiguous=int((both & ~clear).sum())
    )


def ordinal_depth_accuracy(
    pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None, ambiguous: float = 0.1
) -> float:
    """Fraction in [0, 1] of non-ambiguous joint pairs ordered correctly in depth; NaN if there are none.

    Pooled over all frames and pairs (not averaged per frame). See :func:`ordinal_depth_counts` for
    the rule, the ``ambiguous`` threshold (metres, default 0.1) and the counts behind the fraction.
    """
    return ordinal_depth_counts(pred, gt, valid, ambiguous).accuracy


# ---------------------------------------------------------------------------------------------------------
# Summaries
# ---------------------------------------------------------------------------------------------------------


def summarise(per_frame: ArrayLike) -> float:
    """Mean of per-frame values ignoring NaN, in their own units; NaN (and no warning) if none is finite.

    Args:
        per_frame: ``(T,)`` values such as :func:`mpjpe` returns.
    """
    a = np.asarray(per_frame, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"per_frame: must have shape (T,), got {a.shape}")
    keep = ~np.isnan(a)
    return float(a[keep].mean()) if keep.any() else math.nan


def proportion_error(pred: ArrayLike, gt: ArrayLike, bones: Sequence[Sequence[tuple[int, int]]]) -> NDArray[np.float64]:
    """How far a body's proportions are from the truth's, independent of its size: each bone's median length
    over the frames, divided by the sum of all bones' medians, as a percentage error against the same for ``gt``.

    Args:
        pred, gt: ``(T, J, 3)`` points (NaN where missing).
        bones: per bone, the joint pairs it averages (e.g. a left and a right upper arm).

    Returns:
        ``(len(bones),)`` percent, ``100 |p_b - g_b| / g_b`` with ``p_b``, ``g_b`` the length shares.
    """
    p, g = _as_points(pred, "pred"), _as_points(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt {g.shape} must have the same shape")
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN bones give NaN, said by the result
        def shares(x: NDArray[np.float64]) -> NDArray[np.float64]:
            lengths = np.array([np.nanmedian(np.mean([np.linalg.norm(x[:, a] - x[:, b], axis=-1) for a, b in pairs], 0))
                                for pairs in bones])  # fmt: skip
            return lengths / lengths.sum()
        ps, gs = shares(p), shares(g)
        return 100 * np.abs(ps - gs) / gs


@dataclass(frozen=True)
class PairedDifference:
    """The mean per-frame difference ``b - a`` of two methods scored on the same frames, with a bootstrap
    confidence interval, in the inputs' units.

    Attributes:
        mean: mean of ``b - a`` over the frames where both are finite.
        low, high: the central ``level`` interval of that mean over bootstrap resamples.
        frames: frames used.
        block: frames per resampled block.
        level: the interval's coverage (e.g. 0.95).
    """

    mean: float
    low: float
    high: float
    frames: int
    block: int
    level: float


def paired_difference(
    a: ArrayLike, b: ArrayLike, block: int = 10, draws: int = 2000, level: float = 0.95, seed: int = 0
) -> PairedDifference:
    """Mean of ``b - a`` per frame and its circular moving-block bootstrap interval.

    Both methods are scored against the same reference on the same frames, so the reference's own noise is
    shared and the per-frame *difference* is what varies; neighbouring frames are correlated, so frames are
    resampled in blocks of ``block`` consecutive ones (wrapping around the end), ``ceil(T / block)`` blocks a
    draw, the first ``T`` frames kept.

    Args:
        a, b: ``(T,)`` per-frame errors (e.g. :func:`pa_mpjpe` of an initialisation and of a fit); NaN frames
            are dropped from both.
        block: frames per block (1: the plain bootstrap).
        draws: bootstrap resamples.
        level: interval coverage in (0, 1).
        seed: resampling seed (the interval is deterministic for a seed).

    Raises:
        ValueError: different shapes, not 1-D, no frame finite in both, or bad ``block``/``draws``/``level``.
    """
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"a and b: must both have shape (T,), got {x.shape} and {y.shape}")
    if not (isinstance(block, (int, np.integer)) and block >= 1) or not (isinstance(draws, (int, np.integer)) and draws >= 1):
        raise ValueError(f"block and draws: must be positive integers, got {block!r} and {draws!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: must be in (0, 1), got {level!r}")
    d = (y - x)[np.isfinite(x) & np.isfinite(y)]
    T = d.shape[0]
    if T == 0:
        raise ValueError("a and b: no frame is finite in both")
    block = int(min(block, T))
    rng = np.random.default_rng(seed)
    n_blocks = -(-T // block)
    starts = rng.integers(0, T, size=(draws, n_blocks))
    index = (starts[..., None] + np.arange(block)).reshape(draws, -1)[:, :T] % T
    means = d[index].mean(1)
    tail = 0.5 * (1.0 - level)
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return PairedDifference(float(d.mean()), float(low), float(high), T, block, float(level))


@dataclass(frozen=True)
class ErrorSummary:
    """A clip's errors, each the mean over the frames where that metric is defined (NaN-free frames).

    Attributes:
        mpjpe_mm: MPJPE in mm (root- or mean-aligned, see :func:`summarise_errors`).
        pa_mpjpe_mm: PA-MPJPE in mm.
        accel_mm: acceleration error in **mm/frame²** (the HMR-style convention; frame-rate dependent).
        ordinal_depth_acc: ordinal-depth accuracy in [0, 1], pooled over frames and pairs.
        frames: number of frames with at least one valid ground-truth joint.
        fps: the clip's frame rate if known, only for :attr:`accel_mm_per_s2`.
    """

    mpjpe_mm: float
    pa_mpjpe_mm: float
    accel_mm: float
    ordinal_depth_acc: float
    frames: int
    fps: float | None = None

    @property
    def accel_mm_per_s2(self) -> float | None:
        """The acceleration error in mm/s² (``accel_mm * fps**2``), or None when fps is unknown."""
        return None if self.fps is None else self.accel_mm * self.fps**2


def summarise_errors(
    pred: ArrayLike,
    gt: ArrayLike,
    valid: ArrayLike | None = None,
    root: int | None = None,
    fps: float | None = None,
    ambiguous: float = 0.1,
) -> ErrorSummary:
    """All metrics of one clip, averaged over frames (ignoring NaN frames), in mm.

    Args:
        pred: ``(T, J, 3)`` predicted joints, camera frame, metres.
        gt: ``(T, J, 3)`` ground-truth joints, camera frame, metres; NaN marks a missing joint.
        valid: ``(T, J)`` bool, optional extra mask of ground-truth joints to use.
        root: root joint index for MPJPE and acceleration alignment (``align="root"``); None aligns the
            centroids of the valid joints instead (``align="mean"``), for joint sets without a root.
        fps: frame rate, if known. It does **not** change ``accel_mm``, which stays in mm/frame² as
            in HMR-style papers; it is stored so that :attr:`ErrorSummary.accel_mm_per_s2` can convert.
        ambiguous: ordinal-depth threshold in metres (see :func:`ordinal_depth_counts`).

    Returns:
        :class:`ErrorSummary`. ``accel_mm`` is NaN for clips shorter than 3 frames.

    Raises:
        ValueError: bad shapes, ``valid``, ``root``, ``ambiguous`` or a non-positive ``fps``.
    """
    if fps is not None:
        f = float(fps)
        if not math.isfinite(f) or f <= 0:
            raise ValueError(f"fps: must be a finite frame rate > 0, got {fps!r}")
        fps = f
    p, g, mask = _prepare(pred, gt, valid)
    align: Align = "mean" if root is None else "root"
    v = mask  # already combines valid and finite gt
    return ErrorSummary(
        mpjpe_mm=1000.0 * summarise(mpjpe(p, g, v, align=align, root=root)),
        pa_mpjpe_mm=1000.0 * summarise(pa_mpjpe(p, g, v)),
        accel_mm=1000.0 * summarise(acceleration_error(p, g, v, align=align, root=root)),
        ordinal_depth_acc=ordinal_depth_accuracy(p, g, v, ambiguous=ambiguous),
        frames=int(mask.any(axis=1).sum()),
        fps=fps,
    )
