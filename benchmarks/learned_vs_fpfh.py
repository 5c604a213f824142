"""Learned GeGS-PCR matcher vs the training-free matcher (issue #9's table), measured in one run.

Pairs:
- validation: every pair among 7-Scenes redkitchen frames 400..495 (every 5th frame) whose
  3DMatch-convention overlap (full-resolution points at 2.5 cm, 3.75 cm radius, smaller side) is at
  least 10%, split into >= 30% and 10-30%. The network never trains on frames >= 400;
- synthetic evaluation seeds (>= 9000) at overlaps 0.15 and 0.4;
- the shared pairs from other scenes (ICL-NUIM living room, Open3D fragments, 3DMatch demo pairs
  without color): generalization beyond the kitchen the network trains on.

Both matchers run the same coarse stage (LGR, eq. 6-9) with the fine stage off, interleaved per pair.
Per bin: IR (point matches within 10 cm, eq. 25), FMR (IR >= 5%), RR (RRE < 15 deg and RTE < 30 cm),
median RRE / RTE over all pairs of the bin, PIR (superpoint matches whose patches have a point pair
within 5 cm, eq. 29), and the model time (the pipeline's "matching" stage: features + network +
matching; for fpfh, FPFH + color descriptors + matching).

    python benchmarks/learned_vs_fpfh.py [--weights CKPT] [--json out/learned_vs_fpfh.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gegs import metrics
from gegs.config import RegistrationConfig
from gegs.data import shared_data_dir
from gegs.events import Correspondences
from gegs.pipeline import Pipeline
from gegs.registration.superpoints import build_superpoints


def validation_pairs(root: Path, first: int = 400, last: int = 499, stride: int = 5, min_overlap: float = 0.1):
    from gegs.data.rgbd import RGBDSequence, make_pair

    seq = RGBDSequence.detect(root / "7scenes_redkitchen" / "seq_0_499")
    ids = [f for f in seq.frames if first <= f <= last][::stride]
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            p = make_pair(seq, ids[a], ids[b])
            o = min(p.meta["overlap_src"], p.meta["overlap_tgt"])
            if o >= min_overlap:
                yield ("7S val >=30%" if o >= 0.3 else "7S val 10-30%"), p


def synthetic_pairs(n: int):
    from gegs.data.synthetic import make_pair

    for ov in (0.15, 0.4):
        for k in range(n):
            yield f"synth {ov:.2f}", make_pair(overlap=ov, seed=9000 + k)


def shared_other_pairs(root: Path):
    from gegs.data.pairs import load_pair

    for f in sorted((root / "pairs").glob("*.npz")):
        if not f.name.startswith("7scenes"):
            yield "other scenes", load_pair(f)


def run_one(pipe: Pipeline, pair, events: list) -> dict:
    events.clear()
    t0 = time.perf_counter()
    res = pipe.run(pair)
    wall = time.perf_counter() - t0
    T_gt = pair.T_gt
    pts = next((e for e in events if isinstance(e, Correspondences) and e.kind == "point"), None)
    sps = next((e for e in events if isinstance(e, Correspondences) and e.kind == "superpoint"), None)
    ir = metrics.inlier_ratio(pts.src_xyz, pts.tgt_xyz, T_gt) if pts is not None else 0.0
    pir = float("nan")
    if sps is not None:
        cfg = pipe.config
        s = build_superpoints(pair.src, cfg.preprocess, cfg.superpoints)
        t = build_superpoints(pair.tgt, cfg.preprocess, cfg.superpoints)
        pir = metrics.patch_inlier_ratio(s.xyz, t.xyz, [s.partition.patch(k) for k in range(len(s.superpoints))],
                                         [t.partition.patch(k) for k in range(len(t.superpoints))],
                                         np.stack([sps.src_idx, sps.tgt_idx], 1), T_gt)
    rre, rte = metrics.rre(res.transform, T_gt), metrics.rte(res.transform, T_gt)
    return {"ir": ir, "pir": pir, "rre": rre, "rte": rte, "ok": bool(rre < 15 and rte < 0.3),
            "model_s": res.timings.get("matching", float("nan")), "total_s": wall, "n_point_matches": len(pts.src_xyz) if pts else 0}


def summarize(rows: list[dict]) -> list[dict]:
    out = []
    for b in dict.fromkeys(r["bin"] for r in rows):
        for m in dict.fromkeys(r["method"] for r in rows):
            rs = [r for r in rows if r["bin"] == b and r["method"] == m]
            if not rs:
                continue
            a = lambda k, rs=rs: np.array([r[k] for r in rs], dtype=float)  # noqa: E731
            out.append({"bin": b, "method": m, "n": len(rs), "IR": float(a("ir").mean()),
                        "FMR": float((a("ir") >= metrics.FMR_THRESHOLD).mean()), "RR": float(a("ok").mean()),
                        "med_RRE_deg": float(np.median(a("rre"))), "med_RTE_cm": float(np.median(a("rte")) * 100),
                        "PIR": float(np.nanmean(a("pir"))), "model_s": float(np.median(a("model_s")))})
    return out


def table(summary: list[dict]) -> str:
    lines = ["| bin | method | n | IR | FMR | RR | med RRE (deg) | med RTE (cm) | PIR | model s (median) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['bin']} | {s['method']} | {s['n']} | {s['IR']:.1%} | {s['FMR']:.1%} | {s['RR']:.1%} | "
                     f"{s['med_RRE_deg']:.2f} | {s['med_RTE_cm']:.1f} | {s['PIR']:.1%} | {s['model_s']:.3f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default="", help="checkpoint for the learned matcher ('' = the shipped one)")
    ap.add_argument("--json", default="out/learned_vs_fpfh.json")
    ap.add_argument("--quick", action="store_true", help="every 4th validation pair, 3 synthetic seeds per overlap")
    ap.add_argument("--synthetic", type=int, default=10, help="synthetic seeds per overlap")
    ap.add_argument("--only", default="", help="comma list of groups: val,synth,other")
    args = ap.parse_args()
    root = shared_data_dir()
    if root is None:
        print("the shared data folder was not found (GEGS_SHARED_DATA)", file=sys.stderr)
        return 2
    events: list = []
    methods = {}
    for name, matcher in (("fpfh", "fpfh"), ("learned", "learned")):
        cfg = RegistrationConfig()
        cfg.matcher = matcher
        cfg.fine.enabled = False
        cfg.model.weights = args.weights
        methods[name] = Pipeline(cfg, observers=[events.append])
    groups = set(args.only.split(",")) if args.only else {"val", "synth", "other"}
    sources = []
    if "val" in groups:
        v = list(validation_pairs(root))
        sources += v[::4] if args.quick else v
    if "synth" in groups:
        sources += list(synthetic_pairs(3 if args.quick else args.synthetic))
    if "other" in groups:
        sources += list(shared_other_pairs(root))
    rows = []
    t0 = time.perf_counter()
    for k, (b, pair) in enumerate(sources):
        for m, pipe in methods.items():
            r = run_one(pipe, pair, events)
            rows.append({"bin": b, "pair": pair.name, "method": m, **r})
        if k % 10 == 0:
            print(f"{k + 1}/{len(sources)} pairs, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    summary = summarize(rows)
    print(table(summary))
    print(f"\n{len(sources)} pairs, {time.perf_counter() - t0:.0f} s wall", file=sys.stderr)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
