"""Diffusion head: a ConditionalUnet1D trained with DDPM noise prediction and sampled with DDIM.

Paper defaults: 50 training timesteps, 16 DDIM inference steps, ``squaredcos_cap_v2`` betas
(beta_start 1e-4, beta_end 0.02 are recorded but unused by that schedule), epsilon prediction,
clipped samples.  DDIM's eta is configurable (``ddim_eta``; 0, deterministic, by default).
Schedulers come from ``diffusers``; the loss is masked by ``action_is_pad`` so steps past the
episode end do not train the head.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from bridge.models.unet1d import ConditionalUnet1D, MatmulConv1d, MatmulConvTranspose1d


@dataclass
class HeadConfig:
    """ConditionalUnet1D + DDPM/DDIM schedulers."""

    down_dims: list[int] = field(default_factory=lambda: [128, 256, 512])
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 32
    num_train_timesteps: int = 50
    num_inference_steps: int = 16
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    # DDIM's eta: 0 is the deterministic sampler (diffusers' default), 1 adds the DDPM posterior noise
    # at each step.  Measured on the CPU battery base (docs/experiments.md): with an undertrained
    # noise model eta = 1 gives 8 mm first-action error against 31 mm for eta = 0.
    ddim_eta: float = 0.0
    # a consistency student distilled from this head (bridge.training.distill): the training
    # timesteps it evaluates at, first the one pure noise starts from (None: no student)
    consistency_timesteps: list[int] | None = None
    sampler: str = "ddim"  # ddim (the noise model, num_inference_steps) | consistency (the student)
    # what the student's output is: epsilon (the teacher's own parameterisation, which it starts
    # from) or sample (the clean chunk itself).  At the first timestep (alpha_bar 0.016 at 45 of
    # 50) an epsilon output reaches x0 through a factor sqrt((1 - ab) / ab) = 7.9, so a one-step
    # student needs the sample form.
    student_prediction: str = "epsilon"


@dataclass
class InferenceCopy:
    """The U-Net a head samples with (a plain holder, so the copy is no submodule of the head)."""

    unet: ConditionalUnet1D
    call: Callable
    step_films: dict = field(default_factory=dict)  # (dtype, device) -> FiLM terms of the DDIM timesteps


class DiffusionHead(nn.Module):
    """Denoises an action chunk (B, H, A) conditioned on a flat vector (B, cond_dim).

    Sampling runs an inference copy of the U-Net (see :meth:`set_inference`).  The copy is rebuilt
    when it may be stale: after a change between train and eval mode, a ``load_state_dict``, a
    ``.to()``, or an explicit :meth:`refresh_inference` (for weights edited in place in eval mode).
    """

    def __init__(self, action_dim: int, horizon: int, cond_dim: int, cfg: HeadConfig | None = None):
        super().__init__()
        cfg = cfg or HeadConfig()
        if cfg.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {cfg.prediction_type!r}")
        if not 0 < cfg.num_inference_steps <= cfg.num_train_timesteps:
            raise ValueError(f"need 0 < num_inference_steps ({cfg.num_inference_steps}) "
                             f"<= num_train_timesteps ({cfg.num_train_timesteps})")
        if not 0.0 <= cfg.ddim_eta <= 1.0:
            raise ValueError(f"ddim_eta must be in [0, 1], got {cfg.ddim_eta}")
        _check_sampler(cfg)
        self.cfg = cfg
        self.ddim_eta = float(cfg.ddim_eta)
        self.action_dim, self.horizon, self.cond_dim = action_dim, horizon, cond_dim
        self.num_inference_steps = cfg.num_inference_steps
        self.prediction_type = cfg.prediction_type
        self.unet = ConditionalUnet1D(action_dim, cond_dim, tuple(cfg.down_dims), cfg.kernel_size, cfg.n_groups,
                                      cfg.step_embed_dim)
        # the consistency student: the same network, predicting the end of the teacher's ODE path
        self.student = copy.deepcopy(self.unet) if cfg.consistency_timesteps is not None else None
        sched = dict(
            num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule, beta_start=cfg.beta_start,
            beta_end=cfg.beta_end, prediction_type=cfg.prediction_type, clip_sample=cfg.clip_sample,
        )
        self.train_scheduler = DDPMScheduler(**sched)
        self.sample_scheduler = DDIMScheduler(**sched, set_alpha_to_one=True, steps_offset=0)
        self.sample_scheduler.set_timesteps(cfg.num_inference_steps)
        # inference options and the copy built from them (None: build on the next sample)
        self.inference_dtype: torch.dtype = torch.float32
        self.inference_compile = False
        self._inference: InferenceCopy | None = None
        self._student_inference: InferenceCopy | None = None
        self.register_load_state_dict_post_hook(lambda module, keys: module.refresh_inference())

    @property
    def sampler(self) -> str:
        return self.cfg.sampler

    @property
    def evaluations(self) -> int:
        """Network evaluations per sampled chunk."""
        return len(self.cfg.consistency_timesteps) if self.sampler == "consistency" else self.num_inference_steps

    def set_inference(self, dtype: torch.dtype = torch.float32, compile: bool = False) -> None:
        """Sample with an inference copy of the U-Net in ``dtype`` (bf16 halves the weight traffic
        that bounds batch-1 CPU inference), its convolutions packed as matmuls, optionally wrapped
        in ``torch.compile``."""
        self.inference_dtype, self.inference_compile = dtype, compile
        self.refresh_inference()

    def set_sampler(self, num_inference_steps: int | None = None, eta: float | None = None,
                    kind: str | None = None, consistency_timesteps: Sequence[int] | None = None) -> None:
        """Sample with another DDIM step count and/or eta (a trained head needs no retraining for
        either: the noise model is the same; studies compare 16 / 8 / 4 steps, eta 0 / 1), or with
        the other sampler (``kind``: ddim | consistency, the latter where a student was distilled;
        ``consistency_timesteps``: where the student evaluates, e.g. one or two of them)."""
        if kind is not None or consistency_timesteps is not None:
            new = dataclasses.replace(self.cfg, sampler=kind or self.cfg.sampler,
                                      consistency_timesteps=([int(t) for t in consistency_timesteps]
                                                             if consistency_timesteps is not None
                                                             else self.cfg.consistency_timesteps))
            _check_sampler(new)
            if new.sampler == "consistency" and self.student is None:
                raise ValueError("sampler 'consistency': this head has no distilled student "
                                 "(bridge train distill makes one)")
            self.cfg = new
        if num_inference_steps is not None:
            n = int(num_inference_steps)
            if not 0 < n <= self.cfg.num_train_timesteps:
                raise ValueError(f"need 0 < num_inference_steps ({n}) <= num_train_timesteps "
                                 f"({self.cfg.num_train_timesteps})")
            self.num_inference_steps = n
            self.cfg = dataclasses.replace(self.cfg, num_inference_steps=n)
            self.sample_scheduler.set_timesteps(n)
        if eta is not None:
            if not 0.0 <= float(eta) <= 1.0:
                raise ValueError(f"ddim_eta must be in [0, 1], got {eta}")
            self.ddim_eta = float(eta)
            self.cfg = dataclasses.replace(self.cfg, ddim_eta=float(eta))
        self.refresh_inference()  # the cached step FiLMs belong to the old timesteps

    def refresh_inference(self) -> None:
        """Drop the inference copies; the next :meth:`sample` rebuilds them from the current weights."""
        self._inference = None
        self._student_inference = None

    def add_student(self, timesteps: Sequence[int], prediction: str = "epsilon") -> ConditionalUnet1D:
        """A consistency student initialised from the noise model (distillation starts here);
        ``prediction``: what its output means (``HeadConfig.student_prediction``)."""
        self.student = copy.deepcopy(self.unet).requires_grad_(True)
        self.cfg = dataclasses.replace(self.cfg, consistency_timesteps=[int(t) for t in timesteps],
                                       student_prediction=prediction)
        _check_sampler(self.cfg)
        self.refresh_inference()
        return self.student

    def train(self, mode: bool = True):
        if mode != self.training:
            self.refresh_inference()
        return super().train(mode)

    def _apply(self, fn, *args, **kwargs):
        self.refresh_inference()
        return super()._apply(fn, *args, **kwargs)

    def _inference_copy(self, student: bool = False) -> InferenceCopy:
        if (self._student_inference if student else self._inference) is None:
            unet = copy.deepcopy(self.student if student else self.unet).to(self.inference_dtype).eval()
            unet.requires_grad_(False)
            for m in unet.modules():
                if isinstance(m, (MatmulConv1d, MatmulConvTranspose1d)):
                    m.pack()
            held = InferenceCopy(unet, torch.compile(unet) if self.inference_compile else unet)
            if student:
                self._student_inference = held
            else:
                self._inference = held
        return self._student_inference if student else self._inference

    # ------------------------------------------------------------------ the noise model's x0
    def alpha_bar(self, t: torch.Tensor) -> torch.Tensor:
        """Cumulative alpha of training timesteps ``t`` (B,); t = -1 is the clean end (1)."""
        ab = self.train_scheduler.alphas_cumprod.to(t.device)
        return torch.where(t >= 0, ab[t.clamp(min=0)], torch.ones((), device=t.device))

    def predict_x0(self, unet: nn.Module, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                   film: list[torch.Tensor] | None = None, prediction: str | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """(x0, eps) the network ``unet`` implies for noisy ``x`` at timesteps ``t`` (B,): its
        prediction (``prediction``: epsilon | sample; default the head's) turned into the clean
        sample (clipped to [-1, 1] like the sampler's) and the noise a DDIM step moves along, as
        diffusers' DDIM takes it: the network's own noise, or for a sample output the noise implied
        by the unclipped output (so a path of such steps ends at the sampler's own sample)."""
        out = unet(x, t, cond=cond, film=film).float()
        ab = self.alpha_bar(t).view(-1, 1, 1)
        x = x.float()
        if (prediction or self.prediction_type) == "epsilon":
            x0, eps = (x - (1 - ab).sqrt() * out) / ab.sqrt(), out
        else:
            x0, eps = out, (x - ab.sqrt() * out) / (1 - ab).sqrt().clamp(min=1e-8)
        if self.cfg.clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
        return x0, eps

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
        n_steps = self.train_scheduler.config.num_train_timesteps
        t = torch.randint(0, n_steps, (B,), generator=generator, device=action.device)
        noisy = self.train_scheduler.add_noise(action, noise, t)
        pred = self.unet(noisy, t, cond)
        target = noise if self.prediction_type == "epsilon" else action
        err = F.mse_loss(pred.float(), target.float(), reduction="none")  # (B, H, A)
        if action_is_pad is None:
            return err.mean()
        keep = (~action_is_pad.bool()).unsqueeze(-1).to(err.dtype)
        return (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp(min=1.0)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor,
               generator: torch.Generator | Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """DDIM from Gaussian noise (``ddim_eta`` 0: deterministic, 1: DDPM-like); seeded by ``generator``.

        ``generator`` may be one per row (a sequence of ``B``): row i's noise then comes from its
        own generator in the shapes and order a batch-1 call would draw it (the initial sample,
        then each step's DDIM noise when eta > 0), so a batch of several episode streams samples
        what each stream would alone, up to float rounding.  The U-Net runs as an inference copy
        configured by :meth:`set_inference` (fp32 by default); the scheduler arithmetic stays in
        float32.
        """
        if self.sampler == "consistency":
            return self._sample_consistency(cond, generator)
        inference = self._inference_copy()
        unet, call = inference.unet, inference.call
        dtype = next(unet.parameters()).dtype
        B = cond.shape[0]
        shape = (B, self.horizon, self.action_dim)
        per_row = generator is not None and not isinstance(generator, torch.Generator)
        if per_row:
            gens = list(generator)
            if len(gens) != B:
                raise ValueError(f"sample: {len(gens)} generators for a batch of {B}")
        x = self._noise(shape, gens if per_row else generator, cond.device)
        # FiLM vectors for every (timestep, block), summed ahead of the loop: (T, B, 2C) per block
        films = [s[:, None] if c is None else s[:, None] + c[None]
                 for s, c in zip(self._films(inference, dtype, cond.device), unet.prepare_cond(cond.to(dtype)))]
        sched = self.sample_scheduler
        for k, t in enumerate(sched.timesteps):
            out = call(x.to(dtype), t, film=[f[k] for f in films]).float()
            if per_row and self.ddim_eta > 0:
                x = sched.step(out, t, x, eta=self.ddim_eta, variance_noise=self._noise(shape, gens, cond.device)
                               ).prev_sample
            else:
                x = sched.step(out, t, x, eta=self.ddim_eta, generator=generator if not per_row else None
                               ).prev_sample
        return x

    def _sample_consistency(self, cond: torch.Tensor, generator) -> torch.Tensor:
        """Multistep consistency sampling (Song et al. 2023): the student maps pure noise at the
        first timestep to a clean chunk; each further timestep re-noises that chunk to its level
        and maps it again.  One network evaluation per timestep."""
        inference = self._inference_copy(student=True)
        dtype = next(inference.unet.parameters()).dtype
        B = cond.shape[0]
        shape = (B, self.horizon, self.action_dim)
        per_row = generator is not None and not isinstance(generator, torch.Generator)
        gen = list(generator) if per_row else generator
        cond_film = inference.unet.prepare_cond(cond.to(dtype))
        x0 = None
        for k, t in enumerate(self.cfg.consistency_timesteps):
            tt = torch.full((B,), int(t), device=cond.device, dtype=torch.long)
            noise = self._noise(shape, gen, cond.device)
            if k == 0:
                x = noise
            else:
                ab = self.alpha_bar(tt).view(-1, 1, 1)
                x = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
            film = inference.unet.join_films(inference.unet.step_films(tt[:1], dtype), cond_film)
            x0, _ = self.predict_x0(inference.call, x.to(dtype), tt, film=film, prediction=self.cfg.student_prediction)
        return x0

    @staticmethod
    def _noise(shape: tuple[int, ...], generator, device) -> torch.Tensor:
        """Standard normal float32 noise: from one generator, or row by row from one generator per row."""
        if generator is None or isinstance(generator, torch.Generator):
            return torch.randn(shape, generator=generator, device=device, dtype=torch.float32)
        return torch.cat([torch.randn((1, *shape[1:]), generator=g, device=device, dtype=torch.float32)
                          for g in generator])

    def _films(self, inference: InferenceCopy, dtype: torch.dtype, device) -> list[torch.Tensor]:
        """Step FiLM terms of the fixed DDIM timesteps, computed once per inference copy."""
        key = (dtype, str(device))
        if key not in inference.step_films:
            inference.step_films[key] = inference.unet.step_films(self.sample_scheduler.timesteps.to(device), dtype)
        return inference.step_films[key]


def _check_sampler(cfg: HeadConfig) -> None:
    if cfg.sampler not in ("ddim", "consistency"):
        raise ValueError(f"sampler must be 'ddim' or 'consistency', got {cfg.sampler!r}")
    if cfg.student_prediction not in ("epsilon", "sample"):
        raise ValueError(f"student_prediction must be 'epsilon' or 'sample', got {cfg.student_prediction!r}")
    ts = cfg.consistency_timesteps
    if ts is not None:
        if not ts or any(not 0 <= int(t) < cfg.num_train_timesteps for t in ts) or list(ts) != sorted(ts, reverse=True):
            raise ValueError(f"consistency_timesteps must be training timesteps in [0, {cfg.num_train_timesteps}) "
                             f"in decreasing order, got {ts}")
    if cfg.sampler == "consistency" and ts is None:
        raise ValueError("sampler 'consistency' needs consistency_timesteps (a distilled student)")
