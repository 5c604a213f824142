"""Grid subsampling and the point-to-superpoint partition (pure numpy, no C++ build).

KPConv-FPN backbones work on a pyramid of grid-subsampled clouds; the coarsest level is the set of
superpoints (paper Sec. 3: P -> P~ -> P^). Each dense point belongs to its nearest superpoint, and a
superpoint's patch keeps at most ``patch_size`` of its nearest assigned points (GeoTransformer's
point-to-node partition).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


def grid_subsample(
    xyz: np.ndarray, rgb: np.ndarray | None, voxel: float
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Voxel-mean grid subsampling.

    Args:
        xyz: (N, 3) points. rgb: (N, 3) or None. voxel: cell edge (m).
    Returns:
        (M, 3) float32 cell means, (M, 3) float32 mean colors (or None), and (N,) int64 cell index of
        every input point. Cells are ordered by their integer grid key, so the output is deterministic.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) == 0:
        return np.zeros((0, 3), np.float32), (None if rgb is None else np.zeros((0, 3), np.float32)), np.zeros(0, np.int64)
    keys = np.floor(xyz / voxel).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    m = len(counts)
    out = np.zeros((m, 3))
    for c in range(3):
        out[:, c] = np.bincount(inverse, weights=xyz[:, c], minlength=m) / counts
    out_rgb = None
    if rgb is not None:
        rgb = np.asarray(rgb, dtype=np.float64)
        out_rgb = np.zeros((m, 3))
        for c in range(3):
            out_rgb[:, c] = np.bincount(inverse, weights=rgb[:, c], minlength=m) / counts
        out_rgb = out_rgb.astype(np.float32)
    return out.astype(np.float32), out_rgb, inverse


@dataclass
class Partition:
    """Point-to-superpoint partition.

    Attributes:
        assign: (N,) index of each point's nearest superpoint.
        patches: (K, P) point indices per superpoint, nearest first, padded with -1.
        mask: (K, P) True where ``patches`` holds a point.
    """

    assign: np.ndarray
    patches: np.ndarray
    mask: np.ndarray

    @property
    def counts(self) -> np.ndarray:
        return self.mask.sum(1)

    def patch(self, k: int) -> np.ndarray:
        return self.patches[k][self.mask[k]]


def partition(points: np.ndarray, superpoints: np.ndarray, patch_size: int) -> Partition:
    """Assign each point to its nearest superpoint; keep at most ``patch_size`` nearest per patch."""
    k = len(superpoints)
    d, assign = cKDTree(np.asarray(superpoints, dtype=np.float64)).query(
        np.asarray(points, dtype=np.float64), k=1, workers=-1
    )
    order = np.lexsort((d, assign))  # by superpoint, then by distance
    sorted_assign = assign[order]
    starts = np.searchsorted(sorted_assign, np.arange(k))
    rank = np.arange(len(order)) - starts[sorted_assign]
    keep = rank < patch_size
    patches = -np.ones((k, patch_size), dtype=np.int64)
    patches[sorted_assign[keep], rank[keep]] = order[keep]
    return Partition(assign.astype(np.int64), patches, patches >= 0)
