"""Bench sizes: the paper's Table 1 proportions scaled to what a machine can afford.

Datasets keep the paper's base : support ratio per task (Table 1), the full-teleop set is sized by
collection time (base + support time budget / mean full-teleop episode duration, as the paper
time-matched it), and evaluation follows the paper's protocol (pulley 5 x C-L-R-T-B, pipe and
battery 10 x L-C-R) unless a preset says fewer trials.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import asdict, dataclass, field

from bridge.dataclass_build import float_text
from bridge.errors import ConfigError

TASKS = ("pipe", "battery", "pulley")
STAGES = ("base", "support", "router", "teleop", "mix")
# Table 1: base #, support #, full-teleop # (time-matched).
PAPER_COUNTS = {"pulley": (201, 50, 60), "pipe": (100, 81, 60), "battery": (290, 59, 100)}
PAPER_TRIALS = {"pulley": 5, "pipe": 10, "battery": 10}
# CPU sizes have no pretrained DINOv2 (nothing is downloaded at run time): a small random-init ViT,
# 56-px images -> 16 patch tokens of 14 px
SMALL_VIT = {"weights": None, "image_size": 56, "dim": 64,
             "dino_overrides": {"hidden_size": 64, "num_hidden_layers": 2, "num_attention_heads": 4,
                                "intermediate_size": 128, "patch_size": 14}}


@dataclass(frozen=True)
class Preset:
    name: str
    scale: float  # fraction of the paper's base/support counts
    min_demos: int  # floor for each of base and support
    eval_demos: int  # held-out full-teleop episodes with phase labels (router analysis)
    max_teleop: int | None  # cap on the time-matched full-teleop set (None: no cap)
    steps: dict = field(default_factory=dict)  # training steps per stage: base support router teleop mix
    batch_size: int | None = None  # None: the training config's
    trials_per_position: int | dict | None = None  # None: the paper's protocol; a dict: per task
    config: str = "cpu"  # training config name (configs/<name>/)
    max_fault_retries: int = 10  # re-runs of a faulted trial before it is given up (a failure, reported)
    max_episode_s: float | None = None  # rollout time limit; None: the env's own
    replan_period_s: float | None = None  # policy call period in rollouts; None: the runtime's default (0.2 s)
    # "rgb": every dataset records the wrist camera at image_size px and every evaluation renders it
    # (the training configs must be rgb ones); "lowdim": no images except the tokens study's
    obs_mode: str = "lowdim"
    # wrist-camera size of recorded and rendered images (rgb presets, the tokens study) and the
    # tokens study's encoder settings
    image_size: int = 56
    vision: dict = field(default_factory=lambda: dict(SMALL_VIT))
    # deep-merged onto every stage's training config (after the preset's steps and batch size):
    # `bridge bench --set KEY=VALUE`
    config_overrides: dict = field(default_factory=dict)
    # run the scripted demonstrators from the evaluation resets (results.json "demonstrator": the
    # ceiling of every expert; bridge.eval.demonstrator) and each expert against its own ("experts")
    demonstrator: bool = True
    # m: the teleoperated training sets (full teleop, support) are recorded with the commands
    # perturbed by about this much outside the support phase and the operator's recovering actions
    # (DART-style; `bridge sim demos --perturb`); 0: as the operator moves
    perturb: float = 0.0
    # where the perturbation stops (bridge.sim.recording.PERTURB_UNTIL): "phase" (the whole support
    # phase) or "contact" (until the part is about to touch the fixture)
    perturb_until: str = "phase"
    # a task's own values of the fields above, e.g. {"pipe": {"steps": {"teleop": 10000}, "perturb": 0.008}}:
    # the bench runs each task with :meth:`for_task`'s preset
    tasks: dict = field(default_factory=dict)

    def for_task(self, task: str) -> Preset:
        """This preset as ``task`` runs it: the task's entry of ``tasks`` replaces those fields."""
        own = self.tasks.get(task)
        if not own:
            return self
        return dataclasses.replace(self, tasks={}).override(own)

    def counts(self, task: str) -> tuple[int, int]:
        base, support, _ = PAPER_COUNTS[task]
        return max(self.min_demos, round(self.scale * base)), max(self.min_demos, round(self.scale * support))

    def trials(self, task: str) -> int:
        t = self.trials_per_position
        if isinstance(t, dict):
            t = t.get(task)
        return int(t or PAPER_TRIALS[task])

    def to_dict(self) -> dict:
        return asdict(self)

    def override(self, changes: dict | None) -> Preset:
        """This preset with some fields replaced (``bridge bench --steps/--scale/--trials/--preset-set``).

        ``steps`` may be one number for every stage or a dict merged onto the preset's;
        ``config_overrides`` merges onto the preset's.  A field changed here also replaces what
        ``tasks`` says of it (a stage's steps, per stage), so a command-line change reaches every
        task; ``tasks`` itself merges per task.  Unknown fields are a ConfigError."""
        if not changes:
            return self
        names = {f.name for f in dataclasses.fields(self)} - {"name"}
        bad = sorted(set(changes) - names)
        if bad:
            raise ConfigError(f"bench preset {self.name!r}: no field {bad[0]!r} to override; "
                              f"fields: {', '.join(sorted(names))}")
        new = dict(changes)
        floats = {n for n, tp in typing.get_type_hints(Preset).items() if tp in (float, float | None)}
        new.update({k: float_text(v) for k, v in new.items() if k in floats})
        if "steps" in new:
            steps = new["steps"]
            if isinstance(steps, dict):
                new["steps"] = {**self.steps, **{k: int(v) for k, v in steps.items()}}
            else:
                new["steps"] = {k: int(steps) for k in STAGES}
        if "config_overrides" in new:
            from bridge.training.config import merge_overrides

            new["config_overrides"] = merge_overrides(dict(self.config_overrides), dict(new["config_overrides"]))
        tasks = {t: dict(v) for t, v in self.tasks.items()}
        for t, v in dict(new.pop("tasks", None) or {}).items():
            if t not in TASKS:
                raise ConfigError(f"bench preset {self.name!r}: tasks: unknown task {t!r}; tasks: {', '.join(TASKS)}")
            tasks[t] = {**tasks.get(t, {}), **dict(v)}
        for own in tasks.values():
            for k in set(own) & set(changes) - {"tasks"}:
                if k == "steps" and isinstance(changes["steps"], dict) and isinstance(own["steps"], dict):
                    own["steps"] = {st: n for st, n in own["steps"].items() if st not in changes["steps"]}
                    if own["steps"]:
                        continue
                del own[k]
        new["tasks"] = {t: v for t, v in tasks.items() if v}
        return dataclasses.replace(self, **new).validate()

    def validate(self) -> Preset:
        where = f"bench preset {self.name!r}"
        if self.obs_mode not in ("lowdim", "rgb"):
            raise ConfigError(f"{where}: obs_mode: {self.obs_mode!r} is not 'lowdim' or 'rgb'")
        if self.perturb_until not in ("phase", "contact"):
            raise ConfigError(f"{where}: perturb_until: {self.perturb_until!r} is not 'phase' or 'contact'")
        bad = sorted(set(self.steps) - set(STAGES))
        if bad:
            raise ConfigError(f"{where}: steps: unknown stage {bad[0]!r}; stages: {', '.join(STAGES)}")
        for task, own in self.tasks.items():
            try:
                dataclasses.replace(self, tasks={}).override(own)
            except ConfigError as e:
                raise ConfigError(f"{where}: tasks: {task}: {str(e).removeprefix(where + ': ')}") from None
        for name, ok in (("scale", lambda: self.scale >= 0), ("min_demos", lambda: self.min_demos >= 1),
                         ("eval_demos", lambda: self.eval_demos >= 1), ("image_size", lambda: self.image_size >= 1),
                         ("perturb", lambda: 0 <= self.perturb <= 0.02),
                         ("max_fault_retries", lambda: self.max_fault_retries >= 0),
                         ("steps", lambda: all(int(v) >= 1 for v in self.steps.values()))):
            try:
                valid = ok()
            except (TypeError, ValueError):  # e.g. text where a number belongs
                valid = False
            if not valid:
                raise ConfigError(f"{where}: {name}: invalid value {getattr(self, name)!r}")
        return self


