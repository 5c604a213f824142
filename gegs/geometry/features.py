"""Training-free point descriptors: Open3D FPFH plus a color-histogram block.

FPFH (Rusu et al.) describes local geometry only; on large flat areas (walls, table tops) it is
ambiguous, which is exactly where color tells places apart. The color block is a histogram of the
neighbourhood's HSV values: hue weighted by saturation (hue is meaningless on grey), saturation, and
value. Exposure changes between scans (7-Scenes: per-channel gains 0.73-1.4) shift V the most, so V
gets half the weight of H and S.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from gegs.geometry.color import rgb_to_hsv
from gegs.geometry.subsample import grid_subsample


@dataclass
class DescribedCloud:
    """Points at the descriptor level with their descriptors.

    Attributes: xyz (N, 3); rgb (N, 3); normals (N, 3); desc (N, D) float32, L2-normalized rows.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray
    desc: np.ndarray


def color_histograms(xyz: np.ndarray, rgb: np.ndarray, radius: float, bins: int, k: int = 48) -> np.ndarray:
    """Per point, the normalized HSV histogram of its (at most k) neighbours within ``radius``.

    Returns (N, 3 * bins) float32, rows L2-normalized.
    """
    n = len(xyz)
    tree = cKDTree(xyz)
    k = min(k, n)
    d, nb = tree.query(xyz, k=k, distance_upper_bound=radius, workers=-1)
    valid = np.isfinite(d)
    nb = np.where(valid, nb, 0)
    hsv = rgb_to_hsv(rgb)
    hb = np.minimum((hsv[:, 0] * bins).astype(np.int64), bins - 1)
    sb = np.minimum((hsv[:, 1] * bins).astype(np.int64), bins - 1)
    vb = np.minimum((hsv[:, 2] * bins).astype(np.int64), bins - 1)
    w = valid.astype(np.float32).ravel()
    base = (np.arange(n) * (3 * bins))[:, None]
    sat = hsv[:, 1][nb].ravel()
    size = n * 3 * bins
    out = (np.bincount((base + hb[nb]).ravel(), weights=w * sat, minlength=size)
           + np.bincount((base + bins + sb[nb]).ravel(), weights=w, minlength=size)
           + np.bincount((base + 2 * bins + vb[nb]).ravel(), weights=0.5 * w, minlength=size))
    out = out.reshape(n, 3 * bins).astype(np.float32)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-8)
    return out


def compute_descriptors(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    voxel: float,
    normal_radius: float = 2.0,
    feature_radius: float = 5.0,
    color_bins: int = 6,
    color_weight: float = 0.6,
) -> DescribedCloud:
    """Subsample at ``voxel`` and compute FPFH (+ color) descriptors; radii are in voxels."""
    import open3d as o3d

    pts, cols, _ = grid_subsample(xyz, rgb if rgb is not None else np.full_like(xyz, 0.5), voxel)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * normal_radius, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * feature_radius, max_nn=100)
    )
    f = np.asarray(fpfh.data, dtype=np.float32).T.copy()
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-8)
    blocks = [f]
    if rgb is not None and color_bins > 0 and color_weight > 0:
        blocks.append(color_weight * color_histograms(pts, cols, voxel * feature_radius, color_bins))
    desc = np.concatenate(blocks, 1)
    desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-8)
    return DescribedCloud(pts, cols, np.asarray(pcd.normals, dtype=np.float32), desc.astype(np.float32))
