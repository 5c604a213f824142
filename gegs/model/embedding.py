"""Pairwise 3DGS structure embeddings inside one cloud (paper appendix A.2, eq. 19 and 22-24).

For the K superpoint Gaussians of one cloud (means mu, covariances Sigma, hue h) every pair (i, j)
gets four embeddings, each a sinusoidal positional encoding PE of a rotation-invariant scalar followed
by a learned projection, summed into ``E_GSE`` (K, K, e):

- distance (eq. 22): ``d_ij = ||mu_i - mu_j|| / sigma_d``, ``E_D = PE(d_ij) W_D``;
- hue x distance (eq. 23): ``E_HD = PE(dH_ij * d_ij) W_HD`` with dH the circular hue difference;
- Gaussian (eq. 19): printed ``PE((dSigma_ij + dSigma_ij) * dmu_ij / sigma_GS) W_GS``. The doubled
  dSigma is read as one term (the factor 2 is absorbed in sigma_GS), with dSigma = ||Sigma_i -
  Sigma_j||_F in units of the superpoint voxel squared so sigma_GS in [0.01, 0.1] is meaningful:
  ``gs_embedding='product'``. ``'sum'`` takes ``(dSigma + dmu) / sigma_GS`` instead;
- angle (eq. 24): for the k nearest neighbours n of i, the angle between ``mu_n - mu_i`` and
  ``mu_j - mu_i`` (atan2 of cross and dot, as printed), ``max_k PE(angle / sigma_a) W_a``
  (GeoTransformer's triplet angle; the printed ``v_i = p_i - p_k`` is the same triangle seen from k).

All four are invariant to a rigid motion of the cloud, so the attention that uses them is too. The
embedding is computed once per cloud and shared by every self-attention block, which projects it to
one bias channel per head (eq. 21): NOTES.md measured the per-block N x N projection as the cost that
dominates training on CPU.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from gegs.model.lora import LoRALinear


def sinusoidal(x: torch.Tensor, dim: int) -> torch.Tensor:
    """PE: (...,) -> (..., dim) with interleaved-by-halves sin/cos at geometric frequencies."""
    half = dim // 2
    freq = torch.exp(torch.arange(half, device=x.device, dtype=x.dtype) * (-math.log(10000.0) / half))
    a = x.unsqueeze(-1) * freq
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


def hue_difference(h: torch.Tensor) -> torch.Tensor:
    """Circular difference of hues in [0, 1): (K,) -> (K, K) in [0, 0.5]."""
    d = (h[:, None] - h[None, :]).abs()
    return torch.minimum(d, 1.0 - d)


class GSEmbedding(nn.Module):
    """E_GSE of one cloud. Inputs: mu (K, 3), cov (K, 3, 3), hue (K,), voxel (float, m).
    Output: (K, K, e)."""

    def __init__(self, dim: int = 32, *, sigma_d: float = 0.2, sigma_gs: float = 0.05, sigma_a: float = 15.0,
                 angle_k: int = 3, gs_embedding: str = "product", use_3dgs: bool = True, use_color: bool = True,
                 lora_rank: int = 0, lora_alpha: float = 8.0) -> None:
        super().__init__()
        self.dim = dim
        self.sigma_d, self.sigma_gs, self.sigma_a = sigma_d, sigma_gs, math.radians(sigma_a)
        self.angle_k = angle_k
        self.gs_embedding = gs_embedding
        self.use_3dgs, self.use_color = use_3dgs, use_color
        lin = lambda: LoRALinear(dim, dim, rank=lora_rank, alpha=lora_alpha)  # noqa: E731
        self.w_d, self.w_hd, self.w_gs, self.w_a = lin(), lin(), lin(), lin()
        self.norm = nn.LayerNorm(dim)

    def forward(self, mu: torch.Tensor, cov: torch.Tensor, hue: torch.Tensor, voxel: float) -> torch.Tensor:
        K = mu.shape[0]
        with torch.no_grad():  # the PE inputs are fixed functions of the data
            dmu = torch.cdist(mu, mu)  # (K, K)
            d = dmu / self.sigma_d
            pe_d = sinusoidal(d, self.dim)
            pe_hd = sinusoidal(hue_difference(hue) * d, self.dim) if self.use_color else None
            pe_gs = None
            if self.use_3dgs:
                dS = torch.linalg.matrix_norm((cov[:, None] - cov[None, :]).reshape(K, K, 3, 3)) / voxel**2
                x = dS * (dmu / voxel) if self.gs_embedding == "product" else dS + dmu / voxel
                pe_gs = sinusoidal(x / self.sigma_gs, self.dim)
            k = min(self.angle_k, K - 1)
            pe_a = None
            if k > 0:
                nn_idx = dmu.topk(k + 1, dim=1, largest=False).indices[:, 1:]  # (K, k), self excluded
                v_n = mu[nn_idx] - mu[:, None]  # (K, k, 3)
                v_j = mu[None, :] - mu[:, None]  # (K, K, 3)
                cross = torch.linalg.vector_norm(torch.cross(v_n[:, None].expand(K, K, k, 3),
                                                             v_j[:, :, None].expand(K, K, k, 3), dim=-1), dim=-1)
                dot = (v_n[:, None] * v_j[:, :, None]).sum(-1)
                pe_a = sinusoidal(torch.atan2(cross, dot) / self.sigma_a, self.dim)  # (K, K, k, e)
        e = self.w_d(pe_d)
        if pe_hd is not None:
            e = e + self.w_hd(pe_hd)
        if pe_gs is not None:
            e = e + self.w_gs(pe_gs)
        if pe_a is not None:
            e = e + self.w_a(pe_a).amax(dim=2)
        return self.norm(e)
