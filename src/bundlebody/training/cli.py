"""Commands that rebuild the shipped learned files: ``bundlebody prior fit`` and ``bundlebody init train``.

Two typer sub-apps, wired into the main CLI as ``app.add_typer(prior_app, name="prior")`` and
``app.add_typer(init_app, name="init")``:

* ``prior_app`` / ``fit``: the pose priors ``pose_prior_cmu*.npz`` (+ ``.txt``) and
  ``docs/prior_samples.png`` (``bundlebody.training.prior.build_priors``; the same outputs as
  ``scripts/fit_prior.py``);
* ``init_app`` / ``train``: the lifter ``lifter.pt`` (+ ``lifter.txt``) (``bundlebody.training.lifter``).

Both read the shared mocap corpus (``--mocap``, default ``../shared/data/mocap`` next to the repository)
and cache retargeted sequences under bundlebody's cache folder.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer

from bundlebody.cli_common import fail
from bundlebody.errors import BundleBodyError

REPO = Path(__file__).resolve().parents[3]
DEFAULT_MOCAP = REPO.parent / "shared" / "data" / "mocap"
PACKAGE_DATA = Path(__file__).resolve().parents[1] / "data"

prior_app = typer.Typer(help="The joint-angle prior E_J (pose_prior_cmu*.npz).", no_args_is_help=True, add_completion=False)
init_app = typer.Typer(help="The per-frame initialiser (the lifter, lifter.pt).", no_args_is_help=True, add_completion=False)
train_app = typer.Typer(help="Rebuild bundlebody's learned files.", no_args_is_help=True, add_completion=False)
train_app.add_typer(prior_app, name="prior")
train_app.add_typer(init_app, name="init")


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
        from bundlebody.training.prior import build_priors, plot_samples
        from bundlebody.prior.files import load_gaussian_mixture

        mocap_dir = _mocap(mocap)
        body = AnnyBody(dtype=torch.float64)
        summary = build_priors(mocap_dir, out, body=body, use_cache=not no_cache)
        plot_samples(load_gaussian_mixture(Path(out) / "pose_prior_cmu.npz"), body, plot)
    except BundleBodyError as error:
        fail(error)
    typer.echo(json.dumps(summary, indent=1))


@init_app.command("train")
def init_train(
    mocap: Optional[Path] = typer.Option(None, "--mocap", help="The shared mocap corpus folder (with index.csv)."),
    out: Path = typer.Option(PACKAGE_DATA / "lifter.pt", "--out", help="The weights file (its .txt provenance goes next to it)."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, max=10_000_000, help="Training steps (default: the shipped configuration's)."),
    batch: Optional[int] = typer.Option(None, "--batch", min=1, max=65_536, help="Samples per step (with --pseudo-labels: mocap samples per step, default 512, next to 256 pseudo-labelled ones)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the network and the data order."),
    threads: int = typer.Option(1, "--threads", min=1, max=2, help="torch threads (1 or 2)."),
    pseudo_labels: Optional[list[Path]] = typer.Option(None, "--pseudo-labels", help="A dataset from `bundlebody dataset build` to fine-tune on (repeat for several): its selected inlier frames, detections as input, bundle-adjusted 3D as target."),
    pseudo_fraction: float = typer.Option(1.0, "--pseudo-fraction", help="Use this fraction of the pseudo-labelled frames (seeded)."),
    pseudo_loss: str = typer.Option("pa", "--pseudo-loss", help="pa (Procrustes-aligned 3D only + 2D, the paper's Table 4) | full (also root-centred 3D)."),
    pseudo_weight: float = typer.Option(0.5, "--pseudo-weight", help="Weight of the pseudo-label terms against the mocap replay's (0.5: measured in docs/RESULTS.md, 'Weak supervision')."),
    pseudo_teacher: float = typer.Option(0.0, "--pseudo-teacher", help="Hold the bone rotations near the starting lifter's on the pseudo-labelled frames with this weight (0: off; measured in docs/RESULTS.md, 'Weak supervision')."),
    pseudo_prior: float = typer.Option(0.0, "--pseudo-prior", help="Weigh the default pose prior's negative log-likelihood of the rotations on the pseudo-labelled frames by this (0: off; 3e-4 measured in docs/RESULTS.md, 'The pool fitted with the lifter's trust')."),
    no_selection: bool = typer.Option(False, "--no-selection", help="Every stored frame of every track, not just selected inlier frames (needs a dataset built with --keep-rejected)."),
    init_from: Optional[Path] = typer.Option(None, "--init-from", help="Lifter to start from (default with --pseudo-labels: the shipped one; fine-tuning)."),
) -> None:
    """Train the lifter on retargeted mocap seen by virtual cameras, evaluate it on the held-out split, write lifter.pt.
    With --pseudo-labels: fine-tune a lifter on the data engine's bundle-adjusted frames (weak supervision)."""
    _threads(threads)
    changes = {k: v for k, v in (("steps", steps), ("batch", batch), ("seed", seed)) if v is not None}
    if pseudo_labels or init_from is not None:
        pseudo = PseudoFlags(tuple(pseudo_labels or ()), pseudo_fraction, pseudo_loss, no_selection, init_from, pseudo_weight, pseudo_teacher,
                            pseudo_prior)  # fmt: skip
        _init_finetune(mocap, out, changes, threads, pseudo)
        return
    from dataclasses import replace

    from bundlebody.training.lifter import TrainConfig, train_lifter

    cfg = replace(TrainConfig(threads=threads), **changes)
    flags = "".join(f" --{k} {v}" for k, v in changes.items()) + (f" --threads {threads}" if threads != 1 else "")
    command = f"bundlebody init train{flags} (or: python -m bundlebody.training.cli init train{flags})"
    try:
        summary = train_lifter(_mocap(mocap), out, cfg, progress=lambda m: typer.echo(m), command=command)
    except BundleBodyError as error:
        fail(error)
    typer.echo(json.dumps(summary, indent=1))


