"""3DGS self-attention (paper eq. 20-21) interleaved with cross-attention, as in GeoTransformer.

Eq. 20 as printed: ``Q_i = E_i W_Q, K_j = E_j W_k + E_j W_K, V_j = E_j W_v`` (two key projections of
the same embedding, and no features at all). Reading: queries, keys and values are projections of the
superpoint *features* (the text calls them "the corresponding feature set F"); the 3DGS embedding
enters through eq. 21's bias. Eq. 21: ``softmax(Q K^T / sqrt(d_t) + lambda_g log(1 + E_geo)) V``;
``E_geo`` is a learned projection that can be negative, where ``log(1 + .)`` is undefined, so the
reads it one of three ways (``ModelConfig.geo_bias``):

- ``'query'`` (default since issue #20): GeoTransformer's geometric attention, where the bias depends
  on the query, ``lambda_g * q_i^h . (E_ij W_h) / sqrt(d_h)``: each query weighs the structure around
  it its own way (a scalar per pair cannot say "my neighbour above me matters, the one beside me
  does not"). Computed as ``E_ij . (W_h^T q_i^h)``: the query is projected into the e-dim embedding
  space (e = 16), so the cost is K^2 e per head, the same as the scalar forms, not K^2 d.
- ``'log1p_relu'``: ``lambda_g * log(1 + relu(E_GSE W_h))``, one scalar per pair and head, the
  printed form made defined (the weights before issue #20);
- ``'linear'``: ``lambda_g * E_GSE W_h``.

Cross-attention has no bias: the two clouds have no shared frame. All q/k/v/out projections are
:class:`~gegs.model.lora.LoRALinear`, so LoRA adapts them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from gegs.model.lora import LoRALinear


@dataclass
class AttentionMap:
    """Top-k attention weights (mean over heads) of every query of one layer (for the debugger).

    key_idx, weights: (Kq, k) indices into the key side's superpoints and their weights.
    """

    layer: int
    kind: str  # "self" | "cross"
    side: str  # side of the queries
    key_idx: torch.Tensor
    weights: torch.Tensor


class MultiHeadAttention(nn.Module):
    """(Kq, d) queries over (Kk, d) keys/values, optional (H, Kq, Kk) additive bias -> (Kq, d), (H, Kq, Kk)."""

    def __init__(self, dim: int, heads: int, lora_rank: int = 0, lora_alpha: float = 8.0) -> None:
        super().__init__()
        assert dim % heads == 0, "dim must be divisible by heads"
        self.heads, self.dh = heads, dim // heads
        lin = lambda: LoRALinear(dim, dim, rank=lora_rank, alpha=lora_alpha)  # noqa: E731
        self.q, self.k, self.v, self.o = lin(), lin(), lin(), lin()

    def forward(self, x: torch.Tensor, y: torch.Tensor, bias: torch.Tensor | None = None,
                query_bias=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``query_bias``: a callable (H, Kq, dh) queries -> (H, Kq, Kk) bias (eq. 21's 'query' form)."""
        H, dh = self.heads, self.dh
        q = self.q(x).view(-1, H, dh).transpose(0, 1)  # (H, Kq, dh)
        k = self.k(y).view(-1, H, dh).transpose(0, 1)
        v = self.v(y).view(-1, H, dh).transpose(0, 1)
        logits = q @ k.transpose(1, 2) / dh**0.5
        if bias is not None:
            logits = logits + bias
        if query_bias is not None:
            logits = logits + query_bias(q)
        a = logits.softmax(-1)
        out = (a @ v).transpose(0, 1).reshape(-1, H * dh)
        return self.o(out), a


