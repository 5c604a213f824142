"""Numba kernels of the CPU rasterizer: EWA projection (forward and hand-written backward), culling and
depth ordering, tile binning, tile compositing (forward and hand-written backward).

Pipeline (``gegs.render.rasterize._NumbaRaster`` drives it):

1. ``project`` (parallel over views x Gaussians): camera transform, EWA 2D covariance, conic, footprint
   box, validity; ``pack``: the visible pairs of each view, stably sorted by camera z, packed into
   ``M`` rows (``view``, ``gid``, ``gpar (M, 6)`` = mean2d x, y, conic a, b, c, opacity,
   ``bbox (M, 4)`` int32 inclusive pixel box x0, x1, y0, y1 clipped to the image, ``feats (M, K)`` =
   colors and camera z as the last channel).
2. ``bin_tiles``: CSR lists of the packed rows overlapping every tile (tiles numbered
   ``view * n_tiles + ty * tiles_x + tx``), front to back, the Gaussian-major slot of every pair and
   the offsets of every pair's box-in-tile pixels in a visibility buffer; ``schedule``: tiles dealt
   to one bin per thread, balanced by pair counts (numba's static chunking would otherwise give one
   thread the busy half of the image).
3. ``raster_forward`` (parallel over tile bins): inside a tile, Gaussian by Gaussian over the pixels
   of its box only (so the work is the covered pixels, never ``M * H * W``); keeps ``T_final`` and the
   slot of the last contributor per pixel (as gsplat), and ``exp(-s)`` of every evaluated pixel-pair
   (one float per pixel of each box-in-tile, a few MB) so the backward pass needs no exponential.
4. ``raster_backward`` (parallel over tile bins): back to front from each pixel's last contributor,
   recovering T by division (as gsplat), skipping pixels without incoming gradient; the thread owning
   a tile sums every pair's gradient in that pair's own row, ``reduce_pairs`` sums the rows of each
   Gaussian (no races, no atomics).
5. ``project_backward``: 2D mean / conic / opacity / feature gradients -> means, covariances,
   colors, opacities, and the view matrices' rotation and translation (the intrinsics get none).

Pixel rules (shared with the torch and dense backends): pixel ``(i, j)`` has its center at
``(j + 0.5, i + 0.5)``; with ``d = mean2d - center`` and ``s = 0.5 d^T conic d`` a Gaussian contributes
``alpha = min(0.99, opacity * exp(-s))`` when ``s <= 4.5`` (its 3-sigma ellipse) and
``alpha >= 1/255``; a pixel stops before the Gaussian that would bring its transmittance to ``<= 1e-4``.

The compositing kernels compute in the input dtype (float32 or float64): their constants come in a
typed array ``cst`` and pixel centers in ``cen`` so that float32 inputs are not promoted to float64
(about 1.7x faster). The projection kernels take and compute float64 (O(N) work; one compilation).
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
from numba import njit, prange

if not ({"NUMBA_THREADING_LAYER", "NUMBA_THREADING_LAYER_PRIORITY"} & set(os.environ)):
    # numba tries TBB first and warns when the installed one is too old (open3d's environments);
    # OpenMP is as fast here. Only the order of the attempts changes.
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

from gegs.render._rules import ALPHA_MAX, ALPHA_MIN, BBOX_PAD, FOV_MARGIN, S_MAX, T_MIN  # noqa: F401 (the kernels' rules)


def constants(dtype) -> np.ndarray:
    """The typed constant array of the compositing kernels."""
    return np.array([0.5, S_MAX, ALPHA_MAX, ALPHA_MIN, T_MIN, 1.0, 0.0, 0.0], dtype=dtype)


def centers(n: int, dtype) -> np.ndarray:
    return (np.arange(n) + 0.5).astype(dtype)


# ----------------------------------------------------------------------------------------------------
# Projection


@njit(cache=True)
def _clamped(x, z, lim_neg, lim_pos):  # pragma: no cover - numba
    """``tx = z * clamp(x / z, -lim_neg, lim_pos)`` and d tx / d x, d tx / d z."""
    r = x / z
    if r < -lim_neg:
        return -lim_neg * z, 0.0, -lim_neg
    if r > lim_pos:
        return lim_pos * z, 0.0, lim_pos
    return x, 1.0, 0.0


# 3x3 matrices as row-major 9-tuples of float64 (registers, no allocation inside parallel loops)
@njit(cache=True)
def _m3(a, i):  # pragma: no cover - numba
    return (
        float(a[i, 0, 0]), float(a[i, 0, 1]), float(a[i, 0, 2]),
        float(a[i, 1, 0]), float(a[i, 1, 1]), float(a[i, 1, 2]),
        float(a[i, 2, 0]), float(a[i, 2, 1]), float(a[i, 2, 2]),
    )


@njit(cache=True)
def _mul(A, B):  # pragma: no cover - numba
    """A @ B"""
    return (
        A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
        A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
        A[3] * B[0] + A[4] * B[3] + A[5] * B[6], A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
        A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
        A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
        A[6] * B[2] + A[7] * B[5] + A[8] * B[8],
    )


@njit(cache=True)
def _tr(A):  # pragma: no cover - numba
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


@njit(cache=True)
def _cam(viewmats, Ks, v, width, height):  # pragma: no cover - numba
    """Rotation (9-tuple), translation, intrinsics and the x/z, y/z clamp limits of view v."""
    R = _m3(viewmats[:, :3, :3], v)
    t = (float(viewmats[v, 0, 3]), float(viewmats[v, 1, 3]), float(viewmats[v, 2, 3]))
    fx, fy, cx, cy = float(Ks[v, 0, 0]), float(Ks[v, 1, 1]), float(Ks[v, 0, 2]), float(Ks[v, 1, 2])
    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    lim = (
        cx / fx + FOV_MARGIN * tan_x, (width - cx) / fx + FOV_MARGIN * tan_x,
        cy / fy + FOV_MARGIN * tan_y, (height - cy) / fy + FOV_MARGIN * tan_y,
    )
    return R, t, fx, fy, cx, cy, lim


@njit(cache=True)
def _ewa(R, S, x, y, z, fx, fy, lim, eps2d):  # pragma: no cover - numba
    """Camera covariance sc = R S R^T, clamped tx, ty (with derivatives), the Jacobian entries
    (j00, j02, j11, j12) and the 2D covariance (a, b, c) (b symmetrized, eps2d on the diagonal)."""
    RS = _mul(R, S)
    sc = _mul(RS, _tr(R))
    tx, dtx_dx, dtx_dz = _clamped(x, z, lim[0], lim[1])
    ty, dty_dy, dty_dz = _clamped(y, z, lim[2], lim[3])
    iz = 1.0 / z
    j00 = fx * iz
    j02 = -fx * tx * iz * iz
    j11 = fy * iz
    j12 = -fy * ty * iz * iz
    # S2 = J sc J^T with J = [[j00, 0, j02], [0, j11, j12]]
    a = j00 * (j00 * sc[0] + j02 * sc[6]) + j02 * (j00 * sc[2] + j02 * sc[8]) + eps2d
    c = j11 * (j11 * sc[4] + j12 * sc[7]) + j12 * (j11 * sc[5] + j12 * sc[8]) + eps2d
    b01 = j00 * (j11 * sc[1] + j12 * sc[2]) + j02 * (j11 * sc[7] + j12 * sc[8])
    b10 = j11 * (j00 * sc[3] + j02 * sc[5]) + j12 * (j00 * sc[6] + j02 * sc[8])
    b = 0.5 * (b01 + b10)
    return RS, sc, tx, dtx_dx, dtx_dz, ty, dty_dy, dty_dz, j00, j02, j11, j12, a, b, c


@njit(parallel=True, cache=True)
def project(means, covs, opac, viewmats, Ks, width, height, near, far, eps2d):  # pragma: no cover - numba
    """Project every (view, Gaussian): valid (V, N) bool, z (V, N) float64, par (V, N, 6) = mean2d x,
    y, conic a, b, c, opacity, bbox (V, N, 4) int32 (inclusive pixel box x0, x1, y0, y1)."""
    n = means.shape[0]
    n_views = viewmats.shape[0]
    valid = np.zeros((n_views, n), dtype=np.bool_)
    zs = np.zeros((n_views, n), dtype=np.float64)
    par = np.zeros((n_views, n, 6), dtype=means.dtype)
    bbox = np.zeros((n_views, n, 4), dtype=np.int32)
    log_amin = math.log(ALPHA_MIN)
    for v in range(n_views):
        R, t, fx, fy, cx, cy, lim = _cam(viewmats, Ks, v, width, height)
        for i in prange(n):
            m0, m1, m2 = float(means[i, 0]), float(means[i, 1]), float(means[i, 2])
            x = R[0] * m0 + R[1] * m1 + R[2] * m2 + t[0]
            y = R[3] * m0 + R[4] * m1 + R[5] * m2 + t[1]
            z = R[6] * m0 + R[7] * m1 + R[8] * m2 + t[2]
            op = float(opac[i])
            if not (z > near and z < far and op >= ALPHA_MIN and abs(x) < math.inf and abs(y) < math.inf):
                continue  # (comparisons with NaN are false)
            res = _ewa(R, _m3(covs, i), x, y, z, fx, fy, lim, eps2d)
            a, b, c = res[12], res[13], res[14]
            det = a * c - b * b
            if not (a > 0 and c > 0 and det > 0 and a < math.inf and c < math.inf):
                continue
            u = fx * x / z + cx
            w = fy * y / z + cy
            # footprint 0.5 d^T conic d <= min(4.5, log(255 opacity)): box half-widths sqrt(2 s a), ...
            ext = math.sqrt(2.0 * min(S_MAX, math.log(op) - log_amin)) * (1.0 + 1e-6)
            rx = ext * math.sqrt(a) + BBOX_PAD
            ry = ext * math.sqrt(c) + BBOX_PAD
            lo_x, hi_x = u - rx - 0.5, u + rx - 0.5
            lo_y, hi_y = w - ry - 0.5, w + ry - 0.5
            if not (hi_x >= 0 and lo_x <= width - 1 and hi_y >= 0 and lo_y <= height - 1):
                continue
            x0 = max(0, int(math.ceil(lo_x)))
            x1 = min(width - 1, int(math.floor(hi_x)))
            y0 = max(0, int(math.ceil(lo_y)))
            y1 = min(height - 1, int(math.floor(hi_y)))
            if x0 > x1 or y0 > y1:
                continue
            valid[v, i] = True
            zs[v, i] = z
            par[v, i, 0] = u
            par[v, i, 1] = w
            par[v, i, 2] = c / det
            par[v, i, 3] = -b / det
            par[v, i, 4] = a / det
            par[v, i, 5] = op
            bbox[v, i, 0] = x0
            bbox[v, i, 1] = x1
            bbox[v, i, 2] = y0
            bbox[v, i, 3] = y1
    return valid, zs, par, bbox


def pack(valid, zs, par, bbox, colors):
    """Visible pairs, view-major, stably sorted by camera z (numpy): view, gid (M,) int64,
    gpar (M, 6), bbox (M, 4) int32, feats (M, C + 1) (colors then z), view_offsets (V + 1,)."""
    n_views = valid.shape[0]
    gids = []
    for v in range(n_views):
        idx = np.flatnonzero(valid[v])
        gids.append(idx[np.argsort(zs[v, idx], kind="stable")])
    counts = np.array([len(g) for g in gids], dtype=np.int64)
    view_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    gid = np.concatenate(gids).astype(np.int64) if n_views else np.zeros(0, np.int64)
    view = np.repeat(np.arange(n_views, dtype=np.int64), counts)
    gpar = np.ascontiguousarray(par[view, gid])
    bb = np.ascontiguousarray(bbox[view, gid])
    feats = np.concatenate([colors[gid], zs[view, gid][:, None]], axis=1)
    return view, gid, gpar, bb, np.ascontiguousarray(feats), view_offsets


@njit(parallel=True, cache=True)
def project_backward(
    gid, view_offsets, means, covs, viewmats, Ks, width, height, eps2d, g2d, n_ch, want_view
):  # pragma: no cover - numba
    """Chain the packed 2D gradients ``g2d (M, 6 + C + 1)`` (mean2d x, y, conic a, b, c, opacity,
    colors, z) back to means (N, 3), covariances (N, 3, 3), colors (N, C), opacities (N,) and, when
    ``want_view``, to every pair's view matrix rows ``[R | t]`` (M, 12). The pairs of one view have
    distinct Gaussians, so the parallel loop within a view needs no atomics."""
    n = means.shape[0]
    n_views = viewmats.shape[0]
    g_means = np.zeros((n, 3), dtype=np.float64)
    g_covs = np.zeros((n, 3, 3), dtype=np.float64)
    g_colors = np.zeros((n, n_ch), dtype=np.float64)
    g_opac = np.zeros(n, dtype=np.float64)
    g_view = np.zeros((gid.shape[0] if want_view else 0, 12), dtype=np.float64)
    for v in range(n_views):
        R, t, fx, fy, cx, cy, lim = _cam(viewmats, Ks, v, width, height)
        for m in prange(view_offsets[v], view_offsets[v + 1]):
            i = gid[m]
            m0, m1, m2 = float(means[i, 0]), float(means[i, 1]), float(means[i, 2])
            x = R[0] * m0 + R[1] * m1 + R[2] * m2 + t[0]
            y = R[3] * m0 + R[4] * m1 + R[5] * m2 + t[1]
            z = R[6] * m0 + R[7] * m1 + R[8] * m2 + t[2]
            S = _m3(covs, i)
            RS, sc, tx, dtx_dx, dtx_dz, ty, dty_dy, dty_dz, j00, j02, j11, j12, a, b, c = _ewa(
                R, S, x, y, z, fx, fy, lim, eps2d
            )
            iz = 1.0 / z
            iz2 = iz * iz
            idet = 1.0 / (a * c - b * b)
            q0, q1, q2 = c * idet, -b * idet, a * idet  # the conic Q = inv([[a, b], [b, c]])
            # dL/dS2 = -Q G Q with G = [[g_a, g_b / 2], [g_b / 2, g_c]] from the conic-entry gradients
            g00, g01, g11 = float(g2d[m, 2]), 0.5 * float(g2d[m, 3]), float(g2d[m, 4])
            n00 = q0 * g00 + q1 * g01
            n01 = q0 * g01 + q1 * g11
            n10 = q1 * g00 + q2 * g01
            n11 = q1 * g01 + q2 * g11
            h00 = -(n00 * q0 + n01 * q1)
            h01 = -0.5 * ((n00 * q1 + n01 * q2) + (n10 * q0 + n11 * q1))
            h11 = -(n10 * q1 + n11 * q2)
            # S2 = J sc J^T: d/d sc = J^T H J ; d/dJ = H J (sc + sc^T) (H symmetric)
            # H J (2x3), J = [[j00, 0, j02], [0, j11, j12]]
            k00, k01, k02 = h00 * j00, h01 * j11, h00 * j02 + h01 * j12
            k10, k11, k12 = h01 * j00, h11 * j11, h01 * j02 + h11 * j12
            # J^T (H J) (3x3)
            g_sc = (
                j00 * k00, j00 * k01, j00 * k02,
                j11 * k10, j11 * k11, j11 * k12,
                j02 * k00 + j12 * k10, j02 * k01 + j12 * k11, j02 * k02 + j12 * k12,
            )
            # (H J)(sc + sc^T): exact also for a covariance that is not exactly symmetric
            gj00 = k00 * (sc[0] + sc[0]) + k01 * (sc[3] + sc[1]) + k02 * (sc[6] + sc[2])
            gj02 = k00 * (sc[2] + sc[6]) + k01 * (sc[5] + sc[7]) + k02 * (sc[8] + sc[8])
            gj11 = k10 * (sc[1] + sc[3]) + k11 * (sc[4] + sc[4]) + k12 * (sc[7] + sc[5])
            gj12 = k10 * (sc[2] + sc[6]) + k11 * (sc[5] + sc[7]) + k12 * (sc[8] + sc[8])
            # J entries -> z, tx, ty ; tx -> x, z ; ty -> y, z ; mean2d = (fx x / z + cx, fy y / z + cy)
            gu, gw = float(g2d[m, 0]), float(g2d[m, 1])
            gtx = -gj02 * fx * iz2
            gty = -gj12 * fy * iz2
            gx = gtx * dtx_dx + gu * fx * iz
            gy = gty * dty_dy + gw * fy * iz
            gz = float(g2d[m, 6 + n_ch]) - (gj00 * fx + gj11 * fy) * iz2
            gz += 2.0 * (gj02 * fx * tx + gj12 * fy * ty) * iz2 * iz
            gz += gtx * dtx_dz + gty * dty_dz
            gz -= (gu * fx * x + gw * fy * y) * iz2
            # p = R m + t
            g_means[i, 0] += R[0] * gx + R[3] * gy + R[6] * gz
            g_means[i, 1] += R[1] * gx + R[4] * gy + R[7] * gz
            g_means[i, 2] += R[2] * gx + R[5] * gy + R[8] * gz
            # sc = R S R^T: d/dS = R^T g_sc R
            gS = _mul(_mul(_tr(R), g_sc), R)
            for r in range(3):
                for q in range(3):
                    g_covs[i, r, q] += gS[3 * r + q]
            for q in range(n_ch):
                g_colors[i, q] += g2d[m, 6 + q]
            g_opac[i] += g2d[m, 5]
            if want_view:
                # d/dR = g_p m^T + g_sc R S^T + g_sc^T R S ; d/dt = g_p
                gR = _mul(g_sc, _mul(R, _tr(S)))
                gR2 = _mul(_tr(g_sc), RS)
                gpv = (gx, gy, gz)
                mv = (m0, m1, m2)
                for r in range(3):
                    for q in range(3):
                        g_view[m, 4 * r + q] = gpv[r] * mv[q] + gR[3 * r + q] + gR2[3 * r + q]
                    g_view[m, 4 * r + 3] = gpv[r]
    return g_means, g_covs, g_colors, g_opac, g_view


# ----------------------------------------------------------------------------------------------------
# Tiles


@njit(cache=True)
def bin_tiles(view, bbox, n_views, tile, tiles_x, tiles_y):  # pragma: no cover - numba
    """CSR tile lists ``tile_offsets (V * n_tiles + 1,)``, ``tile_items (P,)`` (front to back within a
    tile, since the packed order is), the Gaussian-major slot of every pair
    (``pair_pos[gauss_offsets[m]:gauss_offsets[m + 1]]`` are the slots of ``tile_items`` holding ``m``)
    and ``vis_offsets (P + 1,)``: where each pair's box-in-tile pixels start in the forward pass's
    stored ``exp(-s)`` buffer."""
    m_count = view.shape[0]
    n_tiles = tiles_x * tiles_y
    counts = np.zeros(n_views * n_tiles + 1, dtype=np.int64)
    gauss_offsets = np.zeros(m_count + 1, dtype=np.int64)
    for m in range(m_count):
        tx0 = bbox[m, 0] // tile
        tx1 = bbox[m, 1] // tile
        ty0 = bbox[m, 2] // tile
        ty1 = bbox[m, 3] // tile
        base = view[m] * n_tiles
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                counts[base + ty * tiles_x + tx + 1] += 1
        gauss_offsets[m + 1] = gauss_offsets[m] + (tx1 - tx0 + 1) * (ty1 - ty0 + 1)
    for t in range(n_views * n_tiles):
        counts[t + 1] += counts[t]
    n_pairs = counts[n_views * n_tiles]
    tile_items = np.empty(n_pairs, dtype=np.int32)
    pair_pos = np.empty(n_pairs, dtype=np.int64)
    vis_offsets = np.zeros(n_pairs + 1, dtype=np.int64)
    cursor = counts[:-1].copy()
    j = 0
    for m in range(m_count):
        tx0 = bbox[m, 0] // tile
        tx1 = bbox[m, 1] // tile
        ty0 = bbox[m, 2] // tile
        ty1 = bbox[m, 3] // tile
        base = view[m] * n_tiles
        for ty in range(ty0, ty1 + 1):
            h = min(bbox[m, 3], ty * tile + tile - 1) - max(bbox[m, 2], ty * tile) + 1
            for tx in range(tx0, tx1 + 1):
                t = base + ty * tiles_x + tx
                p = cursor[t]
                cursor[t] = p + 1
                tile_items[p] = m
                pair_pos[j] = p
                j += 1
                w = min(bbox[m, 1], tx * tile + tile - 1) - max(bbox[m, 0], tx * tile) + 1
                vis_offsets[p + 1] = w * h
    for p in range(n_pairs):
        vis_offsets[p + 1] += vis_offsets[p]
    return counts, tile_items, gauss_offsets, pair_pos, vis_offsets


def schedule(tile_offsets: np.ndarray, n_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Balance the tiles over ``n_bins`` worker bins (numba's parallel loop gives each thread one
    contiguous chunk, so one bin per thread): tiles by decreasing cost (pair count + 1) dealt out in
    snake order 0, 1, .., n-1, n-1, .., 0, ... Returns ``order`` (all tiles, bin by bin) and
    ``bin_offsets (n_bins + 1,)``."""
    n_bins = max(1, int(n_bins))
    cost = np.diff(tile_offsets) + 1
    by_cost = np.argsort(-cost, kind="stable")
    pos = np.arange(by_cost.shape[0]) % (2 * n_bins)
    which = np.empty_like(by_cost)
    which[by_cost] = np.where(pos < n_bins, pos, 2 * n_bins - 1 - pos)
    order = np.argsort(which, kind="stable")
    bin_offsets = np.zeros(n_bins + 1, dtype=np.int64)
    bin_offsets[1:] = np.cumsum(np.bincount(which, minlength=n_bins))
    return order, bin_offsets


