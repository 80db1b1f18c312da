"""Weak supervision (issue 13, the paper's Table 2): does the lifter get better when fine-tuned on the data
engine's own pseudo-labels?

1. **pool** -- an unlabelled pool the base lifter never trained on: every sequence of the HDM05 actors other
   than the held-out ``dg`` (``bd``, ``bk``, ``mm``), seen by three seeded virtual cameras each with the
   ``detector`` observation model (10 fps unless ``--pool-fps``, <= 30 s), written as keypoint JSON exactly as
   ``bundlebody benchmark mocap PATHS --write-observations DIR`` writes them; their 3D is kept aside
   (``truth.npz``), used only by the oracle row. ``--pool-wrong-person F``: in that share of the takes (seeded)
   the track shows another person for a while, as an in-the-wild tracker does (``benchmarks/enorm_calibration.py``'s
   ``wrong person``, a contiguous quarter of the frames, or ``swap``, from the middle on: the take made before it,
   moved 150-350 px), the corruptions the paper's selection exists to reject; those frames get no truth.
   ``--pool-config TOML`` fits every pool build with those settings, ``--pool-enorm-threshold T`` selects at E_norm <= T
   (``dataset build --enorm-threshold``; e.g. the threshold ``benchmarks/enorm_calibration.py --config`` chose for them).
2. **build** -- ``bundlebody dataset build OBS --out POOL --keep-rejected --min-track-frames N`` (1 s: 10 at 10 fps; plus any ``--real`` dataset
   built the same way from real clips).
3. **train** -- ``bundlebody init train --pseudo-labels POOL ... --seed S --out L.pt`` for each row and seed
   (two at a time, one thread each):
   ``p10`` / ``p100`` (10% / 100% of the selected inlier frames; the paper's 300K vs 3M), ``nosel``
   (every observed frame of every track, no E_norm / inlier selection), ``full`` (root-centred 3D loss as
   well as PA), ``oracle`` (the same pool frames with their true 3D instead of the fit's: the ceiling),
   ``round2`` (the pool re-fitted from the ``p100`` seed-0 lifter, relabelled, fine-tuned again from the
   base; ``round3`` the same from the ``round2`` seed-0 lifter), ``replay`` (the control: the same
   fine-tuning with the pseudo-label terms weighted 0, so what the pseudo-labels add is ``p100`` against
   ``replay``, not against the base), ``half`` / ``quarter`` (``p100`` with the pseudo-label weights at
   0.5 / 0.25), ``halfreplay`` (0.5 with 512 mocap samples per step instead of 256: ``init train``'s defaults),
   ``noselhalfreplay`` (the same on every observed frame, no selection), ``quarterreplay`` (0.25 with 512;
   ``noselquarterreplay`` without selection), ``halfreplayprior`` / ``halfreplayprior03`` (``halfreplay`` with the
   pose prior's NLL of the rotations on the pseudo-labelled samples, ``PseudoConfig.w_prior`` 1e-3 / 3e-4;
   ``quarterreplayprior03``: ``quarterreplay`` with 3e-4),
   ``round2half`` / ``round3half`` (round 2's / 3's labels at 0.5), ``round2quarter`` (round 2's at 0.25),
   ``round2replay`` / ``round2replay4x`` (round 2's at 0.5 with 512 / 1024 mocap samples per step),
   ``round2quarterreplay`` (at 0.25 with 512), ``round2qrteacher`` (the same with the bone rotations held
   near the base lifter's on the pseudo-labelled samples, ``PseudoConfig.w_teacher`` 0.05; ``round2qrteacher01``: 0.01),
   ``noselround2quarterreplay`` (``round2quarterreplay`` on every observed frame), ``round2quarterreplayprior03`` (with
   ``w_prior`` 3e-4). ``--round2-from ROW``: round 2's
   pool is fitted from that row's seed-0 lifter instead of ``p100``'s (e.g. ``quarterreplay``); ``--round3-from ROW``
   the same for round 3 (default ``round2``), whose rows ``round3quarterreplay`` / ``round3quarterreplayprior03`` train
   as ``round2quarterreplay`` / ``round2quarterreplayprior03`` do.
4. **eval** -- each lifter (and the base) alone (``init``) and with bundle adjustment (``E_R+E_P+E_T``,
   ``h36m`` weights, weak perspective, the default prior), as ``bundlebody benchmark mocap --lifter``
   does, on: every HDM05 ``dg`` sequence (the pool's held-out domain: an actor not in the pool), the CMU
   held-out sequences of docs/benchmark_sequences.txt, and AIST++'s nine real cameras (gt observations).
5. **table** -- PA-MPJPE / MPJPE per row and set, mean and spread over seeds, change against the base.

Each stage caches its results in ``--work``; rerunning resumes.

    OMP_NUM_THREADS=1 python benchmarks/weak_supervision.py --work ws-work [--seeds 0,1,2] [--json docs/results_weak_supervision.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
BIN = Path(sys.executable).parent
POOL_ACTORS = ("hdm05_bd", "hdm05_bk", "hdm05_mm")
HELD_OUT_ACTOR = "hdm05_dg"
FPS, MAX_FRAMES = 10.0, 300  # the held-out sets' rate and length (and the pool's unless --pool-fps)
MAX_SECONDS = MAX_FRAMES / FPS
CAMERAS = 3  # virtual cameras per pool sequence (HDM05 takes are short: 2.3 s on average)
WRONG_PERSON = ("wrong person", "swap")  # --pool-wrong-person's corruptions (benchmarks/enorm_calibration.py)
MIN_TRACK_SECONDS = 1.0  # dataset build --min-track-frames at the pool's rate (10 at 10 fps; the default 25 drops most takes)
EVAL_ROWS = ("init", "E_R+E_P+E_T")
TRAIN_ROWS = {
    "p10": ["--pseudo-fraction", "0.1"],
    "p100": [],
    "nosel": ["--no-selection"],
    "full": ["--pseudo-loss", "full"],
    "oracle": None,  # this script's own fine-tuning on the truth
    "replay": None,  # the same fine-tuning with the pseudo-label terms weighted 0 (mocap replay only): the control
    "half": None,  # p100 with both pseudo-label weights 0.5 (the trade between the pool domain and the rest)
    "halfreplay": None,  # half with twice the mocap samples per step (init train --pseudo-labels' defaults)
    "noselhalfreplay": None,  # halfreplay without selection: every observed frame (init train --no-selection's labels)
    "quarter": None,  # the same at 0.25
    "quarterreplay": None,  # p100's labels at weight 0.25, twice the mocap samples per step (round2quarterreplay's settings)
    "noselquarterreplay": None,  # quarterreplay without selection: every observed frame
    "halfreplayprior": None,  # halfreplay with the pose prior's NLL of the rotations on pseudo samples (PseudoConfig.w_prior 1e-3)
    "halfreplayprior03": None,  # the same with w_prior 3e-4
    "quarterreplayprior03": None,  # quarterreplay with w_prior 3e-4
    "round2half": None,  # round2's labels at weight 0.5
    "round3half": None,  # round3's labels at weight 0.5
    "round2quarter": None,  # round2's labels at weight 0.25
    "round2replay": None,  # round2's labels at weight 0.5, twice the mocap samples per step (more replay)
    "round2replay4x": None,  # the same with four times the mocap samples per step
    "round2quarterreplay": None,  # round2's labels at weight 0.25, twice the mocap samples per step
    "round2qrteacher": None,  # round2quarterreplay with the bone rotations held near the base's on pseudo samples
    "round2qrteacher01": None,  # the same with the teacher term at 0.01
    "noselround2quarterreplay": None,  # round2quarterreplay without selection: every observed frame of round 2's pool
    "round2quarterreplayprior03": None,  # round2quarterreplay with the pose prior term (w_prior 3e-4)
    "round3quarterreplay": None,  # round 3's labels (--round3-from's lifter) at 0.25, 512 mocap samples per step
    "round3quarterreplayprior03": None,  # the same with w_prior 3e-4
    "round2": None,  # needs the p100 seed-0 lifter first (or --round2-from's)
    "round3": None,  # needs the round2 seed-0 lifter
}


TABLE_MOCAP_BATCH = 256
"""Synthesised mocap samples per fine-tuning step in the table's rows (next to 256 pseudo-labelled ones): the
value every row was measured with, kept when ``init train``'s default (``FINETUNE_CONFIG``) moved to 512."""


