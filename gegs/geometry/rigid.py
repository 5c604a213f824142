"""The weighted least-squares rigid fit (Kabsch / Umeyama without scale, paper eq. 1 and eq. 7-9).

One implementation for every SVD-based rigid fit in GeGS: the coarse estimators' local hypotheses
(:mod:`gegs.registration.estimators`) and the Gaussian registration's update
(:mod:`gegs.registration.gaussian_reg`), whose literal eq. 8 builds its own cross-covariance and
hands it to :func:`rigid_from_cross_covariance`.
"""

from __future__ import annotations

import numpy as np


def rigid_from_cross_covariance(H: np.ndarray, cp: np.ndarray, cq: np.ndarray) -> np.ndarray:
    """The rigid transform of a cross-covariance (eq. 9): ``R = V D U^T`` from ``H = U S V^T`` (``D``
    flips the last axis when ``V U^T`` is a reflection), ``t = cq - R cp``.

    Args:
        H: (3, 3) or (B, 3, 3), ``sum w (p - cp)(q - cq)^T``; cp, cq: (3,) or (B, 3) the centroids.
    Returns:
        (4, 4), or (B, 4, 4) for batched input.
    """
    H = np.asarray(H, dtype=np.float64)
    cp = np.asarray(cp, dtype=np.float64)
    cq = np.asarray(cq, dtype=np.float64)
    if H.ndim == 2:
        return rigid_from_cross_covariance(H[None], cp[None], cq[None])[0]
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", Vt, U)))
    D = np.tile(np.eye(3), (len(H), 1, 1))
    D[:, 2, 2] = d
    R = np.einsum("bji,bjk,blk->bil", Vt, D, U)  # V D U^T
    T = np.tile(np.eye(4), (len(H), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cq - np.einsum("bij,bj->bi", R, cp)
    return T


def kabsch_batched(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Batched weighted Kabsch: the rigid ``T`` minimizing ``sum w ||T p - q||^2`` per batch.
    P, Q (B, N, 3), w (B, N) (None: all 1) -> (B, 4, 4)."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if w is None:
        w = np.ones(P.shape[:2])
    w = np.asarray(w, dtype=np.float64)
    ws = np.maximum(w.sum(1, keepdims=True), 1e-12)
    cp = (P * w[..., None]).sum(1) / ws
    cq = (Q * w[..., None]).sum(1) / ws
    H = np.einsum("bn,bni,bnj->bij", w, P - cp[:, None], Q - cq[:, None])
    return rigid_from_cross_covariance(H, cp, cq)


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares rigid transform mapping P (N, 3) onto Q (N, 3) (eq. 1 solved by SVD)."""
    return kabsch_batched(np.asarray(P)[None], np.asarray(Q)[None], None if w is None else np.asarray(w)[None])[0]
