"""Registration metrics (paper appendix A.3, eq. 25-32) and the field's conventions.

Inference never needs ground truth; these functions take it when it is known.

Conventions (stated once, used everywhere):

- RRE (eq. 30) is defined in radians in the paper; its tables, and the field, report **degrees**.
  :func:`rre` returns degrees unless ``degrees=False``.
- RTE (eq. 31) in metres.
- Registration recall comes in three flavours:

  * ``rr_indoor`` (eq. 27-28): RMSE over ground-truth correspondences below 0.2 m. The paper writes
    eq. 27 with the target point ``q_j``; the field (3DMatch, GeoTransformer) measures
    ``||T_est p - T_gt p||`` over the ground-truth correspondence set, which removes the sampling gap
    between ``T_gt p`` and its neighbour ``q_j``. We use the field's reading (:func:`rmse_gt_corr`);
    the literal one is :func:`rmse_gt_corr` with ``literal=True``.
  * the 3DMatch protocol's RMSE from a ``gt.info`` 6x6 information matrix (:func:`rmse_info`).
  * ``rre_rte_success``: RRE < 15 deg and RTE < 0.3 m, the convention of the paper's tables.
  * ``rr_outdoor`` (eq. 32): RRE < 3 deg and RTE < 1.5 m, as the paper writes it (note that
    GeoTransformer/Predator's KITTI protocol uses 5 deg / 2 m; both are parameters).

- IR (eq. 25) at 0.1 m, FMR (eq. 26) at IR >= 0.05, PIR (eq. 29) at 0.05 m.

RRE/RTE aggregated over a benchmark: GeoTransformer averages over successful pairs in its eval script
and over all pairs in its test script; :func:`summarize` reports medians over all pairs and means over
successful pairs, and says so in its keys.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from gegs.geometry.se3 import apply, invert, quat_from_R

INDOOR_RMSE_THRESHOLD = 0.2  # m, eq. 28
RRE_THRESHOLD_DEG = 15.0  # tables' convention
RTE_THRESHOLD_M = 0.3
OUTDOOR_RRE_DEG = 3.0  # eq. 32 as written
OUTDOOR_RTE_M = 1.5
IR_THRESHOLD = 0.1  # m, eq. 25
FMR_THRESHOLD = 0.05  # eq. 26
PIR_THRESHOLD = 0.05  # m, eq. 29
GT_CORR_RADIUS = 0.0375  # m, 3DMatch: 1.5 x the 2.5 cm voxel


def rre(T_est: np.ndarray, T_gt: np.ndarray, degrees: bool = True) -> float:
    """Relative rotation error, eq. 30: ``arccos((tr(R^T R_gt) - 1) / 2)``."""
    R, Rg = np.asarray(T_est)[:3, :3], np.asarray(T_gt)[:3, :3]
    c = np.clip((np.trace(R.T @ Rg) - 1.0) / 2.0, -1.0, 1.0)
    a = float(np.arccos(c))
    return float(np.degrees(a)) if degrees else a


def rte(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative translation error, eq. 31: ``||t - t_gt||`` in metres."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]))


def gt_correspondences(
    src_xyz: np.ndarray, tgt_xyz: np.ndarray, T_gt: np.ndarray, radius: float = GT_CORR_RADIUS
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth correspondence set C*: source points whose nearest target point under ``T_gt``
    lies within ``radius``. Returns (src indices, tgt indices)."""
    src_in_tgt = _apply(T_gt, src_xyz)
    from scipy.spatial import cKDTree  # here, not at import: `gegs register` pays 0.7 s for scipy.spatial

    d, j = cKDTree(np.asarray(tgt_xyz, dtype=np.float64)).query(
        src_in_tgt, k=1, distance_upper_bound=radius * (1 + 1e-9), workers=-1)
    keep = d <= radius
    return np.nonzero(keep)[0], j[keep]


def rmse_gt_corr(
    src_xyz: np.ndarray,
    tgt_xyz: np.ndarray,
    T_est: np.ndarray,
    T_gt: np.ndarray,
    radius: float = GT_CORR_RADIUS,
    literal: bool = False,
    gt_corr: tuple[np.ndarray, np.ndarray] | None = None,
) -> float:
    """RMSE over ground-truth correspondences, eq. 27.

    Field reading (default): ``sqrt(mean ||T_est p - T_gt p||^2)`` over C*. ``literal=True`` uses the
    paper's ``||T_est p_i - q_j||`` with q_j the matched target point. Returns ``inf`` when C* is empty.
    ``gt_corr``: C* as :func:`gt_correspondences` returns it, when the caller scores several poses of
    one pair (it depends on the pair alone).
    """
    si, tj = gt_corr if gt_corr is not None else gt_correspondences(src_xyz, tgt_xyz, T_gt, radius)
    if len(si) == 0:
        return float("inf")
    p = np.asarray(src_xyz, dtype=np.float64)[si]
    est = _apply(T_est, p)
    ref = np.asarray(tgt_xyz, dtype=np.float64)[tj] if literal else _apply(T_gt, p)
    return float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))


