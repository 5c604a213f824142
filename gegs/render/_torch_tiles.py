"""Pure-torch compositing of packed 2D Gaussians: a tiled implementation (the "torch" backend, plain
autograd, any device) and an all-pairs one (the "dense" test oracle).

Both take the packed, front-to-back ordered Gaussians of ``rasterize`` (``means2d (M, 2)``, ``conics
(M, 3)``, ``opac (M,)``, ``feats (M, K)``, ``view (M,)``) and follow the pixel rules of
``_numba_kernels`` (3-sigma ellipse, alpha clamp 0.99, skip below 1/255, stop before T <= 1e-4).
The tiled one carries the transmittance in log space (cumulative sums of log(1 - alpha)); the dense one
uses cumulative products, so the two are independent of each other and of the Numba kernels.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gegs.render._rules import ALPHA_MAX, ALPHA_MIN, S_MAX, T_MIN

# Elements (tiles x Gaussians x pixels) per chunk of the tiled backend (each saved intermediate is one
# tensor of this size).
CHUNK_ELEMS = 1 << 20


def _alphas(mx, my, ca, cb, cc, op, px, py):
    """alpha (pixel rules applied, 0 where skipped) for broadcast Gaussians and pixel centers."""
    dx = mx - px
    dy = my - py
    s = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    a = torch.clamp(op * torch.exp(-s), max=ALPHA_MAX)
    ok = (s <= S_MAX) & (a >= ALPHA_MIN)
    return torch.where(ok, a, torch.zeros_like(a))


def composite_tiles(
    means2d: Tensor,
    conics: Tensor,
    opac: Tensor,
    feats: Tensor,
    view: Tensor,
    bbox: Tensor,
    n_views: int,
    height: int,
    width: int,
    tile: int,
    bg: Tensor | None,
) -> tuple[Tensor, Tensor, int]:
    """Tiled compositing. ``bbox (M, 4)`` long: inclusive pixel box x0, x1, y0, y1 in the image.
    Returns out (V, H, W, K), alpha (V, H, W) and the number of tile-Gaussian pairs."""
    device, dtype = feats.device, feats.dtype
    m, k_ch = feats.shape
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    n_tiles = tiles_x * tiles_y
    # Tile-Gaussian pairs, grouped by tile, front to back within a tile (stable sort of packed order).
    with torch.no_grad():
        tx0, tx1 = bbox[:, 0] // tile, bbox[:, 1] // tile
        ty0, ty1 = bbox[:, 2] // tile, bbox[:, 3] // tile
        ntx = tx1 - tx0 + 1
        cnt = ntx * (ty1 - ty0 + 1)
        item = torch.repeat_interleave(torch.arange(m, device=device), cnt)
        first = torch.cumsum(cnt, 0) - cnt
        j = torch.arange(item.numel(), device=device) - first[item]
        tid = view[item] * n_tiles + (ty0[item] + j // ntx[item]) * tiles_x + tx0[item] + j % ntx[item]
        tid, order = torch.sort(tid, stable=True)
        item = item[order]
        tiles, counts = torch.unique_consecutive(tid, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(item.numel(), device=device) - torch.repeat_interleave(starts, counts)
        # Chunks of tiles with similar list lengths (sorted by length) to limit padding and memory.
        by_len = torch.argsort(counts)
        counts_sorted = counts[by_len].tolist()
    n_pairs = int(item.numel())
    tt = tile * tile
    ar = torch.arange(tile, device=device)
    ly, lx = torch.meshgrid(ar, ar, indexing="ij")
    ly, lx = ly.reshape(-1), lx.reshape(-1)

    out_tiles, t_tiles, ids = [], [], []
    i = 0
    n_ne = len(counts_sorted)
    while i < n_ne:
        # Grow the chunk while (tiles * longest list * pixels) fits.
        j_end = i + 1
        while j_end < n_ne and (j_end + 1 - i) * counts_sorted[j_end] * tt <= CHUNK_ELEMS:
            j_end += 1
        sel = by_len[i:j_end]
        n_sel, lmax = sel.numel(), counts_sorted[j_end - 1]
        with torch.no_grad():
            slot = torch.full((n_sel, lmax), -1, dtype=torch.long, device=device)
            pos = torch.full((n_tiles * n_views,), -1, dtype=torch.long, device=device)
            pos[tiles[sel]] = torch.arange(n_sel, device=device)
            pair_sel = torch.isin(tid, tiles[sel])
            slot[pos[tid[pair_sel]], rank[pair_sel]] = item[pair_sel]
            valid = slot >= 0
            g = slot.clamp_min(0)
            t_loc = tiles[sel] % n_tiles
            px = ((t_loc % tiles_x) * tile)[:, None] + lx[None] + 0.5  # (n_sel, tt)
            py = ((t_loc // tiles_x) * tile)[:, None] + ly[None] + 0.5
            px, py = px.to(dtype)[:, None, :], py.to(dtype)[:, None, :]  # (n_sel, 1, tt)
        mu, cn = means2d[g], conics[g]  # (n_sel, L, .)
        a = _alphas(
            mu[..., 0:1], mu[..., 1:2], cn[..., 0:1], cn[..., 1:2], cn[..., 2:3], opac[g][..., None], px, py
        )
        a = a * valid[..., None]
        log1m = torch.log1p(-a)
        with torch.no_grad():
            keep = torch.cumsum(log1m, dim=1) > math.log(T_MIN)
        a = torch.where(keep, a, torch.zeros_like(a))
        log1m = torch.log1p(-a)
        cum = torch.cumsum(log1m, dim=1)
        w = a * torch.exp(cum - log1m)  # alpha_i * T_i (exclusive transmittance)
        out_tiles.append(torch.einsum("slp,slk->spk", w, feats[g]))
        t_tiles.append(torch.exp(cum[:, -1]))
        ids.append(tiles[sel])
        i = j_end

    n_all = n_views * n_tiles
    out = torch.zeros(n_all, tt, k_ch, dtype=dtype, device=device)
    tf = torch.ones(n_all, tt, dtype=dtype, device=device)
    if ids:
        idx = torch.cat(ids)
        out = out.index_copy(0, idx, torch.cat(out_tiles))
        tf = tf.index_copy(0, idx, torch.cat(t_tiles))
    out = out.reshape(n_views, tiles_y, tiles_x, tile, tile, k_ch).permute(0, 1, 3, 2, 4, 5)
    out = out.reshape(n_views, tiles_y * tile, tiles_x * tile, k_ch)[:, :height, :width]
    tf = tf.reshape(n_views, tiles_y, tiles_x, tile, tile).permute(0, 1, 3, 2, 4)
    tf = tf.reshape(n_views, tiles_y * tile, tiles_x * tile)[:, :height, :width]
    if bg is not None:
        out = out + tf[..., None] * bg[:, None, None, :]
    return out, 1.0 - tf, n_pairs


def composite_dense(
    means2d: Tensor,
    conics: Tensor,
    opac: Tensor,
    feats: Tensor,
    view: Tensor,
    n_views: int,
    height: int,
    width: int,
    bg: Tensor | None,
) -> tuple[Tensor, Tensor]:
    """All pixel-Gaussian pairs of every view (O(M H W) memory): the test oracle."""
    device, dtype = feats.device, feats.dtype
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype), torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    px, py = (xs.reshape(-1, 1) + 0.5), (ys.reshape(-1, 1) + 0.5)  # (HW, 1)
    outs, alphas = [], []
    for v in range(n_views):
        sel = torch.nonzero(view == v).reshape(-1)
        if sel.numel() == 0:
            o = torch.zeros(height * width, feats.shape[1], dtype=dtype, device=device) + 0 * feats.sum()
            t_fin = torch.ones(height * width, dtype=dtype, device=device)
        else:
            mu, cn = means2d[sel], conics[sel]
            a = _alphas(mu[:, 0], mu[:, 1], cn[:, 0], cn[:, 1], cn[:, 2], opac[sel], px, py)  # (HW, Mv)
            with torch.no_grad():
                keep = torch.cumprod(1.0 - a, dim=1) > T_MIN
            a = torch.where(keep, a, torch.zeros_like(a))
            t_incl = torch.cumprod(1.0 - a, dim=1)
            t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
            o = (a * t_excl) @ feats[sel]
            t_fin = t_incl[:, -1]
        if bg is not None:
            o = o + t_fin[:, None] * bg[v]
        outs.append(o.reshape(height, width, -1))
        alphas.append((1.0 - t_fin).reshape(height, width))
    return torch.stack(outs), torch.stack(alphas)
