"""Perceiver-IO query bottleneck: M learnable queries cross-attend the patch tokens -> Z_vision.

DINOv2 at 518 px gives 1369 patch tokens; the stacked cross-attention blocks compress them to M
tokens that keep spatial structure (the paper's Z_vision = XATTN(Q, V)).
"""

from __future__ import annotations

import torch
from torch import nn


class CrossAttentionBlock(nn.Module):
    """Pre-LN cross-attention (queries attend context) then a pre-LN GELU MLP, both residual."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        if dim % n_heads:
            raise ValueError(f"dim {dim} must be divisible by n_heads {n_heads}")
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, n_heads, dropout=dropout, batch_first=True)
        self.norm_mlp = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim))

    def forward(self, queries: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        kv = self.norm_kv(context)
        queries = queries + self.attn(self.norm_q(queries), kv, kv, need_weights=False)[0]
        return queries + self.mlp(self.norm_mlp(queries))


class PerceiverAdapter(nn.Module):
    """``forward(tokens (B, N, in_dim)) -> Z_vision (B, M, dim)``."""

    def __init__(
        self,
        in_dim: int,
        dim: int = 384,
        n_queries: int = 16,
        n_blocks: int = 2,
        n_heads: int = 6,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.in_proj = nn.Linear(in_dim, dim) if in_dim != dim else nn.Identity()
        self.queries = nn.Parameter(torch.randn(n_queries, dim) * 0.02)
        self.blocks = nn.ModuleList([CrossAttentionBlock(dim, n_heads, mlp_ratio, dropout) for _ in range(n_blocks)])
        self.norm = nn.LayerNorm(dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        context = self.in_proj(tokens)
        q = self.queries.unsqueeze(0).expand(tokens.shape[0], -1, -1)
        for block in self.blocks:
            q = block(q, context)
        return self.norm(q)
