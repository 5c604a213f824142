"""The photometric term's normal equations in one pass over the pixels (numba; photometric.photometric_terms).

Why a kernel: the numpy form builds a (pixels x channels x 6) Jacobian, its weighted copy and the image
gradients as whole arrays, ~16 ms a call at 4 x 96 px, a third of a photometric LM iteration (measured,
issue #10); accumulated pixel by pixel into the 21 + 6 numbers of H and g it is ~1 ms. The formula is
the one :mod:`gegs.registration.fine.photometric` documents (direct alignment, eq. 12-17):

    dI/dxi = -a grad(I) . du/dx . [-[x]_x, I] = -a [x x q, q],  q = (du/dx)^T grad(I)

with ``grad(I)`` as ``numpy.gradient`` takes it (central differences inside, one-sided at the border),
so this and the numpy reference (``photometric_normal_equations_numpy``, kept for the test) agree to
float rounding.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _grad(img, v, y, x, c, H, W):
    if W == 1:
        gx = 0.0
    elif x == 0:
        gx = img[v, y, 1, c] - img[v, y, 0, c]
    elif x == W - 1:
        gx = img[v, y, W - 1, c] - img[v, y, W - 2, c]
    else:
        gx = 0.5 * (img[v, y, x + 1, c] - img[v, y, x - 1, c])
    if H == 1:
        gy = 0.0
    elif y == 0:
        gy = img[v, 1, x, c] - img[v, 0, x, c]
    elif y == H - 1:
        gy = img[v, H - 1, x, c] - img[v, H - 2, x, c]
    else:
        gy = 0.5 * (img[v, y + 1, x, c] - img[v, y - 1, x, c])
    return gx, gy


@njit(parallel=True, fastmath=False, cache=True)
def _accumulate(img, D, omega, r, Ks, viewmats, a, inv_sigma, min_weight):
    """Per image row: the 21 upper-triangle entries of H and the 6 of g (summed by the caller)."""
    V, H, W, C = img.shape
    acc = np.zeros((V * H, 27))
    for row in prange(V * H):
        v = row // H
        y = row % H
        fx, fy, cx, cy = Ks[v, 0, 0], Ks[v, 1, 1], Ks[v, 0, 2], Ks[v, 1, 2]
        R = viewmats[v, :3, :3]
        t = viewmats[v, :3, 3]
        J = np.empty(6)
        for x in range(W):
            w = omega[v, y, x]
            if w <= min_weight:
                continue
            z = D[v, y, x]
            X0 = (x + 0.5 - cx) / fx * z
            X1 = (y + 0.5 - cy) / fy * z
            d0, d1, d2 = X0 - t[0], X1 - t[1], z - t[2]
            # the world point seen at the pixel: R^T (X_cam - t)
            xw0 = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
            xw1 = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
            xw2 = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
            a0, a1 = fx / z, fx * X0 / (z * z)
            b0, b1 = fy / z, fy * X1 / (z * z)
            for c in range(C):
                gx, gy = _grad(img, v, y, x, c, H, W)
                # q = gx * (d u / d x_world) + gy * (d v / d x_world)
                q0 = gx * (a0 * R[0, 0] - a1 * R[2, 0]) + gy * (b0 * R[1, 0] - b1 * R[2, 0])
                q1 = gx * (a0 * R[0, 1] - a1 * R[2, 1]) + gy * (b0 * R[1, 1] - b1 * R[2, 1])
                q2 = gx * (a0 * R[0, 2] - a1 * R[2, 2]) + gy * (b0 * R[1, 2] - b1 * R[2, 2])
                s = -a[v, c] * inv_sigma
                J[0] = (xw1 * q2 - xw2 * q1) * s
                J[1] = (xw2 * q0 - xw0 * q2) * s
                J[2] = (xw0 * q1 - xw1 * q0) * s
                J[3], J[4], J[5] = q0 * s, q1 * s, q2 * s
                wr = w * r[v, y, x, c]
                k = 0
                for i in range(6):
                    wi = w * J[i]
                    for j in range(i, 6):
                        acc[row, k] += wi * J[j]
                        k += 1
                    acc[row, 21 + i] += wr * J[i]
    return acc


def photometric_normal_equations(I_s: np.ndarray, D_s: np.ndarray, omega: np.ndarray, r: np.ndarray,
                                 Ks: np.ndarray, viewmats: np.ndarray, a: np.ndarray, sigma: float,
                                 min_weight: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Unnormalized (H (6, 6), g (6,)) of the photometric residuals ``r`` (V, H, W, C) with weights ``omega``
    (V, H, W) over the pixels with ``omega > min_weight``; I_s, D_s: the source render's color and depth,
    Ks (V, 3, 3), viewmats (V, 4, 4) world -> camera, a (V, C) the exposure gains."""
    acc = _accumulate(np.ascontiguousarray(I_s, np.float64), np.ascontiguousarray(D_s, np.float64),
                      np.ascontiguousarray(omega, np.float64), np.ascontiguousarray(r, np.float64),
                      np.ascontiguousarray(Ks, np.float64), np.ascontiguousarray(viewmats, np.float64),
                      np.ascontiguousarray(a, np.float64), 1.0 / sigma, min_weight).sum(0)
    Hm = np.zeros((6, 6))
    Hm[np.triu_indices(6)] = acc[:21]
    Hm = Hm + np.triu(Hm, 1).T
    return Hm, acc[21:].copy()


def photometric_normal_equations_numpy(I_s, D_s, omega, r, Ks, viewmats, a, sigma, min_weight=1e-3):
    """The same with whole-array numpy (the reference the kernel is tested against)."""
    C = I_s.shape[-1]
    gy, gx = np.gradient(I_s, axis=(1, 2))  # d I / d row, d I / d col
    vv, yy, xx = np.nonzero(omega > min_weight)
    z = D_s[vv, yy, xx]
    K = Ks[vv]
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    Xc = np.stack([(xx + 0.5 - cx) / fx * z, (yy + 0.5 - cy) / fy * z, z], 1)
    Rv, tv = viewmats[vv, :3, :3], viewmats[vv, :3, 3]
    xw = np.einsum("kji,kj->ki", Rv, Xc - tv)  # world point seen at the pixel
    mu = (fx / z)[:, None] * Rv[:, 0] - (fx * Xc[:, 0] / z**2)[:, None] * Rv[:, 2]
    mv = (fy / z)[:, None] * Rv[:, 1] - (fy * Xc[:, 1] / z**2)[:, None] * Rv[:, 2]
    q = gx[vv, yy, xx][:, :, None] * mu[:, None] + gy[vv, yy, xx][:, :, None] * mv[:, None]  # (k, C, 3)
    J = (np.concatenate([np.cross(xw[:, None], q), q], 2) * (-a[vv][:, :, None] / sigma)).reshape(-1, 6)
    wpix = np.repeat(omega[vv, yy, xx], C)
    return (J * wpix[:, None]).T @ J, J.T @ (wpix * r[vv, yy, xx].reshape(-1))
