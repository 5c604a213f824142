"""Fine-stage benchmark (issue: fine registration): GeGS refinement vs Open3D multi-scale colored ICP.

Tables, all measured in one run on this machine:

1. Perturbed starts: from the ground truth perturbed by (angle, translation), per pair and start:
   converged (RRE < 0.5 deg and RTE < 1 cm), final RRE / RTE, seconds, for GeGS fine with its default
   (photometric term 'auto': on only where geometry is degenerate, i.e. geometric only on these pairs),
   with the photometric term always on, and colored ICP from the same start.
2. The flat textured wall (gegs.data.synthetic.flat_wall_pair): photometric off / auto / on.

    python benchmarks/fine_refine.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from gegs.baselines import colored_icp
from gegs.config import RegistrationConfig
from gegs.data import shared_data_dir
from gegs.data.pairs import load_pair
from gegs.data.synthetic import flat_wall_pair
from gegs.geometry.se3 import perturb
from gegs.metrics import rre, rte
from gegs.pipeline import Pipeline

STARTS = {
    "icl_lr1_f0000_f0004_clean": [(2, 0.03), (5, 0.08), (10, 0.15)],
    "icl_lr1_f0000_f0004_noisy": [(2, 0.03), (5, 0.08), (10, 0.15)],
    "7scenes_redkitchen_f0008_f0018": [(15, 0.15), (20, 0.2), (30, 0.3)],
}


def converged(T, T_gt) -> bool:
    return rre(T, T_gt) < 0.5 and rte(T, T_gt) < 0.01


def fine_only(pair, T0, photometric: str):
    cfg = RegistrationConfig(coarse="none")
    cfg.fine.photometric = photometric
    cfg.fine.record_renders = False
    t0 = time.perf_counter()
    r = Pipeline(cfg).run(pair, init=T0)
    return r.transform, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="one start per pair")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    root = shared_data_dir()
    if root is None:
        print("shared data not found (GEGS_SHARED_DATA)", file=sys.stderr)
        return 2
    rows = []
    print(f"{'pair':32s} {'start':>11s} | {'GeGS default (auto)':>26s} | {'GeGS photometric on':>26s} | {'colored ICP':>26s}")
    for name, starts in STARTS.items():
        pair = load_pair(root / "pairs" / f"{name}.npz")
        for k, (a, t) in enumerate(starts[:1] if args.quick else starts):
            T0 = perturb(pair.T_gt, np.random.default_rng(args.seed + 1000 * k + a), a, t)
            cells = []
            for method in ("auto", "on", "cicp"):
                if method == "cicp":
                    b = colored_icp(pair.src, pair.tgt, T0)
                    T, sec = b.T, b.seconds
                else:
                    T, sec = fine_only(pair, T0, method)
                ok = converged(T, pair.T_gt)
                rows.append((name, a, t, method, ok, rre(T, pair.T_gt), rte(T, pair.T_gt), sec))
                cells.append(f"{'yes' if ok else 'NO ':3s} {rre(T, pair.T_gt):6.3f}° {1000 * rte(T, pair.T_gt):7.2f}mm {sec:4.1f}s")
            print(f"{name:32s} {a:3d}°/{100 * t:4.0f}cm | " + " | ".join(cells), flush=True)
    print()
    for method in ("auto", "on", "cicp"):
        sel = [r for r in rows if r[3] == method]
        print(f"{method:6s} converged {sum(r[4] for r in sel)}/{len(sel)}, mean {np.mean([r[7] for r in sel]):.2f} s")
    print()
    print("flat textured wall (geometry degenerate), start slid 7.2 cm / spun 2 deg:")
    for seed in (0, 1):
        pair, T0 = flat_wall_pair(seed)
        for method in ("off", "auto", "on"):
            T, sec = fine_only(pair, T0, method)
            print(f"  seed {seed} {method:6s} RRE {rre(T, pair.T_gt):6.3f}°  RTE {1000 * rte(T, pair.T_gt):7.2f} mm  {sec:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
