"""The render and its exact derivative along a few directions (forward mode, CPU): what a
Gauss-Newton step on rendered residuals needs (the fine stage's ``photo_jacobian='render'``).

:func:`rasterize_jvp` takes tangents of the Gaussians' means and covariances (for the fine stage: the
six twist directions of a rigid motion, :func:`twist_tangents`) and returns the image, alpha and depth
with their tangents. The projection's tangents are the derivative of the EWA projection every backend shares
(:func:`gegs.render.rasterize._project`), by hand (:func:`gegs.render._numba_jvp.project_tangents`;
torch's forward mode was 10x the compositing's time); the compositing's from
:func:`gegs.render._numba_jvp.raster_jvp`. Culling, tiling and ordering are the numba backend's, so
the image equals ``rasterize(..., backend='numba')`` (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from gegs.geometry.se3 import hat
from gegs.render import _numba_kernels as nk
from gegs.render._numba_jvp import project_tangents, raster_jvp
from gegs.render.rasterize import DEPTH_EPS


@dataclass
class JVPRender:
    """rgb (V, H, W, C), alpha (V, H, W), depth (V, H, W) and their tangents d_rgb (V, H, W, C, D),
    d_alpha (V, H, W, D), d_depth (V, H, W, D) (numpy, the inputs' float type)."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    d_rgb: np.ndarray
    d_alpha: np.ndarray
    d_depth: np.ndarray


def twist_tangents(means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangents of means (N, 3) and covariances (N, 3, 3) under a left-perturbation twist
    ``exp(xi^)`` at 0, rotation first (the convention of :func:`gegs.geometry.se3.se3_exp`):
    (N, 3, 6) and (N, 3, 3, 6). ``d mu = w x mu + v``, ``d Sigma = [w]x Sigma - Sigma [w]x``."""
    n = means.shape[0]
    dm = np.zeros((n, 3, 6), dtype=means.dtype)
    dS = np.zeros((n, 3, 3, 6), dtype=covs.dtype)
    for k in range(3):
        W = hat(np.eye(3)[k]).astype(means.dtype)
        dm[:, :, k] = means @ W.T
        dm[:, k, 3 + k] = 1.0
        dS[..., k] = W @ covs - covs @ W
    return dm, dS


def rasterize_jvp(means, covs, colors, opac, viewmats, Ks, width: int, height: int, d_means, d_covs, *,
                  near: float = 0.05, far: float = 1e3, eps2d: float = 0.3, tile: int = 8) -> JVPRender:
    """Render N Gaussians into V views (as :func:`gegs.render.rasterize.rasterize`, numba rules, no
    background) with the tangents along D directions. numpy in and out: means (N, 3), covs (N, 3, 3),
    colors (N, C), opac (N,), viewmats (V, 4, 4) world -> camera, Ks (V, 3, 3); d_means (N, 3, D),
    d_covs (N, 3, 3, D)."""
    dt = np.float64 if np.asarray(means).dtype == np.float64 else np.float32
    f64 = np.float64
    W, H = int(width), int(height)
    m64, s64 = np.ascontiguousarray(means, f64), np.ascontiguousarray(covs, f64)
    vm, ks = np.ascontiguousarray(viewmats, f64), np.ascontiguousarray(Ks, f64)
    n_views, n_ch, n_dir = vm.shape[0], np.asarray(colors).shape[1], d_means.shape[-1]
    tiles_x, tiles_y = -(-W // tile), -(-H // tile)
    valid, zs, par, bbox = nk.project(m64, s64, np.ascontiguousarray(opac, f64), vm, ks, W, H, near, far, eps2d)
    view, gid, gpar, bbox, feats, _ = nk.pack(valid, zs, par, bbox, np.ascontiguousarray(colors, f64))
    m_count = len(gid)
    dgpar = np.zeros((m_count, 5, n_dir))
    dfeats = np.zeros((m_count, n_ch + 1, n_dir))
    if m_count:
        dgpar, dz = project_tangents(view, gid, m64, s64, np.ascontiguousarray(d_means, f64),
                                     np.ascontiguousarray(d_covs, f64), vm, ks, W, H, eps2d)
        dfeats[:, n_ch] = dz  # the depth channel; colors do not move
    tile_offsets, tile_items, _, _, _ = nk.bin_tiles(view, bbox, n_views, tile, tiles_x, tiles_y)
    order, bin_offsets = nk.schedule(tile_offsets, numba.get_num_threads())
    out, t_final, dout, dT = raster_jvp(
        tile_offsets, tile_items, order, bin_offsets, gpar.astype(dt), feats.astype(dt), dgpar.astype(dt),
        dfeats.astype(dt), bbox, nk.constants(dt), nk.centers(max(W, H), dt), n_views, H, W, tile, tiles_x, tiles_y)
    alpha = 1.0 - t_final
    d_alpha = -dT
    a = np.maximum(alpha, DEPTH_EPS)
    depth = out[..., n_ch] / a
    d_depth = (dout[..., n_ch, :] - depth[..., None] * d_alpha) / a[..., None]
    return JVPRender(out[..., :n_ch], alpha, depth, dout[..., :n_ch, :], d_alpha, d_depth)
