"""Calibrates the coarse stage's success gate (``RegistrationResult.success``) per matcher.

``success`` must say "this pose can be trusted": true for the pairs the coarse stage registers, false
for pairs it gets wrong and for clouds that do not overlap at all. This script runs each matcher with
the fine stage off on

- positives: the 7-Scenes validation pairs (frames 400..495, overlap >= 10%, as in
  ``learned_vs_fpfh.py``), synthetic seeds >= 9000 and the shared pairs of other scenes;
- negatives (no overlap, so no pose is right): 7-Scenes frames of the whole sequence whose overlap is
  below 1% (the same kitchen seen from elsewhere: the hardest case), 7-Scenes validation frames
  against clouds of other scenes, and synthetic clouds of unrelated seeds;

and records, per run, the statistics a gate can read without ground truth: inlier count, inlier
ratio, the overlap score of the pose (``details.overlap_score``) and how many superpoint patches the
inliers come from (``details.inlier_patches``). A run is "correct" when RRE < 15 deg and RTE < 30 cm.
It prints, per matcher, the false-accept rate (runs the gate passes whose pose is wrong) and the
recall (correct runs the gate passes) of the configured gate (``estimator.min_inliers``,
``min_inlier_ratio``, ``min_inlier_patches``, ``min_overlap``) and of a grid of alternatives; the
first grid row is the gate before this calibration (12 inliers, 5%, nothing else).

    python benchmarks/success_gate.py [--json out/success_gate.json] [--quick] [--from-json FILE]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from learned_vs_fpfh import shared_other_pairs, synthetic_pairs, validation_pairs  # noqa: E402

from gegs import metrics  # noqa: E402
from gegs.config import RegistrationConfig  # noqa: E402
from gegs.data import shared_data_dir  # noqa: E402
from gegs.pipeline import Pipeline  # noqa: E402
from gegs.types import Pair  # noqa: E402


def negative_pairs(root: Path, n_same: int = 40, n_synth: int = 10):
    """Pairs without any overlap: (group, Pair with T_gt None)."""
    from gegs.data.pairs import load_pair
    from gegs.data.rgbd import RGBDSequence, make_pair
    from gegs.data.synthetic import make_pair as synth

    seq = RGBDSequence.detect(root / "7scenes_redkitchen" / "seq_0_499")
    frames = list(seq.frames)
    rng = np.random.default_rng(0)
    found, tries = 0, 0
    while found < n_same and tries < 20 * n_same:
        tries += 1
        a, b = (int(x) for x in rng.choice(frames, 2, replace=False))
        p = make_pair(seq, a, b)
        if max(p.meta["overlap_src"], p.meta["overlap_tgt"]) < 0.01:
            found += 1
            yield "neg 7S no-overlap", Pair(p.src, p.tgt, None, {}, f"7S {a}-{b} (no overlap)")
    # not the nocolor_* (3DMatch) clouds: Predator's is 3DMatch's 7-scenes-redkitchen, the same kitchen,
    # and GeoTransformer's demo pair may be too, so they can truly overlap a 7-Scenes frame
    others = [load_pair(f) for f in sorted((root / "pairs").glob("*.npz"))
              if not f.name.startswith(("7scenes", "nocolor"))]
    val = [f for f in frames if f >= 400][::10]
    for k, f in enumerate(val):
        o = others[k % len(others)]
        p = make_pair(seq, f, f + 5 if f + 5 in seq.frames else f - 5)
        yield "neg cross-scene", Pair(p.src, o.tgt, None, {}, f"7S {f} vs {o.name}")
        yield "neg cross-scene", Pair(o.src, p.tgt, None, {}, f"{o.name} vs 7S {f}")
    for k in range(n_synth):
        a, b = synth(overlap=0.4, seed=9100 + k), synth(overlap=0.4, seed=9200 + k)
        yield "neg synth", Pair(a.src, b.tgt, None, {}, f"synth {9100 + k} vs {9200 + k}")


def run_rows(matchers, sources) -> list[dict]:
    pipes = {}
    for m in matchers:
        cfg = RegistrationConfig()
        cfg.matcher = m
        cfg.fine.enabled = False
        pipes[m] = Pipeline(cfg)
    rows, t0 = [], time.perf_counter()
    for k, (group, pair) in enumerate(sources):
        for m, pipe in pipes.items():
            res = pipe.run(pair)
            d = res.details
            ok = bool(pair.T_gt is not None and metrics.rre(res.transform, pair.T_gt) < 15
                      and metrics.rte(res.transform, pair.T_gt) < 0.3)
            rows.append({"group": group, "pair": pair.name, "matcher": m, "correct": ok,
                         "negative": group.startswith("neg"), "n_inliers": res.n_inliers,
                         "inlier_ratio": res.inlier_ratio, "overlap": d.get("overlap_score") or 0.0,
                         "patches": d.get("inlier_patches", 0), "n_matches": d.get("n_point_matches", 0),
                         "n_superpoints": min(d.get("n_superpoints", [0, 0])),
                         "gate_passed": bool(res.success)})
        if k % 20 == 0:
            print(f"{k + 1} pairs, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return rows


def rates(rows: list[dict], passed: np.ndarray) -> dict:
    correct = np.array([r["correct"] for r in rows])
    neg = np.array([r["negative"] for r in rows])
    wrong = ~correct
    return {"recall": float(passed[correct].mean()) if correct.any() else float("nan"),
            "false_accept": float(passed[wrong].mean()) if wrong.any() else float("nan"),
            "false_accept_negatives": float(passed[neg].mean()) if neg.any() else float("nan"),
            "n_correct": int(correct.sum()), "n_wrong": int(wrong.sum()), "n_negative": int(neg.sum())}


def gate(rows, min_inliers, min_ratio, min_patches, min_overlap) -> np.ndarray:
    return np.array([r["n_inliers"] >= min_inliers and r["inlier_ratio"] >= min_ratio and r["patches"] >= min_patches
                     and r["overlap"] >= min_overlap for r in rows])


def report(rows: list[dict]) -> None:
    for m in dict.fromkeys(r["matcher"] for r in rows):
        rs = [r for r in rows if r["matcher"] == m]
        cur = rates(rs, np.array([r["gate_passed"] for r in rs]))
        print(f"\n## {m}: configured gate: recall {cur['recall']:.1%} of {cur['n_correct']} correct, "
              f"false accepts {cur['false_accept']:.1%} of {cur['n_wrong']} wrong "
              f"({cur['false_accept_negatives']:.1%} of {cur['n_negative']} no-overlap pairs)")
        for key in ("n_inliers", "inlier_ratio", "patches", "overlap"):
            for label, sel in (("correct", lambda r: r["correct"]), ("wrong, overlapping",
                               lambda r: not r["correct"] and not r["negative"]), ("no overlap", lambda r: r["negative"])):
                v = np.array([r[key] for r in rs if sel(r)], dtype=float)
                if len(v):
                    q = np.percentile(v, [0, 5, 50, 95, 100])
                    print(f"  {key:13s} {label:19s} n={len(v):3d}  min {q[0]:.3g}  p5 {q[1]:.3g}  "
                          f"median {q[2]:.3g}  p95 {q[3]:.3g}  max {q[4]:.3g}")
        print("  | min_inliers | min_ratio | min_patches | min_overlap | recall | false accepts | no-overlap accepts |")
        print("  |---|---|---|---|---|---|---|")
        grid = [(12, 0.05, 0, 0.0)]  # the gate before this calibration
        grid += list(itertools.product((12,), (0.05,), (0, 20, 24, 28, 30), (0.0, 0.25, 0.3)))[1:]
        for mi, mr, mp, mo in grid:
            r = rates(rs, gate(rs, mi, mr, mp, mo))
            print(f"  | {mi} | {mr:.2f} | {mp} | {mo:.2f} | {r['recall']:.1%} | {r['false_accept']:.1%} | "
                  f"{r['false_accept_negatives']:.1%} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default="out/success_gate.json")
    ap.add_argument("--from-json", default="", help="report on rows saved by an earlier run")
    ap.add_argument("--quick", action="store_true", help="every 4th validation pair, fewer negatives")
    ap.add_argument("--matchers", default="fpfh,learned")
    args = ap.parse_args()
    if args.from_json:
        report(json.loads(Path(args.from_json).read_text())["rows"])
        return 0
    root = shared_data_dir()
    if root is None:
        print("the shared data folder was not found (GEGS_SHARED_DATA)", file=sys.stderr)
        return 2
    val = list(validation_pairs(root))
    sources = (val[::4] if args.quick else val) + list(synthetic_pairs(3 if args.quick else 10))
    sources += list(shared_other_pairs(root))
    sources += list(negative_pairs(root, n_same=10 if args.quick else 40, n_synth=3 if args.quick else 10))
    rows = run_rows(args.matchers.split(","), sources)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"rows": rows}, indent=1))
    report(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
