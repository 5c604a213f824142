"""Benchmarks: GeGS against Open3D baselines on the same pairs, in one run, on one machine.

Speed and accuracy targets live here, never in timed unit tests. Every table reports each method's
RR, median RRE/RTE and time per pair, so ratios are measured against a baseline from the same run.

Methods:
- ``gegs``: the coarse stage with its defaults (LGR + Gaussian superpoint registration), fine stage off.
- ``gegs_ransac``: the same with the RANSAC estimator.
- ``gegs_no_gaussian``: ablation without eq. 6-9 (the estimator's pose is the coarse pose).
- ``fpfh_ransac``: Open3D FPFH + RANSAC, the tutorial's settings (:mod:`gegs.baselines`).
- ``gegs_fine`` / ``gegs_fine_geo``: coarse + the fine stage (photometric + geometric / geometric only).
- ``gegs_colored_icp``: the GeGS coarse pose refined by Open3D multi-scale colored ICP (the fine
  stage's baseline, from the same start). Its time is the colored ICP alone, ``extra`` has the total.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gegs import metrics
from gegs.types import Pair

METHODS = ("gegs", "gegs_fpfh", "gegs_learned", "gegs_ransac", "gegs_no_gaussian", "fpfh_ransac", "gegs_fine",
           "gegs_fine_geo",
           "gegs_colored_icp")


@dataclass
class Row:
    pair: str
    method: str
    bin: str
    rre_deg: float
    rte_m: float
    success: bool
    seconds: float
    reported_success: bool | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _runner(method: str, config: dict | None = None) -> Callable[[Pair], tuple[np.ndarray, float, bool | None, dict]]:
    if method == "fpfh_ransac":
        from gegs.baselines import fpfh_ransac

        def run(p: Pair):
            r = fpfh_ransac(p.src, p.tgt)
            return r.T, r.seconds, None, {"fitness": r.fitness}

        return run
    from gegs.config import RegistrationConfig
    from gegs.pipeline import Pipeline

    cfg = RegistrationConfig.from_dict(config)
    cfg.fine.enabled = False  # the coarse methods compare the coarse stage alone
    if method == "gegs_fpfh":
        cfg.matcher = "fpfh"
    elif method == "gegs_learned":
        cfg.matcher = "learned"
    elif method == "gegs_ransac":
        cfg.coarse = "ransac"
    elif method == "gegs_no_gaussian":
        cfg.gaussian_registration.enabled = False
    elif method in ("gegs_fine", "gegs_fine_geo"):
        cfg.fine.enabled = True
        cfg.fine.photometric = "on" if method == "gegs_fine" else "off"
    elif method == "gegs_colored_icp":
        cfg.fine.enabled = False
        from gegs.baselines import colored_icp

        pipe = Pipeline(cfg)

        def run_cicp(p: Pair):
            r = pipe.run(p)
            b = colored_icp(p.src, p.tgt, r.transform)
            return b.T, b.seconds, r.success, {"total_with_coarse": b.seconds + r.timings["total"]}

        return run_cicp
    elif method != "gegs":
        raise ValueError(f"unknown method {method!r} (expected one of {METHODS})")
    pipe = Pipeline(cfg)

    def run(p: Pair):
        r = pipe.run(p)
        extra = {"n_inliers": r.n_inliers, "inlier_ratio": r.inlier_ratio, "reason": r.reason,
                 "fine_seconds": r.timings.get("fine")}
        return r.transform, r.timings["total"], r.success, extra  # metrics (after the run) are not timed

    return run


def run_benchmark(pairs: Iterable[Pair], methods: Iterable[str] = ("gegs", "fpfh_ransac"),
                  progress: Callable[[int, Pair], None] | None = None, config: dict | None = None) -> list[Row]:
    """Run every method on every pair (methods interleaved per pair, so machine load hits all alike).
    ``config`` (a RegistrationConfig dict) applies to every GeGS method."""
    runners = {m: _runner(m, config) for m in methods}
    rows: list[Row] = []
    for k, p in enumerate(pairs):
        if progress:
            progress(k, p)
        b = p.meta.get("overlap_bin", "?")
        for m, run in runners.items():
            T, sec, rep, extra = run(p)
            rows.append(Row(p.name, m, b, metrics.rre(T, p.T_gt), metrics.rte(T, p.T_gt),
                            metrics.rre_rte_success(T, p.T_gt), sec, rep, extra))
    return rows


def summarize(rows: list[Row]) -> list[dict[str, Any]]:
    """Per (bin, method): n, RR, median RRE/RTE over all pairs, mean time per pair."""
    out = []
    bins = sorted({r.bin for r in rows}) + ["all"]
    methods = list(dict.fromkeys(r.method for r in rows))
    for b in bins:
        for m in methods:
            sel = [r for r in rows if r.method == m and (b == "all" or r.bin == b)]
            if not sel:
                continue
            out.append({
                "bin": b, "method": m, "n": len(sel),
                "rr": float(np.mean([r.success for r in sel])),
                "median_rre_deg": float(np.median([r.rre_deg for r in sel])),
                "median_rte_m": float(np.median([r.rte_m for r in sel])),
                "sec_per_pair": float(np.mean([r.seconds for r in sel])),
            })
    return out


def format_table(summary: list[dict[str, Any]]) -> str:
    lines = [f"{'bin':10s} {'method':18s} {'n':>4s} {'RR':>7s} {'med RRE':>9s} {'med RTE':>9s} {'s/pair':>8s}"]
    for s in summary:
        lines.append(f"{s['bin']:10s} {s['method']:18s} {s['n']:4d} {100 * s['rr']:6.1f}% "
                     f"{s['median_rre_deg']:8.2f}° {100 * s['median_rte_m']:7.2f}cm {s['sec_per_pair']:8.3f}")
    return "\n".join(lines)


def seven_scenes_pairs(root: Path, min_overlap: float = 0.1, limit: int | None = None) -> Iterator[Pair]:
    """Pairs of ``7scenes_redkitchen/pair_index_every20.csv`` whose smaller overlap is >= min_overlap,
    built from the raw frames (1 cm clouds, each frame back-projected once)."""
    from gegs.data.rgbd import RGBDSequence, frame_cloud, read_pair_index

    folder = Path(root) / "7scenes_redkitchen"
    seq = RGBDSequence.detect(folder)
    rows = [r for r in read_pair_index(folder / "pair_index_every20.csv")
            if min(r["overlap_src"], r["overlap_tgt"]) >= min_overlap]
    if limit:
        rows = rows[:: max(1, len(rows) // limit)][:limit]
    cache: dict[int, Any] = {}
    for r in rows:
        i, j = int(r["src_frame"]), int(r["tgt_frame"])
        for f in (i, j):
            if f not in cache:
                cache[f] = frame_cloud(seq, f)
        T = np.linalg.inv(seq.pose(j)) @ seq.pose(i)
        yield Pair(cache[i], cache[j], T, {"overlap_bin": r["bin"], "overlap_src": r["overlap_src"],
                                           "overlap_tgt": r["overlap_tgt"]}, name=f"7scenes_{i:03d}_{j:03d}")


def write_json(path: str | Path, rows: list[Row], summary: list[dict[str, Any]]) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps({"summary": summary, "rows": [r.__dict__ for r in rows]}, indent=1))
