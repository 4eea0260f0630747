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
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from bridge.errors import BridgeError, ConfigError
from bridge.eval import report as report_mod
from bridge.eval.ledger import Ledger, staged_output
from bridge.eval.presets import STUDIES, TASKS, Preset, get_preset
from bridge.eval.success_stats import TrialResult, aggregate

METHODS = report_mod.METHODS
BESIDE_METHODS = ("naive_mix", "base_teleop")  # with jobs=2 trained and evaluated in the second process
CKPT_OF = {"base_handheld": "base", "naive_mix": "mix", "bridge": "router", "base_teleop": "teleop"}
SMOOTH_S = 0.25  # ramp and blend duration of the smooth-switching study (s), as long as the debounce
DATASET_SEEDS = {"eval": 1, "base": 2, "support": 3, "full_teleop": 4, "base_extra": 5, "support_more": 6,
                 "support_robotB": 7, "full_teleop_rgb": 4,  # the rgb re-recording repeats the full-teleop episodes
                 "support_wide": 3}  # the same support episodes, from wider starts
# support_coverage: support demos that start up to this far (m, per axis) from the hole instead of the
# scripted 3 mm.  Measured where the cpu_long battery base enters the contact phase (its first
# phase frame, 14 of 15 trials on 5 x L-C-R): 1.5-10.4 mm off the hole for 12, >20 mm for 2
# (docs/experiments.md, session 4); the paper collects support where the base is unreliable.
SUPPORT_COVERAGE_LATERAL = 0.010
SUPPORT_COVERAGE_TASKS = ("pipe", "battery")  # the pulley's intermediate start is another shape
# appendix ratios: handheld 100 -> 200 demos, support 81 -> 200, cross-robot support 50 (vs 81 on robot A)
HANDHELD_SCALE = 2
SUPPORT_SCALE = 200 / 81
CROSS_ROBOT_SUPPORT = 50 / 81
# the scripted pulley operator does not yet plan through robot B's calibration error (docs/sim.md)
CROSS_ROBOT_TASKS = ("pipe", "battery")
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
    jobs: int = 1  # 2: the baselines' trainings and evaluations run in a second process beside BRIDGE's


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
        old_p, new_p = old.get("preset", {}), new["preset"]
        changed = sorted(k for k in old_p if old_p[k] != new_p.get(k))  # fields added since are fine
        if changed:
            raise ConfigError(f"{path}: preset {opts.preset.name!r} changed since this bench started "
                              f"({', '.join(changed)}); use another --out")
        from bridge.training.config import ExperimentConfig

        as_json = lambda d: json.loads(json.dumps(d or {}))  # noqa: E731  (tuples read back as lists)
        default, now = as_json(ExperimentConfig().to_dict()), as_json(new["training_config"])
        drift = _changed_leaves(old.get("training_config") or {}, now, {stage: default for stage in now})
        if drift:
            more = f" and {len(drift) - 3} more" if len(drift) > 3 else ""
            raise ConfigError(f"{path}: the training configs changed since this bench started "
                              f"({', '.join(drift[:3])}{more}); its finished trainings used the old ones, "
                              f"so use another --out")
        old["preset"] = {**new_p, **old_p}
        old["tasks"] = sorted(set(old.get("tasks", [])) | set(opts.tasks), key=TASKS.index)
        old.setdefault("resumed", []).append({"at": new["created"], "command": opts.command, "versions": new["versions"]})
        report_mod.write_json_atomic(path, old)
        return old
    report_mod.write_json_atomic(path, new)
    return new


def _changed_leaves(old: dict, new: dict, default: dict | None = None, prefix: str = "") -> list[str]:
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
            out += _changed_leaves(a, b, default.get(k), name + ".")
        elif a != b:
            out.append(name)
    return out


# ------------------------------------------------------------------------------- parts (lazy)