@njit(parallel=True, fastmath=True, cache=True)
def raster_forward(
    tile_offsets, tile_items, order, bin_offsets, vis_offsets, gpar, feats, bbox, bg, cst, cen, n_views,
    height, width, tile, tiles_x, tiles_y,
):  # pragma: no cover - numba
    """Composite every tile: ``out (V, H, W, K)`` (``+ T_final * bg`` when ``bg`` has rows),
    ``t_final (V, H, W)``, ``last (V, H, W)`` int32 (slot of the last contributor, -1 when none) and
    ``vis (vis_offsets[-1],)``: ``exp(-s)`` of every evaluated pixel of every pair (0 where the pixel
    tests failed; unset for pixels already finished), which the backward pass reads instead of
    recomputing the exponential."""
    half, s_max, a_max, a_min, t_min, one = cst[0], cst[1], cst[2], cst[3], cst[4], cst[5]
    k_ch = feats.shape[1]
    n_tiles = tiles_x * tiles_y
    tt = tile * tile
    has_bg = bg.shape[0] > 0
    out = np.zeros((n_views, height, width, k_ch), dtype=feats.dtype)
    t_final = np.ones((n_views, height, width), dtype=feats.dtype)
    last = np.full((n_views, height, width), -1, dtype=np.int32)
    vis = np.empty(vis_offsets[-1], dtype=feats.dtype)
    zero = cst[6]
    n_bins = bin_offsets.shape[0] - 1
    for b_ in prange(n_bins):
        tr = np.empty(tt, dtype=feats.dtype)
        acc = np.empty((tt, k_ch), dtype=feats.dtype)
        lst = np.empty(tt, dtype=np.int32)
        for q_ in range(bin_offsets[b_], bin_offsets[b_ + 1]):
            t = order[q_]
            v = t // n_tiles
            r = t - v * n_tiles
            ty = r // tiles_x
            tx = r - ty * tiles_x
            px0 = tx * tile
            py0 = ty * tile
            px1 = min(px0 + tile, width)  # exclusive
            py1 = min(py0 + tile, height)
            n_pix = (px1 - px0) * (py1 - py0)
            start = tile_offsets[t]
            end = tile_offsets[t + 1]
            if start == end:
                if has_bg:
                    for py in range(py0, py1):
                        for px in range(px0, px1):
                            for c in range(k_ch):
                                out[v, py, px, c] = bg[v, c]
                continue
            # Transmittance per pixel; a finished pixel keeps -T (its final T, negated) as the flag.
            tr[:] = 1
            acc[:] = 0
            lst[:] = -1
            n_done = 0
            for k in range(start, end):
                g = tile_items[k]
                gx0 = max(bbox[g, 0], px0)
                gx1 = min(bbox[g, 1], px1 - 1)
                gy0 = max(bbox[g, 2], py0)
                gy1 = min(bbox[g, 3], py1 - 1)
                mx = gpar[g, 0]
                my = gpar[g, 1]
                ca = gpar[g, 2]
                cb = gpar[g, 3]
                cc = gpar[g, 4]
                op = gpar[g, 5]
                gw = gx1 - gx0 + 1
                for py in range(gy0, gy1 + 1):
                    dy = my - cen[py]
                    row = (py - py0) * tile - px0
                    vrow = vis_offsets[k] + (py - gy0) * gw - gx0
                    for px in range(gx0, gx1 + 1):
                        li = row + px
                        t_old = tr[li]
                        if t_old <= 0:
                            continue
                        dx = mx - cen[px]
                        s = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                        if s > s_max:
                            vis[vrow + px] = zero
                            continue
                        e = math.exp(-s)
                        vis[vrow + px] = e
                        a = min(a_max, op * e)
                        if a < a_min:
                            continue
                        t_new = t_old * (one - a)
                        if t_new <= t_min:
                            tr[li] = -t_old
                            n_done += 1
                            continue
                        w = a * t_old
                        for c in range(k_ch):
                            acc[li, c] += w * feats[g, c]
                        tr[li] = t_new
                        lst[li] = k
                if n_done == n_pix:
                    break
            for py in range(py0, py1):
                for px in range(px0, px1):
                    li = (py - py0) * tile + (px - px0)
                    tv = abs(tr[li])
                    t_final[v, py, px] = tv
                    last[v, py, px] = lst[li]
                    for c in range(k_ch):
                        val = acc[li, c]
                        if has_bg:
                            val += tv * bg[v, c]
                        out[v, py, px, c] = val
    return out, t_final, last, vis


