"""`bridge bench`: datasets -> four trained methods -> paper-protocol evaluation -> report.

Per task, in order (each step a ledger entry, so an interrupted bench resumes where it stopped):

1. datasets: held-out ``eval`` teleop episodes (phase labels; also give the mean full-teleop
   duration), ``base`` handheld and ``support`` segments in the paper's Table 1 ratio, then the
   full-teleop set sized by collection time to match base + support;
2. training: base -> support (base frozen) -> router = BRIDGE; base architecture on full teleop;
   base architecture on handheld + support naively mixed;
3. evaluation of ``base_handheld``, ``naive_mix``, ``bridge``, ``base_teleop`` on the same fixed
   trial seeds (per-trial results saved as they finish);
   steps 2-3 run once per training seed (``train_seeds``) on the same datasets and trial seeds, and
   the results pool the seeds (per-seed figures, a seed-level interval, paired McNemar tests);
4. analysis: dataset statistics, collection time, router metrics on the held-out set, epsilon and
   eta sweeps, desired-vs-observed tracking, support coverage;
5. ``results.json`` + ``report.md`` + CSVs + figures (re-written after every task).

``DIR/manifest.json`` records the preset, seeds, command, training config, package versions and
the code's commit, and refuses resumes on other code (:mod:`bridge.eval.bench_manifest`);
``jobs=2`` runs the baselines in a second process (:mod:`bridge.eval.bench_parallel`); the
optional studies are declared in :mod:`bridge.eval.studies`.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from bridge.atomic_io import write_json_atomic
from bridge.errors import BridgeError, ConfigError
from bridge.eval import bench_manifest
from bridge.eval import report as report_mod
from bridge.eval.bench_manifest import check_or_write_manifest
from bridge.eval.bench_parallel import beside
from bridge.eval.ledger import Ledger, staged_output
from bridge.eval.presets import TASKS, Preset, get_preset
from bridge.eval.studies import REGISTRY as STUDY_REGISTRY
from bridge.eval.studies import STUDIES, TaskRun
from bridge.eval.success_stats import TrialResult, comparisons, pooled

METHODS = report_mod.METHODS
BESIDE_METHODS = ("naive_mix", "base_teleop")  # with jobs=2 trained and evaluated in the second process
SUPPORT_ALONE = "support_alone"  # the support expert alone from the support demos' start (evaluation's pin)
CKPT_OF = {"base_handheld": "base", "naive_mix": "mix", "bridge": "router", "base_teleop": "teleop"}
# seed slot of each dataset role (seed_for); a study's own datasets are declared with the study
DATASET_SEEDS = {"eval": 1, "base": 2, "support": 3, "full_teleop": 4,
                 **{role: slot for st in STUDY_REGISTRY.values() for role, slot in st.datasets.items()}}
# the teleoperated training sets a preset's ``perturb`` records with DART-style perturbations (the
# held-out eval episodes stay as the operator moves; handheld demos record no commands)
PERTURBED_ROLES = ("support", "full_teleop")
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
    # rollouts always use one (trials.evaluate)
    overrides: dict = field(default_factory=dict)  # e.g. {"max_teleop": 5} for tests
    jobs: int = 1  # 2: the baselines' trainings and evaluations run in a second process beside BRIDGE's
    train_seeds: tuple[int, ...] = ()  # every method is trained once per training seed; () = (seed,)
    study_seeds: tuple[int, ...] = ()  # the training seeds the studies run on, pooled; () = the first
    allow_code_change: bool = False  # resume parts that another code version produced (bench_manifest)
    redo_changed: bool = False  # redo the parts made with a stage config that changed (bench_manifest)
    envs: int | None = None  # evaluate's batched environments (None: evaluate's default; not passed)
    workers: int | None = None  # evaluate's worker processes (None: its default, or 1 with jobs=2)

    @property
    def seeds(self) -> tuple[int, ...]:
        """The training seeds, in the order given (the first one is the studies' and the analysis')."""
        return tuple(self.train_seeds) or (int(self.seed),)

    @property
    def studied_seeds(self) -> tuple[int, ...]:
        """The training seeds the studies run on (each on its own checkpoints), the first by default."""
        return tuple(self.study_seeds) or self.seeds[:1]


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
    if preset.config_overrides:
        over = merge_overrides(over, _where_present(preset.config_overrides, _raw_config(preset.config, stage)))
    if extra:
        over = merge_overrides(over, extra)
    return load_config(f"{preset.config}/{stage}", overrides=over)


def _raw_config(name: str, stage: str) -> dict:
    import yaml

    from bridge.training.config import resolve_config_path

    try:
        return yaml.safe_load(resolve_config_path(f"{name}/{stage}").read_text()) or {}
    except (OSError, yaml.YAMLError, BridgeError):  # load_config reports it
        return {}


def _where_present(over: dict, raw: dict) -> dict:
    """The preset's config overrides without the sections a stage's file switches off (``support:
    null`` in a single-expert baseline): a support-head width must not give the teleop baseline one."""
    out = {}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(raw, dict) and k in raw and raw[k] is None:
            continue
        out[k] = _where_present(v, raw.get(k) if isinstance(raw, dict) else None) if isinstance(v, dict) else v
    return out


def check_obs_mode(preset: Preset) -> None:
    """The preset's observations are what its training configs read: an rgb config trained on
    datasets without images fails only at train_base, after every dataset was collected."""
    for stage in preset.steps or ("base",):
        try:
            mode = training_config(preset, stage, progress=False).policy.mode
        except BridgeError:  # a broken config is reported by its training step
            continue
        if mode != preset.obs_mode:
            raise ConfigError(f"bench preset {preset.name!r}: obs_mode={preset.obs_mode!r} but "
                              f"configs/{preset.config}/{stage}.yaml has policy.mode={mode!r}")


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
        self.code = bench_manifest.code_version()  # recorded with every finished part (ledger)
        self._studying: int | None = None  # the training seed a study is running on

    def for_task(self, task: str) -> Bench:
        """Run what follows with ``task``'s own preset (:meth:`Preset.for_task`): its steps, perturbation, ..."""
        self.preset = self.opts.preset.for_task(task)
        return self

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
        self.ledger.record(key, output, dt, **{"pid": os.getpid(), **(info or {}),
                                               **{k: self.code.get(k) for k in ("commit", "code_tree", "dirty")}})
        self.timings[key] = dt
        _say(f"[bench] {label}: {dt:.1f} s")
        return self.ledger.get(key)

    def task_dir(self, task: str) -> Path:
        return self.out / task

    def seed_part(self, tseed: int | None) -> str:
        """Where training seed ``tseed``'s checkpoints and evaluations live under a task, as a path
        and ledger-key prefix: "" for the bench's ``--seed`` (a single-seed bench's layout), else
        ``seed<k>/``.  Datasets are shared by every training seed and stay at the task's top."""
        return "" if tseed is None or int(tseed) == int(self.opts.seed) else f"seed{int(tseed)}/"

    def _tseed(self, tseed: int | None) -> int:
        """``tseed``, else the seed a study is running on, else the bench's first."""
        if tseed is not None:
            return int(tseed)
        return int(self.opts.seeds[0] if self._studying is None else self._studying)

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
        if image_size is None and self.preset.obs_mode == "rgb":
            image_size = self.preset.image_size
        final = self.task_dir(task) / "data" / f"{role}.zarr"
        gen_kw: dict = {} if robot == "A" else {"robot": robot}
        if image_size:
            gen_kw["image_size"] = int(image_size)
        if start_options:
            gen_kw["start_options"] = dict(start_options)
        if self.preset.perturb > 0 and role in PERTURBED_ROLES:
            gen_kw["perturb"] = float(self.preset.perturb)
            if self.preset.perturb_until != "phase":
                gen_kw["perturb_until"] = self.preset.perturb_until

        def make():
            with staged_output(final) as tmp:
                rep = demos.generate(task, kind, int(n), self.seed_for(task, role), str(tmp),
                                     progress=self.opts.progress, **gen_kw)
            if rep.kept < n:
                raise BridgeError(f"{task}: the {kind} demonstrator kept {rep.kept} of {n} demos "
                                  f"in {rep.attempts} attempts (outcomes {rep.outcomes})")
            return final, {"n": int(n), "kind": kind, "seed": self.seed_for(task, role), "robot": robot,
                           "attempts": rep.attempts, "wall_s": rep.wall_s,
                           **({"perturb": gen_kw["perturb"]} if "perturb" in gen_kw else {}),
                           **({"perturb_until": gen_kw["perturb_until"]} if "perturb_until" in gen_kw else {}),
                           **({"start_options": dict(start_options)} if start_options else {})}

        where = "" if robot == "A" else f" on robot {robot}"
        self._step(f"{task}/data/{role}", make, f"{task}: generate {n} {kind} demos ({role}){where}")
        return final

    def takeover_dataset(self, task: str, role: str, n: int, ckpt: Path, handover: str = "auto",
                         policy=None) -> Path:
        """``n`` takeover segments (``bridge.runtime.takeover``): ``ckpt`` (or ``policy``, loaded from it)
        drives from full-task starts and the scripted operator takes over at the handover (the
        router's switch for a BRIDGE)."""
        from bridge.runtime.takeover import generate_takeover

        part = self.seed_part(self._tseed(None))  # recorded by this training seed's policy: its own
        final = self.task_dir(task) / part / "data" / f"{role}.zarr"
        seed = self.seed_for(task, role)

        def make():
            with staged_output(final) as tmp:
                rep = generate_takeover(task, ckpt, int(n), seed=seed, out=str(tmp), handover=handover,
                                        progress=self.opts.progress,
                                        replan_period_s=self.preset.replan_period_s or 0.2, policy=policy)
            if rep.kept < n:
                raise BridgeError(f"{task}: the takeover kept {rep.kept} of {n} segments in {rep.attempts} attempts "
                                  f"(handovers {rep.handovers}, operator outcomes {rep.outcomes})")
            return final, {"n": int(n), "kind": "takeover", "seed": seed, "checkpoint": str(ckpt),
                           "handover": handover, "attempts": rep.attempts, "handovers": rep.handovers,
                           "outcomes": rep.outcomes, "wall_s": rep.wall_s}

        self._step(f"{task}/{part}data/{role}", make, f"{task}: record {n} takeover segments ({role})")
        return final

    def segments_dataset(self, task: str, role: str, src: Path, labels: str) -> Path:
        """The support segments of the teleop episodes at ``src``, cut by their recorded labels (the
        operator's clutch; the sim's phase) or by the desired-observed gap (``bridge.data.support_labels``)."""
        from bridge.data.support_labels import label_buffer

        final = self.task_dir(task) / "data" / f"{role}.zarr"

        def make():
            with staged_output(final) as tmp:
                rep = label_buffer(src, tmp, as_segments=True, labels=labels)
            return final, {"kind": f"segments ({labels} labels)", "src": str(src), "segments": rep["segments"],
                           "episodes": rep["episodes"], "score": rep["score"]}

        self._step(f"{task}/data/{role}", make, f"{task}: support segments of {Path(src).name} by {labels} labels")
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
                               mean_full_teleop_s=self._mean_full,
                               max_teleop=self.opts.overrides.get("max_teleop", p.max_teleop))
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
              overrides: dict | None = None, tseed: int | None = None) -> Path:
        """Train ``name`` (checkpoint folder and ledger key) with the ``stage`` config (default: name)
        and training seed ``tseed`` (default: the first of the bench's)."""
        stage = stage or name
        tseed = self._tseed(tseed)
        part = self.seed_part(tseed)
        out_dir = self.task_dir(task) / part / "ckpt" / name
        where = f", training seed {tseed}" if len(self.opts.seeds) > 1 else ""

        def run():
            cfg = training_config(self.preset, stage, tseed, self.opts.progress, overrides)
            ckpt = Path(fn(cfg, out_dir))
            return ckpt, {"steps": self.preset.steps.get(stage), "stage": stage, "train_seed": tseed}

        entry = self._step(f"{task}/{part}train/{name}", run,
                           f"{task}: train {name} ({self.preset.steps.get(stage)} steps{where})")
        return self.out / entry["output"]

    def bridge_trainings(self, task: str, data: dict[str, Path], tseed: int | None = None) -> dict[str, Path]:
        """BRIDGE's three stages: base -> support (base frozen) -> router."""
        from bridge.training import stages

        base, sup = [str(data["base"])], [str(data["support"])]
        ck = {}
        ck["base"] = self.train(task, "base", lambda cfg, d: stages.train_base(cfg, base, str(d), resume=True),
                                tseed=tseed)
        ck["support"] = self.train(task, "support", lambda cfg, d: stages.train_support(
            cfg, str(ck["base"]), sup, str(d), resume=True), tseed=tseed)
        ck["router"] = self.train(task, "router", lambda cfg, d: stages.train_router(
            cfg, str(ck["base"]), str(ck["support"]), base, sup, str(d), resume=True), tseed=tseed)
        return ck

    def baseline_trainings(self, task: str, data: dict[str, Path], tseed: int | None = None) -> dict[str, Path]:
        """The two baselines, which need nothing from BRIDGE's stages."""
        from bridge.training import stages

        base, sup, tele = [str(data["base"])], [str(data["support"])], [str(data["full_teleop"])]
        return {"teleop": self.train(task, "teleop",
                                     lambda cfg, d: stages.train_teleop(cfg, tele, str(d), resume=True), tseed=tseed),
                "mix": self.train(task, "mix", lambda cfg, d: stages.train_mix(cfg, base, sup, str(d), resume=True),
                                  tseed=tseed)}

    def baselines(self, task: str, data: dict[str, Path], tseed: int | None = None) -> None:
        """The two baselines end to end (trainings, then evaluations): what ``jobs=2`` runs beside."""
        ck = self.baseline_trainings(task, data, tseed)
        for m in BESIDE_METHODS:
            self.evaluation(task, m, ck[CKPT_OF[m]], tseed=tseed)

    def bridge_on(self, task: str, tag: str, base_ckpt: Path, base_paths: list[str], support_paths: list[str]) -> Path:
        """Stages 2-3 on other support data (the base stays the given, frozen one): the BRIDGE checkpoint."""
        from bridge.training import stages

        sup = self.train(task, f"support_{tag}", lambda cfg, d: stages.train_support(
            cfg, str(base_ckpt), support_paths, str(d), resume=True), stage="support")
        return self.train(task, f"router_{tag}", lambda cfg, d: stages.train_router(
            cfg, str(base_ckpt), str(sup), base_paths, support_paths, str(d), resume=True), stage="router")

    # -- 3. evaluation
    def evaluation(self, task: str, method: str, ckpt: Path, smooth_s: float | None = None, robot: str = "A",
                   image_size: int | None = None, tseed: int | None = None, pin: str | None = None,
                   start: str | None = None, support_gains: str | None = None) -> list[TrialResult]:
        """The paper's protocol on ``ckpt`` (on sim ``robot``, with wrist images of ``image_size``
        pixels when given; ``smooth_s``: the runtime's smooth transitions, gain ramp and action blend
        of that many seconds, instead of a hard switch).  ``tseed`` (the training seed of ``ckpt``)
        only files the trials: every training seed meets the same trial seeds (the bench's
        ``--seed``), so methods pair up trial for trial within each training seed.  ``pin``: run
        that expert alone (``SwitchingConfig.pin``); ``start``: the reset's start (``pre_insert``:
        where the support demos start); ``support_gains="base"``: the support expert runs at the base
        expert's gains instead of those recorded with its training data."""
        from bridge.eval.trials import evaluate
        from bridge.policy import BridgePolicy

        if image_size is None and self.preset.obs_mode == "rgb":
            image_size = self.preset.image_size
        part = self.seed_part(self._tseed(tseed))
        final = self.task_dir(task) / part / "eval" / f"{method}.json"
        partial = final.with_name(f"{method}.trials.json")  # per-trial progress, for resume

        def run():
            done = _load_trials(partial)
            policy = BridgePolicy.from_pretrained(str(ckpt))
            if pin is not None:
                policy.cfg.switching.pin = pin
                policy.cfg.validate()
            if support_gains == "base":
                policy.set_gains("support", replace(policy.experts["base"].gains))
            elif support_gains is not None:
                raise ConfigError(f"support_gains={support_gains!r}: only 'base' is known")
            if smooth_s is not None:
                policy.cfg.switching.ramp_s = smooth_s
                policy.cfg.switching.blend_s = smooth_s

            def keep(trials):
                write_json_atomic(partial, [t.to_dict() for t in trials])

            batching: dict = {}  # passed only when asked for: evaluate's own defaults otherwise
            if self.opts.envs is not None:
                batching["envs"] = int(self.opts.envs)
            workers = self.opts.workers
            if workers is None and self.opts.jobs > 1:
                workers = 1  # the other job's process evaluates on the other core
            if workers is not None:
                batching["workers"] = int(workers)
            trials = evaluate(policy, task, trials_per_position=self.preset.trials(task), seed=self.opts.seed,
                              method=method, max_retries=self.preset.max_fault_retries, done=done, on_trial=keep,
                              max_episode_s=self.preset.max_episode_s, replan_period_s=self.preset.replan_period_s,
                              progress=self.opts.progress, threads=1,  # batch-1 steps: see evaluate
                              env_kwargs=_env_kwargs(robot, image_size),
                              reset_options={"start": start} if start else None, **batching)
            write_json_atomic(final, [t.to_dict() for t in trials])
            partial.unlink(missing_ok=True)
            return final, {"trials": len(trials)}

        where = "" if robot == "A" else f" on robot {robot}"
        if len(self.opts.seeds) > 1:
            where += f", training seed {self._tseed(tseed)}"
        entry = self._step(f"{task}/{part}eval/{method}", run, f"{task}: evaluate {method}{where}")
        return _load_trials(self.out / entry["output"])

    # -- 4. analysis
    def analysis(self, task: str, data: dict[str, Path], bridge_ckpt: Path) -> dict:
        final = self.task_dir(task) / "analysis.json"

        def run():
            from bridge.eval.analysis import task_analysis

            an = task_analysis(task, data, bridge_ckpt, seed=self.opts.seed)
            with staged_output(final) as tmp:
                write_json_atomic(tmp, an)
            return final, {}

        entry = self._step(f"{task}/analysis", run, f"{task}: router analysis, dataset statistics, figures data")
        return json.loads((self.out / entry["output"]).read_text())

    def router_of_seed(self, task: str, data: dict[str, Path], bridge_ckpt: Path, tseed: int) -> dict:
        """Training seed ``tseed``'s router on the held-out frames (``analysis.router_summary``)."""
        part = self.seed_part(tseed)
        final = self.task_dir(task) / part / "router.json"

        def run():
            from bridge.eval.analysis import router_summary

            write_json_atomic(final, router_summary(bridge_ckpt, data["eval"]))
            return final, {}

        entry = self._step(f"{task}/{part}router", run,
                           f"{task}: the router on held-out frames, training seed {self._tseed(tseed)}")
        return json.loads((self.out / entry["output"]).read_text())

    def demonstrator(self, task: str) -> dict:
        """The scripted demonstrators' success from this bench's evaluation resets (the experts' ceiling)."""
        final = self.task_dir(task) / "demonstrator.json"

        def run():
            from bridge.eval.demonstrator import demonstrator_success

            res = demonstrator_success(task, self.preset.trials(task), seed=self.opts.seed)
            write_json_atomic(final, res)
            return final, {}

        entry = self._step(f"{task}/demonstrator", run,
                           f"{task}: the scripted demonstrators from the evaluation resets")
        return json.loads((self.out / entry["output"]).read_text())

    # -- the whole task
    def seed_run(self, task: str, data: dict[str, Path], tseed: int) -> tuple[dict[str, Path], dict[str, list]]:
        """Every method trained with training seed ``tseed`` and evaluated: (checkpoints, trials per method)."""
        part = self.seed_part(tseed)
        keys_beside = tuple(f"{part}{k}" for k in ("train/teleop", "train/mix", *(f"eval/{m}" for m in BESIDE_METHODS)))
        with beside(self, task, "baselines", data, tseed, keys=keys_beside):
            ck = self.bridge_trainings(task, data, tseed)
            # BRIDGE and the base policy; the baselines come after (jobs=1) or run beside (jobs=2)
            done = {m: self.evaluation(task, m, ck[CKPT_OF[m]], tseed=tseed) for m in METHODS
                    if m not in BESIDE_METHODS}
            # what needs only BRIDGE's stages runs here too, while the baselines (the longer side with
            # jobs=2) still train beside; each is a ledger part, so run_task reads them back
            if self.preset.demonstrator:  # each expert against its demonstrator: the support expert alone
                done[SUPPORT_ALONE] = self.evaluation(task, SUPPORT_ALONE, ck["support"], tseed=tseed,
                                                      pin="support", start="pre_insert")
                self.demonstrator(task)
            if tseed == self.opts.seeds[0]:
                self.analysis(task, data, ck[CKPT_OF["bridge"]])
            self.router_of_seed(task, data, ck[CKPT_OF["bridge"]], tseed)
        ck.update(self.baseline_trainings(task, data, tseed))  # with jobs=2 done beside: the ledger skips them
        for m in METHODS:
            if m not in done:  # jobs=2: read back
                done[m] = self.evaluation(task, m, ck[CKPT_OF[m]], tseed=tseed)
        return ck, done

    def run_task(self, task: str) -> dict:
        data = self.datasets(task)  # one dataset per task, shared by every training seed
        seeds = self.opts.seeds
        runs = {ts: self.seed_run(task, data, ts) for ts in seeds}
        positions, rubric = _task_layout(task)
        res = {"info": {"positions": positions, "rubric": rubric, "trials_per_position": self.preset.trials(task),
                        "train_seeds": list(seeds), "datasets": "shared by every training seed",
                        "trial_seeds": f"the same for every training seed (bench seed {self.opts.seed})",
                        "dataset_digests": dataset_digests(data)}}
        per_method = {m: {ts: runs[ts][1][m] for ts in seeds} for m in METHODS}
        for m in METHODS:
            res[m] = pooled(per_method[m], positions, rubric)
            res[m]["trials_detail"] = [{**t.to_dict(), "train_seed": ts} for ts in seeds for t in per_method[m][ts]]
        res["comparisons"] = comparisons(per_method)
        first = seeds[0]  # the analysis builds on the first training seed's run
        ckpts = {m: runs[first][0][CKPT_OF[m]] for m in METHODS}
        studies = self.studies_over_seeds(task, data, runs, per_method, positions, rubric)
        if studies:
            res["studies"] = studies
        res["analysis"] = self.analysis(task, data, ckpts["bridge"])
        res["analysis"]["time_match"] = self.ledger.get(f"{task}/time_match")
        res["analysis"]["router_by_seed"] = {str(ts): self.router_of_seed(task, data, runs[ts][0][CKPT_OF["bridge"]],
                                                                          ts) for ts in seeds}
        if self.preset.demonstrator:
            from bridge.eval.demonstrator import experts_against_demonstrators

            res["demonstrator"] = self.demonstrator(task)
            res["experts"] = experts_against_demonstrators(
                {m: per_method[m] for m in ("base_teleop", "base_handheld")} |
                {SUPPORT_ALONE: {ts: runs[ts][1][SUPPORT_ALONE] for ts in seeds}}, res["demonstrator"])
        return res

    # -- 5. optional studies (appendix)
    def studies_over_seeds(self, task, data, runs, per_method, positions, rubric) -> dict:
        """The studies on each of :attr:`BenchOptions.studied_seeds`, every one on that seed's
        checkpoints and trials, pooled over them as ``bridge report`` pools directories."""
        from bridge.eval.seed_merge import pool_study

        by_seed = []
        for ts in self.opts.studied_seeds:
            run = TaskRun(task, data, runs[ts][0], {m: per_method[m][ts] for m in METHODS}, positions, rubric, ts)
            here, there = split_studies(self.studies_of(task)) if self.opts.jobs >= 2 else (self.studies_of(task), [])
            part = self.seed_part(ts)
            keys = tuple(f"{part}eval/{m}" for n in there for m in STUDY_REGISTRY[n].evaluates)
            self._studying = ts
            try:
                with beside(self, task, "studies_beside", ts, tuple(there), keys=keys):
                    got = self.studies(run, here if there else None)
                if there:  # what ran beside, read back from the ledger
                    got.update(self.studies(run, there))
            finally:
                self._studying = None
            by_seed.append((ts, {n: got[n] for n in STUDY_REGISTRY if n in got}))
        out = {}
        for name in by_seed[0][1]:
            held = [(f"training seed {ts}", st[name]) for ts, st in by_seed]
            out[name] = held[0][1] if len(held) == 1 else pool_study(task, name, held, positions, rubric)
        return out

    def studies_of(self, task: str) -> list[str]:
        """The requested studies that run on ``task``, in the registry's order."""
        return [n for n, st in STUDY_REGISTRY.items() if n in self.opts.studies and task in st.tasks]

    def studies(self, run: TaskRun, names: list[str] | None = None) -> dict:
        """The requested studies (or ``names`` of them) that run on this task, in the registry's order."""
        out = {}
        for name, study in STUDY_REGISTRY.items():
            if name not in self.opts.studies or (names is not None and name not in names):
                continue
            if run.task not in study.tasks:
                _say(f"[bench] {run.task}: {name} study skipped (runs on {', '.join(study.tasks)})")
                continue
            out[name] = {**study.run(self, run), "_train_seeds": [run.train_seed]}
        return out

    def studies_beside(self, task: str, tseed: int, names: tuple[str, ...]) -> None:
        """The second process's share of a training seed's studies (``--jobs 2``): the main
        methods' checkpoints and trials come back from the ledger, the studies record their parts
        into it, and the main process then reads them back."""
        data = self.datasets(task)
        ck, done = self.seed_run(task, data, tseed)
        positions, rubric = _task_layout(task)
        run = TaskRun(task, data, ck, {m: done[m] for m in METHODS}, positions, rubric, tseed)
        self._studying = tseed
        self.studies(run, list(names))

    def run(self) -> dict:
        import torch

        if self.opts.threads:
            torch.set_num_threads(int(self.opts.threads))
        check_obs_mode(self.preset)
        cfg = {}
        for stage in ("base", "support", "router", "teleop", "mix"):
            try:
                cfg[stage] = training_config(self.preset, stage, self.opts.seed).to_dict()
            except Exception as e:  # recorded; the training step raises it properly
                cfg[stage] = {"error": str(e)}
        manifest = check_or_write_manifest(self.opts, cfg, self.code)
        self.ledger = Ledger(self.out)  # as the check left it (--redo-changed forgets parts)
        mine: dict = {}
        for task in self.opts.tasks:
            mine[task] = self.for_task(task).run_task(task)
            # re-read before writing: another process on this directory may have reported other tasks
            results = {**_load_existing_results(self.out), **mine}
            results["_meta"] = self._meta(manifest, results)
            report_mod.write(results, self.out)  # after every task: finished parts are reportable
        results = {**_load_existing_results(self.out), **mine}
        results["_meta"] = self._meta(manifest, results)
        report_mod.write(results, self.out)
        bench_manifest.note_parts(self.out)
        return results

    def _meta(self, manifest: dict, results: dict) -> dict:
        p = self.opts.preset
        ledger = Ledger(self.out)  # as on disk: includes what another process on this directory recorded
        tasks = [t for t in TASKS if t in results or t in self.opts.tasks]
        sizes = {}
        for t in tasks:
            own = p.for_task(t)
            sizes[t] = {"base": p.counts(t)[0], "support": p.counts(t)[1], "eval": p.eval_demos,
                        "full_teleop": ledger.entries.get(f"{t}/time_match", {}).get("n_teleop"),
                        "trials_per_position": p.trials(t), "replan_period_s": own.replan_period_s,
                        "perturb": own.perturb, "perturb_until": own.perturb_until,
                        **({"steps": dict(own.steps)} if own.steps != p.steps else {})}
        return {"preset": p.name, "seed": self.opts.seed, "train_seeds": list(self.opts.seeds),
                "datasets": "one dataset per task, shared by every training seed",
                "trial_seeds": "the same for every training seed (from --seed); pairs for McNemar within a seed",
                "code": {"commit": self.code.get("commit"), "dirty": self.code.get("dirty"),
                         "parts_by_commit": bench_manifest.parts_by_commit(ledger.entries)},
                "command": self.opts.command,
                "version": manifest.get("versions", {}).get("bridge-policy"), "steps": dict(p.steps), "sizes": sizes,
                "note": (f"Sizes: {json.dumps(sizes)}; training steps per stage: {json.dumps(p.steps)} "
                         "(a task with its own: its sizes). "
                         "Simulated benchmark (bridge.sim), "
                         + (f"{p.image_size}-px wrist-camera images." if p.obs_mode == "rgb"
                            else "low-dim observations."))}


