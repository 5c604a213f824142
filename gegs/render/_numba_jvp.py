"""Forward-mode compositing (numba): the render and its derivative along D directions in one pass.

``raster_jvp`` walks the same tiles, front to back, with the same pixel rules as
:func:`gegs.render._numba_kernels.raster_forward` (3-sigma ellipse, ``alpha = min(0.99, o exp(-s))``,
``alpha >= 1/255``, stop before ``T <= 1e-4``), and carries, per pixel, the transmittance ``T`` and its
tangent ``dT`` (D,) beside the accumulated features and their tangents:

    s = 0.5 (a dx^2 + c dy^2) + b dx dy,  dx = mx - px,  dy = my - py
    ds = (a dx + b dy) dmx + (b dx + c dy) dmy + 0.5 dx^2 da + dx dy db + 0.5 dy^2 dc
    dalpha = -alpha ds   (0 where the 0.99 clamp holds)
    acc += alpha T f,    dacc += (dalpha T + alpha dT) f + alpha T df
    T <- T (1 - alpha),  dT <- dT (1 - alpha) - T dalpha

The pixel tests (which Gaussians count, where a pixel stops) are held fixed: this is the derivative of
the render with the set of contributors it has, which is what a Gauss-Newton step on rendered residuals
needs (issue #23: the direct-alignment flow Jacobian came out 0.62-0.91 of the finite-difference one at
the fine stage's view sizes, where the Gaussians are about a pixel wide and a finite-difference image
gradient cannot resolve them). Why a kernel: D = 6 tangents per pixel would be six backward passes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from gegs.render._numba_kernels import _cam, _ewa, _m3, _mul, _tr


@njit(parallel=True, fastmath=True, cache=True)
def raster_jvp(
    tile_offsets, tile_items, order, bin_offsets, gpar, feats, dgpar, dfeats, bbox, cst, cen, n_views,
    height, width, tile, tiles_x, tiles_y,
):  # pragma: no cover - numba
    """``out (V, H, W, K)``, ``t_final (V, H, W)`` (as ``raster_forward`` without background),
    ``dout (V, H, W, K, D)`` and ``dt (V, H, W, D)``. ``dgpar (M, 5, D)``: tangents of each packed
    pair's mean2d x, y and conic a, b, c; ``dfeats (M, K, D)``: tangents of its features."""
    half, s_max, a_max, a_min, t_min, one = cst[0], cst[1], cst[2], cst[3], cst[4], cst[5]
    k_ch = feats.shape[1]
    n_dir = dgpar.shape[2]
    n_tiles = tiles_x * tiles_y
    tt = tile * tile
    out = np.zeros((n_views, height, width, k_ch), dtype=feats.dtype)
    dout = np.zeros((n_views, height, width, k_ch, n_dir), dtype=feats.dtype)
    t_final = np.ones((n_views, height, width), dtype=feats.dtype)
    dt_final = np.zeros((n_views, height, width, n_dir), dtype=feats.dtype)
    n_bins = bin_offsets.shape[0] - 1
    for b_ in prange(n_bins):
        tr = np.empty(tt, dtype=feats.dtype)
        dtr = np.empty((tt, n_dir), dtype=feats.dtype)
        acc = np.empty((tt, k_ch), dtype=feats.dtype)
        dacc = np.empty((tt, k_ch, n_dir), dtype=feats.dtype)
        da = np.empty(n_dir, dtype=feats.dtype)
        for q_ in range(bin_offsets[b_], bin_offsets[b_ + 1]):
            t = order[q_]
            v = t // n_tiles
            r = t - v * n_tiles
            ty = r // tiles_x
            tx = r - ty * tiles_x
            px0 = tx * tile
            py0 = ty * tile
            px1 = min(px0 + tile, width)
            py1 = min(py0 + tile, height)
            start = tile_offsets[t]
            end = tile_offsets[t + 1]
            if start == end:
                continue
            tr[:] = 1
            dtr[:] = 0
            acc[:] = 0
            dacc[:] = 0
            for k in range(start, end):
                g = tile_items[k]
                gx0 = max(bbox[g, 0], px0)
                gx1 = min(bbox[g, 1], px1 - 1)
                gy0 = max(bbox[g, 2], py0)
                gy1 = min(bbox[g, 3], py1 - 1)
                mx, my = gpar[g, 0], gpar[g, 1]
                ca, cb, cc, op = gpar[g, 2], gpar[g, 3], gpar[g, 4], gpar[g, 5]
                for py in range(gy0, gy1 + 1):
                    dy = my - cen[py]
                    row = (py - py0) * tile - px0
                    for px in range(gx0, gx1 + 1):
                        li = row + px
                        t_old = tr[li]
                        if t_old <= 0:
                            continue
                        dx = mx - cen[px]
                        s = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                        if s > s_max:
                            continue
                        a_raw = op * math.exp(-s)
                        a = min(a_max, a_raw)
                        if a < a_min:
                            continue
                        t_new = t_old * (one - a)
                        if t_new <= t_min:
                            tr[li] = -t_old
                            continue
                        clamped = a_raw >= a_max
                        sx = ca * dx + cb * dy
                        sy = cb * dx + cc * dy
                        for d in range(n_dir):
                            if clamped:
                                da[d] = 0.0
                            else:
                                ds = (sx * dgpar[g, 0, d] + sy * dgpar[g, 1, d] + half * dx * dx * dgpar[g, 2, d]
                                      + dx * dy * dgpar[g, 3, d] + half * dy * dy * dgpar[g, 4, d])
                                da[d] = -a * ds
                        w = a * t_old
                        for c in range(k_ch):
                            f = feats[g, c]
                            acc[li, c] += w * f
                            for d in range(n_dir):
                                dacc[li, c, d] += (da[d] * t_old + a * dtr[li, d]) * f + w * dfeats[g, c, d]
                        for d in range(n_dir):
                            dtr[li, d] = dtr[li, d] * (one - a) - t_old * da[d]
                        tr[li] = t_new
            for py in range(py0, py1):
                for px in range(px0, px1):
                    li = (py - py0) * tile + (px - px0)
                    t_final[v, py, px] = abs(tr[li])
                    for d in range(n_dir):
                        dt_final[v, py, px, d] = dtr[li, d]
                    for c in range(k_ch):
                        out[v, py, px, c] = acc[li, c]
                        for d in range(n_dir):
                            dout[v, py, px, c, d] = dacc[li, c, d]
    return out, t_final, dout, dt_final


