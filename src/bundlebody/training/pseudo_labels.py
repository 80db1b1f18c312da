"""Pseudo-labels for the lifter from the data engine's datasets, and the Procrustes-aligned keypoint loss.

The paper's weak supervision (Arnab et al. 2019, section 5 and Table 4): the per-frame network is
retrained on the bundle-adjusted fits of unlabelled video, with the *real* detections as input and the
fits' 3D keypoints as target, using only Procrustes-aligned 3D losses (no absolute 3D, no joint angles)
plus the 2D reprojection.

``read_pseudo_labels(DATASET)`` reads ``DATASET/frames/part-*.parquet`` (``bundlebody.dataset.schema``):

* default: the **selected** tracks' (``clips.parquet`` ``selected``) **inlier** frames;
* ``selection=False``: every stored, observed frame of every stored track -- only meaningful for a
  dataset built with ``--keep-rejected`` (otherwise only selected tracks are stored, and this refuses).

Each row gives ``keypoints_2d`` (17 x [x, y, conf] px: the detection, the network's input),
``keypoints_3d`` (17 x 3 m, camera axes, root-centred: the target) and the fit's ``shape``.
``fraction`` keeps a seeded random subset of those frames (the paper's 300K vs 3M).

``pa_keypoint_loss(pred, target)``: per sample, the mean Euclidean joint distance after the similarity
transform (rotation, scale, translation; Umeyama, never a reflection) that best maps the prediction onto
the target -- the same number as ``bundlebody.eval.metrics.pa_mpjpe``. The alignment is solved without
gradient (at the least-squares optimum the derivative of the aligned error with respect to the
transform is zero for a squared loss, and about zero for this one), so the gradient is always finite,
even for degenerate poses where the SVD's own derivative is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from bundlebody.errors import BundleBodyError


@dataclass
class PseudoLabels:
    """Frames to train on (all arrays share their first axis N).

    Attributes:
        keypoints_2d: ``(N, 17, 3)`` detections ``[x, y, conf]`` px (float32).
        keypoints_3d: ``(N, 17, 3)`` targets, camera axes, m (float32; any centring: the PA loss ignores it).
        shape: ``(N, S)`` the fitted clip shape (float32).
        track: ``(N,)`` int64 index into ``tracks`` (the (dataset, video_id, track_id) of each frame).
        tracks: list of ``(dataset, video_id, track_id)``.
        counts: one dict per dataset read: ``dataset``, ``selection``, ``tracks`` (rows of clips.parquet with
            a track), ``selected_tracks``, ``tracks_used``, ``stored_frames``, ``candidate_frames``,
            ``frames_used``, ``fraction``.
    """

    keypoints_2d: np.ndarray
    keypoints_3d: np.ndarray
    shape: np.ndarray
    track: np.ndarray
    tracks: list[tuple[str, str, int]] = field(default_factory=list)
    counts: list[dict] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.keypoints_2d.shape[0])

    def subset(self, idx: np.ndarray) -> "PseudoLabels":
        return PseudoLabels(self.keypoints_2d[idx], self.keypoints_3d[idx], self.shape[idx], self.track[idx], self.tracks, self.counts)

    def describe(self) -> str:
        """One line per dataset (what the provenance text says)."""
        lines = []
        for c in self.counts:
            rule = "selected tracks' inlier frames" if c["selection"] else "every stored observed frame (no selection)"
            lines.append(
                f"{c['dataset']}: {c['tracks']} tracks, {c['selected_tracks']} selected; {rule}: {c['candidate_frames']} frames "
                f"of {c['tracks_used']} tracks ({c['stored_frames']} stored); used {c['frames_used']} (fraction {c['fraction']:g})"
            )
        return "\n".join(lines)


def _list_column(table, name: str, width: int) -> np.ndarray:
    col = table.column(name).combine_chunks()
    flat = col.flatten().to_numpy(zero_copy_only=False)
    return np.asarray(flat, dtype=np.float32).reshape(len(col), width)


def _read_table(path: Path, columns: list[str]):
    """``columns`` of the Parquet file ``path``; a file that is not Parquet, or lacks a column, is a
    BundleBodyError naming it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError, KeyError) as error:
        raise BundleBodyError(f"not a readable dataset table ({type(error).__name__}: {str(error)[:160]})", where=str(path)) from None


