"""Differentiable 3D Gaussian splatting, functional API in the style of gsplat's ``rasterization``.

``rasterize`` projects N Gaussians (means, 3x3 covariances, colors, opacities) into V pinhole cameras
and composites them front to back; gradients flow to the means, covariances, colors, opacities (and
``bg``), so a caller that transforms ``means -> R means + t`` and ``cov -> R cov R^T`` in torch gets
the gradient of a photometric loss with respect to the pose.

Semantics (all backends but gsplat agree to rounding; see ``_numba_kernels`` for the pixel rules):

- Cameras: ``viewmats`` world -> camera, OpenCV axes (x right, y down, z forward); ``Ks`` pinhole
  intrinsics (skew ignored); pixel ``(i, j)`` has its center at ``(j + 0.5, i + 0.5)`` (as gsplat).
- EWA projection: ``cov2d = J W cov W^T J^T + eps2d * I``, with x/z and y/z clamped to the field of view
  plus 30% of its half-width on each side before the Jacobian ``J`` (gsplat's limits); Gaussians with
  ``z <= near`` or ``z >= far``, a non-positive-definite ``cov2d``, ``opacity < 1/255`` or a footprint
  outside the image are culled.
- Footprint: the 3-sigma ellipse ``0.5 d^T conic d <= 4.5`` (deliberately: gsplat's footprint is its
  tile list, which makes the image depend on the tile size; the bounding box of the ellipse (shrunk
  for low opacities, where alpha reaches 1/255 sooner) is what we bin into tiles);
  ``alpha = min(0.99, opacity * exp(-0.5 d^T conic d))``, skipped below 1/255; depth-sorted
  front-to-back compositing, a pixel stops before the Gaussian that would bring its transmittance
  ``T`` to ``<= 1e-4`` (gsplat).
- Outputs: ``rgb = sum_i w_i c_i + T_final * bg`` with ``w_i = alpha_i T_i``; ``alpha = 1 - T_final``;
  ``depth = sum_i w_i z_i / max(alpha, 1e-10)``: the *expected* camera z of the composited Gaussian
  centers (gsplat's "ED"), 0 where nothing was drawn.

Backends: ``"numba"`` (CPU, tile-binned Numba kernels with a hand-written backward, the default for
CPU tensors), ``"torch"`` (pure-torch tiled compositing, autograd; any device), ``"gsplat"`` (CUDA,
needs ``pip install gegs[cuda]``; the default for CUDA tensors when gsplat is importable) and ``"dense"``
(all pixel-Gaussian pairs; a test oracle, small images only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from gegs.render import _rules
from gegs.render._torch_tiles import composite_dense, composite_tiles

BACKENDS = ("auto", "numba", "torch", "gsplat", "dense")
DEPTH_EPS = 1e-10


@dataclass
class RenderOutput:
    """Rendered views.

    Attributes:
        rgb: (V, H, W, C) composited colors, plus ``T_final * bg`` (background 0 unless ``bg``).
        alpha: (V, H, W) accumulated opacity ``1 - T_final``.
        depth: (V, H, W) expected depth ``sum_i w_i z_i / max(alpha, 1e-10)`` (camera z of the Gaussian
            centers, weighted by their compositing weights; 0 where alpha is 0).
        stats: counters of the call (backend, visible Gaussian-view pairs, tile-Gaussian pairs, ...).
    """

    rgb: Tensor
    alpha: Tensor
    depth: Tensor
    stats: dict = field(default_factory=dict)


def rasterize(
    means: Tensor,
    covariances: Tensor,
    colors: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    near: float = 0.05,
    far: float = 1e3,
    eps2d: float = 0.3,
    backend: str = "auto",
    tile: int = 8,
    bg: Tensor | None = None,
) -> RenderOutput:
    """Render N Gaussians into V views (differentiable).

    Args:
        means: (N, 3) world positions. covariances: (N, 3, 3) world covariances (symmetric PSD).
        colors: (N, C) features (any C >= 1). opacities: (N,) in [0, 1].
        viewmats: (V, 4, 4) world -> camera (OpenCV axes); a single (4, 4) is one view.
        Ks: (V, 3, 3) intrinsics; a single (3, 3) is shared by all views.
        width, height: image size in pixels.
        near, far: z clipping planes (Gaussians whose center is outside are culled).
        eps2d: added to the diagonal of every 2D covariance (pixels^2).
        backend: "auto" (numba on CPU; gsplat on CUDA when importable, else torch), "numba", "torch",
            "gsplat" or "dense" (test oracle).
        tile: tile size of the numba/torch/gsplat binning (8 or 16); the image does not depend on it
            (except with gsplat).
        bg: optional background (C,) or (V, C), added as ``T_final * bg``.

    Returns:
        RenderOutput with rgb (V, H, W, C), alpha (V, H, W), depth (V, H, W); dtype and device of
        ``means``.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    width, height, tile = int(width), int(height), int(tile)
    if width <= 0 or height <= 0 or tile <= 0:
        raise ValueError("width, height and tile must be positive")
    dtype, device = means.dtype, means.device
    if not dtype.is_floating_point:
        raise TypeError("means must be a floating-point tensor")
    means = means.reshape(-1, 3)
    n = means.shape[0]
    covariances = covariances.to(dtype).reshape(n, 3, 3)
    opacities = opacities.to(dtype).reshape(n)
    colors = colors.to(dtype)
    colors = colors.reshape(n, -1) if colors.dim() != 2 else colors
    viewmats = viewmats.to(device=device, dtype=dtype)
    viewmats = viewmats[None] if viewmats.dim() == 2 else viewmats
    n_views = viewmats.shape[0]
    Ks = Ks.to(device=device, dtype=dtype)
    Ks = Ks[None].expand(n_views, 3, 3) if Ks.dim() == 2 else Ks
    if Ks.shape != (n_views, 3, 3) or viewmats.shape != (n_views, 4, 4):
        raise ValueError(f"viewmats {tuple(viewmats.shape)} and Ks {tuple(Ks.shape)} disagree")
    n_ch = colors.shape[1]
    if bg is not None:
        bg = bg.to(device=device, dtype=dtype)
        bg = bg.reshape(1, n_ch).expand(n_views, n_ch) if bg.dim() == 1 else bg.reshape(n_views, n_ch)

    if backend == "auto":
        backend = "numba" if device.type == "cpu" else ("gsplat" if _gsplat_available() else "torch")
    if backend == "gsplat":
        return _rasterize_gsplat(
            means, covariances, colors, opacities, viewmats, Ks, width, height, near, far, eps2d, tile, bg
        )

    stats = {"backend": backend, "n_gaussians": n, "n_views": n_views, "tile": tile}
    if backend == "numba":
        cfg = {"width": width, "height": height, "near": float(near), "far": float(far),
               "eps2d": float(eps2d), "tile": tile, "stats": stats}
        out, alpha = _NumbaRaster.apply(means, covariances, colors, opacities, viewmats, Ks, bg, cfg)
    else:
        view, gid, bbox = _plan(
            means, covariances, opacities, viewmats, Ks, width, height, near, far, eps2d,
            use_bbox=backend != "dense",
        )
        m = int(view.shape[0])
        stats["n_visible"] = m
        if m == 0:
            return _empty(means, covariances, colors, opacities, bg, n_views, height, width, stats)
        means2d, conics, depths = _project(
            means[gid], covariances[gid], viewmats[view], Ks[view], width, height, eps2d
        )
        feats = torch.cat([colors[gid], depths[:, None]], dim=1)
        opac = opacities[gid]
        bg_k = None if bg is None else torch.cat([bg, bg.new_zeros(n_views, 1)], dim=1)
        if backend == "torch":
            out, alpha, n_pairs = composite_tiles(
                means2d, conics, opac, feats, view, bbox, n_views, height, width, tile, bg_k
            )
            stats["n_tile_pairs"] = n_pairs
        else:  # dense
            out, alpha = composite_dense(means2d, conics, opac, feats, view, n_views, height, width, bg_k)
    rgb = out[..., :n_ch]
    depth = out[..., n_ch] / alpha.clamp_min(DEPTH_EPS)
    return RenderOutput(rgb=rgb, alpha=alpha, depth=depth, stats=stats)


