"""Fine registration: photometric + geometric refinement of the pose on SE(3) (paper Sec. 3.2, A.1).

    L_total = L_geo + lambda_p * L_photo                                       (eq. 11)
    L_photo = sum_i w_i || f(G_src, C) - f(G_tgt, C) ||^2, w_i = exp(-gamma_d d_i)  (eq. 10)

Both clouds' Gaussians are rendered from the same virtual cameras ``C`` (:mod:`gegs.render.cameras`)
with the differentiable rasterizer (:func:`gegs.render.rasterize`); the source is moved by the current
pose. The pose is updated by left-perturbation twists ``T <- exp(xi^) T`` (eq. 12-17) with
Levenberg-Marquardt on the 6 parameters.

Which Gaussians each term uses:

- ``L_geo``: point-to-plane distances on mutual nearest neighbours between the *dense* points
  (grid-subsampled per level; the last level at ``levels[-1]``, 2 cm by default: 1 cm is the polish's), normals of the
  target. This is what makes the result precise.
- ``L_photo``: the first level renders the coarse stage's *superpoint* Gaussians (eq. 4), the others a
  *dense* set, one flat Gaussian per point of the level (std ``0.6 v`` in-plane, ``0.1 v`` along the
  normal), at least ``render_voxel_min`` apart. Superpoint Gaussians are too blurry to be precise but
  widen the basin; dense ones are sharp.

Readings of the gaps (each behind a config flag):

- eq. 10's ``d_i`` ("pixel distance between the source and target") is read as the gap between the two
  renders' expected depths at pixel i, in units of the level's voxel (``depth_units='voxel'``; with
  metres, gamma_d in [1, 3] would weigh a 5 cm gap and a 0 cm gap alike); the weight and the overlap
  mask (both alphas > 0.5) are held fixed within an iteration (stopped gradient).
- Exposure: real Kinect pairs change gain per channel (0.73-1.4 in 7-Scenes), so the source render is
  mapped to the target's colors by a per-view, per-channel affine ``a I + b`` solved in closed form on
  the masked pixels (``color_correction='affine'``; 'gain' drops b, 'none' is the literal eq. 10).
- Scale: eq. 11 adds losses of different units, so each is normalized: point-to-plane residuals by the
  level voxel, color residuals by ``sigma_photo``, each averaged over its terms; lambda_p then means
  what the paper's range [0.1, 1] suggests.

The photometric Jacobian is the direct-alignment one: moving the source by ``xi`` moves the rendered
source image by the optical flow of the surface point seen at each pixel (back-projected at the
rendered depth), so ``dI/dxi = -grad(I) . du/dX . R_view . [-[x]_x, I]``. It needs one render per view
and iteration and no backward pass; :func:`photometric_gradient_autograd` computes the same gradient
through the rasterizer's backward for checking (and for the Adam solver).

Stopping: a level ends when the step is below ``tolerance`` level voxels or after its iterations (a
"stop after two rejections in a row" rule was measured too: no visible time gain, one pair lost); a
step that raises the loss is rejected (LM damping grows to at least 1, so the next try is about half
as long). The result is the pose with the lowest loss seen at the last
level, and never one whose loss is above the start's (the start is kept then).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from gegs.config import FineConfig
from gegs.geometry.gaussians import GaussianSet
from gegs.geometry.neighbors import estimate_normals
from gegs.geometry.se3 import apply, rotation_angle, se3_exp
from gegs.geometry.subsample import grid_subsample
from gegs.registration._photo_kernel import photometric_normal_equations
from gegs.registration.fine_records import FineIteration, FineResult
from gegs.render.cameras import Views, overlap_points, overlap_views
from gegs.render.rasterize import rasterize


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


# ------------------------------------------------------------------------------------- helpers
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
        tn = estimate_normals(tx, 2.5 * v)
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
            rtn = tn if rv == v else estimate_normals(rtx, 2.5 * rv)
            g_src = point_gaussians(rsx, rsc, estimate_normals(rsx, 2.5 * rv), rv)
            g_tgt = point_gaussians(rtx, rtc, rtn, rv)
        levels.append(Level(v, sx.astype(np.float64), tx.astype(np.float64), tn, cKDTree(sx), cKDTree(tx), g_src, g_tgt,
                            sigma))
    return levels


def _near_target(lv: Level, T: np.ndarray, margin: float):
    """The level's source render set without the Gaussians farther than ``margin`` from every target
    point at pose T (the level's start).

    Why: such a Gaussian is source surface the target did not capture. Where it projects, the target
    render shows no surface (masked out of eq. 10) or the surface behind it, which the target saw
    because nothing was in front; the source render would show the occluder, ``margin`` off the
    target, whose depth-gap weight exp(-gamma_d d) zeroes the pixel. Without it, the source render shows
    what the target shows, so those pixels compare like with like. It also halves the Gaussians the
    4 cm level renders on the synthetic pairs (s9004: 14,820 -> 7,000; the render 21.6 -> 17.4 ms).
    Measured on the 15 pairs of ``benchmarks/fine_vs_colored_icp.py`` (benchmarks/README.md, issue
    #10): photometric-on fine time median 1.29 -> 1.06 s against colored ICP's 1.21 / 1.10 s in the same
    runs; ``render_margin`` = 1000 turns it off."""
    means = lv.gs_src[0]
    d, _ = lv.tgt_tree.query(apply(T, means.astype(np.float64)), k=1, distance_upper_bound=margin, workers=-1)
    keep = np.isfinite(d)
    if keep.sum() < 50:
        return lv.gs_src
    return tuple(a[keep] for a in lv.gs_src)


def _render(gs, T: np.ndarray, views: Views, device: str, normalized: bool = False):
    """(rgb, alpha, depth) numpy renders of Gaussians moved by T; ``normalized``: rgb / alpha (below)."""
    means, covs, cols, ops = gs
    R = T[:3, :3].astype(np.float32)
    m = apply(T, means)
    c = R @ covs @ R.T
    dev = torch.device(device)
    with torch.no_grad():
        out = rasterize(torch.from_numpy(np.ascontiguousarray(m)).to(dev), torch.from_numpy(np.ascontiguousarray(c)).to(dev),
                        torch.from_numpy(cols).to(dev), torch.from_numpy(ops).to(dev),
                        torch.from_numpy(views.viewmats.astype(np.float32)).to(dev),
                        torch.from_numpy(views.Ks.astype(np.float32)).to(dev), views.width, views.height)
    rgb = _photo_color(out.rgb, out.alpha) if normalized else out.rgb
    return rgb.cpu().numpy(), out.alpha.cpu().numpy(), out.depth.cpu().numpy()


def target_render(lv: Level, views: Views, s: FineConfig):
    """The target's (rgb, alpha, depth) at the level's views: eq. 10's fixed side, rendered once a level."""
    return _render(lv.gs_tgt, np.eye(4), views, s.device, s.photo_color == "normalized")


def _photo_color(rgb: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """The color eq. 10 compares: the composited color divided by its accumulated opacity.

    Why (``photo_color='normalized'``, measured): the rasterizer's color is premultiplied (black where a
    cloud ends), so where the *source* cloud's coverage ends inside the target's, its render darkens
    while the target's does not; that edge is no texture, but its gradient pulls the source outward.
    At the exact ground truth the photo-only Gauss-Newton step, which is zero for an unbiased loss, is
    0.30-0.79 cm on ICL-NUIM 0->4 (2 cm Gaussians, 96-256 px) premultiplied and 0.10-0.25 cm normalized
    (``benchmarks/photo_bias.py``). 'premultiplied' is the literal render."""
    return rgb / alpha.clamp_min(1e-6)[..., None]


# ------------------------------------------------------------------------------------ the terms
def geometric_terms(lv: Level, T: np.ndarray, s: FineConfig, gate: float | None = None, mutual: bool = True):
    """Point-to-plane on (mutual) nearest neighbours within ``gate`` m: (loss, H (6,6), g (6,), n_pairs)."""
    R, t = T[:3, :3], T[:3, 3]
    x = apply(T, lv.src_xyz)
    gate = s.gate * lv.voxel if gate is None else gate
    d, j = lv.tgt_tree.query(x, k=1, distance_upper_bound=gate, workers=-1)
    ok = np.isfinite(d)
    i = np.nonzero(ok)[0]
    j = j[ok]
    if len(i) < 10:
        return 0.0, np.zeros((6, 6)), np.zeros(6), 0
    if mutual:
        back = (lv.tgt_xyz[j] - t) @ R  # target points in the source frame
        _, ib = lv.src_tree.query(back, k=1, workers=-1)
        keep = ib == i
        i, j = i[keep], j[keep]
    if len(i) < 10:
        return 0.0, np.zeros((6, 6)), np.zeros(6), 0
    xs, q, n = x[i], lv.tgt_xyz[j], lv.tgt_normals[j]
    r = np.einsum("ki,ki->k", xs - q, n) / lv.voxel
    a = np.abs(r)
    w = np.where(a <= s.huber, 1.0, s.huber / np.maximum(a, 1e-12))  # Huber IRLS weights
    rho = np.where(a <= s.huber, 0.5 * r * r, s.huber * (a - 0.5 * s.huber))
    J = np.concatenate([np.cross(xs, n), n], 1) / lv.voxel  # d r / d xi, left perturbation
    N = len(r)
    H = (J * w[:, None]).T @ J / N
    g = (J * (w * r)[:, None]).sum(0) / N
    return float(rho.mean()), H, g, N


def photometric_terms(lv: Level, T: np.ndarray, views: Views, tgt_render, s: FineConfig):
    """Eq. 10 with affine exposure correction: (loss, H (6,6), g (6,), n_pixels)."""
    I_s, A_s, D_s = _render(lv.gs_src, T, views, s.device, s.photo_color == "normalized")
    I_t, A_t, D_t = tgt_render
    mask = (A_s > 0.5) & (A_t > 0.5) & (D_s > 0) & (D_t > 0)
    scale = lv.voxel if s.depth_units == "voxel" else 1.0
    omega = np.exp(-s.gamma_d * np.abs(D_s - D_t) / scale) * mask  # stopped gradient
    C = I_s.shape[-1]
    a, b = exposure(I_s, I_t, omega, s.color_correction)
    Ic = I_s * a[:, None, None, :] + b[:, None, None, :]
    r = (Ic - I_t) / s.sigma_photo  # (V, H, W, C)
    n_pix = float(omega.sum())
    if n_pix < 10:
        return 0.0, np.zeros((6, 6)), np.zeros(6), 0
    loss = float((omega[..., None] * r * r).sum() / (2 * n_pix * C))
    # direct-alignment Jacobian (module docstring), accumulated per pixel and channel in one pass
    H, g = photometric_normal_equations(I_s, D_s, omega, r, views.Ks, views.viewmats, a, s.sigma_photo)
    return loss, H / (n_pix * C), g / (n_pix * C), int(n_pix)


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


def _photo_weights(lv: Level, T: np.ndarray, views: Views, tgt_render, s: FineConfig) -> torch.Tensor:
    """Eq. 10's per-pixel weights on the overlap mask at pose T, as a constant (stopped gradient)."""
    _, A_s, D_s = _render(lv.gs_src, T, views, s.device)
    _, A_t, D_t = tgt_render
    mask = (A_s > 0.5) & (A_t > 0.5) & (D_s > 0) & (D_t > 0)
    scale = lv.voxel if s.depth_units == "voxel" else 1.0
    return torch.from_numpy((np.exp(-s.gamma_d * np.abs(D_s - D_t) / scale) * mask).astype(np.float32))


def _photo_loss_torch(lv: Level, Tt: torch.Tensor, views: Views, I_t: np.ndarray, omega: torch.Tensor,
                      s: FineConfig) -> torch.Tensor:
    """L_photo of the source moved by the (differentiable) pose Tt, through the rasterizer's backward."""
    means, covs, cols, ops = (torch.from_numpy(a) for a in lv.gs_src)
    R, t = Tt[:3, :3].float(), Tt[:3, 3].float()
    out = rasterize(means @ R.T + t, R @ covs @ R.T, cols, ops, torch.from_numpy(views.viewmats.astype(np.float32)),
                    torch.from_numpy(views.Ks.astype(np.float32)), views.width, views.height)
    rgb = _photo_color(out.rgb, out.alpha) if s.photo_color == "normalized" else out.rgb
    r = (rgb - torch.from_numpy(I_t)) / s.sigma_photo
    return ((omega[..., None] * r * r).sum() / (2 * omega.sum() * r.shape[-1])).double()


def photometric_gradient_autograd(lv: Level, T: np.ndarray, views: Views, tgt_render, s: FineConfig) -> np.ndarray:
    """d L_photo / d xi at xi = 0 through the rasterizer's backward (masks, weights and the color
    correction held fixed at their values at T). Used to check the direct-alignment Jacobian."""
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


# ------------------------------------------------------------------------------------- refine
def _evaluate(lv: Level, views: Views | None, tgt_render, gate: float, mutual: bool, s: FineConfig,
              T_eval: np.ndarray) -> dict[str, Any]:
    """L_total and its normal equations at ``T_eval`` on one level (eq. 11)."""
    lg, Hg, gg, ng = geometric_terms(lv, T_eval, s, gate, mutual)
    lp, Hp, gp, npix = (0.0, np.zeros((6, 6)), np.zeros(6), 0)
    if views is not None:
        lp, Hp, gp, npix = photometric_terms(lv, T_eval, views, tgt_render, s)
    lam = s.lambda_p if npix > 0 else 0.0
    return {"loss_geo": lg, "loss_photo": lp, "loss_total": lg + lam * lp, "H": Hg + lam * Hp,
            "g": gg + lam * gp, "n_geo": ng, "n_pix": npix}


def _memo(evaluate: Callable[[np.ndarray], dict[str, Any]]) -> Callable[[np.ndarray], dict[str, Any]]:
    """``evaluate`` remembered per pose: the final judge re-asks poses the levels already evaluated
    (the first level's start, the last level's best), each a render per view when L_photo is on."""
    seen: dict[bytes, dict[str, Any]] = {}

    def cached(T_eval: np.ndarray) -> dict[str, Any]:
        key = np.asarray(T_eval, dtype=np.float64).tobytes()
        if key not in seen:
            seen[key] = evaluate(T_eval)
        return seen[key]

    return cached


def _judge(evaluate, T_eval: np.ndarray) -> float:
    e = evaluate(T_eval)
    return e["loss_total"] if e["n_geo"] else float("inf")


def degeneracy(src_xyz: np.ndarray, tgt_xyz: np.ndarray, T: np.ndarray, s: FineConfig, voxel: float = 0.04) -> float:
    """How well geometry alone constrains the pose at T: the smallest over the largest eigenvalue of
    the point-to-plane Hessian, rotation columns scaled by the overlap's radius (so the ratio has no
    units). A plane leaves three directions free (ratio ~1e-6); rooms measure >= 8e-4 here."""
    sx, _, _ = grid_subsample(src_xyz, None, voxel)
    tx, _, _ = grid_subsample(tgt_xyz, None, voxel)
    lv = Level(voxel, sx.astype(np.float64), tx.astype(np.float64), estimate_normals(tx, 2.5 * voxel), cKDTree(sx),
               cKDTree(tx), None, None, 0.0)
    _, H, _, n = geometric_terms(lv, T, s, 3 * voxel, False)
    if n < 10:
        return 0.0
    x = apply(T, lv.src_xyz)
    r = float(np.linalg.norm(x - x.mean(0), axis=1).mean())
    D = np.diag([r, r, r, 1.0, 1.0, 1.0])
    e = np.linalg.eigvalsh(D @ H @ D)
    return float(max(e[0], 0.0) / max(e[-1], 1e-30))


def _adam_level(lv: Level, views: Views | None, tgt_render, gate: float, mutual: bool, s: FineConfig,
                T: np.ndarray, steps: int, should_stop=None):
    """The paper's reading (A.1): gradient descent (Adam) on the twist through the rasterizer's
    backward for L_photo and through torch for L_geo; correspondences, masks, weights and the color
    correction are refreshed every step and held fixed within it. Yields (T, info) per step."""
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    lr = s.adam_lr * lv.voxel
    opt = torch.optim.Adam([xi], lr=lr)
    T_base = torch.from_numpy(np.asarray(T, dtype=np.float64))
    for _ in range(steps):
        if should_stop is not None and should_stop():
            return
        with torch.no_grad():
            T_cur = (torch.linalg.matrix_exp(_twist_matrix(xi)) @ T_base).numpy()
        # fixed correspondences for this step
        R, t = T_cur[:3, :3], T_cur[:3, 3]
        x = apply(T_cur, lv.src_xyz)
        d, j = lv.tgt_tree.query(x, k=1, distance_upper_bound=gate, workers=-1)
        i = np.nonzero(np.isfinite(d))[0]
        j = j[i]
        if mutual and len(i):
            _, ib = lv.src_tree.query((lv.tgt_xyz[j] - t) @ R, k=1, workers=-1)
            i, j = i[ib == i], j[ib == i]
        opt.zero_grad()
        Tt = torch.linalg.matrix_exp(_twist_matrix(xi)) @ T_base
        lg = torch.zeros((), dtype=torch.float64)
        if len(i) >= 10:
            p = torch.from_numpy(lv.src_xyz[i])
            q = torch.from_numpy(lv.tgt_xyz[j])
            n = torch.from_numpy(lv.tgt_normals[j])
            r = ((p @ Tt[:3, :3].T + Tt[:3, 3] - q) * n).sum(1) / lv.voxel
            lg = torch.nn.functional.huber_loss(r, torch.zeros_like(r), delta=s.huber, reduction="mean")
        lp = torch.zeros((), dtype=torch.float64)
        if views is not None:
            omega = _photo_weights(lv, T_cur, views, tgt_render, s)
            if float(omega.sum()) > 10:
                lp = _photo_loss_torch(lv, Tt, views, tgt_render[0], omega, s)
        loss = lg + s.lambda_p * lp
        if not loss.requires_grad:
            return
        loss.backward()
        opt.step()
        yield T_cur, {"loss_geo": lg.item(), "loss_photo": lp.item(), "loss_total": loss.item(), "n_geo": int(len(i))}


class Recorder:
    """Renders of every iteration for the viewers: the source (moved by the iteration's pose, colors
    as rendered) and the target, from fixed views chosen once at the start pose, so a viewer can step
    through iterations with the cameras held still. Built only when renders are requested."""

    def __init__(self, src_xyz, src_rgb, tgt_xyz, tgt_rgb, T0: np.ndarray, s: FineConfig) -> None:
        v = max(s.render_voxel_min, s.levels[-1])
        sx, sc, _ = grid_subsample(src_xyz, src_rgb, v)
        tx, tc, _ = grid_subsample(tgt_xyz, tgt_rgb, v)
        tn = estimate_normals(tx, 2.5 * v)
        self.gs_src = point_gaussians(sx, sc, estimate_normals(sx, 2.5 * v), v)
        self.gs_tgt = point_gaussians(tx, tc, tn, v)
        x = sx.astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]
        tree = cKDTree(tx)
        ov = overlap_points(x, tx.astype(np.float64), 3 * v, tree)
        if len(ov) < 50:
            ov = tx.astype(np.float64)
        self.views = overlap_views(ov, tn[tree.query(ov, k=1, workers=-1)[1]], n_views=min(s.n_views, 4),
                                   sigma=0.6 * v, max_size=s.record_size, min_size=s.record_size)
        self.device = s.device
        self.tgt = _render(self.gs_tgt, np.eye(4), self.views, s.device)[0]

    def __call__(self, T: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        I_s = _render(self.gs_src, T, self.views, self.device)[0]
        return {f"view{k}": (np.clip(I_s[k], 0, 1).astype(np.float32), np.clip(self.tgt[k], 0, 1).astype(np.float32))
                for k in range(len(I_s))}


def refine(
    src_xyz: np.ndarray, src_rgb: np.ndarray, tgt_xyz: np.ndarray, tgt_rgb: np.ndarray, T0: np.ndarray,
    settings: FineConfig | None = None, *, superpoints: tuple[GaussianSet, GaussianSet] | None = None,
    on_step: Callable[[FineIteration, dict | None], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_views: Callable[[Any], None] | None = None,
) -> FineResult:
    """Refine ``T0`` (src -> tgt) coarse to fine over ``settings.levels`` (module docstring)."""
    s = settings or FineConfig()
    T = np.asarray(T0, dtype=np.float64).copy()
    res = FineResult(T.copy())
    photo = s.photometric == "on"
    if s.photometric == "auto":
        res.degeneracy = degeneracy(src_xyz, tgt_xyz, T, s)
        photo = res.degeneracy < s.degenerate_ratio
    res.photometric = photo
    levels = build_levels(src_xyz, src_rgb, tgt_xyz, tgt_rgb, s, superpoints, photo=photo)
    recorder = Recorder(src_xyz, src_rgb, tgt_xyz, tgt_rgb, T, s) if s.record_renders and on_step else None
    if recorder is not None and on_views is not None:
        on_views(recorder.views)  # the fixed cameras of the renders attached to every step
    it_global = 0
    judges: list[Callable[[np.ndarray], float]] = []
    for li, (lv, n_it) in enumerate(zip(levels, s.iterations, strict=True)):
        views, tgt_render = None, None
        last = li == len(levels) - 1
        gate = max(s.gate * lv.voxel, s.first_gate) if li == 0 else s.gate * lv.voxel
        mutual = s.mutual_levels == "all" or (s.mutual_levels == "last" and last)
        if lv.gs_src is not None:
            x = apply(T, lv.src_xyz)
            ov = overlap_points(x, lv.tgt_xyz, s.gate * lv.voxel, lv.tgt_tree)
            if len(ov) >= 50:
                nrm = lv.tgt_normals[lv.tgt_tree.query(ov, k=1, workers=-1)[1]]
                views = overlap_views(ov, nrm, n_views=s.n_views, sigma=lv.render_sigma, max_size=s.max_image)
                tgt_render = target_render(lv, views, s)
                lv = dataclasses.replace(lv, gs_src=_near_target(lv, T, s.render_margin * lv.voxel))

        evaluate = _memo(functools.partial(_evaluate, lv, views, tgt_render, gate, mutual, s))
        judges.append(functools.partial(_judge, evaluate))
        if s.solver == "adam":
            best_T, best_l = T.copy(), evaluate(T)["loss_total"]
            for T_step, info in _adam_level(lv, views, tgt_render, gate, mutual, s, T, n_it * s.adam_steps_per_iteration,
                                            should_stop):
                it_global += 1
                if info["loss_total"] < best_l:
                    best_T, best_l = T_step.copy(), info["loss_total"]
                rec = FineIteration(iteration=it_global, level=li, voxel=lv.voxel, accepted=True, T=T_step.tolist(),
                                    loss_photo=info["loss_photo"], loss_geo=info["loss_geo"],
                                    loss_total=info["loss_total"], n_geo=info["n_geo"], n_pix=0, step=0.0)
                res.iterations.append(rec)
                if on_step is not None:
                    on_step(rec, recorder(T_step) if recorder is not None else None)
            T = best_T
            continue
        cur = evaluate(T)
        best_T, best = T.copy(), cur
        mu = 1e-3
        for _ in range(n_it):
            if should_stop is not None and should_stop():
                res.reason = "stopped"
                break
            H, g = cur["H"], cur["g"]
            if not np.any(H):
                res.reason = "no geometric or photometric terms (clouds too far apart?)"
                break
            step = -np.linalg.solve(H + mu * (np.diag(np.diag(H)) + 1e-9 * np.eye(6)), g)
            T_new = se3_exp(step) @ T
            new = evaluate(T_new)
            accepted = new["loss_total"] <= cur["loss_total"] or new["n_geo"] > 1.2 * cur["n_geo"]
            it_global += 1
            if accepted:
                T, cur = T_new, new
                mu = max(mu / 3, 1e-7)
                if cur["loss_total"] <= best["loss_total"]:
                    best_T, best = T.copy(), cur
            else:  # at least 1: the next try is about half as long (1e-3 -> 1e-2 barely shortens it: one
                mu = min(max(mu * 10, 1.0), 1e6)  # more render and KD-tree pass for the same rejected step)
            rec = FineIteration(iteration=it_global, level=li, voxel=lv.voxel, accepted=bool(accepted), T=T.tolist(),
                                loss_photo=cur["loss_photo"], loss_geo=cur["loss_geo"], loss_total=cur["loss_total"],
                                n_geo=int(cur["n_geo"]), n_pix=int(cur["n_pix"]), step=float(np.linalg.norm(step)))
            res.iterations.append(rec)
            if on_step is not None:
                on_step(rec, recorder(T) if recorder is not None else None)
            dT = float(rotation_angle(se3_exp(step)[:3, :3]) + np.linalg.norm(step[3:]))
            if dT < s.tolerance * lv.voxel:  # accepted or not: a step this small changes nothing at this level
                res.converged = True
                break
        T = best_T
    # never return a pose worse than the start by the stage's own loss: the sum over levels of each
    # level's objective (the photometric levels included: on a flat wall only they can tell)
    if judges:
        l0 = sum(j(np.asarray(T0, float)) for j in judges)
        l1 = sum(j(T) for j in judges)
        res.loss_start, res.loss_final = l0, l1
        if not l1 <= l0:
            res.reason = (res.reason + "; " if res.reason else "") + "refinement did not lower the loss: start kept"
            T = np.asarray(T0, float).copy()
    res.T = T
    return res
