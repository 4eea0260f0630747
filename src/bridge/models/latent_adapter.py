"""Latent adapter phi: state tokens Z_state cross-attend Z_vision -> Z_latent (n_tokens x D).

The stacked per-frame state (pose relative to now, orientation relative to start, gripper[, force])
is flattened and linearly projected into ``n_tokens`` D-dim tokens (Z_state); they attend the
vision tokens, Z_latent = XATTN(Z_state, Z_vision).  Paper: 4 x 384, flattened to the 1536-dim
"384x4" conditioning of the U-Net.  Without vision tokens (low-dim mode without a scene) the state
tokens attend themselves.

:class:`LatentRefiner` is the support adapter phi_s in its default reading (Stage 2:
pi_s(phi_s(Z_latent))): it maps the frozen base Z_latent to the support expert's conditioning.
"""

from __future__ import annotations

import torch
from torch import nn

from bridge.models.perceiver import CrossAttentionBlock


class LatentAdapter(nn.Module):
    """``forward(state (B, To, Ds), z_vision (B, M, D) | None) -> Z_latent (B, n_tokens, D)``."""

    def __init__(
        self,
        state_dim: int,
        n_obs_steps: int,
        dim: int = 384,
        n_tokens: int = 4,
        n_blocks: int = 2,
        n_heads: int = 6,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.state_dim, self.n_obs_steps, self.dim, self.n_tokens = state_dim, n_obs_steps, dim, n_tokens
        self.state_proj = nn.Linear(state_dim * n_obs_steps, n_tokens * dim)
        self.token_embed = nn.Parameter(torch.randn(n_tokens, dim) * 0.02)
        self.blocks = nn.ModuleList([CrossAttentionBlock(dim, n_heads, mlp_ratio, dropout) for _ in range(n_blocks)])
        self.norm = nn.LayerNorm(dim)

    @property
    def out_dim(self) -> int:
        return self.n_tokens * self.dim

    def state_tokens(self, state: torch.Tensor) -> torch.Tensor:
        B, To, Ds = state.shape
        if (To, Ds) != (self.n_obs_steps, self.state_dim):
            raise ValueError(f"state has shape (B, {To}, {Ds}); "
                             f"the adapter expects (B, {self.n_obs_steps}, {self.state_dim})")
        return self.state_proj(state.reshape(B, To * Ds)).reshape(B, self.n_tokens, self.dim) + self.token_embed

    def forward(self, state: torch.Tensor, z_vision: torch.Tensor | None = None) -> torch.Tensor:
        z = self.state_tokens(state)
        for block in self.blocks:
            z = block(z, z_vision if z_vision is not None else z)
        return self.norm(z)


class LatentRefiner(nn.Module):
    """phi_s(Z_latent): residual attention blocks over the base latent tokens, ``(B, n, D) -> (B, n, D)``."""

    def __init__(self, dim: int = 384, n_tokens: int = 4, n_blocks: int = 1, n_heads: int = 6,
                 mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.dim, self.n_tokens = dim, n_tokens
        self.token_embed = nn.Parameter(torch.zeros(n_tokens, dim))
        self.blocks = nn.ModuleList([CrossAttentionBlock(dim, n_heads, mlp_ratio, dropout) for _ in range(n_blocks)])
        self.norm = nn.LayerNorm(dim)

    @property
    def out_dim(self) -> int:
        return self.n_tokens * self.dim

    def forward(self, z_latent: torch.Tensor) -> torch.Tensor:
        z = z_latent + self.token_embed
        for block in self.blocks:
            z = block(z, z)
        return self.norm(z)
