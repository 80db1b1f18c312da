"""What every ``bundlebody`` command shares: the one-line error exit, the body model and prior loaded with a visible
timer, and the checks of options made before any work (an output folder or file, a detector backend, a lifter,
``--focal``, ``--init``)."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import typer

from bundlebody.errors import BundleBodyError


def fail(error: Exception) -> None:
    """Print ``error: <message>`` on one line to stderr and exit with status 2 (every command's bad-input exit)."""
    typer.echo(f"error: {error}", err=True)
    raise typer.Exit(code=2)


class Waiting:
    """A one-line elapsed-time indicator for work that reports no progress of its own (Anny's first build)."""

    def __init__(self, message: str, enabled: bool) -> None:
        self.message, self.enabled = message, enabled
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        start = time.perf_counter()
        while not self._stop.wait(1.0):
            # ends with "\r": a log line printed meanwhile (Anny's own build note) starts at column 0 and
            # overwrites the timer instead of being glued onto it; the next tick goes on the next line
            sys.stderr.write(f"\r{self.message} {time.perf_counter() - start:4.0f} s\r")
            sys.stderr.flush()

    def __enter__(self) -> "Waiting":
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self.enabled:
            self._thread.join()
            sys.stderr.write("\n")


def load_body(quiet: bool = False):
    """The default body model, its keypoint rig prepared (``AnnyBody.prepare``), with a visible timer during its
    one-off first build."""
    from bundlebody.body.anny_cache import anny_cache_ready

    first = not anny_cache_ready()
    with Waiting("building the Anny body model once (a few minutes)...", enabled=first and not quiet):
        from bundlebody.body.anny import AnnyBody

        body = AnnyBody()
        body.prepare()
        return body


def default_prior(body, quiet: bool):
    """The shipped CMU pose prior, or None (E_J off) with a warning when it cannot be read."""
    try:
        from bundlebody.prior.files import load_pose_prior
    except ImportError:
        return None
    try:
        return load_pose_prior("cmu")
    except BundleBodyError as error:
        if not quiet:
            typer.echo(f"warning: no pose prior ({error}); E_J is off", err=True)
        return None


def prior_option(path: Path | None, body, quiet: bool):
    """``--prior PATH`` (a mixture npz, read as a user's file), or the default prior."""
    if path is None:
        return default_prior(body, quiet)
    from bundlebody.prior.files import load_gaussian_mixture

    return load_gaussian_mixture(path)


def check_detect_every(detect_every: int | None) -> None:
    """``--detect-every N``: checked before anything is loaded."""
    if detect_every is not None:
        from bundlebody.video.blazepose import check_detect_every

        check_detect_every(detect_every, where="--detect-every")


def check_overlay_style(style: str) -> None:
    from bundlebody.viz.overlay import STYLES

    if style not in STYLES:
        raise BundleBodyError(f"must be one of {', '.join(STYLES)}, got {style!r}", where="--overlay-style")


def check_max_iters(max_iters: int | None) -> None:
    if max_iters is not None and not 1 <= max_iters <= 10**9:
        raise BundleBodyError(f"must be a positive integer (at most 1,000,000,000), got {max_iters}", where="--max-iters")


def writable_ancestor(path: Path, option: str) -> None:
    """The nearest existing folder above ``path`` must be a folder we may write into."""
    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise BundleBodyError(f"cannot create {path}: {parent} is a file, not a folder", where=option)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BundleBodyError(f"cannot write into {parent} (permission denied)", where=option)


def check_out_dir(out: Path, option: str = "--out") -> None:
    """An output folder: an existing folder, or one that can be created; checked before any work is done."""
    if out.exists():
        if not out.is_dir():
            raise BundleBodyError(f"{out} exists and is not a folder (the output is a folder of files)", where=option)
        if not os.access(out, os.W_OK | os.X_OK):
            raise BundleBodyError(f"cannot write into {out} (permission denied)", where=option)
        return
    writable_ancestor(out, option)


def check_out_file(out: Path | None, option: str = "--out") -> None:
    """An output file: not a folder, and in a folder that exists or can be created and is writable."""
    if out is None:
        return
    if out.is_dir():
        raise BundleBodyError(f"{out} is a folder; give a file name (e.g. {out / 'detections.npz'})", where=option)
    writable_ancestor(out, option)  # files are written by a rename in their folder: the folder must be writable


def check_backend(backend: str) -> None:
    """A detector backend named on the command line, checked before anything is loaded or written; the
    AGPL notice when it is yolo (once per command), and a clear error if its extra is not installed."""
    from bundlebody.video.detect import BACKENDS

    if backend not in BACKENDS:
        raise BundleBodyError(f"unknown backend {backend!r} (have: {', '.join(BACKENDS)})", where="--backend")
    if backend == "yolo":
        from bundlebody.video.yolo import AGPL_NOTICE, yolo_weights_path

        typer.echo(AGPL_NOTICE, err=True)
        yolo_weights_path()


def focal_option(focal: str, image_size: tuple[float, float]) -> float | None:
    """The ``--focal`` option in px (None: weak perspective), or a one-line error naming it."""
    from bundlebody.camera import resolve_focal

    try:
        return resolve_focal(focal, image_size)
    except ValueError as error:
        raise BundleBodyError(str(error), where="--focal") from None


def lifter_origin(path: Path) -> str:
    """The first line of a lifter's provenance that says what it was trained on (its .txt next to it)."""
    txt = Path(path).with_suffix(".txt")
    try:
        lines = txt.read_text().splitlines()
    except OSError:
        return "no provenance file"
    picked = [line for line in lines if line.startswith("Pseudo-labels:")] or [line for line in lines if line.startswith("Training:")]
    return picked[0][:140] if picked else "provenance " + txt.name


def check_lifter(lifter: Path | None, init: str = "lifter") -> None:
    """``--lifter PATH``: the file must load (checked before any work), and only with ``--init lifter``."""
    if lifter is None:
        return
    if init != "lifter":
        raise BundleBodyError(f"--lifter picks the lifter, but --init is {init!r}", where="--lifter")
    from bundlebody.init.lifter import load_lifter

    load_lifter(lifter)


def initialiser(init: str, lifter: Path | None = None):
    """``--init``'s initialiser, ``(body, keypoints) -> BodyParams``: ``rest``, ``file:PATH`` or ``lifter`` (``--lifter``
    PATH's, None: the shipped one), the one dispatch every command uses."""
    from bundlebody.fitting import rest_initialisation

    if init == "rest":
        return rest_initialisation
    if init.startswith("file:"):
        from bundlebody.fitting import read_initialisation

        return lambda body, keypoints: read_initialisation(Path(init[5:]), keypoints.shape[0], len(body.optimised_bones), body.shape_dim)
    if init == "lifter":
        from bundlebody.init.lifter import LifterInitialiser

        return LifterInitialiser(lifter)
    raise BundleBodyError(f"unknown initialisation {init!r} (rest | file:PATH | lifter)", where="--init")
