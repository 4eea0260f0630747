"""The paper's evaluation protocol in the sim: fixed-seed trials per fixture position.

Pulley 5 trials x C-L-R-T-B, pipe and battery 10 x L-C-R (``env.positions`` gives the order).
Trial (position p, index i) always resets the env with the same seed, and seeds the policy's
sampling noise with it, so every method meets the same initial conditions.  A faulted trial (the
controller's reflex fired) is not a policy outcome: it is recorded, excluded and re-run with the
next fixed retry seed, at most ``max_retries`` times.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from bridge.errors import BridgeError
from bridge.eval.success_stats import TrialResult
from bridge.policy.interface import Policy

if TYPE_CHECKING:
    from bridge.runtime.backends import Backend
    from bridge.runtime.loop import LoopConfig

RETRY_STRIDE = 7919  # seed offset of a re-run after a fault


def trial_seed(seed: int, position_index: int, trial: int, attempt: int = 0) -> int:
    return int(seed) * 10_000 + position_index * 100 + trial + attempt * RETRY_STRIDE


def _seed_everything(s: int) -> None:
    import torch

    torch.manual_seed(s)
    np.random.seed(s % (2**32))  # noqa: NPY002  (code that draws from numpy's global generator)


@dataclass
class EvalOptions:
    """How :func:`evaluate` runs a task's trials (everything but the policy and the task)."""

    trials_per_position: int
    seed: int = 0
    positions: Sequence[str] | None = None  # None: all of the task's, in its order
    method: str = ""  # names the trials (and their log files)
    max_retries: int = 3  # re-runs of a faulted trial
    max_episode_s: float | None = None  # None: the task's own time limit
    replan_period_s: float | None = None  # None: the runtime's default
    progress: bool = False
    log_dir: str | None = None  # a per-step rollout log per attempt goes here
    env_kwargs: dict = field(default_factory=dict)  # to make_env
    reset_options: dict = field(default_factory=dict)  # added to every trial's reset


def evaluate(policy: Policy, task: str, trials_per_position: int, seed: int = 0, positions: Sequence[str] | None = None,
             method: str = "", max_retries: int = 3, done: Iterable[TrialResult] = (),
             on_trial: Callable[[list[TrialResult]], None] | None = None, max_episode_s: float | None = None,
             replan_period_s: float | None = None, progress: bool = False, log_dir=None,
             threads: int | None = 1, env_kwargs: dict | None = None,
             reset_options: dict | None = None) -> list[TrialResult]:
    """Roll ``policy`` out on ``task``; returns every attempt (faulted ones included, flagged).

    ``done`` holds attempts finished earlier (resume): they are kept and not re-run.  ``on_trial``
    is called with the list so far after every attempt (the bench saves progress there).
    ``env_kwargs`` go to ``make_env`` (e.g. ``{"robot": "B"}``, the second sim robot, or
    ``{"obs_mode": "rgb", "image_size": 56}`` for an image policy).  ``reset_options`` are added to
    every trial's reset (e.g. ``{"start": "pre_insert"}``: start where support demos do).
    ``threads``: torch intra-op threads during the rollouts (None: leave as is).  One is the default
    because batch-1 steps of the low-dim networks gain nothing from more, and on a loaded 2-core
    machine a second thread made a step 9x slower (80 ms -> 740 ms measured).
    """
    import torch

    opts = EvalOptions(trials_per_position=trials_per_position, seed=seed, positions=positions, method=method,
                       max_retries=max_retries, max_episode_s=max_episode_s, replan_period_s=replan_period_s,
                       progress=progress, log_dir=None if log_dir is None else str(log_dir),
                       env_kwargs=dict(env_kwargs or {}), reset_options=dict(reset_options or {}))
    saved_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        return _evaluate(policy, task, opts, done, on_trial)
    finally:
        torch.set_num_threads(saved_threads)


