"""BridgePolicy: shared encoder + base expert [+ support expert + router], one control step.

At every step the encoder runs once, the base adapter gives Z_latent (the router's input and the
base head's conditioning), the router's gate goes through the debounce of
:mod:`bridge.policy.switching`, and **only the active expert denoises** (``compute_both`` also
samples the other one, for analysis).  A single-expert baseline (teleop-only, naive mix, base-only)
is the same class with no support expert and no router.

Reading a step: :meth:`BridgePolicy.step` here, each expert's
:class:`~bridge.policy.processor.ExpertProcessor` (window -> batch, chunk -> absolute actions), and
the sampler of :class:`~bridge.models.diffusion.DiffusionHead`.  Save/load: :mod:`bridge.policy.checkpoint`.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from bridge.control.gains import Gains
from bridge.data.normalizer import Normalizer
from bridge.errors import ConfigError, DataError
from bridge.models import (
    DiffusionHead,
    DinoV2Encoder,
    LatentAdapter,
    LatentRefiner,
    PerceiverAdapter,
    Router,
    SceneTokenizer,
)
from bridge.policy.config import ExpertConfig, PolicyConfig, RouterConfig, support_expert_config
from bridge.policy.interface import PolicyOutput
from bridge.policy.processor import ExpertProcessor, current_pose
from bridge.policy.switching import Switcher, blend_chunks
from bridge.precision import resolve as resolve_precision


class ObservationEncoder(nn.Module):
    """Observations -> Z_vision (B, M, D); one instance shared by all experts, run once per step.

    rgb mode: DINOv2 patch tokens (or CLS) -> Perceiver-IO queries.  lowdim mode: the scene-state
    tokeniser's tokens are Z_vision directly (a handful of tokens need no bottleneck); with
    ``scene_dim == 0`` there is no Z_vision and the latent adapter's state tokens attend themselves.
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        enc = cfg.encoder
        self.mode = cfg.mode
        self.vision: DinoV2Encoder | None = None
        self.perceiver: PerceiverAdapter | None = None
        self.scene: SceneTokenizer | None = None
        if cfg.mode == "rgb":
            self.vision = DinoV2Encoder(enc.weights, enc.image_size, enc.cls_only, enc.freeze, enc.dino_overrides)
            self.perceiver = PerceiverAdapter(self.vision.out_dim, enc.dim, enc.n_queries, enc.perceiver_blocks,
                                              enc.n_heads, enc.mlp_ratio)
        elif enc.scene_dim > 0:
            self.scene = SceneTokenizer(enc.scene_dim, cfg.window.state_horizon, enc.dim, enc.scene_tokens_per_frame)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """Z_vision (B, M, D), or None in low-dim mode without scene tokens."""
        if self.vision is not None:
            if "image" not in batch:
                raise DataError("rgb policy: the batch has no 'image' key (record camera0_rgb or use a lowdim policy)")
            return self.perceiver(self.vision(batch["image"]))
        if self.scene is not None:
            if "scene" not in batch:
                raise DataError("lowdim policy with scene tokens: the batch has no 'scene' key "
                                "(the data needs scene_state)")
            return self.scene(batch["scene"])
        return None


