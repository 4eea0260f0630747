"""The paper's evaluation protocol in the sim: fixed-seed trials per fixture position.

Pulley 5 trials x C-L-R-T-B, pipe and battery 10 x L-C-R (``env.positions`` gives the order).
Trial (position p, index i) always resets the env with the same seed, and seeds the policy's
sampling noise with it, so every method meets the same initial conditions.  A faulted attempt (the
controller's reflex fired) is not a policy outcome: it is recorded and the trial re-run with the
next fixed retry seed until it has a valid outcome, at most ``max_retries`` re-runs; a trial whose
every attempt faulted ends with ``gave_up`` on its last attempt (a failure, never dropped).

The engine: ``envs`` sim environments per process advance together frame by frame, and at each
frame every environment whose replan time has come contributes its window to one
:func:`bridge.policy.interface.step_batch` call on its own fork of the policy (the loop's
:class:`bridge.runtime.loop.Episode` frame halves keep history, safety, schedule, interpolator,
gains and logs per environment).  ``workers`` processes each run such a batch on their share of
the trials.  Each attempt keeps its own seeds (the env's reset and the fork's sampler), so a
deterministic policy gives, trial for trial, the outcomes of the sequential loop.
"""

from __future__ import annotations

import os
import pickle
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from bridge.errors import BridgeError
from bridge.eval.success_stats import TrialResult
from bridge.policy.interface import Policy

if TYPE_CHECKING:
    from bridge.runtime.backends import Backend
    from bridge.runtime.loop import LoopConfig

RETRY_STRIDE = 7919  # seed offset of a re-run after a fault
DEFAULT_MAX_RETRIES = 10  # re-runs of a faulted trial (so at most 11 attempts)


def trial_seed(seed: int, position_index: int, trial: int, attempt: int = 0) -> int:
    return int(seed) * 10_000 + position_index * 100 + trial + attempt * RETRY_STRIDE


def _seed_everything(s: int) -> None:
    import torch

    torch.manual_seed(s)
    np.random.seed(s % (2**32))  # noqa: NPY002  (code that draws from numpy's global generator)


def default_workers() -> int:
    """Worker processes: one per core, at most two (the machines this runs on have two)."""
    return max(1, min(2, os.cpu_count() or 1))


def default_envs() -> int:
    """Environments per worker: enough rows per policy call to amortise its per-op overhead (cpu
    preset heads on battery, 2 workers: 16 envs each 2.8x the sequential throughput, 8 envs 2.4x)."""
    return max(1, min(16, 8 * (os.cpu_count() or 1)))


@dataclass
class EvalOptions:
    """How :func:`evaluate` runs a task's trials (everything but the policy and the task)."""

    trials_per_position: int
    seed: int = 0
    positions: Sequence[str] | None = None  # None: all of the task's, in its order
    method: str = ""  # names the trials (and their log files)
    max_retries: int = DEFAULT_MAX_RETRIES  # re-runs of a faulted trial
    max_episode_s: float | None = None  # None: the task's own time limit
    replan_period_s: float | None = None  # None: the runtime's default
    progress: bool = False
    log_dir: str | None = None  # a per-step rollout log per attempt goes here
    env_kwargs: dict = field(default_factory=dict)  # to make_env
    reset_options: dict = field(default_factory=dict)  # added to every trial's reset