def _loop_config(env, opts: EvalOptions) -> LoopConfig:
    from bridge.runtime.loop import LoopConfig

    cfg = LoopConfig()
    if opts.max_episode_s is not None:
        cfg.max_duration_s = float(opts.max_episode_s)
    else:  # the env truncates at its task's time limit; the loop must not stop earlier
        limit = env.task.spec.time_limit
        if limit:
            cfg.max_duration_s = float(limit) + 1.0
    if opts.replan_period_s is not None:
        cfg.replan_period_s = float(opts.replan_period_s)
    return cfg


def _evaluate(policy: Policy, task: str, opts: EvalOptions, done: Iterable[TrialResult],
              on_trial: Callable[[list[TrialResult]], None] | None) -> list[TrialResult]:
    from bridge.runtime.backends import SimBackend
    from bridge.sim import make_env

    env = make_env(task, **{"obs_mode": "lowdim", "seed": opts.seed, **opts.env_kwargs})
    positions = list(opts.positions or env.positions)
    bad = [p for p in positions if p not in env.positions]
    if bad:
        raise BridgeError(f"evaluate: task {task!r} has positions {list(env.positions)}, not {bad}")
    cfg = _loop_config(env, opts)
    backend = SimBackend(env, stop_on_success=True)
    results = list(done)
    finished = {(r.position, r.trial, r.attempt): r for r in results}
    bar = _bar(len(positions) * opts.trials_per_position, f"{task} {opts.method}".strip(), opts.progress)
    try:
        for pi, pos in enumerate(positions):
            for i in range(opts.trials_per_position):
                for attempt in range(opts.max_retries + 1):
                    prev = finished.get((pos, i, attempt))
                    if prev is None:
                        prev = _one_trial(policy, backend, cfg, task, opts, pos, pi, i, attempt)
                        results.append(prev)
                        finished[(pos, i, attempt)] = prev
                        if on_trial is not None:
                            on_trial(results)
                    if not prev.faulted:
                        break
                if bar is not None:
                    bar.update(1)
                    ok = sum(r.success for r in results if not r.faulted)
                    bar.set_postfix(success=ok, faults=sum(r.faulted for r in results))
    finally:
        if bar is not None:
            bar.close()
        backend.close()
    return results


def _one_trial(policy: Policy, backend: Backend, cfg: LoopConfig, task: str, opts: EvalOptions, pos: str, pi: int,
               i: int, attempt: int) -> TrialResult:
    from bridge.runtime.loop import run_episode

    s = trial_seed(opts.seed, pi, i, attempt)
    backend.reset(seed=s, options={**opts.reset_options, "fixture": pos})
    _seed_everything(s)
    policy.reset(seed=s)  # BridgePolicy: its own sampling generator, seeded per trial
    log_path = None if opts.log_dir is None else f"{opts.log_dir}/{task}_{opts.method}_{pos}{i}_a{attempt}.npz"
    w0 = time.perf_counter()
    summary = run_episode(policy, backend, cfg, log_path=log_path, reset_policy=False)
    out = summary.outcome or {}
    faulted = bool(out.get("faulted", False))
    label = "" if faulted else str(out.get("outcome", ""))
    return TrialResult(
        task=task, method=opts.method, position=pos, trial=i, seed=s, label=label,
        score=0.0 if faulted else float(out.get("score", 0.0)),
        success=(not faulted) and bool(out.get("success", False)),
        faulted=faulted, fault_reason=str(out.get("fault_reason", "")), attempt=attempt, steps=summary.policy_calls,
        sim_time_s=summary.duration_s, wall_time_s=time.perf_counter() - w0, support_fraction=summary.support_fraction,
        extra={"switches": summary.switches, "safety": summary.safety_counts, "mean_step_ms": summary.mean_step_ms,
               **({"contact": out["contact"]} if out.get("contact") else {})},
    )


def _bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="trial", dynamic_ncols=True)
