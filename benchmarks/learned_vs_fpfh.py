"""Learned GeGS-PCR matcher vs the training-free matcher vs Open3D FPFH + RANSAC, measured in one run,
on the report split (issue #20): nothing here chose a checkpoint, a threshold or a design.

Pairs (bins):
- ``7S report >=30%`` / ``7S report 10-30%``: every pair among 7-Scenes redkitchen frames 450..499 (every
  ``--stride``-th frame, default 3) with 3DMatch-convention overlap >= 10% (full-resolution points at
  2.5 cm, 3.75 cm radius, smaller side). Training uses frames 0-399; 400-449 choose checkpoints.
- ``unseen: ICL-NUIM``: the living room the network never saw (a rendered scene, another camera):
  pairs among the 26 frames of ``icl_nuim_livingroom1/clean_micro`` with overlap 10-95% (the Open3D
  pipeline's trajectory as ground truth), and the shared ICL-NUIM pairs (dataset or pseudo GT).
- ``unseen: Open3D``: the Open3D feature-matching fragments (another room, another sensor, 5 cm).
- ``synth 0.15`` / ``synth 0.40``: synthetic evaluation seeds 9000.. (never trained on or selected on).

Methods, interleaved per pair: ``learned`` and ``fpfh`` (the pipeline's coarse stage: LGR, eq. 6-9, fine
stage off, ``matcher_fallback`` off so a row is what that matcher did) and ``o3d`` (Open3D FPFH + RANSAC,
tutorial settings, 5 cm). Per bin: IR (point matches within 10 cm, eq. 25), FMR (IR >= 5%), RR (RRE <
15 deg and RTE < 30 cm), median RRE / RTE, PIR (eq. 29, GeGS's superpoint matches), and the matching
seconds (median): the pipeline's ``matching`` stage (features + network + matching; for fpfh, FPFH +
color descriptors + matching), Open3D's voxelization + FPFH.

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
from gegs.config import RegistrationConfig, merge_overrides
from gegs.data import shared_data_dir
from gegs.events import Correspondences
from gegs.pipeline import Pipeline
from gegs.registration.superpoints import build_superpoints


def rgbd_pairs(folder: Path, label: str, frames: list[int] | None = None, stride: int = 1,
               min_overlap: float = 0.1, max_overlap: float = 1.0):
    from gegs.data.rgbd import RGBDSequence, make_pair

    seq = RGBDSequence.detect(folder)
    ids = [f for f in seq.frames if frames is None or f in frames][::stride]
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            p = make_pair(seq, ids[a], ids[b])
            o = min(p.meta["overlap_src"], p.meta["overlap_tgt"])
            if min_overlap <= o <= max_overlap:
                yield (label(o) if callable(label) else label), p


def report_pairs(root: Path, stride: int = 3):
    yield from rgbd_pairs(root / "7scenes_redkitchen" / "seq_0_499",
                          lambda o: "7S report >=30%" if o >= 0.3 else "7S report 10-30%",
                          frames=list(range(450, 500)), stride=stride)


def select_pairs(root: Path, stride: int = 3):
    """The checkpoint- and threshold-selection split: 7-Scenes frames 400..449 (never reported)."""
    yield from rgbd_pairs(root / "7scenes_redkitchen" / "seq_0_499",
                          lambda o: "7S select >=30%" if o >= 0.3 else "7S select 10-30%",
                          frames=list(range(400, 450)), stride=stride)


def synthetic_pairs(n: int, first_seed: int = 9000, label: str = "synth"):
    from gegs.data.synthetic import make_pair

    for ov in (0.15, 0.4):
        for k in range(n):
            yield f"{label} {ov:.2f}", make_pair(overlap=ov, seed=first_seed + k)


def parse_variant(spec: str) -> tuple[str, dict]:
    """``NAME=MATCHER[,dotted.key=value...]`` -> (name, config overrides); values are JSON or strings.
    E.g. ``gen=learned,model.weights=runs/generalize/best.pt,model.point_threshold=0.2``."""
    name, _, rest = spec.partition("=")
    parts = rest.split(",")
    over: dict = {"matcher": parts[0]}
    for kv in parts[1:]:
        k, _, v = kv.partition("=")
        try:
            val = json.loads(v)
        except json.JSONDecodeError:
            val = v
        d = over
        keys = k.split(".")
        for key in keys[:-1]:
            d = d.setdefault(key, {})
        d[keys[-1]] = val
    return name, over


def unseen_pairs(root: Path, max_icl: int = 60):
    from gegs.data.pairs import load_pair

    icl = list(rgbd_pairs(root / "icl_nuim_livingroom1" / "clean_micro", "unseen: ICL-NUIM", max_overlap=0.95))
    if len(icl) > max_icl:  # evenly over the list (it runs by frame distance)
        icl = [icl[int(k)] for k in np.linspace(0, len(icl) - 1, max_icl).round()]
    yield from icl
    for f in sorted((root / "pairs").glob("*.npz")):
        if f.name.startswith("icl_"):
            yield "unseen: ICL-NUIM", load_pair(f)
        elif f.name.startswith("open3d_"):
            yield "unseen: Open3D", load_pair(f)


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


def run_o3d(pair) -> dict:
    from gegs.baselines import fpfh_ransac

    r = fpfh_ransac(pair.src, pair.tgt, with_correspondences=True)
    T_gt = pair.T_gt
    P, Q = r.correspondences
    ir = metrics.inlier_ratio(P, Q, T_gt) if len(P) else 0.0
    rre, rte = metrics.rre(r.T, T_gt), metrics.rte(r.T, T_gt)
    return {"ir": ir, "pir": float("nan"), "rre": rre, "rte": rte, "ok": bool(rre < 15 and rte < 0.3),
            "model_s": r.seconds_features, "total_s": r.seconds, "n_point_matches": len(P)}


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
                        "PIR": float(np.nanmean(a("pir"))), "model_s": float(np.median(a("model_s"))),
                        "matches": float(np.median(a("n_point_matches")))})
    return out


def table(summary: list[dict]) -> str:
    lines = ["| bin | method | n | IR | FMR | RR | med RRE (deg) | med RTE (cm) | PIR | matches | matching s (median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        pir = "-" if np.isnan(s["PIR"]) else f"{s['PIR']:.1%}"
        lines.append(f"| {s['bin']} | {s['method']} | {s['n']} | {s['IR']:.1%} | {s['FMR']:.1%} | {s['RR']:.1%} | "
                     f"{s['med_RRE_deg']:.2f} | {s['med_RTE_cm']:.1f} | {pir} | {s['matches']:.0f} | {s['model_s']:.3f} |")
    return "\n".join(lines)


def time_ratios(rows: list[dict]) -> str:
    """Per bin and method: its matching seconds over the training-free matcher's, pair by pair (same
    pair, same run), as median [min, max], and on the bin's largest pair."""
    out = []
    others = [m for m in dict.fromkeys(r["method"] for r in rows) if m not in ("fpfh", "o3d")]
    for b in dict.fromkeys(r["bin"] for r in rows):
        by = {}
        for r in rows:
            if r["bin"] == b:
                by.setdefault(r["pair"], {})[r["method"]] = r
        for m in others:
            rs = [(v[m]["model_s"] / max(v["fpfh"]["model_s"], 1e-9), v[m]["n_points"], k)
                  for k, v in by.items() if m in v and "fpfh" in v]
            if not rs:
                continue
            q = np.array([x[0] for x in rs])
            big = max(rs, key=lambda x: x[1])
            out.append(f"{b}: {m} / training-free matching time median {np.median(q):.2f}x "
                       f"[{q.min():.2f}, {q.max():.2f}] over {len(q)} pairs; largest pair ({big[2]}, {big[1]} points) "
                       f"{big[0]:.2f}x")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default="", help="checkpoint for the learned matcher ('' = the shipped one)")
    ap.add_argument("--json", default="out/learned_vs_fpfh.json")
    ap.add_argument("--quick", action="store_true", help="every 4th pair of each group, 3 synthetic seeds per overlap")
    ap.add_argument("--synthetic", type=int, default=10, help="synthetic seeds per overlap")
    ap.add_argument("--stride", type=int, default=3, help="every n-th 7-Scenes report frame (450-499)")
    ap.add_argument("--only", default="", help="comma list of groups: report,unseen,synth")
    ap.add_argument("--split", choices=("report", "select"), default="report",
                    help="'select': 7-Scenes 400-449 and synthetic seeds 5000.., where checkpoints and inference "
                         "thresholds are chosen (no unseen-scene pairs: those are report-only)")
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME=MATCHER[,dotted.key=value...] (repeatable) instead of the default fpfh + learned")
    ap.add_argument("--no-o3d", action="store_true", help="skip the Open3D row")
    ap.add_argument("--every", type=int, default=0, help="every n-th pair of each real group (--quick: 4)")
    ap.add_argument("--frames", default="", help="A:B:S: the 7-Scenes group is frames range(A, B, S) instead of "
                                                 "the split's (a check across splits; it chooses nothing)")
    ap.add_argument("--bin", default="", help="keep only the pairs whose bin name contains this (e.g. 10-30%%)")
    args = ap.parse_args()
    root = shared_data_dir()
    if root is None:
        print("the shared data folder was not found (GEGS_SHARED_DATA)", file=sys.stderr)
        return 2
    events: list = []
    methods = {}
    variants = [parse_variant(v) for v in args.variant] or [
        ("fpfh", {"matcher": "fpfh"}), ("learned", {"matcher": "learned", "model": {"weights": args.weights}})]
    for name, over in variants:
        # a row says what that matcher itself did: no fallback, no fine stage
        base = {"matcher_fallback": False, "fine": {"enabled": False}}
        cfg = RegistrationConfig.from_dict(merge_overrides(base, over))
        methods[name] = Pipeline(cfg, observers=[events.append])
    groups = set(args.only.split(",")) if args.only else {"report", "unseen", "synth"}
    every = args.every or (4 if args.quick else 1)
    sources = []
    if "report" in groups:
        if args.frames:
            a, b, st = (int(x) for x in args.frames.split(":"))
            lab = f"7S {a}-{b - 1}/{st}"
            v = list(rgbd_pairs(root / "7scenes_redkitchen" / "seq_0_499",
                                lambda o, lab=lab: f"{lab} >=30%" if o >= 0.3 else f"{lab} 10-30%",
                                frames=list(range(a, b, st))))
        else:
            v = list((select_pairs if args.split == "select" else report_pairs)(root, args.stride))
        sources += v[::every]
    if "unseen" in groups and args.split == "report":
        v = list(unseen_pairs(root))
        sources += v[::every]
    if "synth" in groups:
        first, label = (5000, "synth select") if args.split == "select" else (9000, "synth")
        sources += list(synthetic_pairs(3 if args.quick else args.synthetic, first, label))
    if args.bin:
        sources = [(b, p) for b, p in sources if args.bin in b]
    rows = []
    t0 = time.perf_counter()
    for k, (b, pair) in enumerate(sources):
        n_points = len(pair.src.xyz) + len(pair.tgt.xyz)
        for m, pipe in methods.items():
            r = run_one(pipe, pair, events)
            rows.append({"bin": b, "pair": pair.name, "method": m, "n_points": n_points, **r})
        if not args.no_o3d:
            rows.append({"bin": b, "pair": pair.name, "method": "o3d", "n_points": n_points, **run_o3d(pair)})
        if k % 10 == 0:
            print(f"{k + 1}/{len(sources)} pairs, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
            save(args.json, rows)  # a long run interrupted keeps what it measured
    summary = summarize(rows)
    print(table(summary))
    print()
    print(time_ratios(rows))
    print(f"\n{len(sources)} pairs, {time.perf_counter() - t0:.0f} s wall", file=sys.stderr)
    save(args.json, rows)
    return 0


def save(path: str, rows: list[dict]) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps({"rows": rows, "summary": summarize(rows)}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
