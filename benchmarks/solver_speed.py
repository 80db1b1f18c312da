"""Structured LM vs the paper's L-BFGS on clips built from real motion, side by side in one process.

Each clip: a real mocap sequence from ../shared/data/mocap retargeted onto the default body model,
seen by a drifting weak-perspective camera (450 px frame), 3 px detection noise and 10% dropped
keypoints, initialised from a noisy per-frame estimate (0.08 rad per bone, 0.3 shape, 3% scale, 4 px).
Energy: the ``h36m`` preset with the shipped CMU pose prior. Both solvers run to convergence (LM: two
accepted steps in a row each gaining less than 1e-5 of max(|E|, decrease so far), its default; L-BFGS:
SciPy's relative reduction < 1e-9, the reference's usual rule), and the final energies are printed side
by side. One thread.

Prints per T: ms/frame of LM and L-BFGS, their ratio, final energies, iterations, peak RSS during
each solve, and LM's per-iteration cost split (Jacobian / assembly / solve / trial evaluation).

With ``--robust`` the same clips are fitted with the in-the-wild energy (paper §4, the ``kinetics``
preset: 5 px hinge, truncation at tau_R and tau_I, capped camera smoothness, no camera-scale penalty)
and each frame offers three detections to the inner min: the person, and two other people (the same
motion half a clip later, 110 px to either side); in 5% of the frames the tracked detection is one of
the others (a tracking switch), so the inner min has to switch back. Each frame's initial camera is
fitted to its tracked detection, as a per-frame initialiser does.

With ``--focal PX`` the detections are the perspective image of the body (``bundlebody.camera.project``
about the frame's centre; 450 px frame, the body ~2.25 m away at 450 px) and both solvers fit with that
perspective camera, as ``bundlebody fit VIDEO`` does by default.

``--baseline-floor 0`` also runs LM with ``SolverConfig.exact_curvature_floor`` 0 (exact Huber curvature after the
IRLS switch, the rule before the floor of 0.3) on the same problems in the same process, and prints both.

The solvers keep freed memory in the process (``bundlebody.solve.allocator``); ``--default-allocator`` leaves
glibc's malloc as it is. That setting is process-wide and one-way, so its baseline is a separate run: alternate
the two, e.g. ``for i in 1 2 3; do python benchmarks/solver_speed.py --frames 250 --lbfgs-max-frames 0;
python benchmarks/solver_speed.py --frames 250 --lbfgs-max-frames 0 --default-allocator; done``.

    python benchmarks/solver_speed.py [--frames 100 250 1000] [--lbfgs-max-frames 250] [--robust] [--focal PX] [--solve-baseline] [--baseline-floor 0] [--default-allocator] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.body.rig import rig_keypoints  # noqa: E402
from bundlebody.camera import fit_weak_perspective  # noqa: E402
from bundlebody.config import PRESETS, SolverConfig  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.eval.synthetic import make_clip  # noqa: E402
from bundlebody.motion.npz import read_npz  # noqa: E402
from bundlebody.motion.retarget import retarget  # noqa: E402
from bundlebody.prior.files import load_pose_prior  # noqa: E402
from bundlebody.solve import allocator  # noqa: E402
from bundlebody.solve.lbfgs import solve_lbfgs  # noqa: E402
from bundlebody.solve.blocks import damped, solve_arrow  # noqa: E402
from bundlebody.solve.lm import linearise, solve_lm  # noqa: E402
from bundlebody.solve.problem import BodyParams, make_problem  # noqa: E402

MOCAP = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap" / "npz"
# (file, fps): long enough for the clip length at that frame rate.
SEQUENCES = {
    100: ("cmu_usc_csci520/07_05.npz", 30.0),
    250: ("cmu_bvh11/131_02.npz", 30.0),
    1000: ("cmu_convseq2seq/train_directing_traffic_4.npz", 40.0),
}


class PeakRss:
    """Samples this process's resident memory every 5 ms while active (bytes)."""

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()

    def _rss(self) -> int:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self._rss())

    def __enter__(self) -> "PeakRss":
        self.peak = self._rss()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def build_problem(body, prior, T: int, seed: int = 0, robust: bool = False, focal: float | None = None):
    file, fps = SEQUENCES.get(T, SEQUENCES[1000])
    motion = read_npz(MOCAP / file)
    target = retarget(body, motion, fps=fps, max_frames=T)
    if target.num_frames < T:
        raise SystemExit(f"{file} at {fps} fps has only {target.num_frames} frames, need {T}")
    clip = make_clip(body, torch.as_tensor(target.pose, dtype=torch.float64), seed=seed, shape=torch.as_tensor(target.shape), focal_px=focal)
    if not robust:
        problem = make_problem(body, clip.keypoints_2d, clip.confidences, clip.init, PRESETS["h36m"], clip.image_size, prior=prior,
                               focal_px=focal)  # fmt: skip
        return problem, file, fps
    person = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)  # (T, K, 3)
    others = [person.roll(T // 2, 0).clone() for _ in range(2)]
    others[0][..., 0] += 110.0
    others[1][..., 0] -= 110.0
    candidates = torch.stack([person, *others], 1)  # (T, 3, K, 3)
    tracked = person.clone()
    switched = torch.rand(T, generator=torch.Generator().manual_seed(seed + 1)) < 0.05
    tracked[switched] = others[0][switched]
    # As a per-frame initialiser does (the lifter, the rest pose), each frame's camera is fitted to the
    # tracked detection (wrong where the track switched); the h36m clips keep make_clip's centred camera.
    rig = body.keypoint_rig(clip.init.shape, "coco17", shape_derivatives=False).to(torch.float64)
    X = rig_keypoints(rig, clip.init.pose)
    camera = fit_weak_perspective(X, tracked[..., :2], tracked[..., 2], default_scale=clip.init.camera[:, 0])
    init = BodyParams(clip.init.shape, clip.init.pose, camera)
    problem = make_problem(
        body, tracked[..., :2], tracked[..., 2], init, PRESETS["kinetics"], clip.image_size, prior=prior, candidates=candidates,
        focal_px=focal,
    )
    return problem, file, fps


def torch_thomas(system):
    """The block solve as it was before 2026-12-20 (torch operators per frame): the baseline of ``--solve-baseline``."""
    D, L, C = system.diagonal, system.lower, system.frame_shape
    T = D.shape[0]
    rhs = torch.cat([-system.gradient_frames[..., None], C], -1)
    D_t, L_t, rhs_t = D.unbind(0), L.transpose(1, 2).unbind(0), rhs.unbind(0)
    chol = [torch.linalg.cholesky(D_t[0])]
    coupling = []
    y = [torch.linalg.solve_triangular(chol[0], rhs_t[0], upper=False)]
    for t in range(1, T):
        F = torch.linalg.solve_triangular(chol[-1], L_t[t - 1], upper=False)
        chol.append(torch.linalg.cholesky(torch.addmm(D_t[t], F.T, F, alpha=-1.0)))
        coupling.append(F)
        y.append(torch.linalg.solve_triangular(chol[-1], torch.addmm(rhs_t[t], F.T, y[-1], alpha=-1.0), upper=False))
    x = [torch.linalg.solve_triangular(chol[-1].T, y[-1], upper=True)]
    for t in range(T - 2, -1, -1):
        x.append(torch.linalg.solve_triangular(chol[t].T, torch.addmm(y[t], coupling[t], x[-1], alpha=-1.0), upper=True))
    X = torch.stack(x[::-1])
    x_g, x_c = X[..., 0], X[..., 1:]
    schur = system.shape_shape - torch.einsum("tns,tnr->sr", C, x_c)
    db = torch.linalg.solve(schur, -system.gradient_shape - torch.einsum("tns,tn->s", C, x_g))
    return x_g - torch.einsum("tns,s->tn", x_c, db), db


def solve_baseline(problem, repeats: int = 5) -> dict:
    """ms per block solve of the damped system at the initialisation: ``solve_arrow`` against ``torch_thomas``
    (best of ``repeats``, alternating, same system), and their largest relative difference."""
    system = damped(linearise(problem, problem.init.to(torch.float64))[0], 1e-3, SolverConfig().min_diagonal,
                    SolverConfig().isotropic_damping)  # fmt: skip
    best = {"lapack": float("inf"), "torch": float("inf")}
    for _ in range(repeats):
        for name, fn in (("lapack", solve_arrow), ("torch", torch_thomas)):
            t0 = time.perf_counter()
            out = fn(system)
            best[name] = min(best[name], time.perf_counter() - t0)
            if name == "lapack":
                new = out
            else:
                old = out
    diff = float((new[0] - old[0]).abs().max() / old[0].abs().max())
    return {"solve_ms_lapack": 1000 * best["lapack"], "solve_ms_torch": 1000 * best["torch"],
            "solve_speedup": best["torch"] / best["lapack"], "solve_max_relative_difference": diff}  # fmt: skip


def run(solver, problem, config):
    with PeakRss() as memory:
        t0 = time.perf_counter()
        _, report = solver(problem, config=config)
        seconds = time.perf_counter() - t0
    return report, seconds, memory.peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, nargs="+", default=[100, 250, 1000])
    parser.add_argument("--lbfgs-max-frames", type=int, default=250, help="run the L-BFGS reference up to this T")
    parser.add_argument("--lm-long-iterations", type=int, default=150, help="cap of the LM run that chases the L-BFGS energy")
    parser.add_argument("--robust", action="store_true", help="the in-the-wild energy with three detections per frame")
    parser.add_argument("--focal", type=float, default=None, help="perspective camera of this focal length, px (default: weak perspective)")
    parser.add_argument("--solve-baseline", action="store_true", help="also time one block solve against the torch recursion it replaced")
    parser.add_argument("--default-allocator", action="store_true",
                        help="leave glibc's malloc thresholds as they are (the solvers keep freed memory otherwise: "
                             "bundlebody.solve.allocator); process-wide, so compare against a separate run")  # fmt: skip
    parser.add_argument("--baseline-floor", type=float, default=None,
                        help="also run LM with this SolverConfig.exact_curvature_floor (0: the exact curvature it "
                             "replaced) on the same clips, in the same process")  # fmt: skip
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    if args.default_allocator:
        os.environ[allocator.ENV] = "0"
    if args.baseline_floor is not None:
        try:
            SolverConfig(exact_curvature_floor=args.baseline_floor)  # checked before any clip is built
        except BundleBodyError as error:
            parser.error(f"--baseline-floor: {error}")
    torch.set_num_threads(1)
    body = AnnyBody()
    prior = load_pose_prior("cmu")
    config = SolverConfig(max_iterations=200)  # LM: its default stopping rule (relative change < 1e-6)
    lbfgs_config = SolverConfig(max_iterations=20000, relative_tolerance=1e-9)  # the reference: SciPy's 1e-9 rule
    results = []
    for T in args.frames:
        problem, file, fps = build_problem(body, prior, T, robust=args.robust, focal=args.focal)
        load = os.getloadavg()[0]
        lm_report, lm_s, lm_mem = run(solve_lm, problem, config)
        row = {
            "T": T, "sequence": file, "fps": fps, "load_average": load, "energy": ("kinetics+candidates" if args.robust else "h36m") + ("" if args.focal is None else f", perspective f={args.focal:g} px"),
            "lm_ms_per_frame": 1000 * lm_s / T, "lm_energy": lm_report.final_energy,
            "lm_iterations": len(lm_report.iterations), "lm_accepted": lm_report.accepted,
            "lm_rejected": lm_report.rejected, "lm_stop": lm_report.stop_reason,
            "lm_peak_rss_mb": lm_mem / 2**20, "initial_energy": lm_report.initial_energy,
            "lm_breakdown_ms_per_frame": {k: 1000 * v / T for k, v in lm_report.timing_breakdown().items()},
            "freed_memory_kept": allocator.keep_freed_memory(),
        }  # fmt: skip
        if args.baseline_floor is not None:
            base_report, base_s, _ = run(solve_lm, problem, replace(config, exact_curvature_floor=args.baseline_floor))
            row.update({"baseline_floor": args.baseline_floor, "baseline_ms_per_frame": 1000 * base_s / T,
                        "baseline_energy": base_report.final_energy, "baseline_iterations": len(base_report.iterations),
                        "baseline_rejected": base_report.rejected})  # fmt: skip
        if args.solve_baseline:
            row.update(solve_baseline(problem))
        if T <= args.lbfgs_max_frames:
            lb_report, lb_s, lb_mem = run(solve_lbfgs, problem, lbfgs_config)
            row.update({
                "lbfgs_ms_per_frame": 1000 * lb_s / T, "lbfgs_energy": lb_report.final_energy,
                "lbfgs_iterations": len(lb_report.iterations), "lbfgs_evaluations": lb_report.evaluations,
                "lbfgs_stop": lb_report.stop_reason, "lbfgs_peak_rss_mb": lb_mem / 2**20,
                "speedup": lb_s / lm_s, "lm_energy_le_lbfgs": lm_report.final_energy <= lb_report.final_energy * (1 + 1e-9),
                "lm_relative_gap_to_lbfgs": (lm_report.final_energy - lb_report.final_energy) / abs(lb_report.final_energy),
            })  # fmt: skip
            # How long LM needs to reach the L-BFGS reference's final energy (tolerance off, capped).
            long_config = SolverConfig(max_iterations=args.lm_long_iterations, relative_tolerance=0.0, gradient_tolerance=0.0)
            long_report, long_s, _ = run(solve_lm, problem, long_config)
            reached = next((i for i, r in enumerate(long_report.iterations) if r.energy <= lb_report.final_energy), None)
            if reached is not None:
                spent = sum(r.jacobian_s + r.assembly_s + r.solve_s + r.evaluate_s for r in long_report.iterations[: reached + 1])
                row.update({"lm_iterations_to_lbfgs_energy": reached + 1, "lm_ms_per_frame_to_lbfgs_energy": 1000 * spent / T,
                            "speedup_at_lbfgs_energy": lb_s / spent})  # fmt: skip
            row["lm_long_energy"] = long_report.final_energy
            row["lm_long_iterations"] = len(long_report.iterations)
        results.append(row)
        print(json.dumps(row), flush=True)
    print()
    print(f"{'T':>5} {'LM ms/f':>9} {'L-BFGS ms/f':>12} {'ratio':>7} {'E LM':>14} {'E L-BFGS':>14} {'it LM':>6} {'it LB':>6} {'RSS MB':>7} {'load':>5}")
    for r in results:
        lb = r.get("lbfgs_ms_per_frame")
        print(
            f"{r['T']:5d} {r['lm_ms_per_frame']:9.2f} {lb if lb is not None else float('nan'):12.1f} "
            f"{r.get('speedup', float('nan')):7.1f} {r['lm_energy']:14.6f} {r.get('lbfgs_energy', float('nan')):14.6f} "
            f"{r['lm_iterations']:6d} {r.get('lbfgs_iterations', 0):6d} {r['lm_peak_rss_mb']:7.0f} {r['load_average']:5.2f}"
        )
    for r in results:
        if "lm_relative_gap_to_lbfgs" in r:
            reach = r.get("lm_iterations_to_lbfgs_energy")
            tail = (f"LM reaches the L-BFGS energy after {reach} iterations, {r['lm_ms_per_frame_to_lbfgs_energy']:.2f} ms/frame "
                    f"({r['speedup_at_lbfgs_energy']:.0f}x faster than L-BFGS)" if reach else f"LM did not reach it in {r['lm_long_iterations']} iterations")
            print(f"T={r['T']}: LM at its default stop is {100 * r['lm_relative_gap_to_lbfgs']:+.4f}% vs L-BFGS's final energy; {tail}; "
                  f"LM after {r['lm_long_iterations']} iterations: {r['lm_long_energy']:.6f}")
    for r in results:
        if "baseline_floor" in r:
            print(f"T={r['T']}: curvature floor {config.exact_curvature_floor:g}: {r['lm_iterations']} iterations ({r['lm_rejected']} "
                  f"rejected), E {r['lm_energy']:.6f}, {r['lm_ms_per_frame']:.2f} ms/frame; floor {r['baseline_floor']:g}: "
                  f"{r['baseline_iterations']} ({r['baseline_rejected']}), E {r['baseline_energy']:.6f}, "
                  f"{r['baseline_ms_per_frame']:.2f} ms/frame; energy {100 * (r['lm_energy'] / r['baseline_energy'] - 1):+.4f}%")
    for r in results:
        b = r["lm_breakdown_ms_per_frame"]
        print(f"T={r['T']}: LM per-frame cost split (ms/frame): " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in b.items()))
    for r in results:
        if "solve_ms_lapack" in r:
            print(f"T={r['T']}: one block solve {r['solve_ms_lapack']:.1f} ms (LAPACK) vs {r['solve_ms_torch']:.1f} ms (torch recursion, "
                  f"the baseline): {r['solve_speedup']:.2f}x, largest relative difference {r['solve_max_relative_difference']:.1e}")
    by_T = {r["T"]: r for r in results}
    if 250 in by_T and 1000 in by_T:
        print(f"LM ms/frame at T=1000 / T=250: {by_T[1000]['lm_ms_per_frame'] / by_T[250]['lm_ms_per_frame']:.2f} (issue 17: <= 1.3)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
