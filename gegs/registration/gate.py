"""Whether a coarse pose can be trusted, read from the match evidence alone (no ground truth).

Two rules, chosen by ``estimator.gate``:

- ``'confidence'`` (default): a calibrated probability that the pose is correct (RRE < 15 deg and
  RTE < 30 cm), :mod:`gegs.registration.confidence`; ``ok`` = confidence >= ``estimator.min_confidence``,
  and the fine stage runs unless the confidence is below ``estimator.fine_min_confidence`` (a correct
  low-overlap pose is refined even when it is not yet trusted).
- ``'thresholds'``: the earlier fixed checks (``benchmarks/success_gate.py``): enough inliers, a large
  enough inlier fraction, inliers from enough superpoint patch pairs and a pose that puts enough of the
  source on the target's surface. It refuses low overlap by construction (30% of the source on the
  target), which is why it is no longer the default.

One stage object, built from the ``estimator`` block, so the pipeline and the benchmarks that calibrate
it apply the same rule.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from gegs.registration.confidence import ConfidenceModel, Evidence, gather


@dataclass
class Verdict:
    """ok: the coarse pose is trusted; reason: the evidence, in a sentence; patches: how many superpoint
    patch pairs the inliers come from; confidence: P(pose correct) (None under the threshold rule or
    when no coarse stage ran); run_fine: the fine stage should refine this pose; evidence: what the
    confidence read."""

    ok: bool
    reason: str
    patches: int
    confidence: float | None = None
    run_fine: bool | None = None
    evidence: Evidence | None = None

    def __post_init__(self) -> None:
        if self.run_fine is None:
            self.run_fine = self.ok

    @property
    def outcome(self) -> str:
        """'registered' (trusted), 'uncertain' (not trusted, but likely enough that the fine stage
        refines it) or 'not registered'."""
        return "registered" if self.ok else "uncertain" if self.run_fine else "not registered"


def inlier_patches(group: np.ndarray, inliers: np.ndarray) -> int:
    """How many superpoint matches (patch pairs) the inlier correspondences come from (group -1, a
    global match, belongs to none)."""
    g = np.asarray(group)[np.asarray(inliers, dtype=bool)]
    return int(len(np.unique(g[g >= 0])))


class SuccessGate:
    """``gate(estimate, matches, src, tgt, matcher)`` -> :class:`Verdict` (``src``/``tgt``: the
    :class:`~gegs.registration.superpoints.SuperpointCloud` s the matches index, own frames; ``matcher``:
    whose matches, for its calibration)."""

    def __init__(self, cfg, voxel: float) -> None:  # cfg: gegs.config.EstimatorConfig; voxel: preprocess.voxel
        self.cfg, self.voxel = cfg, float(voxel)
        self.model = ConfidenceModel.load(cfg.confidence_model or None) if cfg.gate == "confidence" else None

    def __call__(self, est, matches, src, tgt, matcher: str, free_space=None) -> Verdict:
        """``free_space``: the pair's :class:`~gegs.registration.visibility.FreeSpace` (None: not known)."""
        patches = inlier_patches(matches.group, est.inliers)
        col = src.has_color and tgt.has_color
        ev = gather(est, matches, patches, src.xyz, tgt.xyz, self.voxel, src.rgb if col else None,
                    tgt.rgb if col else None, free_space)  # ~10 ms; the calibration reads it under either rule
        if self.model is None:
            return dataclasses.replace(self.thresholds(est, patches), evidence=ev)
        e = self.cfg
        p, pro, con = self.model(ev, matcher)
        ok, fine = p >= e.min_confidence, p >= e.fine_min_confidence
        # the reason names the strongest evidence either way (the largest term of the log-odds)
        if ok:
            reason = pro
        elif fine:
            reason = f"{con}, but {pro} (registered from confidence {e.min_confidence:.2f})"
        else:
            reason = f"{con}; the clouds may not overlap"
        return Verdict(bool(ok), reason, patches, float(p), bool(fine), ev)

    @property
    def reads_the_fine_pose(self) -> bool:
        """The calibration has a model for the evidence at the fine stage's pose (:meth:`final`)."""
        return self.model is not None and self.model.reads_the_fine_pose

    def final(self, T: np.ndarray, est, matches, src, tgt, matcher: str, tau: float, verify=None,
              free_space=None) -> Verdict:
        """The verdict on the fine stage's pose ``T``: the same evidence read there
        (:func:`~gegs.registration.confidence.gather_at`), through the calibration's model for it
        (:attr:`reads_the_fine_pose`; else ``confidence`` is None and the coarse verdict stands: the
        evidence is still recorded, for calibrating one). ``tau``: the estimator's inlier distance."""
        from gegs.registration.confidence import gather_at

        col = src.has_color and tgt.has_color
        ev = gather_at(T, est, matches, src.xyz, tgt.xyz, self.voxel, tau, src.rgb if col else None,
                       tgt.rgb if col else None, verify, free_space)
        if not self.reads_the_fine_pose or self.model.family(ev, final=True) is None:
            return Verdict(False, "", ev.patches, None, None, ev)
        p, pro, con = self.model(ev, matcher, final=True)
        e = self.cfg
        ok, kept = p >= e.min_confidence, p >= e.fine_min_confidence
        reason = (pro if ok else f"{con}, after refinement, but {pro} (registered from confidence "
                  f"{e.min_confidence:.2f})" if kept else f"{con}, after refinement; the clouds may not overlap")
        return Verdict(bool(ok), reason, ev.patches, float(p), bool(kept), ev)

    def thresholds(self, est, patches: int) -> Verdict:
        """The fixed-threshold rule (``estimator.gate = 'thresholds'``)."""
        e = self.cfg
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