@dataclass(frozen=True)
class CustomRow:
    """A row this script fine-tunes itself: on the p100 labels (``roundK...`` rows: round K's), both pseudo-label
    weights at ``weight``, ``mocap_batch`` synthesised mocap samples per step (more replay: less forgetting of the
    base's training motion), ``teacher`` as ``PseudoConfig.w_teacher`` (0.05: the base training's ``w_rot``),
    ``selection`` False for every observed frame of every track instead of the selected inlier frames, ``prior`` as
    ``PseudoConfig.w_prior`` (the default pose prior's NLL of the rotations, nats above its floor: ~55 for the base
    lifter on the pool)."""

    weight: float
    mocap_batch: int = TABLE_MOCAP_BATCH
    teacher: float = 0.0
    selection: bool = True  # False: every observed frame of every track (the labels of --no-selection)
    prior: float = 0.0  # PseudoConfig.w_prior: the pose prior's NLL of the rotations on the pseudo-labelled samples


CUSTOM_ROWS = {
    "replay": CustomRow(0.0),
    "half": CustomRow(0.5),
    "halfreplay": CustomRow(0.5, 512),
    "noselhalfreplay": CustomRow(0.5, 512, selection=False),
    "quarter": CustomRow(0.25),
    "quarterreplay": CustomRow(0.25, 512),
    "noselquarterreplay": CustomRow(0.25, 512, selection=False),
    "halfreplayprior": CustomRow(0.5, 512, prior=1e-3),
    "halfreplayprior03": CustomRow(0.5, 512, prior=3e-4),
    "quarterreplayprior03": CustomRow(0.25, 512, prior=3e-4),
    "round2half": CustomRow(0.5),
    "round3half": CustomRow(0.5),
    "round2quarter": CustomRow(0.25),
    "round2replay": CustomRow(0.5, 512),
    "round2replay4x": CustomRow(0.5, 1024),
    "round2quarterreplay": CustomRow(0.25, 512),
    "round2qrteacher": CustomRow(0.25, 512, 0.05),
    "round2qrteacher01": CustomRow(0.25, 512, 0.01),
    "noselround2quarterreplay": CustomRow(0.25, 512, selection=False),
    "round2quarterreplayprior03": CustomRow(0.25, 512, prior=3e-4),
    "round3quarterreplay": CustomRow(0.25, 512),
    "round3quarterreplayprior03": CustomRow(0.25, 512, prior=3e-4),
}


