"""The color encoder (paper eq. 2) and the geometry-color fusion (eq. 3).

Eq. 2: ``F'_C = delta(LN(W3 delta(LN(W2 delta(LN(W1 F_c))))))``: three linear layers, each followed by
layer normalization and an activation; the last activation is a sigmoid so the color features are
bounded in [0, 1] (the text: "bounded in the [0, 1] range through a sigmoid"). Inner activations are
LeakyReLU (the paper does not name them).

Eq. 3: ``F_enh = F_g (+) alpha * F'_C`` at levels l < L and ``F_g (+) F_c`` at the last level, with
``(+)`` channel concatenation and ``alpha = sigmoid(omega)`` a learned scalar.
"""

from __future__ import annotations

import torch
from torch import nn


class ColorEncoder(nn.Module):
    """Eq. 2. (N, 3) color vectors (HSV/LAB/RGB scaled to about [0, 1]) -> (N, out_dim) in [0, 1]."""

    def __init__(self, out_dim: int = 32, hidden: int = 32, in_dim: int = 3) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.LeakyReLU(0.1),
            nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.LeakyReLU(0.1),
            nn.Linear(hidden, out_dim), nn.LayerNorm(out_dim), nn.Sigmoid(),
        )

    def forward(self, color: torch.Tensor) -> torch.Tensor:
        return self.net(color)


class ColorFusion(nn.Module):
    """Eq. 3 at a level l < L: ``cat(F_g, sigmoid(omega) * F'_C)``. (N, Dg), (N, Dc) -> (N, Dg + Dc)."""

    def __init__(self, omega_init: float = 0.0) -> None:
        super().__init__()
        self.omega = nn.Parameter(torch.tensor(float(omega_init)))

    @property
    def alpha(self) -> torch.Tensor:
        return torch.sigmoid(self.omega)

    def forward(self, geo: torch.Tensor, color: torch.Tensor) -> torch.Tensor:
        return torch.cat([geo, self.alpha * color], dim=-1)