def dataset_digests(data: dict[str, Path]) -> dict[str, str]:
    """Each dataset's :func:`~bridge.data.replay_buffer.content_digest` (those on disk): what lets
    benches of one task run seed by seed in several places merge (``bridge report``)."""
    from bridge.data.replay_buffer import content_digest

    return {role: content_digest(p) for role, p in sorted(data.items()) if Path(p).exists()}


def _env_kwargs(robot: str, image_size: int | None) -> dict:
    kw: dict = {} if robot == "A" else {"robot": robot}
    if image_size:
        kw.update(obs_mode="rgb", image_size=int(image_size))
    return kw


def _task_layout(task: str) -> tuple[list[str], dict]:
    """A task's fixture positions and rubric (from its env)."""
    from bridge.sim import make_env

    env = make_env(task)
    try:
        return list(env.positions), dict(env.rubric)
    finally:
        env.close()


def split_studies(names: list[str]) -> tuple[list[str], list[str]]:
    """Studies for two processes, each a whole study (their parts are disjoint by declaration):
    the costliest first onto the lighter side, a training costing more than a dataset and a
    dataset more than an evaluation.  (here, beside); nothing beside with fewer than two."""
    if len(names) < 2:
        return list(names), []

    def cost(n):
        st = STUDY_REGISTRY[n]
        return 4 * len(st.trains) + 2 * len(st.datasets) + len(st.evaluates)

    sides: tuple[list[str], list[str]] = ([], [])
    load = [0, 0]
    for n in sorted(names, key=cost, reverse=True):
        i = int(load[1] < load[0])
        sides[i].append(n)
        load[i] += cost(n)
    order = {n: i for i, n in enumerate(names)}
    return sorted(sides[0], key=order.get), sorted(sides[1], key=order.get)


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
        seeds=(), study_seeds=(), allow_code_change: bool = False, redo_changed: bool = False, envs: int | None = None,
        workers: int | None = None,
        preset_overrides: dict | None = None, **overrides) -> dict:
    """Run (or resume) a bench; returns the results dict also written to ``out/results.json``.

    ``seed`` fixes the datasets and the trial seeds; ``seeds`` are the training seeds (default: ``seed``
    alone), each of which trains and evaluates every method on those same datasets and trials.
    ``preset_overrides`` replace fields of the preset (:meth:`Preset.override`; recorded in the
    manifest like the preset itself, so a resume with other ones is refused).  ``redo_changed``: a stage
    whose training config changed since the bench started is retrained, with everything built on it
    (:data:`bench_manifest.STAGE_PARTS`), and a change of the preset's rollout fields alone
    (:data:`bench_manifest.ROLLOUT_FIELDS`) re-runs the evaluations, instead of the resume being refused."""
    tasks = TASKS if task == "all" else (task,)
    bad = [x for x in studies if x not in STUDIES]
    if bad:
        raise ConfigError(f"unknown study {bad[0]!r}; choose from {STUDIES}")
    for t in tasks:
        if t not in TASKS:
            raise ConfigError(f"unknown task {t!r}; choose one of {TASKS} or 'all'")
    opts = BenchOptions(out=Path(out), tasks=tuple(tasks), preset=get_preset(preset).override(preset_overrides),
                        seed=seed, command=command, studies=tuple(studies), progress=progress, threads=threads,
                        overrides=overrides, jobs=int(jobs), train_seeds=tuple(int(x) for x in seeds),
                        study_seeds=tuple(int(x) for x in study_seeds),
                        allow_code_change=bool(allow_code_change), redo_changed=bool(redo_changed),
                        envs=envs, workers=workers)
    if len(set(opts.seeds)) != len(opts.seeds):
        raise ConfigError(f"--seeds lists a training seed twice: {list(opts.seeds)}")
    off = [s for s in opts.study_seeds if s not in opts.seeds]
    if off or len(set(opts.study_seeds)) != len(opts.study_seeds):
        raise ConfigError(f"--study-seeds {list(opts.study_seeds)}: each must be one of the bench's training seeds "
                          f"{list(opts.seeds)}, once")
    if opts.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    if not os.access(opts.out.parent if opts.out.parent.exists() else Path.cwd(), os.W_OK):
        raise BridgeError(f"{opts.out}: cannot write here")
    return Bench(opts).run()
