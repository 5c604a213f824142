"""A calibrated confidence that a coarse pose is correct, from what inference has (no ground truth).

"Correct" is the bench's registration criterion: RRE < 15 deg and RTE < 30 cm. The confidence is
P(correct | evidence) from a logistic model per matcher, fitted by ``benchmarks/success_gate.py`` on a
calibration split (pairs with and without overlap, every overlap bin) and shipped as data
(``gegs/weights/confidence.json``, its provenance inside). The evidence (:class:`Evidence`):

- the inliers: how many, what fraction of the correspondences, from how many superpoint patch pairs
  (matches inside one patch pair agree with *some* pose almost always; agreement across many patches is
  evidence) and how far they spread (inliers on one wall fix a slide badly);
- the surface under the pose, at several radii: the verifier's occupancy overlap (3 cm cells) and the
  fraction of source points within 1 and within 3 point spacings of a target point; their ratio is how *tightly*
  the overlapping part sits, which separates a true low-overlap pose (little overlap, tight) from two
  unrelated rooms whose floors touch by chance (more overlap, loose);
- the hypotheses: how close the best *different* pose comes to the chosen one's rank (an ambiguity, a
  slide along a row of cabinets, scores near 1);
- the matcher's own mean score on the inliers;
- the colors where the clouds touch (RMS difference after removing the mean offset, so an exposure change
  costs nothing): two unrelated rooms, or a kitchen laid on another part of itself, touch with the wrong
  colors.
- the free space (:mod:`gegs.registration.visibility`): the fraction of one scan the pose puts in space
  the other camera saw through, where both clouds carry their viewpoint (RGB-D frames, synthetic scans;
  NaN for a fused map or a plain cloud file, which the models without it then judge).

After the fine stage the same evidence is read again at the refined pose (:func:`gather_at`: the coarse
correspondences that agree with it, the surface and colors under it, the free space) and, where the
calibration has a model for it (:meth:`ConfidenceModel.family`; the shipped one: where the free space is
known), that is the result's confidence: a correct but rough coarse pose (5-25 cm off at 10-30% overlap)
sits loosely on the target, and refined it sits tightly; a wrong one stays loose.

Low overlap alone is never a reason to refuse here: the old threshold gate asked for 30% of the source
on the target, which a correct pose at 10-30% overlap cannot give by definition (``estimator.gate =
'thresholds'`` keeps it as the alternative).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from gegs.errors import ConfigError
from gegs.geometry.se3 import apply

MODEL_FILE = Path(__file__).resolve().parents[1] / "weights" / "confidence.json"
SAMPLE = 2000  # source points sampled for the surface checks (deterministic)


@dataclass
class Evidence:
    """What the confidence reads, one number each (no ground truth)."""

    n_inliers: int
    inlier_ratio: float
    patches: int  # superpoint patch pairs the inliers come from
    spread: float  # m: std of the inliers' source positions along their second principal axis
    overlap: float  # the verifier's occupancy score of the pose (0 without a verifier)
    near1: float  # fraction of sampled source points within 1 point spacing of a target point, under the pose
    near3: float  # ... within 3 spacings
    runner_up: float  # best different pose's rank / the chosen pose's rank (0: none comes close)
    score: float  # the matcher's mean score on the inlier correspondences
    color: float  # RMS color difference (0-1 scale, the mean offset removed) of source points within one spacing
    spacing: float  # m: the target's point spacing, the unit of the surface radii (:func:`spacing`)
    free_space: float = float("nan")  # fraction of one scan in space the other camera saw through; NaN: not known

    def features(self) -> dict[str, float]:
        """The model's inputs (scale-free where a length enters: spread in point spacings). ``free_space``
        is NaN where it is not known: the calibration then reads its model without it
        (:class:`ConfidenceModel`)."""
        return {"log_inliers": float(np.log1p(self.n_inliers)), "inlier_ratio": self.inlier_ratio,
                "log_patches": float(np.log1p(self.patches)), "log_spread": float(np.log1p(self.spread / self.spacing)),
                "overlap": self.overlap, "near1": self.near1, "near3": self.near3,
                "tight": self.near1 / self.near3 if self.near3 > 0 else 0.0, "runner_up": self.runner_up,
                "score": self.score, "color": self.color,
                "free_space": float(self.free_space),
                # a correct pose leaves a few percent (depth noise, moving things), a wrong one tens: the log
                # spreads the low end, where the raw fraction crowds correct poses together
                "log_free_space": float(np.log(self.free_space + 0.01))}

    def to_json(self) -> dict:
        """JSON-safe: NaN (free space not known) becomes null; :meth:`from_json` reads it back."""
        out = {}
        for k, v in asdict(self).items():
            v = float(v) if isinstance(v, float | np.floating) else int(v)
            out[k] = None if isinstance(v, float) and not np.isfinite(v) else v
        return out

    @classmethod
    def from_json(cls, d: dict) -> Evidence:
        return cls(**{k: (float("nan") if v is None else v) for k, v in d.items()})


def spacing(tree: cKDTree, voxel: float) -> float:
    """The target's point spacing: the median nearest-neighbour distance of a sample, at least ``voxel``
    (a cloud sparser than the grid it was subsampled on, e.g. a 5 cm fragment, would otherwise read as
    loosely aligned at a correct pose)."""
    n = tree.n
    idx = np.random.default_rng(0).choice(n, min(n, 500), replace=False)
    d, _ = tree.query(tree.data[idx], k=2)
    return max(float(voxel), float(np.median(d[:, 1]))) if n > 1 else float(voxel)


def gather(est, matches, patches: int, src_xyz: np.ndarray, tgt_xyz: np.ndarray, voxel: float,
           src_rgb: np.ndarray | None = None, tgt_rgb: np.ndarray | None = None, free_space=None) -> Evidence:
    """The :class:`Evidence` of ``est`` (an :class:`~gegs.registration.estimators.Estimate`) on
    ``matches``; ``src_xyz`` (N, 3) / ``tgt_xyz`` (M, 3): the clouds the matches index (own frames), with
    their colors (N, 3) / (M, 3) in [0, 1] when known; ``voxel``: the grid they were subsampled on (the
    surface radii are 1 and 3 point spacings); ``free_space``: a
    :class:`~gegs.registration.visibility.FreeSpace` of the pair (None: not known)."""
    inl = np.asarray(est.inliers, dtype=bool)
    P = np.asarray(matches.src_xyz, dtype=np.float64)[inl] if len(inl) else np.zeros((0, 3))
    spread = 0.0
    if len(P) >= 3:
        ev = np.linalg.eigvalsh(np.cov(P.T))
        spread = float(np.sqrt(max(ev[1], 0.0)))
    score = float(np.mean(np.asarray(matches.scores)[inl])) if inl.any() else 0.0
    src = np.asarray(src_xyz, dtype=np.float64)
    pick = np.arange(len(src))
    if len(src) > SAMPLE:
        pick = np.random.default_rng(0).choice(len(src), SAMPLE, replace=False)
        src = src[pick]
    tree = cKDTree(np.asarray(tgt_xyz, dtype=np.float64))
    r = spacing(tree, voxel)
    d, j = tree.query(apply(est.T, src), distance_upper_bound=3 * r)
    near = d <= r
    color = 0.0
    if src_rgb is not None and tgt_rgb is not None and near.sum() >= 10:
        # an exposure or white-balance change is a shift of the mean: removed, what is left is disagreement
        dc = np.asarray(src_rgb, np.float64)[pick[near]] - np.asarray(tgt_rgb, np.float64)[j[near]]
        color = float(np.sqrt(np.mean(np.sum((dc - dc.mean(0)) ** 2, axis=1))))
    fs = float(free_space(est.T)) if free_space is not None else float("nan")
    return Evidence(int(est.n_inliers), float(est.inlier_ratio), int(patches), spread,
                    float(est.overlap or 0.0), float(np.mean(near)), float(np.mean(d <= 3 * r)),
                    float(est.runner_up or 0.0), score, color, r, fs)


def gather_at(T: np.ndarray, est, matches, src_xyz: np.ndarray, tgt_xyz: np.ndarray, voxel: float, tau: float,
              src_rgb: np.ndarray | None = None, tgt_rgb: np.ndarray | None = None, verify=None,
              free_space=None) -> Evidence:
    """The :class:`Evidence` of pose ``T`` (the fine stage's) on the coarse stage's ``matches``: its
    inliers are the correspondences within ``tau`` (the estimator's inlier distance) under ``T``; the
    surface, colors and (with ``verify``, an :class:`~gegs.registration.verify.OverlapVerifier`) the
    occupancy overlap are read at ``T``; the runner-up is the coarse stage's (the hypotheses were its)."""
    from dataclasses import replace

    from gegs.registration.gate import inlier_patches

    P, Q = np.asarray(matches.src_xyz, np.float64), np.asarray(matches.tgt_xyz, np.float64)
    inl = np.linalg.norm(apply(T, P) - Q, axis=1) < tau if len(P) else np.zeros(0, bool)
    overlap = float(verify(T)) if verify is not None else est.overlap
    at = replace(est, T=np.asarray(T, np.float64), inliers=inl, n_inliers=int(inl.sum()),
                 inlier_ratio=float(inl.mean()) if len(inl) else 0.0, overlap=overlap)
    return gather(at, matches, inlier_patches(matches.group, inl), src_xyz, tgt_xyz, voxel, src_rgb, tgt_rgb,
                  free_space)


def _phrase(name: str, e: Evidence, pro: bool) -> str:
    """The evidence behind one feature, in words (``pro``: it speaks for the pose)."""
    if name == "runner_up":
        if e.runner_up <= 0:
            return "no other pose comes close"
        return (f"the next-best different pose scores only {e.runner_up:.0%} of this one" if pro
                else f"another pose scores {e.runner_up:.0%} of this one (an ambiguity)")
    if name in _FREE_SPACE:
        return (f"only {e.free_space:.0%} of either scan lies in space the other camera saw through" if pro
                else f"{e.free_space:.0%} of one scan lies in space the other camera saw through")
    if name == "color":
        return (f"the colors agree where the clouds touch ({e.color:.2f} RMS, 0-1 scale)" if pro
                else f"the colors where the clouds touch differ by {e.color:.2f} RMS (0-1 scale)")
    return {
        "log_inliers": f"{e.n_inliers} inlier correspondences",
        "inlier_ratio": f"{e.inlier_ratio:.1%} of the correspondences agree with the pose",
        "log_patches": f"the inliers lie in {e.patches} superpoint patch pairs",
        "log_spread": f"the inliers spread {e.spread:.2f} m across (second axis)",
        "overlap": f"the pose puts {e.overlap:.0%} of the source on the target's surface",
        "near1": f"{e.near1:.0%} of the source lies within one point spacing of the target",
        "near3": f"{e.near3:.0%} of the source lies within three point spacings of the target",
        "tight": (f"{e.near1 / e.near3:.0%} of the overlapping source sits within one point spacing"
                  if e.near3 > 0 else "no source point lies near the target"),
        "score": f"the matches' mean score is {e.score:.2f}",
    }[name]


@dataclass
class Logistic:
    """p = sigmoid(b + sum_j w_j (x_j - mean_j) / scale_j) over named features."""

    features: list[str]
    mean: list[float]
    scale: list[float]
    coef: list[float]
    intercept: float

    def terms(self, x: dict[str, float]) -> np.ndarray:
        """Per-feature contributions to the log-odds."""
        v = np.array([x[f] for f in self.features], dtype=np.float64)
        return np.asarray(self.coef) * (v - np.asarray(self.mean)) / np.asarray(self.scale)

    def __call__(self, x: dict[str, float]) -> float:
        z = self.intercept + float(self.terms(x).sum())
        return float(1.0 / (1.0 + np.exp(-np.clip(z, -40, 40))))


def fit_logistic(X: np.ndarray, y: np.ndarray, features: list[str], l2: float = 1.0,
                 iterations: int = 100) -> Logistic:
    """Maximum-likelihood logistic regression with an L2 penalty on the standardized weights (Newton).
    X (n, f), y (n,) in {0, 1}."""
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    mean, scale = X.mean(0), X.std(0)
    scale[scale < 1e-9] = 1.0
    Z = np.hstack([np.ones((len(X), 1)), (X - mean) / scale])
    w = np.zeros(Z.shape[1])
    R = l2 * np.eye(Z.shape[1])
    R[0, 0] = 0.0  # the intercept is not penalized
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(Z @ w, -40, 40)))
        g = Z.T @ (p - y) + R @ w
        H = (Z * (p * (1 - p))[:, None]).T @ Z + R
        step = np.linalg.solve(H + 1e-9 * np.eye(len(w)), g)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return Logistic(list(features), mean.tolist(), scale.tolist(), w[1:].tolist(), float(w[0]))


