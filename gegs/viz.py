"""Small helpers shared by the viewers (rerun recording here, the viser scene in ``app/``): subsets,
Gaussian ellipsoid axes, match colors, 8-bit images. numpy/scipy only."""

from __future__ import annotations

import numpy as np

from gegs.geometry.se3 import quat_from_R

GREEN = np.array([40, 200, 60], np.uint8)
RED = np.array([220, 40, 40], np.uint8)


def downsample_idx(n: int, max_points: int, seed: int = 0) -> np.ndarray | None:
    """Sorted indices of a deterministic random subset of ``max_points`` out of ``n`` (None: keep all)."""
    if max_points <= 0 or n <= max_points:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))


def ellipsoid_axes(covariances: np.ndarray, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(K,3,3) covariances -> (half_sizes (K,3) = sigma * sqrt(eigenvalues), quaternions (K,4) wxyz of the
    eigenvectors (``se3.quat_from_R``: GeGS's order; rerun's xyzw is made at its call, in ``gegs.recording``))."""
    C = np.asarray(covariances, np.float64).reshape(-1, 3, 3)
    C = 0.5 * (C + np.swapaxes(C, 1, 2))
    w, V = np.linalg.eigh(C)
    V = V.copy()
    V[np.linalg.det(V) < 0, :, 2] *= -1  # proper rotations
    half = sigma * np.sqrt(np.clip(w, 0.0, None))
    return half.astype(np.float32), quat_from_R(V).astype(np.float32)


def to_u8(rgb: np.ndarray) -> np.ndarray:
    """Colors/images in [0, 1] (or already uint8) -> uint8."""
    a = np.asarray(rgb)
    if a.dtype == np.uint8:
        return a
    return (np.clip(np.nan_to_num(a), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def line_colors(scores: np.ndarray, inlier_mask: np.ndarray | None) -> np.ndarray:
    """(K, 3) uint8: green/red by ``inlier_mask`` when given (ground truth known), else a red -> green
    ramp of the score (min-max over the set)."""
    if inlier_mask is not None:
        return np.where(np.asarray(inlier_mask, bool)[:, None], GREEN, RED).astype(np.uint8)
    s = np.asarray(scores, np.float64)
    if s.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.nanmin(s), np.nanmax(s)
    u = np.zeros_like(s) if not np.isfinite(hi - lo) or hi <= lo else (s - lo) / (hi - lo)
    u = np.nan_to_num(u)[:, None]
    return ((1 - u) * RED + u * GREEN).astype(np.uint8)


def point_spacing(xyz: np.ndarray, sample: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance of a random subset (a point size that suits the cloud)."""
    from scipy.spatial import cKDTree

    x = np.asarray(xyz, np.float64)
    if len(x) < 2:
        return 0.01
    idx = downsample_idx(len(x), sample, seed)
    q = x if idx is None else x[idx]
    d, _ = cKDTree(x).query(q, k=2)
    s = float(np.median(d[:, 1]))
    return s if np.isfinite(s) and s > 0 else 0.01
