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
import torch.nn.functional as F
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


def pair_angles(mu: torch.Tensor, dmu: torch.Tensor, k: int) -> torch.Tensor:
    """Eq. 24's angles: for each i, j and each of i's k nearest neighbours n, the angle between
    ``mu_n - mu_i`` and ``mu_j - mu_i`` (atan2 of |cross| and dot). (K, 3), (K, K) -> (K, K, k).
    |a x b| is computed as sqrt(|a|^2 |b|^2 - (a.b)^2): no (K, K, k, 3) cross products."""
    nn_idx = dmu.topk(k + 1, dim=1, largest=False).indices[:, 1:]  # (K, k), self excluded
    v_n = mu[nn_idx] - mu[:, None]  # (K, k, 3)
    v_j = mu[None, :] - mu[:, None]  # (K, K, 3)
    dot = torch.bmm(v_j, v_n.transpose(1, 2))  # (K, K, k)
    n2 = (v_n * v_n).sum(-1)[:, None, :] * (v_j * v_j).sum(-1)[:, :, None]
    return torch.atan2(torch.sqrt((n2 - dot * dot).clamp(min=0)), dot)


def tabulated(proj: nn.Module, grid: torch.Tensor, x_max: float, x: torch.Tensor, max_last: bool = False
              ) -> torch.Tensor:
    """``PE(x) W`` for x >= 0 from a table: ``grid`` is PE at n evenly spaced samples of [0, x_max],
    projected by ``proj`` once per call, linearly interpolated (continuous in x, so a rigid motion's
    float round-off cannot flip a sample; inputs above x_max take the last). With ``max_last`` the last axis of ``x`` is reduced by a max after the lookup (eq. 24's
    max over the k neighbours), one slice at a time.

    Why: PE(x) W is a fixed smooth function of one scalar. On K x K pairs (x k angles) the sin/cos, the
    projection and the max over k were ~80% of the network's CPU time (K = 550: ~0.45 s per cloud);
    one table lookup per pair is ~30x cheaper (measured: K^2 distances 113 -> 4 ms, K^2 x 3 angles with
    the max 310 -> 31 ms). The step x_max / n is below 1/200 of the fastest PE period (2 pi) for the
    ranges used, so the interpolation error is ~1e-4 of PE's amplitude; beyond x_max the exact PE is aliasing
    noise at its high frequencies anyway. ``proj`` is the same LoRALinear the exact path
    (``embedding_table=0``) applies, so LoRA adapts both and gradients reach it through the table."""
    n = grid.shape[0]
    u = (x * ((n - 1) / x_max)).clamp_(0, n - 1)
    i = u.long()
    f = (u - i).unsqueeze(-1)
    if torch.is_grad_enabled():
        # training: interpolate PE, then project. proj is linear, so this is the same function as the
        # table path below, but its backward is a matmul instead of a scatter into the table
        # (embedding_dense_backward took 36% of a training step)
        g = torch.cat([grid[1:] - grid[:-1], torch.zeros_like(grid[:1])])
        t, dt, post = grid, g, proj
    else:
        t = proj(grid)  # (n, e)
        dt = torch.cat([t[1:] - t[:-1], torch.zeros_like(t[:1])])  # slope to the next sample
        post = None

    def look(k=None):
        ik, fk = (i, f) if k is None else (i[..., k], f[..., k, :])
        if post is not None:
            return post(torch.addcmul(F.embedding(ik, t), fk, F.embedding(ik, dt)))
        return F.embedding(ik, t).addcmul_(fk, F.embedding(ik, dt))  # inference: one K x K x e buffer less

    if not max_last:
        return look()
    out = look(0)
    for k in range(1, i.shape[-1]):
        out = torch.maximum(out, look(k), out=out) if post is None else torch.maximum(out, look(k))
    return out