@njit(parallel=True, fastmath=True, cache=True)
def raster_backward(
    tile_offsets,
    tile_items,
    order,
    bin_offsets,
    vis_offsets,
    vis,
    gpar,
    feats,
    bbox,
    bg,
    cst,
    cen,
    t_final,
    last,
    g_out,
    g_alpha,
    n_views,
    height,
    width,
    tile,
    tiles_x,
    tiles_y,
):  # pragma: no cover - numba
    """Per-pair gradients ``(P, 6 + K)``: d/d mean2d (x, y), d/d conic (a, b, c), d/d opacity, d/d feats.

    ``g_out (V, H, W, K)`` and ``g_alpha (V, H, W)`` are the incoming gradients of the composited
    features and of the accumulated alpha ``1 - T_final``. Back to front per pixel from its last
    contributor, recovering T by division (as gsplat), with the forward pass's ``exp(-s)``."""
    half, a_max, a_min, one = cst[0], cst[2], cst[3], cst[5]
    k_ch = feats.shape[1]
    n_tiles = tiles_x * tiles_y
    tt = tile * tile
    gp = np.zeros((tile_items.shape[0], 6 + k_ch), dtype=feats.dtype)
    has_bg = bg.shape[0] > 0
    n_bins = bin_offsets.shape[0] - 1
    for b_ in prange(n_bins):
        tr = np.empty(tt, dtype=feats.dtype)
        buf = np.empty((tt, k_ch), dtype=feats.dtype)
        gf = np.empty((tt, k_ch), dtype=feats.dtype)
        ga = np.empty(tt, dtype=feats.dtype)
        lst = np.empty(tt, dtype=np.int32)
        for q_ in range(bin_offsets[b_], bin_offsets[b_ + 1]):
            t = order[q_]
            start = tile_offsets[t]
            end = tile_offsets[t + 1]
            if start == end:
                continue
            v = t // n_tiles
            r = t - v * n_tiles
            ty = r // tiles_x
            tx = r - ty * tiles_x
            px0 = tx * tile
            py0 = ty * tile
            px1 = min(px0 + tile, width)
            py1 = min(py0 + tile, height)
            # buf: features composited behind, sum_{j>i} f_j w_j; ga: T_final * (dL/d alpha - bg . dL/d out)
            tr[:] = 1
            buf[:] = 0
            gf[:] = 0
            ga[:] = 0
            lst[:] = -1
            k_max = -1
            for py in range(py0, py1):
                for px in range(px0, px1):
                    li = (py - py0) * tile + (px - px0)
                    tv = t_final[v, py, px]
                    tr[li] = tv
                    ga_raw = g_alpha[v, py, px]
                    gb = ga_raw
                    any_g = ga_raw != 0
                    for c in range(k_ch):
                        gv = g_out[v, py, px, c]
                        gf[li, c] = gv
                        any_g |= gv != 0
                        if has_bg:
                            gb -= bg[v, c] * gv
                    ga[li] = tv * gb
                    # pixels without incoming gradient (masked losses) are skipped altogether
                    lk = last[v, py, px] if any_g else -1
                    lst[li] = lk
                    k_max = max(k_max, lk)
            for k in range(k_max, start - 1, -1):
                g = tile_items[k]
                gx0 = max(bbox[g, 0], px0)
                gx1 = min(bbox[g, 1], px1 - 1)
                gy0 = max(bbox[g, 2], py0)
                gy1 = min(bbox[g, 3], py1 - 1)
                mx = gpar[g, 0]
                my = gpar[g, 1]
                ca = gpar[g, 2]
                cb = gpar[g, 3]
                cc = gpar[g, 4]
                op = gpar[g, 5]
                gw = gx1 - gx0 + 1
                v_mx = mx * 0
                v_my = mx * 0
                v_ca = mx * 0
                v_cb = mx * 0
                v_cc = mx * 0
                v_op = mx * 0
                for py in range(gy0, gy1 + 1):
                    dy = my - cen[py]
                    row = (py - py0) * tile - px0
                    vrow = vis_offsets[k] + (py - gy0) * gw - gx0
                    for px in range(gx0, gx1 + 1):
                        li = row + px
                        if k > lst[li]:
                            continue
                        e = vis[vrow + px]  # exp(-s) from the forward pass, 0 when s > 4.5
                        a_raw = op * e
                        a = min(a_max, a_raw)
                        if a < a_min:
                            continue
                        dx = mx - cen[px]
                        ra = one / (one - a)
                        t_i = tr[li] * ra
                        tr[li] = t_i
                        fac = a * t_i
                        v_a = ga[li] * ra
                        for c in range(k_ch):
                            gv = gf[li, c]
                            fc = feats[g, c]
                            gp[k, 6 + c] += fac * gv
                            v_a += (fc * t_i - buf[li, c] * ra) * gv
                            buf[li, c] += fc * fac
                        if a_raw <= a_max:
                            v_s = -a_raw * v_a
                            v_ca += half * v_s * dx * dx
                            v_cb += v_s * dx * dy
                            v_cc += half * v_s * dy * dy
                            v_mx += v_s * (ca * dx + cb * dy)
                            v_my += v_s * (cb * dx + cc * dy)
                            v_op += e * v_a
                gp[k, 0] = v_mx
                gp[k, 1] = v_my
                gp[k, 2] = v_ca
                gp[k, 3] = v_cb
                gp[k, 4] = v_cc
                gp[k, 5] = v_op
    return gp


@njit(parallel=True, cache=True)
def reduce_pairs(gp, gauss_offsets, pair_pos):  # pragma: no cover - numba
    """Sum the pair gradients of every packed Gaussian: ``(M, 6 + K)`` float64 (numpy's reduceat is
    20x slower here)."""
    m_count = gauss_offsets.shape[0] - 1
    n_col = gp.shape[1]
    out = np.zeros((m_count, n_col), dtype=np.float64)
    for m in prange(m_count):
        for j in range(gauss_offsets[m], gauss_offsets[m + 1]):
            p = pair_pos[j]
            for c in range(n_col):
                out[m, c] += gp[p, c]
    return out
