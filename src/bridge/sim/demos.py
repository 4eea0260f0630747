"""Generate demonstration datasets with the scripted demonstrators (``bridge sim demos``).

Kinds (paper roles): ``handheld`` -> source handheld, role base (observed poses through the SLAM
error model, no actions); ``teleop`` -> full-task teleop (desired ``action`` + observed);
``support`` -> teleop of the contact-sensitive phase only, from an intermediate state near contact,
at the stiffness that phase wants; ``eval`` -> held-out full teleop on the paper's exact fixture
positions (cycled), with phase labels.  A success filter keeps only episodes that succeeded
(no fault, no physics error); the yield is reported.  ``robot`` picks the arm the teleop kinds
are collected on (``bridge.sim.config.ROBOTS``; robot B for the cross-robot study); its name is kept
in each episode's ``extra["robot"]``.  Handheld demos involve no robot, so it does not alter them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from bridge.control.gains import Gains, profile
from bridge.data.schema import ACTION, GRIPPER, POS, ROT, TIMESTAMP
from bridge.errors import ConfigError
from bridge.sim.recording import CONTACT_FORCE, record_scripted
from bridge.sim.scripts import KINDS
from bridge.sim.slam import SlamErrorModel

ROLE = {"handheld": ("handheld", "base"), "teleop": ("teleop", "full_teleop"), "support": ("teleop", "support"),
        "eval": ("teleop", "eval")}


@dataclass
class GenerationReport:
    path: str
    task: str
    kind: str
    kept: int
    attempts: int
    robot: str = "A"
    outcomes: dict = field(default_factory=dict)
    mean_duration_s: float = 0.0
    std_duration_s: float = 0.0
    wall_s: float = 0.0

    @property
    def yield_rate(self) -> float:
        return self.kept / max(self.attempts, 1)


def episode_seed(seed: int, i: int) -> int:
    return int(seed) * 1_000_003 + int(i)


def gains_for(task_spec, kind: str) -> Gains | None:
    """Gains a robot kind is recorded at: support demos at the gains the task's contact phase calls
    for (``TaskSpec.support_gains``), the full-task kinds at the teleop profile; a handheld demo has
    no controller (None)."""
    if kind == "handheld":
        return None
    if kind == "support" and task_spec.support_gains is not None:
        return replace(task_spec.support_gains)
    return profile("teleop")


def episode_meta(env, task: str, kind: str, ep_seed: int, info: dict, duration_s: float, gains: Gains | None,
                 **extra) -> dict:
    """EpisodeMeta kwargs of one recorded scripted episode (``extra`` adds to its ``extra``)."""
    source, role = ROLE[kind]
    ex = {"seed": ep_seed, "outcome": info["outcome"], "score": info["score"], "faulted": info["faulted"],
          "error": info["error"], "duration_s": float(duration_s), "kind": kind, "robot": getattr(env, "robot", "A"),
          **extra}
    return dict(source=source, role=role, task=task, fixture=env.fixture_label,
                fixture_offset=[float(v) for v in env.fixture_offset_xyz],
                stiffness=None if gains is None else list(gains.stiffness),
                damping=None if gains is None else list(gains.damping), fps=env.fps, extra=ex)


def record_episode(env, task: str, kind: str, ep_seed: int, fixture: str | None = None, rgb: bool = False,
                slam: SlamErrorModel | None = None, start_options: dict | None = None, perturb: float = 0.0,
                perturb_until: str = "phase"):
    """One scripted episode -> (frames dict in the replay-buffer schema, EpisodeMeta kwargs, final info).

    ``start_options`` go to the env's reset for a support demo's intermediate start (e.g.
    ``{"start_lateral": 0.01}``); ``perturb`` (m): the executed commands wander off the
    demonstrator's path by about that much outside the support phase (``perturb_until="contact"``:
    until the part is about to touch the fixture) and the recorded actions bring them back
    (``recording.Perturbation``, DART-style recovery data)."""
    if kind not in KINDS:
        raise ConfigError(f"unknown demo kind {kind!r}; choose one of {KINDS}")
    rng = np.random.default_rng(ep_seed)
    options = {"device": "handheld" if kind == "handheld" else "robot"}
    if fixture is not None:
        options["fixture"] = fixture
    if kind == "support":
        options["start"] = "pre_insert"
        options.update(start_options or {})
    gains = gains_for(env.task.spec, kind)
    if gains is not None:
        env.set_gains(gains)
    env.reset(seed=ep_seed, options=options)
    frames, info, script = record_scripted(env, rng, kind, rgb=rgb, perturb=perturb, perturb_until=perturb_until)
    ex = {"perturb_m": float(perturb)} if perturb > 0 else {}
    if perturb > 0 and perturb_until != "phase":
        ex["perturb_until"] = perturb_until
    meta = episode_meta(env, task, kind, ep_seed, info, frames[TIMESTAMP][-1], gains, **ex)
    extra = meta["extra"]
    out = {k: v for k, v in frames.items() if k != CONTACT_FORCE}
    if kind == "handheld":
        slam = slam or SlamErrorModel()
        pose = np.concatenate([out[POS], out[ROT]], axis=1)
        rec, width, offset = slam.apply(rng, pose, out[GRIPPER][:, 0])
        out[POS] = rec[:, :3].astype(np.float32)
        out[ROT] = rec[:, 3:].astype(np.float32)
        out[GRIPPER] = width[:, None].astype(np.float32)
        extra["slam_offset"] = [float(v) for v in offset]
        extra["grip_force_n"] = float(script.style.grip_force)
        del out[ACTION]
    return out, meta, info


def collect(out: str | Path, n: int, max_attempts: int, attempt, report, *, overwrite: bool = False,
            progress: bool = True, desc: str = "demos", unit: str = "demo") -> None:
    """Keep the first ``n`` successful episodes ``attempt(i)`` records into a replay buffer at ``out``.

    ``attempt(i) -> (frames, meta kwargs, final info) | None`` (None: nothing to record this time,
    counted as an attempt); an episode that faulted, errored or did not succeed is counted under
    its outcome and dropped.  Fills ``report``'s kept / attempts / outcomes / durations / wall time."""
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.data.schema import EpisodeMeta

    durations = []
    t0 = time.time()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=desc, unit=unit)
    rb = ReplayBuffer.create(out, overwrite=overwrite)
    try:
        i = 0
        while report.kept < n and report.attempts < max_attempts:
            got = attempt(i)
            i += 1
            report.attempts += 1
            if got is None:
                continue
            frames, meta, info = got
            label = "faulted" if info["faulted"] else info["outcome"]
            report.outcomes[label] = report.outcomes.get(label, 0) + 1
            if not info["success"] or info["faulted"] or info["error"]:
                continue
            rb.add_episode(frames, EpisodeMeta(**meta))
            durations.append(meta["extra"]["duration_s"])
            report.kept += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(yield_=f"{report.kept / report.attempts:.2f}")
    finally:
        if bar is not None:
            bar.close()
        rb.close()
    report.wall_s = time.time() - t0
    if durations:
        report.mean_duration_s = float(np.mean(durations))
        report.std_duration_s = float(np.std(durations))


