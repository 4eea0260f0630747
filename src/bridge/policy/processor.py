"""One expert's pre- and post-processing: declared steps, saved beside the weights.

``preprocess`` turns an observation window (keys from :mod:`bridge.data.schema`) into the batch of
one the networks read; ``postprocess`` turns the expert's normalised relative chunk into absolute,
timestamped actions.  Each step is a small object with a name and a JSON config, so a checkpoint
states how its inputs were made (``processor_<expert>.json``; the fitted statistics stay in
``normalizer_<expert>.json``) and the run time rebuilds exactly that pipeline.  What the policy
config already defines (window geometry, observation keys, force, scene width) is not repeated in
the processor file: it is bound from the config when the processor is loaded.

The feature arithmetic is :mod:`bridge.data.features`, the functions the training sampler calls,
so training and run time cannot drift apart.

preprocess:  check_window -> state_features (rot6d, relative to now / start) -> scene -> image
             (resize, gripper mask; no colour jitter at inference) -> normalize -> to_batch
postprocess: unnormalize -> relative_to_absolute -> timestamps
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bridge.atomic_io import write_json_atomic
from bridge.data import features, images
from bridge.data.normalizer import Normalizer
from bridge.data.schema import POS, RGB, ROT, SCENE, START_POSE, WindowSpec, check_window
from bridge.errors import ConfigError, DataError

FORMAT = "bridge-processor/1"


def current_pose(window: Mapping[str, np.ndarray]) -> np.ndarray:
    """(6,) the newest observed pose of the window: the frame actions are relative to."""
    return np.concatenate([np.asarray(window[POS])[-1], np.asarray(window[ROT])[-1]]).astype(np.float64)


# ---------------------------------------------------------------------- preprocessing steps
@dataclass
class CheckWindow:
    """Every key the policy needs, with its shape, finite (``bridge.data.schema.check_window``)."""

    keys: dict[str, list]
    name = "check_window"

    def __call__(self, data: dict) -> dict:
        check_window(data["window"], self.keys)
        return data


@dataclass
class StateFeatures:
    """Poses relative to the current pose (pos3 + rot6d), orientation vs the start pose (rot6d),
    gripper [, force]; ``data["start_pose"]`` (the support expert's switch pose) overrides the window's."""

    use_force: bool = False
    name = "state_features"

    def __call__(self, data: dict) -> dict:
        window = data["window"]
        if data.get("start_pose") is not None:
            window = {**window, START_POSE: np.asarray(data["start_pose"])}
        data["inputs"]["state"] = features.state_features(window, use_force=self.use_force)
        return data


@dataclass
class SceneInput:
    """Low-dim scene state (To, scene_dim), as recorded."""

    scene_dim: int
    name = "scene"

    def __call__(self, data: dict) -> dict:
        scene = np.asarray(data["window"][SCENE], dtype=np.float32)
        if scene.shape[-1] != self.scene_dim:
            raise DataError(f"observation window: key={SCENE}: dimension {scene.shape[-1]}, "
                            f"the policy needs {self.scene_dim}")
        data["inputs"]["scene"] = scene
        return data


@dataclass
class ImageInput:
    """The last ``horizon`` wrist images -> (Ti, 3, h, w) float in [0, 1]: optional resize and
    gripper-body mask as in training; colour jitter is a training augmentation and never runs here."""

    horizon: int = 1
    size: int | None = None
    mask_path: str | None = None
    name = "image"

    def __post_init__(self):
        self._mask = images.ImageMask.from_file(self.mask_path) if self.mask_path else None

    def __call__(self, data: dict) -> dict:
        img = np.asarray(data["window"][RGB])
        if img.ndim == 3:
            img = img[None]
        img = img[-self.horizon:]
        x = torch.as_tensor(img).movedim(-1, -3).float()
        if img.dtype == np.uint8:
            x = x / 255.0
        if self.size is not None:
            x = images.resize(x, self.size)
        if self._mask is not None:
            x = self._mask.apply(x)
        data["inputs"]["image"] = x
        return data


@dataclass
class Normalize:
    """Affine normalisation of the low-dim inputs with the expert's fitted statistics."""

    normalizer: Normalizer
    keys: tuple[str, ...] = ("state", "scene")
    name = "normalize"

    def __call__(self, data: dict) -> dict:
        for k in self.keys:
            if k in data["inputs"]:
                data["inputs"][k] = self.normalizer.normalize(k, data["inputs"][k])
        return data


@dataclass
class ToBatch:
    """float32 tensors with a batch axis of one on the policy's device."""

    name = "to_batch"

    def __call__(self, data: dict) -> dict:
        device = data.get("device", "cpu")
        data["batch"] = {k: torch.as_tensor(v, dtype=torch.float32).to(device)[None] for k, v in data["inputs"].items()}
        return data


# ---------------------------------------------------------------------- postprocessing steps
@dataclass
class Unnormalize:
    normalizer: Normalizer
    name = "unnormalize"

    def __call__(self, data: dict) -> dict:
        data["action"] = self.normalizer.unnormalize("action", data["action"].detach().float().cpu().numpy())
        return data


@dataclass
class RelativeToAbsolute:
    """(H, 10) relative to the window's current pose -> absolute pos3 + rotvec3 + gripper (H, 7)."""

    name = "relative_to_absolute"

    def __call__(self, data: dict) -> dict:
        pose, grip = features.relative_to_actions(current_pose(data["window"]), data["action"])
        data["action"] = np.concatenate([pose, grip[:, None]], axis=-1)
        return data


@dataclass
class Timestamps:
    """Execution time of each step: t + (latency + j * action_step) / fps."""

    window: WindowSpec
    name = "timestamps"

    def __call__(self, data: dict) -> dict:
        data["timestamps"] = self.window.action_times(data["t"])
        return data


STEPS = {cls.name: cls for cls in (CheckWindow, StateFeatures, SceneInput, ImageInput, Normalize, ToBatch,
                                   Unnormalize, RelativeToAbsolute, Timestamps)}
# Step fields the policy config defines: bound from it on load, never written to the processor file.
FROM_POLICY = {
    "check_window": lambda c: {"keys": c.observation_keys()},
    "state_features": lambda c: {"use_force": c.use_force},
    "scene": lambda c: {"scene_dim": c.encoder.scene_dim},
    "image": lambda c: {"horizon": c.window.image_horizon},
    "timestamps": lambda c: {"window": c.window},
}
FROM_STATE = ("normalizer",)  # the fitted statistics: normalizer_<expert>.json


def _step_config(step, policy_cfg) -> dict:
    bound = set(FROM_POLICY[step.name](policy_cfg)) if step.name in FROM_POLICY else set()
    cfg = {"step": step.name}
    for k, v in vars(step).items():
        if not (k.startswith("_") or k in FROM_STATE or k in bound):
            cfg[k] = list(v) if isinstance(v, tuple) else v
    return cfg


def _build_step(saved: Mapping[str, Any], normalizer: Normalizer, policy_cfg, where: str):
    kw = dict(saved)
    name = kw.pop("step", None)
    if name not in STEPS:
        raise ConfigError(f"{where}: unknown processor step {name!r} (known: {', '.join(STEPS)})")
    if name in ("normalize", "unnormalize"):
        kw["normalizer"] = normalizer
    if name == "normalize" and "keys" in kw:
        kw["keys"] = tuple(kw["keys"])
    kw.update(FROM_POLICY[name](policy_cfg) if name in FROM_POLICY else {})
    try:
        return STEPS[name](**kw)
    except (TypeError, DataError) as exc:
        raise ConfigError(f"{where}: step {name!r}: {exc}") from None


# ---------------------------------------------------------------------- the processor
@dataclass
class ExpertProcessor:
    """Declared pre/post-processing of one expert; the policy calls ``preprocess`` and ``postprocess``."""

    normalizer: Normalizer
    cfg: Any = field(repr=False)  # the PolicyConfig the steps are bound to
    pre: list = field(default_factory=list)
    post: list = field(default_factory=list)

    @classmethod
    def for_policy(cls, cfg, normalizer: Normalizer | None = None, image_size: int | None = None,
                   mask_path: str | None = None) -> ExpertProcessor:
        """The steps a :class:`~bridge.policy.config.PolicyConfig` implies (what format-1 checkpoints
        did); ``image_size`` and ``mask_path`` repeat the sampler's image settings at run time."""
        normalizer = normalizer or identity_normalizer(cfg)
        pre: list = [CheckWindow(cfg.observation_keys()), StateFeatures(cfg.use_force)]
        if cfg.mode == "lowdim" and cfg.encoder.scene_dim > 0:
            pre.append(SceneInput(cfg.encoder.scene_dim))
        if cfg.mode == "rgb":
            pre.append(ImageInput(cfg.window.image_horizon, image_size, mask_path))
        pre += [Normalize(normalizer), ToBatch()]
        post = [Unnormalize(normalizer), RelativeToAbsolute(), Timestamps(cfg.window)]
        return cls(normalizer, cfg, pre, post)

    @property
    def steps(self) -> list[str]:
        return [s.name for s in self.pre + self.post]

    def preprocess(self, window: Mapping[str, np.ndarray], start_pose: np.ndarray | None = None,
                   device: torch.device | str = "cpu", check: bool = True) -> dict[str, torch.Tensor]:
        """Window -> batch of one (``state``, ``scene``, ``image``: the sampler's keys)."""
        data = {"window": window, "start_pose": start_pose, "device": device, "inputs": {}}
        for step in self.pre:
            if check or step.name != "check_window":
                data = step(data)
        return data["batch"]

    def postprocess(self, rel_norm: torch.Tensor, window: Mapping[str, np.ndarray],
                    t: float) -> tuple[np.ndarray, np.ndarray]:
        """Normalised relative chunk (H, 10) -> absolute actions (H, 7) float64 and their timestamps (H,)."""
        data = {"window": window, "t": float(t), "action": rel_norm}
        for step in self.post:
            data = step(data)
        return data["action"], data["timestamps"]

    # ------------------------------------------------------------------ persistence
    def save(self, folder: str | os.PathLike, expert: str) -> None:
        folder = Path(folder)
        self.normalizer.save(folder / f"normalizer_{expert}.json")
        write_json_atomic(folder / f"processor_{expert}.json", {
            "format": FORMAT, "normalizer": f"normalizer_{expert}.json",
            "preprocess": [_step_config(s, self.cfg) for s in self.pre],
            "postprocess": [_step_config(s, self.cfg) for s in self.post]})

    @classmethod
    def load(cls, folder: str | os.PathLike, expert: str, cfg) -> ExpertProcessor:
        """``processor_<expert>.json`` with its normalizer; a checkpoint without one (format 1) gets
        the steps its policy config implies."""
        folder = Path(folder)
        f = folder / f"processor_{expert}.json"
        if not f.is_file():
            norm = folder / f"normalizer_{expert}.json"
            if not norm.is_file():
                raise DataError(f"{folder}: missing {norm.name}")
            return cls.for_policy(cfg, Normalizer.load(norm))
        try:
            d = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{f}: not valid JSON ({exc})") from None
        if d.get("format") != FORMAT:
            raise ConfigError(f"{f}: format {d.get('format')!r}, expected {FORMAT!r}")
        normalizer = Normalizer.load(folder / d.get("normalizer", f"normalizer_{expert}.json"))
        pre = [_build_step(s, normalizer, cfg, f"{f}: preprocess[{i}]") for i, s in enumerate(d.get("preprocess", []))]
        post = [_build_step(s, normalizer, cfg, f"{f}: postprocess[{i}]")
                for i, s in enumerate(d.get("postprocess", []))]
        return cls(normalizer, cfg, pre, post)


def merge_normalizers(inputs: Normalizer, actions: Normalizer) -> Normalizer:
    """A support expert's normaliser: the base's input statistics (state, scene) with its own
    action statistics, because the support expert reads inputs through the shared (base-fitted)
    encoder and adapter."""
    params = {k: v for k, v in inputs.params.items() if k != "action"}
    if "action" not in actions:
        raise DataError("merge_normalizers: the action normaliser has no 'action' key")
    params["action"] = actions.params["action"]
    return Normalizer(params)


def identity_normalizer(cfg) -> Normalizer:
    dims = {"state": cfg.state_dim, "action": cfg.action_dim}
    if cfg.encoder.scene_dim > 0:
        dims["scene"] = cfg.encoder.scene_dim
    return Normalizer.identity(dims)
