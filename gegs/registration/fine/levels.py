"""The coarse-to-fine schedule: what each level of ``FineConfig.levels`` optimizes over.

Per level ``v`` (a voxel, m): both clouds grid-subsampled at ``v`` (the source capped at
``max_geo_points``), the target's normals, KD-trees of both, and, where the level has a photometric
term, the Gaussians to render: the coarse stage's superpoint Gaussians (eq. 4) on the first level
(``superpoints_first``), else one flat Gaussian per point of a grid at ``max(v, render_voxel_min)``.
Which levels have L_photo: ``photo_levels`` ('all', 'all_but_last' (default), 'first').
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from gegs.config import FineConfig
from gegs.geometry.gaussians import GaussianSet
from gegs.geometry.neighbors import estimate_normals
from gegs.geometry.subsample import grid_subsample

NORMAL_RADIUS = 2.5
"""The fine stage's normals (its point-to-plane term, its flat render Gaussians, its degeneracy test and
the viewers' renders) are estimated within 2.5 voxels of the level they are for. A different concern
from the 2 voxels of Open3D's recipes, which the colored-ICP polish (``registration/polish.py``), the
Open3D baselines and the FPFH descriptors follow so that they run as Open3D's tutorials do; the fine
levels' numbers (tests, benchmarks) are measured with 2.5."""


@dataclass
class Level:
    voxel: float
    src_xyz: np.ndarray
    tgt_xyz: np.ndarray
    tgt_normals: np.ndarray
    src_tree: cKDTree
    tgt_tree: cKDTree
    gs_src: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None  # means, covs, colors, opacities
    gs_tgt: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None  # (None: no photometric term here)
    render_sigma: float


def point_gaussians(xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray, voxel: float,
                    opacity: float = 0.9) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One flat Gaussian per point: std 0.6 v in the tangent plane, 0.1 v along the normal."""
    st, sn = 0.6 * voxel, 0.1 * voxel
    nn = np.einsum("ki,kj->kij", normals, normals)
    cov = st**2 * (np.eye(3)[None] - nn) + sn**2 * nn
    return (xyz.astype(np.float32), cov.astype(np.float32), rgb.astype(np.float32),
            np.full(len(xyz), opacity, np.float32))


def _as_render_set(g: GaussianSet) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return g.means, g.covariances, g.rgb, np.maximum(g.opacity, 0.3).astype(np.float32)


def build_levels(src_xyz, src_rgb, tgt_xyz, tgt_rgb, s: FineConfig,
                 superpoints: tuple[GaussianSet, GaussianSet] | None = None, photo: bool | None = None) -> list[Level]:
    """Per level: grid-subsampled points (the source capped at ``max_geo_points``), target normals,
    KD-trees and, when the photometric term will use them, the Gaussians to render."""
    levels = []
    n = len(s.levels)
    for k, v in enumerate(s.levels):
        sx, sc, _ = grid_subsample(src_xyz, src_rgb, v)
        tx, tc, _ = grid_subsample(tgt_xyz, tgt_rgb, v)
        if len(sx) > s.max_geo_points:  # a deterministic subset keeps the geometric term's cost bounded
            sx = sx[np.random.default_rng(k).choice(len(sx), s.max_geo_points, replace=False)]
        tn = estimate_normals(tx, NORMAL_RADIUS * v)
        rv = max(v, s.render_voxel_min)
        g_src = g_tgt = None
        sigma = 0.6 * rv
        if photo is None:
            photo = s.photometric == "on"
        wants_photo = photo and s.lambda_p > 0 and not (s.photo_levels == "all_but_last" and k == n - 1) \
            and not (s.photo_levels == "first" and k > 0)
        if wants_photo and k == 0 and s.superpoints_first and superpoints is not None:
            g_src, g_tgt = _as_render_set(superpoints[0]), _as_render_set(superpoints[1])
            sigma = float(np.sqrt(np.median(np.exp(superpoints[1].log_scales[:, 1:]))))
        elif wants_photo:
            rsx, rsc, _ = grid_subsample(src_xyz, src_rgb, rv)
            rtx, rtc, _ = (tx, tc, None) if rv == v else grid_subsample(tgt_xyz, tgt_rgb, rv)
            rtn = tn if rv == v else estimate_normals(rtx, NORMAL_RADIUS * rv)
            g_src = point_gaussians(rsx, rsc, estimate_normals(rsx, NORMAL_RADIUS * rv), rv)
            g_tgt = point_gaussians(rtx, rtc, rtn, rv)
        levels.append(Level(v, sx.astype(np.float64), tx.astype(np.float64), tn, cKDTree(sx), cKDTree(tx), g_src, g_tgt,
                            sigma))
    return levels
