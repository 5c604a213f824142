"""Neighbour search, voxel subsampling and the 3DMatch overlap convention.

KD-trees come from SciPy (batch queries in C, no Python loop per point); voxel subsampling from
Open3D's ``voxel_down_sample`` (mean of positions and colors per voxel), which is what produced the
shared pairs, so clouds we build match them point for point.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from gegs.geometry.se3 import apply

# 3DMatch convention (NOTES.md): 2.5 cm voxel clouds, a point overlaps when a point of the other
# cloud lies within 3.75 cm under the ground-truth pose.
OVERLAP_VOXEL = 0.025
OVERLAP_RADIUS = 0.0375


def voxel_downsample(
    xyz: np.ndarray, rgb: np.ndarray | None, voxel: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Voxel-mean subsampling with Open3D (positions and colors averaged per occupied voxel).

    Args:
        xyz: (N, 3) positions. rgb: (N, 3) colors in [0, 1] or None. voxel: edge length in metres.
    Returns:
        (M, 3) float32 positions and (M, 3) float32 colors (or None), M <= N.
    """
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64)))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64))
    down = pcd.voxel_down_sample(float(voxel))
    out_xyz = np.asarray(down.points, dtype=np.float32)
    out_rgb = np.asarray(down.colors, dtype=np.float32) if rgb is not None else None
    return out_xyz, out_rgb


def nearest(query: np.ndarray, ref: np.ndarray, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour of each query point in ``ref``: (distances (N,), indices (N,))."""
    tree = tree if tree is not None else cKDTree(np.asarray(ref, dtype=np.float64))
    d, i = tree.query(np.asarray(query, dtype=np.float64), k=1, workers=-1)
    return d, i


def mutual_pairs(i: np.ndarray, j: np.ndarray, nearest_back: Callable[[np.ndarray], np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The mutual nearest neighbours among candidate pairs: ``j[k]`` is the nearest of ``i[k]`` in the other
    set, and the pair is kept when ``i[k]`` is in turn the nearest of ``j[k]``.

    GeGS's one mutual test, whatever "nearest" means at the caller (a KD-tree in space, the largest
    descriptor dot product, FPFH distance): ``nearest_back(j)`` gives, per entry of ``j``, the index
    of its nearest back in the first set. Returns the kept ``(i, j)``, in their order.
    """
    keep = np.asarray(nearest_back(j)) == i
    return i[keep], j[keep]


def overlap_fraction(a: np.ndarray, b: np.ndarray, radius: float) -> float:
    """Fraction of points of ``a`` with a point of ``b`` within ``radius`` (both in one frame)."""
    if len(a) == 0 or len(b) == 0:
        return 0.0
    # a bounded search: far-away points stop at the radius instead of looking for their true neighbour
    d, _ = cKDTree(np.asarray(b, dtype=np.float64)).query(
        np.asarray(a, dtype=np.float64), k=1, distance_upper_bound=radius * (1 + 1e-9), workers=-1)
    return float(np.mean(d <= radius))


def overlap_ratio(
    src_xyz: np.ndarray,
    tgt_xyz: np.ndarray,
    T: np.ndarray,
    voxel: float | None = OVERLAP_VOXEL,
    radius: float = OVERLAP_RADIUS,
) -> tuple[float, float]:
    """Overlap by the 3DMatch convention: each cloud voxelized at ``voxel`` (skip with None), src
    moved by ``T``, and the fraction of each side with a neighbour within ``radius`` in the other.

    Returns:
        (overlap of src, overlap of tgt). "3DMatch" pairs have min > 0.3, "3DLoMatch" 0.1-0.3.
    """
    T = np.asarray(T, dtype=np.float64)
    if voxel is not None:
        src_xyz, _ = voxel_downsample(src_xyz, None, voxel)
        tgt_xyz, _ = voxel_downsample(tgt_xyz, None, voxel)
    src_in_tgt = apply(T, np.asarray(src_xyz, dtype=np.float64))
    return overlap_fraction(src_in_tgt, tgt_xyz, radius), overlap_fraction(tgt_xyz, src_in_tgt, radius)


def overlap_bin(min_overlap: float) -> str:
    """The benchmark bin a pair falls in by its smaller overlap: '3DMatch' (>= 30%), '3DLoMatch'
    (10-30%) or 'below10'."""
    if min_overlap >= 0.3:
        return "3DMatch"
    if min_overlap >= 0.1:
        return "3DLoMatch"
    return "below10"


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance: mean NN distance a->b plus b->a, halved (metres)."""
    da, _ = nearest(a, b)
    db, _ = nearest(b, a)
    return float(0.5 * (da.mean() + db.mean()))


def estimate_normals(xyz: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    """Unit normals (N, 3) by Open3D's PCA over neighbours within ``radius`` (at most ``max_nn``); the
    sign is arbitrary (point-to-plane terms do not care)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=max_nn))
    return np.asarray(pcd.normals, dtype=np.float64)
