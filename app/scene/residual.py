"""Residual analytics of a shown pose, without viser: each source point's distance to the target, as
heat-map colors, the inlier fraction, the inliers' RMSE, the median and a histogram (what the scene's
"residual" color mode shows and its ``state()["residual"]`` reports)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from gegs.geometry.se3 import apply

RESIDUAL_BINS_CM = (0.5, 1.0, 2.0, 5.0, 10.0)  # histogram edges shown beside the heat map
OUTLIER = (230, 30, 200)  # magenta: a source point beyond the threshold
TARGET_GREY = (200, 200, 200)  # the target while the source shows its residuals


@dataclass
class Residual:
    colors: np.ndarray  # (N, 3) uint8: blue 0 -> yellow at the threshold, magenta beyond
    stats: dict[str, Any]  # threshold_cm, inlier_fraction, rmse_cm, median_cm, n, histogram, step
    text: str  # the panel's markdown: the figures and a text histogram


def residual(src: np.ndarray, tgt_tree: cKDTree, T: np.ndarray, threshold_cm: float, step: int) -> Residual:
    """The residuals of source points ``src`` (own frame) moved by ``T`` against the target's tree, with
    inliers closer than ``threshold_cm``; ``step`` is recorded in the stats (the step they belong to)."""
    d, _ = tgt_tree.query(apply(T, src.astype(np.float64)), k=1, workers=-1)
    tau = float(threshold_cm) / 100.0
    inl = d < tau
    t = np.clip(d / max(tau, 1e-9), 0.0, 1.0)[:, None]
    blue, yellow = np.array([40, 90, 220.0]), np.array([250, 220, 40.0])
    col = (blue * (1 - t) + yellow * t).astype(np.uint8)
    col[~inl] = OUTLIER
    cm = d * 100
    edges = (0.0, *RESIDUAL_BINS_CM, np.inf)
    hist = np.histogram(cm, bins=edges)[0]
    rmse = float(np.sqrt(np.mean(cm[inl] ** 2))) if inl.any() else None
    stats = {"threshold_cm": round(tau * 100, 3), "inlier_fraction": float(inl.mean()),
             "rmse_cm": rmse, "median_cm": float(np.median(cm)), "n": int(len(d)),
             "histogram": {"edges_cm": list(edges[:-1]), "counts": hist.tolist()},
             "step": step}
    rows = [f"{lo:g}-{hi:g} cm {'#' * int(round(30 * n / len(d)))} {n / len(d):.0%}"
            for lo, hi, n in zip(edges[:-1], edges[1:], hist, strict=True)]
    text = (f"**inliers < {tau * 100:g} cm: {inl.mean():.1%}**, their RMSE "
            f"{'-' if rmse is None else f'{rmse:.2f}'} cm, median distance {np.median(cm):.2f} cm"
            "\n\n```\n" + "\n".join(rows) + "\n```")
    return Residual(col, stats, text)
