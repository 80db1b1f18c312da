"""``bundlebody detect``: 2D keypoints of every person in every frame of a video, written once for ``bundlebody fit``
(everything lives in :mod:`bundlebody.video`; this module parses options and reports)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from bundlebody.cli_common import check_backend, check_detect_every, check_out_file, fail
from bundlebody.errors import BundleBodyError


def detect(
    video: Path = typer.Argument(..., help="A video file (anything FFmpeg reads: mp4, avi, mkv, webm...)."),
    out: Path = typer.Option(..., "--out", help="Detections file: .npz or .json (bundlebody's keypoint format)."),
    backend: str = typer.Option(
        "blazepose", "--backend",
        help="blazepose (MediaPipe BlazePose, Apache-2.0, multi-person; the default) | yolo (YOLO11n-pose, opt-in: "
        "pip install 'bundlebody\\[yolo]'; its weights are AGPL-3.0).",
    ),  # fmt: skip
    start: int = typer.Option(0, "--start", help="First frame (0-based)."),
    stop: Optional[int] = typer.Option(None, "--stop", help="Stop before this frame (default: the end)."),
    tiles: str = typer.Option("default", "--tiles", help="Detector tiles for small people: default (0.6) | small (0.6,0.35) | none | comma-separated fractions of the short side."),
    propagate: bool = typer.Option(False, "--propagate", help="Also re-run the landmark model where people were in the previous frame."),
    detect_every: Optional[int] = typer.Option(None, "--detect-every", help="blazepose: run the person detector on every N-th frame, following people by their landmarks in between (default 1: every frame; 5 detects 1.4-2.6x faster, see docs/RESULTS.md)."),
    min_score: Optional[float] = typer.Option(None, "--min-score", help="Detector score threshold (default: 0.5 blazepose, 0.25 yolo)."),
    imgsz: Optional[int] = typer.Option(None, "--imgsz", help="yolo only: network input size, px (default 640; 1280 finds small people, ~4x slower)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress output."),
) -> None:
    """Detect people's 2D COCO-17 keypoints in every frame of a video and write them once, for `bundlebody fit`."""
    try:
        _detect(video, out, backend, start, stop, tiles, propagate, min_score, quiet, imgsz, detect_every)
    except BundleBodyError as error:
        fail(error)
    except OSError as error:  # e.g. the output folder became unwritable during the run
        fail(BundleBodyError(error.strerror or str(error), where=error.filename or "--out"))


def _detect_tiles(tiles: str):
    from bundlebody.video.blazepose import DEFAULT_TILES, SMALL_PEOPLE_TILES

    named = {"default": DEFAULT_TILES, "small": SMALL_PEOPLE_TILES, "none": ()}
    if tiles in named:
        return named[tiles]
    try:
        return tuple(float(v) for v in tiles.split(",") if v.strip())
    except ValueError:
        raise BundleBodyError(f"expected default | small | none | fractions like 0.6,0.35, got {tiles!r}", where="--tiles") from None


def _detect(video, out, backend, start, stop, tiles, propagate, min_score, quiet, imgsz=None, detect_every=None) -> None:
    import time as _time

    from tqdm import tqdm

    from bundlebody.video.decode import probe
    from bundlebody.video.detect import detect_video, make_detector, write_detections

    if out.suffix.lower() not in (".npz", ".json"):
        raise BundleBodyError("the detections file must end in .npz or .json", where=str(out))
    check_detect_every(detect_every)
    check_out_file(out)
    check_backend(backend)
    if backend == "blazepose":
        if imgsz is not None:
            raise BundleBodyError("--imgsz is a yolo option (blazepose: use --tiles)", where="--backend blazepose")
        options = dict(tiles=_detect_tiles(tiles), propagate=propagate, min_detection_score=0.5 if min_score is None else min_score)
        if detect_every is not None:
            options["detect_every"] = detect_every
    else:  # yolo
        if tiles != "default" or propagate or detect_every is not None:
            raise BundleBodyError("--tiles, --propagate and --detect-every are BlazePose options (yolo: use --imgsz)", where="--backend yolo")
        options = dict(imgsz=640 if imgsz is None else imgsz)
        if min_score is not None:
            options["min_detection_score"] = min_score
    info = probe(video)
    detector = make_detector(backend, **options)
    total = info.estimated_frames
    if total is not None:
        total = max(0, (min(total, stop) if stop is not None else total) - start)
    bar = tqdm(total=total, desc="detecting", unit="frame", disable=quiet)
    found = [0]

    def progress(index, detections) -> None:
        found[0] += len(detections)
        bar.update(1)
        bar.set_postfix(people=len(detections))

    began = _time.perf_counter()
    sequence = detect_video(video, detector, start=start, stop=stop, progress=progress)
    bar.close()
    path = write_detections(out, sequence)
    if not quiet:
        frames = sequence.num_frames
        typer.echo(
            f"{frames} frames ({info.width} x {info.height}, {info.fps or 0:g} fps), {found[0] / max(frames, 1):.2f} people/frame, "
            f"{1000 * (_time.perf_counter() - began) / max(frames, 1):.0f} ms/frame; wrote {path}"
        )
