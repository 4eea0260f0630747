"""One expert's pre- and post-processing: declared steps, saved beside the weights.

``preprocess`` turns an observation window (keys from :mod:`bridge.data.schema`) into the batch of
one the networks read; ``postprocess`` turns the expert's normalised relative chunk into absolute,
timestamped actions.  Each step is a small object with a name and a JSON config, so a checkpoint
states how its inputs were made (``processor_<expert>.json``; the fitted statistics stay in
``normalizer_<expert>.json``, a gripper mask in ``mask_<expert>.png``) and the run time rebuilds
exactly that pipeline.  What the policy config already defines (window geometry, observation keys,
force, scene width) is not repeated in the processor file: it is bound from the config when the
processor is loaded.

The feature arithmetic is :mod:`bridge.data.features`, the functions the training sampler calls,
so training and run time cannot drift apart.

preprocess:  check_window -> state_features (rot6d, relative to now / start) -> scene -> image (the
             sampler's ImageTransform: resize, gripper mask; no colour jitter) -> normalize -> to_batch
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
    """The last ``horizon`` wrist images -> (Ti, 3, h, w) float in [0, 1] through the training
    sampler's :class:`~bridge.data.images.ImageTransform` with ``train=False``: the same resize and
    gripper-body mask; colour jitter is a training augmentation and never runs here.

    Saved as ``{"size": ..., "mask": "mask_<expert>.png"}``: the mask itself travels in the
    checkpoint folder (at source resolution, as the sampler held it), never as a path on the
    training machine.  ``mask_path`` is read from processor files written before masks were copied.
    """

    horizon: int = 1
    size: int | list[int] | None = None
    mask: images.ImageMask | None = field(default=None, repr=False)
    name = "image"

    def __post_init__(self):
        if isinstance(self.size, (list, tuple)):
            self.size = [int(v) for v in self.size]
        self._transform = images.ImageTransform(self.size, jitter=None, mask=self.mask)

    def __call__(self, data: dict) -> dict:
        img = np.asarray(data["window"][RGB])
        if img.ndim == 3:
            img = img[None]
        data["inputs"]["image"] = self._transform(img[-self.horizon:], train=False)
        return data

    def same_settings(self, other: ImageInput | None) -> bool:
        if other is None or self.size != other.size:
            return False
        return self.mask is None and other.mask is None or self.mask is not None and self.mask.equals(other.mask)

    def saved_config(self, folder: Path, expert: str) -> dict:
        """This step's entry in ``processor_<expert>.json``; writes the mask file beside it."""
        mask = None
        if self.mask is not None:
            mask = f"mask_{expert}.png"
            self.mask.save(folder / mask)
        return {"step": self.name, "size": self.size, "mask": mask}

    @classmethod
    def from_saved(cls, kw: dict, folder: Path) -> ImageInput:
        kw = dict(kw)
        mask, legacy = kw.pop("mask", None), kw.pop("mask_path", None)
        if mask is not None:
            if not isinstance(mask, str) or Path(mask).name != mask:
                raise DataError(f"mask {mask!r} must be a file name inside the checkpoint folder")
            kw["mask"] = images.ImageMask.from_file(folder / mask)
        elif legacy is not None:
            kw["mask"] = images.ImageMask.from_file(legacy)
        return cls(**kw)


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


_STATE_STEPS = ("state_features", "normalize", "to_batch")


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
# Step fields the policy config defines (for expert e): bound from it on load, never written to the
# processor file.
FROM_POLICY = {
    "check_window": lambda c, e: {"keys": c.observation_keys()},
    "state_features": lambda c, e: {"use_force": c.expert_force(e)},
    "scene": lambda c, e: {"scene_dim": c.encoder.scene_dim},
    "image": lambda c, e: {"horizon": c.window.image_horizon},
    "timestamps": lambda c, e: {"window": c.window},
}
FROM_STATE = ("normalizer",)  # the fitted statistics: normalizer_<expert>.json


def _step_config(step, policy_cfg, folder: Path, expert: str) -> dict:
    """A step's saved settings: what neither the policy config nor the normaliser holds."""
    if hasattr(step, "saved_config"):
        return step.saved_config(folder, expert)
    bound = set(FROM_POLICY[step.name](policy_cfg, expert)) if step.name in FROM_POLICY else set()
    cfg = {"step": step.name}
    for k, v in vars(step).items():
        if not (k.startswith("_") or k in FROM_STATE or k in bound):
            cfg[k] = list(v) if isinstance(v, tuple) else v
    return cfg


