"""``bundlebody report``: one self-contained HTML file describing one fit or a folder of fits.

No external resources: the plots are PNGs drawn by matplotlib (Agg, no display, no pyplot state) and
embedded as base64 ``data:`` URLs, the style sheet is inline. For a folder, every ``fits.npz`` found
under it (recursively, hidden folders skipped) gets a section, after an index table.

Each section holds, from the fits file (``bundlebody.io.fits``) and the ``summary.json`` beside it if any:

* the facts: frames, frame rate, body model, solver, preset, image size, ``E_norm`` (eq. 9: the total
  energy over the length of the 3D keypoint trajectory), the per-term energy totals, the solve summary;
* **per-frame energy terms**: every ``energy_<term>`` array (E_R, E_I, E_J, E_T3d, E_T2d, E_Tcam) and
  their total, one small plot each;
* **inlier frames**: the robust variant (paper §4) truncates a frame's unweighted reprojection error
  ``e_R`` at ``tau_R`` and stores ``E_R = lambda_R min(e_R, tau_R)``; a frame with a detection is an inlier
  when ``e_R < tau_R`` (:func:`bundlebody.dataset.selection.inlier_mask`, the one rule: outliers sit at the
  cap). A video track fitted without ``tau_R`` shows the same test applied to its result, from its summary; other fits
  whose settings have no ``tau_R`` (the default h36m preset) have no inlier test: the report says so and
  shows ``e_R`` alone;
* **reprojection error** in pixels per frame (mean over the detections with confidence > 0) and the
  **keypoint confidence** ``observed2d[..., 2]`` over time (a frames x keypoints map and its mean);
* **overlay frames**: a few frames (first, thirds, last, and the worst ``E_R``) drawn as 2D skeletons on
  a blank canvas of the image size, the observed detections against the fitted ``keypoints2d`` (the report
  does not decode the video; ``overlay.mp4`` of ``fit VIDEO`` draws on it).

Frames are numbered as in the source video: a video track is fitted over its own span (``first_frame``
on); its gap frames (``observed`` False: no detection, the pose only bridges them) are shaded grey in the
plots and drawn dashed in the overlay frames, and "frames" counts the frames with a detection.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from bundlebody._version import __version__
from bundlebody.dataset.selection import inlier_mask
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import atomic_write_text
from bundlebody.io.fits import read_fits

TERM_ORDER = ("E_R", "E_I", "E_J", "E_T3d", "E_T2d", "E_Tcam")
TERM_MEANING = {
    "E_R": "reprojection",
    "E_I": "stay near the initialisation",
    "E_J": "joint-angle prior (GMM)",
    "E_T3d": "temporal: 3D keypoints",
    "E_T2d": "temporal: 2D projections",
    "E_Tcam": "temporal: camera",
}
FIT_COLOR = "#d9534f"
OBSERVED_COLOR = "#222222"
MAX_OVERLAYS = 5


@dataclass
class ReportResult:
    """What ``write_report`` wrote: the file, the fits it covers, and what to tell the user."""

    path: Path
    fits: list[Path]
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------ finding the fits


def find_fits(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """The fits files of ``paths``: files as given, folders searched recursively for ``fits.npz``."""
    if not paths:
        raise BundleBodyError("no fits file or folder given", where="FITS_OR_FOLDER")
    found: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            inside = sorted(
                p for p in path.rglob("fits.npz")
                if p.is_file() and not any(part.startswith(".") for part in p.relative_to(path).parts[:-1])
            )  # fmt: skip
            if not inside:
                raise BundleBodyError("no fits.npz found in this folder or below it", where=str(path))
            found.extend(inside)
        elif path.exists():
            found.append(path)
        else:
            raise BundleBodyError("fits file or folder not found", where=str(path))
    return found


# ------------------------------------------------------------------------------------------------- figures


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=90, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def energy_figure(frames: np.ndarray, terms: dict[str, np.ndarray], total: np.ndarray | None) -> str:
    series = list(terms.items()) + ([("total", total)] if total is not None else [])
    cols = 2
    rows = max(1, math.ceil(len(series) / cols))
    fig = _figure(10, 1.9 * rows + 0.3)
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False).reshape(-1)
    for ax, (name, values) in zip(axes, series):
        ax.plot(frames, values, lw=1.2, color="#2f7fc1" if name != "total" else "#222")
        meaning = TERM_MEANING.get(name, "sum of the terms" if name == "total" else "")
        ax.set_title(f"{name}{' (' + meaning + ')' if meaning else ''}: sum {np.sum(values):.4g}", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[len(series):]:
        ax.set_visible(False)
    for ax in axes[-cols:]:
        ax.set_xlabel("frame", fontsize=8)
    return _png(fig)


def _shade_gaps(ax, frames, seen) -> None:
    if seen is None:
        return
    for f in frames[~seen]:
        ax.axvspan(f - 0.5, f + 0.5, color="#888", alpha=0.15, lw=0)


def reprojection_figure(frames, e_r, tau_r, inlier, error_px, seen=None) -> str:
    fig = _figure(10, 2.6)
    left, right = fig.subplots(1, 2)
    _shade_gaps(right, frames, seen)
    if e_r is not None:
        left.plot(frames, e_r, lw=1.2, color="#2f7fc1", label="e_R = E_R / lambda_R")
        if tau_r is not None:
            left.axhline(tau_r, color=FIT_COLOR, lw=1, ls="--", label=f"tau_R = {tau_r:g}")
            for f in frames[~inlier]:
                left.axvspan(f - 0.5, f + 0.5, color=FIT_COLOR, alpha=0.18, lw=0)
        left.set_title("unweighted reprojection error per frame" + (" (shaded: outliers)" if tau_r is not None else ""), fontsize=9)
        left.legend(fontsize=8, loc="upper right")
    else:
        left.text(0.5, 0.5, "lambda_R unknown or 0:\nno unweighted e_R", ha="center", va="center", transform=left.transAxes)
    right.plot(frames, error_px, lw=1.2, color="#3a9a4a")
    right.set_title("mean 2D distance, fitted to observed keypoints (px)" + (" (grey: no detection)" if seen is not None and not seen.all() else ""), fontsize=9)
    for ax in (left, right):
        ax.set_xlabel("frame", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    return _png(fig)


def confidence_figure(frames: np.ndarray, confidence: np.ndarray, names: Sequence[str]) -> str:
    fig = _figure(10, 4.4)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1])
    extent = (frames[0] - 0.5, frames[-1] + 0.5, len(names) - 0.5, -0.5)
    image = top.imshow(confidence.T, aspect="auto", interpolation="nearest", cmap="viridis", vmin=0, vmax=1, extent=extent)
    top.set_yticks(range(len(names)), labels=list(names), fontsize=7)
    top.set_title("keypoint confidence observed2d[..., 2] (0: missing)", fontsize=9)
    fig.colorbar(image, ax=top, fraction=0.03, pad=0.01)
    bottom.plot(frames, confidence.mean(1), lw=1.2, color="#222", label="mean")
    bottom.plot(frames, (confidence > 0).mean(1), lw=1, color="#8a5cc2", label="fraction detected")
    bottom.set_ylim(-0.02, 1.02)
    bottom.set_xlabel("frame", fontsize=8)
    bottom.legend(fontsize=7, loc="lower right", ncol=2)
    for ax in (top, bottom):
        ax.tick_params(labelsize=8)
    bottom.grid(alpha=0.3)
    return _png(fig)


def overlay_figure(picks, frames, observed, fitted, image_size, e_r, seen_frames=None) -> str:
    from bundlebody.viz.plots import COCO17_EDGES

    W, H = float(image_size[0]), float(image_size[1])
    n = len(picks)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    panel_w = 10.0 / 3
    fig = _figure(panel_w * cols, rows * (panel_w * H / W + 0.3) + 0.3)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False).reshape(-1))
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax, t in zip(axes, picks):
        ax.add_patch(_rectangle(W, H))
        obs, fit = observed[t], fitted[t]
        seen = obs[:, 2] > 0
        gap = seen_frames is not None and not seen_frames[t]
        for a, b in COCO17_EDGES:
            if seen[a] and seen[b]:
                ax.plot(obs[[a, b], 0], obs[[a, b], 1], ls="--", lw=1.1, color=OBSERVED_COLOR, alpha=0.7)
            ax.plot(fit[[a, b], 0], fit[[a, b], 1], lw=1.0 if gap else 1.8, ls=":" if gap else "-", color=FIT_COLOR, alpha=0.5 if gap else 1.0)
        ax.scatter(obs[seen, 0], obs[seen, 1], s=10 + 25 * obs[seen, 2], c=OBSERVED_COLOR, alpha=0.8, zorder=3, lw=0)
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        title = f"frame {int(frames[t])}" + (" (no detection)" if gap else "")
        if e_r is not None:
            title += f", E_R {e_r[t]:.3g}"
        ax.set_title(title, fontsize=9)
    axes[0].plot([], [], ls="--", color=OBSERVED_COLOR, label="observed (dots: confidence)")
    axes[0].plot([], [], color=FIT_COLOR, label="fitted keypoints2d")
    fig.legend(loc="outside lower center", ncol=2, fontsize=8, frameon=False)
    return _png(fig)


def _rectangle(W: float, H: float):
    from matplotlib.patches import Rectangle

    return Rectangle((0, 0), W, H, facecolor="#f6f6f6", edgecolor="#999", lw=1)


# --------------------------------------------------------------------------------------------------- one fit


def _settings(data: dict) -> dict:
    if "settings_json" not in data:
        return {}
    try:
        return json.loads(str(data["settings_json"]))
    except json.JSONDecodeError:
        return {}


def _summary(path: Path) -> dict:
    beside = path.with_name("summary.json")
    if path.name != "fits.npz" or not beside.is_file():
        return {}
    try:
        return json.loads(beside.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}


def _per_frame(data: dict, key: str, T: int, path: Path, shape: tuple = ()) -> np.ndarray:
    value = np.asarray(data[key], dtype=np.float64)
    if value.shape != (T, *shape):
        raise BundleBodyError(f"key {key!r} has shape {value.shape}, expected {(T, *shape)}", where=str(path))
    return value


def overlay_frames(T: int, e_r: np.ndarray | None) -> list[int]:
    """First, thirds, last and the worst-E_R frame (sorted, distinct, at most ``MAX_OVERLAYS``)."""
    picks = {0, T // 3, (2 * T) // 3, T - 1}
    if e_r is not None and T > 0 and np.isfinite(e_r).any():
        picks.add(int(np.nanargmax(e_r)))
    return sorted(p for p in picks if 0 <= p < T)[:MAX_OVERLAYS]


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (dict, list)):
        return html.escape(json.dumps(value))
    return html.escape(str(value))


def _table(rows: list[tuple[str, object]]) -> str:
    cells = "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td></tr>" for k, v in rows)
    return f'<table class="facts">{cells}</table>'


def _weights(energy_settings: dict, path: Path):
    """The fit's energy weights from its stored settings (the fields this bundlebody knows), or a one-line error."""
    from bundlebody.config import weights_from_settings

    try:
        return weights_from_settings(energy_settings)
    except BundleBodyError as error:
        raise BundleBodyError(f"its energy settings are not valid ({error})", where=str(path)) from None