def row_round(row: str) -> int:
    """The relabelling round whose labels ``row`` trains on: 2 for ``round2...`` and ``noselround2...`` rows, 3 for
    round 3's, else 1 (the pool fitted from the base lifter)."""
    name = row.removeprefix("nosel")
    return int(name[5]) if name.startswith(("round2", "round3")) else 1


ROUND_SOURCES = {2: "p100", 3: "round2"}
"""The row whose seed-0 lifter fits each relabelling round's pool unless ``--round2-from`` / ``--round3-from`` say
otherwise (and what a pool made before the source was stamped came from)."""


def round_source(work: Path, k: int, source: str) -> str:
    """``source``, the row whose seed-0 lifter fits round ``k``'s pool (``--round2-from`` / ``--round3-from``),
    checked against the one ``work``'s round-``k`` pool was fitted from (its stamp; :data:`ROUND_SOURCES` for a pool
    made before stamps): another one on the same folder is refused."""
    stamp = work / f"pool_round{k}_from.txt"
    if stamp.exists():
        kept = stamp.read_text().strip()
    elif (work / f"pool_round{k}" / "dataset.json").exists():
        kept = ROUND_SOURCES[k]
    else:
        return source
    if kept != source:
        raise SystemExit(f"{work} holds a round-{k} pool fitted from {kept}_s0; --round{k}-from {source} needs another --work")
    return kept


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def hdm05_files(mocap: Path, subjects: tuple[str, ...]) -> list[Path]:
    with open(mocap / "index.csv") as f:
        return [mocap / r["file"] for r in csv.DictReader(f) if r["source"] == "hdm05" and r["subject"] in subjects]


def _pool_part(args: tuple[list[tuple[int, str]], str, float, float]) -> dict[str, np.ndarray]:
    from dataclasses import replace

    from bundlebody.body.anny import AnnyBody
    from bundlebody.experiments.mocap_benchmark import make_benchmark_clip, write_observations
    from enorm_calibration import corrupt  # the in-the-wild corruptions E_norm was calibrated on

    items, obs, fps, wrong_person = args
    torch.set_num_threads(1)
    body = AnnyBody(dtype=torch.float64)
    truth = {}
    previous = None  # the bystander a corrupted clip shows: the take made before it
    for seed, path in items:
        clip = make_benchmark_clip(body, Path(path), "detector", fps, seed=seed, max_frames=round(MAX_SECONDS * fps))
        name = f"{clip.name}__cam{seed % CAMERAS}"
        valid, kind, own = clip.valid.copy(), "clean", clip.observations
        rng = np.random.default_rng(seed)
        if previous is not None and len(own) > 2 and rng.random() < wrong_person:
            kind = WRONG_PERSON[int(rng.integers(len(WRONG_PERSON)))]
            clip = replace(clip, observations=corrupt(own, previous, kind, rng))
            valid &= ~(clip.observations != own).any((1, 2))  # another person's frames have no truth of this one
        previous = own
        written = write_observations(clip, Path(obs) / "staging")
        os.replace(written, Path(obs) / f"{name}.json")
        truth[f"{name}/keypoints_3d"] = clip.retargeted_coco.astype(np.float32)
        truth[f"{name}/valid"] = valid
        truth[f"{name}/corruption"] = np.array(kind)
    return truth


def pool_setting(work: Path, name: str, requested: float, before: float, made: str = "truth.npz") -> float:
    """A pool setting (``fps``, ``wrong_person``, ``enorm_threshold``), written into ``work`` when the pool is made:
    a rerun keeps it, and a different value on an existing pool is refused (``before``: what a pool made before the
    stamp had, when ``made``, the file the setting shaped, exists without a stamp)."""
    stamp = work / f"pool_{name}.txt"
    if not stamp.exists():
        stamp.write_text(f"{before if (work / made).exists() else requested}\n")
    value = stamped(work, name)
    if value != requested:
        raise SystemExit(f"{work} holds a pool with {name} {value:g}; --pool-{name.replace('_', '-')} {requested:g} needs another --work")
    return value


