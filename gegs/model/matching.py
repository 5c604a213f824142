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


class PointMatcher(nn.Module):
    """Learnable-dustbin Sinkhorn over matched patches. Features (Ns, d), (Nt, d); patches (S, P) and
    (S, Q) point indices (-1 padded) -> (S, P + 1, Q + 1) log assignment."""

    def __init__(self, iterations: int = 20) -> None:
        super().__init__()
        self.dustbin = nn.Parameter(torch.tensor(1.0))
        self.iterations = iterations

    def forward(self, fs: torch.Tensor, ft: torch.Tensor, ps: torch.Tensor, pt: torch.Tensor) -> torch.Tensor:
        ms, mt = ps >= 0, pt >= 0
        a, b = fs[ps.clamp(min=0)], ft[pt.clamp(min=0)]  # (S, P, d), (S, Q, d)
        scores = a @ b.transpose(1, 2) / a.shape[-1] ** 0.5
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