def fit_section(path: Path, anchor: str) -> tuple[str, dict]:
    """The HTML section of one fits file, and its row of the index table."""
    data = read_fits(path)
    pose = np.asarray(data["pose"])
    T = int(pose.shape[0]) if pose.ndim == 3 else 0
    if T == 0:
        raise BundleBodyError("empty track: key 'pose' has 0 frames, nothing to report", where=str(path))
    for key in ("observed2d", "image_size"):
        if key not in data:
            raise BundleBodyError(f"missing key {key!r} (needed for the report)", where=str(path))
    first_frame = int(data["first_frame"]) if "first_frame" in data else 0
    frames = np.asarray(data["export_frame_index"]) if "export_frame_index" in data else first_frame + np.arange(T)
    seen_frames = np.asarray(data["observed"], bool) if "observed" in data else np.ones(T, bool)
    if seen_frames.shape != (T,):
        raise BundleBodyError(f"key 'observed' has shape {seen_frames.shape}, expected {(T,)}", where=str(path))
    tracked = int(seen_frames.sum())
    observed = _per_frame(data, "observed2d", T, path, (17, 3))
    fitted = _per_frame(data, "keypoints2d", T, path, (17, 2))
    image_size = np.asarray(data["image_size"], dtype=np.float64)
    if image_size.shape != (2,) or not (np.isfinite(image_size).all() and (image_size > 0).all()):
        raise BundleBodyError(f"key 'image_size' must be two positive sizes in px, got {image_size.tolist()}", where=str(path))
    names = [str(n) for n in data["keypoint_names"]]
    terms_found = [k[len("energy_"):] for k in data if k.startswith("energy_") and k != "energy_total"]
    order = [t for t in TERM_ORDER if t in terms_found] + sorted(t for t in terms_found if t not in TERM_ORDER)
    terms = {t: _per_frame(data, f"energy_{t}", T, path) for t in order}
    total = _per_frame(data, "energy_total", T, path) if "energy_total" in data else None
    settings = _settings(data)
    energy_settings = settings.get("energy", {}) if isinstance(settings, dict) else {}
    e_norm = float(data["E_norm"])
    summary = _summary(path)
    notes: list[str] = []

    # inliers: E_R = lambda_R min(e_R, tau_R)
    lambda_r = energy_settings.get("lambda_R")
    tau_r = energy_settings.get("tau_R")
    e_r = None
    if "E_R" in terms and isinstance(lambda_r, (int, float)) and lambda_r > 0:
        e_r = terms["E_R"] / float(lambda_r)
    inlier = np.ones(T, dtype=bool)
    track = summary.get("track") if isinstance(summary, dict) else None
    mask = track.get("inlier_mask") if isinstance(track, dict) else None
    if tau_r is None and isinstance(mask, list) and len(mask) == T:
        # A video track (bundlebody fit VIDEO): its summary holds the paper's test applied to the result.
        inlier = np.asarray(mask, dtype=bool)
        inlier_count = int(inlier.sum())
        outliers = frames[~inlier]
        listed = ", ".join(str(int(f)) for f in outliers[:40]) + (" ..." if len(outliers) > 40 else "")
        inlier_text = (
            f"{inlier_count} of {tracked} tracked frames are inliers by the paper's test applied to the fit (reprojection error "
            f"with the 5-px hinge below tau_R = 50 px; frames without a detection are outliers); the energy itself "
            f"had no truncation" + (f". Outliers: {listed}." if len(outliers) else ".")
        )
    elif tau_r is None:
        inlier_text = (
            "The fit's settings have no tau_R (tau_R is null: the robust variant was off), so there is no "
            "inlier/outlier split; every frame counts. The unweighted reprojection error e_R is shown below."
        )
        inlier_count = None
    elif e_r is None:
        inlier_text = f"tau_R = {tau_r:g}, but lambda_R is unknown or 0, so e_R = E_R / lambda_R cannot be compared with it."
        inlier_count = None
    else:
        inlier = inlier_mask(fitted, observed, (float(image_size[0]), float(image_size[1])), _weights(energy_settings, path))
        inlier_count = int(inlier.sum())
        outliers = frames[~inlier]
        listed = ", ".join(str(int(f)) for f in outliers[:40]) + (" ..." if len(outliers) > 40 else "")
        inlier_text = (
            f"{inlier_count} of {T} frames are inliers (e_R = E_R / lambda_R below tau_R = {float(tau_r):g}); "
            f"{T - inlier_count} outlier frames, truncated at tau_R" + (f": {listed}." if len(outliers) else ".")
        )
    conf = observed[..., 2]
    seen = conf > 0
    distance = np.linalg.norm(fitted - observed[..., :2], axis=-1)
    with np.errstate(invalid="ignore"):
        error_px = np.where(seen.any(1), (distance * seen).sum(1) / np.maximum(seen.sum(1), 1), np.nan)
    picks = overlay_frames(T, terms.get("E_R"))

    fps = float(data["fps"]) if "fps" in data else float("nan")
    facts: list[tuple[str, object]] = [
        ("file", str(path)),
        ("frames", tracked if tracked == T else f"{tracked} with a detection, of {T} in the span"),
        ("video frames", f"{int(frames[0])} to {int(frames[-1])}"),
        ("frame rate", f"{fps:g} fps" if math.isfinite(fps) else "unknown"),
        ("body model", str(data.get("body_model", "?"))),
        ("solver / preset", f"{data.get('solver', '?')} / {data.get('preset', '?')}"),
        ("image size", f"{image_size[0]:g} x {image_size[1]:g} px"),
        ("E_norm (eq. 9)", e_norm if math.isfinite(e_norm) else "not finite (no 3D motion)"),
        ("written by", f"bundlebody {data.get('bundlebody_version', '?')}"),
    ]
    facts += [(f"sum {t}", float(terms[t].sum())) for t in order]
    if total is not None:
        facts.append(("sum of all terms", float(total.sum())))
    facts.append(("mean 2D distance to detections", f"{np.nanmean(error_px):.2f} px" if np.isfinite(error_px).any() else "n/a"))
    facts.append(("mean keypoint confidence", float(conf.mean())))
    for key in ("iterations", "accepted_steps", "rejected_steps", "initial_energy", "energy_total", "stop_reason", "solve_seconds", "input", "mpjpe_mm"):
        if key in summary and summary[key] is not None:
            facts.append((f"summary: {key}", summary[key]))
    if not summary:
        notes.append("no summary.json beside the file")
    settings_rows = [(k, v) for k, v in energy_settings.items()] if energy_settings else []

    label = f"{path.parent.name}/{path.name}" if path.name == "fits.npz" and path.parent.name else path.name
    parts = [
        f'<section id="{anchor}"><h2>{html.escape(label)}</h2>',
        _table(facts),
        "<h3>Per-frame energy terms</h3>",
        '<p class="note">Each term as stored in the fits file (weighted, solver units); E_norm = sum of all terms '
        "over the length of the 3D keypoint trajectory (eq. 9).</p>",
        _img(energy_figure(frames, terms, total), f"per-frame energy terms of {label}"),
        "<h3>Inlier frames and reprojection</h3>",
        f'<p class="inliers">{html.escape(inlier_text)}</p>',
        _img(reprojection_figure(frames, e_r, None if tau_r is None else float(tau_r), inlier, error_px, seen_frames), f"reprojection of {label}"),
        "<h3>Keypoint confidence</h3>",
        _img(confidence_figure(frames, conf, names), f"keypoint confidence of {label}"),
        "<h3>Overlay frames</h3>",
        '<p class="note">Observed detections (dashed, dots sized by confidence) and the fitted projection (dotted on a '
        "frame without a detection), on a blank canvas of the image size (the report does not decode the video; "
        "fit VIDEO's overlay.mp4 draws on it).</p>",
        _img(overlay_figure(picks, frames, observed, fitted, image_size, terms.get("E_R"), seen_frames), f"overlay frames of {label}"),
    ]
    if settings_rows:
        parts += ["<details><summary>energy settings</summary>", _table(settings_rows), "</details>"]
    for note in notes:
        parts.append(f'<p class="note">{html.escape(note)}</p>')
    parts.append("</section>")
    row = {
        "anchor": anchor, "label": label, "path": str(path), "frames": tracked, "E_norm": e_norm,
        "inliers": inlier_count, "mean_conf": float(conf.mean()),
        "mean_px": float(np.nanmean(error_px)) if np.isfinite(error_px).any() else float("nan"),
    }  # fmt: skip
    return "\n".join(parts), row