def training_config(preset: Preset, stage: str, seed: int = 0, progress: bool = True, extra: dict | None = None):
    """``configs/<preset.config>/<stage>.yaml`` with the preset's step count (and batch size), then ``extra``."""
    from bridge.training.config import load_config, merge_overrides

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
    if extra:
        over = merge_overrides(over, extra)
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
        self.ledger.record(key, output, dt, **{"pid": os.getpid(), **(info or {})})
        self.timings[key] = dt
        _say(f"[bench] {label}: {dt:.1f} s")
        return self.ledger.get(key)

    def task_dir(self, task: str) -> Path:
        return self.out / task

    def seed_for(self, task: str, what: str) -> int:
        return self.opts.seed * 100_000 + TASKS.index(task) * 1000 + DATASET_SEEDS.get(what, 0) * 10

    # -- 1. datasets
    def dataset(self, task: str, role: str, n: int, kind: str | None = None, robot: str = "A",
                image_size: int | None = None, start_options: dict | None = None) -> Path:
        """``n`` scripted demos of ``kind`` (default: the role's) collected on sim ``robot``
        (with wrist-camera images of ``image_size`` pixels when given; support demos from
        intermediate starts with ``start_options``)."""
        from bridge.sim import demos

        kind = kind or DATASET_KIND[role]
        final = self.task_dir(task) / "data" / f"{role}.zarr"
        gen_kw: dict = {} if robot == "A" else {"robot": robot}
        if image_size:
            gen_kw["image_size"] = int(image_size)
        if start_options:
            gen_kw["start_options"] = dict(start_options)

        def make():
            with staged_output(final) as tmp:
                rep = demos.generate(task, kind, int(n), self.seed_for(task, role), str(tmp),
                                     progress=self.opts.progress, **gen_kw)
            if getattr(rep, "kept", n) < n:
                raise BridgeError(f"{task}: the {kind} demonstrator kept {rep.kept} of {n} demos "
                                  f"in {rep.attempts} attempts (outcomes {getattr(rep, 'outcomes', {})})")
            return final, {"n": int(n), "kind": kind, "seed": self.seed_for(task, role), "robot": robot,
                           "attempts": getattr(rep, "attempts", None), "wall_s": getattr(rep, "wall_s", None),
                           **({"start_options": dict(start_options)} if start_options else {})}

        where = "" if robot == "A" else f" on robot {robot}"
        self._step(f"{task}/data/{role}", make, f"{task}: generate {n} {kind} demos ({role}){where}")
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
    def train(self, task: str, name: str, fn: Callable[[object, Path], str], stage: str | None = None,
              overrides: dict | None = None) -> Path:
        """Train ``name`` (checkpoint folder and ledger key) with the ``stage`` config (default: name)."""
        stage = stage or name
        out_dir = self.task_dir(task) / "ckpt" / name

        def run():
            cfg = training_config(self.preset, stage, self.opts.seed, self.opts.progress, overrides)
            ckpt = Path(fn(cfg, out_dir))
            return ckpt, {"steps": self.preset.steps.get(stage), "stage": stage}

        entry = self._step(f"{task}/train/{name}", run, f"{task}: train {name} ({self.preset.steps.get(stage)} steps)")
        return self.out / entry["output"]

    def bridge_trainings(self, task: str, data: dict[str, Path]) -> dict[str, Path]:
        """BRIDGE's three stages: base -> support (base frozen) -> router."""
        from bridge.training import stages

        base, sup = [str(data["base"])], [str(data["support"])]
        ck = {}
        ck["base"] = self.train(task, "base", lambda cfg, d: stages.train_base(cfg, base, str(d), resume=True))
        ck["support"] = self.train(task, "support",
                                   lambda cfg, d: stages.train_support(cfg, str(ck["base"]), sup, str(d), resume=True))
        ck["router"] = self.train(task, "router", lambda cfg, d: stages.train_router(
            cfg, str(ck["base"]), str(ck["support"]), base, sup, str(d), resume=True))
        return ck

    def baseline_trainings(self, task: str, data: dict[str, Path]) -> dict[str, Path]:
        """The two baselines, which need nothing from BRIDGE's stages."""
        from bridge.training import stages

        base, sup, tele = [str(data["base"])], [str(data["support"])], [str(data["full_teleop"])]
        return {"teleop": self.train(task, "teleop", lambda cfg, d: stages.train_teleop(cfg, tele, str(d), resume=True)),
                "mix": self.train(task, "mix", lambda cfg, d: stages.train_mix(cfg, base, sup, str(d), resume=True))}

    def baselines(self, task: str, data: dict[str, Path]) -> None:
        """The two baselines end to end (trainings, then evaluations): what ``jobs=2`` runs beside."""
        ck = self.baseline_trainings(task, data)
        for m in BESIDE_METHODS:
            self.evaluation(task, m, ck[CKPT_OF[m]])

    @contextmanager
    def _beside(self, task: str, method: str, *args, keys: tuple[str, ...]):
        """With ``jobs >= 2``, run ``self.<method>(task, *args)`` in a second process while the body
        runs here; both write the (locked, merged) ledger, so afterwards the work done beside is
        found there and skipped.  With one job, or when ``keys`` are all done, nothing happens."""
        if self.opts.jobs < 2 or all(self.ledger.done(f"{task}/{k}") for k in keys):
            yield
            return
        import multiprocessing as mp

        proc = mp.get_context("spawn").Process(target=_run_beside, args=(self.opts, method, task, args, os.getpid()),
                                               name=f"bench-{task}-{method}")
        proc.start()
        _say(f"[bench] {task}: {method.replace('_', ' ')} in a second process (pid {proc.pid})")
        try:
            yield
        except BaseException:
            proc.terminate()  # its finished parts are in the ledger; a rerun resumes the rest
            proc.join()
            raise
        proc.join()
        self.ledger = Ledger(self.out)  # what the other process recorded
        if proc.exitcode != 0:
            raise BridgeError(f"{self.out}: {task}: {method} in the second process failed (exit code "
                              f"{proc.exitcode}, its messages are above); rerun the same command to resume")

    def bridge_on(self, task: str, tag: str, base_ckpt: Path, base_paths: list[str], support_paths: list[str]) -> Path:
        """Stages 2-3 on other support data (the base stays the given, frozen one): the BRIDGE checkpoint."""
        from bridge.training import stages

        sup = self.train(task, f"support_{tag}", lambda cfg, d: stages.train_support(
            cfg, str(base_ckpt), support_paths, str(d), resume=True), stage="support")
        return self.train(task, f"router_{tag}", lambda cfg, d: stages.train_router(
            cfg, str(base_ckpt), str(sup), base_paths, support_paths, str(d), resume=True), stage="router")

    # -- 3. evaluation
    def evaluation(self, task: str, method: str, ckpt: Path, smooth: bool = False, robot: str = "A",
                   image_size: int | None = None) -> list[TrialResult]:
        from bridge.eval.trials import evaluate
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
                              progress=self.opts.progress, threads=1,  # batch-1 steps: see evaluate
                              env_kwargs=_env_kwargs(robot, image_size))
            report_mod.write_json_atomic(final, [t.to_dict() for t in trials])
            partial.unlink(missing_ok=True)
            return final, {"trials": len(trials)}

        entry = self._step(f"{task}/eval/{method}", run, f"{task}: evaluate {method}" + ("" if robot == "A" else f" on robot {robot}"))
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
        beside = ("train/teleop", "train/mix", *(f"eval/{m}" for m in BESIDE_METHODS))
        with self._beside(task, "baselines", data, keys=beside):
            ck = self.bridge_trainings(task, data)
            # BRIDGE and the base policy; the baselines come after (jobs=1) or run beside (jobs=2)
            done = {m: self.evaluation(task, m, ck[CKPT_OF[m]]) for m in METHODS if m not in BESIDE_METHODS}
        ck.update(self.baseline_trainings(task, data))  # with jobs=2 done beside: the ledger skips them
        ckpts = {m: ck[CKPT_OF[m]] for m in METHODS}
        from bridge.sim import make_env

        env = make_env(task)
        positions, rubric = list(env.positions), dict(env.rubric)
        getattr(env, "close", lambda: None)()
        res = {"info": {"positions": positions, "rubric": rubric, "trials_per_position": self.preset.trials(task)}}
        for m in METHODS:
            trials = done[m] if m in done else self.evaluation(task, m, ckpts[m])  # jobs=2: read back
            res[m] = aggregate(trials, positions, rubric)
            res[m]["trials_detail"] = [t.to_dict() for t in trials]
        studies = {}
        agg = lambda trials: aggregate(trials, positions, rubric)  # noqa: E731
        if "switching" in self.opts.studies:
            smooth = self.evaluation(task, "bridge_smooth", ckpts["bridge"], smooth=True)
            studies["switching"] = {"bridge": res["bridge"], "bridge_smooth": agg(smooth)}
        if "data_scaling" in self.opts.studies:
            studies["data_scaling"] = self.study_data_scaling(task, data, ck, res, agg)
        if "cross_robot" in self.opts.studies and task in CROSS_ROBOT_TASKS:
            studies["cross_robot"] = self.study_cross_robot(task, data, ck, res, agg)
        elif "cross_robot" in self.opts.studies:
            _say(f"[bench] {task}: cross_robot study skipped (runs on {', '.join(CROSS_ROBOT_TASKS)})")
        if "tokens" in self.opts.studies:
            studies["tokens"] = self.study_tokens(task, agg)
        if "support_coverage" in self.opts.studies and task in SUPPORT_COVERAGE_TASKS:
            studies["support_coverage"] = self.study_support_coverage(task, data, ck, res, agg)
        elif "support_coverage" in self.opts.studies:
            _say(f"[bench] {task}: support_coverage study skipped (runs on {', '.join(SUPPORT_COVERAGE_TASKS)})")
        if studies:
            res["studies"] = studies
        res["analysis"] = self.analysis(task, data, ckpts["bridge"])
        res["analysis"]["time_match"] = self.ledger.get(f"{task}/time_match")
        return res

    # -- 5. optional studies (appendix)
    def study_data_scaling(self, task: str, data: dict[str, Path], ck: dict[str, Path], res: dict, agg) -> dict:
        """More handheld demos for the base vs more support demos for BRIDGE (appendix, pipe: 100 -> 200
        handheld; 81 -> 200 support), from the same starting point."""
        from bridge.training import stages

        n_base, n_support = self.preset.counts(task)
        extra = self.dataset(task, "base_extra", n_base * (HANDHELD_SCALE - 1), kind="handheld")
        n_more = max(n_support + 1, round(n_support * SUPPORT_SCALE))
        more = self.dataset(task, "support_more", n_more, kind="support")
        base, both = [str(data["base"])], [str(data["base"]), str(extra)]
        base_x2 = self.train(task, "base_more", lambda cfg, d: stages.train_base(cfg, both, str(d), resume=True), stage="base")
        bridge_more = self.bridge_on(task, "more", ck["base"], base, [str(more)])
        out = {"base_handheld": res["base_handheld"],
               "base_handheld_more": agg(self.evaluation(task, "base_handheld_more", base_x2)),
               "bridge": res["bridge"],
               "bridge_more_support": agg(self.evaluation(task, "bridge_more_support", bridge_more))}
        out["_note"] = (f"Base on {n_base} vs {n_base * HANDHELD_SCALE} handheld demos; BRIDGE (same {n_base}-demo base) "
                        f"with {n_support} vs {n_more} support demos.")
        return out

    def study_support_coverage(self, task: str, data: dict[str, Path], ck: dict[str, Path], res: dict, agg) -> dict:
        """BRIDGE with support demos that start where the base hands over: the same number of support
        episodes (same seeds), from intermediate starts up to SUPPORT_COVERAGE_LATERAL off the opening
        instead of 3 mm; support expert and router retrained on the same frozen base."""
        n_support = self.preset.counts(task)[1]
        wide = self.dataset(task, "support_wide", n_support, kind="support",
                            start_options={"start_lateral": SUPPORT_COVERAGE_LATERAL})
        bridge_wide = self.bridge_on(task, "wide", ck["base"], [str(data["base"])], [str(wide)])
        out = {"base_handheld": res["base_handheld"], "bridge": res["bridge"],
               "bridge_wide_support": agg(self.evaluation(task, "bridge_wide_support", bridge_wide)),
               "base_teleop": res["base_teleop"]}
        out["_note"] = (f"BRIDGE with {n_support} support demos starting within 3 mm of the opening (the default) vs "
                        f"{n_support} starting within {1e3 * SUPPORT_COVERAGE_LATERAL:.0f} mm (where the base arrives); "
                        "same base, support expert and router retrained.")
        return out

    def study_cross_robot(self, task: str, data: dict[str, Path], ck: dict[str, Path], res: dict, agg) -> dict:
        """Policies trained on sim robot A evaluated on robot B (calibration error, other controller
        dynamics), then BRIDGE adapted with a small support set collected on B (appendix)."""
        n_support = self.preset.counts(task)[1]
        n_b = max(self.preset.min_demos, round(n_support * CROSS_ROBOT_SUPPORT))
        sup_b = self.dataset(task, "support_robotB", n_b, kind="support", robot="B")
        adapted = self.bridge_on(task, "robotB", ck["base"], [str(data["base"])], [str(sup_b)])
        on_b = lambda name, path: agg(self.evaluation(task, name, path, robot="B"))  # noqa: E731
        out = {"base_teleop": res["base_teleop"], "base_teleop_robotB": on_b("base_teleop_robotB", ck["teleop"]),
               "bridge": res["bridge"], "bridge_robotB": on_b("bridge_robotB", ck["router"]),
               "bridge_adapted_robotB": on_b("bridge_adapted_robotB", adapted)}
        out["_note"] = (f"Trained on robot A; evaluated on robot B; adapted: the robot-A base with {n_b} support "
                        "demos collected on robot B (support expert and router retrained).")
        return out

    def study_tokens(self, task: str, agg) -> dict:
        """CLS token vs all spatial patch tokens (appendix): the teleop baseline trained on the same
        full-teleop demos re-recorded with wrist-camera images, once per visual conditioning."""
        from bridge.training import stages

        p = self.preset
        n_tele = self.ledger.get(f"{task}/time_match")["n_teleop"]
        rgb = self.dataset(task, "full_teleop_rgb", n_tele, kind="teleop", image_size=p.image_size)
        out = {}
        for name, cls_only in (("base_teleop_spatial", False), ("base_teleop_cls", True)):
            over = {"policy": {"mode": "rgb", "encoder": {**p.vision, "cls_only": cls_only, "scene_dim": 0}}}
            if not p.vision.get("weights"):  # a random-init backbone learns at the policy's rate, not a fine-tuning one
                over["train"] = {"optim": {"encoder_lr": training_config(p, "teleop").train.optim.lr}}
            ck = self.train(task, f"teleop_rgb_{'cls' if cls_only else 'spatial'}", lambda cfg, d: stages.train_teleop(
                cfg, [str(rgb)], str(d), resume=True), stage="teleop", overrides=over)
            out[name] = agg(self.evaluation(task, name, ck, image_size=p.image_size))
        enc = {k: v for k, v in p.vision.items() if k != "dino_overrides"}
        out["_note"] = (f"Teleop baseline on {n_tele} full-teleop demos with {p.image_size}-px wrist images, "
                        f"encoder {json.dumps(enc)}" + (" (random-init small ViT: no pretrained weights at this size)"
                                                        if not p.vision.get("weights") else "") + ".")
        return out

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
        mine: dict = {}
        for task in self.opts.tasks:
            mine[task] = self.run_task(task)
            # re-read before writing: another process on this directory may have reported other tasks
            results = {**_load_existing_results(self.out), **mine}
            results["_meta"] = self._meta(manifest, results)
            report_mod.write(results, self.out)  # after every task: finished parts are reportable
        results = {**_load_existing_results(self.out), **mine}
        results["_meta"] = self._meta(manifest, results)
        report_mod.write(results, self.out)
        return results

    def _meta(self, manifest: dict, results: dict) -> dict:
        p = self.preset
        ledger = Ledger(self.out)  # as on disk: includes what another process on this directory recorded
        tasks = [t for t in TASKS if t in results or t in self.opts.tasks]
        sizes = {t: {"base": p.counts(t)[0], "support": p.counts(t)[1], "eval": p.eval_demos,
                     "full_teleop": ledger.entries.get(f"{t}/time_match", {}).get("n_teleop"),
                     "trials_per_position": p.trials(t)} for t in tasks}
        return {"preset": p.name, "seed": self.opts.seed, "command": self.opts.command,
                "version": manifest.get("versions", {}).get("bridge-policy"), "steps": dict(p.steps), "sizes": sizes,
                "note": (f"Sizes: {json.dumps(sizes)}; training steps per stage: {json.dumps(p.steps)}. "
                         "Simulated benchmark (bridge.sim), low-dim observations.")}