def stamped(work: Path, name: str) -> float:
    """The pool setting :func:`pool_setting` wrote into ``work``."""
    return float((work / f"pool_{name}.txt").read_text())


def stage_pool(work: Path, mocap: Path, jobs: int, fps: float, wrong_person: float) -> None:
    if (work / "truth.npz").exists():
        return
    from multiprocessing import get_context

    files = hdm05_files(mocap, POOL_ACTORS)
    log(f"pool: {len(files)} HDM05 sequences of {', '.join(POOL_ACTORS)} through virtual cameras at {fps:g} fps")
    items = [(1000 + CAMERAS * i + k, str(f)) for i, f in enumerate(files) for k in range(CAMERAS)]
    parts = [items[k::jobs] for k in range(jobs)]
    with get_context("spawn").Pool(jobs) as pool:
        truths = pool.map(_pool_part, [(p, str(work / "obs"), fps, wrong_person) for p in parts])
    merged = {k: v for t in truths for k, v in t.items()}
    (work / "obs" / "staging").rmdir()
    np.savez_compressed(work / "truth.partial.npz", **merged)
    os.replace(work / "truth.partial.npz", work / "truth.npz")


def run(cmd: list[str], logfile: Path) -> None:
    log(" ".join(cmd[:3]) + " ... > " + logfile.name)
    with open(logfile, "w") as f:
        code = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if code != 0:
        raise SystemExit(f"failed ({code}): {' '.join(cmd)}; see {logfile}")


def pool_config(work: Path, given: Path | None) -> None:
    """``--pool-config``: the settings TOML every pool build is fitted with (``dataset build --config``), copied into
    ``work`` when given first; a rerun keeps it, and another file's settings on the same work folder are refused."""
    kept = work / "pool_config.toml"
    if given is None:
        return
    from bundlebody.config import fit_settings
    from bundlebody.errors import BundleBodyError

    try:
        fit_settings("h36m", None, given)  # the checks dataset build --config makes, before any pool work
    except BundleBodyError as error:
        raise SystemExit(f"--pool-config: {error}") from None
    text = given.read_text()
    if not kept.exists():
        if (work / "pool" / "dataset.json").exists():
            raise SystemExit(f"{work} holds a pool built without --pool-config; use another --work")
        kept.write_text(text)
    elif kept.read_text() != text:
        raise SystemExit(f"{work} holds a pool built with other settings ({kept}); --pool-config {given} needs another --work")


def build(work: Path, out: Path, workers: int, lifter: Path | None = None) -> None:
    if (out / "dataset.json").exists():
        return
    fps = stamped(work, "fps")
    cmd = [str(BIN / "bundlebody"), "dataset", "build", str(work / "obs"), "--out", str(out), "--workers", str(workers), "--keep-rejected",
           "--min-track-frames", str(round(MIN_TRACK_SECONDS * fps))]
    if (work / "pool_config.toml").exists():
        cmd += ["--config", str(work / "pool_config.toml")]
    threshold = stamped(work, "enorm_threshold")
    if threshold > 0:
        cmd += ["--enorm-threshold", f"{threshold:g}"]
    if lifter is not None:
        cmd += ["--lifter", str(lifter)]
    run(cmd, work / f"{out.name}.log")


def lifter_path(work: Path, row: str, seed: int) -> Path:
    return work / "lifters" / f"{row}_s{seed}.pt"


def train_command(work: Path, row: str, seed: int, datasets: list[Path], mocap: Path) -> list[str]:
    out = lifter_path(work, row, seed)
    if row in CUSTOM_ROWS or row == "oracle":
        return [sys.executable, __file__, "--work", str(work), "--mocap", str(mocap), "_custom", "--row", row, "--seed", str(seed),
                *sum((["--dataset", str(d)] for d in datasets), [])]  # fmt: skip
    flags = (TRAIN_ROWS[row] or []) + ["--pseudo-weight", "1", "--batch", str(TABLE_MOCAP_BATCH)]  # the table's rows: weight 1, 256 mocap
    data = [work / f"pool_{row}"] + datasets[1:] if row_round(row) > 1 else datasets
    return [str(BIN / "bundlebody"), "init", "train", *sum((["--pseudo-labels", str(d)] for d in data), []), *flags,
            "--mocap", str(mocap), "--seed", str(seed), "--out", str(out)]  # fmt: skip


