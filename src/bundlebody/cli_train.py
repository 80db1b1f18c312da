"""Commands that rebuild the shipped learned files: ``bundlebody prior fit`` and ``bundlebody init train``.

Two typer sub-apps, wired into the main CLI as ``app.add_typer(prior_app, name="prior")`` and
``app.add_typer(init_app, name="init")``:

* ``prior_app`` / ``fit``: the pose priors ``pose_prior_cmu*.npz`` (+ ``.txt``) and
  ``docs/prior_samples.png`` (``bundlebody.prior.fit.build_priors``; the same outputs as
  ``scripts/fit_prior.py``);
* ``init_app`` / ``train``: the lifter ``lifter.pt`` (+ ``lifter.txt``) (``bundlebody.init.train``).

Both read the shared mocap corpus (``--mocap``, default ``../shared/data/mocap`` next to the repository)
and cache retargeted sequences under bundlebody's cache folder.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer

from bundlebody.errors import BundleBodyError

REPO = Path(__file__).resolve().parents[2]
DEFAULT_MOCAP = REPO.parent / "shared" / "data" / "mocap"
PACKAGE_DATA = Path(__file__).resolve().parent / "data"

prior_app = typer.Typer(help="The joint-angle prior E_J (pose_prior_cmu*.npz).", no_args_is_help=True, add_completion=False)
init_app = typer.Typer(help="The per-frame initialiser (the lifter, lifter.pt).", no_args_is_help=True, add_completion=False)
train_app = typer.Typer(help="Rebuild bundlebody's learned files.", no_args_is_help=True, add_completion=False)
train_app.add_typer(prior_app, name="prior")
train_app.add_typer(init_app, name="init")


def _fail(error: Exception) -> None:
    typer.echo(f"error: {error}", err=True)
    raise typer.Exit(code=2)


def _mocap(path: Optional[Path]) -> Path:
    mocap = DEFAULT_MOCAP if path is None else Path(path)
    if not (mocap / "index.csv").is_file():
        raise BundleBodyError("mocap corpus not found (expected index.csv there; pass --mocap)", where=str(mocap))
    return mocap


def _threads(threads: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    import torch

    torch.set_num_threads(threads)


@prior_app.command("fit")
def prior_fit(
    mocap: Optional[Path] = typer.Option(None, "--mocap", help="The shared mocap corpus folder (with index.csv)."),
    out: Path = typer.Option(PACKAGE_DATA, "--out", help="Where the two priors (+ .txt) are written."),
    plot: Path = typer.Option(REPO / "docs" / "prior_samples.png", "--plot", help="Where the sample plot is written."),
    no_cache: bool = typer.Option(False, "--no-cache", help="Re-retarget every sequence."),
) -> None:
    """Fit the pose priors pose_prior_cmu.npz and pose_prior_cmu_hdm05.npz (+ provenance) on the corpus."""
    _threads(1)
    try:
        import torch

        from bundlebody.body.anny import AnnyBody
        from bundlebody.prior.fit import build_priors, plot_samples
        from bundlebody.prior.gmm import GaussianMixture

        mocap_dir = _mocap(mocap)
        body = AnnyBody(dtype=torch.float64)
        summary = build_priors(mocap_dir, out, body=body, use_cache=not no_cache)
        plot_samples(GaussianMixture.load(Path(out) / "pose_prior_cmu.npz"), body, plot)
    except BundleBodyError as error:
        _fail(error)
    typer.echo(json.dumps(summary, indent=1))


@init_app.command("train")
def init_train(
    mocap: Optional[Path] = typer.Option(None, "--mocap", help="The shared mocap corpus folder (with index.csv)."),
    out: Path = typer.Option(PACKAGE_DATA / "lifter.pt", "--out", help="The weights file (its .txt provenance goes next to it)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Training steps (default: the shipped configuration's)."),
    batch: Optional[int] = typer.Option(None, "--batch", help="Samples per step."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the network and the data order."),
    threads: int = typer.Option(1, "--threads", min=1, max=2, help="torch threads (1 or 2)."),
) -> None:
    """Train the lifter on retargeted mocap seen by virtual cameras, evaluate it on the held-out split, write lifter.pt."""
    _threads(threads)
    from dataclasses import replace

    from bundlebody.init.train import TrainConfig, train_lifter

    cfg = TrainConfig(threads=threads)
    changes = {k: v for k, v in (("steps", steps), ("batch", batch), ("seed", seed)) if v is not None}
    cfg = replace(cfg, **changes)
    flags = "".join(f" --{k} {v}" for k, v in changes.items()) + (f" --threads {threads}" if threads != 1 else "")
    command = f"bundlebody init train{flags} (or: python -m bundlebody.cli_train init train{flags})"
    try:
        summary = train_lifter(_mocap(mocap), out, cfg, progress=lambda m: typer.echo(m), command=command)
    except BundleBodyError as error:
        _fail(error)
    typer.echo(json.dumps(summary, indent=1))


if __name__ == "__main__":  # pragma: no cover
    train_app()