# --------------------------------------------------------------------------------------------- the document

_STYLE = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", "DejaVu Sans", sans-serif; color: #222; margin: 0; background: #fafafa; }
main { max-width: 960px; margin: 0 auto; padding: 16px 20px 40px; }
h1 { font-size: 20px; } h2 { font-size: 17px; margin-top: 28px; border-top: 1px solid #ddd; padding-top: 14px; }
h3 { font-size: 14px; margin: 18px 0 6px; }
img { max-width: 100%; display: block; background: #fff; border: 1px solid #e4e4e4; }
table { border-collapse: collapse; font-size: 13px; margin: 6px 0; }
th, td { border-bottom: 1px solid #eee; padding: 2px 10px 2px 0; text-align: left; vertical-align: top; }
table.facts th { font-weight: 600; color: #444; white-space: nowrap; }
.note { color: #555; font-size: 13px; } .inliers { font-weight: 500; }
"""


def report_html(fits: Sequence[Path], title: str) -> str:
    """The report document for ``fits`` (paths of fits files)."""
    sections, rows = [], []
    for index, path in enumerate(fits):
        section, row = fit_section(Path(path), f"fit-{index + 1}")
        sections.append(section)
        rows.append(row)
    when = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    head = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f'<meta name="generator" content="bundlebody {html.escape(__version__)}">',
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body><main>",
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="note">{len(rows)} fit(s); written by bundlebody {html.escape(__version__)} on {html.escape(when)}.</p>',
    ]
    if len(rows) > 1:
        cells = "".join(
            f'<tr><td><a href="#{r["anchor"]}">{html.escape(r["label"])}</a></td><td>{r["frames"]}</td>'
            f'<td>{_fmt(r["E_norm"])}</td><td>{"n/a" if r["inliers"] is None else r["inliers"]}</td>'
            f'<td>{_fmt(r["mean_px"])}</td><td>{_fmt(r["mean_conf"])}</td></tr>'
            for r in rows
        )
        head.append(
            '<table class="index"><tr><th>fit</th><th>frames</th><th>E_norm</th><th>inlier frames</th>'
            f"<th>mean 2D distance (px)</th><th>mean confidence</th></tr>{cells}</table>"
        )
    return "\n".join(head + sections + ["</main></body></html>", ""])


def default_report_output(paths: Sequence[str | os.PathLike]) -> Path:
    """``<fits stem>.report.html`` beside one fits file; ``report.html`` inside one folder; else ``./report.html``."""
    if len(paths) == 1:
        path = Path(paths[0])
        if path.is_dir():
            return path / "report.html"
        stem = path.name[:-4] if path.name.endswith(".npz") else path.name
        return path.with_name(stem + ".report.html")
    return Path("report.html")


def write_report(paths: Sequence[str | os.PathLike], out: str | os.PathLike | None = None, title: str | None = None) -> ReportResult:
    """Write the report of ``paths`` (fits files and/or folders) to ``out`` atomically."""
    fits = find_fits(paths)
    target = Path(out) if out is not None else default_report_output(paths)
    if target.is_dir():
        target = target / "report.html"
    if title is None:
        title = "bundlebody report: " + (str(Path(paths[0])) if len(paths) == 1 else f"{len(fits)} fits")
    text = report_html(fits, title)
    atomic_write_text(target, text)
    return ReportResult(path=target, fits=fits)
