"""Does the free space the other camera saw through separate correct poses from wrong ones? (issue #21)

A scan from a depth camera says more than where surfaces are: along every ray it also says the space in
front of the surface is empty. Under a wrong pose, part of one scan often lands in that empty space of the
other (a kitchen laid onto another part of itself, two rooms whose floors touch); under the right pose
only noise and moving things do. The issue's example: a pose 56 cm off, "registered, 50% of the source on
the target", with 23% of its points in space the other camera saw through (2% at the true pose).

:func:`gegs.registration.visibility.free_space_violation` measures it for clouds in their cameras' frames (the RGB-D pairs' ``meta
frame``; a fused map has no single viewpoint, so it does not apply there). This script reads it at the
coarse poses of three matchers (learned with descriptor and with Sinkhorn point matching, training-free;
coarse stage only, fallback off) on 7-Scenes pairs, and compares how well it and the shipped confidence
separate correct poses (RRE < 15 deg, RTE < 30 cm) from wrong ones (ROC AUC). It chooses nothing: a
measurement for the calibration (``benchmarks/success_gate.py``) to build on.

    python benchmarks/free_space.py [--frames 400:500:5] [--bins 10-30,>=30]
    python benchmarks/free_space.py --rows benchmarks/results/gate_report_fine.json
    python benchmarks/free_space.py --fit-check benchmarks/results/gate_{select,report}_fine.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from learned_vs_fpfh import rgbd_pairs  # noqa: E402

from gegs import metrics  # noqa: E402
from gegs._malloc import tune_allocator  # noqa: E402
from gegs.config import RegistrationConfig  # noqa: E402
from gegs.data import shared_data_dir  # noqa: E402
from gegs.pipeline import Pipeline  # noqa: E402
from gegs.registration.visibility import free_space_violation  # noqa: E402


def auc(pos: list[float], neg: list[float]) -> float:
    """P(a random wrong pose scores above a random correct one) for a score that is high when wrong."""
    if not pos or not neg:
        return float("nan")
    p, n = np.asarray(pos)[:, None], np.asarray(neg)[None, :]
    return float(((p > n).sum() + 0.5 * (p == n).sum()) / (p.size * n.size))


def camera_frame_rows(rows: list[dict]) -> list[dict]:
    """The calibration rows whose clouds are single scans in their cameras' frames: all but the Open3D
    fragments' (fused, no single viewpoint)."""
    from success_gate import camera_frame

    return [r for r in rows if camera_frame(r)]


def from_rows(path: str) -> int:
    """The same comparison on ``benchmarks/success_gate.py --collect --fine`` rows (they record the free
    space at the coarse and the refined pose): per matcher and bin, the free space of correct and wrong
    coarse poses and the ROC AUC of it and of the shipped confidence. No registration runs."""
    import json

    from success_gate import evidence

    from gegs.registration.confidence import ConfidenceModel

    shipped = ConfidenceModel.load()
    rows = camera_frame_rows(json.loads(Path(path).read_text())["rows"])
    print(f"{path}: {len(rows)} rows with camera-frame scans\n")
    print("| matcher | bin | runs | correct | wrong | free space at correct (median, max) | at wrong (median, min) "
          "| ROC AUC free space | ROC AUC shipped confidence |")
    print("|---|---|---|---|---|---|---|---|---|")
    for m in dict.fromkeys(r["matcher"] for r in rows):
        for b in (">=30%", "10-30%", "none", "all"):
            sel = [r for r in rows if r["matcher"] == m and (b == "all" or r["bin"] == b)]
            if not sel:
                continue
            c = [evidence(r).free_space for r in sel if r["correct"]]
            w = [evidence(r).free_space for r in sel if not r["correct"]]
            conf = {id(r): shipped(evidence(r), m)[0] for r in sel}
            cc = [1 - conf[id(r)] for r in sel if r["correct"]]
            cw = [1 - conf[id(r)] for r in sel if not r["correct"]]
            q = lambda v, f: f"{f(v):.3f}" if v else "-"  # noqa: E731
            print(f"| {m} | {b} | {len(sel)} | {len(c)} | {len(w)} | {q(c, np.median)}, {q(c, max)} | "
                  f"{q(w, np.median)}, {q(w, min)} | {auc(w, c):.3f} | {auc(cw, cc):.3f} |")
    return 0