def evaluate(policy: Policy | str | os.PathLike, task: str, trials_per_position: int, seed: int = 0,
             positions: Sequence[str] | None = None, method: str = "", max_retries: int = DEFAULT_MAX_RETRIES,
             done: Iterable[TrialResult] = (), on_trial: Callable[[list[TrialResult]], None] | None = None,
             max_episode_s: float | None = None, replan_period_s: float | None = None, progress: bool = False,
             log_dir=None, threads: int | None = 1, env_kwargs: dict | None = None,
             reset_options: dict | None = None, envs: int | None = None,
             workers: int | None = None) -> list[TrialResult]:
    """Roll ``policy`` out on ``task``; returns every attempt (faulted ones included, flagged).

    ``policy``: a policy, or a checkpoint folder (``BridgePolicy.from_pretrained``).
    ``max_retries``: re-runs of a faulted trial after its first attempt (so ``max_retries + 1``
    attempts in all); the last allowed attempt, if it faults too, gets ``gave_up=True``.
    ``done`` holds attempts finished earlier (resume): they are kept and not re-run.  ``on_trial``
    is called (in this process) with the list so far after every attempt (the bench saves progress
    there).  The returned list is ``done`` followed by the new attempts in the sequential order
    (position, trial, attempt), whatever order they finished in.
    ``env_kwargs`` go to ``make_env`` (e.g. ``{"robot": "B"}``, the second sim robot, or
    ``{"obs_mode": "rgb", "image_size": 56}`` for an image policy).  ``reset_options`` are added to
    every trial's reset (e.g. ``{"start": "pre_insert"}``: start where support demos do).
    ``envs``: sim environments per process stepped together (default :func:`default_envs`);
    ``workers``: processes sharing the trials (default :func:`default_workers`; spawned, each loads
    the policy from a checkpoint folder, a policy object is saved to a temporary one first, or
    pickled when it cannot be saved).  ``envs=1, workers=1`` is the plain sequential loop.
    ``threads``: torch intra-op threads here during in-process rollouts (None: leave as is; workers
    always use one).  One is the default because batch-1 steps of the low-dim networks gain
    nothing from more, and on a loaded 2-core machine a second thread made a step 9x slower
    (80 ms -> 740 ms measured).
    """
    import torch

    envs = default_envs() if envs is None else int(envs)
    workers = default_workers() if workers is None else int(workers)
    if envs < 1 or workers < 1 or max_retries < 0:
        raise BridgeError(f"evaluate: envs ({envs}) and workers ({workers}) must be >= 1, "
                          f"max_retries ({max_retries}) >= 0")
    opts = EvalOptions(trials_per_position=trials_per_position, seed=seed, positions=positions, method=method,
                       max_retries=max_retries, max_episode_s=max_episode_s, replan_period_s=replan_period_s,
                       progress=progress, log_dir=None if log_dir is None else str(log_dir),
                       env_kwargs=dict(env_kwargs or {}), reset_options=dict(reset_options or {}))
    keys = _trial_keys(task, opts)
    plan = _Plan(keys, opts, done)
    todo = [k for k in keys if plan.next_attempt(k) is not None]
    workers = min(workers, len(todo)) or 1
    bar = _bar(len(keys), f"{task} {opts.method}".strip(), opts.progress)
    if bar is not None:
        bar.update(len(keys) - len(todo))

    def arrived(r: TrialResult) -> None:
        plan.add(r)
        if on_trial is not None:
            on_trial(list(plan.results))

    def resolved() -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=sum(r.success for r in plan.results if not r.faulted),
                            faults=sum(r.faulted for r in plan.results))

    try:
        if workers > 1:
            from bridge.eval.trial_workers import run_in_workers

            run_in_workers(policy, task, opts, todo, plan.done_of, envs, workers, arrived, resolved)
        else:
            saved_threads = torch.get_num_threads()
            if threads:
                torch.set_num_threads(int(threads))
            try:
                run_trials(load_policy(policy), task, opts, todo, plan, envs, arrived, resolved)
            finally:
                torch.set_num_threads(saved_threads)
    finally:
        if bar is not None:
            bar.close()
    return plan.ordered()


def load_policy(policy: Policy | str | os.PathLike) -> Policy:
    if isinstance(policy, (str, os.PathLike)):
        from bridge.policy import BridgePolicy

        return BridgePolicy.from_pretrained(policy)
    if isinstance(policy, bytes):  # pickled by the parent of a worker
        return pickle.loads(policy)  # noqa: S301  (our own parent process wrote it)
    return policy


Key = tuple[int, str, int]  # (position index, position, trial)


def _trial_keys(task: str, opts: EvalOptions) -> list[Key]:
    from bridge.sim import make_env

    env = make_env(task, **{"obs_mode": "lowdim", "seed": opts.seed, **opts.env_kwargs})
    try:
        all_positions = list(env.positions)
    finally:
        env.close()
    positions = list(opts.positions or all_positions)
    bad = [p for p in positions if p not in all_positions]
    if bad:
        raise BridgeError(f"evaluate: task {task!r} has positions {all_positions}, not {bad}")
    return [(pi, pos, i) for pi, pos in enumerate(positions) for i in range(opts.trials_per_position)]


class _Plan:
    """Which attempt of each trial runs next, and the attempts so far (``done`` first, then arrivals)."""

    def __init__(self, keys: list[Key], opts: EvalOptions, done: Iterable[TrialResult]):
        self.opts = opts
        self.order = {(pos, i): n for n, (_, pos, i) in enumerate(keys)}
        self.results = [self._mark(r) for r in done]
        self.n_done = len(self.results)
        self.finished = {(r.position, r.trial, r.attempt): r for r in self.results}

    def _mark(self, r: TrialResult) -> TrialResult:
        last = r.faulted and r.attempt >= self.opts.max_retries
        return replace(r, gave_up=True) if last and not r.gave_up else r

    def next_attempt(self, key: Key) -> int | None:
        """The attempt of trial ``key`` to run next; None when it has a valid outcome or gave up."""
        _, pos, i = key
        for attempt in range(self.opts.max_retries + 1):
            prev = self.finished.get((pos, i, attempt))
            if prev is None:
                return attempt
            if not prev.faulted:
                return None
        return None

    def add(self, r: TrialResult) -> None:
        r = self._mark(r)
        self.results.append(r)
        self.finished[(r.position, r.trial, r.attempt)] = r

    def done_of(self, keys: Iterable[Key]) -> list[TrialResult]:
        """The earlier attempts of these trials (a worker's share of ``done``)."""
        mine = {(pos, i) for _, pos, i in keys}
        return [r for r in self.results if (r.position, r.trial) in mine]

    def ordered(self) -> list[TrialResult]:
        new = sorted(self.results[self.n_done:],
                     key=lambda r: (self.order.get((r.position, r.trial), len(self.order)), r.attempt))
        return self.results[:self.n_done] + new