# ----------------------------------------------------------------------------------------------------
# Projection


def _project(
    means: Tensor, covs: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int, eps2d: float
) -> tuple[Tensor, Tensor, Tensor]:
    """EWA projection (broadcasting over leading dims). Returns means2d (..., 2), conics (..., 3) as
    (a, b, c) of the inverse 2D covariance, and camera z (...). Differentiable; assumes valid inputs
    (z > 0, positive-definite 2D covariance): cull first."""
    R = viewmats[..., :3, :3]
    p = (R @ means[..., None])[..., 0] + viewmats[..., :3, 3]
    x, y, z = p.unbind(-1)
    fx, fy, cx, cy = Ks[..., 0, 0], Ks[..., 1, 1], Ks[..., 0, 2], Ks[..., 1, 2]
    cov2d, _ = _cov2d(R, covs, x, y, z, fx, fy, cx, cy, width, height, eps2d)
    a, b, c = cov2d
    det = a * c - b * b
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)
    return means2d, conics, z


def _cov2d(R, covs, x, y, z, fx, fy, cx, cy, width, height, eps2d):
    """(a, b, c) of ``J W cov W^T J^T + eps2d I`` (symmetrized, so the covariance gradient is
    symmetric), and ``W cov W^T``."""
    cov_c = R @ covs @ R.transpose(-1, -2)
    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    lim_xp = (width - cx) / fx + 0.3 * tan_x
    lim_xn = cx / fx + 0.3 * tan_x
    lim_yp = (height - cy) / fy + 0.3 * tan_y
    lim_yn = cy / fy + 0.3 * tan_y
    tx = z * torch.minimum(torch.maximum(x / z, -lim_xn), lim_xp)
    ty = z * torch.minimum(torch.maximum(y / z, -lim_yn), lim_yp)
    zero = torch.zeros_like(z)
    J = torch.stack(
        [
            torch.stack([fx / z, zero, -fx * tx / (z * z)], dim=-1),
            torch.stack([zero, fy / z, -fy * ty / (z * z)], dim=-1),
        ],
        dim=-2,
    )
    S = J @ cov_c @ J.transpose(-1, -2)
    a = S[..., 0, 0] + eps2d
    c = S[..., 1, 1] + eps2d
    b = 0.5 * (S[..., 0, 1] + S[..., 1, 0])
    return (a, b, c), cov_c


