"""How tightly each method's pose, and the ground truth itself, lay the source on the target (a bench run).

Where a dataset's ground truth is good to a few centimetres (7-Scenes: KinectFusion poses), RRE / RTE
against it cannot rank poses closer than that. This reads a ``gegs bench --json`` result and scores
every method's pose and ``T_gt`` with the same ground-truth-free judge the fine stage's polish uses
(:class:`gegs.registration.verify.SurfaceResidual`: truncated point-to-plane and color residual on the
1 cm grid, lower is better). A ground truth that scores worse than a method's pose on most pairs is the
limit of that table, not the method.

    python benchmarks/gt_fit.py out/bench_shared/results.json [--methods gegs,ransac_gicp,ransac_cicp] [--only 7scenes-val]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from gegs.bench.runner import load_results
from gegs.bench.sources import PairRef, load
from gegs.geometry.neighbors import voxel_downsample
from gegs.registration.verify import SurfaceResidual


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results")
    ap.add_argument("--methods", default="gegs,ransac_gicp,ransac_cicp")
    ap.add_argument("--only", default="", help="pair ids starting with this (e.g. 7scenes-val)")
    ap.add_argument("--bin", default="", help="only this overlap bin (e.g. 3DMatch)")
    a = ap.parse_args()
    doc = load_results(a.results)
    methods = [m for m in a.methods.split(",") if m]
    rows = {(r["pair"], r["method"]): r for r in doc["rows"]}
    names = [*methods, "T_gt"]
    print("| pair | " + " | ".join(f"{m} RTE cm" for m in methods) + " | "
          + " | ".join(f"{m} p2pl" for m in names) + " | " + " | ".join(f"{m} color" for m in names) + " |")
    print("|---" * (1 + len(methods) + 2 * len(names)) + "|")
    best = {m: [0, 0] for m in names}
    n = 0
    for p in doc["pairs"]:
        ref = PairRef.from_dict(p)
        if not ref.id.startswith(a.only) or (a.bin and ref.bin != a.bin):
            continue
        if any((ref.id, m) not in rows or rows[(ref.id, m)].get("error") for m in methods):
            continue
        pair = load(ref)
        sx, sc = voxel_downsample(pair.src.xyz, pair.src.colors_or_grey(), 0.01)
        tx, tc = voxel_downsample(pair.tgt.xyz, pair.tgt.colors_or_grey(), 0.01)
        Ts = np.stack([np.asarray(rows[(ref.id, m)]["T"]) for m in methods] + [pair.T_gt])
        g, c = SurfaceResidual(sx, sc, tx, tc, tau=0.02, n_samples=40_000)(Ts)
        best[names[int(np.argmin(g))]][0] += 1
        best[names[int(np.argmin(c))]][1] += 1
        n += 1
        print(f"| {ref.id} | " + " | ".join(f"{100 * rows[(ref.id, m)]['rte_m']:.2f}" for m in methods) + " | "
              + " | ".join(f"{x:.4f}" for x in g) + " | " + " | ".join(f"{x:.4f}" for x in c) + " |")
    print(f"\nlowest point-to-plane / color residual of the {len(names)} poses, over {n} pairs: "
          + ", ".join(f"{m} {b[0]} / {b[1]}" for m, b in best.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
