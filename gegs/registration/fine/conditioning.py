"""The degeneracy test behind ``photometric='auto'``: is the pose pinned by geometry alone?

A flat wall or a corridor leaves directions of the pose that point-to-plane distances
cannot see; only color (L_photo) can. The test measures that at the start pose and
:func:`~gegs.registration.fine.refine` turns L_photo on when the ratio is below ``degenerate_ratio``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from gegs.config import FineConfig
from gegs.geometry.neighbors import estimate_normals
from gegs.geometry.se3 import apply
from gegs.geometry.subsample import grid_subsample
from gegs.registration.fine.geometric import geometric_terms
from gegs.registration.fine.levels import NORMAL_RADIUS, Level


def degeneracy(src_xyz: np.ndarray, tgt_xyz: np.ndarray, T: np.ndarray, s: FineConfig, voxel: float = 0.04) -> float:
    """How well geometry alone constrains the pose at T: the smallest over the largest eigenvalue of
    the point-to-plane Hessian, rotation columns scaled by the overlap's radius (so the ratio has no
    units). A plane leaves three directions free (ratio ~1e-6); rooms measure >= 8e-4 here."""
    sx, _, _ = grid_subsample(src_xyz, None, voxel)
    tx, _, _ = grid_subsample(tgt_xyz, None, voxel)
    lv = Level(voxel, sx.astype(np.float64), tx.astype(np.float64), estimate_normals(tx, NORMAL_RADIUS * voxel), cKDTree(sx),
               cKDTree(tx), None, None, 0.0)
    _, H, _, n = geometric_terms(lv, T, s, 3 * voxel, False)
    if n < 10:
        return 0.0
    D = twist_scale(apply(T, lv.src_xyz))
    e = np.linalg.eigvalsh(D @ H @ D)
    return float(max(e[0], 0.0) / max(e[-1], 1e-30))


def twist_scale(x: np.ndarray) -> np.ndarray:
    """``D`` (6, 6) that makes a pose Hessian unit-free, ``D H D``: the rotation columns scaled by the
    points' mean radius about their centroid (``x``: the source points, moved by the pose)."""
    r = max(float(np.linalg.norm(x - x.mean(0), axis=1).mean()), 1e-6) if len(x) else 1.0
    return np.diag([r, r, r, 1.0, 1.0, 1.0])


def constrained_directions(H: np.ndarray, src_xyz: np.ndarray, T: np.ndarray, ratio: float) -> np.ndarray | None:
    """The projector (6, 6) onto the twist directions a level's Hessian ``H`` constrains: eigenvectors of
    its unit-free form (:func:`twist_scale`, as :func:`degeneracy` reads it) with eigenvalue above
    ``ratio`` times the largest. None when every direction is constrained (or ``H`` is empty): no
    projection. The Adam solver's steps go through it (``solvers.adam_level``: why)."""
    H = np.asarray(H, dtype=np.float64)
    if not np.isfinite(H).all() or np.abs(H).max() <= 0:
        return None
    D = twist_scale(apply(T, np.asarray(src_xyz, np.float64)))
    e, V = np.linalg.eigh(D @ H @ D)
    keep = e > ratio * max(e[-1], 1e-30)
    if keep.all():
        return None
    # in the scaled coordinates y = D^-1 xi the projector is V_k V_k^T; back in xi: D V_k V_k^T D^-1
    return D @ V[:, keep] @ V[:, keep].T @ np.linalg.inv(D)
