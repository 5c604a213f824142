"""Benchmark tables from result rows: the paper's metrics per method and group.

Per (group, method): n; IR (eq. 25, mean over pairs) and FMR (eq. 26) on the method's own
correspondences; PIR (eq. 29, GeGS's superpoint matches); RR two ways, labelled: ``RR rmse`` (eq. 27-28,
RMSE < 0.2 m; from gt.info on 3DMatch) and ``RR 15/30`` (RRE < 15 deg and RTE < 30 cm, the tables'
convention); median RRE, RTE and RMSE over all pairs; mean seconds per stage (Table 2's split).
Groups: each dataset's overlap bins (Table 7's reading: 3DMatch >= 30%, 3DLoMatch 10-30%), "all", and
finer overlap bins for RR vs overlap. A row with ``error`` counts as a failure in RR and is left out
of the medians' pairs only where it has no pose.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gegs import metrics

OVERLAP_EDGES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.01)


def _f(v) -> float:
    return float("nan") if v is None else float(v)


def _stats(sel: list[dict]) -> dict[str, Any]:
    ok = [r for r in sel if not r.get("error")]
    irs = [r["ir"] for r in ok if r.get("ir") is not None]
    pirs = [r["pir"] for r in ok if r.get("pir") is not None]
    rm = [r["success_rmse"] for r in ok if r.get("success_rmse") is not None]
    out = {
        "n": len(sel), "errors": len(sel) - len(ok),
        "ir": float(np.mean(irs)) if irs else None,
        "fmr": metrics.feature_matching_recall(irs) if irs else None,
        "pir": float(np.mean(pirs)) if pirs else None,
        "rr_rmse": (sum(bool(x) for x in rm) / len(sel)) if rm else None,
        "rr_rre_rte": sum(bool(r.get("success")) for r in ok) / len(sel) if sel else None,
        "median_rre_deg": float(np.median([r["rre_deg"] for r in ok])) if ok else None,
        "median_rte_m": float(np.median([r["rte_m"] for r in ok])) if ok else None,
        "median_rmse_m": float(np.median([_f(r["rmse_m"]) for r in ok])) if ok and any(
            r.get("rmse_m") is not None for r in ok) else None,
    }
    if any("success_outdoor" in r for r in ok):
        out["rr_outdoor"] = sum(bool(r.get("success_outdoor")) for r in ok) / len(sel)
    for k in ("model", "pose", "fine", "total"):
        v = [r["seconds"][k] for r in ok if r.get("seconds")]
        out[f"s_{k}"] = float(np.mean(v)) if v else None
    return out


def summarize(rows: list[dict], methods: list[str] | None = None) -> list[dict[str, Any]]:
    """Per (group, method) statistics; groups: "<dataset> <bin>" for each, then each bin over all
    datasets, then "all"."""
    methods = methods or list(dict.fromkeys(r["method"] for r in rows))
    groups: list[tuple[str, Any]] = []
    for ds in dict.fromkeys(r["dataset"] for r in rows):
        for b in dict.fromkeys(r["bin"] for r in rows if r["dataset"] == ds):
            groups.append((f"{ds} {b}".strip(), lambda r, ds=ds, b=b: r["dataset"] == ds and r["bin"] == b))
    bins = list(dict.fromkeys(r["bin"] for r in rows))
    if len({r["dataset"] for r in rows}) > 1 and len(bins) > 1:  # each bin over the datasets
        for b in bins:
            groups.append((f"all {b}".strip(), lambda r, b=b: r["bin"] == b))
    if len(groups) > 1:
        groups.append(("all", lambda r: True))
    out = []
    for name, pick in groups:
        for m in methods:
            sel = [r for r in rows if r["method"] == m and pick(r)]
            if sel:
                out.append({"group": name, "method": m, **_stats(sel)})
    return out


def rr_by_overlap(rows: list[dict], methods: list[str] | None = None) -> list[dict[str, Any]]:
    """RR (15 deg / 30 cm) per method in overlap bins of 10% (pairs with a known overlap)."""
    methods = methods or list(dict.fromkeys(r["method"] for r in rows))
    out = []
    for lo, hi in zip(OVERLAP_EDGES[:-1], OVERLAP_EDGES[1:]):
        for m in methods:
            sel = [r for r in rows if r["method"] == m and r.get("overlap") is not None and lo <= r["overlap"] < hi]
            if sel:
                out.append({"overlap_lo": lo, "overlap_hi": min(hi, 1.0), "method": m, "n": len(sel),
                            "rr_rre_rte": sum(bool(r.get("success")) for r in sel if not r.get("error")) / len(sel)})
    return out


def reliability(rows: list[dict]) -> list[dict[str, Any]]:
    """The verdict against the truth, per method and bin (methods that report a confidence): runs, mean
    confidence, the fraction correct (15 deg / 30 cm), correct poses called registered, wrong ones called
    registered, and the expected calibration error (10 equal-width bins)."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows):
        sel = [r for r in rows if r["method"] == m and not r.get("error")
               and isinstance((r.get("extra") or {}).get("confidence"), int | float)]
        for b in list(dict.fromkeys(r["bin"] for r in sel)) + ["all"]:
            rs = [r for r in sel if b == "all" or r["bin"] == b]
            if not rs or (b == "all" and len(rs) == len(sel) and len({r["bin"] for r in sel}) == 1):
                continue
            p = [float(r["extra"]["confidence"]) for r in rs]
            y = [bool(r.get("success")) for r in rs]
            said = [bool(r.get("reported_success")) for r in rs]
            ece = metrics.expected_calibration_error(p, y)
            good, bad = [s for s, ok in zip(said, y) if ok], [s for s, ok in zip(said, y) if not ok]
            out.append({"method": m, "bin": b or "all pairs", "n": len(rs), "mean_confidence": sum(p) / len(p),
                        "correct": sum(y) / len(y), "correct_called": sum(good) / len(good) if good else None,
                        "wrong_called": sum(bad) / len(bad) if bad else None, "ece": ece})
    return out