class DiffusionExpert(nn.Module):
    """One expert: latent adapter + U-Net head, its gains and its pre/post-processor.

    The shared encoder (and, for a support expert reading Z_latent, the base adapter) are
    *referenced*, not owned: ``expert.parameters()`` and ``expert.state_dict()`` are exactly the
    expert's own (its checkpoint file, what a stage trains).  :meth:`upstream` names the referenced
    modules, which whatever moves the expert to a device must move with it.
    """

    def __init__(self, name: str, cfg: ExpertConfig, policy_cfg: PolicyConfig, processor: ExpertProcessor | None = None,
                 reads_latent: bool = False):
        super().__init__()
        self.name, self.cfg = name, cfg
        self.reads_latent = reads_latent
        D = policy_cfg.encoder.dim
        a = cfg.adapter
        if reads_latent:  # phi_s(Z_latent): the base adapter's tokens in, same token count out
            base_tokens = policy_cfg.base.adapter.n_tokens
            if a.n_tokens != base_tokens:
                raise ConfigError(f"support.adapter.n_tokens ({a.n_tokens}) must equal base.adapter.n_tokens "
                                  f"({base_tokens}) when support reads Z_latent")
            self.adapter = LatentRefiner(D, a.n_tokens, a.n_blocks, a.n_heads, a.mlp_ratio)
        else:
            self.adapter = LatentAdapter(policy_cfg.expert_state_dim(name), policy_cfg.window.state_horizon, D,
                                         a.n_tokens, a.n_blocks, a.n_heads, a.mlp_ratio)
        self.head = DiffusionHead(policy_cfg.action_dim, policy_cfg.window.action_horizon, self.adapter.out_dim,
                                  cfg.head)
        self.gains = cfg.gains
        self.processor = processor or ExpertProcessor.for_policy(policy_cfg, expert=name)
        self._refs: dict = {"encoder": None, "base_adapter": None}  # references, not submodules: set by BridgePolicy

    @property
    def normalizer(self) -> Normalizer:
        return self.processor.normalizer

    def attach(self, encoder: nn.Module, base_adapter: nn.Module | None = None) -> None:
        self._refs = {"encoder": encoder, "base_adapter": base_adapter}

    def upstream(self) -> dict[str, nn.Module]:
        """The modules besides its own that this expert's loss and conditioning read: the shared
        encoder and, when it reads Z_latent, the base adapter."""
        names = ("encoder", "base_adapter") if self.reads_latent else ("encoder",)
        return {k: self._refs[k] for k in names if self._refs[k] is not None}

    def condition(self, z_vision: torch.Tensor | None, state: torch.Tensor) -> torch.Tensor:
        """Flattened conditioning (B, n_tokens * D) of this expert from Z_vision and the state."""
        if self.reads_latent:
            base_adapter = self._refs["base_adapter"]
            if base_adapter is None:
                raise ConfigError(f"expert {self.name!r} reads Z_latent but no base adapter is attached")
            return self.adapter(base_adapter(state, z_vision)).flatten(1)
        return self.adapter(state, z_vision).flatten(1)

    def batch_condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        encoder = self._refs["encoder"]
        if encoder is None:
            raise ConfigError(f"expert {self.name!r} has no encoder attached (build it through BridgePolicy)")
        frozen = not any(p.requires_grad for p in encoder.parameters())
        with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen):
            z_vision = encoder(batch)
        return self.condition(z_vision, batch["state"])

    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Diffusion loss on the batch's normalised relative actions, padded steps masked."""
        return self.head.loss(batch["action"], self.batch_condition(batch), batch.get("action_is_pad"), generator)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Normalised relative action chunk (B, H, 10) from the conditioning."""
        return self.head.sample(cond, generator)


class BridgePolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, normalizers: Mapping[str, Normalizer] | None = None,
                 processors: Mapping[str, ExpertProcessor] | None = None):
        """``processors`` (from a checkpoint) win over processors built from ``cfg`` and ``normalizers``."""
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        given = {name: ExpertProcessor.for_policy(cfg, n, expert=name) for name, n in (normalizers or {}).items()}
        given.update(processors or {})
        self.encoder = ObservationEncoder(cfg)
        self.experts = nn.ModuleDict()
        self.experts["base"] = DiffusionExpert("base", cfg.base, cfg, given.get("base"))
        self.experts["base"].attach(self.encoder)
        self.router: Router | None = None
        if cfg.support is not None:
            self._build_support(cfg.support, given.get("support"))
        if cfg.router is not None:
            self._build_router(cfg.router)
        self.switching = Switcher(cfg.switching)
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build_support(self, scfg: ExpertConfig, processor: ExpertProcessor | None) -> None:
        expert = DiffusionExpert("support", scfg, self.cfg, processor, reads_latent=scfg.reads == "latent")
        expert.attach(self.encoder, self.experts["base"].adapter)
        self.experts["support"] = expert

    def _build_router(self, rcfg: RouterConfig) -> None:
        self.router = Router(self.experts["base"].adapter.out_dim, self.cfg.window.action_horizon, rcfg.dim,
                             rcfg.hidden, rcfg.per_step)

    def add_support(self, scfg: ExpertConfig | None = None, normalizer: Normalizer | None = None) -> DiffusionExpert:
        """Stage 2: add a (fresh) support expert to a base policy; returns it."""
        scfg = scfg or support_expert_config()
        self.cfg.support = scfg
        self.cfg.validate()
        self._build_support(scfg, ExpertProcessor.for_policy(self.cfg, normalizer, expert="support"))
        return self.experts["support"]

    def set_gains(self, expert: str, gains: Gains) -> None:
        """Run ``expert`` at ``gains`` from now on (and save them with it)."""
        if expert not in self.experts:
            raise ConfigError(f"policy: no expert {expert!r} (have {sorted(self.experts)})")
        self.experts[expert].gains = gains
        setattr(self.cfg, expert, replace(getattr(self.cfg, expert), gains=gains))

    def set_sampler(self, expert: str, **kw) -> None:
        """Sample ``expert``'s head with another sampler from now on (``DiffusionHead.set_sampler``'s
        arguments: DDIM steps and eta, or ``kind="consistency"`` where a student was distilled),
        and save the choice with it."""
        if expert not in self.experts:
            raise ConfigError(f"policy: no expert {expert!r} (have {sorted(self.experts)})")
        head = self.experts[expert].head
        try:
            head.set_sampler(**kw)
        except ValueError as e:
            raise ConfigError(f"policy: {expert} sampler: {e}") from None
        setattr(self.cfg, expert, replace(getattr(self.cfg, expert), head=head.cfg))

    def add_router(self, rcfg: RouterConfig | None = None) -> Router:
        """Stage 3: add a (fresh) router; needs a support expert."""
        if "support" not in self.experts:
            raise ConfigError("policy: add a support expert before the router")
        self.cfg.router = rcfg or RouterConfig()
        self._build_router(self.cfg.router)
        return self.router

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def normalizers(self) -> dict[str, Normalizer]:
        return {name: ex.normalizer for name, ex in self.experts.items()}

    @property
    def metadata(self) -> dict:
        """What a client needs: the window (geometry and every observation key with its shape),
        the experts' gains and the switching rule."""
        cfg = self.cfg
        sw = cfg.switching
        return {"name": cfg.name, "mode": cfg.mode, "use_force": cfg.reads_force, **cfg.window.to_dict(),
                "action_dt": cfg.window.action_dt, "observation": cfg.observation_keys(),
                "history": {"window": cfg.window.to_dict(), "use_images": cfg.mode != "lowdim"},
                "experts": {name: ex.gains.to_dict() for name, ex in self.experts.items()},
                "switching": {"eta": sw.eta, "debounce_s": sw.debounce_s, "exit_rule": sw.exit_rule}}

    # ------------------------------------------------------------------ batched pieces
    def base_latent(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Flattened base Z_latent (B, n_tokens * D): the router's input and the kNN feature."""
        z_vision = self.encoder(batch)
        return self.experts["base"].adapter(batch["state"], z_vision).flatten(1)

    def gate(self, z_base: torch.Tensor) -> torch.Tensor:
        """Support probabilities (B, H) from the flattened base latent."""
        if self.router is None:
            return torch.zeros(z_base.shape[0], self.cfg.window.action_horizon, device=z_base.device)
        return self.router.probs(z_base)

    def set_inference(self, precision: str | None = None, compile: bool = False) -> None:
        """Inference options for the heads: ``precision`` auto | fp32 | bf16 (``bridge.precision``:
        auto is bf16 only where the device runs it natively), ``torch.compile``."""
        precision = precision or self.cfg.precision
        self.cfg.precision = precision
        dtype = torch.bfloat16 if resolve_precision(precision, self.device, "policy inference") == "bf16" \
            else torch.float32
        for ex in self.experts.values():
            ex.head.set_inference(dtype, compile)

    # ------------------------------------------------------------------ control step
    def reset(self, seed: int | None = None) -> None:
        """New episode: clears switching state, the support start pose and the last chunk."""
        self.switching.reset()
        self._support_start: np.ndarray | None = None
        self._last_chunk: tuple[np.ndarray, np.ndarray] | None = None
        self._seed = seed
        self.generator = self._new_generator(next(self.parameters()).device)

    def fork(self) -> BridgePolicy:
        """A copy for one more episode stream (a server connection): shares the networks and
        processors, owns its switching state, support start pose and sampler noise."""
        other = copy.copy(self)
        other.switching = Switcher(self.cfg.switching)
        other.reset()
        return other

    def _new_generator(self, device: torch.device) -> torch.Generator:
        gen = torch.Generator(device=device)
        if self._seed is None:
            gen.seed()
        else:
            gen.manual_seed(int(self._seed))
        return gen

    @torch.inference_mode()
    def step(self, window: Mapping[str, np.ndarray], t: float,
             generator: torch.Generator | None = None) -> PolicyOutput:
        """One control step on an observation window (keys: ``cfg.observation_keys()``) at time t.

        preprocess -> encode -> gate / switch -> the active expert denoises -> postprocess.
        """
        return BridgePolicy._step_rows([self], [window], [float(t)], [generator])[0]

    @classmethod
    @torch.inference_mode()
    def step_batch(cls, policies: Sequence[BridgePolicy], windows: Sequence[Mapping[str, np.ndarray]],
                   ts: Sequence[float]) -> list[PolicyOutput]:
        """One step of several forks of one policy (one episode stream each) in one pass.

        Each fork's processor preprocesses its window; the encoder, the base adapter and the
        router run once for the batch; each fork's own :class:`Switcher` decides its expert (its
        debounce, support start pose, last chunk and gains stay its own); the rows of each expert
        are denoised in one U-Net batch, each row's noise from its fork's generator in the order a
        sequential ``step`` draws it.  Results equal the forks' sequential steps up to float rounding.
        """
        policies = list(policies)
        if len(policies) != len(windows) or len(policies) != len(ts):
            raise ValueError(f"step_batch: {len(policies)} policies, {len(windows)} windows and {len(ts)} times")
        if not policies:
            return []
        lead = policies[0]
        if any(p.encoder is not lead.encoder or p.experts is not lead.experts for p in policies):
            return [p.step(w, t) for p, w, t in zip(policies, windows, ts)]  # not forks of one policy
        return cls._step_rows(policies, list(windows), [float(t) for t in ts], [None] * len(policies))

    @staticmethod
    def _step_rows(policies: list[BridgePolicy], windows: list[Mapping[str, np.ndarray]], ts: list[float],
                   generators: list[torch.Generator | None]) -> list[PolicyOutput]:
        """The step of rows that share the networks of ``policies[0]`` (a batch of one for ``step``)."""
        lead = policies[0]
        cfg = lead.cfg
        if lead.training:
            lead.eval()
        dev = lead.device
        gens = []
        for p, g in zip(policies, generators):
            if g is None and p.generator.device.type != dev.type:  # moved with .to() since reset()
                p.generator = p._new_generator(dev)
            gens.append(g if g is not None else p.generator)
        base = lead.experts["base"]
        # preprocess (checks each window) and encode once for every expert and row
        obs = _stack([base.processor.preprocess(w, device=dev) for w in windows])
        z_vision = lead.encoder(obs)
        z_base = base.adapter(obs["state"], z_vision).flatten(1)
        # gate and switch per row; a support segment's state is relative to the pose at its switch
        gates = lead.gate(z_base).float().cpu().numpy()
        active = []
        for p, w, t, gate in zip(policies, windows, ts, gates):
            a = (p.switching.update(gate[cfg.switching.gate_index], t)
                 if lead.router is not None or cfg.switching.pin is not None else "base")
            if p.switching.switched:
                p._support_start = current_pose(w) if a == "support" else None
            active.append(a)
        # the active expert (and, for analysis, the other one) denoises: the rows of one expert in one
        # batch, every row's active expert before any row's second one (each generator's draw order)
        passes = [active]
        if cfg.compute_both and "support" in lead.experts:
            passes.append(["support" if a == "base" else "base" for a in active])
        chunks: list[dict[str, np.ndarray]] = [{} for _ in policies]
        stamps: list[np.ndarray | None] = [None] * len(policies)
        for names in passes:
            for name in dict.fromkeys(names):
                rows = [i for i, n in enumerate(names) if n == name]
                expert = lead.experts[name]
                cond = z_base[rows] if name == "base" else lead._support_condition_rows(
                    [policies[i] for i in rows], [windows[i] for i in rows], None if z_vision is None else
                    z_vision[rows])
                rel = expert.sample(cond, [gens[i] for i in rows])
                for j, i in enumerate(rows):
                    chunks[i][name], stamps[i] = expert.processor.postprocess(rel[j], windows[i], ts[i])
        return [p._finish(chunks[i], active[i], gates[i], stamps[i], ts[i]) for i, p in enumerate(policies)]

    def _finish(self, chunks: dict[str, np.ndarray], active: str, gate: np.ndarray, ts: np.ndarray,
                t: float) -> PolicyOutput:
        """This stream's output from its chunks: blend after a switch, mask, the per-step mix, gains."""
        actions = chunks[active]
        sw = self.cfg.switching
        if sw.blend_s > 0 and self._last_chunk is not None and self.switching.switch_time is not None:
            actions = blend_chunks(self._last_chunk[0], self._last_chunk[1], ts, actions, self.switching.switch_time,
                                   sw.blend_s)
        self._last_chunk = (ts, actions)
        mask = self.switching.mask(gate)
        extra = {}
        if len(chunks) == 2:
            extra = {f"actions_{k}": v for k, v in chunks.items()}
            # the paper's per-step mix
            extra["actions_mixed"] = np.where(mask[:, None], chunks["support"], chunks["base"])
        gains = self.switching.gains(t, {k: ex.gains for k, ex in self.experts.items()})
        decide_by = self.switching.decision_time() if sw.call_at_decision else None
        return PolicyOutput(actions=actions, timestamps=ts, expert=active, gate=gate, mask=mask, gains=gains,
                            switched=self.switching.switched, decide_by=decide_by, extra=extra)

    def _support_condition(self, window: Mapping[str, np.ndarray], z_vision: torch.Tensor | None) -> torch.Tensor:
        return self._support_condition_rows([self], [window], z_vision)

    def _support_condition_rows(self, policies: list[BridgePolicy], windows: list[Mapping[str, np.ndarray]],
                                z_vision: torch.Tensor | None) -> torch.Tensor:
        """The support expert's conditioning of rows (each with its own fork's support start pose)."""
        support = self.experts["support"]
        batches = []
        for p, w in zip(policies, windows):
            start = None
            if self.cfg.support_start_pose == "switch":
                start = p._support_start if p._support_start is not None else current_pose(w)
            batches.append(support.processor.preprocess(w, start_pose=start, device=self.device, state_only=True))
        return support.condition(z_vision, _stack(batches)["state"])

    # ------------------------------------------------------------------ persistence
    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """Config, weights and each expert's processor in one folder (see :mod:`bridge.policy.checkpoint`)."""
        from bridge.policy import checkpoint

        return checkpoint.save(self, path)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu") -> BridgePolicy:
        from bridge.policy import checkpoint

        return checkpoint.load(cls, path, map_location)


def _stack(batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Batches of one (the processor's) -> one batch, row i from ``batches[i]``."""
    if len(batches) == 1:
        return batches[0]
    return {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