def oracle_labels(work: Path, datasets: list[Path], seed: int):
    """Every observed frame of the pool's tracks with the sequence's true 3D (the retargeted body's COCO-17,
    camera frame) in place of the fit's; real-clip datasets (no truth) are left out."""
    import pyarrow.parquet as pq

    from bundlebody.training.pseudo_labels import read_pseudo_labels

    truth = np.load(work / "truth.npz")
    pool = datasets[0]
    labels = read_pseudo_labels([pool], selection=False, seed=seed)
    # read_pseudo_labels keeps shard order; recover (video, frame) for each kept row the same way.
    keys = []
    for shard in sorted((pool / "frames").glob("part-*.parquet")):
        t = pq.read_table(shard, columns=["video_id", "frame", "observed", "keypoints_2d", "keypoints_3d"]).to_pydict()
        for v, fr, ob, k2, k3 in zip(t["video_id"], t["frame"], t["observed"], t["keypoints_2d"], t["keypoints_3d"]):
            a2, a3 = np.asarray(k2, np.float32), np.asarray(k3, np.float32)
            if ob and np.isfinite(a3).all() and np.isfinite(a2).all() and (a2.reshape(17, 3)[:, 2] > 0).any():
                keys.append((v, int(fr)))
    if len(keys) != len(labels):
        raise SystemExit(f"oracle: {len(keys)} keys for {len(labels)} frames")
    clips = pq.read_table(pool / "clips.parquet", columns=["video_id", "source"]).to_pydict()
    stem = {v: Path(src).stem for v, src in zip(clips["video_id"], clips["source"])}  # video_id shortens long names
    target = labels.keypoints_3d.copy()
    keep = np.zeros(len(keys), bool)
    for i, (v, fr) in enumerate(keys):
        name = stem[v]
        k3, valid = truth[f"{name}/keypoints_3d"], truth[f"{name}/valid"]
        if fr < len(k3) and valid[fr]:
            target[i], keep[i] = k3[fr], True
    labels.keypoints_3d = target
    out = labels.subset(np.flatnonzero(keep))
    out.counts = [dict(c, dataset=c["dataset"] + " (oracle: true 3D)", frames_used=int(keep.sum())) for c in labels.counts]
    return out


def stage_custom(work: Path, mocap: Path, row: str, seed: int, datasets: list[Path]) -> None:
    """``oracle``: the pool's true 3D as labels; ``replay`` / ``half`` / ``quarter``: the p100 labels with both
    pseudo-label weights at ``CUSTOM_ROWS[row].weight`` (replay, weight 0: only the mocap replay and the
    fine-tuning schedule act, so what the pseudo-labels add is p100 - replay)."""
    from dataclasses import replace

    from bundlebody.training.pseudo_labels import read_pseudo_labels
    from bundlebody.training.lifter import FINETUNE_CONFIG, PseudoConfig, TrainConfig, finetune_lifter

    custom = CUSTOM_ROWS.get(row, CustomRow(1.0))  # the oracle: weight 1, the table's batch
    cfg = replace(TrainConfig(threads=1), **{**FINETUNE_CONFIG, "batch": custom.mocap_batch}, seed=seed)
    if row == "oracle":
        labels, pcfg = oracle_labels(work, datasets, seed), PseudoConfig(w_pa=1.0, w_2d=1.0)
    else:
        if row_round(row) > 1:
            datasets = [work / f"pool_round{row_round(row)}", *datasets[1:]]
        labels = read_pseudo_labels(datasets, selection=custom.selection, seed=seed)
        pcfg = PseudoConfig(w_pa=custom.weight, w_2d=custom.weight, w_teacher=custom.teacher, w_prior=custom.prior)
    finetune_lifter(mocap, lifter_path(work, row, seed), labels, cfg, pcfg, command=f"benchmarks/weak_supervision.py _custom --row {row} --seed {seed}")


def stage_train(work: Path, mocap: Path, items: list[tuple[str, int]], datasets: list[Path], jobs: int, workers: int,
                sources: dict[int, str] | None = None) -> None:
    """Fine-tune every ``(row, seed)`` of ``items`` not done yet, ``jobs`` at a time in the given order; the rows of
    relabelling round ``k`` (:func:`row_round`) after round ``k - 1``'s and a build of the pool fitted from
    :func:`round_source`'s seed-0 lifter."""
    (work / "lifters").mkdir(parents=True, exist_ok=True)

    def one(item):
        row, seed = item
        t0 = time.perf_counter()
        run(train_command(work, row, seed, datasets, mocap), work / "lifters" / f"{row}_s{seed}.log")
        (work / "lifters" / f"{row}_s{seed}.seconds").write_text(f"{time.perf_counter() - t0:.1f}\n")

    for k in (1, 2, 3):
        todo = [(r, s) for r, s in items if row_round(r) == k and not lifter_path(work, r, s).exists()]
        if not todo:
            continue
        if k > 1:
            row = round_source(work, k, (sources or ROUND_SOURCES)[k])
            source = lifter_path(work, row, 0)
            if not source.exists():
                raise SystemExit(f"round {k} is fitted from {source}: train that row (seed 0) first")
            (work / f"pool_round{k}_from.txt").write_text(row + "\n")  # stamped once the source is known to exist
            build(work, work / f"pool_round{k}", workers, lifter=source)
        with ThreadPoolExecutor(jobs) as ex:
            list(ex.map(one, todo))