@njit(parallel=True, cache=True)
def project_tangents(view, gid, means, covs, d_means, d_covs, viewmats, Ks, width, height, eps2d):  # pragma: no cover
    """Tangents of the EWA projection (``_numba_kernels.project``) of the packed pairs ``(view, gid)``
    along D directions: d(mean2d x, y, conic a, b, c) (M, 5, D) and d(camera z) (M, D). d_means
    (N, 3, D) and d_covs (N, 3, 3, D) are the Gaussians' tangents. With ``J`` the EWA Jacobian rows
    ``J0 = (j00, 0, j02)``, ``J1 = (0, j11, j12)`` and ``sc = R S R^T``: ``da = 2 dJ0 sc J0 + J0 dsc J0``,
    ``dc`` likewise, ``db = dJ0 sc J1 + J0 sc dJ1 + J0 dsc J1``, then the conic's quotient rule."""
    m_count = gid.shape[0]
    n_dir = d_means.shape[2]
    out = np.zeros((m_count, 5, n_dir))
    dzs = np.zeros((m_count, n_dir))
    for k in prange(m_count):
        v, i = view[k], gid[k]
        R, t, fx, fy, cx, cy, lim = _cam(viewmats, Ks, v, width, height)
        m0, m1, m2 = means[i, 0], means[i, 1], means[i, 2]
        x = R[0] * m0 + R[1] * m1 + R[2] * m2 + t[0]
        y = R[3] * m0 + R[4] * m1 + R[5] * m2 + t[1]
        z = R[6] * m0 + R[7] * m1 + R[8] * m2 + t[2]
        res = _ewa(R, _m3(covs, i), x, y, z, fx, fy, lim, eps2d)
        sc, tx, dtx_dx, dtx_dz, ty, dty_dy, dty_dz = res[1], res[2], res[3], res[4], res[5], res[6], res[7]
        j00, j02, j11, j12, a, b, c = res[8], res[9], res[10], res[11], res[12], res[13], res[14]
        det = a * c - b * b
        iz = 1.0 / z
        # sc J0^T and sc J1^T
        s0 = (sc[0] * j00 + sc[2] * j02, sc[3] * j00 + sc[5] * j02, sc[6] * j00 + sc[8] * j02)
        s1 = (sc[1] * j11 + sc[2] * j12, sc[4] * j11 + sc[5] * j12, sc[7] * j11 + sc[8] * j12)
        for d in range(n_dir):
            e0, e1, e2 = d_means[i, 0, d], d_means[i, 1, d], d_means[i, 2, d]
            dx = R[0] * e0 + R[1] * e1 + R[2] * e2
            dy = R[3] * e0 + R[4] * e1 + R[5] * e2
            dz = R[6] * e0 + R[7] * e1 + R[8] * e2
            dtx = dtx_dx * dx + dtx_dz * dz
            dty = dty_dy * dy + dty_dz * dz
            dj00 = -fx * iz * iz * dz
            dj02 = -fx * iz * iz * (dtx - 2.0 * tx * iz * dz)
            dj11 = -fy * iz * iz * dz
            dj12 = -fy * iz * iz * (dty - 2.0 * ty * iz * dz)
            # dsc = R dS R^T (only the entries J touches: rows/cols 0, 1, 2 as needed)
            dS = (d_covs[i, 0, 0, d], d_covs[i, 0, 1, d], d_covs[i, 0, 2, d], d_covs[i, 1, 0, d], d_covs[i, 1, 1, d],
                  d_covs[i, 1, 2, d], d_covs[i, 2, 0, d], d_covs[i, 2, 1, d], d_covs[i, 2, 2, d])
            dsc = _mul(_mul(R, dS), _tr(R))
            J0dsc0 = j00 * (j00 * dsc[0] + j02 * dsc[6]) + j02 * (j00 * dsc[2] + j02 * dsc[8])
            J1dsc1 = j11 * (j11 * dsc[4] + j12 * dsc[7]) + j12 * (j11 * dsc[5] + j12 * dsc[8])
            J0dsc1 = j00 * (j11 * dsc[1] + j12 * dsc[2]) + j02 * (j11 * dsc[7] + j12 * dsc[8])
            J1dsc0 = j11 * (j00 * dsc[3] + j02 * dsc[5]) + j12 * (j00 * dsc[6] + j02 * dsc[8])
            da = 2.0 * (dj00 * s0[0] + dj02 * s0[2]) + J0dsc0
            dc = 2.0 * (dj11 * s1[1] + dj12 * s1[2]) + J1dsc1
            db = (dj00 * s1[0] + dj02 * s1[2]) + (dj11 * s0[1] + dj12 * s0[2]) + 0.5 * (J0dsc1 + J1dsc0)
            ddet = da * c + a * dc - 2.0 * b * db
            idet2 = 1.0 / (det * det)
            out[k, 0, d] = fx * iz * (dx - x * iz * dz)
            out[k, 1, d] = fy * iz * (dy - y * iz * dz)
            out[k, 2, d] = (dc * det - c * ddet) * idet2
            out[k, 3, d] = -(db * det - b * ddet) * idet2
            out[k, 4, d] = (da * det - a * ddet) * idet2
            dzs[k, d] = dz
    return out, dzs
