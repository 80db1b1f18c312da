"""Fast keypoint path vs Anny's own forward, side by side in one process (one thread).

Prints, for T = 1 and 250 frames: keypoints only through the fast path, the fast path with its
analytic Jacobians (pose and shape), our full-mesh forward, and Anny's own forward and
forward+backward (vertices -> COCO regressor), in ms (best of N). Target: the fast path with
Jacobians at T = 250 is at least 10x faster than Anny's full forward+backward.

    python benchmarks/body_model.py [--repeats 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from bundlebody.body.anny import AnnyBody  # noqa: E402
from bundlebody.body.rig import rig_jacobians, rig_keypoints, subtree_matrix  # noqa: E402


def best_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    body = AnnyBody(dtype=torch.float32)
    anny = body._anny
    g = torch.Generator().manual_seed(0)
    rows = {}
    load = os.getloadavg()[0]
    for T in (1, 250):
        pose = 0.3 * torch.randn(T, len(body.optimised_bones), 3, generator=g)
        shape = 0.5 * torch.randn(6, generator=g)
        rig = body.keypoint_rig(shape).to(torch.float32)
        subtree = subtree_matrix(rig.parents)
        deltas = body.anny_pose_parameters(pose, None)
        phen = body.native_shape(shape)[None]

        def anny_forward():
            with torch.no_grad():
                body._coco(anny(pose_parameters=deltas, phenotype_kwargs=phen))

        def anny_forward_backward():
            d = deltas.clone().requires_grad_(True)
            p = phen.clone().requires_grad_(True)
            body._coco(anny(pose_parameters=d, phenotype_kwargs=p)).square().sum().backward()

        def fast_keypoints():
            with torch.no_grad():
                rig_keypoints(rig, pose)

        def fast_jacobians():
            with torch.no_grad():
                rig_jacobians(rig, pose, subtree=subtree)

        def fast_jacobians_with_rig():
            with torch.no_grad():
                rig_jacobians(body.keypoint_rig(shape).to(torch.float32), pose, subtree=subtree)

        def our_mesh():
            with torch.no_grad():
                body.forward(shape, pose)

        row = {
            "fast_keypoints_ms": best_ms(fast_keypoints, args.repeats),
            "fast_jacobians_ms": best_ms(fast_jacobians, args.repeats),
            "fast_jacobians_incl_rig_ms": best_ms(fast_jacobians_with_rig, args.repeats),
            "full_mesh_forward_ms": best_ms(our_mesh, args.repeats),
            "anny_forward_ms": best_ms(anny_forward, args.repeats),
            "anny_forward_backward_ms": best_ms(anny_forward_backward, args.repeats),
        }
        row["speedup_jacobians_vs_anny_fwd_bwd"] = row["anny_forward_backward_ms"] / row["fast_jacobians_incl_rig_ms"]
        rows[f"T={T}"] = row
    print(f"one thread, float32, best of {args.repeats}; load average at start {load:.2f}")
    header = f"{'':8}" + "".join(f"{k:>28}" for k in next(iter(rows.values())))
    print(header)
    for name, row in rows.items():
        print(f"{name:8}" + "".join(f"{v:28.2f}" for v in row.values()))
    ratio = rows["T=250"]["speedup_jacobians_vs_anny_fwd_bwd"]
    print(f"T=250: fast path with Jacobians (rig rebuilt for the shape, as the solver does) is {ratio:.1f}x faster "
          f"than Anny's forward+backward (target >= 10x: {'met' if ratio >= 10 else 'NOT met'})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "load_average": load}, fh, indent=2)


if __name__ == "__main__":
    main()