# ------------------------------------------------------------------------------------------ evaluation
def eval_clips(body, mocap: Path):
    from bundlebody.experiments.mocap_benchmark import make_benchmark_clip
    from bundlebody.experiments.real_cameras import aist_view_clips

    sets = {}
    dg = hdm05_files(mocap, (HELD_OUT_ACTOR,))
    sets["HDM05 dg (pool domain, held out)"] = [make_benchmark_clip(body, f, "detector", FPS, seed=5000 + i, max_frames=MAX_FRAMES) for i, f in enumerate(dg)]
    listed = [Path(line.strip()) for line in (ROOT / "docs" / "benchmark_sequences.txt").read_text().splitlines() if line.strip()]
    cmu = [ROOT / p if not p.is_absolute() else p for p in listed if "/hdm05/" not in p.as_posix()]
    sets["CMU held out"] = [make_benchmark_clip(body, f, "detector", FPS, seed=i, max_frames=MAX_FRAMES) for i, f in enumerate(cmu)]
    aist = mocap / "npz" / "aistpp" / "aist_sample.npz"
    setting = mocap / "raw" / "aistpp" / "setting1.json"
    sets["AIST++ real cameras"] = [clip for _, clip in aist_view_clips(body, aist, setting, FPS)]
    return sets


def _eval_part(args: tuple[str, list[tuple[str, str | None]]]) -> dict:
    import functools
    import pickle

    from bundlebody.body.anny import AnnyBody
    from bundlebody.experiments.mocap_benchmark import average_rows, run_rows
    from bundlebody.init.lifter import lifter_initialisation
    from bundlebody.prior.files import load_pose_prior

    clips_file, lifters = args
    torch.set_num_threads(1)
    body = AnnyBody(dtype=torch.float64)
    prior = load_pose_prior()
    with open(clips_file, "rb") as f:
        sets = pickle.load(f)  # written by this script a moment ago (not user input)
    out = {}
    for name, path in lifters:
        init = functools.partial(lifter_initialisation, path=path)
        out[name] = {s: average_rows([run_rows(body, c, init, prior, EVAL_ROWS)[0] for c in clips]) for s, clips in sets.items()}
        log(f"evaluated {name}")
    return out


def stage_eval(work: Path, mocap: Path, jobs: int) -> dict:
    import pickle
    from multiprocessing import get_context

    clips_file = work / "eval_clips.pkl"
    if not clips_file.exists():
        from bundlebody.body.anny import AnnyBody

        log("eval: building the held-out clips")
        sets = eval_clips(AnnyBody(dtype=torch.float64), mocap)
        with open(clips_file.with_suffix(".partial"), "wb") as f:
            pickle.dump(sets, f)
        os.replace(clips_file.with_suffix(".partial"), clips_file)
    results_file = work / "eval.json"
    results = json.loads(results_file.read_text()) if results_file.exists() else {}
    lifters = [("base", None)] + [(p.stem, str(p)) for p in sorted((work / "lifters").glob("*.pt"))]
    todo = [item for item in lifters if item[0] not in results]
    if todo:
        parts = [todo[k::jobs] for k in range(jobs) if todo[k::jobs]]
        with get_context("spawn").Pool(len(parts)) as pool:
            for part in pool.map(_eval_part, [(str(clips_file), p) for p in parts]):
                results.update(part)
        results_file.write_text(json.dumps(results, indent=1))
    return results


