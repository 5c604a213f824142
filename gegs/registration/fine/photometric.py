"""``L_photo`` (eq. 10) at a pose, its normal equations, and its gradient through the rasterizer.

Readings of the paper's gaps (each behind a config flag):

- eq. 10's ``d_i`` ("pixel distance between the source and target") is read as the gap between the two
  renders' expected depths at pixel i, in units of the level's voxel (``depth_units='voxel'``; with
  metres, gamma_d in [1, 3] would weigh a 5 cm gap and a 0 cm gap alike); the weight and the overlap
  mask (both alphas > 0.5) are held fixed within an iteration (stopped gradient).
- Exposure: the source render is corrected per view and channel first (:mod:`.color_correction`).
- Scale: eq. 11 adds losses of different units, so each is normalized: color residuals by
  ``sigma_photo``, averaged over the weighted pixels and channels (point-to-plane residuals by the
  level voxel, :mod:`.geometric`); lambda_p then means what the paper's range [0.1, 1] suggests.

The photometric Jacobian (:func:`photometric_terms`, the LM solver's) is the direct-alignment one
(eq. 14-17): moving the source by ``xi`` moves the rendered source image by the optical flow of the
surface point seen at each pixel (back-projected at the rendered depth), so
``dI/dxi = -grad(I) . du/dX . R_view . [-[x]_x, I]``. It needs one render per view and iteration and no
backward pass; :mod:`._photo_kernel` accumulates it. :func:`photometric_gradient_autograd` computes the
gradient through the rasterizer's backward instead, for checking; the Adam solver descends the same
differentiable loss (:func:`_photo_loss_torch`). That loss has no exposure correction: it matches
:func:`photometric_terms` with ``color_correction='none'``.
"""

from __future__ import annotations

import numpy as np
import torch

from gegs.config import FineConfig
from gegs.geometry.se3 import apply
from gegs.registration.fine.color_correction import exposure
from gegs.registration.fine.levels import Level
from gegs.registration.fine.render import _photo_color, _render
from gegs.render.cameras import Views
from gegs.render.rasterize import rasterize


def photometric_terms(lv: Level, T: np.ndarray, views: Views, tgt_render, s: FineConfig):
    """Eq. 10 with affine exposure correction: (loss, H (6,6), g (6,), n_pixels). The Jacobian is the
    render's own (``photo_jacobian='render'``: :func:`_render_jacobian_terms`) or the direct-alignment
    flow model ('flow', below)."""
    if s.photo_jacobian == "render" and s.device == "cpu":
        return _render_jacobian_terms(lv, T, views, tgt_render, s)
    I_s, A_s, D_s = _render(lv.gs_src, T, views, s.device, s.photo_color == "normalized")
    omega = _weights(A_s, D_s, tgt_render, lv, s)
    a, r, n_pix, loss = _residuals(I_s, omega, tgt_render[0], s)
    C = I_s.shape[-1]
    if n_pix < 10:
        return 0.0, np.zeros((6, 6)), np.zeros(6), 0
    # direct-alignment Jacobian (module docstring), accumulated per pixel and channel in one pass
    from gegs.registration.fine._photo_kernel import photometric_normal_equations  # numba: when it renders

    H, g = photometric_normal_equations(I_s, D_s, omega, r, views.Ks, views.viewmats, a, s.sigma_photo)
    return loss, H / (n_pix * C), g / (n_pix * C), int(n_pix)


def _render_jacobian_terms(lv: Level, T: np.ndarray, views: Views, tgt_render, s: FineConfig):
    """Eq. 10's Gauss-Newton terms with the exact Jacobian of the rendered residuals: the source render
    and its derivative along the six twist directions in one forward-mode pass
    (:func:`gegs.render.jvp.rasterize_jvp`), ``J = a dI/dxi / sigma_photo`` per pixel and channel, the
    weights, overlap mask and exposure fit held fixed (as in the flow form). Why (issue #23): the flow
    model's image gradient is a finite difference of a render whose Gaussians are about a pixel wide at
    these view sizes, and came out 0.62-0.91 of the true derivative, so its LM steps were too long."""
    from gegs.render.jvp import rasterize_jvp, twist_tangents

    means, covs, cols, ops = lv.gs_src
    R = T[:3, :3].astype(means.dtype)
    m = apply(T, means).astype(means.dtype)
    c = R @ covs @ R.T
    dm, dS = twist_tangents(m, c)
    jr = rasterize_jvp(m, c, cols, ops, views.viewmats.astype(np.float32), views.Ks.astype(np.float32),
                       views.width, views.height, dm, dS)
    A_s, D_s = jr.alpha, jr.depth
    if s.photo_color == "normalized":  # I = rgb / alpha (render._photo_color), and its tangent
        a_ = np.maximum(A_s, 1e-6)
        I_s = jr.rgb / a_[..., None]
        dI = (jr.d_rgb - I_s[..., None] * jr.d_alpha[..., None, :]) / a_[..., None, None]
    else:
        I_s, dI = jr.rgb, jr.d_rgb
    omega = _weights(A_s, D_s, tgt_render, lv, s)
    a, r, n_pix, loss = _residuals(I_s, omega, tgt_render[0], s)
    C = I_s.shape[-1]
    if n_pix < 10:
        return 0.0, np.zeros((6, 6)), np.zeros(6), 0
    keep = omega > 1e-3
    J = (dI[keep] * (a[np.nonzero(keep)[0]][:, :, None] / s.sigma_photo)).astype(np.float64)  # (P, C, 6)
    w = omega[keep].astype(np.float64)
    Jf = J.reshape(-1, 6)
    wf = np.repeat(w, C)
    H = (Jf * wf[:, None]).T @ Jf
    g = Jf.T @ (wf * r[keep].reshape(-1))
    return loss, H / (n_pix * C), g / (n_pix * C), int(n_pix)


