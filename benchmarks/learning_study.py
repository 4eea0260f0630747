"""What limits the CPU-size diffusion experts: the teleop base's closed-loop success against training
steps, for each lever, on the full task (issue: experts that learn what they were shown).

    python benchmarks/learning_study.py --out runs/learning                      # every job, resumable
    python benchmarks/learning_study.py --out runs/learning --shard 0/2 &        # one process per core
    python benchmarks/learning_study.py --out runs/learning --shard 1/2 &
    python benchmarks/learning_study.py --out runs/learning --report             # tables + figure

Processes given overlapping ``--levers`` share the work: a job another process runs is skipped.

Datasets are the ``cpu`` bench's without perturbations (``bridge.eval.bench.Bench.datasets``: the
scripted demos a ``bridge bench --preset cpu --preset-set perturb=0`` run trains on, as in
results/cpu_unperturbed); ``--data-from DIR`` reuses a bench directory's. A
*training lever* trains the teleop baseline (``configs/cpu/teleop.yaml`` plus its overrides) on the
full-teleop demos, in stages to each of ``--steps`` (a run resumed to more steps is the same run:
the learning rate is constant after warm-up), and evaluates the policy after each stage with the
paper's protocol (``--trials`` per position, faulted attempts re-run up to 10 times, the bench's
trial seeds).  An *inference lever* re-evaluates a training lever's final policy with another DDIM
step count, eta or replanning period.  Every finished evaluation is a file; a killed run resumes.

Prints the CPU and load; ``results.json`` holds per lever and step the pooled success over training
seeds with Wilson 95 % intervals, the per-seed figures, the training wall time and the git commit.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

# one thread per process: two shards share the two cores
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@dataclass(frozen=True)
class Lever:
    name: str
    help: str
    train: dict = field(default_factory=dict)  # overrides of configs/cpu/teleop.yaml
    demos_scale: float = 1.0  # full-teleop demos: this many times the bench's (extra demos, other seeds)
    # full-teleop demos recorded again, same count and episode seeds, with the commands perturbed by
    # this much (m) and the recorded actions recovering (bridge.sim.recording.Perturbation): instead of the bench's
    perturb: float = 0.0
    perturb_until: str = "phase"  # ... until (bridge.sim.recording.PERTURB_UNTIL)
    of: str | None = None  # an inference lever: re-evaluate this training lever's final policy ...
    sampler: dict = field(default_factory=dict)  # ... with DDIM {"steps": n, "eta": e}
    replan_period_s: float | None = None  # ... or this replanning period (None: the bench's 0.4 s)
    # False: every step count is its own run from scratch (a schedule that depends on the run's
    # length, e.g. a cosine to zero, is not the same run resumed); True: one run resumed to each
    staged: bool = True


def _head(**kw) -> dict:
    return {"policy": {"base": {"head": kw}}}


LEVERS = {lv.name: lv for lv in [
    Lever("baseline", "configs/cpu/teleop.yaml as the cpu bench trains it (epsilon, DDIM 16, eta 1)"),
    Lever("sample", "the head predicts the clean action chunk (x0) instead of the noise; DDIM eta 0",
          _head(prediction_type="sample", ddim_eta=0.0)),
    Lever("lr_batch", "learning rate 1e-3 at batch 128 (baseline 5e-4 at 64)",
          {"train": {"batch_size": 128, "optim": {"lr": 1e-3}}}),
    Lever("wide", "U-Net down dims 64/128/256 (baseline 32/64/128)", _head(down_dims=[64, 128, 256])),
    Lever("demos_x2", "twice the full-teleop demonstrations", demos_scale=2.0),
    Lever("perturbed", "the same full-teleop demos recorded with 3 mm command perturbations (DART-style recoveries)",
          perturb=0.003),
    Lever("perturbed_force", "the perturbed demos, with the EE-frame force in the state (policy.use_force): in "
          "a push the command runs up to ~13 mm ahead of the pose, and the force says by how much",
          {"policy": {"use_force": True}}, perturb=0.003),
    Lever("perturbed_force_x2", "perturbed_force on twice the full-teleop demos (the extra ones perturbed too)",
          {"policy": {"use_force": True}}, perturb=0.003, demos_scale=2.0),
    Lever("perturbed_force_lr2e-3", "perturbed_force at learning rate 2e-3 (the preset's 5e-4; same batch, so the "
          "same cost per step)", {"policy": {"use_force": True}, "train": {"optim": {"lr": 2e-3}}}, perturb=0.003),
    Lever("cosine", "the learning rate decays along a cosine to zero at the last step (the configs': constant "
          "after warm-up); each step count its own run", {"train": {"optim": {"schedule": "cosine"}}}, staged=False),
    Lever("batch128", "batch 128 at the same learning rate (a step costs ~1.65x batch 64's on one core)",
          {"train": {"batch_size": 128}}),
    Lever("perturbed8_force", "perturbed_force with 8 mm perturbations: the ~10 mm a pipe policy drifts past the "
          "opening in closed loop (3 mm: the bench's)", {"policy": {"use_force": True}}, perturb=0.008),
    Lever("perturbed8_force_contact", "perturbed8_force with the perturbations on over the opening until the part is "
          "about to touch (perturb_until=contact; the bench's stop at the support phase, 20 mm above the rim)",
          {"policy": {"use_force": True}}, perturb=0.008, perturb_until="contact"),
    Lever("perturbed_force_contact", "perturbed_force (3 mm) with perturb_until=contact",
          {"policy": {"use_force": True}}, perturb=0.003, perturb_until="contact"),
    Lever("per_step", "the action chunk normalised per step (sampler.action_norm: per_step)",
          {"sampler": {"action_norm": "per_step"}}),
    Lever("per_step_b32", "per-step action normalisation at batch 32 (half the cost of a step)",
          {"sampler": {"action_norm": "per_step"}, "train": {"batch_size": 32}}),
    Lever("state1", "one state frame instead of three (no proprioceptive history)",
          {"policy": {"window": {"state_horizon": 1}}}),
    Lever("rot6d_identity", "the action's rot6d left unnormalised (UMI's convention)",
          {"sampler": {"action_rot6d": "identity"}}),
    Lever("ddim8", "baseline policy, DDIM 8 steps", of="baseline", sampler={"steps": 8}),
    Lever("ddim4", "baseline policy, DDIM 4 steps", of="baseline", sampler={"steps": 4}),
    Lever("eta0", "baseline policy, deterministic DDIM (eta 0)", of="baseline", sampler={"eta": 0.0}),
    Lever("replan0.2", "baseline policy, a new chunk every 0.2 s (2 actions executed per call)",
          of="baseline", replan_period_s=0.2),
    Lever("replan0.8", "baseline policy, a new chunk every 0.8 s (8 actions executed per call)",
          of="baseline", replan_period_s=0.8),
    Lever("contact_replan0.8", "perturbed8_force_contact's policy, a new chunk every 0.8 s (8 of its 24 actions "
          "executed per call)", of="perturbed8_force_contact", replan_period_s=0.8),
    Lever("contact_replan1.2", "perturbed8_force_contact's policy, a new chunk every 1.2 s (12 of its 24 actions)",
          of="perturbed8_force_contact", replan_period_s=1.2),
    Lever("contact3_replan0.8", "perturbed_force_contact's policy, a new chunk every 0.8 s",
          of="perturbed_force_contact", replan_period_s=0.8),
    Lever("force_replan0.8", "perturbed_force's policy, a new chunk every 0.8 s", of="perturbed_force",
          replan_period_s=0.8),
    Lever("sample_eta1", "sample-prediction policy, stochastic DDIM (eta 1)", of="sample", sampler={"eta": 1.0}),
    Lever("sample_ddim4", "sample-prediction policy, DDIM 4 steps", of="sample", sampler={"steps": 4}),
]}
# every study table is evaluated at this period (the cpu preset replans every 0.8 s: results/learning/replan)
REPLAN_S = 0.4


def data_preset(name: str = "cpu", changes: dict | None = None):
    """The study's datasets and training settings.  ``cpu``: the cpu preset's datasets recorded as
    the operators move (no perturbation: the ``perturbed`` lever is the comparison).  ``demo``:
    `bridge demo`'s as it makes them (12 time-matched teleop demos with its 3 mm perturbations; its
    learning rate and fault re-runs), so that a lever is measured at the demo's size."""
    from bridge.eval.presets import get_preset

    preset = get_preset("cpu").override({"perturb": 0.0}) if name == "cpu" else get_preset(name)
    return preset.override(changes)