# ------------------------------------------------------------------------------------- label quality
def label_quality(work: Path, dataset: Path, lifters: dict[str, str | None]) -> dict:
    """How good the pseudo-labels are, where the truth is known (the pool): PA-MPJPE (mm, COCO-17, the
    retargeted body's keypoints) of the fit's 3D on every observed frame, on the selected tracks' inlier
    frames (the training frames) and on the rejected tracks; and of each lifter's own prediction on the
    same frames (what BA adds over its initialiser is what the pseudo-labels can teach), also by E_norm bin."""
    import pyarrow.parquet as pq

    from bundlebody.body.anny import AnnyBody
    from bundlebody.body.rig import rig_keypoints
    from bundlebody.init.lifter import lifter_initialisation
    from bundlebody.training.pseudo_labels import pa_keypoint_loss
    from bundlebody.io.keypoints import read_keypoints

    torch.set_num_threads(1)
    truth = np.load(work / "truth.npz")
    clips = pq.read_table(dataset / "clips.parquet", columns=["video_id", "source", "track_id", "selected", "E_norm"]).to_pydict()
    source = dict(zip(clips["video_id"], clips["source"]))
    enorm = {(v, t): e for v, t, e in zip(clips["video_id"], clips["track_id"], clips["E_norm"])}
    selected = {(v, t) for v, t, s in zip(clips["video_id"], clips["track_id"], clips["selected"]) if s}
    frames: dict[str, list] = {}
    for shard in sorted((dataset / "frames").glob("part-*.parquet")):
        t = pq.read_table(shard, columns=["video_id", "track_id", "frame", "observed", "inlier", "keypoints_3d"]).to_pydict()
        for v, tr, fr, ob, inl, k3 in zip(t["video_id"], t["track_id"], t["frame"], t["observed"], t["inlier"], t["keypoints_3d"]):
            frames.setdefault(v, []).append((tr, fr, ob, inl, np.asarray(k3, np.float64).reshape(17, 3)))
    body = AnnyBody(dtype=torch.float64)
    rows = []  # (training frame, inlier, E_norm of its track, BA error, each lifter's error...)
    for v, items in frames.items():
        name = Path(source[v]).stem
        T, valid = truth[f"{name}/keypoints_3d"], truth[f"{name}/valid"]
        kp = torch.from_numpy(np.asarray(read_keypoints(Path(source[v])).best_person(), np.float64))
        predicted = []
        for path in lifters.values():
            init = lifter_initialisation(body, kp, path=path)
            rig = body.keypoint_rig(init.shape, "coco17", shape_derivatives=False).to(torch.float64)
            predicted.append(rig_keypoints(rig, init.pose).numpy())
        for tr, fr, ob, inl, k3 in items:
            if not ob or fr >= len(T) or not valid[fr] or not np.isfinite(k3).all():
                continue
            g = torch.from_numpy(T[fr].astype(np.float64))[None]
            err = lambda x: 1000 * float(pa_keypoint_loss(torch.from_numpy(x)[None], g)[0])  # noqa: E731
            rows.append(((v, tr) in selected and bool(inl), bool(inl), enorm[(v, tr)], err(k3), *[err(X[fr]) for X in predicted]))
    r = np.array(rows, dtype=np.float64)
    train, names = r[:, 0] > 0, list(lifters)
    out = {"frames": {"observed": int(len(r)), "training": int(train.sum()), "rejected_or_outlier": int((~train).sum())}}
    for label, m in (("observed", np.ones(len(r), bool)), ("training", train), ("rejected_or_outlier", ~train)):
        out[label] = {"BA": float(r[m, 3].mean()), **{n: float(r[m, 4 + i].mean()) for i, n in enumerate(names)}}
    out["by_enorm"] = []
    for th in (0.4, 0.45, 0.5, 0.55, 0.58, 0.65, 0.8):
        m = (r[:, 1] > 0) & (r[:, 2] <= th)  # inlier frames of tracks with E_norm <= th
        if m.any():
            out["by_enorm"].append({"threshold": th, "frames": int(m.sum()), "BA": float(r[m, 3].mean()),
                                    **{n: float(r[m, 4 + i].mean()) for i, n in enumerate(names)}})  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------- table