@dataclass(frozen=True)
class PseudoFlags:
    """``init train``'s fine-tuning options, as given: the datasets (``--pseudo-labels``), ``--pseudo-fraction``,
    ``--pseudo-loss``, ``--no-selection``, ``--init-from``, ``--pseudo-weight``, ``--pseudo-teacher`` and ``--pseudo-prior``."""

    datasets: tuple[Path, ...]
    fraction: float = 1.0
    loss: str = "pa"
    no_selection: bool = False
    init_from: Path | None = None
    weight: float = 0.5
    teacher: float = 0.0
    prior: float = 0.0

    def check(self) -> None:
        """A :class:`BundleBodyError` naming the option unless every one is usable."""
        if not self.datasets:
            raise BundleBodyError("--init-from fine-tunes on pseudo-labels: give --pseudo-labels DATASET", where="--init-from")
        if self.loss not in ("pa", "full"):
            raise BundleBodyError(f"must be pa or full, got {self.loss!r}", where="--pseudo-loss")
        if not (math.isfinite(self.weight) and self.weight > 0):
            raise BundleBodyError(f"must be a finite positive number, got {self.weight}", where="--pseudo-weight")
        if not (math.isfinite(self.teacher) and self.teacher >= 0):
            raise BundleBodyError(f"must be a finite number >= 0, got {self.teacher}", where="--pseudo-teacher")
        if not (math.isfinite(self.prior) and self.prior >= 0):
            raise BundleBodyError(f"must be a finite number >= 0, got {self.prior}", where="--pseudo-prior")

    def flags(self) -> str:
        """The options as a command line would give them (defaults left out but the weight), for the provenance."""
        text = "".join(f" --pseudo-labels {d}" for d in self.datasets) + (f" --pseudo-fraction {self.fraction:g}" if self.fraction != 1.0 else "")
        text += (f" --pseudo-loss {self.loss}" if self.loss != "pa" else "") + (" --no-selection" if self.no_selection else "")
        text += f" --pseudo-weight {self.weight:g}" + (f" --pseudo-teacher {self.teacher:g}" if self.teacher else "")
        text += f" --pseudo-prior {self.prior:g}" if self.prior else ""
        return text + (f" --init-from {self.init_from}" if self.init_from else "")


def _init_finetune(mocap, out: Path, changes: dict, threads: int, pseudo: PseudoFlags) -> None:
    """``init train --pseudo-labels``: fine-tuning on pseudo-labels (``bundlebody.training.lifter.finetune_lifter``);
    ``changes``: the ``TrainConfig`` fields given on the command line (steps, batch, seed)."""
    from dataclasses import replace

    from bundlebody.training.pseudo_labels import read_pseudo_labels
    from bundlebody.training.lifter import FINETUNE_CONFIG, PseudoConfig, TrainConfig, finetune_lifter

    try:
        pseudo.check()
        if out.resolve() == (PACKAGE_DATA / "lifter.pt").resolve():
            raise BundleBodyError("fine-tuning does not overwrite the shipped lifter; give --out PATH", where="--out")
        cfg = replace(replace(TrainConfig(threads=threads), **FINETUNE_CONFIG), **changes)
        labels = read_pseudo_labels(list(pseudo.datasets), selection=not pseudo.no_selection, fraction=pseudo.fraction, seed=cfg.seed)
        command = f"bundlebody init train{pseudo.flags()}" + "".join(f" --{k} {v}" for k, v in changes.items()) + f" --out {out}"
        config = PseudoConfig(loss=pseudo.loss, w_pa=pseudo.weight, w_2d=pseudo.weight, w_full=pseudo.weight, w_teacher=pseudo.teacher,
                              w_prior=pseudo.prior)  # fmt: skip
        summary = finetune_lifter(_mocap(mocap), out, labels, cfg, config, pseudo.init_from, progress=lambda m: typer.echo(m), command=command)
    except BundleBodyError as error:
        fail(error)
    summary.pop("history", None)
    typer.echo(json.dumps(summary, indent=1))


if __name__ == "__main__":  # pragma: no cover
    train_app()
