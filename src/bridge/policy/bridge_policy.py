"""BridgePolicy: shared encoder + base expert [+ support expert + router], one control step.

At every step the encoder runs once, the base adapter gives Z_latent (the router's input and the
base head's conditioning), the router's gate goes through the debounce of
:mod:`bridge.policy.switching`, and **only the active expert denoises** (``compute_both`` also
samples the other one, for analysis).  A single-expert baseline (teleop-only, naive mix, base-only)
is the same class with no support expert and no router.

Checkpoint folder (no pickles): ``config.json`` (policy config with each expert's gains),
``encoder.safetensors``, ``expert_<name>.safetensors``, ``router.safetensors``,
``normalizer_<name>.json``.  Written to a temporary folder and renamed into place.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from bridge.control.gains import Gains
from bridge.data.normalizer import Normalizer
from bridge.errors import BridgeError, ConfigError
from bridge.models import Router
from bridge.policy import processing
from bridge.policy.config import ExpertConfig, PolicyConfig, RouterConfig, support_expert_config
from bridge.policy.encoder import ObservationEncoder
from bridge.policy.expert import DiffusionExpert
from bridge.policy.interface import PolicyOutput
from bridge.policy.switching import Switcher, blend_chunks

FORMAT = "bridge-policy/1"


class BridgePolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, normalizers: Mapping[str, Normalizer] | None = None):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        normalizers = dict(normalizers or {})
        self.encoder = ObservationEncoder(cfg)
        self.experts = nn.ModuleDict()
        self.experts["base"] = DiffusionExpert("base", cfg.base, cfg, normalizers.get("base") or processing.identity_normalizer(cfg))
        self.experts["base"].attach(self.encoder)
        self.router: Router | None = None
        if cfg.support is not None:
            self._build_support(cfg.support, normalizers.get("support"))
        if cfg.router is not None:
            self._build_router(cfg.router)
        self.switching = Switcher(cfg.switching)
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build_support(self, scfg: ExpertConfig, normalizer: Normalizer | None) -> None:
        expert = DiffusionExpert("support", scfg, self.cfg, normalizer or processing.identity_normalizer(self.cfg),
                                 reads_latent=scfg.reads == "latent")
        expert.attach(self.encoder, self.experts["base"].adapter)
        self.experts["support"] = expert

    def _build_router(self, rcfg: RouterConfig) -> None:
        self.router = Router(self.experts["base"].adapter.out_dim, self.cfg.action_horizon, rcfg.dim, rcfg.hidden, rcfg.per_step)

    def add_support(self, scfg: ExpertConfig | None = None, normalizer: Normalizer | None = None) -> DiffusionExpert:
        """Stage 2: add a (fresh) support expert to a base policy; returns it."""
        scfg = scfg or support_expert_config()
        self.cfg.support = scfg
        self.cfg.validate()
        self._build_support(scfg, normalizer)
        return self.experts["support"]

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

    # ------------------------------------------------------------------ batched pieces
    def base_latent(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Flattened base Z_latent (B, n_tokens * D): the router's input and the kNN feature."""
        z_vision = self.encoder(batch)
        return self.experts["base"].adapter(batch["state"], z_vision).flatten(1)

    def gate(self, z_base: torch.Tensor) -> torch.Tensor:
        """Support probabilities (B, H) from the flattened base latent."""
        if self.router is None:
            return torch.zeros(z_base.shape[0], self.cfg.action_horizon, device=z_base.device)
        return self.router.probs(z_base)

    def set_inference(self, precision: str | None = None, compile: bool = False) -> None:
        """Inference options for the heads: ``precision`` fp32 | bf16, ``torch.compile``."""
        precision = precision or self.cfg.precision
        if precision not in ("fp32", "bf16"):
            raise ConfigError(f"precision: {precision!r} is not fp32 or bf16")
        self.cfg.precision = precision
        dtype = torch.bfloat16 if precision == "bf16" else torch.float32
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

    def _new_generator(self, device: torch.device) -> torch.Generator:
        gen = torch.Generator(device=device)
        if self._seed is None:
            gen.seed()
        else:
            gen.manual_seed(int(self._seed))
        return gen

    @torch.inference_mode()
    def step(self, window: Mapping[str, np.ndarray], t: float, generator: torch.Generator | None = None) -> PolicyOutput:
        """One control step on an observation window (see docs/contracts.md) at observation time t."""
        cfg = self.cfg
        if self.training:
            self.eval()
        processing.check_window(window, cfg)
        dev = self.device
        if generator is None and self.generator.device.type != dev.type:  # moved with .to() since reset()
            self.generator = self._new_generator(dev)
        gen = generator if generator is not None else self.generator
        base = self.experts["base"]
        batch = processing.window_to_batch(window, cfg, base.normalizer, device=dev)
        z_vision = self.encoder(batch)
        z_base = base.adapter(batch["state"], z_vision)
        gate = self.gate(z_base.flatten(1))[0].float().cpu().numpy()
        now_pose = processing.current_pose(window)
        if self.router is not None:
            active = self.switching.update(gate[cfg.switching.gate_index], t)
        else:
            active = "base"
        if self.switching.switched:
            self._support_start = now_pose.copy() if active == "support" else None

        names = [active]
        if cfg.compute_both and "support" in self.experts:
            names.append("support" if active == "base" else "base")
        chunks = {}
        for name in names:
            if name == "base":
                cond = z_base.flatten(1)
            else:
                cond = self._support_condition(window, z_vision, now_pose)
            expert = self.experts[name]
            rel = expert.sample(cond, gen)[0]
            chunks[name] = processing.to_absolute(rel, now_pose, expert.normalizer)

        ts = processing.action_timestamps(t, cfg)
        actions = chunks[active]
        sw = cfg.switching
        if sw.blend_s > 0 and self._last_chunk is not None and self.switching.switch_time is not None:
            actions = blend_chunks(self._last_chunk[0], self._last_chunk[1], ts, actions, self.switching.switch_time, sw.blend_s)
        self._last_chunk = (ts, actions)
        mask = self.switching.mask(gate)
        extra = {}
        if len(chunks) == 2:
            extra = {f"actions_{k}": v for k, v in chunks.items()}
            extra["actions_mixed"] = np.where(mask[:, None], chunks["support"], chunks["base"])  # the paper's per-step mix
        gains = self.switching.gains(t, {k: ex.gains for k, ex in self.experts.items()})
        return PolicyOutput(actions=actions, timestamps=ts, expert=active, gate=gate, mask=mask, gains=gains,
                            switched=self.switching.switched, extra=extra)

    def _support_condition(self, window, z_vision, now_pose) -> torch.Tensor:
        cfg = self.cfg
        support = self.experts["support"]
        start = None
        if cfg.support_start_pose == "switch":
            start = self._support_start if self._support_start is not None else now_pose
        sbatch = processing.window_to_batch(window, cfg, support.normalizer, start_pose=start, device=self.device)
        return support.condition(z_vision, sbatch["state"])

    # ------------------------------------------------------------------ persistence
    def save_pretrained(self, path: str | os.PathLike) -> Path:
        from safetensors.torch import save_file

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            cfg = self.cfg.to_dict()
            for name, ex in self.experts.items():
                cfg[name]["gains"] = ex.gains.to_dict()  # resolved gains, so a profile change cannot alter a checkpoint
            meta = {"format": FORMAT, "config": cfg}
            vision = self.encoder.vision
            if vision is not None:  # rebuild the backbone from its config, no hub access on load
                meta["weights_origin"] = cfg["encoder"]["weights"]
                cfg["encoder"]["weights"] = None
                cfg["encoder"]["dino_overrides"] = _dino_config_dict(vision.backbone.config)
            (tmp / "config.json").write_text(json.dumps(meta, indent=2))
            modules = {"encoder": self.encoder, **{f"expert_{k}": v for k, v in self.experts.items()}}
            if self.router is not None:
                modules["router"] = self.router
            for fname, module in modules.items():
                tensors = {k: v.detach().float().contiguous().cpu() if v.is_floating_point() else v.detach().contiguous().cpu()
                           for k, v in module.state_dict().items()}
                save_file(tensors, str(tmp / f"{fname}.safetensors"), metadata={"format": FORMAT})
            for name, ex in self.experts.items():
                ex.normalizer.save(tmp / f"normalizer_{name}.json")
            if path.exists():
                old = path.with_name(f".{path.name}.old")
                if old.exists():
                    shutil.rmtree(old)
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old)
            else:
                os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu") -> "BridgePolicy":
        from safetensors.torch import load_file

        path = Path(path)
        if not (path / "config.json").is_file() and (path / "policy" / "config.json").is_file():
            path = path / "policy"  # a `bridge train` output folder
        cfg_file = path / "config.json"
        if not cfg_file.is_file():
            raise BridgeError(f"{path}: not a policy checkpoint (no config.json)")
        try:
            meta = json.loads(cfg_file.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{cfg_file}: not valid JSON ({exc})") from None
        if meta.get("format") != FORMAT:
            raise ConfigError(f"{cfg_file}: format {meta.get('format')!r}, expected {FORMAT!r}")
        cfg = PolicyConfig.from_dict(meta["config"])
        names = ["base"] + (["support"] if cfg.support is not None else [])
        normalizers = {}
        for name in names:
            f = path / f"normalizer_{name}.json"
            if not f.is_file():
                raise BridgeError(f"{path}: missing {f.name}")
            normalizers[name] = Normalizer.load(f)
        policy = cls(cfg, normalizers)
        modules = {"encoder": policy.encoder, **{f"expert_{k}": v for k, v in policy.experts.items()}}
        if policy.router is not None:
            modules["router"] = policy.router
        for fname, module in modules.items():
            f = path / f"{fname}.safetensors"
            if not f.is_file():
                raise BridgeError(f"{path}: missing {f.name}")
            try:
                state = load_file(str(f), device=str(map_location))
                module.load_state_dict(state, strict=True)
            except (RuntimeError, OSError, ValueError) as exc:
                raise BridgeError(f"{f}: cannot load weights ({str(exc).splitlines()[0]})") from None
        policy.to(map_location)
        policy.eval()
        policy.set_inference(cfg.precision)
        return policy


def _dino_config_dict(config) -> dict:
    d = config.to_dict()
    for k in ("architectures", "transformers_version", "_name_or_path", "model_type", "torch_dtype", "dtype", "_attn_implementation_autoset"):
        d.pop(k, None)
    return d
