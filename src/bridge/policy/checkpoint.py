"""A BridgePolicy checkpoint folder (no pickles), written whole or not at all.

``config.json`` (format, policy config with each expert's resolved gains), ``encoder.safetensors``,
``expert_<name>.safetensors``, ``router.safetensors``, and per expert its processor:
``processor_<name>.json`` (the declared pre/post-processing steps) and ``normalizer_<name>.json``
(their fitted statistics).  Format-1 folders (written before processors were saved, with the window
fields at the top level of the config) load unchanged: their processors are the ones the config
implies.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from bridge.atomic_io import atomic_dir, write_json_atomic
from bridge.errors import BridgeError, ConfigError
from bridge.policy.config import PolicyConfig
from bridge.policy.processor import ExpertProcessor

FORMAT = "bridge-policy/2"
READABLE = ("bridge-policy/1", FORMAT)


def _modules(policy) -> dict:
    modules = {"encoder": policy.encoder, **{f"expert_{k}": v for k, v in policy.experts.items()}}
    if policy.router is not None:
        modules["router"] = policy.router
    return modules


def save(policy, path: str | os.PathLike) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    with atomic_dir(path) as tmp:
        cfg = policy.cfg.to_dict()
        meta = {"format": FORMAT, "config": cfg}
        vision = policy.encoder.vision
        if vision is not None:  # rebuild the backbone from its config, no hub access on load
            meta["weights_origin"] = cfg["encoder"]["weights"]
            cfg["encoder"]["weights"] = None
            cfg["encoder"]["dino_overrides"] = _dino_config_dict(vision.backbone.config)
        write_json_atomic(tmp / "config.json", meta)
        for fname, module in _modules(policy).items():
            tensors = {k: (v.detach().float() if v.is_floating_point() else v.detach()).contiguous().cpu()
                       for k, v in module.state_dict().items()}
            save_file(tensors, str(tmp / f"{fname}.safetensors"), metadata={"format": FORMAT})
        for name, ex in policy.experts.items():
            ex.processor.save(tmp, name)
    return path


def load(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu"):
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
    if meta.get("format") not in READABLE:
        raise ConfigError(f"{cfg_file}: format {meta.get('format')!r}, expected one of {', '.join(READABLE)}")
    cfg = PolicyConfig.from_dict(meta["config"])
    names = ["base"] + (["support"] if cfg.support is not None else [])
    processors = {name: ExpertProcessor.load(path, name, cfg) for name in names}
    policy = cls(cfg, processors=processors)
    for fname, module in _modules(policy).items():
        f = path / f"{fname}.safetensors"
        if not f.is_file():
            raise BridgeError(f"{path}: missing {f.name}")
        try:
            module.load_state_dict(load_file(str(f), device=str(map_location)), strict=True)
        except (RuntimeError, OSError, ValueError) as exc:
            raise BridgeError(f"{f}: cannot load weights ({str(exc).splitlines()[0]})") from None
    policy.to(map_location)
    policy.eval()
    policy.set_inference(cfg.precision)
    return policy


def _dino_config_dict(config) -> dict:
    d = config.to_dict()
    for k in ("architectures", "transformers_version", "_name_or_path", "model_type", "torch_dtype", "dtype",
              "_attn_implementation_autoset"):
        d.pop(k, None)
    return d
