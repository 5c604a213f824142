"""The 3DGS encoder (paper eq. 5): per-superpoint Gaussian parameters fused with F_enh, then top-k
fusion over neighbouring Gaussians.

Eq. 5 as printed: ``F_3DGS^i = Top_k(Concat[mu_i, vec(Sigma_i), alpha_i, F_enh^i])``. Raw ``mu`` and
``vec(Sigma)`` change with the clouds' (unknown) poses, which would make superpoint matching depend
on where each scan happens to sit. Default reading (``gs_encoder='invariant'``): the Gaussian enters
through rotation-invariant quantities, its log eigenvalues (in superpoint-voxel units) and opacity,
and ``Top_k`` is a message from each Gaussian's k nearest Gaussians (k in [2, 5]) carrying their
features, the distance between the means and ``||Sigma_i - Sigma_j||_F``, max-pooled. ``'raw'``
concatenates ``mu`` (centred on the cloud's mean) and ``vec(Sigma)`` as printed.

Shapes: ``forward(sp_feat (K, Din), side) -> (K, dim)``.
"""

from __future__ import annotations

import torch
from torch import nn

from gegs.model.backbone import mlp
from gegs.model.inputs import SideInputs


def gaussian_invariants(s: SideInputs) -> torch.Tensor:
    """(K, 4): log eigenvalues of Sigma in voxel^2 units (ascending) and the opacity."""
    ev = torch.linalg.eigvalsh(s.sp_cov).clamp(min=1e-12)
    return torch.cat([torch.log(ev / s.voxel**2) / 4.0, s.sp_opacity[:, None]], -1)


class GaussianEncoder(nn.Module):
    def __init__(self, in_dim: int, dim: int = 128, top_k: int = 3, mode: str = "invariant",
                 enabled: bool = True) -> None:
        super().__init__()
        self.enabled, self.mode, self.top_k = enabled, mode, top_k
        g_dim = (4 if mode == "invariant" else 3 + 9 + 1) if enabled else 0
        self.inp = mlp(in_dim + g_dim, dim, dim)
        if enabled:
            self.msg = mlp(dim + 2, dim, dim)
            self.out = nn.Sequential(nn.Linear(2 * dim, dim), nn.LayerNorm(dim))

    def forward(self, feat: torch.Tensor, s: SideInputs) -> torch.Tensor:
        if not self.enabled:
            return self.inp(feat)
        if self.mode == "invariant":
            g = gaussian_invariants(s)
        else:
            mu = (s.sp_xyz - s.sp_xyz.mean(0)) / s.voxel
            g = torch.cat([mu, s.sp_cov.reshape(-1, 9) / s.voxel**2, s.sp_opacity[:, None]], -1)
        h = self.inp(torch.cat([feat, g], -1))  # (K, dim)
        K = h.shape[0]
        k = min(self.top_k, K - 1)
        if k < 1:
            return h
        with torch.no_grad():
            d = torch.cdist(s.sp_xyz, s.sp_xyz)
            nn_idx = d.topk(k + 1, dim=1, largest=False).indices[:, 1:]  # (K, k)
            dmu = d.gather(1, nn_idx) / s.voxel
            dS = torch.linalg.matrix_norm(s.sp_cov[:, None] - s.sp_cov[nn_idx]) / s.voxel**2
        m = self.msg(torch.cat([h[nn_idx], dmu[..., None], dS[..., None]], -1)).amax(1)  # top-k fusion
        return self.out(torch.cat([h, m], -1)) + h