class AttentionLayer(nn.Module):
    """Attention + residual + LayerNorm, then a feed-forward block + residual + LayerNorm."""

    def __init__(self, dim: int, heads: int, embed_dim: int | None, *, lambda_g: float = 0.5,
                 geo_bias: str = "log1p_relu", lora_rank: int = 0, lora_alpha: float = 8.0) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(dim, heads, lora_rank, lora_alpha)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)
        self.lambda_g, self.geo_bias = lambda_g, geo_bias
        self.bias_proj = self.query_proj = None
        if embed_dim and geo_bias == "query":  # W_h: (H, d_h, e)
            self.query_proj = nn.Parameter(torch.randn(heads, dim // heads, embed_dim) * (dim // heads) ** -0.5)
        elif embed_dim:
            self.bias_proj = LoRALinear(embed_dim, heads, rank=lora_rank, alpha=lora_alpha)

    def bias(self, emb: torch.Tensor | None) -> torch.Tensor | None:
        """(K, K, e) -> (H, K, K), eq. 21's scalar lambda_g * log(1 + E_geo) term (not 'query')."""
        if emb is None or self.bias_proj is None:
            return None
        b = self.bias_proj(emb).permute(2, 0, 1)
        if self.geo_bias == "log1p_relu":
            b = torch.log1p(F.relu(b))
        return self.lambda_g * b

    def query_bias(self, emb: torch.Tensor | None):
        """Eq. 21, 'query' reading: q (H, K, dh) -> lambda_g * E_ij . (W_h^T q_i) / sqrt(dh) (H, K, K)."""
        if emb is None or self.query_proj is None:
            return None
        W, lam = self.query_proj, self.lambda_g

        def f(q: torch.Tensor) -> torch.Tensor:
            qe = torch.einsum("hkd,hde->khe", q, W)  # (K, H, e)
            b = torch.bmm(emb, qe.transpose(1, 2))  # (K, K, e) x (K, e, H) -> (K, K, H)
            return lam * b.permute(2, 0, 1) / q.shape[-1] ** 0.5

        return f

    def forward(self, x: torch.Tensor, y: torch.Tensor, emb: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        h, a = self.attn(x, y, self.bias(emb), self.query_bias(emb))
        x = self.norm1(x + h)
        return self.norm2(x + self.ffn(x)), a


class GSTransformer(nn.Module):
    """The interleaved stack: for each entry of ``blocks``, 'self' updates each cloud from itself (with
    its 3DGS embedding bias), 'cross' updates each from the other (both from the pre-layer features).
    Weights are shared by the two clouds. (Ks, d), (Kt, d) -> (Ks, d), (Kt, d)."""

    def __init__(self, dim: int, heads: int, blocks: tuple[str, ...], embed_dim: int, *, use_geo: bool = True,
                 lambda_g: float = 0.5, geo_bias: str = "log1p_relu", lora_rank: int = 0,
                 lora_alpha: float = 8.0) -> None:
        super().__init__()
        self.blocks = tuple(blocks)
        self.layers = nn.ModuleList(
            AttentionLayer(dim, heads, embed_dim if (b == "self" and use_geo) else None, lambda_g=lambda_g,
                           geo_bias=geo_bias, lora_rank=lora_rank, lora_alpha=lora_alpha)
            for b in self.blocks)

    def forward(self, fs: torch.Tensor, ft: torch.Tensor, es: torch.Tensor | None, et: torch.Tensor | None,
                record_top_k: int = 0) -> tuple[torch.Tensor, torch.Tensor, list[AttentionMap]]:
        maps: list[AttentionMap] = []
        for li, (kind, layer) in enumerate(zip(self.blocks, self.layers)):
            if kind == "self":
                ns, a_s = layer(fs, fs, es)
                nt, a_t = layer(ft, ft, et)
            else:
                ns, a_s = layer(fs, ft)
                nt, a_t = layer(ft, fs)
            if record_top_k:
                for side, a in (("src", a_s), ("tgt", a_t)):
                    w = a.detach().mean(0)
                    k = min(record_top_k, w.shape[1])
                    top = w.topk(k, dim=1)
                    maps.append(AttentionMap(li, kind, side, top.indices, top.values))
            fs, ft = ns, nt
        return fs, ft, maps