@torch.no_grad()
def _plan(means, covs, opacities, viewmats, Ks, width, height, near, far, eps2d, use_bbox=True):
    """Torch backends: cull (near/far, degenerate 2D covariance, opacity < 1/255 and, with
    ``use_bbox``, a footprint outside the image), order (view, then camera z, stable) and compute the
    footprint boxes, all without gradients. Returns view (M,), gid (M,) and bbox (M, 4) long."""
    V = viewmats[:, None]  # (V, 1, 4, 4)
    K = Ks[:, None]
    R = V[..., :3, :3]
    p = (R @ means[None, :, :, None])[..., 0] + V[..., :3, 3]  # (V, N, 3)
    x, y, z = p.unbind(-1)
    ok = (z > near) & (z < far) & torch.isfinite(p).all(-1)
    zs = torch.where(ok, z, torch.ones_like(z))
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    (a, b, c), _ = _cov2d(R, covs[None], x, y, zs, fx, fy, cx, cy, width, height, eps2d)
    det = a * c - b * b
    op = opacities[None].expand_as(z)
    ok &= (a > 0) & (c > 0) & (det > 0) & torch.isfinite(det) & (op >= _rules.ALPHA_MIN)
    mx = fx * x / zs + cx
    my = fy * y / zs + cy
    # Footprint: 0.5 d^T conic d <= s_max, s_max = min(4.5, log(255 * opacity)); its box half-widths are
    # sqrt(2 s_max * cov2d_xx) and sqrt(2 s_max * cov2d_yy).
    s_max = torch.clamp(torch.log(op.clamp_min(_rules.ALPHA_MIN) / _rules.ALPHA_MIN), 0.0, _rules.S_MAX)
    ext = torch.sqrt(2.0 * s_max)
    rx = ext * torch.sqrt(a.clamp_min(0)) * (1 + 1e-6) + _rules.BBOX_PAD
    ry = ext * torch.sqrt(c.clamp_min(0)) * (1 + 1e-6) + _rules.BBOX_PAD
    big = float(max(width, height) + 2)
    x0 = torch.ceil((mx - rx - 0.5).clamp(-1.0, big)).clamp_min(0)
    x1 = torch.floor((mx + rx - 0.5).clamp(-1.0, big)).clamp_max(width - 1)
    y0 = torch.ceil((my - ry - 0.5).clamp(-1.0, big)).clamp_min(0)
    y1 = torch.floor((my + ry - 0.5).clamp(-1.0, big)).clamp_max(height - 1)
    ok &= torch.isfinite(mx) & torch.isfinite(my)
    if use_bbox:
        ok &= (x0 <= x1) & (y0 <= y1)
    view, gid = torch.nonzero(ok, as_tuple=True)
    order = torch.sort(z[view, gid], stable=True).indices
    order = order[torch.sort(view[order], stable=True).indices]
    view, gid = view[order], gid[order]
    bbox = torch.stack([x0[view, gid], x1[view, gid], y0[view, gid], y1[view, gid]], dim=1).long()
    return view, gid, bbox