SEED_STRIDE = 7919  # extra demos: seeds far from the bench's


def _say(msg: str) -> None:
    print(f"[learning] {msg}", flush=True)


def _git_commit() -> dict:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=20).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=20).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": dirty}


class Study:
    def __init__(self, out: Path, data_from: Path | None, trials: int, seed: int, preset: str = "cpu",
                 preset_changes: dict | None = None):
        self.out, self.trials, self.seed = out, trials, seed
        self.bench_dir = data_from or out / "bench"
        self.preset = data_preset(preset, preset_changes)

    @contextlib.contextmanager
    def _data_lock(self):
        """One process at a time makes datasets (the shards start together)."""
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / ".data.lock", "w") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    # -- data
    def datasets(self, task: str) -> dict[str, Path]:
        from bridge.eval.bench import Bench, BenchOptions

        with self._data_lock():
            b = Bench(BenchOptions(out=self.bench_dir, tasks=(task,), preset=self.preset, seed=self.seed,
                                   progress=False))
            return b.datasets(task)

    def teleop_paths(self, task: str, lever: Lever) -> list[str]:
        from bridge.atomic_io import atomic_dir
        from bridge.data.replay_buffer import ReplayBuffer
        from bridge.sim import demos

        data = self.datasets(task)
        paths = [str(data["full_teleop"])]
        if lever.perturb > 0:
            paths = [str(self.perturbed_teleop(task, lever.perturb, paths[0], lever.perturb_until))]
        if lever.demos_scale > 1.0:
            n = ReplayBuffer.open(str(data["full_teleop"])).n_episodes
            extra = int(round(n * (lever.demos_scale - 1.0)))
            tag = f"_perturb{lever.perturb * 1000:g}mm" if lever.perturb > 0 else ""
            tag += "" if lever.perturb_until == "phase" else f"_until_{lever.perturb_until}"
            final = self.out / task / "data" / f"full_teleop_extra{extra}{tag}.zarr"
            with self._data_lock():
                if not final.exists():
                    _say(f"{task}: generate {extra} extra teleop demos{tag.replace('_', ' ')}")
                    final.parent.mkdir(parents=True, exist_ok=True)
                    with atomic_dir(final) as tmp:  # atomic_dir made the empty temp folder
                        demos.generate(task, "teleop", extra, seed=SEED_STRIDE * (1 + self.seed), out=str(tmp),
                                       progress=False, overwrite=True, perturb=lever.perturb,
                                       perturb_until=lever.perturb_until)
            paths.append(str(final))
        return paths

    def perturbed_teleop(self, task: str, perturb: float, like: str, until: str = "phase") -> Path:
        """The bench's full-teleop set recorded again from the same episode seeds with perturbed commands."""
        from bridge.atomic_io import atomic_dir
        from bridge.data.replay_buffer import ReplayBuffer
        from bridge.eval.bench import Bench, BenchOptions
        from bridge.sim import demos

        n = ReplayBuffer.open(like).n_episodes
        tag = "" if until == "phase" else f"_until_{until}"
        final = self.out / task / "data" / f"full_teleop_perturb{perturb * 1000:g}mm{tag}.zarr"
        with self._data_lock():
            if not final.exists():
                bench = Bench(BenchOptions(out=self.bench_dir, tasks=(task,), preset=self.preset,
                                           seed=self.seed, progress=False))
                _say(f"{task}: record the {n} full-teleop demos again with {perturb * 1000:g} mm perturbations")
                final.parent.mkdir(parents=True, exist_ok=True)
                with atomic_dir(final) as tmp:
                    demos.generate(task, "teleop", n, seed=bench.seed_for(task, "full_teleop"), out=str(tmp),
                                   progress=False, overwrite=True, perturb=perturb, perturb_until=until)
        return final

    # -- one job: a training lever on one task and training seed, to every step count
    def run_training(self, task: str, lever: Lever, tseed: int, steps: list[int]) -> None:
        from bridge.training import stages
        from bridge.training.config import load_config, merge_overrides

        where = self.out / task / lever.name / f"seed{tseed}"
        paths = self.teleop_paths(task, lever)
        for n in steps:
            result = where / f"eval_step{n}.json"
            if result.exists():
                continue
            over = merge_overrides(dict(self.preset.config_overrides),
                                   {"train": {"seed": tseed, "max_steps": n, "logging": {"progress_bar": False}}})
            cfg = load_config("cpu/teleop", overrides=merge_overrides(over, lever.train))
            _say(f"{task} {lever.name} seed {tseed}: train to {n} steps")
            t0 = time.perf_counter()
            ckpt_dir = where / ("ckpt" if lever.staged else f"ckpt_step{n}")
            ckpt = stages.train_teleop(cfg, paths, str(ckpt_dir), resume=True, steps=n)
            train_s = time.perf_counter() - t0
            self.evaluate(task, lever, tseed, n, ckpt, result, train_s)

    def run_inference(self, task: str, lever: Lever, tseed: int, steps: list[int]) -> None:
        n = max(steps)
        src = self.out / task / lever.of / f"seed{tseed}"
        result = self.out / task / lever.name / f"seed{tseed}" / f"eval_step{n}.json"
        if result.exists():
            return
        if not (src / f"eval_step{n}.json").exists():
            _say(f"{task} {lever.name} seed {tseed}: waits for {lever.of} at {n} steps (run it first)")
            return
        ckpt = src / ("ckpt" if LEVERS[lever.of].staged else f"ckpt_step{n}")
        self.evaluate(task, lever, tseed, n, ckpt / "policy", result, None)

    def evaluate(self, task: str, lever: Lever, tseed: int, n: int, ckpt, result: Path, train_s) -> None:
        from bridge.atomic_io import write_json_atomic
        from bridge.eval.success_stats import trial_outcomes
        from bridge.eval.trials import evaluate
        from bridge.policy import BridgePolicy

        policy = BridgePolicy.from_pretrained(str(ckpt))
        if lever.sampler:
            policy.experts["base"].head.set_sampler(lever.sampler.get("steps"), lever.sampler.get("eta"))
        _say(f"{task} {lever.name} seed {tseed}: evaluate at {n} steps")
        t0 = time.perf_counter()
        trials = evaluate(policy, task, trials_per_position=self.trials, seed=self.seed, method=lever.name,
                          max_retries=self.preset.max_fault_retries, replan_period_s=lever.replan_period_s or REPLAN_S,
                          threads=1, workers=1)
        write_json_atomic(result, {"task": task, "lever": lever.name, "train_seed": tseed, "steps": n,
                                   "train_wall_s": train_s, "eval_wall_s": time.perf_counter() - t0,
                                   "code": _git_commit(), "trials": [t.to_dict() for t in trials]})
        ok = sum(o.success for o in trial_outcomes(trials))
        _say(f"{task} {lever.name} seed {tseed} step {n}: {ok} successes in {len(trial_outcomes(trials))} trials")