def _loop_config(env, opts: EvalOptions) -> LoopConfig:
    from bridge.runtime.loop import LoopConfig, check_config

    cfg = LoopConfig()
    if opts.max_episode_s is not None:
        cfg.max_duration_s = float(opts.max_episode_s)
    else:  # the env truncates at its task's time limit; the loop must not stop earlier
        limit = env.task.spec.time_limit
        if limit:
            cfg.max_duration_s = float(limit) + 1.0
    if opts.replan_period_s is not None:
        cfg.replan_period_s = float(opts.replan_period_s)
    return check_config(cfg)


def _make_backend(task: str, opts: EvalOptions):
    from bridge.runtime.backends import SimBackend
    from bridge.sim import make_env

    env = make_env(task, **{"obs_mode": "lowdim", "seed": opts.seed, **opts.env_kwargs})
    return SimBackend(env, stop_on_success=True)


def run_trials(policy: Policy, task: str, opts: EvalOptions, keys: list[Key], plan: _Plan, envs: int,
               arrived: Callable[[TrialResult], None], resolved: Callable[[], None]) -> None:
    """Every pending attempt of ``keys`` in this process: one env after the other (``envs=1``,
    the plain loop) or ``envs`` of them together."""
    if envs <= 1:
        _run_sequential(policy, task, opts, keys, plan, arrived, resolved)
    else:
        _run_batched(policy, task, opts, keys, plan, min(envs, len(keys)), arrived, resolved)


def _run_sequential(policy: Policy, task: str, opts: EvalOptions, keys: list[Key], plan: _Plan,
                    arrived: Callable[[TrialResult], None], resolved: Callable[[], None]) -> None:
    backend = _make_backend(task, opts)
    try:
        cfg = _loop_config(backend.env, opts)
        for pi, pos, i in keys:
            while (attempt := plan.next_attempt((pi, pos, i))) is not None:
                arrived(_one_trial(policy, backend, cfg, task, opts, pos, pi, i, attempt))
            resolved()
    finally:
        backend.close()


def _one_trial(policy: Policy, backend: Backend, cfg: LoopConfig, task: str, opts: EvalOptions, pos: str, pi: int,
               i: int, attempt: int) -> TrialResult:
    from bridge.runtime.loop import run_episode

    s = _reset(policy, backend, opts, pos, pi, i, attempt, seed_globals=True)
    w0 = time.perf_counter()
    summary = run_episode(policy, backend, cfg, log_path=_log_path(task, opts, pos, i, attempt), reset_policy=False)
    return _result(task, opts, pos, i, attempt, s, summary, time.perf_counter() - w0)


def _reset(policy: Policy, backend: Backend, opts: EvalOptions, pos: str, pi: int, i: int, attempt: int,
           seed_globals: bool = False) -> int:
    """Reset the env and the policy for one attempt; its seed.  ``seed_globals``: also torch's and
    numpy's global generators (the sequential loop; batched streams must not share them)."""
    s = trial_seed(opts.seed, pi, i, attempt)
    backend.reset(seed=s, options={**opts.reset_options, "fixture": pos})
    if seed_globals:
        _seed_everything(s)
    policy.reset(seed=s)  # BridgePolicy: its own sampling generator, seeded per trial
    return s


def _log_path(task: str, opts: EvalOptions, pos: str, i: int, attempt: int) -> str | None:
    return None if opts.log_dir is None else f"{opts.log_dir}/{task}_{opts.method}_{pos}{i}_a{attempt}.npz"


