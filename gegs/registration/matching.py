"""Superpoint correspondences and point correspondences inside matched patches.

Training-free version of the paper's coarse matching (Sec. 3.1): superpoint descriptors are the
mean of the FPFH+color descriptors of the points in their patch; superpoints are matched by a
dual-softmax over cosine similarities (top-k per source superpoint); point correspondences are then
mutual nearest neighbours in descriptor space *inside* each matched patch pair, as GeoTransformer's
fine matching does. The learned matcher produces the same :class:`Matches`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from gegs.geometry.features import DescribedCloud
from gegs.geometry.neighbors import mutual_pairs
from gegs.geometry.subsample import partition


@dataclass
class Matches:
    """Correspondences between two clouds (indices into their descriptor-level points).

    Attributes:
        sp_src, sp_tgt (S,): matched superpoint indices; sp_scores (S,).
        src_idx, tgt_idx (C,): point correspondences; scores (C,); group (C,) the superpoint match each
            came from.
        src_xyz, tgt_xyz (C, 3): the matched positions, each in its own frame.
        sim_topk_idx, sim_topk (Ks, k): per source superpoint, its most similar target superpoints
            (for the attention view; the learned matcher: its superpoint match scores).
        attention: the learned matcher's layers, ``(layer, kind, side, key_idx (K, k), weights (K, k))``.
    """

    sp_src: np.ndarray
    sp_tgt: np.ndarray
    sp_scores: np.ndarray
    src_idx: np.ndarray
    tgt_idx: np.ndarray
    scores: np.ndarray
    group: np.ndarray
    src_xyz: np.ndarray
    tgt_xyz: np.ndarray
    sim_topk_idx: np.ndarray
    sim_topk: np.ndarray
    attention: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.src_idx)


def _superpoint_descriptors(desc: np.ndarray, patches: np.ndarray, mask: np.ndarray) -> np.ndarray:
    idx = np.where(mask, patches, 0)
    s = (desc[idx] * mask[..., None]).sum(1)
    return s / np.maximum(np.linalg.norm(s, axis=1, keepdims=True), 1e-8)


def _softmax(x: np.ndarray, axis: int) -> np.ndarray:
    x = x - x.max(axis=axis, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=axis, keepdims=True)


def match_superpoints(
    src: DescribedCloud,
    tgt: DescribedCloud,
    src_sp: np.ndarray,
    tgt_sp: np.ndarray,
    *,
    top_k: int = 3,
    max_matches: int = 256,
    temperature: float = 0.1,
    patch_cap: int = 32,
) -> Matches:
    """Match superpoints, then points inside the matched patches (see module docstring).

    Args:
        src, tgt: descriptor-level clouds. src_sp (Ks, 3), tgt_sp (Kt, 3): superpoint positions.
    """
    ps = partition(src.xyz, src_sp, patch_cap)
    pt = partition(tgt.xyz, tgt_sp, patch_cap)
    ds = _superpoint_descriptors(src.desc, ps.patches, ps.mask)
    dt = _superpoint_descriptors(tgt.desc, pt.patches, pt.mask)
    vs, vt = ps.mask.any(1), pt.mask.any(1)
    sim = ds @ dt.T  # (Ks, Kt) cosine
    sim[~vs] = -1.0
    sim[:, ~vt] = -1.0
    dual = _softmax(sim / temperature, 1) * _softmax(sim / temperature, 0)

    k = min(top_k, sim.shape[1])
    cand = np.argpartition(-dual, k - 1, axis=1)[:, :k]  # (Ks, k)
    rows = np.repeat(np.arange(len(sim)), k)
    cols = cand.ravel()
    sc = dual[rows, cols]
    ok = vs[rows] & vt[cols]
    rows, cols, sc = rows[ok], cols[ok], sc[ok]
    order = np.argsort(-sc, kind="stable")[:max_matches]
    sp_src, sp_tgt, sp_scores = rows[order], cols[order], sc[order]

    # point matches inside each matched patch pair: mutual NN in descriptor space
    A = np.where(ps.mask[sp_src], ps.patches[sp_src], 0)  # (S, P)
    B = np.where(pt.mask[sp_tgt], pt.patches[sp_tgt], 0)
    ma, mb = ps.mask[sp_src], pt.mask[sp_tgt]
    s = np.einsum("spd,sqd->spq", src.desc[A], tgt.desc[B])
    s = np.where(ma[:, :, None] & mb[:, None, :], s, -2.0)
    best_b = s.argmax(2)  # (S, P)
    best_a = s.argmax(1)  # (S, Q)
    mutual = np.take_along_axis(best_a, best_b, 1) == np.arange(s.shape[1])[None]
    mutual &= ma & np.take_along_axis(mb, best_b, 1)
    g, p = np.nonzero(mutual)
    q = best_b[g, p]
    src_idx, tgt_idx = A[g, p], B[g, q]
    point_sim = s[g, p, q]
    scores = sp_scores[g] / max(sp_scores.max(), 1e-12) * np.clip(point_sim, 0, 1)

    topk = min(8, sim.shape[1])
    sim_idx = np.argsort(-sim, axis=1)[:, :topk]
    return Matches(
        sp_src=sp_src, sp_tgt=sp_tgt, sp_scores=sp_scores.astype(np.float32),
        src_idx=src_idx, tgt_idx=tgt_idx, scores=scores.astype(np.float32), group=g,
        src_xyz=src.xyz[src_idx], tgt_xyz=tgt.xyz[tgt_idx],
        sim_topk_idx=sim_idx, sim_topk=np.take_along_axis(sim, sim_idx, 1).astype(np.float32),
    )


def mutual_nn_matches(src: DescribedCloud, tgt: DescribedCloud, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global mutual nearest neighbours in descriptor space (Open3D's mutual filter): (i, j, sim).

    Descriptors are unit vectors, so the nearest neighbour is the largest dot product: a chunked
    matrix product is ~10x faster than a KD-tree in 50 dimensions.
    """
    a, b = src.desc, tgt.desc

    def argmax_rows(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.empty(len(x), np.int64)
        for s0 in range(0, len(x), chunk):
            out[s0:s0 + chunk] = (x[s0:s0 + chunk] @ y.T).argmax(1)
        return out

    i_back = argmax_rows(b, a)
    i, j = mutual_pairs(np.arange(len(a)), argmax_rows(a, b), i_back.__getitem__)
    return i, j, np.einsum("nd,nd->n", a[i], b[j])


class Matcher(Protocol):
    """What the pipeline's matching stage is: built once from its config block, then called per pair.
    ``src``, ``tgt``: :class:`gegs.registration.superpoints.SuperpointCloud`; the result carries the
    matched positions (``src_xyz``, ``tgt_xyz``), so no caller needs the matcher's own point level."""

    name: str

    def __call__(self, src, tgt) -> Matches: ...


class FPFHMatcher:
    """``--matcher fpfh``: FPFH + color descriptors at ``cfg.voxel``, aggregated to superpoints."""

    name = "fpfh"

    def __init__(self, cfg) -> None:  # cfg: gegs.config.FPFHMatcherConfig
        self.cfg = cfg

    def __call__(self, src, tgt) -> Matches:
        """src, tgt: :class:`gegs.registration.superpoints.SuperpointCloud` -> matches (:meth:`match`
        also returns the descriptor-level clouds their indices refer to)."""
        return self.match(src, tgt)[0]

    def match(self, src, tgt) -> tuple[Matches, DescribedCloud, DescribedCloud]:
        """Matches and the descriptor-level clouds the match indices refer to."""
        from gegs.geometry.features import compute_descriptors

        c = self.cfg
        use_color = src.has_color and tgt.has_color
        kw = dict(voxel=c.voxel, normal_radius=c.normal_radius, feature_radius=c.feature_radius,
                  color_bins=c.color_bins if use_color else 0, color_weight=c.color_weight)
        ds = compute_descriptors(src.xyz, src.rgb if use_color else None, **kw)
        dt = compute_descriptors(tgt.xyz, tgt.rgb if use_color else None, **kw)
        m = match_superpoints(ds, dt, src.superpoints, tgt.superpoints, top_k=c.superpoint_top_k,
                              max_matches=c.max_superpoint_matches, temperature=c.dual_softmax_temperature)
        if c.global_matches:
            m = add_global_matches(m, ds, dt)
        return m, ds, dt


def add_global_matches(m: Matches, src: DescribedCloud, tgt: DescribedCloud) -> Matches:
    """Add the global mutual nearest neighbours (group -1) that the patch matching did not find.

    Averaging descriptors over a patch blurs them; at low overlap the correct superpoint pair can fall
    outside the top-k while individual points still match. Their score is their cosine similarity
    scaled to the patch matches' range.
    """
    i, j, sim = mutual_nn_matches(src, tgt)
    have = set(zip(m.src_idx.tolist(), m.tgt_idx.tolist()))
    new = np.array([(a, b) not in have for a, b in zip(i.tolist(), j.tolist())], dtype=bool)
    i, j, sim = i[new], j[new], sim[new]
    ref = float(np.median(m.scores)) if len(m.scores) else 1.0
    sc = (np.clip(sim, 0, 1) ** 4 * ref).astype(np.float32)
    return Matches(
        sp_src=m.sp_src, sp_tgt=m.sp_tgt, sp_scores=m.sp_scores,
        src_idx=np.concatenate([m.src_idx, i]), tgt_idx=np.concatenate([m.tgt_idx, j]),
        scores=np.concatenate([m.scores, sc]), group=np.concatenate([m.group, -np.ones(len(i), np.int64)]),
        src_xyz=np.concatenate([m.src_xyz, src.xyz[i]]), tgt_xyz=np.concatenate([m.tgt_xyz, tgt.xyz[j]]),
        sim_topk_idx=m.sim_topk_idx, sim_topk=m.sim_topk,
    )
