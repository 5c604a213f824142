"""Virtual cameras for the fine stage: views that see the overlap of the coarse-aligned clouds.

The overlap is the set of source points (moved by the current pose) with a target point within a
radius. Views look at its centroid from along its mean normal (normals oriented toward the target's
origin, which for sensor-frame clouds is where the scan was taken from; elsewhere it only picks a
side), the first straight on and the others tilted on a cone around it, at the distance that fits the
overlap's extent into the field of view.

Image size follows the Gaussians' size: the focal length that makes a Gaussian of std ``sigma`` at
the overlap's depth about ``target_px`` pixels wide, clamped to [min_size, max_size] (coarse levels
render small images, fine levels larger ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Views:
    """V pinhole cameras. viewmats (V, 4, 4) world -> camera (OpenCV axes); Ks (V, 3, 3)."""

    viewmats: np.ndarray
    Ks: np.ndarray
    width: int
    height: int
    center: np.ndarray  # (3,) the overlap centroid the views look at
    distance: float


def look_at_world_to_cam(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """World -> camera matrix of a camera at ``eye`` looking at ``target`` (OpenCV: x right, y down,
    z forward), with world ``up`` (default -y, the OpenCV camera convention of RGB-D frames) on top."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= max(np.linalg.norm(z), 1e-12)
    up = np.array([0.0, -1.0, 0.0]) if up is None else np.asarray(up, float)
    if abs(up @ z) > 0.95:  # looking along up: any perpendicular will do
        up = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    y = -up - (-up @ z) * z  # image down
    y /= np.linalg.norm(y)
    x = np.cross(y, z)  # right-handed: x = y cross z
    R = np.stack([x, y, z])  # rows: the camera axes in world coordinates
    V = np.eye(4)
    V[:3, :3] = R
    V[:3, 3] = -R @ np.asarray(eye, float)
    return V


def overlap_points(src_in_tgt: np.ndarray, tgt: np.ndarray, radius: float, tree: cKDTree | None = None) -> np.ndarray:
    """Source points (already in the target frame) with a target point within ``radius``."""
    tree = tree or cKDTree(tgt)
    d, _ = tree.query(src_in_tgt, k=1, distance_upper_bound=radius, workers=-1)
    return src_in_tgt[np.isfinite(d)]


def overlap_views(
    overlap: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    n_views: int = 4,
    fov_deg: float = 60.0,
    tilt_deg: float = 25.0,
    sigma: float = 0.01,
    target_px: float = 1.5,
    min_size: int = 32,
    max_size: int = 128,
    viewpoint: np.ndarray | None = None,
) -> Views:
    """Place ``n_views`` (1-6) cameras around the overlap (see the module docstring).

    Args:
        overlap: (K, 3) overlap points in the target frame. normals: (K, 3) or None.
        sigma: the rendered Gaussians' std (m); sets the image size with ``target_px``.
        viewpoint: where the normals are oriented toward (default: the origin).
    """
    c = overlap.mean(0)
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, float)
    to_vp = vp - c
    if normals is not None and len(normals):
        n = normals * np.sign(np.einsum("ki,ki->k", vp - overlap, normals))[:, None]
        axis = n.mean(0)
    else:
        axis = to_vp
    if np.linalg.norm(axis) < 1e-6:
        axis = to_vp if np.linalg.norm(to_vp) > 1e-6 else np.array([0.0, 0.0, -1.0])
    axis /= np.linalg.norm(axis)
    # blend toward the viewpoint: a room seen from inside is better viewed from where it was scanned
    if np.linalg.norm(to_vp) > 1e-6:
        axis = axis + to_vp / np.linalg.norm(to_vp)
        axis /= np.linalg.norm(axis)
    spread = np.linalg.norm(overlap - c, axis=1)
    radius = float(np.percentile(spread, 90)) if len(spread) else 1.0
    half = np.radians(fov_deg) / 2
    dist = max(radius / np.tan(half) * 1.05, 0.3)
    # image size from the Gaussians' projected size at that distance
    f = target_px * dist / max(sigma, 1e-6)
    size = int(np.clip(2 * f * np.tan(half), min_size, max_size))
    f = size / (2 * np.tan(half))
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    # cone of directions around the axis
    a = axis
    p = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    p /= np.linalg.norm(p)
    q = np.cross(a, p)
    dirs = [a]
    t = np.radians(tilt_deg)
    for k in range(max(n_views, 1) - 1):
        phi = 2 * np.pi * k / max(n_views - 1, 1)
        dirs.append(np.cos(t) * a + np.sin(t) * (np.cos(phi) * p + np.sin(phi) * q))
    V = np.stack([look_at_world_to_cam(c + dist * d, c) for d in dirs[:n_views]])
    return Views(V, np.repeat(K[None], len(V), 0), size, size, c, dist)