def sweep_table(rows: list[dict]) -> list[dict[str, Any]]:
    """Table 1: RR (both flavours) per base method and RANSAC sample count (rows named ``m@ransacN``)."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows if "@ransac" in r["method"]):
        base, n = m.split("@ransac")
        sel = [r for r in rows if r["method"] == m]
        s = _stats(sel)
        out.append({"method": base, "samples": int(n), "n": s["n"], "rr_rmse": s["rr_rmse"], "rr_rre_rte": s["rr_rre_rte"]})
    return sorted(out, key=lambda d: (d["method"], -d["samples"]))


def _pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}%"


def _num(v, scale=1.0, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v * scale)


def markdown_tables(rows: list[dict], methods: list[str] | None = None) -> str:
    """The summary, RR-by-overlap and sweep tables as markdown."""
    base = [m for m in (methods or list(dict.fromkeys(r["method"] for r in rows))) if "@ransac" not in m]
    summ = summarize([r for r in rows if "@ransac" not in r["method"]], base)
    lines = ["| group | method | n | IR | FMR | PIR | RR rmse<0.2m | RR 15°/30cm | med RRE ° | med RTE cm | "
             "med RMSE cm | s model | s pose | s fine | s total |", "|---" * 15 + "|"]
    for s in summ:
        lines.append(f"| {s['group']} | {s['method']} | {s['n']}{' (' + str(s['errors']) + ' err)' if s['errors'] else ''}"
                     f" | {_pct(s['ir'])} | {_pct(s['fmr'])} | {_pct(s['pir'])} | {_pct(s['rr_rmse'])} | "
                     f"{_pct(s['rr_rre_rte'])} | {_num(s['median_rre_deg'])} | {_num(s['median_rte_m'], 100)} | "
                     f"{_num(s['median_rmse_m'], 100)} | {_num(s['s_model'], fmt='{:.3f}')} | "
                     f"{_num(s['s_pose'], fmt='{:.3f}')} | {_num(s['s_fine'], fmt='{:.3f}')} | {_num(s['s_total'], fmt='{:.3f}')} |")
    sw = sweep_table(rows)
    if sw:
        lines += ["", "RANSAC on each method's best N correspondences (Table 1):", "",
                  "| method | samples | n | RR rmse<0.2m | RR 15°/30cm |", "|---|---|---|---|---|"]
        lines += [f"| {d['method']} | {d['samples']} | {d['n']} | {_pct(d['rr_rmse'])} | {_pct(d['rr_rre_rte'])} |" for d in sw]
    ov = rr_by_overlap([r for r in rows if "@ransac" not in r["method"]], base)
    if ov:
        lines += ["", "RR (15°/30cm) by overlap (Table 7):", "", "| overlap | method | n | RR |", "|---|---|---|---|"]
        lines += [f"| {100 * d['overlap_lo']:.0f}-{100 * d['overlap_hi']:.0f}% | {d['method']} | {d['n']} | "
                  f"{_pct(d['rr_rre_rte'])} |" for d in ov]
    rel = reliability(rows)
    if rel:
        lines += ["", "The verdict against the truth (confidence: P(RRE < 15° and RTE < 30 cm)):", "",
                  "| method | bin | n | mean confidence | correct | correct called registered | "
                  "wrong called registered | ECE |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {d['method']} | {d['bin']} | {d['n']} | {d['mean_confidence']:.2f} | {_pct(d['correct'])} | "
                  f"{_pct(d['correct_called'])} | {_pct(d['wrong_called'])} | {d['ece']:.3f} |" for d in rel]
    return "\n".join(lines)
