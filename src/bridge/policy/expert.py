"""DiffusionExpert: one expert of a BRIDGE policy (latent adapter + U-Net head + its gains).

The shared encoder (and, for a support expert reading Z_latent, the base adapter) are *referenced*,
not owned: ``expert.parameters()`` are exactly the expert's own trainable parameters, which is
what the training stages give the optimiser and freeze.
"""

from __future__ import annotations

import torch
from torch import nn

from bridge.control.gains import Gains, profile
from bridge.data.normalizer import Normalizer
from bridge.errors import ConfigError
from bridge.models import DiffusionHead, LatentAdapter, LatentRefiner
from bridge.policy.config import ExpertConfig, PolicyConfig


def gains_from_config(d: dict) -> Gains:
    if "profile" in d:
        try:
            return profile(d["profile"])
        except ValueError as exc:
            raise ConfigError(f"expert gains: {exc}") from None
    try:
        return Gains.from_dict(d)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"expert gains: {exc}") from None


class DiffusionExpert(nn.Module):
    """``compute_loss(batch) -> scalar`` for training, ``sample(cond, generator) -> (B, H, 10)``."""

    def __init__(self, name: str, cfg: ExpertConfig, policy_cfg: PolicyConfig, normalizer: Normalizer | None = None,
                 reads_latent: bool = False):
        super().__init__()
        self.name, self.cfg = name, cfg
        self.reads_latent = reads_latent
        D = policy_cfg.encoder.dim
        a = cfg.adapter
        if reads_latent:  # phi_s(Z_latent): the base adapter's tokens in, same token count out
            base_tokens = policy_cfg.base.adapter.n_tokens
            if a.n_tokens != base_tokens:
                raise ConfigError(f"support.adapter.n_tokens ({a.n_tokens}) must equal base.adapter.n_tokens ({base_tokens}) when support reads Z_latent")
            self.adapter = LatentRefiner(D, a.n_tokens, a.n_blocks, a.n_heads, a.mlp_ratio)
        else:
            self.adapter = LatentAdapter(policy_cfg.state_dim, policy_cfg.state_horizon, D, a.n_tokens, a.n_blocks, a.n_heads, a.mlp_ratio)
        h = cfg.head
        self.head = DiffusionHead(
            policy_cfg.action_dim, policy_cfg.action_horizon, self.adapter.out_dim, tuple(h.down_dims), h.kernel_size,
            h.n_groups, h.step_embed_dim, h.num_train_timesteps, h.num_inference_steps, h.beta_schedule, h.beta_start,
            h.beta_end, h.prediction_type, h.clip_sample, h.ddim_eta,
        )
        self.gains = gains_from_config(cfg.gains)
        self.normalizer = normalizer
        # references (not submodules): set by BridgePolicy
        self._refs: dict = {"encoder": None, "base_adapter": None}

    def attach(self, encoder: nn.Module, base_adapter: nn.Module | None = None) -> None:
        self._refs = {"encoder": encoder, "base_adapter": base_adapter}

    # ---------------------------------------------------------------- conditioning
    def condition(self, z_vision: torch.Tensor | None, state: torch.Tensor) -> torch.Tensor:
        """Flattened conditioning (B, n_tokens * D) of this expert from Z_vision and the state."""
        if self.reads_latent:
            base_adapter = self._refs["base_adapter"]
            if base_adapter is None:
                raise ConfigError(f"expert {self.name!r} reads Z_latent but no base adapter is attached")
            z = base_adapter(state, z_vision)
            return self.adapter(z).flatten(1)
        return self.adapter(state, z_vision).flatten(1)

    def batch_condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        encoder = self._refs["encoder"]
        if encoder is None:
            raise ConfigError(f"expert {self.name!r} has no encoder attached (build it through BridgePolicy)")
        frozen = not any(p.requires_grad for p in encoder.parameters())
        with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen):
            z_vision = encoder(batch)
        return self.condition(z_vision, batch["state"])

    # ---------------------------------------------------------------- training / sampling
    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Diffusion loss on the batch's normalised relative actions, padded steps masked."""
        cond = self.batch_condition(batch)
        return self.head.loss(batch["action"], cond, batch.get("action_is_pad"), generator)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Normalised relative action chunk (B, H, 10) from the conditioning."""
        return self.head.sample(cond, generator)