def read_pseudo_labels(
    datasets: Sequence[Path] | Path,
    selection: bool = True,
    fraction: float = 1.0,
    seed: int = 0,
) -> PseudoLabels:
    """The training frames of one or more compiled datasets (see the module docstring).

    Raises:
        BundleBodyError: not a compiled dataset, ``selection=False`` on a dataset stored without
        ``--keep-rejected``, a fraction outside (0, 1], or no frame left.
    """
    from bundlebody.dataset.store import read_summary

    if not 0.0 < fraction <= 1.0:
        raise BundleBodyError(f"must be in (0, 1], got {fraction}", where="--pseudo-fraction")
    if isinstance(datasets, (str, Path)):
        datasets = [datasets]
    rng = np.random.default_rng(seed)
    parts: dict[str, list[np.ndarray]] = {"k2": [], "k3": [], "shape": [], "track": []}
    tracks: list[tuple[str, str, int]] = []
    counts: list[dict] = []
    for dataset in map(Path, datasets):
        summary = read_summary(dataset)
        clips = _read_table(dataset / "clips.parquet", ["video_id", "track_id", "selected"]).to_pylist()
        rows = [r for r in clips if r["track_id"] >= 0]
        selected = {(r["video_id"], r["track_id"]) for r in rows if r["selected"]}
        kept_all = bool(summary.get("selection", {}).get("keep_rejected", summary.get("settings", {}).get("keep_rejected", False)))
        if not selection and not kept_all and len(selected) < len(rows):
            raise BundleBodyError(
                "--no-selection needs every track's frames, but this dataset stores only the selected tracks; "
                "build it with `bundlebody dataset build ... --keep-rejected`",
                where=str(dataset),
            )
        shards = sorted((dataset / "frames").glob("part-*.parquet"))
        stored = 0
        candidates: list[tuple] = []
        for shard in shards:
            t = _read_table(shard, ["video_id", "track_id", "observed", "inlier", "keypoints_2d", "keypoints_3d", "shape"])
            if t.num_rows == 0:
                continue
            stored += t.num_rows
            vid = t.column("video_id").to_pylist()
            tid = t.column("track_id").to_numpy()
            observed = t.column("observed").to_numpy(zero_copy_only=False)
            inlier = t.column("inlier").to_numpy(zero_copy_only=False)
            if selection:
                keep = inlier & np.array([(v, int(k)) in selected for v, k in zip(vid, tid)], dtype=bool)
            else:
                keep = observed.copy()
            width = len(t.column("shape")[0])
            k2 = _list_column(t, "keypoints_2d", 51).reshape(-1, 17, 3)
            k3 = _list_column(t, "keypoints_3d", 51).reshape(-1, 17, 3)
            sh = _list_column(t, "shape", width)
            finite = np.isfinite(k3).all((1, 2)) & np.isfinite(k2).all((1, 2)) & (k2[..., 2] > 0).any(1)
            keep &= finite
            idx = np.flatnonzero(keep)
            candidates.append((k2[idx], k3[idx], sh[idx], [(vid[i], int(tid[i])) for i in idx]))
        n = sum(len(c[0]) for c in candidates)
        take = n if fraction >= 1.0 else int(round(fraction * n))
        chosen = np.sort(rng.choice(n, size=take, replace=False)) if take < n else np.arange(n)
        if n:
            k2 = np.concatenate([c[0] for c in candidates])[chosen]
            k3 = np.concatenate([c[1] for c in candidates])[chosen]
            sh = np.concatenate([c[2] for c in candidates])[chosen]
            keys = [key for c in candidates for key in c[3]]
            keys = [keys[i] for i in chosen]
            index: dict[tuple[str, int], int] = {}
            track = np.empty(len(keys), np.int64)
            for i, key in enumerate(keys):
                if key not in index:
                    index[key] = len(tracks)
                    tracks.append((str(dataset), key[0], key[1]))
                track[i] = index[key]
            parts["k2"].append(k2)
            parts["k3"].append(k3)
            parts["shape"].append(sh)
            parts["track"].append(track)
            used_tracks = len(index)
        else:
            used_tracks = 0
        counts.append({
            "dataset": str(dataset), "selection": bool(selection), "tracks": len(rows), "selected_tracks": len(selected),
            "tracks_used": used_tracks, "stored_frames": stored, "candidate_frames": n, "frames_used": int(take), "fraction": float(fraction),
        })  # fmt: skip
    if not parts["k2"] or sum(len(a) for a in parts["k2"]) == 0:
        raise BundleBodyError("no pseudo-labelled frame to train on (no selected inlier frame)", where=", ".join(map(str, datasets)))
    return PseudoLabels(
        np.concatenate(parts["k2"]).astype(np.float32), np.concatenate(parts["k3"]).astype(np.float32),
        np.concatenate(parts["shape"]).astype(np.float32), np.concatenate(parts["track"]), tracks, counts,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------- the loss
def similarity_align(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """``pred (N, J, 3)`` mapped by each sample's least-squares similarity transform onto ``target``
    (over the joints with ``weight > 0``; Umeyama with the reflection fix). The transform is solved
    without gradient; the result is differentiable in ``pred`` through ``s R pred + t``."""
    w = torch.ones(pred.shape[:2], dtype=pred.dtype, device=pred.device) if weight is None else weight.to(pred.dtype)
    with torch.no_grad():
        p, q = pred.detach().to(torch.float64), target.detach().to(torch.float64)
        ww = w.detach().to(torch.float64)
        tot = ww.sum(1, keepdim=True).clamp_min(1e-12)[..., None]
        mp = (ww[..., None] * p).sum(1, keepdim=True) / tot
        mq = (ww[..., None] * q).sum(1, keepdim=True) / tot
        pc, qc = p - mp, q - mq
        cov = torch.einsum("nj,nja,njb->nab", ww, qc, pc) / tot  # target x pred
        U, S, Vh = torch.linalg.svd(cov)
        d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
        d = torch.where(d == 0, torch.ones_like(d), d)
        D = torch.ones_like(S)
        D[:, -1] = d
        R = U @ torch.diag_embed(D) @ Vh  # maps centred pred onto centred target
        var = (ww * pc.pow(2).sum(-1)).sum(1) / tot[:, 0, 0]
        s = (S * D).sum(1) / var.clamp_min(1e-12)
        R, s, mp, mq = R.to(pred.dtype), s.to(pred.dtype), mp.to(pred.dtype), mq.to(pred.dtype)
    return s[:, None, None] * torch.einsum("nab,njb->nja", R, pred - mp) + mq


def pa_keypoint_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Per-sample PA-MPJPE ``(N,)`` (m): the mean Euclidean distance over joints with ``weight > 0`` after
    :func:`similarity_align`. Equals ``bundlebody.eval.metrics.pa_mpjpe`` on the same joints."""
    aligned = similarity_align(pred, target, weight)
    dist = (aligned - target).pow(2).sum(-1).clamp_min(1e-12).sqrt()
    w = torch.ones_like(dist) if weight is None else (weight > 0).to(dist.dtype)
    return (dist * w).sum(1) / w.sum(1).clamp_min(1.0)


__all__ = ["PseudoLabels", "pa_keypoint_loss", "read_pseudo_labels", "similarity_align"]
