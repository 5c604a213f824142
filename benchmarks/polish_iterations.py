"""How many colored-ICP iterations the polish needs (issue #22): the polish's verdict, pose and time at
several iteration counts, from the same fine-stage pose.

For each pair the pipeline runs with ``fine.polish: none``; from its pose the polish
(:func:`gegs.registration.polish.colored_icp_polish`, the GT-free judge included) runs once per count.
Printed per pair: kept or refused, seconds, RTE (cm) and RRE (deg) of the pose the polish leaves (the
start when refused); then the verdict flips against the first count and the medians.

Splits: ``select`` (what chose ``fine.polish_iterations``: 7-Scenes frames 0-399, every 5th frame, 10 pairs
per overlap bin, plus 3 synthetic pairs per overlap bin), ``icl`` (ICL-NUIM clean_micro, 8 per bin), or any
``gegs bench`` spec (``shared``, ``7scenes-val``, ...).

    python benchmarks/polish_iterations.py [--split select] [--iterations 30,15,10]
"""

from __future__ import annotations

import argparse
import statistics
import time

from gegs import metrics
from gegs._malloc import tune_allocator
from gegs.bench.sources import load, resolve, rgbd_refs
from gegs.config import RegistrationConfig
from gegs.data import shared_data_dir
from gegs.pipeline import Pipeline
from gegs.registration.polish import colored_icp_polish


def refs_of(split: str, root):
    if split == "select":
        return (rgbd_refs(root / "7scenes_redkitchen" / "seq_0_499", "7scenes-train", frames=(0, 399), per_bin=10)
                + resolve(["synth:3"], root))
    if split == "icl":
        return rgbd_refs(root / "icl_nuim_livingroom1" / "clean_micro", "icl", per_bin=8)
    return resolve([split], root)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="select")
    ap.add_argument("--iterations", default="30,15,10")
    args = ap.parse_args()
    ks = [int(k) for k in args.iterations.split(",")]
    tune_allocator()
    root = shared_data_dir()
    pipe = Pipeline(RegistrationConfig.from_dict({"fine": {"polish": "none"}}))
    rows, secs = [], {k: [] for k in ks}
    for ref in refs_of(args.split, root):
        pair = load(ref)
        r = pipe.run(pair)
        if "fine" not in r.details:  # the gate ruled the pose out: no fine stage, no polish
            continue
        out = {}
        for k in ks:
            t = time.perf_counter()
            po = colored_icp_polish(pair.src.xyz, pair.src.rgb, pair.tgt.xyz, pair.tgt.rgb, r.transform, iterations=k)
            dt = time.perf_counter() - t
            e = metrics.evaluate_pose(po.T, pair.T_gt)
            out[k] = (po.kept, dt, 100 * e.rte_m, e.rre_deg)
            secs[k].append(dt)
        rows.append(out)
        print(f"{ref.id[-24:]:24s} " + " | ".join(f"{k}: {'kept' if v[0] else '-':4s} {v[1]:.2f}s {v[2]:6.3f}cm "
                                                  f"{v[3]:.4f}deg" for k, v in out.items()), flush=True)
    if not rows:
        print("no pair reached the polish")
        return 1
    for k in ks[1:]:
        flips = sum(r[k][0] != r[ks[0]][0] for r in rows)
        same = sum(abs(r[k][2] - r[ks[0]][2]) < 1e-3 and abs(r[k][3] - r[ks[0]][3]) < 1e-4 for r in rows)
        print(f"{k} vs {ks[0]} iterations: {flips} verdict flips, the same pose on {same} of {len(rows)} pairs")
    for k in ks:
        print(f"{k} iterations: kept {sum(r[k][0] for r in rows)} of {len(rows)}, median polish "
              f"{statistics.median(secs[k]):.3f} s, median RTE {statistics.median(r[k][2] for r in rows):.3f} cm, "
              f"median RRE {statistics.median(r[k][3] for r in rows):.4f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
