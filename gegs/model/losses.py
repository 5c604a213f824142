"""Training losses (GeoTransformer's, which the paper trains with): an overlap-aware circle loss on
superpoint features and a negative log-likelihood on the Sinkhorn point assignment.

Ground truth enters only here (and in :mod:`gegs.train`): patch overlaps and point labels are
computed from ``T_gt`` by :func:`patch_overlaps` / :func:`point_labels`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from gegs.geometry.se3 import apply


def _patch_fraction(a: np.ndarray, a_assign: np.ndarray, ka: int, b: np.ndarray, b_assign: np.ndarray, kb: int,
                    radius: float) -> np.ndarray:
    """(ka, kb): fraction of patch i's points (of a) whose nearest point of b within radius is in patch j."""
    d, j = cKDTree(b).query(a, k=1, distance_upper_bound=radius, workers=-1)
    ok = np.isfinite(d)
    counts = np.bincount(a_assign[ok] * kb + b_assign[j[ok]], minlength=ka * kb).reshape(ka, kb)
    size = np.bincount(a_assign, minlength=ka)
    return counts / np.maximum(size, 1)[:, None]


def patch_overlaps(src_xyz: np.ndarray, src_assign: np.ndarray, ks: int, tgt_xyz: np.ndarray,
                   tgt_assign: np.ndarray, kt: int, T: np.ndarray, radius: float) -> np.ndarray:
    """(Ks, Kt) overlap of superpoint patches under ``T`` (src -> tgt): the mean of the fraction of
    patch i's points with their nearest target point (within ``radius``) in patch j, and the same
    from j's side. Points: a dense level, each point's superpoint in ``*_assign``."""
    s = apply(T, np.asarray(src_xyz, dtype=np.float64))
    t = np.asarray(tgt_xyz, dtype=np.float64)
    o = _patch_fraction(s, src_assign, ks, t, tgt_assign, kt, radius)
    o += _patch_fraction(t, tgt_assign, kt, s, src_assign, ks, radius).T
    return (o / 2).astype(np.float32)


def circle_loss(fs: torch.Tensor, ft: torch.Tensor, overlaps: torch.Tensor, *, pos_overlap: float = 0.1,
                pos_margin: float = 0.1, neg_margin: float = 1.4, pos_optimal: float = 0.1,
                neg_optimal: float = 1.4, log_scale: float = 24.0) -> torch.Tensor:
    """Overlap-aware circle loss. fs (Ks, d), ft (Kt, d) unit features; overlaps (Ks, Kt) in [0, 1].
    Positives: overlap > pos_overlap (weighted by sqrt(overlap)); negatives: overlap == 0."""
    dist = torch.sqrt((2.0 - 2.0 * fs @ ft.T).clamp(min=1e-12))
    pos = overlaps > pos_overlap
    neg = overlaps == 0
    rows, cols = pos.any(1), pos.any(0)
    if not rows.any():
        return fs.sum() * 0.0
    with torch.no_grad():
        w_pos = ((dist - pos_optimal).clamp(min=0) * torch.sqrt(overlaps * pos)).masked_fill(~pos, 0)
        w_neg = (neg_optimal - dist).clamp(min=0).masked_fill(~neg, 0)
    lp = log_scale * (dist - pos_margin) * w_pos
    ln = log_scale * (neg_margin - dist) * w_neg
    lp = lp.masked_fill(~pos, -1e5)
    ln = ln.masked_fill(~neg, -1e5)
    row = F.softplus(torch.logsumexp(lp, 1) + torch.logsumexp(ln, 1)) / log_scale
    col = F.softplus(torch.logsumexp(lp, 0) + torch.logsumexp(ln, 0)) / log_scale
    return (row[rows].mean() + col[cols].mean()) / 2


def point_labels(src_pts: torch.Tensor, tgt_pts: torch.Tensor, ps: torch.Tensor, pt: torch.Tensor,
                 T: torch.Tensor, radius: float) -> torch.Tensor:
    """(S, P + 1, Q + 1) 0/1 targets of the Sinkhorn matrix for patch pairs (ps (S, P), pt (S, Q)):
    p and q match when q is p's nearest point in the patch, p is q's, and they lie within ``radius``
    under ``T``; unmatched real points go to the dustbin."""
    a = src_pts[ps.clamp(min=0)] @ T[:3, :3].T + T[:3, 3]
    b = tgt_pts[pt.clamp(min=0)]
    d = torch.cdist(a, b)
    ms, mt = ps >= 0, pt >= 0
    d = d.masked_fill(~(ms[:, :, None] & mt[:, None, :]), float("inf"))
    nq = d.argmin(2)
    np_ = d.argmin(1)
    mutual = np_.gather(1, nq) == torch.arange(d.shape[1], device=d.device)[None]
    close = d.gather(2, nq[..., None])[..., 0] < radius
    m = mutual & close & ms
    S, P, Q = d.shape
    lab = torch.zeros(S, P + 1, Q + 1, device=d.device)
    g, p = m.nonzero(as_tuple=True)
    lab[g, p, nq[g, p]] = 1.0
    lab[:, :P, Q] = (ms & ~m).float()
    col_matched = lab[:, :P, :Q].sum(1) > 0
    lab[:, P, :Q] = (mt & ~col_matched).float()
    return lab


def point_loss(log_assign: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of the labelled entries of the log assignment."""
    n = labels.sum()
    if n == 0:
        return log_assign.sum() * 0.0
    return -(log_assign * labels).sum() / n
