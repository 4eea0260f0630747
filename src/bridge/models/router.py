"""Router G_psi: the appendix's residual MLP adapter plus a support-probability head.

Adapter: linear projection of the conditioning features to ``dim``, then
h + MLP(LayerNorm(h)) with a two-layer GELU MLP (hidden = d_cond = 384) whose last layer is
zero-initialised, so at initialisation the adapter is the projection itself (an identity-style
residual that learns deviations from the pretrained conditioning).  Head: one logit per action step
t..t+H (default, the paper's g_{t:t+H}) or one per chunk, broadcast over H.
"""

from __future__ import annotations

import torch
from torch import nn


class ResidualMLPAdapter(nn.Module):
    """``x (B, in_dim) -> h (B, dim)`` with h = P x + MLP(LN(P x)); MLP's last layer starts at zero."""

    def __init__(self, in_dim: int, dim: int = 384, hidden: int = 384):
        super().__init__()
        self.proj = nn.Linear(in_dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.proj(x)
        return h + self.mlp(self.norm(h))


class Router(nn.Module):
    """``forward(z (B, in_dim)) -> logits (B, horizon)``; :meth:`probs` applies the sigmoid."""

    def __init__(self, in_dim: int, horizon: int = 24, dim: int = 384, hidden: int = 384, per_step: bool = True):
        super().__init__()
        self.in_dim, self.horizon, self.per_step = in_dim, horizon, per_step
        self.adapter = ResidualMLPAdapter(in_dim, dim, hidden)
        self.head = nn.Linear(dim, horizon if per_step else 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if z.dim() > 2:
            z = z.flatten(1)
        if z.shape[-1] != self.in_dim:
            raise ValueError(f"router expects features of size {self.in_dim}, got {z.shape[-1]}")
        logits = self.head(self.adapter(z))
        return logits if self.per_step else logits.expand(-1, self.horizon)

    def probs(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self(z))