class GSEmbedding(nn.Module):
    """E_GSE of one cloud. Inputs: mu (K, 3), cov (K, 3, 3), hue (K,), voxel (float, m).
    Output: (K, K, e). ``table`` > 0 evaluates each PE(x) W by :func:`tabulated` (the default of
    today's ModelConfig); 0 computes the sinusoids exactly (the weights shipped before issue #20)."""

    # the tables' ranges of x: distances up to 64 sigma_d (12.8 m at 0.2 m), hue x distance up to half
    # of that, the Gaussian term up to 256 (larger values are sin/cos noise at every but the lowest
    # frequencies), angles up to pi / sigma_a
    X_MAX = {"d": 64.0, "hd": 32.0, "gs": 256.0}

    def __init__(self, dim: int = 32, *, sigma_d: float = 0.2, sigma_gs: float = 0.05, sigma_a: float = 15.0,
                 angle_k: int = 3, gs_embedding: str = "product", use_3dgs: bool = True, use_color: bool = True,
                 lora_rank: int = 0, lora_alpha: float = 8.0, table: int = 0) -> None:
        super().__init__()
        self.dim = dim
        self.sigma_d, self.sigma_gs, self.sigma_a = sigma_d, sigma_gs, math.radians(sigma_a)
        self.angle_k = angle_k
        self.gs_embedding = gs_embedding
        self.use_3dgs, self.use_color = use_3dgs, use_color
        lin = lambda: LoRALinear(dim, dim, rank=lora_rank, alpha=lora_alpha)  # noqa: E731
        self.w_d, self.w_hd, self.w_gs, self.w_a = lin(), lin(), lin(), lin()
        self.norm = nn.LayerNorm(dim)
        self.x_max = {**self.X_MAX, "a": math.pi / self.sigma_a}
        self.use_table(table)

    def use_table(self, n: int) -> None:
        """Evaluate PE(x) W from an ``n``-sample table (0: exactly). Not part of the weights (the grids
        are not saved), so a checkpoint trained either way runs either way: the shipped weights, trained
        exactly, give the same superpoint matches with the table (tests/test_train.py) at less cost."""
        self.table = int(n)
        dev = next(self.parameters()).device
        for k, xm in self.x_max.items():
            grid = sinusoidal(torch.linspace(0.0, xm, self.table, device=dev), self.dim) if self.table else None
            self.register_buffer(f"grid_{k}", grid, persistent=False)

    def _pe(self, key: str, x: torch.Tensor, max_last: bool = False) -> torch.Tensor:
        proj = getattr(self, f"w_{key}")
        if self.table:
            return tabulated(proj, getattr(self, f"grid_{key}"), self.x_max[key], x, max_last)
        e = proj(sinusoidal(x, self.dim))
        return e.amax(dim=-2) if max_last else e

    def forward(self, mu: torch.Tensor, cov: torch.Tensor, hue: torch.Tensor, voxel: float) -> torch.Tensor:
        K = mu.shape[0]
        with torch.no_grad():  # the PE inputs are fixed functions of the data
            dmu = torch.cdist(mu, mu)  # (K, K)
            d = dmu / self.sigma_d
            x_hd = hue_difference(hue) * d if self.use_color else None
            x_gs = None
            if self.use_3dgs:
                dS = torch.cdist(cov.reshape(K, 9), cov.reshape(K, 9)) / voxel**2  # ||Sigma_i - Sigma_j||_F
                x_gs = (dS * (dmu / voxel) if self.gs_embedding == "product" else dS + dmu / voxel) / self.sigma_gs
            k = min(self.angle_k, K - 1)
            x_a = pair_angles(mu, dmu, k) / self.sigma_a if k > 0 else None
        # summed in place at inference (no K x K x e temporaries: they were a first run's page faults)
        add = (lambda a, b: a.add_(b)) if not torch.is_grad_enabled() else (lambda a, b: a + b)  # noqa: E731
        e = self._pe("d", d)
        if x_hd is not None:
            e = add(e, self._pe("hd", x_hd))
        if x_gs is not None:
            e = add(e, self._pe("gs", x_gs))
        if x_a is not None:
            e = add(e, self._pe("a", x_a, max_last=True))
        return self.norm(e)
