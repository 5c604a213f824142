"""The GeGS-PCR network (paper Sec. 3.1, Fig. 2, coarse half), assembled from single-purpose modules:

    backbone (lite: FPFH + color encoder eq. 2-3 | kpconv: KPConv-FPN)   points -> F_enh, superpoints -> F^L
    -> 3DGS encoder (eq. 4-5)                                            superpoint Gaussians -> (K, d)
    -> 3DGS embeddings (eq. 19, 22-24) + self/cross attention (eq. 20-21, LoRA on the projections)
    -> unit superpoint features (superpoint matching) and point features (Sinkhorn point matching)

``forward`` needs no ground truth. ``GeGSPCR(mcfg)`` is the one place a ``ModelConfig`` is unpacked
(its defaults are the network's defaults: there are no others); :func:`build_model` is its alias.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from gegs.model.attention import AttentionMap, GSTransformer
from gegs.model.backbone import LiteBackbone, mlp
from gegs.model.embedding import GSEmbedding
from gegs.model.gaussian_encoder import GaussianEncoder
from gegs.model.inputs import SideInputs
from gegs.model.matching import (
    PointMatcher,
    descriptor_point_matches,
    extract_point_matches,
    superpoint_scores,
    top_superpoint_matches,
)


@dataclass
class NetworkOutput:
    """sp_src (Ks, d'), sp_tgt (Kt, d'): unit superpoint features; pt_src (Ns, p), pt_tgt (Nt, p): point
    features; desc_src (Ns, 51), desc_tgt: the training-free descriptors the point matcher's prior reads
    (None without ``descriptor_prior``); attention: top-k maps per layer (only when requested)."""

    sp_src: torch.Tensor
    sp_tgt: torch.Tensor
    pt_src: torch.Tensor
    pt_tgt: torch.Tensor
    attention: list[AttentionMap] = field(default_factory=list)
    desc_src: torch.Tensor | None = None
    desc_tgt: torch.Tensor | None = None


@dataclass
class MatchOutput:
    """Superpoint matches (sp_src, sp_tgt, sp_scores (S,)), the full dual-normalized score matrix
    (Ks, Kt), and point matches (group (C,) into the superpoint matches, src/tgt point indices, scores)."""

    sp_src: torch.Tensor
    sp_tgt: torch.Tensor
    sp_scores: torch.Tensor
    score_matrix: torch.Tensor
    group: torch.Tensor
    src_idx: torch.Tensor
    tgt_idx: torch.Tensor
    scores: torch.Tensor


class GeGSPCR(nn.Module):
    def __init__(self, mcfg) -> None:  # mcfg: gegs.config.ModelConfig
        super().__init__()
        from gegs.model.inputs import color_channels

        m = mcfg
        self.backbone_kind = m.backbone
        if m.backbone == "kpconv":
            from gegs.model.kpconv import KPConvFPN

            self.backbone = KPConvFPN(in_dim=1, point_dim=m.point_dim, superpoint_dim=m.dim, voxel=m.kpconv_voxel)
            pt_in, sp_in = m.point_dim, m.dim + color_channels(m.color_space, m.hue_encoding)
            self.own_geometry = 0
        else:
            self.backbone = LiteBackbone(m.point_dim, m.color_dim, m.dim, use_color=m.use_color,
                                         use_color_encoder=m.use_color_encoder, last_color=m.last_color,
                                         color_in=color_channels(m.color_space, m.hue_encoding),
                                         point_inputs=m.point_inputs, point_geometry=m.point_geometry)
            pt_in, sp_in = self.backbone.point_out, self.backbone.sp_out
            self.own_geometry = self.backbone.geometry_dim if m.point_geometry == "ppf" else 0
        self.use_color = m.use_color
        self.gs_encoder = GaussianEncoder(sp_in, m.dim, m.gs_topk, m.gs_encoder, enabled=m.use_3dgs)
        self.embedding = GSEmbedding(m.embed_dim, sigma_d=m.sigma_d, sigma_gs=m.sigma_gs, sigma_a=m.sigma_a,
                                     angle_k=m.angle_k, gs_embedding=m.gs_embedding, use_3dgs=m.use_3dgs,
                                     use_color=m.use_color, lora_rank=m.lora_rank, lora_alpha=m.lora_alpha,
                                     table=m.embedding_table) if m.use_geo_3dgs else None
        self.transformer = GSTransformer(m.dim, m.heads, tuple(m.blocks), m.embed_dim, use_geo=m.use_geo_3dgs,
                                         lambda_g=m.lambda_g, geo_bias=m.geo_bias, lora_rank=m.lora_rank,
                                         lora_alpha=m.lora_alpha)
        self.sp_head = nn.Linear(m.dim, m.dim)
        # the superpoint prior's weight (softplus, starts at 1: the patch-mean descriptor counts as much as
        # the learned feature); see PointMatcher for the point level's
        self.sp_prior_w = nn.Parameter(torch.tensor(0.5413)) if m.descriptor_prior else None
        self.pt_head = nn.Sequential(mlp(pt_in + m.dim + self.own_geometry, m.point_dim),
                                     nn.Linear(m.point_dim, m.point_dim))
        self.point_matcher = PointMatcher(m.sinkhorn_iterations, m.point_dim, m.patch_attention,
                                          m.descriptor_prior)

    # ------------------------------------------------------------------------------------------
    def _encode(self, s: SideInputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """-> point-level features (N, pt_in), superpoint features (K, dim) before attention, and each
        point's geometry in its patch (N, g) (None when the point head does not read it)."""
        own = None
        if self.backbone_kind == "kpconv":
            ones = torch.ones(s.pyramid.points[0].shape[0], 1, device=s.sp_xyz.device)
            pt, sp = self.backbone(s.pyramid, ones)
            color = s.sp_color if self.use_color else torch.full_like(s.sp_color, 0.5)
            sp = torch.cat([sp, color], -1)
        else:
            pt, sp, own = self.backbone(s)
        return pt, self.gs_encoder(sp, s), (own if self.own_geometry else None)

    def _superpoint_features(self, f: torch.Tensor, s: SideInputs) -> torch.Tensor:
        """Unit superpoint features: the learned head, with ``descriptor_prior`` concatenated with the
        patch-mean training-free descriptor (the training-free matcher's superpoint descriptor) times a
        learned weight, so their cosine is a learned blend of the two."""
        x = F.normalize(self.sp_head(f), dim=-1)
        if self.sp_prior_w is None:
            return x
        m = s.mask[..., None].to(s.desc.dtype)
        d = F.normalize((s.desc[s.patches.clamp(min=0)] * m).sum(1), dim=-1)
        return F.normalize(torch.cat([x, F.softplus(self.sp_prior_w) * d], -1), dim=-1)

    def forward(self, src: SideInputs, tgt: SideInputs, record_top_k: int = 0) -> NetworkOutput:
        pts, fs, gs = self._encode(src)
        ptt, ft, gt = self._encode(tgt)
        es = et = None
        if self.embedding is not None:
            hue = lambda s: s.sp_hue if self.use_color else torch.zeros_like(s.sp_hue)  # noqa: E731
            es = self.embedding(src.sp_xyz, src.sp_cov, hue(src), src.voxel)
            et = self.embedding(tgt.sp_xyz, tgt.sp_cov, hue(tgt), tgt.voxel)
        fs, ft, maps = self.transformer(fs, ft, es, et, record_top_k)
        sp_s, sp_t = self._superpoint_features(fs, src), self._superpoint_features(ft, tgt)
        # coarse-to-fine: each point gets its patch's context (and, with 'ppf', where it sits in the patch)
        pt_s = self.pt_head(torch.cat([pts, fs[src.assign]] + ([gs] if gs is not None else []), -1))
        pt_t = self.pt_head(torch.cat([ptt, ft[tgt.assign]] + ([gt] if gt is not None else []), -1))
        prior = self.point_matcher.prior_w is not None
        return NetworkOutput(sp_s, sp_t, pt_s, pt_t, maps, src.desc if prior else None, tgt.desc if prior else None)

    def match_patches(self, out: NetworkOutput, ps: torch.Tensor, pt: torch.Tensor) -> torch.Tensor:
        """Sinkhorn log assignment (S, P + 1, Q + 1) of the patch pairs ``ps`` (S, P), ``pt`` (S, Q)
        (point indices, -1 padded): the one call training and inference share."""
        return self.point_matcher(out.pt_src, out.pt_tgt, ps, pt, out.desc_src, out.desc_tgt)

    @torch.no_grad()
    def match(self, out: NetworkOutput, src: SideInputs, tgt: SideInputs, *, top_k: int = 3,
              max_matches: int = 256, threshold: float = 0.05, points: str = "sinkhorn") -> MatchOutput:
        """Superpoint matches, then point matches inside them: by the Sinkhorn assignment (``points=
        'sinkhorn'``, probability > ``threshold``) or as mutual nearest neighbours of the training-free
        descriptor (``'descriptor'``: the network chooses the patch pairs, FPFH + color the points), or
        the union of both (``'both'``)."""
        vs, vt = src.mask.any(1), tgt.mask.any(1)
        S = superpoint_scores(out.sp_src, out.sp_tgt, vs.float(), vt.float())
        i, j, sc = top_superpoint_matches(S, top_k, max_matches)
        if points in ("descriptor", "both"):
            g, a, b, prob = descriptor_point_matches(src.desc, tgt.desc, src.patches[i], tgt.patches[j])
        if points in ("sinkhorn", "both"):
            la = self.match_patches(out, src.patches[i], tgt.patches[j])
            g2, a2, b2, p2 = extract_point_matches(la, src.patches[i], tgt.patches[j], threshold)
            if points == "both":
                g, a, b, prob = _union(g, a, b, prob, g2, a2, b2, p2)
            else:
                g, a, b, prob = g2, a2, b2, p2
        score = prob * sc[g] / sc.max().clamp(min=1e-12) if len(sc) else prob
        return MatchOutput(i, j, sc, S, g, a, b, score)


def _union(g, a, b, p, g2, a2, b2, p2):
    """The union of two point-match sets (group, src point, tgt point, score): a match in both is kept
    once, with the larger score (``point_matching='both'``)."""
    g, a, b, p = (torch.cat(v) for v in ((g, g2), (a, a2), (b, b2), (p, p2)))
    if len(g) == 0:
        return g, a, b, p
    key = (g * (int(a.max()) + 1) + a) * (int(b.max()) + 1) + b
    order = torch.argsort(p, descending=True, stable=True)
    _, inv = torch.unique(key[order], return_inverse=True)
    first = torch.full((int(inv.max()) + 1,), len(inv), dtype=torch.long)
    first.scatter_reduce_(0, inv, torch.arange(len(inv)), reduce="amin")  # best-scored copy of each match
    keep = torch.sort(order[first]).values
    return g[keep], a[keep], b[keep], p[keep]


def build_model(mcfg) -> GeGSPCR:
    """A network from a :class:`gegs.config.ModelConfig`."""
    return GeGSPCR(mcfg)
