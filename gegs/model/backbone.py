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


def superpoint_normals(cov: torch.Tensor) -> torch.Tensor:
    """The eq. 4 Gaussians' normals: the eigenvector of the smallest eigenvalue, scaled by how well it
    is defined, ``1 - lambda_1 / lambda_2`` (a flat Gaussian: ~1; a line or a ball, where that
    eigenvector is any direction of a plane or of space and a rigid motion's round-off would pick
    another: ~0). (K, 3, 3) -> (K, 3), sign arbitrary (read only through |cos|)."""
    ev, vec = torch.linalg.eigh(cov)
    c = 1.0 - ev[..., 0].clamp(min=0) / ev[..., 1].clamp(min=1e-12)
    return vec[..., 0] * c.clamp(0.0, 1.0)[..., None]


def point_pair_features(p: torch.Tensor, n_p: torch.Tensor, mu: torch.Tensor, n_mu: torch.Tensor,
                        voxel: float) -> torch.Tensor:
    """Point-pair features (Drost et al.; the geometric part of PPF-FoldNet's input) of points against
    their superpoint's Gaussian: ``(|d| / voxel, |n_p . u|, |n_mu . u|, |n_p . n_mu|)`` with ``d = p -
    mu``, ``u = d / |d|`` (``n_mu`` may be shorter than unit: :func:`superpoint_normals`). Invariant to
    any rigid motion of the cloud and to the normals' signs (which a single scan cannot fix). Shapes:
    (..., 3) each -> (..., 4)."""
    d = p - mu
    r = d.norm(dim=-1, keepdim=True)
    u = d / r.clamp(min=1e-9)
    dot = lambda a, b: (a * b).sum(-1, keepdim=True).abs()  # noqa: E731
    return torch.cat([r / voxel, dot(n_p, u), dot(n_mu, u), dot(n_p, n_mu)], -1)


class LiteBackbone(nn.Module):
    """Point descriptors -> F_g (point_dim); color -> F'_C (color_dim, eq. 2); fused by eq. 3 (l < L); a
    PointNet over each superpoint's patch (features + the point's local geometry in the patch, both
    invariant) max-pooled to F_g^L (dim); eq. 3 at l = L concatenates the superpoint's color vector.

    Point descriptors (``point_inputs``): FPFH (33) and the neighbourhood HSV histograms (18) that the
    training-free matcher uses, or FPFH alone. Local geometry (``point_geometry``): the point-pair
    features against the superpoint's Gaussian (:func:`point_pair_features`, 4) or the distance alone.
    ``forward`` also returns each point's own local geometry (N, g) for the point head."""

    def __init__(self, point_dim: int = 64, color_dim: int = 32, dim: int = 128, *, use_color: bool = True,
                 use_color_encoder: bool = True, last_color: str = "raw", color_in: int = 3,
                 point_inputs: str = "fpfh", point_geometry: str = "radial") -> None:
        super().__init__()
        self.point_inputs, self.point_geometry = point_inputs, point_geometry
        self.geo = mlp(33 + (18 if point_inputs == "fpfh_hist" else 0), point_dim, point_dim)
        self.use_color, self.last_color = use_color, last_color
        self.color = ColorEncoder(color_dim, in_dim=color_in) if use_color_encoder else None
        self.fuse = ColorFusion()
        cdim = color_dim if use_color_encoder else color_in
        self.point_out = point_dim + cdim
        self.geometry_dim = 4 if point_geometry == "ppf" else 1
        self.patch = mlp(self.point_out + self.geometry_dim, dim, dim)
        self.sp_out = dim + (color_dim if (last_color == "encoded" and use_color_encoder) else color_in)

    def encode_color(self, c: torch.Tensor) -> torch.Tensor:
        return self.color(c) if self.color is not None else c

    def local_geometry(self, s: SideInputs, idx: torch.Tensor, sp: torch.Tensor,
                       n_mu: torch.Tensor | None = None) -> torch.Tensor:
        """Geometry of points ``idx`` (any shape) relative to superpoints ``sp`` (same shape); ``n_mu``:
        :func:`superpoint_normals` of ``s`` when the caller has them."""
        if self.point_geometry == "ppf":
            n_mu = superpoint_normals(s.sp_cov) if n_mu is None else n_mu
            return point_pair_features(s.points[idx], s.normals[idx], s.sp_xyz[sp], n_mu[sp], s.voxel)
        return (s.points[idx] - s.sp_xyz[sp]).norm(dim=-1, keepdim=True) / s.voxel

    def forward(self, s: SideInputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        color = s.color if self.use_color else torch.full_like(s.color, 0.5)
        sp_color = s.sp_color if self.use_color else torch.full_like(s.sp_color, 0.5)
        desc = s.fpfh if self.point_inputs == "fpfh" else torch.cat([s.fpfh, s.chist if self.use_color
                                                                     else torch.zeros_like(s.chist)], -1)
        f = self.fuse(self.geo(desc), self.encode_color(color))  # eq. 3, l < L
        idx = s.patches.clamp(min=0)
        K, P = idx.shape
        with torch.no_grad():
            n_mu = superpoint_normals(s.sp_cov) if self.point_geometry == "ppf" else None
            rel = self.local_geometry(s, idx, torch.arange(K, device=idx.device)[:, None].expand(K, P), n_mu)
            own = self.local_geometry(s, torch.arange(len(s.points), device=idx.device), s.assign, n_mu)
        h = self.patch(torch.cat([f[idx], rel], -1))  # (K, P, dim)
        sp = masked_max(h, s.mask)
        last = self.encode_color(sp_color) if self.last_color == "encoded" and self.color is not None else sp_color
        return f, torch.cat([sp, last], -1), own  # eq. 3, l = L: plain concatenation
