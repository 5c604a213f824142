"""Renders of a level's Gaussians for eq. 10, and which source Gaussians are worth rendering.

The target is rendered once a level (:func:`target_render`, eq. 10's fixed side); the source at every
pose tried, moved by it (:func:`_render`). Both go through the rasterizer without a backward pass: the
LM solver's Jacobian is the direct-alignment one (:mod:`.photometric`).
"""

from __future__ import annotations

import numpy as np
import torch

from gegs.config import FineConfig
from gegs.geometry.se3 import apply
from gegs.registration.fine.levels import Level
from gegs.render.cameras import Views
from gegs.render.rasterize import rasterize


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