class ConfidenceModel:
    """The shipped (or a user's) calibration: one :class:`Logistic` per matcher (a matcher without its own
    model uses ``default``'s) and the thresholds the calibration chose (see ``provenance``).

    Up to four families, each ``{matcher: Logistic}``: ``models`` (the coarse pose's evidence without the
    free space: clouds that do not carry their viewpoint), ``free_space_models`` (with it: scans that do),
    and the same two read at the fine stage's pose (``final_models``, ``free_space_final_models``) where
    the calibration has them. A result is judged by the most informed family its evidence allows; one
    threshold serves all (the calibration chooses it over every family's verdicts)."""

    FAMILIES = ("models", "free_space_models", "final_models", "free_space_final_models")

    def __init__(self, data: dict, source: str = "") -> None:
        try:
            fam = {f: {k: Logistic(**v) for k, v in data.get(f, {}).items()} for f in self.FAMILIES}
            self.models, self.free_space_models = fam["models"], fam["free_space_models"]
            self.final_models, self.free_space_final_models = fam["final_models"], fam["free_space_final_models"]
            if not self.models:
                raise KeyError("models")
            self.default = data.get("default", next(iter(self.models)))
            self.threshold = float(data["threshold"])
            self.rule_out = float(data["rule_out"])
            self.provenance = data.get("provenance", {})
            for f in self.FAMILIES:
                for m in fam[f].values():
                    if not (len(m.features) == len(m.mean) == len(m.scale) == len(m.coef)):
                        raise ValueError("features, mean, scale and coef differ in length")
                    bad = [x for x in m.features if x not in _FEATURES]
                    if bad:
                        raise ValueError(f"unknown feature {bad[0]!r} (expected one of {', '.join(_FEATURES)})")
                    reads = [x for x in m.features if x in _FREE_SPACE]
                    if reads and not f.startswith("free_space"):
                        raise ValueError(f"{f}: reads {reads[0]}, which only the free_space_* families may")
        except (KeyError, TypeError, ValueError, StopIteration) as e:
            raise ConfigError(f"confidence model {source or '(given)'}: {e}") from None

    @classmethod
    def load(cls, path: str | Path | None = None) -> ConfidenceModel:
        p = Path(path) if path else MODEL_FILE
        try:
            data = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"config estimator.confidence_model: {str(p)!r}: not a readable JSON file ({e})") from None
        return cls(data, str(p))

    def to_json(self) -> dict:
        out = {"models": {k: asdict(v) for k, v in self.models.items()}, "default": self.default,
               "threshold": self.threshold, "rule_out": self.rule_out, "provenance": self.provenance}
        for f in self.FAMILIES[1:]:
            if getattr(self, f):
                out[f] = {k: asdict(v) for k, v in getattr(self, f).items()}
        return out

    def family(self, e: Evidence, final: bool = False) -> dict[str, Logistic] | None:
        """The models that judge ``e``: the most informed family the calibration has for it. At the fine
        stage's pose (``final``): ``free_space_final_models`` where ``e`` has the free space, else
        ``final_models``; None where neither applies (the coarse verdict then stands). At the coarse pose:
        ``free_space_models`` where ``e`` has it, else ``models``."""
        known = bool(np.isfinite(e.free_space))
        if final:
            if known and self.free_space_final_models:
                return self.free_space_final_models
            return self.final_models or None
        return self.free_space_models if known and self.free_space_models else self.models

    @property
    def reads_the_fine_pose(self) -> bool:
        """Some family judges the evidence at the fine stage's pose."""
        return bool(self.final_models or self.free_space_final_models)

    def __call__(self, e: Evidence, matcher: str, final: bool = False) -> tuple[float, str, str]:
        """(confidence, the strongest evidence for, the strongest against), each in words. ``final``: the
        evidence was read at the fine stage's pose (its model; the coarse one when there is none)."""
        models = self.family(e, final)
        if models is None:
            raise ValueError("no model of the refined pose's evidence applies (check family() first)")
        m = models.get(matcher, models.get(self.default) or next(iter(models.values())))
        x = e.features()
        t = m.terms(x)
        return m(x), _phrase(m.features[int(np.argmax(t))], e, True), _phrase(m.features[int(np.argmin(t))], e, False)


_FREE_SPACE = ("free_space", "log_free_space")
_FEATURES = tuple(Evidence(0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0).features())

