"""`bridge bench`: datasets -> four trained methods -> paper-protocol evaluation -> report.

Per task, in order (each step a ledger entry, so an interrupted bench resumes where it stopped):

1. datasets: held-out ``eval`` teleop episodes (phase labels; also give the mean full-teleop
   duration), ``base`` handheld and ``support`` segments in the paper's Table 1 ratio, then the
   full-teleop set sized by collection time to match base + support;
2. training: base -> support (base frozen) -> router = BRIDGE; base architecture on full teleop;
   base architecture on handheld + support naively mixed;
3. evaluation of ``base_handheld``, ``naive_mix``, ``bridge``, ``base_teleop`` on the same fixed
   trial seeds (per-trial results saved as they finish);
4. analysis: dataset statistics, collection time, router metrics on the held-out set, epsilon and
   eta sweeps, desired-vs-observed tracking, support coverage;
5. ``results.json`` + ``report.md`` + CSVs + figures (re-written after every task).

``DIR/manifest.json`` records the preset, seeds, command, training config and package versions.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from bridge.errors import BridgeError, ConfigError
from bridge.eval import report as report_mod
from bridge.eval.ledger import Ledger, staged_output
from bridge.eval.presets import TASKS, Preset, get_preset
from bridge.eval.stats import TrialResult, aggregate

METHODS = report_mod.METHODS
SMOOTH_S = 0.25  # ramp and blend duration of the smooth-switching study (s), as long as the debounce
DATASET_SEEDS = {"eval": 1, "base": 2, "support": 3, "full_teleop": 4}
DATASET_KIND = {"eval": "eval", "base": "handheld", "support": "support", "full_teleop": "teleop"}


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class BenchOptions:
    out: Path
    tasks: tuple[str, ...]
    preset: Preset
    seed: int = 0
    command: str = ""
    studies: tuple[str, ...] = ()
    progress: bool = True
    threads: int | None = 1  # torch intra-op threads for data and training (None: torch's default);
    # rollouts always use one (rollout.evaluate)
    overrides: dict = field(default_factory=dict)  # e.g. {"max_teleop": 5} for tests


# ---------------------------------------------------------------------------------- manifest


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("bridge-policy", "torch", "numpy", "mujoco", "diffusers", "zarr", "scikit-learn", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _manifest(opts: BenchOptions, training_config: dict | None) -> dict:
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


def _check_or_write_manifest(opts: BenchOptions, training_config: dict | None) -> dict:
    path = opts.out / "manifest.json"
    new = _manifest(opts, training_config)
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("preset", {}).get("name") != opts.preset.name or old.get("seed") != opts.seed:
            raise ConfigError(
                f"{path}: this directory holds a bench with preset {old.get('preset', {}).get('name')!r} "
                f"seed {old.get('seed')}; resume it with the same --preset/--seed or choose another --out")
        if old.get("preset") != new["preset"]:
            raise ConfigError(f"{path}: preset {opts.preset.name!r} changed since this bench started; use another --out")
        old["tasks"] = sorted(set(old.get("tasks", [])) | set(opts.tasks), key=TASKS.index)
        old.setdefault("resumed", []).append({"at": new["created"], "command": opts.command, "versions": new["versions"]})
        report_mod.write_json_atomic(path, old)
        return old
    report_mod.write_json_atomic(path, new)
    return new


# ------------------------------------------------------------------------------- parts (lazy)


def training_config(preset: Preset, stage: str, seed: int = 0, progress: bool = True):
    """``configs/<preset.config>/<stage>.yaml`` with the preset's step count (and batch size)."""
    from bridge.training.config import load_config

    steps = preset.steps.get(stage)
    train: dict = {"seed": int(seed), "logging": {"progress_bar": bool(progress)}}
    over: dict = {"train": train}
    if preset.batch_size is not None:
        train["batch_size"] = int(preset.batch_size)
    if steps is not None:
        if stage == "router":
            over["router"] = {"steps": int(steps)}
        else:
            train["max_steps"] = int(steps)
            base = load_config(f"{preset.config}/{stage}").train
            train["checkpoint_every_steps"] = int(max(1, min(base.checkpoint_every_steps, steps)))
            if base.val_every_steps:
                train["val_every_steps"] = int(max(1, min(base.val_every_steps, steps)))
            if base.optim.warmup_steps > steps // 5:  # tiny runs: keep a warm-up shorter than the run
                train["optim"] = {"warmup_steps": int(steps // 5)}
    return load_config(f"{preset.config}/{stage}", overrides=over)


def _config_as_dict(cfg) -> dict | None:
    to_dict = getattr(cfg, "to_dict", None)
    return to_dict() if to_dict is not None else None


# ------------------------------------------------------------------------------------ stages


class Bench:
    """One bench directory: runs (or resumes) the pipeline for the requested tasks."""

    def __init__(self, opts: BenchOptions):
        self.opts = opts
        self.out = Path(opts.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ledger = Ledger(self.out)
        self.preset = opts.preset
        self.timings: dict[str, float] = {}

    # -- helpers
    def _step(self, key: str, fn: Callable[[], tuple[Path | None, dict]], label: str):
        """Run ``fn`` unless the ledger says ``key`` is done; returns the recorded entry."""
        if self.ledger.done(key):
            _say(f"[bench] {label}: done earlier, skipped ({key})")
            return self.ledger.get(key)
        _say(f"[bench] {label} ...")
        t0 = time.perf_counter()
        output, info = fn()
        dt = time.perf_counter() - t0
        self.ledger.record(key, output, dt, **(info or {}))
        self.timings[key] = dt
        _say(f"[bench] {label}: {dt:.1f} s")
        return self.ledger.get(key)

    def task_dir(self, task: str) -> Path:
        return self.out / task

    def seed_for(self, task: str, what: str) -> int:
        return self.opts.seed * 100_000 + TASKS.index(task) * 1000 + DATASET_SEEDS.get(what, 0) * 10

    # -- 1. datasets
    def dataset(self, task: str, role: str, n: int) -> Path:
        from bridge.sim import demos

        final = self.task_dir(task) / "data" / f"{role}.zarr"

        def make():
            with staged_output(final) as tmp:
                rep = demos.generate(task, DATASET_KIND[role], int(n), self.seed_for(task, role), str(tmp),
                                     progress=self.opts.progress)
            if getattr(rep, "kept", n) < n:
                raise BridgeError(f"{task}: the {DATASET_KIND[role]} demonstrator kept {rep.kept} of {n} demos "
                                  f"in {rep.attempts} attempts (outcomes {getattr(rep, 'outcomes', {})})")
            return final, {"n": int(n), "kind": DATASET_KIND[role], "seed": self.seed_for(task, role),
                           "attempts": getattr(rep, "attempts", None), "wall_s": getattr(rep, "wall_s", None)}

        self._step(f"{task}/data/{role}", make, f"{task}: generate {n} {DATASET_KIND[role]} demos ({role})")
        return final

    def datasets(self, task: str) -> dict[str, Path]:
        p = self.preset
        n_base, n_support = p.counts(task)
        paths = {
            "eval": self.dataset(task, "eval", p.eval_demos),
            "base": self.dataset(task, "base", n_base),
            "support": self.dataset(task, "support", n_support),
        }
        n_tele, budget = self.time_matched_teleop(paths)
        paths["full_teleop"] = self.dataset(task, "full_teleop", n_tele)
        if f"{task}/time_match" not in self.ledger.entries:
            self.ledger.record(f"{task}/time_match", None, 0.0, budget_s=budget, n_teleop=n_tele,
                               mean_full_teleop_s=self._mean_full, max_teleop=self.opts.overrides.get("max_teleop", p.max_teleop))
        return paths

    def time_matched_teleop(self, paths) -> tuple[int, float]:
        """Full-teleop demos that fit the base + support collection time (the paper's time matching)."""
        d = {r: episode_durations(paths[r]) for r in ("eval", "base", "support")}
        budget = float(d["base"].sum() + d["support"].sum())
        mean_full = float(d["eval"].mean()) if d["eval"].size else 1.0
        self._mean_full = mean_full
        n = max(2, int(round(budget / max(mean_full, 1e-6))))
        cap = self.opts.overrides.get("max_teleop", self.preset.max_teleop)
        return (min(n, cap) if cap else n), budget

    # -- 2. training
    def train(self, task: str, stage: str, fn: Callable[[object, Path], str]) -> Path:
        out_dir = self.task_dir(task) / "ckpt" / stage

        def run():
            cfg = training_config(self.preset, stage, self.opts.seed, self.opts.progress)
            ckpt = Path(fn(cfg, out_dir))
            return ckpt, {"steps": self.preset.steps.get(stage)}

        entry = self._step(f"{task}/train/{stage}", run,
                           f"{task}: train {stage} ({self.preset.steps.get(stage)} steps)")
        return self.out / entry["output"]

    def trainings(self, task: str, data: dict[str, Path]) -> dict[str, Path]:
        from bridge.training import stages

        base, sup, tele = [str(data["base"])], [str(data["support"])], [str(data["full_teleop"])]
        ck = {}
        ck["base"] = self.train(task, "base", lambda cfg, d: stages.train_base(cfg, base, str(d), resume=True))
        ck["support"] = self.train(task, "support",
                                   lambda cfg, d: stages.train_support(cfg, str(ck["base"]), sup, str(d), resume=True))
        ck["router"] = self.train(task, "router", lambda cfg, d: stages.train_router(
            cfg, str(ck["base"]), str(ck["support"]), base, sup, str(d), resume=True))
        ck["teleop"] = self.train(task, "teleop", lambda cfg, d: stages.train_teleop(cfg, tele, str(d), resume=True))
        ck["mix"] = self.train(task, "mix", lambda cfg, d: stages.train_mix(cfg, base, sup, str(d), resume=True))
        return {"base_handheld": ck["base"], "naive_mix": ck["mix"], "bridge": ck["router"], "base_teleop": ck["teleop"]}

    # -- 3. evaluation
    def evaluation(self, task: str, method: str, ckpt: Path, smooth: bool = False) -> list[TrialResult]:
        from bridge.eval.rollout import evaluate
        from bridge.policy import BridgePolicy

        final = self.task_dir(task) / "eval" / f"{method}.json"
        partial = final.with_name(f"{method}.trials.json")  # per-trial progress, for resume

        def run():
            done = _load_trials(partial)
            policy = BridgePolicy.from_pretrained(str(ckpt))
            if smooth:  # the runtime's optional smooth transitions (gain ramp + action blend)
                policy.cfg.switching.ramp_s = SMOOTH_S
                policy.cfg.switching.blend_s = SMOOTH_S

            def keep(trials):
                report_mod.write_json_atomic(partial, [t.to_dict() for t in trials])

            trials = evaluate(policy, task, trials_per_position=self.preset.trials(task), seed=self.opts.seed,
                              method=method, max_retries=self.preset.max_fault_retries, done=done, on_trial=keep,
                              max_episode_s=self.preset.max_episode_s, replan_period_s=self.preset.replan_period_s,
                              progress=self.opts.progress, threads=1)  # batch-1 steps: see evaluate
            report_mod.write_json_atomic(final, [t.to_dict() for t in trials])
            partial.unlink(missing_ok=True)
            return final, {"trials": len(trials)}

        entry = self._step(f"{task}/eval/{method}", run, f"{task}: evaluate {method}")
        return _load_trials(self.out / entry["output"])

    # -- 4. analysis
    def analysis(self, task: str, data: dict[str, Path], bridge_ckpt: Path) -> dict:
        final = self.task_dir(task) / "analysis.json"

        def run():
            from bridge.eval.analysis import task_analysis

            an = task_analysis(task, data, bridge_ckpt, seed=self.opts.seed)
            with staged_output(final) as tmp:
                report_mod.write_json_atomic(tmp, an)
            return final, {}

        entry = self._step(f"{task}/analysis", run, f"{task}: router analysis, dataset statistics, figures data")
        return json.loads((self.out / entry["output"]).read_text())

    # -- the whole task
    def run_task(self, task: str) -> dict:
        data = self.datasets(task)
        ckpts = self.trainings(task, data)
        from bridge.sim import make_env

        env = make_env(task)
        positions, rubric = list(env.positions), dict(env.rubric)
        getattr(env, "close", lambda: None)()
        res = {"info": {"positions": positions, "rubric": rubric, "trials_per_position": self.preset.trials(task)}}
        for m in METHODS:
            trials = self.evaluation(task, m, ckpts[m])
            res[m] = aggregate(trials, positions, rubric)
            res[m]["trials_detail"] = [t.to_dict() for t in trials]
        if "switching" in self.opts.studies:
            hard = res["bridge"]
            smooth = self.evaluation(task, "bridge_smooth", ckpts["bridge"], smooth=True)
            res["studies"] = {"switching": {"bridge": hard, "bridge_smooth": aggregate(smooth, positions, rubric)}}
        res["analysis"] = self.analysis(task, data, ckpts["bridge"])
        res["analysis"]["time_match"] = self.ledger.get(f"{task}/time_match")
        return res

    def run(self) -> dict:
        import torch

        if self.opts.threads:
            torch.set_num_threads(int(self.opts.threads))
        cfg = {}
        for stage in ("base", "support", "router", "teleop", "mix"):
            try:
                cfg[stage] = _config_as_dict(training_config(self.preset, stage, self.opts.seed))
            except Exception as e:  # recorded; the training step raises it properly
                cfg[stage] = {"error": str(e)}
        manifest = _check_or_write_manifest(self.opts, cfg)
        results = _load_existing_results(self.out)
        for task in self.opts.tasks:
            results[task] = self.run_task(task)
            results["_meta"] = self._meta(manifest)
            report_mod.write(results, self.out)  # after every task: finished parts are reportable
        results["_meta"] = self._meta(manifest)
        report_mod.write(results, self.out)
        return results

    def _meta(self, manifest: dict) -> dict:
        p = self.preset
        sizes = {t: {"base": p.counts(t)[0], "support": p.counts(t)[1], "eval": p.eval_demos,
                     "full_teleop": self.ledger.entries.get(f"{t}/time_match", {}).get("n_teleop"),
                     "trials_per_position": p.trials(t)} for t in self.opts.tasks}
        return {"preset": p.name, "seed": self.opts.seed, "command": self.opts.command,
                "version": manifest.get("versions", {}).get("bridge-policy"), "steps": dict(p.steps), "sizes": sizes,
                "note": (f"Sizes: {json.dumps(sizes)}; training steps per stage: {json.dumps(p.steps)}. "
                         "Simulated benchmark (bridge.sim), low-dim observations.")}


def _load_trials(path: Path) -> list[TrialResult]:
    if not path.exists():
        return []
    return [TrialResult.from_dict(d) for d in json.loads(path.read_text())]


def _load_existing_results(out: Path) -> dict:
    p = out / report_mod.RESULTS
    if p.exists():
        try:
            return json.loads(p.read_text())
        except json.JSONDecodeError:
            return {}
    return {}


def episode_durations(path) -> np.ndarray:
    """Seconds per episode of a replay buffer (frames / fps)."""
    from bridge.eval.analysis import durations

    return durations(path)


def run(task: str = "all", preset: str = "cpu", out: str | os.PathLike = "runs/bench", seed: int = 0,
        studies=(), command: str = "", progress: bool = True, threads: int | None = 1, **overrides) -> dict:
    """Run (or resume) a bench; returns the results dict also written to ``out/results.json``."""
    tasks = TASKS if task == "all" else (task,)
    for t in tasks:
        if t not in TASKS:
            raise ConfigError(f"unknown task {t!r}; choose one of {TASKS} or 'all'")
    opts = BenchOptions(out=Path(out), tasks=tuple(tasks), preset=get_preset(preset), seed=seed,
                        command=command, studies=tuple(studies), progress=progress, threads=threads,
                        overrides=overrides)
    if not os.access(opts.out.parent if opts.out.parent.exists() else Path.cwd(), os.W_OK):
        raise BridgeError(f"{opts.out}: cannot write here")
    return Bench(opts).run()
