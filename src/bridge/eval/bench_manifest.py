"""A bench directory's ``manifest.json``: what the bench was started with, checked on every resume.

It records the preset, tasks, seed, command, the training config of every stage and the package
versions.  A resume with another preset or seed, a preset whose fields changed, or training configs
that changed is refused: the finished units on disk were made with the old ones.
"""

from __future__ import annotations

import json
import platform
import time
from typing import TYPE_CHECKING

from bridge.atomic_io import write_json_atomic
from bridge.errors import ConfigError
from bridge.eval.presets import TASKS

if TYPE_CHECKING:
    from bridge.eval.bench import BenchOptions

MANIFEST = "manifest.json"


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("bridge-policy", "torch", "numpy", "mujoco", "diffusers", "zarr", "scikit-learn", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def manifest(opts: BenchOptions, training_config: dict | None) -> dict:
    return {
        "preset": opts.preset.to_dict(),
        "tasks": list(opts.tasks),
        "seed": opts.seed,
        "command": opts.command,
        "studies": list(opts.studies),
        "training_config": training_config,
        "versions": package_versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def check_or_write_manifest(opts: BenchOptions, training_config: dict | None) -> dict:
    """Write the manifest of a new bench, or check a resumed one against it (and note the resume)."""
    path = opts.out / MANIFEST
    new = manifest(opts, training_config)
    if not path.exists():
        write_json_atomic(path, new)
        return new
    old = json.loads(path.read_text())
    if old.get("preset", {}).get("name") != opts.preset.name or old.get("seed") != opts.seed:
        raise ConfigError(
            f"{path}: this directory holds a bench with preset {old.get('preset', {}).get('name')!r} "
            f"seed {old.get('seed')}; resume it with the same --preset/--seed or choose another --out")
    old_p, new_p = old.get("preset", {}), new["preset"]
    changed = sorted(k for k in old_p if old_p[k] != new_p.get(k))  # fields added since are fine
    if changed:
        raise ConfigError(f"{path}: preset {opts.preset.name!r} changed since this bench started "
                          f"({', '.join(changed)}); use another --out")
    from bridge.training.config import ExperimentConfig

    as_json = lambda d: json.loads(json.dumps(d or {}))  # noqa: E731  (tuples read back as lists)
    default, now = as_json(ExperimentConfig().to_dict()), as_json(new["training_config"])
    drift = changed_leaves(old.get("training_config") or {}, now, {stage: default for stage in now})
    if drift:
        more = f" and {len(drift) - 3} more" if len(drift) > 3 else ""
        raise ConfigError(f"{path}: the training configs changed since this bench started "
                          f"({', '.join(drift[:3])}{more}); its finished trainings used the old ones, "
                          f"so use another --out")
    old["preset"] = {**new_p, **old_p}
    old["tasks"] = sorted(set(old.get("tasks", [])) | set(opts.tasks), key=TASKS.index)
    old.setdefault("resumed", []).append({"at": new["created"], "command": opts.command, "versions": new["versions"]})
    write_json_atomic(path, old)
    return old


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
