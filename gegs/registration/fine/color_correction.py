"""Exposure compensation of the source render before eq. 10 compares it with the target's.

Real Kinect pairs change gain per channel (0.73-1.4 in 7-Scenes), so the source render is mapped to the
target's colors by a per-view, per-channel affine ``a I + b`` solved in closed form on the weighted
pixels (``color_correction='affine'``; 'gain' drops b, 'none' is the literal eq. 10). The fit is held
fixed within an iteration: the Jacobian scales by ``a`` but does not differentiate the fit.
"""

from __future__ import annotations

import numpy as np


def exposure(I_s: np.ndarray, I_t: np.ndarray, omega: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-view, per-channel ``a I_s + b ~ I_t`` on the weighted pixels (closed-form weighted least
    squares; 'gain': b = 0; 'none': a = 1, b = 0); a clipped to [0.5, 2]. Returns a, b (V, C)."""
    V, C = I_s.shape[0], I_s.shape[-1]
    a, b = np.ones((V, C)), np.zeros((V, C))
    if mode == "none":
        return a, b
    # the weighted sums as contractions (one pass each, no (V, P, C) temporaries but w * x)
    w = omega.reshape(V, -1).astype(np.float64)
    x, y = I_s.reshape(V, -1, C).astype(np.float64), I_t.reshape(V, -1, C).astype(np.float64)
    sw = w.sum(1)[:, None]  # (V, 1)
    ok = sw[:, 0] >= 10
    wx = w[:, :, None] * x
    sxy, sxx = np.einsum("vpc,vpc->vc", wx, y), np.einsum("vpc,vpc->vc", wx, x)
    if mode == "affine":
        sx, sy = wx.sum(1), np.einsum("vp,vpc->vc", w, y)
        d = np.maximum(sw, 1e-12)
        cxy, cxx = sxy - sx * sy / d, sxx - sx * sx / d  # weighted (co)variances times sw
        aa = np.clip(cxy / np.maximum(cxx, 1e-12), 0.5, 2.0)
        a[ok], b[ok] = aa[ok], ((sy - aa * sx) / d)[ok]
    else:
        aa = np.clip(sxy / np.maximum(sxx, 1e-12), 0.5, 2.0)
        a[ok] = aa[ok]
    return a, b
