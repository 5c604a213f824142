"""``L_geo`` of eq. 11: point-to-plane distances on (mutual) nearest neighbours, Huber-weighted.

Residuals are in level voxels (eq. 11 adds losses of different units, so each is normalized and
averaged over its terms), the normals are the target's, and the Jacobian is that of a left
perturbation ``exp(xi^) T`` (eq. 17): ``d r / d xi = [x x n, n] / v``.
"""

from __future__ import annotations

import numpy as np

from gegs.config import FineConfig
from gegs.geometry.neighbors import mutual_pairs
from gegs.geometry.se3 import apply
from gegs.registration.fine.levels import Level


def nearest_pairs(lv: Level, T: np.ndarray, gate: float, mutual: bool, min_pairs: int = 0):
    """The level's correspondences at pose T: each source point (moved by T) and its nearest target point
    within ``gate`` m, with ``mutual`` only the pairs whose target point has that source point as its
    own nearest (searched in the source frame, on the level's source tree). Returns (x (N, 3) the moved
    source, i, j); the mutual test is skipped when fewer than ``min_pairs`` pairs are within the gate."""
    R, t = T[:3, :3], T[:3, 3]
    x = apply(T, lv.src_xyz)
    d, j = lv.tgt_tree.query(x, k=1, distance_upper_bound=gate, workers=-1)
    i = np.nonzero(np.isfinite(d))[0]
    j = j[i]
    if mutual and len(i) >= max(min_pairs, 1):
        i, j = mutual_pairs(i, j, lambda jj: lv.src_tree.query((lv.tgt_xyz[jj] - t) @ R, k=1, workers=-1)[1])
    return x, i, j


def geometric_terms(lv: Level, T: np.ndarray, s: FineConfig, gate: float | None = None, mutual: bool = True):
    """Point-to-plane on (mutual) nearest neighbours within ``gate`` m: (loss, H (6,6), g (6,), n_pairs)."""
    gate = s.gate * lv.voxel if gate is None else gate
    x, i, j = nearest_pairs(lv, T, gate, mutual, min_pairs=10)
    if len(i) < 10:
        return 0.0, np.zeros((6, 6)), np.zeros(6), 0
    xs, q, n = x[i], lv.tgt_xyz[j], lv.tgt_normals[j]
    r = np.einsum("ki,ki->k", xs - q, n) / lv.voxel
    a = np.abs(r)
    w = np.where(a <= s.huber, 1.0, s.huber / np.maximum(a, 1e-12))  # Huber IRLS weights
    rho = np.where(a <= s.huber, 0.5 * r * r, s.huber * (a - 0.5 * s.huber))
    J = np.concatenate([np.cross(xs, n), n], 1) / lv.voxel  # d r / d xi, left perturbation
    N = len(r)
    H = (J * w[:, None]).T @ J / N
    g = (J * (w * r)[:, None]).sum(0) / N
    return float(rho.mean()), H, g, N