def _empty(means, covs, colors, opacities, bg, n_views, height, width, stats) -> RenderOutput:
    """Nothing visible: background, zero alpha and depth, still attached to the inputs' graph."""
    dtype, device = means.dtype, means.device
    # a zero that depends on the inputs (their gradients come out 0, also for NaN inputs)
    zero = torch.zeros((), dtype=dtype, device=device)
    never = torch.zeros((), dtype=torch.bool, device=device)
    for t in (means, covs, colors, opacities):
        if t.requires_grad:
            zero = zero + torch.where(never, t.sum(), 0.0)
    n_ch = colors.shape[1]
    rgb = torch.zeros(n_views, height, width, n_ch, dtype=dtype, device=device) + zero
    if bg is not None:
        rgb = rgb + bg[:, None, None, :]
    alpha = torch.zeros(n_views, height, width, dtype=dtype, device=device) + zero
    return RenderOutput(rgb=rgb, alpha=alpha, depth=alpha.clone(), stats=stats)


# ----------------------------------------------------------------------------------------------------
# Numba backend


def _np(t: Tensor, dtype) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=dtype)


def _kernels():
    """The Numba kernels, imported on the first render (not with this module: a fine stage that never
    renders, e.g. ``photometric='auto'`` on non-degenerate geometry, then never imports Numba)."""
    from gegs.render import _numba_kernels

    return _numba_kernels