def rmse_info(T_est: np.ndarray, T_gt: np.ndarray, info: np.ndarray) -> float:
    """The 3DMatch protocol's RMSE from a gt.info 6x6 information matrix.

    ``E = inv(T_gt) @ T_est``, ``e = [t, q.x, q.y, q.z]`` with ``q = quat(E)`` (w, x, y, z),
    ``p = e^T info e / info[0, 0]``; RMSE = ``sqrt(p)`` (success when ``p <= 0.2**2``).
    """
    E = invert(T_gt) @ np.asarray(T_est, dtype=np.float64)
    q = quat_from_R(E[:3, :3])
    e = np.concatenate([E[:3, 3], q[1:]])
    info = np.asarray(info, dtype=np.float64).reshape(6, 6)
    p = float(e @ info @ e / info[0, 0])
    return float(np.sqrt(max(p, 0.0)))


def rre_rte_success(
    T_est: np.ndarray, T_gt: np.ndarray, rre_deg: float = RRE_THRESHOLD_DEG, rte_m: float = RTE_THRESHOLD_M
) -> bool:
    """The tables' success test: RRE < 15 deg and RTE < 0.3 m."""
    return rre(T_est, T_gt) < rre_deg and rte(T_est, T_gt) < rte_m


def rr_indoor(rmses: Sequence[float], threshold: float = INDOOR_RMSE_THRESHOLD) -> float:
    """Eq. 28: fraction of pairs with RMSE < threshold (0.2 m)."""
    r = np.asarray(rmses, dtype=np.float64)
    return float(np.mean(r < threshold)) if len(r) else float("nan")


def rr_outdoor(
    rres_deg: Sequence[float], rtes_m: Sequence[float], rre_deg: float = OUTDOOR_RRE_DEG, rte_m: float = OUTDOOR_RTE_M
) -> float:
    """Eq. 32: fraction of pairs with RRE < 3 deg and RTE < 1.5 m (as the paper writes it)."""
    a, b = np.asarray(rres_deg, dtype=np.float64), np.asarray(rtes_m, dtype=np.float64)
    return float(np.mean((a < rre_deg) & (b < rte_m))) if len(a) else float("nan")


def inlier_ratio(
    src_corr: np.ndarray, tgt_corr: np.ndarray, T_gt: np.ndarray, threshold: float = IR_THRESHOLD
) -> float:
    """Eq. 25: fraction of putative correspondences (src_corr[k], tgt_corr[k]), each (K, 3), whose
    residual ``||T_gt p - q||`` is below ``threshold`` (0.1 m). 0 for no correspondences."""
    if len(src_corr) == 0:
        return 0.0
    r = np.linalg.norm(_apply(T_gt, src_corr) - np.asarray(tgt_corr, dtype=np.float64), axis=1)
    return float(np.mean(r < threshold))