def _run_beside(opts: BenchOptions, method: str, task: str, args: tuple, parent: int | None = None) -> None:
    """The second process of ``jobs=2``: a Bench on the same directory running one method.  It
    stops when its parent goes away (killed, not just interrupted), so no orphan keeps training."""
    import threading

    import torch

    def watch():
        while True:
            if os.getppid() != parent:
                os._exit(1)  # the finished parts are in the ledger; a rerun resumes the rest
            time.sleep(2.0)

    if parent is not None:
        threading.Thread(target=watch, daemon=True, name="parent-watch").start()

    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    # no bars here: two processes' bars on one terminal garble each other; its stages still say
    # when they start and finish
    getattr(Bench(replace(opts, progress=False)), method)(task, *args)


def _env_kwargs(robot: str, image_size: int | None) -> dict:
    kw: dict = {} if robot == "A" else {"robot": robot}
    if image_size:
        kw.update(obs_mode="rgb", image_size=int(image_size))
    return kw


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
        studies=(), command: str = "", progress: bool = True, threads: int | None = 1, jobs: int = 1,
        **overrides) -> dict:
    """Run (or resume) a bench; returns the results dict also written to ``out/results.json``."""
    tasks = TASKS if task == "all" else (task,)
    bad = [x for x in studies if x not in STUDIES]
    if bad:
        raise ConfigError(f"unknown study {bad[0]!r}; choose from {STUDIES}")
    for t in tasks:
        if t not in TASKS:
            raise ConfigError(f"unknown task {t!r}; choose one of {TASKS} or 'all'")
    opts = BenchOptions(out=Path(out), tasks=tuple(tasks), preset=get_preset(preset), seed=seed,
                        command=command, studies=tuple(studies), progress=progress, threads=threads,
                        overrides=overrides, jobs=int(jobs))
    if opts.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    if not os.access(opts.out.parent if opts.out.parent.exists() else Path.cwd(), os.W_OK):
        raise BridgeError(f"{opts.out}: cannot write here")
    return Bench(opts).run()
