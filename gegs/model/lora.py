"""Low-rank adapters (LoRA, Hu et al. 2021) for the projections of the 3DGS embeddings and the attention.

The paper (Sec. 3.1, Fig. 2) pre-trains the network and then adapts the embedding and attention
projections with LoRA to cut the cost of fitting geometry and color together. Here that is:
``y = x W^T + b + (alpha / r) * x A^T B^T`` with ``A`` (r, in) random and ``B`` (out, r) zero, so an
adapter starts as the identity change; :func:`enable_lora` freezes every base weight of the model and
leaves only the adapters (and nothing else) trainable.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class LoRALinear(nn.Linear):
    """An ``nn.Linear`` with an optional rank-r adapter. Shapes: (..., in) -> (..., out).

    With ``rank == 0`` it is exactly ``nn.Linear`` (same state-dict keys), so a checkpoint trained
    without adapters loads into a model that adds them later.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True, rank: int = 0,
                 alpha: float = 8.0) -> None:
        super().__init__(in_features, out_features, bias=bias)
        self.rank = 0
        self.scale = 0.0
        if rank > 0:
            self.add_adapter(rank, alpha)

    def add_adapter(self, rank: int, alpha: float) -> None:
        """Attach a fresh rank-``rank`` adapter (B = 0: the layer's output is unchanged)."""
        self.rank = int(rank)
        self.scale = float(alpha) / self.rank
        dev, dt = self.weight.device, self.weight.dtype
        self.lora_A = nn.Parameter(torch.empty(self.rank, self.in_features, device=dev, dtype=dt))
        self.lora_B = nn.Parameter(torch.zeros(self.out_features, self.rank, device=dev, dtype=dt))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = super().forward(x)
        if self.rank > 0:
            y = y + self.scale * ((x @ self.lora_A.t()) @ self.lora_B.t())
        return y

    def extra_repr(self) -> str:
        return super().extra_repr() + (f", lora_rank={self.rank}" if self.rank else "")


def lora_layers(model: nn.Module) -> list[LoRALinear]:
    return [m for m in model.modules() if isinstance(m, LoRALinear)]


def enable_lora(model: nn.Module, rank: int, alpha: float = 8.0) -> int:
    """Freeze every parameter of ``model``, add rank-``rank`` adapters to each :class:`LoRALinear`
    (the embedding and attention projections) and return the number of trainable parameters, which
    is exactly ``sum(rank * (in + out))`` over those layers."""
    for p in model.parameters():
        p.requires_grad_(False)
    n = 0
    for layer in lora_layers(model):
        if layer.rank != rank:
            layer.add_adapter(rank, alpha)
        layer.lora_A.requires_grad_(True)
        layer.lora_B.requires_grad_(True)
        n += layer.lora_A.numel() + layer.lora_B.numel()
    return n


def merge_lora(model: nn.Module) -> None:
    """Fold every adapter into its base weight (W += scale * B A) and drop it: same outputs, no
    adapter cost at inference."""
    with torch.no_grad():
        for layer in lora_layers(model):
            if layer.rank > 0:
                layer.weight += layer.scale * (layer.lora_B @ layer.lora_A)
                del layer.lora_A, layer.lora_B
                layer.rank, layer.scale = 0, 0.0