def _build_step(saved: Mapping[str, Any], normalizer: Normalizer, policy_cfg, where: str, folder: Path,
                expert: str):
    kw = dict(saved)
    name = kw.pop("step", None)
    if name not in STEPS:
        raise ConfigError(f"{where}: unknown processor step {name!r} (known: {', '.join(STEPS)})")
    if name in ("normalize", "unnormalize"):
        kw["normalizer"] = normalizer
    if name == "normalize" and "keys" in kw:
        kw["keys"] = tuple(kw["keys"])
    kw.update(FROM_POLICY[name](policy_cfg, expert) if name in FROM_POLICY else {})
    cls = STEPS[name]
    try:
        return cls.from_saved(kw, folder) if hasattr(cls, "from_saved") else cls(**kw)
    except (TypeError, DataError, ConfigError) as exc:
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
                   mask_path: str | os.PathLike | None = None, *,
                   transform: images.ImageTransform | None = None, expert: str = "base") -> ExpertProcessor:
        """The steps a :class:`~bridge.policy.config.PolicyConfig` implies for ``expert`` (what format-1
        checkpoints did).  ``transform``, the training sampler's ``ImageTransform``, gives the image
        step its resize and mask (not its jitter); ``image_size`` and ``mask_path`` give them one by one."""
        normalizer = normalizer or identity_normalizer(cfg, expert)
        pre: list = [CheckWindow(cfg.observation_keys()), StateFeatures(cfg.expert_force(expert))]
        if cfg.mode == "lowdim" and cfg.encoder.scene_dim > 0:
            pre.append(SceneInput(cfg.encoder.scene_dim))
        if cfg.mode == "rgb":
            if transform is not None:
                image_size, mask = transform.size, transform.mask
            else:
                mask = images.ImageMask.from_file(mask_path) if mask_path else None
            pre.append(ImageInput(cfg.window.image_horizon, image_size, mask))
        pre += [Normalize(normalizer), ToBatch()]
        post = [Unnormalize(normalizer), RelativeToAbsolute(), Timestamps(cfg.window)]
        return cls(normalizer, cfg, pre, post)

    @property
    def steps(self) -> list[str]:
        return [s.name for s in self.pre + self.post]

    @property
    def image_step(self) -> ImageInput | None:
        return next((s for s in self.pre if isinstance(s, ImageInput)), None)

    def preprocess(self, window: Mapping[str, np.ndarray], start_pose: np.ndarray | None = None,
                   device: torch.device | str = "cpu", state_only: bool = False) -> dict[str, torch.Tensor]:
        """Window -> batch of one (``state``, ``scene``, ``image``: the sampler's keys).

        ``state_only``: only the state (a support expert's conditioning: the window is already
        checked and the shared encoder already read its scene / images)."""
        data = {"window": window, "start_pose": start_pose, "device": device, "inputs": {}}
        for step in self.pre:
            if not state_only or step.name in _STATE_STEPS:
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
            "preprocess": [_step_config(s, self.cfg, folder, expert) for s in self.pre],
            "postprocess": [_step_config(s, self.cfg, folder, expert) for s in self.post]})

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
            return cls.for_policy(cfg, Normalizer.load(norm), expert=expert)
        try:
            d = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{f}: not valid JSON ({exc})") from None
        if d.get("format") != FORMAT:
            raise ConfigError(f"{f}: format {d.get('format')!r}, expected {FORMAT!r}")
        normalizer = Normalizer.load(folder / d.get("normalizer", f"normalizer_{expert}.json"))
        pre = [_build_step(s, normalizer, cfg, f"{f}: preprocess[{i}]", folder, expert)
               for i, s in enumerate(d.get("preprocess", []))]
        post = [_build_step(s, normalizer, cfg, f"{f}: postprocess[{i}]", folder, expert)
                for i, s in enumerate(d.get("postprocess", []))]
        return cls(normalizer, cfg, pre, post)


def merge_normalizers(inputs: Normalizer, actions: Normalizer) -> Normalizer:
    """A support expert's normaliser: the base's input statistics (state, scene) with its own
    action statistics, because the support expert reads inputs through the shared (base-fitted)
    encoder and adapter.  A state with more dimensions than the base's (the force, which the base
    does not read) takes those extra dimensions' statistics from ``actions``' own state."""
    params = {k: v for k, v in inputs.params.items() if k != "action"}
    if "action" not in actions:
        raise DataError("merge_normalizers: the action normaliser has no 'action' key")
    params["action"] = actions.params["action"]
    own, base = actions.params.get("state"), params.get("state")
    if own is not None and base is not None and np.shape(own["scale"])[-1] > np.shape(base["scale"])[-1]:
        n = np.shape(base["scale"])[-1]
        params["state"] = {f: np.concatenate([np.asarray(v), np.asarray(own[f])[..., n:]], axis=-1)
                           for f, v in base.items() if f in own}
    return Normalizer(params)


def identity_normalizer(cfg, expert: str = "base") -> Normalizer:
    dims = {"state": cfg.expert_state_dim(expert), "action": cfg.action_dim}
    if cfg.encoder.scene_dim > 0:
        dims["scene"] = cfg.encoder.scene_dim
    return Normalizer.identity(dims)
