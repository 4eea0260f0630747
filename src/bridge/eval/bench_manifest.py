"""A bench directory's ``manifest.json``: what the bench was started with, checked on every resume.

It records the preset, tasks, seed, training seeds, command, the training config of every stage, the
package versions and the code: the git commit of the package's checkout and whether the package's
tracked files had uncommitted changes.  A resume with another preset or seed, a preset whose fields
changed, or training configs that changed is refused: the finished units on disk were made with the
old ones.  So is a resume whose code differs from the code that produced the finished parts (every
ledger entry carries the commit it was made with), unless ``allow_code_change``; ``commits`` then lists
every commit that contributed.  With ``redo_changed`` a changed stage config is not refused: the
parts made with the old one, and those built on them (:data:`STAGE_PARTS`), are removed and redone,
and the manifest's ``redone`` says what, why and when.  So is a change of the preset's rollout fields
alone (:data:`ROLLOUT_FIELDS`, e.g. the replanning period, for every task or in a task's entry): the
parts of the tasks it reaches that were made by rolling a policy out (:data:`ROLLOUT_PARTS`) are
redone and the trainings are kept.  Code is compared by the package directory's
git tree, so committing results (or anything outside the package) between resumes is not a code change.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import subprocess
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.atomic_io import write_json_atomic
from bridge.errors import ConfigError
from bridge.eval.presets import TASKS
from bridge.training.config import changed_leaves

if TYPE_CHECKING:
    from bridge.eval.bench import BenchOptions

MANIFEST = "manifest.json"

# What a stage's training config reaches in a bench: the trainings of these stages (a support expert
# is trained on the frozen base, a router on both) ...
STAGE_REACHES: dict[str, tuple[str, ...]] = {
    "base": ("base", "support", "router"), "support": ("support", "router"), "router": ("router",),
    "teleop": ("teleop",), "mix": ("mix",)}
# ... and every part built on a checkpoint of those stages, as ledger keys below ``<task>/`` and an
# optional ``seed<k>/`` (shell patterns; the studies' variants share the prefix): evaluations, and
# for the router also its analysis, its held-out metrics, the takeover segments its switch hands
# over and the support expert trained on them.
STAGE_PARTS: dict[str, tuple[str, ...]] = {
    "base": ("eval/base_handheld*",), "support": ("eval/support_alone*",),
    "router": ("eval/bridge*", "analysis", "router", "data/support_takeover", "train/support_takeover"),
    "teleop": ("eval/base_teleop*",), "mix": ("eval/naive_mix*",)}

# Preset fields that change only how a trained policy is rolled out, never a dataset or a training
# (max_episode_s also bounds the scripted demonstrators' own runs) ...
ROLLOUT_FIELDS = ("replan_period_s", "max_fault_retries", "max_episode_s")
# ... and the parts a rollout makes: every evaluation (the studies' variants included) and the
# takeover segments the router's rollouts hand over, with what was trained on them
ROLLOUT_PARTS = ("eval/*", "data/support_takeover*", "train/support_takeover*", "train/router_takeover*")


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("bridge-policy", "torch", "numpy", "mujoco", "diffusers", "zarr", "scikit-learn", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _git(cwd: Path, *args: str) -> str | None:
    try:
        r = subprocess.run(["git", "-C", str(cwd), *args], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def code_version() -> dict:
    """The code a bench part is made with: ``commit`` (``git rev-parse HEAD`` of the checkout holding
    the package), ``code_tree`` (the git tree of the package directory at that commit: what resumes
    compare), ``dirty`` (uncommitted changes to the package's tracked files).  All None, with a
    ``note``, when the package is not in a git checkout (e.g. installed from a wheel)."""
    import bridge

    pkg = Path(bridge.__file__).resolve().parent
    top = _git(pkg, "rev-parse", "--show-toplevel")
    commit = _git(pkg, "rev-parse", "HEAD") if top else None
    if not commit:
        return {"commit": None, "code_tree": None, "dirty": None,
                "note": f"{pkg} is not in a git checkout: the code version is unknown"}
    rel = pkg.relative_to(Path(top).resolve()).as_posix()
    status = _git(pkg, "status", "--porcelain", "--untracked-files=no", "--", ".")
    return {"commit": commit, "code_tree": _git(pkg, "rev-parse", f"HEAD:{rel}"),
            "dirty": None if status is None else bool(status)}


def parts_by_commit(entries: dict) -> dict:
    """Ledger keys per commit that produced them (``"unknown"``: parts recorded without one)."""
    out: dict[str, list[str]] = {}
    for key, e in sorted(entries.items()):
        if e.get("output") is None and "commit" not in e:
            continue  # bookkeeping entries (e.g. time matching), not work
        out.setdefault(e.get("commit") or "unknown", []).append(key)
    return out


def note_parts(out: Path) -> None:
    """Write into the manifest's ``commits`` which ledger parts each commit produced."""
    from bridge.eval.ledger import Ledger

    path = Path(out) / MANIFEST
    if not path.exists():
        return
    m = json.loads(path.read_text())
    parts = parts_by_commit(Ledger(out).entries)
    listed = {c.get("commit") for c in m.get("commits", [])}
    m["commits"] = [*m.get("commits", []), *({"commit": c, "dirty": None, "first_used": None}
                                            for c in parts if c != "unknown" and c not in listed)]
    for c in m["commits"]:
        c["parts"] = parts.get(c.get("commit") or "unknown", [])
    if "unknown" in parts:
        m["parts_without_commit"] = parts["unknown"]
    write_json_atomic(path, m)


def check_code(path: Path, entries: dict, code: dict, allow_code_change: bool) -> None:
    """Refuse to resume parts made by other code (by package tree, else by commit) unless allowed."""
    if allow_code_change or not code.get("commit"):
        return
    key = "code_tree" if code.get("code_tree") else "commit"
    others = sorted({e[key] for e in entries.values() if e.get(key) and e[key] != code[key]})
    if others:
        made = sorted({e.get("commit") for e in entries.values() if e.get(key) in others and e.get("commit")})
        raise ConfigError(f"{path}: finished parts were made by other code (commit "
                          f"{', '.join(c[:12] for c in made)}; now {code['commit'][:12]}); rerun with "
                          "--allow-code-change to mix them, or use another --out")


def manifest(opts: BenchOptions, training_config: dict | None, code: dict | None = None) -> dict:
    code = code_version() if code is None else code
    return {
        "preset": opts.preset.to_dict(),
        "tasks": list(opts.tasks),
        "seed": opts.seed,
        "train_seeds": list(opts.seeds),
        "command": opts.command,
        "studies": list(opts.studies),
        "training_config": training_config,
        "versions": package_versions(),
        "code": code,
        "commits": [_commit_record(code, time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))],
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _commit_record(code: dict, at: str) -> dict:
    return {"commit": code.get("commit"), "dirty": code.get("dirty"), "first_used": at}


def check_or_write_manifest(opts: BenchOptions, training_config: dict | None, code: dict | None = None) -> dict:
    """Write the manifest of a new bench, or check a resumed one against it (and note the resume)."""
    from bridge.eval.ledger import Ledger

    path = opts.out / MANIFEST
    new = manifest(opts, training_config, code)
    code = new["code"]
    if not path.exists():
        write_json_atomic(path, new)
        return new
    old = json.loads(path.read_text())
    if old.get("preset", {}).get("name") != opts.preset.name or old.get("seed") != opts.seed:
        raise ConfigError(
            f"{path}: this directory holds a bench with preset {old.get('preset', {}).get('name')!r} "
            f"seed {old.get('seed')}; resume it with the same --preset/--seed or choose another --out")
    old_p, new_p = old.get("preset", {}), new["preset"]
    # a field added since the bench started counts as its default there
    defaults = {f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
                for f in dataclasses.fields(type(opts.preset)) if f.default is not dataclasses.MISSING
                or f.default_factory is not dataclasses.MISSING}
    as_json = lambda d: json.loads(json.dumps(d))  # noqa: E731  (tuples read back as lists)
    old_full = {k: (old_p[k] if k in old_p else as_json(defaults.get(k, new_p[k]))) for k in new_p}
    changed = sorted(k for k in new_p if old_full[k] != new_p[k])
    rollout_tasks = rollout_changes(old_full, new_p) if changed else None
    redo_rollouts = rollout_tasks is not None and getattr(opts, "redo_changed", False)
    if changed and not redo_rollouts:
        raise ConfigError(f"{path}: preset {opts.preset.name!r} changed since this bench started "
                          f"({', '.join(changed)}); use another --out"
                          + (", or --redo-changed to redo its evaluations with the new values"
                             if rollout_tasks is not None else ""))
    from bridge.training.config import ExperimentConfig

    default, now = as_json(ExperimentConfig().to_dict()), as_json(new["training_config"] or {})
    drift = changed_leaves(old.get("training_config") or {}, now, {stage: default for stage in now})
    if drift and not getattr(opts, "redo_changed", False):
        more = f" and {len(drift) - 3} more" if len(drift) > 3 else ""
        raise ConfigError(f"{path}: the training configs changed since this bench started "
                          f"({', '.join(drift[:3])}{more}); its finished trainings used the old ones, "
                          f"so use another --out, or --redo-changed to redo what they made")
    check_code(path, Ledger(opts.out).entries, code, getattr(opts, "allow_code_change", False))
    if redo_rollouts:
        keys = [k for k in matching_parts(Ledger(opts.out).entries, ROLLOUT_PARTS + ("demonstrator",))
                if k.split("/", 1)[0] in rollout_tasks
                and ("max_episode_s" in rollout_tasks[k.split("/", 1)[0]] or not k.endswith("/demonstrator"))]
        dropped = forget_parts(opts.out, keys, unfinished_names=("support_takeover*", "router_takeover*"),
                               tasks=rollout_tasks)
        old.setdefault("redone", []).append({
            "at": new["created"], "preset_changed": {k: [old_full[k], new_p[k]] for k in changed},
            "tasks": sorted(rollout_tasks, key=TASKS.index), "parts": dropped, "commit": code.get("commit")})
        old_p = {**old_p, **{k: new_p[k] for k in changed}}
    if drift:
        stages = sorted({d.split(".", 1)[0] for d in drift})
        dropped = forget_stage_parts(opts.out, stages)
        was = old.get("training_config") or {}
        old.setdefault("redone", []).append({"at": new["created"], "stages": stages, "changed": drift,
                                             "parts": dropped, "commit": code.get("commit"),
                                             "old_training_config": {st: was.get(st) for st in stages}})
        old["training_config"] = new["training_config"]
    old["preset"] = {**new_p, **old_p}
    old["tasks"] = sorted(set(old.get("tasks", [])) | set(opts.tasks), key=TASKS.index)
    seen = list(old.get("train_seeds", [old.get("seed")]))
    old["train_seeds"] = seen + [s for s in opts.seeds if s not in seen]
    commits = old.setdefault("commits", [])
    if code.get("commit") and all(c.get("commit") != code["commit"] for c in commits):
        commits.append(_commit_record(code, new["created"]))
    old.setdefault("resumed", []).append({"at": new["created"], "command": opts.command, "versions": new["versions"],
                                          "commit": code.get("commit"), "dirty": code.get("dirty")})
    write_json_atomic(path, old)
    return old


def rollout_changes(old: dict, new: dict) -> dict[str, list[str]] | None:
    """Per task, the :data:`ROLLOUT_FIELDS` whose value for it (its ``tasks`` entry, else the
    preset's) differs between two presets (``to_dict``), for the tasks where one does; None when a
    field that is not a rollout field differs too."""
    strip = lambda d: {k: v for k, v in d.items() if k not in ROLLOUT_FIELDS}  # noqa: E731
    old_tasks, new_tasks = old.get("tasks") or {}, new.get("tasks") or {}
    others = lambda tasks: {t: strip(v) for t, v in tasks.items() if strip(v)}  # noqa: E731
    if strip({**old, "tasks": None}) != strip({**new, "tasks": None}) or others(old_tasks) != others(new_tasks):
        return None
    out = {}
    for t in TASKS:
        fields = [f for f in ROLLOUT_FIELDS
                  if old_tasks.get(t, {}).get(f, old.get(f)) != new_tasks.get(t, {}).get(f, new.get(f))]
        if fields:
            out[t] = fields
    return out


def _part(key: str) -> str | None:
    """A ledger key's part below ``<task>/`` and an optional ``seed<k>/`` (None for a bench-wide key)."""
    import re

    m = re.fullmatch(r"[^/]+/(?:seed\d+/)?(.+)", key)
    return m.group(1) if m else None


def matching_parts(entries: dict, patterns) -> list[str]:
    """The ledger keys whose :func:`_part` matches a shell pattern."""
    import fnmatch

    return sorted(k for k in entries if (part := _part(k)) is not None
                  and any(fnmatch.fnmatchcase(part, p) for p in patterns))


def stage_parts(entries: dict, stages) -> list[str]:
    """The ledger keys in ``entries`` made with one of ``stages``' configs or built on what was: the
    trainings of every stage they reach (by the stage each training recorded, else by its name's
    first word) and the parts of :data:`STAGE_PARTS` of those stages."""
    reached = {r for st in stages for r in STAGE_REACHES.get(st, (st,))}
    out = set(matching_parts(entries, [p for st in reached for p in STAGE_PARTS.get(st, ())]))
    for key in matching_parts(entries, ("train/*",)):  # trainings by the stage they recorded, else their name
        if (entries[key].get("stage") or _part(key)[6:].split("_", 1)[0]) in reached:
            out.add(key)
    return sorted(out)


def forget_stage_parts(out: Path, stages) -> list[str]:
    """Remove the parts made with ``stages``' configs (:func:`stage_parts`) so the bench redoes them.

    Each output (a training's whole checkpoint folder, whose saved state a retraining would otherwise
    resume; an evaluation with its per-trial progress) is first renamed aside, which is atomic, then
    the ledger forgets the keys, then the renamed copies are deleted: a crash at any point leaves
    either the old part, still counted, or nothing at its path.  Unfinished trainings of the stages
    reached (a checkpoint folder without its policy) go too: a resume would continue them."""
    from bridge.eval.ledger import Ledger

    reached = {r for st in stages for r in STAGE_REACHES.get(st, (st,))}
    return forget_parts(out, stage_parts(Ledger(Path(out)).entries, stages), reached)


def forget_parts(out: Path, keys: list[str], unfinished_stages=(), unfinished_names=(), tasks=None) -> list[str]:
    """Remove the parts ``keys`` (their outputs, then their ledger entries) so the bench redoes them,
    with every unfinished training (of ``tasks``, default all) of ``unfinished_stages`` or whose
    checkpoint folder's name matches a pattern of ``unfinished_names``; see :func:`forget_stage_parts`."""
    import fnmatch

    import yaml

    from bridge.eval.ledger import Ledger, remove_path

    out = Path(out)
    ledger = Ledger(out)
    reached = set(unfinished_stages)
    aside = []
    for key in keys:
        rel = ledger.entries[key].get("output")
        if rel is None:
            continue
        p = out / rel
        if "/train/" in f"/{key}" and p.parent.name == key.rsplit("/", 1)[-1]:
            p = p.parent  # ckpt/<name>/policy -> ckpt/<name>, with train/ (the resume state)
        for q in (p, p.with_name(f"{p.stem}.trials.json")) if p.suffix == ".json" else (p,):
            trash = q.with_name(f".{q.name}.redone")
            remove_path(trash)
            if q.exists():
                q.rename(trash)
                aside.append(trash)
    # an unfinished training of a reached stage (not in the ledger) would be resumed with the new config
    for cfg in [*out.glob("*/ckpt/*/config.yaml"), *out.glob("*/seed*/ckpt/*/config.yaml")]:
        if tasks is not None and cfg.relative_to(out).parts[0] not in tasks:
            continue
        try:
            stage = (yaml.safe_load(cfg.read_text()) or {}).get("stage")
        except yaml.YAMLError:
            continue
        named = any(fnmatch.fnmatchcase(cfg.parent.name, p) for p in unfinished_names)
        if (stage in reached or named) and not (cfg.parent / "policy").exists():
            trash = cfg.parent.with_name(f".{cfg.parent.name}.redone")
            remove_path(trash)
            cfg.parent.rename(trash)
            aside.append(trash)
    ledger.forget(keys)
    for trash in aside:
        remove_path(trash)
    return keys