def table(results: dict, work: Path) -> dict:
    base = results["base"]
    sets = list(base)
    rows: dict[str, dict] = {"base": {}}
    names = sorted({k.rsplit("_s", 1)[0] for k in results if k != "base"}, key=lambda r: list(TRAIN_ROWS).index(r))
    lines = ["| lifter | seeds | " + " | ".join(f"{s}: lifter / lifter + BA" for s in sets) + " |", "|---" * (2 + len(sets)) + "|"]
    for row in ["base"] + names:
        keys = ["base"] if row == "base" else sorted(k for k in results if k.rsplit("_s", 1)[0] == row)
        cells, figures = [], {}
        for s in sets:
            per = {}
            for r in EVAL_ROWS:
                v = np.array([results[k][s][r]["pa_mpjpe_mm"] for k in keys])
                m = np.array([results[k][s][r]["mpjpe_mm"] for k in keys])
                b = base[s][r]["pa_mpjpe_mm"]
                per[r] = {"pa_mpjpe_mm": float(v.mean()), "pa_std": float(v.std()), "mpjpe_mm": float(m.mean()),
                          "change_pct": float(100 * (v.mean() / b - 1)), "seeds": [float(x) for x in v]}  # fmt: skip
            figures[s] = per
            fmt = lambda r: f"{per[r]['pa_mpjpe_mm']:.1f}" + (f" ± {per[r]['pa_std']:.1f}" if len(keys) > 1 else "") + (
                f" ({per[r]['change_pct']:+.1f}%)" if row != "base" else "")  # noqa: E731
            cells.append(f"{fmt('init')} / {fmt('E_R+E_P+E_T')}")
        rows[row] = {"keys": keys, "sets": figures}
        lines.append(f"| {row} | {len(keys)} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(text)
    return {"rows": rows, "markdown": text}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, default=Path("ws-work"))
    p.add_argument("--mocap", type=Path, default=SHARED / "mocap")
    p.add_argument("--seeds", default="0,1,2", help="the first must be 0 (round 2 starts from a seed-0 lifter)")
    p.add_argument("--rows", default=",".join(TRAIN_ROWS), help="training rows: " + ", ".join(TRAIN_ROWS))
    p.add_argument("--round2-from", default=ROUND_SOURCES[2], help="the round-1 row whose seed-0 lifter fits round 2's pool (stamped into --work)")
    p.add_argument("--round3-from", default=ROUND_SOURCES[3], help="the round-2 row whose seed-0 lifter fits round 3's pool (stamped into --work)")
    p.add_argument("--one-seed-rows", default="nosel,full,round3,half,quarter,round3half", help="rows trained with the first seed only (time)")
    p.add_argument("--real", type=Path, action="append", default=[], help="a dataset built from real clips (with --keep-rejected), added to the pool")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--stop-after", choices=["pool", "build", "train", "eval"], default=None)
    p.add_argument("--pool-fps", type=float, default=FPS, help="the pool's frame rate (the held-out sets stay at 10 fps)")
    p.add_argument("--pool-config", type=Path, default=None,
                   help="a settings TOML for the pool's fits (dataset build --config), e.g. [energy] init_trust_m = 0.03")
    p.add_argument("--pool-enorm-threshold", type=float, default=0.0,
                   help="dataset build --enorm-threshold for every pool build (0: build's calibrated default), e.g. one calibrated for --pool-config's energy")
    p.add_argument("--pool-wrong-person", type=float, default=0.0,
                   help="share of the pool's takes whose track shows another person for a while (a quarter of it, or from the middle on)")
    sub = p.add_subparsers(dest="internal")
    o = sub.add_parser("_custom")
    o.add_argument("--row", choices=["oracle", *CUSTOM_ROWS], required=True)
    o.add_argument("--seed", type=int, required=True)
    o.add_argument("--dataset", type=Path, action="append", default=[])
    a = p.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    if a.internal == "_custom":
        stage_custom(a.work, a.mocap, a.row, a.seed, a.dataset)
        return
    t0 = time.perf_counter()
    if not (0 < a.pool_fps <= 240):
        raise SystemExit(f"--pool-fps must be in (0, 240], got {a.pool_fps:g}")
    if not (0 <= a.pool_wrong_person <= 1):
        raise SystemExit(f"--pool-wrong-person must be in [0, 1], got {a.pool_wrong_person:g}")
    fps = pool_setting(a.work, "fps", a.pool_fps, FPS)
    wrong_person = pool_setting(a.work, "wrong_person", a.pool_wrong_person, 0.0)
    if not (math.isfinite(a.pool_enorm_threshold) and a.pool_enorm_threshold >= 0):
        raise SystemExit(f"--pool-enorm-threshold must be a finite number >= 0 (0: the default), got {a.pool_enorm_threshold:g}")
    pool_setting(a.work, "enorm_threshold", a.pool_enorm_threshold, 0.0, made="pool/dataset.json")
    pool_config(a.work, a.pool_config)
    stage_pool(a.work, a.mocap, a.jobs, fps, wrong_person)
    if a.stop_after == "pool":
        return
    build(a.work, a.work / "pool", a.workers)
    if a.stop_after == "build":
        return
    seeds = [int(s) for s in a.seeds.split(",")]
    rows = [r for r in a.rows.split(",") if r]
    one = set(a.one_seed_rows.split(","))
    datasets = [a.work / "pool", *a.real]
    items = [(r, s) for s in seeds for r in rows if s == seeds[0] or r not in one]  # every row's first seed first
    sources = {2: a.round2_from, 3: a.round3_from}
    stage_train(a.work, a.mocap, items, datasets, a.jobs, a.workers, sources)
    if a.stop_after == "train":
        return
    results = stage_eval(a.work, a.mocap, a.jobs)
    out = table(results, a.work)
    seconds = {p.stem: float(p.read_text()) for p in (a.work / "lifters").glob("*.seconds")}
    quality_file = a.work / "label_quality.json"
    quality = json.loads(quality_file.read_text()) if quality_file.exists() else {}
    for k in (1, 2, 3):
        pool = a.work / ("pool" if k == 1 else f"pool_round{k}")
        source = "base lifter" if k == 1 else f"{round_source(a.work, k, sources[k])}_s0"
        name = f"round {k} ({source}'s fits)"
        if name in quality or not (pool / "dataset.json").exists():
            continue
        log(f"label quality of {name} on the pool (truth known)")
        chosen: dict[str, str | None] = {"base lifter": None}
        if k > 1:  # the lifter these fits started from: what bundle adjustment added in this round
            chosen[source] = str(lifter_path(a.work, source.removesuffix("_s0"), 0))
        else:
            for row in ("p100", "oracle"):
                if lifter_path(a.work, row, 0).exists():
                    chosen[f"{row}_s0"] = str(lifter_path(a.work, row, 0))
        quality[name] = label_quality(a.work, pool, chosen)
        quality_file.write_text(json.dumps(quality, indent=1))
    summary = {"pool_actors": POOL_ACTORS, "held_out_actor": HELD_OUT_ACTOR, "fps": FPS, "max_frames": MAX_FRAMES, "pool_fps": fps, "pool_wrong_person": wrong_person,
               "pool_enorm_threshold": stamped(a.work, "enorm_threshold") or None,
               "pool_config": (a.work / "pool_config.toml").read_text() if (a.work / "pool_config.toml").exists() else None,
               "datasets": [str(d) for d in datasets], "pool": json.loads((a.work / "pool" / "dataset.json").read_text()).get("counts"),
               "train_seconds": seconds, "label_quality": quality, "eval": results, **out,
               "seconds": time.perf_counter() - t0}  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(summary, indent=1, default=str))


if __name__ == "__main__":
    main()
