"""Configuration of a BRIDGE policy: plain dataclasses with a JSON round trip.

Every default is the paper's (appendix table; see docs/model.md).  ``mode="lowdim"`` replaces the
DINOv2 + Perceiver path by a scene-state tokeniser for the CPU sim benchmark.  A single-expert
baseline (teleop-only, naive mix, base-only) is a ``PolicyConfig`` with ``support=None`` and
``router=None``.  The window geometry is one :class:`bridge.data.schema.WindowSpec` (``window``),
read by the sampler, the observation history and the server; each expert's gains are a
:class:`bridge.control.gains.Gains`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from bridge.control.gains import Gains, profile
from bridge.data.features import state_dim as _state_dim
from bridge.data.schema import WindowSpec
from bridge.dataclass_build import build_dataclass
from bridge.errors import ConfigError, DataError
from bridge.models.diffusion import HeadConfig

MODES = ("rgb", "lowdim")


@dataclass
class EncoderConfig:
    """Shared observation encoder: produces Z_vision (M x D)."""

    dim: int = 384                              # D, the latent dimension (DINOv2 ViT-S width)
    weights: str | None = "facebook/dinov2-small"  # hub id or local folder; None = random init
    image_size: int = 518
    cls_only: bool = False                       # ablation: CLS token instead of all patch tokens
    freeze: bool = False                         # the paper fine-tunes the backbone ...
    lr: float = 5e-5                             # ... with its own learning rate
    dino_overrides: dict[str, Any] | None = None  # Dinov2Config fields for random init (tests)
    n_queries: int = 16                          # M, Perceiver-IO queries
    perceiver_blocks: int = 2
    n_heads: int = 6
    mlp_ratio: float = 4.0
    # low-dim mode: scene_state (To, scene_dim) -> tokens, used directly as Z_vision
    scene_dim: int = 0                           # 0 = no scene tokens (state tokens only)
    scene_tokens_per_frame: int = 1


@dataclass
class AdapterConfig:
    """Latent adapter phi: Z_state x Z_vision -> Z_latent (n_tokens x D)."""

    n_tokens: int = 4                            # 4 x 384 = the "384 x 4" conditioning
    n_blocks: int = 2
    n_heads: int = 6
    mlp_ratio: float = 4.0


@dataclass
class ExpertConfig:
    """One diffusion expert: its adapter, its head and the controller gains it is executed with."""

    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    # files: {"profile": name} or {"stiffness", "damping"}
    gains: Gains = field(default_factory=lambda: profile("teleop"))
    target: str = "observed"                     # action target it was trained on: observed | desired
    # support only: what phi_s reads. "latent": the frozen base Z_latent (Stage 2, pi_s(phi_s(Z_latent)));
    # "raw": (Z_vision, Z_state) like phi_b (the inference equation's reading).
    reads: str = "latent"
    # the EE-frame force in this expert's state (null: the policy's use_force).  A support expert
    # reading the raw state may read it where the base cannot: teleoperated segments are recorded
    # on the robot, which measures the wrench, while handheld demos have none.
    use_force: bool | None = None


def support_expert_config() -> ExpertConfig:
    return ExpertConfig(head=HeadConfig(down_dims=[96, 192, 384]), target="desired", adapter=AdapterConfig(n_blocks=1))


@dataclass
class RouterConfig:
    dim: int = 384
    hidden: int = 384                            # = d_cond (appendix)
    per_step: bool = True                        # g_{t:t+H}; False = one probability per chunk


@dataclass
class SwitchingConfig:
    eta: float = 0.5                             # hard-switch threshold on the gate
    debounce_s: float = 0.25                     # gate > eta continuously this long -> support
    exit_rule: str = "debounce"                  # "debounce": gate <= eta_exit for exit_debounce_s;
    #                                              "hysteresis": leave at once when gate < eta_exit
    eta_exit: float | None = None                # None: eta (debounce) or 0.3 (hysteresis)
    exit_debounce_s: float | None = None         # None: debounce_s
    gate_index: int = 0                          # which step of g_{t:t+H} drives the switch (0 = now)
    ramp_s: float = 0.0                          # smooth option: gain ramp duration at a switch (0 = hard)
    blend_s: float = 0.0                         # smooth option: action blend window at a switch (0 = hard)
    pin: str | None = None                       # "base" | "support": that expert throughout, whatever the
    #                                              gate (evaluating one expert alone, e.g. support from its start)
    # ask for a new chunk when a pending switch's debounce would end (PolicyOutput.decide_by), not
    # only at the replanning period: the debounce is judged at policy calls, so at a call every
    # 0.8 s a switch otherwise waits for the second call after the gate first rose
    call_at_decision: bool = False

    def exit_threshold(self) -> float:
        if self.eta_exit is not None:
            return self.eta_exit
        return 0.3 if self.exit_rule == "hysteresis" else self.eta

    def exit_duration(self) -> float:
        return self.debounce_s if self.exit_debounce_s is None else self.exit_debounce_s


@dataclass
class PolicyConfig:
    mode: str = "rgb"                            # rgb | lowdim
    window: WindowSpec = field(default_factory=WindowSpec)  # horizons, steps, fps, latency
    use_force: bool = False
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    base: ExpertConfig = field(default_factory=ExpertConfig)
    support: ExpertConfig | None = field(default_factory=support_expert_config)
    router: RouterConfig | None = field(default_factory=RouterConfig)
    switching: SwitchingConfig = field(default_factory=SwitchingConfig)
    compute_both: bool = False                   # analysis: denoise the inactive expert too
    precision: str = "fp32"                      # inference precision of the heads: auto | fp32 | bf16
    support_start_pose: str = "switch"           # "switch": support window starts at the switch pose; "episode"
    name: str = "bridge"

    @property
    def action_dim(self) -> int:
        return 10

    @property
    def state_dim(self) -> int:
        return _state_dim(self.use_force)

    def expert_force(self, expert: str) -> bool:
        """Whether expert ``expert`` ("base" or "support") reads the force in its state."""
        ex = self.support if expert == "support" else self.base
        own = None if ex is None else ex.use_force
        return self.use_force if own is None else bool(own)

    def expert_state_dim(self, expert: str) -> int:
        return _state_dim(self.expert_force(expert))

    @property
    def reads_force(self) -> bool:
        """Some expert reads the force, so every window must carry it."""
        return self.use_force or any(self.expert_force(e) for e in ("base", "support"))

    def observation_keys(self) -> dict[str, list]:
        """Every key (and its shape, -1: any size) a window for this policy must carry."""
        scene = self.encoder.scene_dim if self.mode == "lowdim" else 0
        return self.window.observation_keys(self.reads_force, scene, images=self.mode == "rgb")

    def validate(self) -> PolicyConfig:
        def bad(field_name: str, msg: str):
            raise ConfigError(f"policy config: {field_name}: {msg}")

        if self.mode not in MODES:
            bad("mode", f"{self.mode!r} is not one of {MODES}")
        if self.precision not in ("auto", "fp32", "bf16"):
            bad("precision", f"{self.precision!r} is not auto, fp32 or bf16")
        if self.support_start_pose not in ("switch", "episode"):
            bad("support_start_pose", f"{self.support_start_pose!r} is not 'switch' or 'episode'")
        for name, ex in (("base", self.base), ("support", self.support)):
            if ex is None:
                continue
            levels = len(ex.head.down_dims)
            if self.window.action_horizon % (2 ** (levels - 1)):
                bad(f"{name}.head.down_dims",
                    f"action_horizon {self.window.action_horizon} must be divisible by 2^{levels - 1}")
            if any(d % ex.head.n_groups for d in ex.head.down_dims):
                bad(f"{name}.head.down_dims", f"{ex.head.down_dims} not divisible by n_groups={ex.head.n_groups}")
            if ex.reads not in ("latent", "raw"):
                bad(f"{name}.reads", f"{ex.reads!r} is not 'latent' or 'raw'")
            if name == "base" and ex.use_force is not None and bool(ex.use_force) != self.use_force:
                bad("base.use_force", "the base reads the policy's state: set policy.use_force instead")
            if (name == "support" and ex.reads == "latent" and ex.use_force is not None
                    and bool(ex.use_force) != self.expert_force("base")):
                bad("support.use_force", "a support expert reading Z_latent reads the base's state; "
                                         "its own force input needs support.reads: raw")
            if self.encoder.dim % ex.adapter.n_heads:
                bad(f"{name}.adapter.n_heads", f"encoder.dim {self.encoder.dim} not divisible by {ex.adapter.n_heads}")
        if self.router is not None and self.support is None:
            bad("router", "a router needs a support expert")
        sw = self.switching
        if sw.exit_rule not in ("debounce", "hysteresis"):
            bad("switching.exit_rule", f"{sw.exit_rule!r} is not 'debounce' or 'hysteresis'")
        if not 0.0 < sw.eta < 1.0:
            bad("switching.eta", f"{sw.eta} must be in (0, 1)")
        if sw.exit_threshold() > sw.eta:
            bad("switching.eta_exit", f"{sw.exit_threshold()} must not exceed eta {sw.eta}")
        if min(sw.debounce_s, sw.exit_duration(), sw.ramp_s, sw.blend_s) < 0:
            bad("switching", "durations must be >= 0")
        if not 0 <= sw.gate_index < self.window.action_horizon:
            bad("switching.gate_index", f"{sw.gate_index} outside the horizon {self.window.action_horizon}")
        if sw.pin not in (None, "base", "support"):
            bad("switching.pin", f"{sw.pin!r} is not null, 'base' or 'support'")
        if sw.pin == "support" and self.support is None:
            bad("switching.pin", "'support' needs a support expert")
        return self

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        """From the JSON of :meth:`to_dict`; the flat window fields of format-1 files (``fps``,
        ``action_horizon`` ... at the top level) are read into ``window``."""
        if isinstance(d, dict) and any(k in d for k in WINDOW_FIELDS):
            window = {**(d.get("window") or {}), **{k: d[k] for k in WINDOW_FIELDS if k in d}}
            d = {**{k: v for k, v in d.items() if k not in WINDOW_FIELDS}, "window": window}
        return _build(cls, d, "policy").validate()

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"policy config: not valid JSON ({exc})") from None
        return cls.from_dict(d)

    @classmethod
    def lowdim(cls, scene_dim: int, **kw) -> PolicyConfig:
        """The CPU benchmark's policy: no images, scene tokens stand in for Z_vision."""
        cfg = cls(mode="lowdim", encoder=EncoderConfig(weights=None, scene_dim=scene_dim), **kw)
        return cfg.validate()


WINDOW_FIELDS = tuple(f.name for f in dataclasses.fields(WindowSpec))


def gains_from_dict(d: Any, where: str = "gains") -> Gains:
    """``{"profile": name}`` or ``{"stiffness": [...], "damping": [...]}`` (damping optional)."""
    if isinstance(d, Gains):
        return d
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected {{'profile': name}} or {{'stiffness', 'damping'}}, got {d!r}")
    try:
        return profile(d["profile"]) if "profile" in d else Gains.from_dict(d)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _window(d: Any, where: str) -> WindowSpec:
    try:
        return build_dataclass(WindowSpec, d, where)
    except DataError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _build(cls, d, where: str):
    if not isinstance(d, dict):
        raise ConfigError(f"policy config: {where}: expected an object, got {type(d).__name__}")
    try:
        return build_dataclass(cls, d, where, hooks={Gains: gains_from_dict, WindowSpec: _window})
    except ConfigError as exc:
        raise ConfigError(f"policy config: {exc}") from None