@contextlib.contextmanager
def _job_lock(where: Path):
    """True when this process holds the job (several processes with overlapping --levers skip each
    other's running jobs instead of training into the same folder)."""
    where.mkdir(parents=True, exist_ok=True)
    with open(where / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def jobs(tasks, levers, seeds, shard: int, shards: int) -> list[tuple[str, Lever, int]]:
    """This shard's jobs: training levers dealt out in turn (seed-major, so a partial run has every
    lever at the first seed), then the inference levers of the trainings this shard ran."""
    train = [(t, LEVERS[lv], s) for s in seeds for t in tasks for lv in levers if LEVERS[lv].of is None]
    mine = [j for k, j in enumerate(train) if k % shards == shard]
    ran = {(t, lv.name, s) for t, lv, s in mine}
    infer = [(t, LEVERS[lv], s) for s in seeds for t in tasks for lv in levers
             if LEVERS[lv].of is not None and (t, LEVERS[lv].of, s) in ran]
    return mine + infer


# ------------------------------------------------------------------------------------- report
def collect(out: Path) -> dict:
    from bridge.eval.success_stats import TrialResult, pooled
    from bridge.sim import make_env

    res: dict = {}
    for f in sorted(out.glob("*/*/seed*/eval_step*.json")):
        d = json.loads(f.read_text())
        res.setdefault(d["task"], {}).setdefault(d["lever"], {}).setdefault(int(d["steps"]), []).append(d)
    table: dict = {}
    for task, levers in res.items():
        env = make_env(task)
        positions, rubric = list(env.positions), dict(env.rubric)
        env.close()
        for lever, by_steps in levers.items():
            for n, runs in sorted(by_steps.items()):
                per_seed = {r["train_seed"]: [TrialResult.from_dict(t) for t in r["trials"]] for r in runs}
                agg = pooled(per_seed, positions, rubric)
                agg.pop("counts", None)
                agg["train_wall_s"] = [r["train_wall_s"] for r in runs]
                agg["commits"] = sorted({str(r["code"]["commit"]) for r in runs})
                table.setdefault(task, {}).setdefault(lever, {})[str(n)] = agg
    return table


def report(out: Path) -> None:
    from bridge.atomic_io import write_json_atomic, write_text_atomic
    from bridge.precision import cpu_model

    table = collect(out)
    write_json_atomic(out / "results.json", {"levers": {k: {"help": v.help, "train": v.train,
                                                           "demos_scale": v.demos_scale, "of": v.of,
                                                           "sampler": v.sampler,
                                                           "replan_period_s": v.replan_period_s}
                                                       for k, v in LEVERS.items()},
                                             "results": table, "cpu": cpu_model(), "code": _git_commit(),
                                             "command": " ".join(sys.argv)})
    lines = ["| task | lever | steps | seeds | success | 95 % CI | faults | gave up | train s (per seed) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for task, levers in table.items():
        for lever, by_steps in levers.items():
            for n, a in by_steps.items():
                lo, hi = a["ci95"]
                wall = ", ".join(f"{w:.0f}" for w in a["train_wall_s"] if w is not None) or "-"
                lines.append(f"| {task} | {lever} | {n} | {len(a['seeds'])} | {a['successes']}/{a['trials']} "
                             f"({100 * a['success_rate']:.0f} %) | [{100 * lo:.0f}, {100 * hi:.0f}] | {a['faults']} | "
                             f"{a['gave_up']} | {wall} |")
    write_text_atomic(out / "table.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    _figure(out, table)


def _figure(out: Path, table: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bridge.atomic_io import save_figure_atomic

    tasks = sorted(table)
    if not tasks:
        return
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for lever, by_steps in table[task].items():
            if LEVERS.get(lever) is not None and LEVERS[lever].of is not None:
                continue
            xs = sorted(int(n) for n in by_steps)
            p = [by_steps[str(n)]["success_rate"] for n in xs]
            lo = [by_steps[str(n)]["ci95"][0] for n in xs]
            hi = [by_steps[str(n)]["ci95"][1] for n in xs]
            line, = ax.plot(xs, p, marker="o", label=lever)
            ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.12)
        ax.set_title(f"{task}: teleop base, full task")
        ax.set_xlabel("training steps")
        ax.set_ylabel("success (Wilson 95 %)")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    save_figure_atomic(fig, out / "learning_curves.png")
    plt.close(fig)


def main(argv=None) -> int:
    from bridge.eval.cli import _assignment

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/learning"))
    ap.add_argument("--data-from", type=Path, default=None, help="a `bridge bench --preset cpu` directory")
    ap.add_argument("--preset", default="cpu", choices=("cpu", "demo"),
                    help="whose datasets, learning rate and fault re-runs (default cpu; demo: `bridge demo`'s)")
    ap.add_argument("--preset-set", action="append", default=[], metavar="FIELD=VALUE", type=_assignment,
                    help="replace a field of the preset, as `bridge bench --preset-set` does (e.g. scale=0.2)")
    ap.add_argument("--tasks", default="battery,pipe")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--steps", default="1000,2500,5000")
    ap.add_argument("--levers", default=",".join(LEVERS))
    ap.add_argument("--trials", type=int, default=3, help="trials per position")
    ap.add_argument("--seed", type=int, default=0, help="trial seeds (the bench's --seed)")
    ap.add_argument("--shard", default="0/1", help="i/n: run every n-th job from the i-th (one process per core)")
    ap.add_argument("--report", action="store_true", help="only collect what is done into tables and a figure")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.report:
        report(a.out)
        return 0
    import torch

    from bridge.precision import cpu_model

    torch.set_num_threads(1)
    _say(f"cpu: {cpu_model()}; load average {os.getloadavg()[0]:.1f}")
    bad = [x for x in a.levers.split(",") if x not in LEVERS]
    if bad:
        print(f"learning_study: unknown lever {bad[0]!r}; choose from {', '.join(LEVERS)}", file=sys.stderr)
        return 2
    i, n = (int(x) for x in a.shard.split("/"))
    study = Study(a.out, a.data_from, a.trials, a.seed, a.preset, dict(a.preset_set))
    steps = sorted(int(s) for s in a.steps.split(","))
    levers = a.levers.split(",")
    missing = sorted({LEVERS[x].of for x in levers if LEVERS[x].of and LEVERS[x].of not in levers})
    if missing:
        levers += missing  # an inference lever needs its training lever
    todo = jobs(a.tasks.split(","), levers, [int(s) for s in a.seeds.split(",")], i, n)
    for task, lever, tseed in todo:
        with _job_lock(a.out / task / lever.name / f"seed{tseed}") as mine:
            if not mine:
                _say(f"{task} {lever.name} seed {tseed}: another process runs it, skipped")
                continue
            if lever.of is None:
                study.run_training(task, lever, tseed, steps)
            else:
                study.run_inference(task, lever, tseed, steps)
    report(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
