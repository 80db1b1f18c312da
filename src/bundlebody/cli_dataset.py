"""``bundlebody dataset build | stats | show``: the data engine's commands (see :mod:`bundlebody.dataset`)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from bundlebody.cli_common import fail
from bundlebody.errors import BundleBodyError

dataset_app = typer.Typer(help="Pseudo-labelled 3D datasets from many videos (the paper's data engine, on Ray).",
                          no_args_is_help=True, add_completion=False)  # fmt: skip


@dataset_app.command("build")
def build(
    inputs: List[Path] = typer.Argument(..., help="Videos, keypoint files (COCO results JSON, OpenPose folders, bundlebody npz/json), folders (searched recursively) or manifests (.txt: one path per line, # comments)."),
    out: Path = typer.Option(..., "--out", help="The dataset folder (created; an existing one is resumed)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Ray workers (CPUs) of the local cluster (default: all cores)."),
    address: Optional[str] = typer.Option(None, "--address", help="An existing Ray cluster (e.g. 10.0.0.1:6379, or 'auto'); default: a local one started and stopped here."),
    max_people: int = typer.Option(6, "--max-people", help="Clips with more detections in a frame are 'crowded' and not fitted (the paper: 6)."),
    min_track_frames: int = typer.Option(25, "--min-track-frames", help="Tracks with fewer tracked frames are not selected."),
    enorm_threshold: Optional[float] = typer.Option(None, "--enorm-threshold", help="Largest E_norm selected (default: the calibrated value, see docs/RESULTS.md)."),
    preset_name: str = typer.Option("h36m", "--preset", help="Energy weights: h36m or kinetics."),
    focal: Optional[str] = typer.Option(None, "--focal", help="none | auto | PX (default: auto for videos, none for keypoint files)."),
    backend: str = typer.Option("blazepose", "--backend", help="Detector for video inputs: blazepose or yolo (AGPL-3.0, opt-in extra)."),
    detect_every: Optional[int] = typer.Option(None, "--detect-every", help="BlazePose's person detector on every N-th frame, people followed by their landmarks between (default 1: every frame; see 'bundlebody fit --help')."),
    clip_seconds: Optional[float] = typer.Option(None, "--clip-seconds", help="Split inputs into clips of this many seconds (the paper's Kinetics clips: 10)."),
    overlay: bool = typer.Option(False, "--overlay", help="Also render each video clip's overlay (costs more than fitting)."),
    keep_rejected: bool = typer.Option(False, "--keep-rejected", help="Also store the frames of tracks that failed selection."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Run clips again whose committed result is a failure."),
    lifter: Optional[Path] = typer.Option(None, "--lifter", help="A lifter .pt to initialise with (default: the shipped one)."),
    prior: Optional[Path] = typer.Option(None, "--prior", help="A pose prior .npz (default: the shipped one)."),
    config: Optional[Path] = typer.Option(None, "--config", help="A TOML settings file (see 'bundlebody fit --help')."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Fit every person of every input on Ray, select by E_norm and the inlier test, write Parquet tables."""
    from bundlebody.config import fit_settings
    from bundlebody.dataset.engine import build as run_build
    from bundlebody.dataset.job import BuildSettings
    from bundlebody.dataset.selection import DEFAULT_ENORM_THRESHOLD, SelectionRule

    try:
        if workers is not None and workers < 1:
            raise BundleBodyError(f"must be >= 1, got {workers}", where="--workers")
        if clip_seconds is not None and not clip_seconds > 0:
            raise BundleBodyError(f"must be > 0, got {clip_seconds}", where="--clip-seconds")
        if backend not in ("blazepose", "yolo"):
            raise BundleBodyError(f"unknown backend {backend!r} (blazepose | yolo)", where="--backend")
        if detect_every is not None:
            from bundlebody.video.blazepose import check_detect_every

            check_detect_every(detect_every, where="--detect-every")
            if backend != "blazepose":
                raise BundleBodyError("--detect-every sets BlazePose's detector; it needs --backend blazepose", where="--detect-every")
        for path, option in ((lifter, "--lifter"), (prior, "--prior")):
            if path is not None and not path.is_file():
                raise BundleBodyError("not a file", where=f"{option} {path}")
        # Read both once here, so a broken file is one error before the cluster starts, not a failed row per clip.
        if lifter is not None:
            from bundlebody.init.lifter import load_lifter

            load_lifter(lifter)
        if prior is not None:
            from bundlebody.prior.files import load_gaussian_mixture

            load_gaussian_mixture(prior)
        try:
            rule = SelectionRule(max_people, min_track_frames, DEFAULT_ENORM_THRESHOLD if enorm_threshold is None else enorm_threshold)
        except ValueError as error:
            raise BundleBodyError(str(error), where="selection") from None
        if focal is not None:
            from bundlebody.camera import resolve_focal

            try:
                resolve_focal(focal, (1.0, 1.0))  # the option's form; "auto" is resolved per clip, from its size
            except ValueError as error:
                raise BundleBodyError(str(error), where="--focal") from None
        weights, solver = fit_settings(preset_name, None, config)
        settings = BuildSettings(preset=preset_name, weights=weights, solver=solver, focal=focal, backend=backend, max_people=max_people,
                                 clip_seconds=clip_seconds, lifter=str(lifter.resolve()) if lifter else None,
                                 prior=str(prior.resolve()) if prior else None, overlay=overlay,
                                 **({} if detect_every is None else {"detect_every": detect_every}))  # fmt: skip
        bar = None
        if not quiet:
            from tqdm import tqdm

            bar = tqdm(total=0, unit="clip", desc="clips", dynamic_ncols=True)

        def progress(state) -> None:
            if bar is None:
                return
            bar.total = state.total
            bar.n = state.done + state.skipped + (state.failed if state.done == 0 else 0)
            bar.set_postfix_str(f"done {state.done}, failed {state.failed}, skipped {state.skipped}, {state.frames_per_second:.1f} frames/s")

        try:
            compiled = run_build(list(inputs), out, settings, rule, workers=workers, address=address, keep_rejected=keep_rejected,
                                 retry_failed=retry_failed, progress=progress)  # fmt: skip
        finally:  # the bar ends before any error line, not after it
            if bar is not None:
                bar.close()
    except BundleBodyError as error:
        fail(error)
    counts = compiled.summary["counts"]
    typer.echo(f"{counts['videos']} clips ({counts['videos_failed']} failed), {counts['selected_tracks']} of {counts['tracks']} tracks "
               f"selected, {counts['inlier_frames']} inlier frames; wrote {out / 'dataset.json'}, {out / 'clips.parquet'}, "
               f"{len(compiled.shards)} frame shard(s) in {out / 'frames'}")  # fmt: skip