def _weights(A_s: np.ndarray, D_s: np.ndarray, tgt_render, lv: Level, s: FineConfig) -> np.ndarray:
    """Eq. 10's per-pixel weights exp(-gamma_d d_i) on the overlap mask (both alphas > 0.5, both depths
    set), from the source render's alpha and depth and the target render (V, H, W); held fixed."""
    _, A_t, D_t = tgt_render
    mask = (A_s > 0.5) & (A_t > 0.5) & (D_s > 0) & (D_t > 0)
    scale = lv.voxel if s.depth_units == "voxel" else 1.0
    return np.exp(-s.gamma_d * np.abs(D_s - D_t) / scale) * mask


def _residuals(I_s: np.ndarray, omega: np.ndarray, I_t: np.ndarray, s: FineConfig):
    """The exposure-corrected residuals of eq. 10: (gains a (V, C), r (V, H, W, C) in sigma_photo units,
    the weighted pixel count, the loss)."""
    a, b = exposure(I_s, I_t, omega, s.color_correction)
    r = (I_s * a[:, None, None, :] + b[:, None, None, :] - I_t) / s.sigma_photo
    n_pix = float(omega.sum())
    loss = float((omega[..., None] * r * r).sum() / (2 * n_pix * I_s.shape[-1])) if n_pix >= 10 else 0.0
    return a, r, n_pix, loss


def _photo_weights(lv: Level, T: np.ndarray, views: Views, tgt_render, s: FineConfig) -> torch.Tensor:
    """Eq. 10's per-pixel weights on the overlap mask at pose T, as a constant (stopped gradient)."""
    _, A_s, D_s = _render(lv.gs_src, T, views, s.device)
    return torch.from_numpy(_weights(A_s, D_s, tgt_render, lv, s).astype(np.float32))


def _photo_loss_torch(lv: Level, Tt: torch.Tensor, views: Views, I_t: np.ndarray, omega: torch.Tensor,
                      s: FineConfig) -> torch.Tensor:
    """L_photo of the source moved by the (differentiable) pose Tt, through the rasterizer's backward
    (no exposure correction; on the CPU: its tensors are not moved to ``s.device``)."""
    means, covs, cols, ops = (torch.from_numpy(a) for a in lv.gs_src)
    R, t = Tt[:3, :3].float(), Tt[:3, 3].float()
    out = rasterize(means @ R.T + t, R @ covs @ R.T, cols, ops, torch.from_numpy(views.viewmats.astype(np.float32)),
                    torch.from_numpy(views.Ks.astype(np.float32)), views.width, views.height)
    rgb = _photo_color(out.rgb, out.alpha) if s.photo_color == "normalized" else out.rgb
    r = (rgb - torch.from_numpy(I_t)) / s.sigma_photo
    return ((omega[..., None] * r * r).sum() / (2 * omega.sum() * r.shape[-1])).double()


def photometric_gradient_autograd(lv: Level, T: np.ndarray, views: Views, tgt_render, s: FineConfig) -> np.ndarray:
    """d L_photo / d xi at xi = 0 through the rasterizer's backward (masks and weights held fixed at
    their values at T; no exposure correction, so compare with ``color_correction='none'``). Used to
    check the direct-alignment Jacobian."""
    omega = _photo_weights(lv, T, views, tgt_render, s)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    Tt = torch.linalg.matrix_exp(_twist_matrix(xi)) @ torch.from_numpy(T)
    _photo_loss_torch(lv, Tt, views, tgt_render[0], omega, s).backward()
    return xi.grad.numpy().copy()


def _twist_matrix(xi: torch.Tensor) -> torch.Tensor:
    """se(3) hat of a (6,) twist (rotation first) as a 4x4 torch matrix (for ``matrix_exp``)."""
    w, v = xi[:3], xi[3:]
    z = torch.zeros((), dtype=xi.dtype)
    W = torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])])
    return torch.cat([torch.cat([W, v[:, None]], 1), torch.zeros(1, 4, dtype=xi.dtype)], 0)
