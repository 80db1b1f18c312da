"""Rebuild the shipped std17 joint conventions (src/bundlebody/data/std17_conventions_*.npz + .txt) and
docs/results_conventions.json: each mocap source's joint definitions, fitted on its training sequences only.

    .venv/bin/python scripts/fit_conventions.py [--mocap ../shared/data/mocap]

Prints, per source, the retargeted truth's distance to the raw joints (MPJPE and PA-MPJPE over the 12 limb
joints, hips aligned, mm) on the training and the held-out sequences, without and with the convention: the
benchmark's floor. Retargeted sequences come from the prior's cache (``retargeted/``).
"""

from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
CMU_SOURCES = ("cmu_bvh11", "cmu_usc_csci520", "cmu_isaacgymenvs_fbx", "cmu_convseq2seq", "cmu_daz_retargeted")
HDM05_SOURCES = ("hdm05",)


def floor(samples, convention, apply):
    """(MPJPE, PA-MPJPE, frames) of the retargeted truth against the raw limb joints, hips aligned, mm."""
    import numpy as np

    from bundlebody.body.model import LIMB12_STD17
    from bundlebody.eval import metrics

    limbs = list(LIMB12_STD17)
    e, p = [], []
    for orientations, keypoints, targets in samples:
        y = keypoints if convention is None else apply(orientations, keypoints, convention)
        gt = targets - targets[:, [1, 5]].mean(1, keepdims=True)
        pr = y - y[:, [1, 5]].mean(1, keepdims=True)
        valid = np.isfinite(gt[:, limbs]).all(-1)
        e.append(1000 * metrics.mpjpe(pr[:, limbs], gt[:, limbs], valid, align="none"))
        p.append(1000 * metrics.pa_mpjpe(pr[:, limbs], gt[:, limbs], valid))
    e, p = np.concatenate(e), np.concatenate(p)
    return {"mpjpe_mm": round(float(np.nanmean(e)), 1), "pa_mpjpe_mm": round(float(np.nanmean(p)), 1), "frames": int(np.isfinite(e).sum())}


def moved(orientations, keypoints, convention):
    """The keypoints moved by the convention (the same sum :func:`apply_convention` puts in the rig)."""
    import numpy as np

    y = keypoints.copy()
    for k, (bones, offsets) in enumerate(zip(convention.bones, convention.offsets)):
        for b, o in zip(bones, offsets):
            if b >= 0:
                y[:, k] += np.einsum("nxy,y->nx", orientations[:, b], o)
    return y


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from bundlebody.body.anny import AnnyBody
    from bundlebody.body.conventions import convention_bones, fit_convention
    from bundlebody.body.model import STD17_FLIP
    from bundlebody.motion.conventions import convention_sample, save_conventions
    from bundlebody.motion.npz import read_npz
    from bundlebody.motion.retarget import camera_targets
    from bundlebody.training.corpus import HELD_OUT_SUBJECTS, RETARGET_VERSION, SOURCE_SETTINGS, is_held_out, read_index, retarget_entry, select_sequences

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mocap", type=Path, default=ROOT.parent / "shared" / "data" / "mocap")
    parser.add_argument("--out", type=Path, default=ROOT / "src" / "bundlebody" / "data")
    parser.add_argument("--results", type=Path, default=ROOT / "docs" / "results_conventions.json")
    args = parser.parse_args()
    warnings.simplefilter("ignore")  # the corpus's documented std17 repairs warn
    body = AnnyBody(dtype=torch.float64)
    bones = convention_bones(body.keypoint_rig(torch.zeros(body.shape_dim, dtype=torch.float64), "std17", shape_derivatives=False))
    entries = select_sequences(read_index(args.mocap), CMU_SOURCES + HDM05_SOURCES)
    results: dict[str, dict] = {}
    fitted = {}
    for source in CMU_SOURCES + HDM05_SOURCES:
        split: dict[str, list] = {"training": [], "held_out": []}
        files: dict[str, list[str]] = {"training": [], "held_out": []}
        for e in (e for e in entries if e.source == source):
            r = retarget_entry(body, args.mocap, e)
            fps, max_frames, _ = SOURCE_SETTINGS[source]
            motion = read_npz(args.mocap / e.file)
            raw, glitch, _ = camera_targets(motion, fps=min(fps, motion.fps), max_frames=max_frames)
            side = "held_out" if is_held_out(e) else "training"
            split[side].append(convention_sample(body, r, raw, glitch))
            files[side].append(e.file)
        convention = fit_convention(source, "std17", bones, split["training"], STD17_FLIP)
        fitted[source] = convention
        results[source] = {
            side: {"sequences": len(split[side]), "without": floor(split[side], None, moved), "with": floor(split[side], convention, moved)}
            for side in split if split[side]
        }
        print(source, json.dumps(results[source]), flush=True)

    def provenance(sources, licence):
        lines = [
            "std17 joint conventions for Anny (bundlebody.body.conventions), one per mocap source: where each source's",
            "skeleton puts its std17 joints relative to Anny's bone heads, as two constant offsets per joint (its bone's",
            "frame and the parent's; left/right mirrored), fitted by least squares on the retargeted TRAINING sequences",
            f"of the fixed split only (bundlebody.training.prior.is_held_out; retargeting {RETARGET_VERSION}).",
            f"Licence of the data fitted on: {licence}. Rebuild: python scripts/fit_conventions.py",
            "",
            "Retargeted truth vs raw joints, 12 limb joints, hips aligned, mm (MPJPE / PA-MPJPE), without -> with:",
        ]
        for s in sources:
            for side, r in results[s].items():
                lines.append(f"  {s} {side} ({r['sequences']} sequences, {r['with']['frames']} frames): "
                             f"{r['without']['mpjpe_mm']} / {r['without']['pa_mpjpe_mm']} -> {r['with']['mpjpe_mm']} / {r['with']['pa_mpjpe_mm']}")
        return "\n".join(lines)

    save_conventions(args.out / "std17_conventions_cmu.npz", {s: fitted[s] for s in CMU_SOURCES}, provenance(CMU_SOURCES, "CMU mocap terms"))
    held = ", ".join(HELD_OUT_SUBJECTS["hdm05"])
    save_conventions(args.out / "std17_conventions_hdm05.npz", {s: fitted[s] for s in HDM05_SOURCES},
                     provenance(HDM05_SOURCES, f"CC BY-SA 3.0 (HDM05; held-out actor {held} not used)"))
    args.results.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
