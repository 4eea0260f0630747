"""Takeover collection: the base policy drives, and at the handover a person takes over and the
segment from there is recorded as support data, with desired actions (DAgger-style targeted
teleoperation, Ross et al. 2011).

Support segments recorded from an operator's own start pose cover where the operator would begin
the contact phase; at run time the support expert starts wherever the base hands over.  A takeover
segment starts exactly there: its first frame is the base's state at the handover.

The handover is the router's switch (a BRIDGE checkpoint: the frame the support expert becomes
active), the task's support phase beginning (the sim's ground truth, for a base-only checkpoint),
or the operator's clutch (a real robot: the first frame the device reports engaged).  In the sim
the scripted teleoperator (``bridge.sim.scripts``, kind ``support``) takes over from whatever state
the base left; a takeover that does not succeed is discarded and counted, as is a rollout that ends
(drops the part, faults) before any handover.

    bridge sim demos --task battery --kind support --takeover CKPT --n 12 --out takeover.zarr
    bridge record --robot franka --robot-host HOST --task battery --takeover CKPT --out takeover.zarr
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bridge.errors import ConfigError
from bridge.policy.interface import Policy
from bridge.runtime.backends import Backend, RobotState
from bridge.runtime.loop import Episode, LoopConfig, check_config
from bridge.sim.demos import GenerationReport

HANDOVERS = ("auto", "router", "phase")


@dataclass
class Handover:
    """Where the base's rollout ended: ``t`` None when it never handed over (``reason`` says why)."""

    t: float | None
    reason: str  # router | phase | clutch | ended (the back-end ended the episode first) | time
    state: RobotState


def router_switched(ep: Episode) -> str | None:
    return "router" if ep.expert == "support" else None


def phase_reached(ep: Episode) -> str | None:
    return "phase" if ep.state.phase else None


def handover_rule(policy: Policy, handover: str) -> Callable[[Episode], str | None]:
    """``auto``: the router's switch where the policy has a router, else the task's phase."""
    if handover not in HANDOVERS:
        raise ConfigError(f"--handover {handover!r}: choose one of {HANDOVERS}")
    has_router = getattr(policy, "router", None) is not None
    if handover == "router" and not has_router:
        raise ConfigError("--handover router: the checkpoint has no router (a base-only checkpoint hands over "
                          "at the task's phase: --handover phase)")
    if handover == "router" or (handover == "auto" and has_router):
        return router_switched
    return phase_reached


def drive_until_handover(policy: Policy, backend: Backend, rule: Callable[[Episode], str | None],
                         cfg: LoopConfig | None = None) -> Handover:
    """Run ``policy`` on ``backend`` frame by frame until ``rule`` fires (or the episode ends)."""
    ep = Episode(policy, backend, check_config(cfg or LoopConfig()))
    try:
        while not ep.time_up():
            ep.frame()
            why = rule(ep)
            if why is not None:
                return Handover(ep.state.t, why, ep.state)
            if backend.done:
                return Handover(None, "ended", ep.state)
        return Handover(None, "time", ep.state)
    finally:
        ep.close()


# ---------------------------------------------------------------------- the sim
@dataclass
class TakeoverReport(GenerationReport):
    """A generation report plus how each rollout ended: ``handovers`` reason -> count (``ended`` and
    ``time``: no handover); ``outcomes`` are the operator's segments'."""

    handovers: dict = field(default_factory=dict)


def sim_takeover(backend, policy: Policy, rule: Callable[[Episode], str | None], ep_seed: int,
                 cfg: LoopConfig | None = None):
    """One attempt on a reset SimBackend: the policy until the handover, then the scripted operator
    at the task's support gains.  Returns (frames or None, EpisodeMeta kwargs or None, handover, info).

    The frames' timestamps start at 0 at the handover (as a support demo's do at its start); the
    meta's ``extra["handover_t"]`` keeps the rollout time it happened at."""
    from bridge.sim.demos import episode_meta, gains_for
    from bridge.sim.recording import CONTACT_FORCE, record_scripted

    env = backend.env
    h = drive_until_handover(policy, backend, rule, cfg)
    if h.t is None:
        return None, None, h, None
    gains = gains_for(env.task.spec, "support")
    env.set_gains(gains)  # the operator's controller at the contact phase's gains from here on
    frames, info, _ = record_scripted(env, np.random.default_rng(ep_seed), "support")
    frames = {k: v for k, v in frames.items() if k != CONTACT_FORCE}
    frames["timestamp"] = frames["timestamp"] - frames["timestamp"][0]
    meta = episode_meta(env, env.task_name, "support", ep_seed, info, frames["timestamp"][-1], gains,
                        takeover=True, handover=h.reason, handover_t=float(h.t))
    return frames, meta, h, info


def generate_takeover(task: str, checkpoint: str | Path, n: int, seed: int = 0, out: str | Path = "takeover.zarr",
                      *, handover: str = "auto", overwrite: bool = False, max_attempts: int | None = None,
                      replan_period_s: float = 0.4, progress: bool = True, policy: Policy | None = None
                      ) -> TakeoverReport:
    """``n`` successful takeover segments of ``task`` into a replay buffer at ``out``.

    Each attempt resets the sim to a full-task start (training fixture offsets, ``seed``-derived),
    rolls ``checkpoint`` out as an evaluation would (replan every ``replan_period_s``) and lets the
    scripted operator take over at the handover."""
    from bridge.runtime.backends import SimBackend
    from bridge.sim import make_env
    from bridge.sim.demos import collect, episode_seed

    if n <= 0:
        raise ConfigError(f"--n must be positive, got {n}")
    if policy is None:
        from bridge.runtime.cli import load_policy

        policy = load_policy(str(checkpoint))
    rule = handover_rule(policy, handover)
    env = make_env(task, obs_mode="lowdim", seed=seed)
    backend = SimBackend(env, stop_on_success=False)
    cfg = LoopConfig(max_duration_s=float(env.task.spec.time_limit), replan_period_s=replan_period_s)
    report = TakeoverReport(path=str(out), task=task, kind="takeover", kept=0, attempts=0)

    def attempt(i: int):
        s = episode_seed(seed, i)
        backend.reset(seed=s, options={"device": "robot"})
        policy.reset(seed=s)
        frames, meta, h, info = sim_takeover(backend, policy, rule, s, cfg)
        report.handovers[h.reason] = report.handovers.get(h.reason, 0) + 1
        return None if frames is None else (frames, meta, info)

    try:
        collect(out, n, max_attempts or 4 * n + 5, attempt, report, overwrite=overwrite, progress=progress,
                desc=f"{task}/takeover", unit="segment")
    finally:
        env.close()
    return report
