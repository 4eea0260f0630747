"""Networks of a BRIDGE policy, one per module: vision tokenisers, Perceiver-IO adapter, latent
adapter, conditional U-Net 1D, diffusion head, router."""

from bridge.models.diffusion import DiffusionHead
from bridge.models.latent_adapter import LatentAdapter, LatentRefiner
from bridge.models.perceiver import CrossAttentionBlock, PerceiverAdapter
from bridge.models.router import ResidualMLPAdapter, Router
from bridge.models.unet1d import ConditionalUnet1D
from bridge.models.vision import DinoV2Encoder, SceneTokenizer

__all__ = [
    "ConditionalUnet1D", "CrossAttentionBlock", "DiffusionHead", "DinoV2Encoder", "LatentAdapter",
    "LatentRefiner", "PerceiverAdapter", "ResidualMLPAdapter", "Router", "SceneTokenizer",
]
