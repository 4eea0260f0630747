"""The shared observation encoder of a BRIDGE policy: observations -> Z_vision (B, M, D).

rgb mode: DINOv2 patch tokens (or CLS) -> Perceiver-IO queries.  lowdim mode: the scene-state
tokeniser stands in for the patch tokens and its tokens are Z_vision directly (a handful of tokens
need no bottleneck); with ``scene_dim == 0`` there is no Z_vision and the latent adapter's state
tokens attend themselves.  One instance is shared by all experts and runs once per control step.
"""

from __future__ import annotations

import torch
from torch import nn

from bridge.errors import DataError
from bridge.models import DinoV2Encoder, PerceiverAdapter, SceneTokenizer
from bridge.policy.config import PolicyConfig


class ObservationEncoder(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        enc = cfg.encoder
        self.mode = cfg.mode
        self.vision: DinoV2Encoder | None = None
        self.perceiver: PerceiverAdapter | None = None
        self.scene: SceneTokenizer | None = None
        if cfg.mode == "rgb":
            self.vision = DinoV2Encoder(enc.weights, enc.image_size, enc.cls_only, enc.freeze, enc.dino_overrides)
            self.perceiver = PerceiverAdapter(self.vision.out_dim, enc.dim, enc.n_queries, enc.perceiver_blocks, enc.n_heads, enc.mlp_ratio)
        elif enc.scene_dim > 0:
            self.scene = SceneTokenizer(enc.scene_dim, cfg.state_horizon, enc.dim, enc.scene_tokens_per_frame)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """Z_vision (B, M, D), or None in low-dim mode without scene tokens."""
        if self.vision is not None:
            if "image" not in batch:
                raise DataError("rgb policy: the batch has no 'image' key (record camera0_rgb or use a lowdim policy)")
            return self.perceiver(self.vision(batch["image"]))
        if self.scene is not None:
            if "scene" not in batch:
                raise DataError("lowdim policy with scene tokens: the batch has no 'scene' key (the data needs scene_state)")
            return self.scene(batch["scene"])
        return None