class _NumbaRaster(torch.autograd.Function):
    """The whole numba pipeline: (means, covariances, colors, opacities, viewmats, Ks, bg) ->
    composited features (V, H, W, C + 1; the last channel is sum_i w_i z_i) and alpha (V, H, W).
    Gradients to all but Ks (the intrinsics get none)."""

    @staticmethod
    def forward(ctx, means, covs, colors, opac, viewmats, Ks, bg, cfg):  # noqa: D102
        nk = _kernels()
        device, tdtype = means.device, means.dtype
        dt = np.float64 if tdtype == torch.float64 else np.float32
        W, H, tile = cfg["width"], cfg["height"], cfg["tile"]
        n_views = viewmats.shape[0]
        tiles_x, tiles_y = -(-W // tile), -(-H // tile)
        # projection, culling and ordering in float64 (O(N), compiled once), compositing in ``dt``
        f64 = np.float64
        m_np, s_np, vm_np, k_np = _np(means, f64), _np(covs, f64), _np(viewmats, f64), _np(Ks, f64)
        valid, zs, par, bbox = nk.project(
            m_np, s_np, _np(opac, f64), vm_np, k_np, W, H, cfg["near"], cfg["far"], cfg["eps2d"]
        )
        view, gid, gpar, bbox, feats, view_offsets = nk.pack(valid, zs, par, bbox, _np(colors, f64))
        gpar, feats = gpar.astype(dt, copy=False), feats.astype(dt, copy=False)
        tile_offsets, tile_items, gauss_offsets, pair_pos, vis_offsets = nk.bin_tiles(
            view, bbox, n_views, tile, tiles_x, tiles_y
        )
        order, bin_offsets = nk.schedule(tile_offsets, nk.numba.get_num_threads())
        n_k = feats.shape[1]
        bg_np = np.zeros((0, n_k), dtype=dt)
        if bg is not None:
            bg_np = np.zeros((n_views, n_k), dtype=dt)
            bg_np[:, :-1] = _np(bg, dt)
        cst, cen = nk.constants(dt), nk.centers(max(W, H), dt)
        out, t_final, last, vis = nk.raster_forward(
            tile_offsets, tile_items, order, bin_offsets, vis_offsets, gpar, feats, bbox, bg_np, cst, cen,
            n_views, H, W, tile, tiles_x, tiles_y,
        )
        cfg["stats"].update(n_visible=int(view.shape[0]), n_tile_pairs=int(tile_items.shape[0]))
        ctx.cfg = cfg
        ctx.np = dict(
            means=m_np, covs=s_np, viewmats=vm_np, Ks=k_np, gid=gid, view_offsets=view_offsets,
            gpar=gpar, bbox=bbox, feats=feats, bg=bg_np, cst=cst, cen=cen, t_final=t_final, last=last,
            tile_offsets=tile_offsets, tile_items=tile_items, order=order, bin_offsets=bin_offsets,
            gauss_offsets=gauss_offsets, pair_pos=pair_pos, vis_offsets=vis_offsets, vis=vis,
        )
        ctx.dims = (n_views, H, W, tile, tiles_x, tiles_y, colors.shape[1])
        ctx.has_bg = bg is not None
        out_t = torch.from_numpy(out).to(device=device, dtype=tdtype)
        alpha_t = torch.from_numpy(1.0 - t_final).to(device=device, dtype=tdtype)
        return out_t, alpha_t

    @staticmethod
    def backward(ctx, g_out, g_alpha):  # noqa: D102
        nk = _kernels()
        a = ctx.np
        n_views, H, W, tile, tiles_x, tiles_y, n_ch = ctx.dims
        dt = a["feats"].dtype
        ref = g_out if g_out is not None else g_alpha
        device, tdtype = ref.device, ref.dtype
        g_out_np = _np(g_out, dt) if g_out is not None else np.zeros((n_views, H, W, n_ch + 1), dt)
        g_alpha_np = _np(g_alpha, dt) if g_alpha is not None else np.zeros((n_views, H, W), dt)
        gp = nk.raster_backward(
            a["tile_offsets"], a["tile_items"], a["order"], a["bin_offsets"], a["vis_offsets"], a["vis"],
            a["gpar"], a["feats"],
            a["bbox"], a["bg"], a["cst"], a["cen"], a["t_final"], a["last"], g_out_np, g_alpha_np,
            n_views, H, W, tile, tiles_x, tiles_y,
        )
        g2d = nk.reduce_pairs(gp, a["gauss_offsets"], a["pair_pos"])
        want_view = bool(ctx.needs_input_grad[4])
        g_means, g_covs, g_colors, g_opac, g_pair_view = nk.project_backward(
            a["gid"], a["view_offsets"], a["means"], a["covs"], a["viewmats"], a["Ks"], W, H,
            ctx.cfg["eps2d"], g2d, n_ch, want_view,
        )

        def T(x):
            return torch.from_numpy(x).to(device=device, dtype=tdtype)

        g_view = None
        if want_view:
            offs = a["view_offsets"]
            gv = np.zeros((n_views, 4, 4))
            for v in range(n_views):
                gv[v, :3, :] = g_pair_view[offs[v]:offs[v + 1]].sum(axis=0).reshape(3, 4)
            g_view = T(gv)
        g_bg = None
        if ctx.has_bg and ctx.needs_input_grad[6] and g_out is not None:
            tf = torch.from_numpy(a["t_final"]).to(device=device, dtype=tdtype)
            g_bg = (g_out[..., :n_ch] * tf[..., None]).sum(dim=(1, 2))
        return T(g_means), T(g_covs), T(g_colors), T(g_opac), g_view, None, g_bg, None


# ----------------------------------------------------------------------------------------------------
# gsplat backend (CUDA)


def _gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def _rasterize_gsplat(
    means, covs, colors, opacities, viewmats, Ks, width, height, near, far, eps2d, tile, bg
) -> RenderOutput:
    """gsplat.rasterization with ``covars=`` and render_mode="RGB+ED" (float32, CUDA). Differences to
    the other backends: gsplat's alpha clamp is 0.999 and a Gaussian covers every pixel of the tiles
    its box touches (no 3-sigma ellipse cut)."""
    try:
        import gsplat
    except ImportError as e:
        raise ImportError(
            "backend='gsplat' needs the gsplat package (CUDA only): pip install gegs[cuda]"
        ) from e
    if means.device.type != "cuda":
        raise ValueError("backend='gsplat' renders CUDA tensors only; use backend='numba' or 'torch' on CPU")
    dtype = means.dtype
    n_ch = colors.shape[1]
    f32 = torch.float32
    render, alphas, _meta = gsplat.rasterization(
        means.to(f32), None, None, opacities.to(f32), colors.to(f32), viewmats.to(f32), Ks.to(f32),
        width, height, near_plane=near, far_plane=far, eps2d=eps2d, tile_size=tile,
        render_mode="RGB+ED", covars=covs.to(f32),
    )
    alpha = alphas[..., 0].to(dtype)
    rgb = render[..., :n_ch].to(dtype)
    if bg is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * bg[:, None, None, :]
    depth = render[..., n_ch].to(dtype)
    stats = {"backend": "gsplat", "n_gaussians": means.shape[0], "n_views": viewmats.shape[0], "tile": tile}
    return RenderOutput(rgb=rgb, alpha=alpha, depth=depth, stats=stats)


__all__ = ["BACKENDS", "RenderOutput", "rasterize"]
