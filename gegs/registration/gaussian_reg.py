"""Gaussian superpoint registration, paper eq. 6-9.

Given a seed pose, iterate: move the source Gaussians, associate each with its nearest target
Gaussians by the generalized distance

    d_ij = ||mu_i - mu_j||^2 + lambda_d ||Sigma_i - Sigma_j||_F

turned into soft weights by a softmax with sensitivity gamma (eq. 6), then solve the weighted
alignment (eq. 7-9) until the update falls below a tolerance.

Readings of the gaps (each with its alternative behind a config flag):

- eq. 6 units (``distance_scale``): with d in m^2, exp(-gamma d) for gamma in [1, 3] is flat (all
  weights equal), so by default d is measured in units of the superpoint voxel (``'voxel'``:
  positions / v, covariances / v^2). ``'metric'`` keeps metres as written.
- eq. 6 normalization runs over *all* M targets; we restrict it to the ``candidates`` nearest target
  means within 2 voxels (the rest have weight ~0 anyway) and drop source Gaussians with none, which
  makes non-overlapping regions neutral instead of pulling the pose.
- eq. 7-8 (``weighting``): the printed H = sum A Sigma_j^-1 a b^T puts a matrix weight inside a Kabsch
  cross-covariance, which is not the minimizer of eq. 7 (``'literal'`` keeps it). The default
  ``'isotropic'`` replaces Sigma_j^-1 by its isotropic part 3 / tr(Sigma_j), for which eq. 8-9 are the
  exact minimizer; ``'gicp'`` minimizes the full Mahalanobis objective by Gauss-Newton with the
  combined covariance Sigma_j + R Sigma_i R^T (GICP).
- eq. 7's centroids: the weighted centroids with the same weights as H.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from gegs.geometry.gaussians import GaussianSet
from gegs.geometry.rigid import kabsch, rigid_from_cross_covariance
from gegs.geometry.se3 import rotation_angle, so3_exp


@dataclass
class GaussianRegResult:
    T: np.ndarray
    iterations: int
    converged: bool
    n_active: int  # source Gaussians with at least one candidate in the last iteration
    rejected: str | None = None  # why the refinement was discarded in favour of the seed, if it was


def soft_assignment(d_pos: np.ndarray, fro: np.ndarray, valid: np.ndarray, *, gamma: float, lambda_d: float,
                    scale: float) -> np.ndarray:
    """Eq. 6: A_ij = softmax_j(-gamma d_ij), d_ij = ||mu_i - mu_j||^2 + lambda_d ||Sigma_i - Sigma_j||_F, both
    divided by ``scale``^2 (the 'voxel' reading), over each source Gaussian's valid candidates.

    Args:
        d_pos (N, k): |mu_i - mu_j| of the candidates; fro (N, k): ||Sigma_i - Sigma_j||_F; valid (N, k).
    Returns:
        (N, k) weights; rows sum to 1 where any candidate is valid, 0 elsewhere.
    """
    rows = valid.any(1)
    d = np.where(valid, d_pos**2 / scale**2 + lambda_d * fro / scale**2, np.inf)
    logits = -gamma * d
    logits -= np.where(rows[:, None], np.max(np.where(valid, logits, -np.inf), 1, keepdims=True), 0)
    A = np.where(valid, np.exp(logits), 0.0)
    return A / np.maximum(A.sum(1, keepdims=True), 1e-12)


def literal_cross_covariance(P: np.ndarray, Q: np.ndarray, w: np.ndarray, St: np.ndarray):
    """Eq. 8 exactly as printed: H = sum_n w_n Sigma_j^-1 (a_n - a_bar)(b_n - b_bar)^T with the weighted
    centroids a_bar, b_bar. P, Q (n, 3); w (n,); St (n, 3, 3). Returns (H, a_bar, b_bar)."""
    ws = max(w.sum(), 1e-12)
    cp = (w[:, None] * P).sum(0) / ws
    cq = (w[:, None] * Q).sum(0) / ws
    Sinv = np.linalg.inv(St + 1e-9 * np.eye(3))
    return np.einsum("n,nij,nj,nk->ik", w, Sinv, P - cp, Q - cq), cp, cq


def gaussian_registration(
    src: GaussianSet,
    tgt: GaussianSet,
    T0: np.ndarray,
    *,
    voxel: float,
    lambda_d: float = 0.1,
    gamma: float = 2.0,
    distance_scale: str = "voxel",
    weighting: str = "isotropic",
    candidates: int = 8,
    max_iterations: int = 30,
    tolerance: float = 1e-5,
    max_correction_deg: float = 10.0,
) -> GaussianRegResult:
    """Refine ``T0`` (src -> tgt) on the superpoint Gaussians (eq. 6-9); see the module docstring."""
    T0 = np.asarray(T0, dtype=np.float64)
    mu_s = src.means.astype(np.float64)
    mu_t = tgt.means.astype(np.float64)
    S_s = src.covariances.astype(np.float64)
    S_t = tgt.covariances.astype(np.float64)
    if len(mu_s) < 3 or len(mu_t) < 3:
        return GaussianRegResult(T0, 0, False, 0, "fewer than 3 Gaussians")
    scale = voxel if distance_scale == "voxel" else 1.0
    gate = 2.0 * voxel
    k = min(candidates, len(mu_t))
    tree = cKDTree(mu_t)
    op = src.opacity.astype(np.float64)
    op_t = tgt.opacity.astype(np.float64)
    T = T0.copy()
    converged, it, n_active = False, 0, 0
    for it in range(1, max_iterations + 1):  # noqa: B007 (read after the loop)
        R, t = T[:3, :3], T[:3, 3]
        m = mu_s @ R.T + t
        d_pos, j = tree.query(m, k=k, distance_upper_bound=gate, workers=-1)
        d_pos, j = d_pos.reshape(len(m), k), j.reshape(len(m), k)
        valid = np.isfinite(d_pos)
        rows = valid.any(1)
        n_active = int(rows.sum())
        if n_active < 3:
            break
        jj = np.where(valid, j, 0)
        Ss = R @ S_s @ R.T  # rotated source covariances (N, 3, 3)
        fro = np.linalg.norm(Ss[:, None] - S_t[jj], axis=(2, 3))  # (N, k)
        A = soft_assignment(d_pos, fro, valid, gamma=gamma, lambda_d=lambda_d, scale=scale)
        A *= op[:, None] * op_t[jj]
        ii, cc = np.nonzero(A > 1e-8)
        w = A[ii, cc]
        P, Q = mu_s[ii], mu_t[jj[ii, cc]]
        St = S_t[jj[ii, cc]]
        if weighting == "isotropic":
            T_new = kabsch(P, Q, w * 3.0 / np.maximum(np.trace(St, axis1=1, axis2=2), 1e-12))
        elif weighting == "literal":
            T_new = rigid_from_cross_covariance(*literal_cross_covariance(P, Q, w, St))  # eq. 9
        elif weighting == "gicp":
            T_new = _gicp_step(T, P, Q, S_s[ii], St, w)
        else:
            raise ValueError(f"unknown weighting {weighting!r}")
        dT = T_new @ np.linalg.inv(T)
        step = rotation_angle(dT[:3, :3]) + float(np.linalg.norm(dT[:3, 3]))
        T = T_new
        if step < tolerance:
            converged = True
            break
    corr = rotation_angle(T[:3, :3] @ T0[:3, :3].T)
    if np.degrees(corr) > max_correction_deg:
        return GaussianRegResult(T0, it, converged, n_active,
                                 f"moved {np.degrees(corr):.1f} deg from the seed (> {max_correction_deg})")
    return GaussianRegResult(T, it, converged, n_active)


def _gicp_step(T, P, Q, Ss, St, w):
    """One Gauss-Newton step of sum w r^T (St + R Ss R^T)^-1 r, r = R p + t - q (left perturbation)."""
    R, t = T[:3, :3], T[:3, 3]
    X = P @ R.T + t
    r = X - Q
    Ci = np.linalg.inv(St + R @ Ss @ R.T + 1e-9 * np.eye(3))
    # d r / d xi for xi = (omega, v), left perturbation: J = [-[X]_x, I]
    J = np.zeros((len(X), 3, 6))
    J[:, 0, 1], J[:, 0, 2] = X[:, 2], -X[:, 1]
    J[:, 1, 0], J[:, 1, 2] = -X[:, 2], X[:, 0]
    J[:, 2, 0], J[:, 2, 1] = X[:, 1], -X[:, 0]
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    JtC = np.swapaxes(J, 1, 2) @ Ci  # (n, 6, 3)
    JtC *= w[:, None, None]
    Hm = (JtC @ J).sum(0)
    g = (JtC @ r[:, :, None]).sum(0)[:, 0]
    xi = -np.linalg.solve(Hm + 1e-9 * np.eye(6), g)
    dT = np.eye(4)
    dT[:3, :3] = so3_exp(xi[:3])
    dT[:3, 3] = xi[3:]
    return dT @ T


@dataclass
class GaussianRefinement:
    """What stage 4 did: ``T`` the pose it hands on (the refined one when kept, else the seed), and the
    evidence of its keep-or-not judgement (residuals at the seed and after, point-to-plane and color)."""

    T: np.ndarray
    kept: bool
    iterations: int
    converged: bool
    residual_seed: float
    residual: float
    color_residual_seed: float
    color_residual: float
    rejected: str | None

    def details(self) -> dict:
        """The JSON block ``result.details['gaussian_registration']``."""
        return {k: v for k, v in asdict(self).items() if k != "T"}


class GaussianRefiner:
    """Stage 4 of Fig. 2 (eq. 6-9), built once from the ``gaussian_registration`` block and the two
    voxels it measures in. ``stage(src, tgt, T_seed)`` (SuperpointClouds) -> :class:`GaussianRefinement`.

    The refined pose is kept when it lays the source on the target's surface at least as tightly and its
    colors agree about as well (:class:`~gegs.registration.verify.SurfaceResidual`, a precision-sensitive
    judge: the hypothesis ranking's overlap score saturates for any good pose)."""

    def __init__(self, cfg, sp_voxel: float, dense_voxel: float) -> None:  # cfg: GaussianRegistrationConfig
        self.cfg, self.sp_voxel, self.dense_voxel = cfg, sp_voxel, dense_voxel

    def __call__(self, src, tgt, T_seed: np.ndarray) -> GaussianRefinement:
        from gegs.registration.verify import SurfaceResidual

        gr = self.cfg
        g = gaussian_registration(src.gaussians, tgt.gaussians, T_seed, voxel=self.sp_voxel, lambda_d=gr.lambda_d,
                                  gamma=gr.gamma, distance_scale=gr.distance_scale, weighting=gr.weighting,
                                  candidates=gr.candidates, max_iterations=gr.max_iterations,
                                  tolerance=gr.tolerance, max_correction_deg=gr.max_correction_deg)
        judge = SurfaceResidual(src.xyz, src.rgb, tgt.xyz, tgt.rgb, tau=gr.judge_tau * self.dense_voxel)
        (r_seed, r_g), (c_seed, c_g) = judge(np.stack([T_seed, g.T]))
        kept = bool(g.rejected is None and r_g <= r_seed and c_g <= c_seed * (1 + gr.judge_color_tolerance))
        return GaussianRefinement(g.T if kept else np.asarray(T_seed), kept, g.iterations, g.converged,
                                  float(r_seed), float(r_g), float(c_seed), float(c_g), g.rejected)
