"""Reading a built dataset: the paper's Table 3 counts, the E_norm histogram, one stored clip in the report."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from bundlebody.dataset import store
from bundlebody.errors import BundleBodyError

if TYPE_CHECKING:  # pragma: no cover
    from bundlebody.body.model import BodyModel


def _clips(dataset: Path):
    import pyarrow.parquet as pq

    store.read_summary(dataset)
    return pq.read_table(Path(dataset) / "clips.parquet").to_pylist()


def table3(dataset: Path) -> str:
    """The paper's Table 3 analogue as text: videos, selected videos, frames in selected tracks, inlier frames,
    and the clip rows by reason (failures with their messages)."""
    summary = store.read_summary(dataset)
    counts = summary["counts"]
    rule = summary["selection"]
    lines = [
        f"dataset {dataset} (schema {summary['schema_version']}, E_norm <= {rule['enorm_threshold']}, "
        f"at most {rule['max_people']} people, tracks of >= {rule['min_track_frames']} frames)",
        f"  videos (clips)                  {counts['videos']:>10}",
        f"  videos failed                   {counts['videos_failed']:>10}",
        f"  tracks fitted                   {counts['tracks']:>10}",
        f"  selected tracks                 {counts['selected_tracks']:>10}",
        f"  selected videos                 {counts['selected_videos']:>10}",
        f"  frames in selected tracks       {counts['frames_in_selected_tracks']:>10}",
        f"  BA inlier frames (training)     {counts['inlier_frames']:>10}",
        "  rows by reason: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["rows_by_reason"].items())),
    ]
    for message, count in sorted(summary["failures"].items(), key=lambda kv: -kv[1])[:20]:
        lines.append(f"  failed x{count}: {message}")
    return "\n".join(lines)


def enorm_histogram(dataset: Path, out: Path) -> Path:
    """A PNG histogram of the tracks' E_norm (log axis), selected and rejected apart, the threshold marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bundlebody.io.atomic import atomic_write_bytes

    clips = _clips(dataset)
    threshold = store.read_summary(dataset)["selection"]["enorm_threshold"]
    tracks = [r for r in clips if r["track_id"] >= 0 and r["E_norm"] is not None and np.isfinite(r["E_norm"])]
    values = np.array([r["E_norm"] for r in tracks], dtype=float)
    chosen = np.array([bool(r["selected"]) for r in tracks], dtype=bool)
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=110)
    if len(values):
        positive = np.clip(values, 1e-3, None)
        bins = np.geomspace(positive.min(), max(positive.max(), positive.min() * 1.01), 30)
        ax.hist([positive[chosen], positive[~chosen]], bins=bins, stacked=True, label=["selected", "rejected"], color=["#2a7", "#c55"])
        ax.set_xscale("log")
    if threshold is not None:
        ax.axvline(threshold, color="k", linestyle="--", label=f"threshold {threshold:g}")
    ax.set_xlabel("E_norm (energy per metre of 3D keypoint motion)")
    ax.set_ylabel("tracks")
    ax.set_title(f"{len(values)} tracks, {int(chosen.sum())} selected")
    ax.legend(fontsize=8)
    fig.tight_layout()
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return atomic_write_bytes(out, buffer.getvalue())


def show_clip(dataset: Path, video_id: str, out: Path | None = None) -> Path:
    """Write the HTML report of one stored clip (every track's fits file); returns the page's path."""
    from bundlebody.viz.report import write_report

    clips = _clips(dataset)
    rows = [r for r in clips if r["video_id"] == video_id]
    if not rows:
        known = ", ".join(sorted({r["video_id"] for r in clips})[:10])
        raise BundleBodyError(f"no clip {video_id!r} in this dataset (e.g. {known})", where=str(dataset))
    folder = store.results_dir(dataset) / f"{video_id}__{rows[0]['settings_hash']}"
    fits = sorted(folder.glob("tracks/*/fits.npz"))
    if not fits:
        reason, message = rows[0]["reason"], rows[0]["message"]
        raise BundleBodyError(f"clip {video_id!r} has no fitted track ({reason}{': ' + message if message else ''})", where=str(dataset))
    page = out or Path(dataset) / "show" / f"{video_id}.html"
    return write_report(fits, page, title=f"{video_id} ({rows[0]['source']})").path


def show_overlay(dataset: Path, video_id: str, out: Path | None = None, body: Callable[[], BodyModel] | None = None) -> Path | None:
    """The clip's overlay video: the one stored with ``--overlay``, else rendered now from the stored fits when
    the source video is readable (``DATASET/show/<video_id>.mp4``; the fitted meshes when ``body()``, called only
    then, gives the body model they were fitted with, else their skeletons); None for keypoint inputs or an
    unreadable video."""
    from bundlebody.io.fits import read_fits

    rows = [r for r in _clips(dataset) if r["video_id"] == video_id]
    if not rows or rows[0]["kind"] != "video":
        return None
    folder = store.results_dir(dataset) / f"{video_id}__{rows[0]['settings_hash']}"
    if (folder / "overlay.mp4").is_file():
        return folder / "overlay.mp4"
    source = Path(rows[0]["source"])
    fits = [read_fits(p) for p in sorted(folder.glob("tracks/*/fits.npz"))]
    if not fits or not source.is_file():
        return None
    from bundlebody.video.decode import probe
    from bundlebody.viz.mesh import TrackBody
    from bundlebody.viz.overlay import render_overlay

    try:
        probe(source)  # an unreadable video: nothing to draw on, so no body model to load
    except BundleBodyError:
        return None
    model = body() if body is not None else None
    same_body = model is not None and all(str(f["body_model"]) == model.name for f in fits)
    bodies = [TrackBody.from_arrays(f) for f in fits] if same_body else None
    target = out or Path(dataset) / "show" / f"{video_id}.mp4"
    fps = rows[0]["fps"] if rows[0]["fps"] == rows[0]["fps"] else 30.0
    try:
        render_overlay(source, target, target.with_suffix(".png"), [f["keypoints2d"] for f in fits],
                       [np.asarray(f["observed"], bool) for f in fits], fps=fps, first_frames=[int(f["first_frame"]) for f in fits],
                       frames=int(rows[0]["clip_stop"]), body=model if same_body else None, bodies=bodies)  # fmt: skip
    except BundleBodyError:
        return None
    return target


__all__ = ["enorm_histogram", "show_clip", "show_overlay", "table3"]
