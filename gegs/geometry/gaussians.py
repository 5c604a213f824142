"""Per-superpoint 3D Gaussians, paper eq. 4.

For a superpoint with patch points {p}, the fit is

    Sigma_i = R(q_i) diag(exp s_i) R(q_i)^T + lambda * n_i n_i^T          (eq. 4)

with R(q) from the patch's principal axes, ``exp s`` its variances along them (floored so flat
patches stay invertible), and n the normal (the axis of least variance).

Reading of lambda (eq. 4, ambiguous): the paper gives lambda in [0.01, 0.1] without units. Added in
m^2 to a 15 cm patch (variances ~1e-3 m^2) that would swamp its shape, so by default we scale it by
the patch's mean variance (``lambda_mode='relative'``: lambda * mean(exp s) * n n^T, unitless and
scale-free). ``lambda_mode='absolute'`` adds lambda in m^2 exactly as printed.

Opacity (eq. 5 concatenates it but never defines it): ``1 - exp(-count / 8)``, so patches built from
a handful of points count for less.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gegs.geometry.se3 import quat_from_R, quat_to_R
from gegs.geometry.subsample import Partition


@dataclass
class GaussianSet:
    """K Gaussians of one cloud, in that cloud's frame.

    Attributes:
        means (K, 3); covariances (K, 3, 3); quats (K, 4) wxyz; log_scales (K, 3) log variances;
        normals (K, 3); opacity (K,); rgb (K, 3) in [0, 1]; counts (K,) points per patch. (The
        network's color vector of a Gaussian is made from ``rgb`` by ``gegs.model.inputs.color_vector``.)
    """

    means: np.ndarray
    covariances: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    normals: np.ndarray
    opacity: np.ndarray
    rgb: np.ndarray
    counts: np.ndarray

    def __len__(self) -> int:
        return len(self.means)


def covariance_eq4(quats: np.ndarray, log_scales: np.ndarray, normals: np.ndarray, lam: np.ndarray | float) -> np.ndarray:
    """Eq. 4: R(q) diag(exp s) R(q)^T + lam * n n^T, batched. ``lam`` scalar or (K,)."""
    R = quat_to_R(quats)
    S = np.exp(log_scales)
    cov = np.einsum("kij,kj,klj->kil", R, S, R)
    lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), (len(R),))
    return cov + lam[:, None, None] * np.einsum("ki,kj->kij", normals, normals)


def fit_gaussians(
    points: np.ndarray,
    colors: np.ndarray,
    part: Partition,
    *,
    normal_lambda: float = 0.05,
    lambda_mode: str = "relative",
    min_scale: float = 1e-3,
) -> GaussianSet:
    """Fit one Gaussian per superpoint patch (eq. 4), vectorized over patches.

    Args:
        points (N, 3), colors (N, 3) in [0, 1]: the dense level. part: its superpoint partition.
    """
    pts = np.asarray(points, dtype=np.float64)
    cols = np.asarray(colors, dtype=np.float64)
    idx = np.where(part.mask, part.patches, 0)
    w = part.mask.astype(np.float64)  # (K, P)
    n = np.maximum(w.sum(1), 1.0)
    P = pts[idx]  # (K, P, 3)
    mu = (P * w[..., None]).sum(1) / n[:, None]
    D = (P - mu[:, None]) * w[..., None]
    C = np.einsum("kpi,kpj->kij", D, D) / n[:, None, None]
    evals, evecs = np.linalg.eigh(C)  # ascending: evecs[:, :, 0] is the normal
    det = np.linalg.det(evecs)
    evecs[:, :, 0] *= np.sign(det)[:, None]  # proper rotation
    var = np.maximum(evals, min_scale**2)
    log_s = np.log(var)
    quats = quat_from_R(evecs)
    normals = evecs[:, :, 0]
    lam = normal_lambda * var.mean(1) if lambda_mode == "relative" else np.full(len(var), normal_lambda)
    cov = covariance_eq4(quats, log_s, normals, lam)
    rgb = (cols[idx] * w[..., None]).sum(1) / n[:, None]
    counts = part.mask.sum(1)
    return GaussianSet(
        means=mu.astype(np.float32),
        covariances=cov.astype(np.float32),
        quats=quats.astype(np.float32),
        log_scales=log_s.astype(np.float32),
        normals=normals.astype(np.float32),
        opacity=(1.0 - np.exp(-counts / 8.0)).astype(np.float32),
        rgb=np.clip(rgb, 0, 1).astype(np.float32),
        counts=counts,
    )
