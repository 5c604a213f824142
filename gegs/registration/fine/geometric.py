"""``L_geo`` of eq. 11: point-to-plane distances on (mutual) nearest neighbours, Huber-weighted.

Residuals are in level voxels (eq. 11 adds losses of different units, so each is normalized and
averaged over its terms), the normals are the target's, and the Jacobian is that of a left
perturbation ``exp(xi^) T`` (eq. 17): ``d r / d xi = [x x n, n] / v``.
"""

from __future__ import annotations

import numpy as np

from gegs.config import FineConfig
from gegs.geometry.se3 import apply
from gegs.registration.fine.levels import Level


def geometric_terms(lv: Level, T: np.ndarray, s: FineConfig, gate: float | None = None, mutual: bool = True):
    """Point-to-plane on (mutual) nearest neighbours within ``gate`` m: (loss, H (6,6), g (6,), n_pairs)."""
    R, t = T[:3, :3], T[:3, 3]
    x = apply(T, lv.src_xyz)
    gate = s.gate * lv.voxel if gate is None else gate
    d, j = lv.tgt_tree.query(x, k=1, distance_upper_bound=gate, workers=-1)
    ok = np.isfinite(d)
    i = np.nonzero(ok)[0]
    j = j[ok]
    if len(i) < 10:
        return 0.0, np.zeros((6, 6)), np.zeros(6), 0
    if mutual:
        back = (lv.tgt_xyz[j] - t) @ R  # target points in the source frame
        _, ib = lv.src_tree.query(back, k=1, workers=-1)
        keep = ib == i
        i, j = i[keep], j[keep]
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
