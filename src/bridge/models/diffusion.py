"""Diffusion head: a ConditionalUnet1D trained with DDPM noise prediction and sampled with DDIM.

Paper defaults: 50 training timesteps, 16 DDIM inference steps, ``squaredcos_cap_v2`` betas
(beta_start 1e-4, beta_end 0.02 are recorded but unused by that schedule), epsilon prediction,
clipped samples.  DDIM's eta is configurable (``ddim_eta``; 0, deterministic, by default).
Schedulers come from ``diffusers``; the loss is masked by ``action_is_pad`` so steps past the
episode end do not train the head.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler

from bridge.models.unet1d import ConditionalUnet1D, MatmulConv1d, MatmulConvTranspose1d


class DiffusionHead(nn.Module):
    """Denoises an action chunk (B, H, A) conditioned on a flat vector (B, cond_dim)."""

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (128, 256, 512),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 32,
        num_train_timesteps: int = 50,
        num_inference_steps: int = 16,
        beta_schedule: str = "squaredcos_cap_v2",
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        prediction_type: str = "epsilon",
        clip_sample: bool = True,
        ddim_eta: float = 0.0,
    ):
        super().__init__()
        if prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {prediction_type!r}")
        if not 0 < num_inference_steps <= num_train_timesteps:
            raise ValueError(f"need 0 < num_inference_steps ({num_inference_steps}) <= num_train_timesteps ({num_train_timesteps})")
        if not 0.0 <= ddim_eta <= 1.0:
            raise ValueError(f"ddim_eta must be in [0, 1], got {ddim_eta}")
        self.ddim_eta = float(ddim_eta)
        self.action_dim, self.horizon, self.cond_dim = action_dim, horizon, cond_dim
        self.num_inference_steps = num_inference_steps
        self.prediction_type = prediction_type
        self.unet = ConditionalUnet1D(action_dim, cond_dim, down_dims, kernel_size, n_groups, step_embed_dim)
        sched = dict(
            num_train_timesteps=num_train_timesteps, beta_schedule=beta_schedule, beta_start=beta_start,
            beta_end=beta_end, prediction_type=prediction_type, clip_sample=clip_sample,
        )
        self.train_scheduler = DDPMScheduler(**sched)
        self.sample_scheduler = DDIMScheduler(**sched, set_alpha_to_one=True, steps_offset=0)
        self.sample_scheduler.set_timesteps(num_inference_steps)
        self._inference = {"unet": None, "call": None, "dtype": torch.float32, "compile": False}  # see set_inference

    def set_inference(self, dtype: torch.dtype = torch.float32, compile: bool = False) -> None:
        """Sample with an inference copy of the U-Net in ``dtype`` (bf16 halves the weight traffic
        that bounds batch-1 CPU inference), its convolutions packed as matmuls, optionally wrapped
        in ``torch.compile``.  The copy is rebuilt when the training weights change."""
        self._inference = {"unet": None, "call": None, "dtype": dtype, "compile": compile}

    def _weights_key(self) -> tuple:
        return tuple((p._version, p.data_ptr()) for p in self.unet.parameters())

    def _refresh_inference_copy(self) -> None:
        inf = self._inference
        if inf.get("source") == self._weights_key() and inf["unet"] is not None:
            return
        unet = copy.deepcopy(self.unet).to(inf.get("dtype", torch.float32)).eval().requires_grad_(False)
        for m in unet.modules():
            if isinstance(m, (MatmulConv1d, MatmulConvTranspose1d)):
                m.pack()
        inf.update(unet=unet, call=torch.compile(unet) if inf.get("compile") else unet, source=self._weights_key())
        inf.pop("step_films", None)

    def loss(
        self,
        action: torch.Tensor,
        cond: torch.Tensor,
        action_is_pad: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Standard DDPM loss (MSE on the noise or the clean sample), ignoring padded steps."""
        B = action.shape[0]
        noise = torch.randn(action.shape, generator=generator, device=action.device, dtype=action.dtype)
        t = torch.randint(0, self.train_scheduler.config.num_train_timesteps, (B,), generator=generator, device=action.device)
        noisy = self.train_scheduler.add_noise(action, noise, t)
        pred = self.unet(noisy, t, cond)
        target = noise if self.prediction_type == "epsilon" else action
        err = F.mse_loss(pred.float(), target.float(), reduction="none")  # (B, H, A)
        if action_is_pad is None:
            return err.mean()
        keep = (~action_is_pad.bool()).unsqueeze(-1).to(err.dtype)
        return (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp(min=1.0)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM from Gaussian noise (``ddim_eta`` 0: deterministic, 1: DDPM-like); seeded by ``generator``.

        The U-Net runs as an inference copy configured by :meth:`set_inference` (fp32 by
        default); the scheduler arithmetic stays in float32.
        """
        self._refresh_inference_copy()
        unet, call = self._inference["unet"], self._inference["call"]
        dtype = next(unet.parameters()).dtype
        B = cond.shape[0]
        x = torch.randn((B, self.horizon, self.action_dim), generator=generator, device=cond.device, dtype=torch.float32)
        # FiLM vectors for every (timestep, block), summed ahead of the loop: (T, B, 2C) per block
        films = [s[:, None] if c is None else s[:, None] + c[None]
                 for s, c in zip(self._step_films(unet, dtype, cond.device), unet.prepare_cond(cond.to(dtype)))]
        sched = self.sample_scheduler
        for k, t in enumerate(sched.timesteps):
            out = call(x.to(dtype), t, film=[f[k] for f in films]).float()
            x = sched.step(out, t, x, eta=self.ddim_eta, generator=generator).prev_sample
        return x

    def _step_films(self, unet: ConditionalUnet1D, dtype: torch.dtype, device) -> list[torch.Tensor]:
        """Step FiLM terms of the fixed DDIM timesteps; cleared whenever the inference copy is rebuilt."""
        cache = self._inference.setdefault("step_films", {})
        key = (dtype, str(device))
        if key not in cache:
            cache[key] = unet.step_films(self.sample_scheduler.timesteps.to(device), dtype)
        return cache[key]