def fit_check(select_path: str, report_path: str) -> int:
    """What the free space would add to the confidence, measured before it is built in: per matcher, a
    logistic model of the evidence features without the free space and one with it
    besides, both fitted on the select rows (camera-frame scans only), each with the lowest threshold at
    which no wrong select pose passes, applied to the report rows: correct / wrong poses called
    registered per bin, no-overlap pairs called registered, ROC AUC and ECE. (An exploration: the
    shipped calibration's threshold rule, ``success_gate.py --fit``, pools the matchers.)"""
    import json

    from success_gate import evidence

    from gegs.metrics import expected_calibration_error
    from gegs.registration.confidence import fit_logistic

    def load(path):
        return camera_frame_rows(json.loads(Path(path).read_text())["rows"])

    sel, rep = load(select_path), load(report_path)
    fs_names = ["free_space"]
    names = [k for k in evidence(sel[0]).features() if k not in ("free_space", "log_free_space")]

    def matrix(rows, with_fs):
        return np.array([[evidence(r).features()[k] for k in names + (fs_names if with_fs else [])] for r in rows])

    print(f"fit on {select_path} ({len(sel)} camera-frame rows), report on {report_path} ({len(rep)})\n")
    print("| matcher | features | threshold | >= 30%: correct called registered | wrong | 10-30%: correct called "
          "registered | wrong | no overlap called registered | ROC AUC | ECE |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for m in dict.fromkeys(r["matcher"] for r in sel):
        S = [r for r in sel if r["matcher"] == m]
        R = [r for r in rep if r["matcher"] == m]
        ys = np.array([r["correct"] for r in S], bool)
        yr = np.array([r["correct"] for r in R], bool)
        bins = np.array([r["bin"] for r in R])
        for with_fs in (False, True):
            nm = names + (fs_names if with_fs else [])
            mdl = fit_logistic(matrix(S, with_fs), ys.astype(float), nm)
            ps = np.array([mdl(dict(zip(nm, x))) for x in matrix(S, with_fs)])
            pr = np.array([mdl(dict(zip(nm, x))) for x in matrix(R, with_fs)])
            thr = float(ps[~ys].max()) + 1e-9 if (~ys).any() else 0.5
            cells = []
            for b in (">=30%", "10-30%"):
                c, w = yr & (bins == b), ~yr & (bins == b)
                cells += [f"{int((pr[c] >= thr).sum())}/{int(c.sum())}", f"{int((pr[w] >= thr).sum())}/{int(w.sum())}"]
            k = bins == "none"
            cells.append(f"{int((pr[k] >= thr).sum())}/{int(k.sum())}")
            print(f"| {m} | {'+ free space' if with_fs else 'today'} | {thr:.3f} | " + " | ".join(cells)
                  + f" | {auc(list(1 - pr[~yr]), list(1 - pr[yr])):.3f} | {expected_calibration_error(pr, yr):.3f} |")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default="400:500:5")
    ap.add_argument("--bins", default="10-30,>=30")
    ap.add_argument("--every", type=int, default=1, help="every n-th pair")
    ap.add_argument("--rows", help="instead: read success_gate.py --collect --fine rows (no registration runs)")
    ap.add_argument("--fit-check", nargs=2, metavar=("SELECT_ROWS", "REPORT_ROWS"),
                    help="instead: fit with and without the free space on SELECT_ROWS, report on REPORT_ROWS")
    args = ap.parse_args()
    if args.fit_check:
        return fit_check(*args.fit_check)
    if args.rows:
        return from_rows(args.rows)
    tune_allocator()
    a, b, s = (int(x) for x in args.frames.split(":"))
    root = shared_data_dir()
    variants = {"learned": {"model": {"point_matching": "descriptor"}}, "sinkhorn": {"model": {"point_matching": "sinkhorn"}},
                "fpfh": {"matcher": "fpfh"}}
    pipes = {k: Pipeline(RegistrationConfig.from_dict({"matcher_fallback": False, "fine": {"enabled": False}, **v}))
             for k, v in variants.items()}
    bins = args.bins.split(",")
    label = lambda o: "10-30" if o < 0.3 else ">=30"  # noqa: E731
    rows = []
    t0 = time.perf_counter()
    pairs = [(g, p) for g, p in rgbd_pairs(root / "7scenes_redkitchen" / "seq_0_499", label, frames=list(range(a, b, s)))
             if g in bins][::args.every]
    for g, p in pairs:
        gt = free_space_violation(p.src.xyz, p.tgt.xyz, p.T_gt)
        for name, pipe in pipes.items():
            r = pipe.run(p)
            e = metrics.evaluate_pose(r.transform, p.T_gt)
            rows.append((g, name, bool(e.success), free_space_violation(p.src.xyz, p.tgt.xyz, r.transform),
                         float(r.confidence if r.confidence is not None else np.nan), gt))
    print(f"{len(pairs)} pairs ({', '.join(bins)}), 3 matchers, {time.perf_counter() - t0:.0f} s\n")
    print("| bin | poses | correct | wrong | free space at correct (median, p90) | at wrong (median, p10) | "
          "at the truth (median, p90) | AUC free space | AUC 1 - confidence |")
    print("|---|---|---|---|---|---|---|---|---|")
    for g in bins + ["all"]:
        sel = [r for r in rows if g == "all" or r[0] == g]
        c = [r for r in sel if r[2]]
        w = [r for r in sel if not r[2]]
        q = lambda v, k: f"{np.percentile(v, k):.3f}" if v else "-"  # noqa: E731
        print(f"| {g} | {len(sel)} | {len(c)} | {len(w)} | {q([r[3] for r in c], 50)}, {q([r[3] for r in c], 90)} | "
              f"{q([r[3] for r in w], 50)}, {q([r[3] for r in w], 10)} | {q([r[5] for r in sel], 50)}, "
              f"{q([r[5] for r in sel], 90)} | {auc([r[3] for r in w], [r[3] for r in c]):.3f} | "
              f"{auc([1 - r[4] for r in w], [1 - r[4] for r in c]):.3f} |")
    conf_wrong = [r for r in rows if not r[2] and r[4] >= 0.5]
    print(f"\nwrong poses the shipped confidence puts at >= 0.5: {len(conf_wrong)}; their free space: "
          + ", ".join(f"{r[3]:.3f}" for r in sorted(conf_wrong, key=lambda r: r[3])))
    conf_right = [r for r in rows if r[2] and r[4] < 0.5]
    print(f"correct poses it puts below 0.5: {len(conf_right)}; their free space: "
          + ", ".join(f"{r[3]:.3f}" for r in sorted(conf_right, key=lambda r: r[3])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