PRESETS: dict[str, Preset] = {
    # unit tests: a few demos, a few steps, one trial per position
    "tiny": Preset("tiny", scale=0.0, min_demos=3, eval_demos=2, max_teleop=3,
                   steps={"base": 3, "support": 3, "router": 3, "teleop": 3, "mix": 3}, batch_size=8,
                   trials_per_position=1, max_fault_retries=1, max_episode_s=3.0, demonstrator=False),
    # `bridge demo`: battery only, on 2 cores with its default --jobs 2 (the baselines' 2 x 3000 steps
    # on the second core, BRIDGE's 3000 + 1000 + router on the first).  The cpu preset's datasets
    # (scale 0.2: 58 handheld and 12 support demos, 28 time-matched teleop demos; perturbed 3 mm)
    # at 3000 steps and learning rate 2e-3 (the configs' 5e-4; the router keeps its router.lr).
    # On the same 30 trials (benchmarks/learning_study.py --preset demo) the teleop base seats 16/30
    # on 12 demos at 2000 and at 3000 steps, 35/60 on 28 demos at 2000 and 41/60 at 3000 (training
    # seeds 0, 1: 26 and 15 of 30), 18/30 on 42 demos at 3000; one training run to the next differs
    # by up to a third of the trials (results/learning/demo_size).  4 trials per position (12 per
    # method, batched), the demonstrators from the same resets and each expert against its own (the
    # support expert alone from pre_insert).  Timings and outcomes: docs/experiments.md ("The demo"),
    # results/demo.
    "demo": Preset("demo", scale=0.2, min_demos=6, eval_demos=4, max_teleop=40,
                   steps={"base": 3000, "support": 1000, "router": 200, "teleop": 3000, "mix": 3000},
                   trials_per_position=4, max_fault_retries=2, replan_period_s=0.4, perturb=0.003,
                   config_overrides={"train": {"optim": {"lr": 2e-3}}}),
    # `bridge bench --task all --preset cpu --jobs 2`: half of cpu_long's steps (at 2000 steps the
    # heads never picked, docs/experiments.md) and the paper's evaluation protocol: 10 trials per
    # position for pipe and battery, 5 for pulley, a faulted trial re-run up to 10 times.  The
    # teleoperated sets carry 3 mm DART-style perturbations: on battery they take the full-teleop
    # base from 8/30 to 20/30 on the same trials (docs/experiments.md, "Learning").  results/cpu_unperturbed
    # was made with perturb 0 (`--preset-set perturb=0` reproduces it).  The support expert trains as
    # long as the others: at 2500 steps it routed the pulley alone in 34/50 and inserted the pipe in
    # 5/30 at one seed, at 5000 25/25 and 25/30 (results/support_5000, docs/experiments.md).
    # Pipe trains every expert 10000 steps and perturbs its teleoperated demos by 8 mm: the pipe
    # teleop base reading the force seated 8/30 at 5000 steps and 16/30 at 10000 (two training
    # seeds), and 12/15 with 8 mm perturbations at 10000 (seed 0; results/learning/pipe_trials5).
    # Its policy drifts ~8 mm past the opening, beyond what 3 mm perturbations show.  The
    # perturbations stay on over the opening until the part is about to touch
    # (perturb_until="contact", so the support demos, which start over the opening, carry them
    # too): the pipe teleop base then seats 21/30 against 14/30 on the same trials (seed 0; 17/30 at
    # seed 1), where it had stalled 8 mm off the axis above the rim; battery 26/30 either way
    # (results/learning/contact).  A policy call every 0.8 s (8 of a chunk's 24 actions, not 4): every
    # new chunk is a fresh sample that kinks the command, and at 0.4 s the pipe policy's path over the
    # opening carries twice as many kinks, arrives off the axis more often and presses on the rim.  On
    # the same checkpoints and trials the teleop base seats the pipe in 55/60 at 0.8 s against 38/60
    # at 0.4 s (19 won, 2 lost), the battery in 58/60 against 52/60, and routes the pulley in 43/50
    # against 32/50 (16 won, 5 lost; results/learning/replan, docs/experiments.md).  Pulley trains
    # every expert 10000 steps too: at 0.8 s its handheld base (5000 steps) reached the loaded
    # routing phase in 25/50 trials (two training seeds), below 0.8 of its demonstrator; the seed-0
    # base trained on to 10000 steps reached it in 23/25 against 14/25 on the same trials (10 won,
    # 1 lost; results/learning/pulley_steps)
    "cpu": Preset("cpu", scale=0.2, min_demos=10, eval_demos=6, max_teleop=40,
                  steps={"base": 5000, "support": 5000, "router": 400, "teleop": 5000, "mix": 5000},
                  trials_per_position=dict(PAPER_TRIALS), max_fault_retries=10, replan_period_s=0.8,
                  perturb=0.003, perturb_until="contact",
                  tasks={"pipe": {"steps": {"base": 10000, "support": 10000, "teleop": 10000, "mix": 10000},
                                  "perturb": 0.008},
                         "pulley": {"steps": {"base": 10000, "support": 10000, "teleop": 10000, "mix": 10000}}}),
    # the cpu data and trials with 2x the training steps: what the experts need to be precise enough
    # to succeed on this machine (battery teleop head, 2 x L-C-R: 2000 steps no pick, 4000 steps
    # 3 picks, docs/experiments.md); ~1 h of training per task on one core, so run tasks side by side
    # (one `bridge bench --task T` per core into the same --out); an interrupted run resumes
    "cpu_long": Preset("cpu_long", scale=0.2, min_demos=10, eval_demos=6, max_teleop=40,
                       steps={"base": 10000, "support": 5000, "router": 400, "teleop": 10000, "mix": 10000},
                       trials_per_position={"pipe": 5, "battery": 5, "pulley": 2}, max_fault_retries=3,
                       replan_period_s=0.4),
    # the paper's sizes (GPU): Table 1 counts, 300 epochs-scale training
    "paper": Preset("paper", scale=1.0, min_demos=1, eval_demos=20, max_teleop=None,
                    steps={"base": 200_000, "support": 60_000, "router": 20_000, "teleop": 200_000, "mix": 200_000},
                    trials_per_position=None, config="paper", max_fault_retries=10, obs_mode="rgb", image_size=224,
                    vision={"weights": "facebook/dinov2-small", "image_size": 518}),
    # `bridge bench --task battery --preset cpu_rgb --jobs 2` (results/cpu_rgb): the cpu preset's data
    # seeds, steps and protocol (so its trials pair with the cpu preset's) with 56-px wrist-camera
    # images in every dataset and rollout, trained through the small random-init DINOv2 of
    # configs/cpu_rgb.  Estimated 50-75 min for battery at seed 0 on 2 cores, from short timings on the
    # shared 2-core machine: an rgb train step at batch 64 took 0.22 s at load ~3.5 (0.34 s at load
    # ~6.4; the low-dim cpu step 0.11 s), a support step ~0.75 of that, so teleop + mix (10k steps)
    # take ~37 min on the second core and base + support + router ~27 min on the first; the camera
    # adds ~0.04 s per simulated second to a rollout (the policy call costs about what a low-dim one
    # does), so evaluation is ~4 min per method at the paper's 30 battery trials with fault re-runs;
    # the 103 image demos take ~3.5 min
    "cpu_rgb": Preset("cpu_rgb", scale=0.2, min_demos=10, eval_demos=6, max_teleop=40,
                      steps={"base": 5000, "support": 2500, "router": 400, "teleop": 5000, "mix": 5000},
                      trials_per_position=dict(PAPER_TRIALS), config="cpu_rgb", max_fault_retries=10,
                      replan_period_s=0.4, obs_mode="rgb", image_size=56),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown bench preset {name!r}; choose one of {sorted(PRESETS)}") from None