def expected_calibration_error(p: Sequence[float], y: Sequence[bool], bins: int = 10) -> float:
    """ECE of predicted probabilities ``p`` against outcomes ``y``: the count-weighted |mean predicted -
    fraction observed| over ``bins`` equal-width bins of ``p`` (NaN for no predictions)."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(p) == 0:
        return float("nan")
    k = np.minimum((p * bins).astype(int), bins - 1)
    return float(sum(abs(p[k == b].mean() - y[k == b].mean()) * (k == b).sum() for b in np.unique(k)) / len(p))


def feature_matching_recall(irs: Sequence[float], eta: float = FMR_THRESHOLD) -> float:
    """Eq. 26: fraction of pairs whose inlier ratio is >= eta (0.05)."""
    a = np.asarray(irs, dtype=np.float64)
    return float(np.mean(a >= eta)) if len(a) else float("nan")


def patch_inlier_ratio(
    src_xyz: np.ndarray,
    tgt_xyz: np.ndarray,
    src_patches: Sequence[np.ndarray],
    tgt_patches: Sequence[np.ndarray],
    matches: np.ndarray,
    T_gt: np.ndarray,
    threshold: float = PIR_THRESHOLD,
) -> float:
    """Eq. 29: fraction of superpoint matches (a, b) whose patches hold at least one point pair
    within ``threshold`` (0.05 m) under ``T_gt``.

    Args:
        src_xyz, tgt_xyz: (N, 3), (M, 3) dense points.
        src_patches, tgt_patches: per superpoint, the indices of its points into src_xyz / tgt_xyz.
        matches: (K, 2) superpoint index pairs (src, tgt).
    """
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    if len(matches) == 0:
        return 0.0
    src_t = _apply(T_gt, src_xyz)
    tgt = np.asarray(tgt_xyz, dtype=np.float64)
    hits = 0
    for a, b in matches:
        ps, pt = src_t[np.asarray(src_patches[a])], tgt[np.asarray(tgt_patches[b])]
        if len(ps) == 0 or len(pt) == 0:
            continue
        from scipy.spatial import cKDTree

        d, _ = cKDTree(pt).query(ps, k=1, distance_upper_bound=threshold)
        hits += bool(np.any(np.isfinite(d)))
    return hits / len(matches)


@dataclass
class PoseMetrics:
    """Per-pair errors of an estimate against ground truth."""

    rre_deg: float
    rte_m: float
    rmse_m: float | None
    success: bool  # RRE < 15 deg and RTE < 0.3 m
    success_rmse: bool | None  # RMSE < 0.2 m (indoor RR)

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_pose(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    src_xyz: np.ndarray | None = None,
    tgt_xyz: np.ndarray | None = None,
    info: np.ndarray | None = None,
    gt_corr: tuple[np.ndarray, np.ndarray] | None = None,
) -> PoseMetrics:
    """All per-pair pose metrics. RMSE from ``info`` (3DMatch protocol) when given, else over
    ground-truth correspondences when the clouds are given (``gt_corr``: those, precomputed), else None."""
    rmse: float | None = None
    if info is not None:
        rmse = rmse_info(T_est, T_gt, info)
    elif src_xyz is not None and tgt_xyz is not None:
        rmse = rmse_gt_corr(src_xyz, tgt_xyz, T_est, T_gt, gt_corr=gt_corr)
    return PoseMetrics(
        rre_deg=rre(T_est, T_gt),
        rte_m=rte(T_est, T_gt),
        rmse_m=rmse,
        success=rre_rte_success(T_est, T_gt),
        success_rmse=None if rmse is None else bool(rmse < INDOOR_RMSE_THRESHOLD),
    )


def summarize(per_pair: Sequence[PoseMetrics]) -> dict:
    """Benchmark aggregate: RR (RRE/RTE test and RMSE test), median RRE/RTE over all pairs, mean
    RRE/RTE over successful pairs (GeoTransformer's eval-script convention)."""
    n = len(per_pair)
    if n == 0:
        return {"n": 0}
    rres = np.array([m.rre_deg for m in per_pair])
    rtes = np.array([m.rte_m for m in per_pair])
    ok = np.array([m.success for m in per_pair])
    out = {
        "n": n,
        "rr": float(ok.mean()),
        "median_rre_deg_all": float(np.median(rres)),
        "median_rte_m_all": float(np.median(rtes)),
        "mean_rre_deg_successful": float(rres[ok].mean()) if ok.any() else float("nan"),
        "mean_rte_m_successful": float(rtes[ok].mean()) if ok.any() else float("nan"),
    }
    rm = [m.success_rmse for m in per_pair if m.success_rmse is not None]
    if rm:
        out["rr_rmse"] = float(np.mean(rm))
    return out


def _apply(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return apply(T, np.asarray(xyz, dtype=np.float64))


def fitness(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, distance: float) -> tuple[float, float]:
    """Open3D's ``evaluate_registration`` (no ground truth): the fraction of source points with a target
    point within ``distance`` once moved by ``T``, and the RMS distance over those -> (fitness,
    inlier_rmse); (0, 0) with no source points or no correspondence. Positions as float64."""
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if len(src) == 0 or len(tgt) == 0:
        return 0.0, 0.0
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(tgt).query(apply(np.asarray(T, dtype=np.float64), src), k=1, distance_upper_bound=distance)
    hit = dist < distance
    n = int(hit.sum())
    if n == 0:
        return 0.0, 0.0
    return n / len(src), float(np.sqrt(np.mean(dist[hit] ** 2)))
