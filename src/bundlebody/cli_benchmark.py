"""``bundlebody benchmark mocap | aist``: the accuracy benchmarks on free real motion (the paper's Table 1 ablation;
the drivers live in :mod:`bundlebody.experiments`; this module parses options and prints)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from bundlebody._version import __version__
from bundlebody.cli_common import check_lifter, check_out_dir, default_prior, fail, focal_option, initialiser, load_body
from bundlebody.errors import BundleBodyError

benchmark_app = typer.Typer(help="Accuracy benchmarks on free real motion (the paper's Table 1 ablation).", no_args_is_help=True)


@benchmark_app.command("mocap")
def benchmark_mocap(
    paths: list[Path] = typer.Argument(..., help="Sequences in the shared mocap npz format (files or folders)."),
    observation: str = typer.Option("detector", help="gt (exact projections) | detector (detector-like noise)."),
    fps: float = typer.Option(10.0, help="Resample the motion to this frame rate."),
    seed: int = typer.Option(0, help="Seed of the virtual camera and the observation noise."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results JSON here."),
    rows: str = typer.Option("init,E_R,E_R+E_P,E_R+E_P+E_T", help="Rows to run (comma-separated)."),
    preset: str = typer.Option("h36m", help="Energy weights preset."),
    max_frames: Optional[int] = typer.Option(300, help="Frames per sequence at most (after resampling)."),
    init: str = typer.Option("lifter", help="Per-frame initialiser for every row: lifter | rest."),
    config: Optional[Path] = typer.Option(None, help="TOML file with \\[energy] and \\[solver] overrides (as fit --config)."),
    focal: str = typer.Option("none", "--focal", help="Fit with: none (weak perspective) | auto (perspective, focal = the 1280 px image side) | PX."),
    quiet: bool = typer.Option(False, "--quiet"),
    lifter: Optional[Path] = typer.Option(None, "--lifter", help="A lifter .pt for --init lifter (default: the shipped one)."),
    write_observations: Optional[Path] = typer.Option(None, "--write-observations", help="Also write each sequence's 2D observations (what is fitted) to DIR/<name>.json (keypoints with image size and fps; `dataset build` reads them)."),
) -> None:
    """Run init / E_R / E_R+E_P / E_R+E_P+E_T on each sequence; print a table like the paper's and write JSON."""
    try:
        if write_observations is not None:
            check_out_dir(write_observations, "--write-observations")
        _benchmark_mocap(paths, observation, fps, seed, json_out, rows, preset, max_frames, init, quiet, config, focal,
                         lifter=lifter, write_observations=write_observations)  # fmt: skip
    except BundleBodyError as error:
        fail(error)


def _benchmark_mocap(paths, observation, fps, seed, json_out, rows, preset_name, max_frames, init, quiet, config=None, focal="none",
                     lifter=None, write_observations=None) -> None:
    from tqdm import tqdm

    from bundlebody.config import fit_settings, settings_dict
    from bundlebody.experiments.mocap_benchmark import IMAGE_SIZE, ROWS, average_rows, expand_paths, format_table, run_benchmark
    from bundlebody.io.atomic import atomic_write_json

    if max_frames is not None and max_frames < 1:
        raise BundleBodyError(f"must be a positive number of frames, got {max_frames}", where="--max-frames")
    if observation not in ("gt", "detector"):
        raise BundleBodyError(f"observation must be gt or detector, got {observation!r}", where="--observation")
    chosen = [r.strip() for r in rows.split(",") if r.strip()]
    unknown = [r for r in chosen if r not in ROWS]
    if unknown:
        raise BundleBodyError(f"unknown rows {unknown} (have {', '.join(ROWS)})", where="--rows")
    files = expand_paths(paths)
    missing = [str(f) for f in files if not f.exists()]
    if missing or not files:
        raise BundleBodyError(f"no such sequence file(s): {', '.join(missing) or 'none given'}", where="PATH")
    weights, solver_config = fit_settings(preset_name, None, config)
    focal_px = focal_option(focal, IMAGE_SIZE)
    check_lifter(lifter, init)
    if init.startswith("file:"):
        raise BundleBodyError("the benchmark initialises each sequence itself: lifter | rest", where="--init")
    initialise = initialiser(init, lifter)
    body = load_body(quiet)
    prior = default_prior(body, quiet)
    sequences = run_benchmark(body, tqdm(files, desc="sequences", disable=quiet), initialise, prior, observation, fps, seed, chosen,
                              weights, solver_config, max_frames, focal_px, write_observations)  # fmt: skip
    averaged = average_rows([s["rows"] for s in sequences])
    report = {
        "rows": averaged, "sequences": sequences, "observation": observation, "fps": fps, "seed": seed,
        "preset": preset_name, "init": init, "version": __version__, "focal_px": focal_px, "lifter": str(lifter) if lifter else "shipped",
        "settings": settings_dict(weights, solver_config),
    }  # fmt: skip
    camera = "weak perspective" if focal_px is None else f"perspective f={focal_px:g} px"
    typer.echo(format_table(averaged, f"{len(files)} sequence(s), observation={observation}, fps={fps:g}, seed={seed}, preset={preset_name}"
                            + (f" + {config}" if config is not None else "") + f", {camera}"))  # fmt: skip
    if json_out is not None:
        atomic_write_json(json_out, report)
        if not quiet:
            typer.echo(f"wrote {json_out}")


@benchmark_app.command("aist")
def benchmark_aist(
    sequence: Path = typer.Argument(..., help="The AIST++ sequence in the shared npz format."),
    setting: Path = typer.Argument(..., help="Its camera calibration (AIST++ setting*.json)."),
    fps: float = typer.Option(10.0, help="Resample to this frame rate."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the per-view results JSON here."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Real cameras: project the sequence's real 3D keypoints into each calibrated camera, fit from each view."""
    try:
        from bundlebody.experiments.mocap_benchmark import ROWS, format_table, run_rows
        from bundlebody.experiments.real_cameras import aist_view_clips
        from bundlebody.init.lifter import lifter_initialisation
        from bundlebody.io.atomic import atomic_write_json

        body = load_body(quiet)
        prior = default_prior(body, quiet)
        views = {}
        for camera, clip in aist_view_clips(body, sequence, setting, fps):
            rows, _ = run_rows(body, clip, lifter_initialisation, prior, ROWS)
            views[camera.name] = rows
            typer.echo(format_table(rows, f"{clip.name} ({clip.observations.shape[0]} frames, gt observations)"))
        if json_out is not None:
            atomic_write_json(json_out, {"sequence": str(sequence), "setting": str(setting), "fps": fps, "views": views, "version": __version__})
    except BundleBodyError as error:
        fail(error)