def generate(task: str, kind: str, n: int, seed: int = 0, out: str | Path = "demos.zarr", *,
             image_size: int | None = None, overwrite: bool = False, progress: bool = True,
             max_attempts: int | None = None, robot: str = "A", start_options: dict | None = None,
             perturb: float = 0.0, perturb_until: str = "phase") -> GenerationReport:
    """Write ``n`` successful scripted episodes to a replay buffer at ``out``; returns the report.

    ``start_options``: reset options of support demos' intermediate starts; ``perturb``: command
    perturbation with recovering actions, until ``perturb_until`` (see ``record_episode``)."""
    from bridge.sim import make_env

    if n <= 0:
        raise ConfigError(f"--n must be positive, got {n}")
    if perturb < 0 or (perturb > 0 and kind == "handheld"):
        raise ConfigError(f"--perturb {perturb}: must be >= 0, and only robot demos (teleop, support, eval) "
                          "record the actions that recover (a handheld demo records no commands)")
    from bridge.sim.recording import PERTURB_UNTIL

    if perturb_until not in PERTURB_UNTIL:
        raise ConfigError(f"--perturb-until {perturb_until!r}: choose one of {', '.join(PERTURB_UNTIL)}")
    env = make_env(task, obs_mode="lowdim", image_size=image_size or 96, seed=seed, robot=robot)
    rgb = image_size is not None
    report = GenerationReport(path=str(out), task=task, kind=kind, kept=0, attempts=0, robot=env.robot)

    def attempt(i: int):
        fixture = env.positions[i % len(env.positions)] if kind == "eval" else None
        return record_episode(env, task, kind, episode_seed(seed, i), fixture=fixture, rgb=rgb,
                              start_options=start_options, perturb=perturb, perturb_until=perturb_until)

    try:
        collect(out, n, max_attempts or 3 * n + 5, attempt, report, overwrite=overwrite, progress=progress,
                desc=f"{task}/{kind}" + ("" if env.robot == "A" else f"@{env.robot}"))
    finally:
        env.close()
    return report
