"""Whether a coarse pose can be trusted, read from the match evidence alone (no ground truth).

The checks and their calibration (``benchmarks/success_gate.py``): enough inliers, a large enough
inlier fraction, inliers from enough superpoint patch pairs (matches inside one patch pair agree with
*some* pose almost always; agreement across many patches is evidence), and a pose that puts enough of
the source on the target's surface (the verifier's overlap score). One stage object, built from the
``estimator`` block, so the pipeline and the benchmark that calibrates it apply the same rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Verdict:
    """ok: the coarse pose is trusted; reason: the evidence, in a sentence; patches: how many superpoint
    patch pairs the inliers come from."""

    ok: bool
    reason: str
    patches: int


def inlier_patches(group: np.ndarray, inliers: np.ndarray) -> int:
    """How many superpoint matches (patch pairs) the inlier correspondences come from (group -1, a
    global match, belongs to none)."""
    g = np.asarray(group)[np.asarray(inliers, dtype=bool)]
    return int(len(np.unique(g[g >= 0])))


class SuccessGate:
    """``gate(estimate, group)`` -> :class:`Verdict` (``group``: the matches' superpoint match per
    correspondence)."""

    def __init__(self, cfg) -> None:  # cfg: gegs.config.EstimatorConfig
        self.cfg = cfg

    def __call__(self, est, group: np.ndarray) -> Verdict:
        e = self.cfg
        patches = inlier_patches(group, est.inliers)
        if est.n_inliers < e.min_inliers:
            return Verdict(False, f"too few inliers: {est.n_inliers} correspondences agree with the best pose "
                                  f"(need {e.min_inliers}); the clouds may not overlap", patches)
        if est.inlier_ratio < e.min_inlier_ratio:
            return Verdict(False, f"too few inliers: {est.inlier_ratio:.1%} of correspondences agree with the "
                                  f"best pose (need {e.min_inlier_ratio:.0%}); the clouds may not overlap", patches)
        if patches < e.min_inlier_patches:
            return Verdict(False, f"inliers from too few places: the {est.n_inliers} inlier correspondences lie "
                                  f"in {patches} superpoint patch pairs (need {e.min_inlier_patches}); the clouds "
                                  f"may not overlap", patches)
        if est.overlap is not None and est.overlap < e.min_overlap:
            return Verdict(False, f"too little overlap: the best pose puts {est.overlap:.0%} of the source on the "
                                  f"target's surface (need {e.min_overlap:.0%}); the clouds may not overlap",
                           patches)
        return Verdict(True, f"{est.n_inliers} inlier correspondences ({est.inlier_ratio:.1%}) in {patches} patch "
                             f"pairs" + (f", {est.overlap:.0%} of the source on the target"
                                         if est.overlap is not None else ""), patches)
