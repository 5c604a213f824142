"""Superpoint matching (dual-normalized scores, top-k) and point matching by learnable log-domain
Sinkhorn inside matched patches (GeoTransformer's coarse-to-fine matching, Sec. 3.1).

Superpoints: with unit features, ``S_ij = exp(-||f_i - f_j||^2)``; the dual normalization
``(S / rowsum) * (S / colsum)`` rewards pairs that are each other's best; each source superpoint keeps
its top-k targets and the best ``max_matches`` overall are kept.

Points: for a matched patch pair, ``scores = <f_p, f_q> / sqrt(d)`` padded with a learnable dustbin
score (points with no counterpart go there), normalized by Sinkhorn iterations in the log domain;
a point match is a mutual argmax whose assignment probability exceeds a threshold.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

NEG = -1e4  # "minus infinity" that stays finite in float32 sums


def superpoint_scores(fs: torch.Tensor, ft: torch.Tensor, vs: torch.Tensor, vt: torch.Tensor) -> torch.Tensor:
    """Dual-normalized matching scores. fs (Ks, d), ft (Kt, d) unit rows; vs (Ks,), vt (Kt,) valid masks
    -> (Ks, Kt) in [0, 1]."""
    S = torch.exp(-(2.0 - 2.0 * fs @ ft.T).clamp(min=0))
    S = S * vs[:, None] * vt[None, :]
    return (S / S.sum(1, keepdim=True).clamp(min=1e-12)) * (S / S.sum(0, keepdim=True).clamp(min=1e-12))


def top_superpoint_matches(scores: torch.Tensor, top_k: int, max_matches: int) -> tuple[torch.Tensor, ...]:
    """(Ks, Kt) -> (src idx, tgt idx, score) of the per-row top-k, best ``max_matches`` overall."""
    k = min(top_k, scores.shape[1])
    val, col = scores.topk(k, dim=1)
    row = torch.arange(scores.shape[0], device=scores.device)[:, None].expand_as(col)
    val, row, col = val.reshape(-1), row.reshape(-1), col.reshape(-1)
    keep = val > 0
    val, row, col = val[keep], row[keep], col[keep]
    order = val.argsort(descending=True)[:max_matches]
    return row[order], col[order], val[order]


def log_sinkhorn(scores: torch.Tensor, ms: torch.Tensor, mt: torch.Tensor, dustbin: torch.Tensor,
                 iterations: int) -> torch.Tensor:
    """Log-domain optimal transport with a dustbin row and column (SuperGlue/GeoTransformer style).

    Args:
        scores (B, P, Q); ms (B, P), mt (B, Q) masks of real points; dustbin: scalar score.
    Returns:
        (B, P + 1, Q + 1) log assignment; padded rows/columns hold about NEG.
    """
    B, P, Q = scores.shape
    Z = torch.cat([scores, dustbin.expand(B, P, 1)], 2)
    Z = torch.cat([Z, dustbin.expand(B, 1, Q + 1)], 1)
    rmask = torch.cat([ms, torch.ones(B, 1, dtype=torch.bool, device=ms.device)], 1)
    cmask = torch.cat([mt, torch.ones(B, 1, dtype=torch.bool, device=mt.device)], 1)
    valid = rmask[:, :, None] & cmask[:, None, :]
    if not torch.is_grad_enabled():
        return _sinkhorn_scaling(Z, valid, rmask, cmask, ms, mt, iterations)
    Z = Z.masked_fill(~valid, NEG)
    m = ms.sum(1).to(scores.dtype).clamp(min=1)  # (B,); an empty patch would make log(0)
    n = mt.sum(1).to(scores.dtype).clamp(min=1)
    norm = -torch.log(m + n)
    log_mu = torch.where(rmask, norm[:, None], torch.full_like(rmask, NEG, dtype=scores.dtype))
    log_mu[:, -1] = torch.log(n) + norm
    log_nu = torch.where(cmask, norm[:, None], torch.full_like(cmask, NEG, dtype=scores.dtype))
    log_nu[:, -1] = torch.log(m) + norm
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(Z + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(Z + u[:, :, None], dim=1)
    return Z + u[:, :, None] + v[:, None, :] - norm[:, None, None]


def _sinkhorn_scaling(Z: torch.Tensor, valid: torch.Tensor, rmask: torch.Tensor, cmask: torch.Tensor,
                      ms: torch.Tensor, mt: torch.Tensor, iterations: int) -> torch.Tensor:
    """:func:`log_sinkhorn` without gradients: the same iterations as matrix scaling in the linear
    domain (float64, each patch pair's kernel shifted by its max), ~4x faster on CPU than 2 x
    ``iterations`` logsumexps; equal to the log-domain result to ~1e-5 in probability (tested).
    Entries whose log-probability is below ~-690 come out as about -690 instead: no match reads them."""
    Zd = Z.double()
    mx = Zd.masked_fill(~valid, -1e300).amax((1, 2), keepdim=True)
    K = torch.where(valid, torch.exp(Zd - mx), torch.zeros((), dtype=Zd.dtype, device=Z.device))
    m = ms.sum(1).double().clamp(min=1)
    n = mt.sum(1).double().clamp(min=1)
    norm = 1.0 / (m + n)
    mu = torch.where(rmask, norm[:, None], torch.zeros((), dtype=Zd.dtype, device=Z.device))
    mu[:, -1] = n * norm
    nu = torch.where(cmask, norm[:, None], torch.zeros((), dtype=Zd.dtype, device=Z.device))
    nu[:, -1] = m * norm
    v = torch.ones_like(nu)
    Kt = K.transpose(1, 2)
    for _ in range(iterations):
        u = mu / (K @ v[..., None])[..., 0].clamp(min=1e-300)
        v = nu / (Kt @ u[..., None])[..., 0].clamp(min=1e-300)
    Pm = K * u[:, :, None] * v[:, None, :] / norm[:, None, None]
    out = torch.log(Pm.clamp(min=1e-300)).to(Z.dtype)
    return out.masked_fill(~valid, NEG)


class PatchAttention(nn.Module):
    """One point-level layer over matched patch pairs: each point attends to the points of its own
    patch (its local context), then to the points of the matched patch (what it could match), each
    with a residual and LayerNorm, then a feed-forward block. (S, P, d), (S, Q, d) with masks (S, P),
    (S, Q) -> the same shapes. GeoTransformer matches points by their backbone features alone; this
    layer lets a point's feature depend on what the candidate patch holds (SuperGlue's idea, at the
    patch level, where it is cheap: S x P x Q)."""

    def __init__(self, dim: int, heads: int = 2) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.n1, self.n2, self.n3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))

    @staticmethod
    def _pad(m: torch.Tensor) -> torch.Tensor:
        """Key padding mask (True = ignore), never a row of only padding (softmax of nothing = NaN)."""
        pad = ~m
        pad[:, 0] &= m.any(1)
        return pad

    def forward(self, a: torch.Tensor, b: torch.Tensor, ma: torch.Tensor, mb: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        pa, pb = self._pad(ma), self._pad(mb)
        a = self.n1(a + self.self_attn(a, a, a, key_padding_mask=pa, need_weights=False)[0])
        b = self.n1(b + self.self_attn(b, b, b, key_padding_mask=pb, need_weights=False)[0])
        a2 = self.n2(a + self.cross_attn(a, b, b, key_padding_mask=pb, need_weights=False)[0])
        b2 = self.n2(b + self.cross_attn(b, a, a, key_padding_mask=pa, need_weights=False)[0])
        return self.n3(a2 + self.ffn(a2)), self.n3(b2 + self.ffn(b2))


class PointMatcher(nn.Module):
    """Learnable-dustbin Sinkhorn over matched patches. Features (Ns, d), (Nt, d); patches (S, P) and
    (S, Q) point indices (-1 padded); optional unit descriptors (Ns, D), (Nt, D) -> (S, P + 1, Q + 1)
    log assignment.

    ``layers`` :class:`PatchAttention` layers run first. With ``prior`` the scores are
    ``<f_p, f_q> / sqrt(d) + w <D_p, D_q>``: a learned multiple w (softplus, starting at 5) of the
    training-free matcher's descriptor cosine, so the network starts from the matches FPFH + color
    already finds and its features learn what those miss (on scenes it never saw, the handcrafted
    term is what carries over)."""

    def __init__(self, iterations: int = 20, dim: int = 64, layers: int = 0, prior: bool = False) -> None:
        super().__init__()
        self.dustbin = nn.Parameter(torch.tensor(1.0))
        self.iterations = iterations
        self.layers = nn.ModuleList(PatchAttention(dim) for _ in range(layers))
        self.prior_w = nn.Parameter(torch.tensor(5.0)) if prior else None

    def forward(self, fs: torch.Tensor, ft: torch.Tensor, ps: torch.Tensor, pt: torch.Tensor,
                ds: torch.Tensor | None = None, dt: torch.Tensor | None = None) -> torch.Tensor:
        ms, mt = ps >= 0, pt >= 0
        a, b = fs[ps.clamp(min=0)], ft[pt.clamp(min=0)]  # (S, P, d), (S, Q, d)
        for layer in self.layers:
            a, b = layer(a, b, ms, mt)
        scores = a @ b.transpose(1, 2) / a.shape[-1] ** 0.5
        if self.prior_w is not None and ds is not None and dt is not None:
            prior = ds[ps.clamp(min=0)] @ dt[pt.clamp(min=0)].transpose(1, 2)
            scores = scores + F.softplus(self.prior_w) * prior
        return log_sinkhorn(scores, ms, mt, self.dustbin, self.iterations)


def extract_point_matches(log_assign: torch.Tensor, ps: torch.Tensor, pt: torch.Tensor, threshold: float
                          ) -> tuple[torch.Tensor, ...]:
    """Mutual argmax point matches over real points. -> (group, src point, tgt point, probability)."""
    la = log_assign[:, :-1, :-1]
    valid = (ps >= 0)[:, :, None] & (pt >= 0)[:, None, :]
    la = la.masked_fill(~valid, NEG)
    best_q = la.argmax(2)  # (S, P)
    best_p = la.argmax(1)  # (S, Q)
    mutual = best_p.gather(1, best_q) == torch.arange(la.shape[1], device=la.device)[None]
    prob = la.gather(2, best_q[..., None])[..., 0].exp()
    ok = mutual & (ps >= 0) & (prob > threshold)
    g, p = ok.nonzero(as_tuple=True)
    q = best_q[g, p]
    return g, ps[g, p], pt[g, q], prob[g, p]


def descriptor_point_matches(ds: torch.Tensor, dt: torch.Tensor, ps: torch.Tensor, pt: torch.Tensor
                             ) -> tuple[torch.Tensor, ...]:
    """Mutual nearest neighbours of unit descriptors ds (Ns, D), dt (Nt, D) inside each patch pair ps (S, P),
    pt (S, Q) (-1 padded): the training-free matcher's point level
    (:func:`gegs.registration.matching.match_superpoints`). -> (group, src point, tgt point, cosine
    clipped to [0, 1])."""
    ms, mt = ps >= 0, pt >= 0
    # float64: a float32 product's rounding depends on the thread count (the pose moved by ~1e-10 between
    # 1 and 2 torch threads), and these scores weigh the estimator
    s = ds[ps.clamp(min=0)].double() @ dt[pt.clamp(min=0)].double().transpose(1, 2)  # (S, P, Q)
    s = s.masked_fill(~(ms[:, :, None] & mt[:, None, :]), -2.0)
    best_q = s.argmax(2)
    best_p = s.argmax(1)
    mutual = best_p.gather(1, best_q) == torch.arange(s.shape[1], device=s.device)[None]
    ok = mutual & ms & mt.gather(1, best_q)
    g, p = ok.nonzero(as_tuple=True)
    q = best_q[g, p]
    return g, ps[g, p], pt[g, q], s[g, p, q].clamp(0, 1).float()