@dataset_app.command("stats")
def stats(
    dataset: Path = typer.Argument(..., help="A dataset folder written by 'bundlebody dataset build'."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="The E_norm histogram PNG (default: DATASET/enorm_histogram.png)."),
) -> None:
    """Print the paper's Table 3 counts and write the E_norm histogram with the threshold marked."""
    from bundlebody.dataset.stats import enorm_histogram, table3

    try:
        typer.echo(table3(dataset))
        path = enorm_histogram(dataset, plot or dataset / "enorm_histogram.png")
    except BundleBodyError as error:
        fail(error)
    typer.echo(f"wrote {path}")


@dataset_app.command("show")
def show(
    dataset: Path = typer.Argument(..., help="A dataset folder."),
    video_id: str = typer.Argument(..., help="A clip's video_id (see clips.parquet or 'dataset stats')."),
    out: Optional[Path] = typer.Option(None, "--out", help="The report page (default: DATASET/show/<video_id>.html)."),
) -> None:
    """Open one stored clip in the HTML report (its tracks' fits; the overlay when the video is readable)."""
    from bundlebody.body.anny import AnnyBody
    from bundlebody.dataset.stats import show_clip, show_overlay

    try:
        page = show_clip(dataset, video_id, out)
        overlay = show_overlay(dataset, video_id, page.with_suffix(".mp4"), body=AnnyBody)  # the default model, loaded if it draws
    except BundleBodyError as error:
        fail(error)
    typer.echo(f"wrote {page}" + (f"; overlay {overlay}" if overlay else " (no overlay: a keypoint input, or the video is not readable)"))


__all__ = ["dataset_app"]
