"""Observation tokenisers that produce the tokens Z_vision is computed from.

:class:`DinoV2Encoder` wraps ``transformers``' ``Dinov2Model`` (ViT-S/14 by default): it runs on
this CPU torch without torchvision (which ``timm`` needs) and on GPUs, and loads the official
weights from a hub id (``facebook/dinov2-small``) or a local folder.  It returns all patch tokens
(the paper's choice) or only the CLS token (the appendix ablation).

:class:`SceneTokenizer` is the low-dim stand-in used by the sim benchmark when there are no images:
it turns ``scene_state`` (To, Ds) into tokens with a per-frame linear map and a learned positional
embedding, playing the role of the patch tokens.
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import nn

from bridge.errors import ConfigError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class DinoV2Encoder(nn.Module):
    """``forward(images (B, [Ti,] 3, h, w) in [0, 1]) -> tokens (B, Ti * N, D)``.

    ``weights``: a hub id or local directory to load with ``from_pretrained``, or None for random
    initialisation from ``config_overrides`` (tests, offline use).  Images are resized to
    ``image_size`` (518 in the paper: 37 x 37 = 1369 patches for /14) and ImageNet-normalised here,
    so callers pass raw [0, 1] images.
    """

    def __init__(
        self,
        weights: str | None = "facebook/dinov2-small",
        image_size: int = 518,
        cls_only: bool = False,
        freeze: bool = True,
        config_overrides: dict | None = None,
    ):
        super().__init__()
        from transformers import Dinov2Config, Dinov2Model

        if weights:
            local = os.path.isdir(weights)
            try:
                self.backbone = Dinov2Model.from_pretrained(weights, local_files_only=local)
            except Exception as exc:  # network, missing files, wrong format: one clear line
                where = "local folder" if local else "hub id"
                first_line = str(exc).splitlines()[0] if str(exc) else ""
                raise ConfigError(f"cannot load DINOv2 weights from {where} {weights!r}: "
                                  f"{type(exc).__name__}: {first_line}") from exc
        else:
            cfg = Dinov2Config(**(config_overrides or {}))
            cfg.image_size = image_size
            self.backbone = Dinov2Model(cfg)
        self.image_size = image_size
        self.cls_only = cls_only
        self.frozen = freeze
        self.patch_size = self.backbone.config.patch_size
        self.out_dim = self.backbone.config.hidden_size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if freeze:
            self.backbone.requires_grad_(False)

    def n_tokens(self, n_images: int = 1) -> int:
        per = 1 if self.cls_only else (self.image_size // self.patch_size) ** 2
        return per * n_images

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.backbone.eval()  # a frozen backbone keeps eval behaviour (no dropout)
        return self

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dim() == 4:
            images = images.unsqueeze(1)
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, [Ti,] 3, h, w), got {tuple(images.shape)}")
        B, Ti = images.shape[:2]
        x = images.reshape(B * Ti, *images.shape[2:]).to(self.mean.dtype)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False,
                              antialias=True)
        x = (x - self.mean) / self.std
        hidden = self.backbone(pixel_values=x.to(next(self.backbone.parameters()).dtype)).last_hidden_state
        tokens = hidden[:, :1] if self.cls_only else hidden[:, 1:]
        return tokens.reshape(B, Ti * tokens.shape[1], tokens.shape[2])


class SceneTokenizer(nn.Module):
    """``forward(scene (B, To, Ds)) -> tokens (B, To * tokens_per_frame, dim)``."""

    def __init__(self, scene_dim: int, n_frames: int, dim: int = 384, tokens_per_frame: int = 1):
        super().__init__()
        self.scene_dim, self.n_frames, self.dim, self.tokens_per_frame = scene_dim, n_frames, dim, tokens_per_frame
        self.out_dim = dim
        self.proj = nn.Linear(scene_dim, dim * tokens_per_frame)
        self.pos_embed = nn.Parameter(torch.randn(n_frames * tokens_per_frame, dim) * 0.02)

    def n_tokens(self, n_frames: int | None = None) -> int:
        return (n_frames or self.n_frames) * self.tokens_per_frame

    def forward(self, scene: torch.Tensor) -> torch.Tensor:
        B, To, Ds = scene.shape
        if (To, Ds) != (self.n_frames, self.scene_dim):
            raise ValueError(f"scene has shape (B, {To}, {Ds}); "
                             f"the tokeniser expects (B, {self.n_frames}, {self.scene_dim})")
        return self.proj(scene).reshape(B, To * self.tokens_per_frame, self.dim) + self.pos_embed
