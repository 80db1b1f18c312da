"""``bundlebody model import``: convert a user's SMPL-family ``.pkl`` once into a plain-array ``.npz``.

The converted file holds only numeric and text arrays (no object arrays, nothing pickled), so every later
command reads it with ``numpy.load(allow_pickle=False)`` semantics; the ``.pkl`` itself goes through the
restricted unpickler of :mod:`bundlebody.body.smpl` exactly once.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from bundlebody.errors import BundleBodyError

model_app = typer.Typer(help="SMPL-family model files (your own; never bundled).", no_args_is_help=True, add_completion=False)


def convert_model_file(source: Path, out: Path) -> dict[str, tuple[int, ...]]:
    """Read ``source`` (``.pkl`` / ``.npz``), validate it as an SMPL-family model, write ``out`` atomically.

    Returns ``{key: shape}`` of what was written. Keys that are neither arrays nor text are left out.
    """
    from bundlebody.body.smpl import load_smpl_arrays, validate_smpl_arrays
    from bundlebody.io.atomic import atomic_save_npz

    arrays = load_smpl_arrays(source)
    validate_smpl_arrays(arrays, where=str(source))
    plain: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        value = np.asarray(value)
        if value.dtype.hasobject or not key.isidentifier():
            continue
        plain[key] = value
    if out.exists() and not out.is_file():
        raise BundleBodyError("exists and is not a file", where=str(out))
    atomic_save_npz(out, **plain)
    return {key: tuple(value.shape) for key, value in plain.items()}


@model_app.command("import")
def import_model(
    source: Path = typer.Argument(..., help="Your SMPL / SMPL-H / SMPL-X model file (.pkl or .npz)."),
    out: Path = typer.Option(..., "--out", help="The plain-array .npz to write (use it with --model from then on)."),
) -> None:
    """Convert a model file once into a safe .npz (plain arrays, nothing pickled)."""
    try:
        written = convert_model_file(source, out)
    except BundleBodyError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None
    typer.echo(f"wrote {out} ({len(written)} arrays; {', '.join(sorted(written))})")


__all__ = ["convert_model_file", "model_app"]
