"""Training configuration: plain dataclasses, loaded from YAML presets or files.

Every default is the paper's (appendix table, see docs/training.md).  A config file holds the
sections ``stage``, ``policy`` (a :class:`bridge.policy.config.PolicyConfig`), ``sampler``,
``train`` and ``router``; keys left out keep their defaults, unknown keys are an error naming the
file and the dotted field.  Presets ship in ``bridge/configs/{paper,cpu,cpu_rgb}/<stage>.yaml`` and are
named ``"paper/base"``, ``"cpu/router"``...
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from bridge.atomic_io import write_text_atomic
from bridge.data.normalizer import ACTION_NORM, ACTION_ROT6D
from bridge.dataclass_build import build_dataclass
from bridge.errors import ConfigError
from bridge.policy.config import PolicyConfig

STAGES = ("base", "support", "router", "teleop", "mix")
PRESET_DIR = Path(__file__).resolve().parent.parent / "configs"


@dataclass
class OptimConfig:
    """AdamW with two parameter groups (encoder / the rest), linear warmup then cosine decay."""

    lr: float = 5e-4
    encoder_lr: float = 5e-5  # used when the policy's encoder is fine-tuned
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    weight_decay: float = 1e-6
    warmup_steps: int = 1000
    schedule: str = "cosine"  # cosine | constant (both after the warmup)
    grad_clip: float = 1.0  # max global L2 norm; 0 disables


@dataclass
class EMAConfig:
    """Exponential moving average of the weights, as in Diffusion Policy (frozen params copied).

    decay(step) = clamp(1 - (1 + step / inv_gamma) ** -power, min_decay, max_decay).
    """

    enabled: bool = True
    power: float = 0.75
    inv_gamma: float = 1.0
    min_decay: float = 0.0
    max_decay: float = 0.9999
    update_after_step: int = 0


@dataclass
class LoggingConfig:
    every_steps: int = 10  # CSV row (and tensorboard/wandb point) every N steps; always at the end
    tensorboard: bool = False
    wandb: bool = False
    wandb_project: str = "bridge-policy"
    progress_bar: bool = True


@dataclass
class TrainConfig:
    batch_size: int = 64  # per process
    epochs: int = 300
    max_steps: int | None = None  # overrides epochs when set
    val_fraction: float = 0.1  # by episode
    val_every_steps: int = 0  # 0: once per epoch
    val_batches: int = 8
    checkpoint_every_steps: int = 1000
    keep_checkpoints: int = 2
    seed: int = 0
    precision: str = "auto"  # auto (bf16 mixed where the hardware runs it natively, else fp32) | bf16 | fp32
    num_workers: int = 0
    num_threads: int | None = None  # torch CPU threads (None: torch's default); 1 on a busy shared CPU
    device: str = "auto"  # auto | cpu | cuda
    optim: OptimConfig = field(default_factory=OptimConfig)
    ema: EMAConfig = field(default_factory=EMAConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)


@dataclass
class KnnConfig:
    """kNN pseudo-labelling (bridge.training.knn)."""

    k: int = 16
    epsilon: float = 0.75  # base latents with max cosine to the support bank above this are dropped
    eta_rho: float = 0.0  # label = sigma+ - sigma- > eta_rho
    use_privileged: bool = True  # concatenate the pose relative to the episode start (labelling only)
    privileged_weight: float = 1.0
    center: bool = False  # subtract the mean latent of both banks before the cosine (paper: no)
    # auto: bf16 for banks >= 16k rows where the CPU runs it natively, else faiss's exact search where
    # installed, else fp32 | bf16 (certified exact labels) | fp32 | faiss (IndexFlatIP, exact fp32)
    precision: str = "auto"
    chunk_mb: int = 256  # bound on one similarity block


@dataclass
class RouterTrainConfig:
    """Stage 3: distil the kNN labels into the router with BCE."""

    knn: KnnConfig = field(default_factory=KnnConfig)
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    val_fraction: float = 0.1
    targets: str = "future"  # future: step j's target is the label of the frame t + j*action_step; broadcast: one label
    extract_batch_size: int = 256


@dataclass
class SamplerSection:
    """Sampler options that are not horizons (those live in ``policy`` and travel with the checkpoint)."""

    latency_steps: int = 0
    image_size: int | None = None  # None: policy.encoder.image_size in rgb mode
    jitter: bool = True  # the paper's colour jitter during training
    mask_path: str | None = None  # gripper-body mask
    validate: bool = True
    action_rot6d: str = "identity"  # "range": normalise the action's rot6d like positions (SamplerConfig)
    action_norm: str = "global"  # "per_step": one action range per chunk step (SamplerConfig)


@dataclass
class ExperimentConfig:
    stage: str = "base"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    sampler: SamplerSection = field(default_factory=SamplerSection)
    train: TrainConfig = field(default_factory=TrainConfig)
    router: RouterTrainConfig = field(default_factory=RouterTrainConfig)
    # support expert stiffness when the support episodes record none (else the metadata's)
    support_stiffness: list[float] | None = None
    source: str = ""  # where it was loaded from (filled by load_config)

    def validate(self) -> ExperimentConfig:
        where = self.source or "config"
        if self.stage not in STAGES:
            raise ConfigError(f"{where}: stage: {self.stage!r} is not one of {STAGES}")
        t = self.train
        for name, ok in (("train.batch_size", t.batch_size >= 1), ("train.epochs", t.epochs >= 1),
                         ("train.max_steps", t.max_steps is None or t.max_steps >= 1),
                         ("train.val_fraction", 0.0 <= t.val_fraction < 1.0),
                         ("train.checkpoint_every_steps", t.checkpoint_every_steps >= 1),
                         ("train.keep_checkpoints", t.keep_checkpoints >= 1),
                         ("train.num_threads", t.num_threads is None or t.num_threads >= 1),
                         ("train.precision", t.precision in ("auto", "bf16", "fp32")),
                         ("train.device", t.device in ("auto", "cpu", "cuda")),
                         ("train.optim.schedule", t.optim.schedule in ("cosine", "constant")),
                         ("train.optim.warmup_steps", t.optim.warmup_steps >= 0),
                         ("train.ema.max_decay", 0.0 <= t.ema.min_decay <= t.ema.max_decay <= 1.0),
                         ("router.knn.k", self.router.knn.k >= 1),
                         ("router.knn.precision", self.router.knn.precision in ("auto", "bf16", "fp32", "faiss")),
                         ("router.targets", self.router.targets in ("future", "broadcast")),
                         ("router.steps", self.router.steps >= 1),
                         ("sampler.action_rot6d", self.sampler.action_rot6d in ACTION_ROT6D),
                         ("sampler.action_norm", self.sampler.action_norm in ACTION_NORM)):
            if not ok:
                raise ConfigError(f"{where}: {name}: invalid value {_get(self, name)!r}")
        if self.support_stiffness is not None and len(self.support_stiffness) != 6:
            raise ConfigError(f"{where}: support_stiffness: expected 6 values, got {len(self.support_stiffness)}")
        try:
            self.policy.validate()
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        return self

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("source")
        return d


def _get(obj, dotted: str):
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


# ---------------------------------------------------------------------- building from dicts
def _policy_hook(value, where: str) -> PolicyConfig:
    try:
        return _policy_from_partial(value or {}, where)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _build(cls, data: Any, where: str):
    """``cls`` from a (possibly partial) dict; errors name the dotted field."""
    return build_dataclass(cls, data, where, hooks={PolicyConfig: _policy_hook}, skip=("source",))


def _policy_from_partial(d: dict, where: str) -> PolicyConfig:
    """A PolicyConfig from a partial dict: defaults merged under the given keys, recursively."""
    if not isinstance(d, dict):
        raise ConfigError(f"expected a mapping, got {type(d).__name__}")
    base = PolicyConfig().to_dict()
    # the lowdim mode's encoder defaults (no weights) unless the file says otherwise
    if d.get("mode") == "lowdim":
        base["encoder"]["weights"] = None
    merged = merge_overrides(base, d)
    return PolicyConfig.from_dict(merged)


# Mappings that are one value: gains given as stiffness alone must not keep the default's damping.
REPLACED_WHOLE = ("gains",)


def merge_overrides(defaults: Any, override: Any) -> Any:
    """``override`` deep-merged onto ``defaults`` (dicts merge key by key; anything else replaces)."""
    if isinstance(defaults, dict) and isinstance(override, dict):
        out = dict(defaults)
        for k, v in override.items():
            merge = k in defaults and k not in REPLACED_WHOLE
            out[k] = merge_overrides(defaults.get(k), v) if merge else v
        return out
    return override


def config_from_dict(d: dict, source: str = "config") -> ExperimentConfig:
    cfg = _build(ExperimentConfig, d, source)
    cfg.source = source
    return cfg.validate()


def preset_names() -> list[str]:
    return sorted(f"{p.parent.name}/{p.stem}" for p in PRESET_DIR.glob("*/*.yaml"))


def resolve_config_path(path_or_preset: str | Path) -> Path:
    p = Path(path_or_preset)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return p
    preset = PRESET_DIR / f"{path_or_preset}.yaml"
    if preset.exists():
        return preset
    if p.exists():
        return p
    raise ConfigError(f"config {str(path_or_preset)!r}: no such file and no such preset "
                      f"(presets: {', '.join(preset_names())})")


def load_config(path_or_preset: str | Path, overrides: dict | None = None) -> ExperimentConfig:
    """Load a YAML config file or a preset name (``"cpu/base"``, ``"paper/router"``)."""
    path = resolve_config_path(path_or_preset)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    if overrides:
        data = merge_overrides(data, overrides)
    return config_from_dict(data, str(path))


def save_config(cfg: ExperimentConfig, path: str | Path) -> Path:
    path = Path(path)
    return write_text_atomic(path, yaml.safe_dump(_plain(cfg.to_dict()), sort_keys=False))


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def changed_leaves(old: dict, new: dict, default: dict | None = None, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested config dicts.  A key the old run did not
    record (a field added to the code since) counts as its code default there."""
    out = []
    default = default if isinstance(default, dict) else {}
    for k in new:
        name = f"{prefix}{k}"
        if k in old:
            a = old[k]
        elif k in default:
            a = default[k]
        else:
            continue
        b = new[k]
        if isinstance(a, dict) and isinstance(b, dict):
            out += changed_leaves(a, b, default.get(k), name + ".")
        elif a != b:
            out.append(name)
    return out