def _result(task: str, opts: EvalOptions, pos: str, i: int, attempt: int, s: int, summary,
            wall_s: float) -> TrialResult:
    out = summary.outcome or {}
    faulted = bool(out.get("faulted", False))
    label = "" if faulted else str(out.get("outcome", ""))
    return TrialResult(
        task=task, method=opts.method, position=pos, trial=i, seed=s, label=label,
        score=0.0 if faulted else float(out.get("score", 0.0)),
        success=(not faulted) and bool(out.get("success", False)),
        faulted=faulted, fault_reason=str(out.get("fault_reason", "")), attempt=attempt,
        gave_up=faulted and attempt >= opts.max_retries, steps=summary.policy_calls,
        sim_time_s=summary.duration_s, wall_time_s=wall_s, support_fraction=summary.support_fraction,
        extra={"switches": summary.switches, "safety": summary.safety_counts, "mean_step_ms": summary.mean_step_ms,
               "reached_phase": (not faulted) and bool(out.get("reached_phase", False)),
               **({"contact": out["contact"]} if out.get("contact") else {})},
    )


@dataclass
class _Slot:
    """One environment of the batch, with the policy fork, trial and episode it runs now."""

    backend: Backend
    policy: Policy
    key: Key | None = None
    attempt: int = 0
    seed: int = 0
    episode: object = None  # bridge.runtime.loop.Episode while an attempt runs
    w0: float = 0.0


def _run_batched(policy: Policy, task: str, opts: EvalOptions, keys: list[Key], plan: _Plan, n_envs: int,
                 arrived: Callable[[TrialResult], None], resolved: Callable[[], None]) -> None:
    from bridge.policy.interface import step_batch
    from bridge.runtime.loop import Episode

    queue = deque(keys)
    slots: list[_Slot] = []
    try:
        for _ in range(n_envs):
            slots.append(_Slot(_make_backend(task, opts), policy.fork()))
        cfg = _loop_config(slots[0].backend.env, opts)

        def start_next(slot: _Slot) -> None:
            """The slot's next attempt: its trial's re-run, else the next pending trial; or idle."""
            slot.episode = None
            while True:
                if slot.key is None:
                    if not queue:
                        return
                    slot.key = queue.popleft()
                attempt = plan.next_attempt(slot.key)
                if attempt is not None:
                    break
                slot.key = None
                resolved()
            pi, pos, i = slot.key
            slot.attempt = attempt
            slot.seed = _reset(slot.policy, slot.backend, opts, pos, pi, i, attempt)
            slot.w0 = time.perf_counter()
            slot.episode = Episode(slot.policy, slot.backend, cfg)

        # attempts start only on frames where every running env replans too, so all of them share
        # each batched call (a slot waits a few frames, which costs nothing: it computes nothing)
        quantum = _replan_quantum(slots[0].backend.frame_dt, cfg.replan_period_s)
        waiting, tick = list(slots), 0
        while True:
            if tick % quantum == 0:
                for s in waiting:
                    start_next(s)
                waiting = []
            active = [s for s in slots if s.episode is not None]
            if not active:
                if not waiting:
                    break
                tick += quantum - tick % quantum
                continue
            requests = [(s, s.episode.begin_frame()) for s in active]
            due = [(s, r) for s, r in requests if r is not None]
            answers: dict[int, tuple] = {}
            if due:
                w0 = time.perf_counter()
                try:
                    outs = step_batch([s.policy for s, _ in due], [r[0] for _, r in due], [r[1] for _, r in due])
                    answers = {id(s): (o, None) for (s, _), o in zip(due, outs)}
                except BridgeError:
                    # one stream's bad window: step each alone, so only its env sees the error (a
                    # BridgePolicy checks every window before it touches any stream's state)
                    answers = {id(s): s.episode.step_policy(*r) for s, r in due}
                ms = (time.perf_counter() - w0) * 1000.0
                for s, _ in due:
                    s.episode.step_ms.append(ms)  # the batched call's latency, as each stream waited for it
            for s in active:
                ep = s.episode
                ep.end_frame(answers.get(id(s)))
                if ep.over():
                    ep.close()
                    _, pos, i = s.key
                    log_path = _log_path(task, opts, pos, i, s.attempt)
                    summary = ep.summary(log_path)
                    if log_path is not None:
                        ep.write_log(log_path, summary, None, None)
                    arrived(_result(task, opts, pos, i, s.attempt, s.seed, summary, time.perf_counter() - s.w0))
                    s.episode = None
                    waiting.append(s)
            tick += 1
    finally:
        for s in slots:
            s.backend.close()


def _replan_quantum(frame_dt: float, period_s: float, max_frames: int = 600) -> int:
    """The fewest frames after which an episode's replan pattern repeats (12 for 0.4 s at 30 fps);
    1 when none up to ``max_frames`` does."""
    for q in range(1, max_frames + 1):
        r = q * frame_dt / period_s
        if round(r) >= 1 and abs(r - round(r)) < 1e-6:
            return q
    return 1


def _bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="trial", dynamic_ncols=True)
