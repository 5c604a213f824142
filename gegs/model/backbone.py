"""The CPU-trainable backbone (``backbone='lite'``): per-point FPFH + the color encoder, aggregated
into superpoint features by a small learned patch network.

Why this design: KPConv-FPN (``gegs.model.kpconv``, the paper-faithful option) learns local geometry
from raw points, which takes GPU-days on 3DMatch. FPFH already is a good rotation-invariant local
geometry descriptor that costs ~60 ms per cloud here, so the learned part can spend its parameters
(and this machine's two cores) where the paper's gains come from: the color encoder, the 3DGS encoder
and the attention. Its two levels play the roles of eq. 3's l < L (points: ``F_g (+) alpha F'_C``)
and l = L (superpoints: ``F_g (+) F_c``).

Shapes: ``forward(side) -> (point_enh (N, point_dim + color_dim), sp_feat (K, dim + 3))``.
"""

from __future__ import annotations

import torch
from torch import nn

from gegs.model.color_encoder import ColorEncoder, ColorFusion
from gegs.model.inputs import SideInputs


def mlp(*dims: int, norm_last: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or norm_last:
            layers += [nn.LayerNorm(dims[i + 1]), nn.LeakyReLU(0.1)]
    return nn.Sequential(*layers)


def masked_max(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(K, P, D) with (K, P) mask -> (K, D); rows with no point give 0."""
    x = x.masked_fill(~mask[..., None], float("-inf")).amax(1)
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x))


class LiteBackbone(nn.Module):
    """FPFH (33) -> F_g (point_dim); color -> F'_C (color_dim, eq. 2); fused by eq. 3 (l < L); a
    PointNet over each superpoint's patch (features + distance to the superpoint, both invariant)
    max-pooled to F_g^L (dim); eq. 3 at l = L concatenates the superpoint's color vector."""

    def __init__(self, point_dim: int = 64, color_dim: int = 32, dim: int = 128, *, use_color: bool = True,
                 use_color_encoder: bool = True, last_color: str = "raw") -> None:
        super().__init__()
        self.geo = mlp(33, point_dim, point_dim)
        self.use_color, self.last_color = use_color, last_color
        self.color = ColorEncoder(color_dim) if use_color_encoder else None
        self.fuse = ColorFusion()
        cdim = color_dim if use_color_encoder else 3
        self.point_out = point_dim + cdim
        self.patch = mlp(self.point_out + 1, dim, dim)
        self.sp_out = dim + (color_dim if (last_color == "encoded" and use_color_encoder) else 3)

    def encode_color(self, c: torch.Tensor) -> torch.Tensor:
        return self.color(c) if self.color is not None else c

    def forward(self, s: SideInputs) -> tuple[torch.Tensor, torch.Tensor]:
        color = s.color if self.use_color else torch.full_like(s.color, 0.5)
        sp_color = s.sp_color if self.use_color else torch.full_like(s.sp_color, 0.5)
        f = self.fuse(self.geo(s.fpfh), self.encode_color(color))  # eq. 3, l < L
        idx = s.patches.clamp(min=0)
        rel = (s.points[idx] - s.sp_xyz[:, None]).norm(dim=-1, keepdim=True) / s.voxel  # (K, P, 1)
        h = self.patch(torch.cat([f[idx], rel], -1))  # (K, P, dim)
        sp = masked_max(h, s.mask)
        last = self.encode_color(sp_color) if self.last_color == "encoded" and self.color is not None else sp_color
        return f, torch.cat([sp, last], -1)  # eq. 3, l = L: plain concatenation
