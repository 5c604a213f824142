"""The GeGS-PCR network (paper Sec. 3.1, Fig. 2, coarse half), assembled from single-purpose modules:

    backbone (lite: FPFH + color encoder eq. 2-3 | kpconv: KPConv-FPN)   points -> F_enh, superpoints -> F^L
    -> 3DGS encoder (eq. 4-5)                                            superpoint Gaussians -> (K, d)
    -> 3DGS embeddings (eq. 19, 22-24) + self/cross attention (eq. 20-21, LoRA on the projections)
    -> unit superpoint features (superpoint matching) and point features (Sinkhorn point matching)

``forward`` needs no ground truth. :func:`build_model` is the one place a ``ModelConfig`` is
unpacked into plain arguments.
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
    extract_point_matches,
    superpoint_scores,
    top_superpoint_matches,
)


@dataclass
class NetworkOutput:
    """sp_src (Ks, d), sp_tgt (Kt, d): unit superpoint features; pt_src (Ns, p), pt_tgt (Nt, p): point
    features; attention: top-k maps per layer (only when requested)."""

    sp_src: torch.Tensor
    sp_tgt: torch.Tensor
    pt_src: torch.Tensor
    pt_tgt: torch.Tensor
    attention: list[AttentionMap] = field(default_factory=list)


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
    def __init__(self, *, backbone: str = "lite", dim: int = 128, point_dim: int = 64, color_dim: int = 32,
                 heads: int = 4, blocks: tuple[str, ...] = ("self", "cross") * 3, embed_dim: int = 32,
                 sigma_d: float = 0.2, sigma_gs: float = 0.05, sigma_a: float = 15.0, angle_k: int = 3,
                 lambda_g: float = 0.5, geo_bias: str = "log1p_relu", gs_embedding: str = "product",
                 gs_topk: int = 3, gs_encoder: str = "invariant", last_color: str = "raw", lora_rank: int = 0,
                 lora_alpha: float = 8.0, sinkhorn_iterations: int = 20, use_color: bool = True,
                 use_color_encoder: bool = True, use_3dgs: bool = True, use_geo_3dgs: bool = True,
                 kpconv_voxel: float = 0.025) -> None:
        super().__init__()
        self.backbone_kind = backbone
        if backbone == "kpconv":
            from gegs.model.kpconv import KPConvFPN

            self.backbone = KPConvFPN(in_dim=1, point_dim=point_dim, superpoint_dim=dim, voxel=kpconv_voxel)
            pt_in, sp_in = point_dim, dim + 3
        else:
            self.backbone = LiteBackbone(point_dim, color_dim, dim, use_color=use_color,
                                         use_color_encoder=use_color_encoder, last_color=last_color)
            pt_in, sp_in = self.backbone.point_out, self.backbone.sp_out
        self.use_color = use_color
        self.gs_encoder = GaussianEncoder(sp_in, dim, gs_topk, gs_encoder, enabled=use_3dgs)
        self.embedding = GSEmbedding(embed_dim, sigma_d=sigma_d, sigma_gs=sigma_gs, sigma_a=sigma_a,
                                     angle_k=angle_k, gs_embedding=gs_embedding, use_3dgs=use_3dgs,
                                     use_color=use_color, lora_rank=lora_rank,
                                     lora_alpha=lora_alpha) if use_geo_3dgs else None
        self.transformer = GSTransformer(dim, heads, blocks, embed_dim, use_geo=use_geo_3dgs, lambda_g=lambda_g,
                                         geo_bias=geo_bias, lora_rank=lora_rank, lora_alpha=lora_alpha)
        self.sp_head = nn.Linear(dim, dim)
        self.pt_head = nn.Sequential(mlp(pt_in + dim, point_dim), nn.Linear(point_dim, point_dim))
        self.point_matcher = PointMatcher(sinkhorn_iterations)

    # ------------------------------------------------------------------------------------------
    def _encode(self, s: SideInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """-> point-level features (N, pt_in) and superpoint features (K, dim) before attention."""
        if self.backbone_kind == "kpconv":
            ones = torch.ones(s.pyramid.points[0].shape[0], 1, device=s.sp_xyz.device)
            pt, sp = self.backbone(s.pyramid, ones)
            color = s.sp_color if self.use_color else torch.full_like(s.sp_color, 0.5)
            sp = torch.cat([sp, color], -1)
        else:
            pt, sp = self.backbone(s)
        return pt, self.gs_encoder(sp, s)

    def forward(self, src: SideInputs, tgt: SideInputs, record_top_k: int = 0) -> NetworkOutput:
        pts, fs = self._encode(src)
        ptt, ft = self._encode(tgt)
        es = et = None
        if self.embedding is not None:
            hue = lambda s: s.sp_hue if self.use_color else torch.zeros_like(s.sp_hue)  # noqa: E731
            es = self.embedding(src.sp_xyz, src.sp_cov, hue(src), src.voxel)
            et = self.embedding(tgt.sp_xyz, tgt.sp_cov, hue(tgt), tgt.voxel)
        fs, ft, maps = self.transformer(fs, ft, es, et, record_top_k)
        sp_s, sp_t = F.normalize(self.sp_head(fs), dim=-1), F.normalize(self.sp_head(ft), dim=-1)
        pt_s = self.pt_head(torch.cat([pts, fs[src.assign]], -1))  # coarse-to-fine: each point gets its patch's context
        pt_t = self.pt_head(torch.cat([ptt, ft[tgt.assign]], -1))
        return NetworkOutput(sp_s, sp_t, pt_s, pt_t, maps)

    @torch.no_grad()
    def match(self, out: NetworkOutput, src: SideInputs, tgt: SideInputs, *, top_k: int = 3,
              max_matches: int = 256, threshold: float = 0.05) -> MatchOutput:
        vs, vt = src.mask.any(1), tgt.mask.any(1)
        S = superpoint_scores(out.sp_src, out.sp_tgt, vs.float(), vt.float())
        i, j, sc = top_superpoint_matches(S, top_k, max_matches)
        la = self.point_matcher(out.pt_src, out.pt_tgt, src.patches[i], tgt.patches[j])
        g, a, b, prob = extract_point_matches(la, src.patches[i], tgt.patches[j], threshold)
        score = prob * sc[g] / sc.max().clamp(min=1e-12) if len(sc) else prob
        return MatchOutput(i, j, sc, S, g, a, b, score)


def build_model(mcfg) -> GeGSPCR:
    """A network from a :class:`gegs.config.ModelConfig` (the one place its fields are unpacked)."""
    return GeGSPCR(
        backbone=mcfg.backbone, dim=mcfg.dim, point_dim=mcfg.point_dim, color_dim=mcfg.color_dim,
        heads=mcfg.heads, blocks=tuple(mcfg.blocks), embed_dim=mcfg.embed_dim, sigma_d=mcfg.sigma_d,
        sigma_gs=mcfg.sigma_gs, sigma_a=mcfg.sigma_a, angle_k=mcfg.angle_k, lambda_g=mcfg.lambda_g,
        geo_bias=mcfg.geo_bias, gs_embedding=mcfg.gs_embedding, gs_topk=mcfg.gs_topk, gs_encoder=mcfg.gs_encoder,
        last_color=mcfg.last_color, lora_rank=mcfg.lora_rank, lora_alpha=mcfg.lora_alpha,
        sinkhorn_iterations=mcfg.sinkhorn_iterations, use_color=mcfg.use_color,
        use_color_encoder=mcfg.use_color_encoder, use_3dgs=mcfg.use_3dgs, use_geo_3dgs=mcfg.use_geo_3dgs,
        kpconv_voxel=mcfg.kpconv_voxel,
    )
