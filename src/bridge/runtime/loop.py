"""The closed loop: observe -> policy.step -> safety -> schedule -> interpolate -> back-end.

One call of :func:`run_episode` runs one episode on any back-end (sim, kinematic, Franka) with any
object that has ``step(window, t)`` and ``reset()`` (a local `BridgePolicy`, a scripted policy, or
a :class:`bridge.runtime.client.RemotePolicy` talking to `bridge serve`).  It is what `bridge run`
and `bridge.eval` roll out with, so it is deterministic given the back-end's seed: time is the
back-end's clock (the sim's, not the wall's) and nothing here draws random numbers.

Per frame it logs the active expert, the gate, the commanded stiffness/damping, the desired
(commanded) and observed pose and gripper, and the EE force to an ``.npz`` that `bridge report`
plots (key list in docs/runtime.md); safety events go into the same file as JSON.
"""

from __future__ import annotations

import inspect
import json
import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bridge.control.interpolation import InterpolatorConfig, TrajectoryInterpolator
from bridge.control.safety import SafetyConfig, SafetyLayer
from bridge.errors import BridgeError
from bridge.runtime.history import HistoryConfig, ObsHistory, history_config_for
from bridge.runtime.timing import TimingConfig, action_timestamps, capture_time, schedule

LOG_VERSION = 1


@dataclass
class LoopConfig:
    max_duration_s: float = 30.0
    replan_period_s: float = 0.2  # how often the policy is asked for a new chunk
    async_inference: bool = False  # real-time back-ends: step the policy in a thread, keep streaming
    stop_when_done: bool = True  # stop when the back-end says the episode ended
    timing: TimingConfig = field(default_factory=TimingConfig)
    interpolator: InterpolatorConfig = field(default_factory=InterpolatorConfig)
    safety: SafetyConfig | None = None  # None: backend.default_safety() where it has one, else SafetyConfig()
    history: HistoryConfig | None = None  # None: the policy's own window (history_config_for)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class EpisodeSummary:
    frames: int
    policy_calls: int
    duration_s: float
    support_fraction: float
    switches: int
    chunks_rejected: int
    actions_dropped: int
    safety_counts: dict
    backend_event_counts: dict
    mean_step_ms: float
    max_step_ms: float
    outcome: dict
    log_path: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class _Log:
    """Column buffers for the per-frame log."""

    def __init__(self):
        self.cols: dict[str, list] = {k: [] for k in (
            "t", "expert", "gate", "stiffness", "damping", "desired_pose", "desired_gripper",
            "observed_pose", "observed_gripper", "force", "replanned")}

    def add(self, **row) -> None:
        for k, v in row.items():
            self.cols[k].append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        dtypes = {"t": np.float64, "expert": np.uint8, "replanned": bool}
        return {k: np.asarray(v, dtype=dtypes.get(k, np.float32)) for k, v in self.cols.items()}


def write_npz_atomic(path: str | os.PathLike, arrays: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp.npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_log(path: str | os.PathLike) -> dict:
    """Read a rollout log: arrays plus ``meta`` (dict) and ``safety_events`` (list of dicts)."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out.pop("meta_json")))
    out["safety_events"] = json.loads(str(out.pop("safety_events_json")))
    out["backend_events"] = json.loads(str(out.pop("backend_events_json", "[]")))
    return out


def run_episode(policy, backend, config: LoopConfig | None = None, log_path: str | os.PathLike | None = None,
                reset_policy: bool = True, seed: int | None = None, extra_meta: dict | None = None) -> EpisodeSummary:
    """Run one closed-loop episode from the back-end's current state (reset it before).

    ``seed`` seeds the policy's sampler (``policy.reset(seed=...)``) so a rollout repeats exactly.
    """
    cfg = config or LoopConfig()
    if cfg.replan_period_s <= 0 or cfg.max_duration_s <= 0:
        raise BridgeError(f"loop replan_period_s ({cfg.replan_period_s}) and max_duration_s ({cfg.max_duration_s}) must be positive")
    if reset_policy:
        reset_with_seed(policy, seed)
    history = ObsHistory(cfg.history or history_config_for(policy))
    safety_cfg = cfg.safety
    if safety_cfg is None:
        safety_cfg = backend.default_safety() if hasattr(backend, "default_safety") else SafetyConfig()
    safety = SafetyLayer(safety_cfg)
    interp = TrajectoryInterpolator(cfg.interpolator)
    clock = getattr(backend, "now", None)  # real robots have a wall clock; the sim's time is its state

    state = backend.get_state()
    t_start = state.t
    interp.reset(state.pose, state.gripper, state.t)
    last_cmd = (state.pose.copy(), state.gripper)
    gains = None
    expert, gate_now = "base", float("nan")
    next_replan = state.t
    calls = switches = rejected = dropped = frames = 0
    step_ms: list[float] = []
    backend_events: list[dict] = []  # the back-end's own interventions (the sim's clamps, rejections)
    log = _Log()
    # a real-time back-end can keep streaming while the policy thinks; the sim's clock stops anyway
    executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bridge-step") \
        if cfg.async_inference and clock is not None else None
    pending = None  # (future, t_obs, perf_counter at launch)

    def run_step(window, t_obs):
        try:
            return policy.step(window, t_obs), None
        except BridgeError as e:  # e.g. the server answered with an error: keep the arm safe, go on
            return None, e

    def apply(out, err, t_obs: float, t_event: float) -> None:
        nonlocal rejected, dropped, switches, expert, gate_now, gains
        now = clock() if clock is not None else t_event
        if err is not None:
            safety.record(t_event, "policy_error", str(err))
            rejected += 1
            return
        safe = safety.filter_chunk(out.actions, now, interp.pose)
        if safe is None:
            rejected += 1
            return
        ts = getattr(out, "timestamps", None)
        ts = np.asarray(ts, dtype=np.float64) if ts is not None and len(ts) == len(safe) else \
            action_timestamps(t_obs, len(safe), cfg.timing.action_dt)
        sched = schedule(safe, ts, now, cfg.timing)
        dropped += sched.n_dropped
        if not sched.empty and interp.set_chunk(sched.send_times, sched.actions[:, :6], sched.actions[:, 6], now) > 0:
            safety.feed(now)
        if out.expert != expert:
            switches += 1 if calls > 1 else 0
        expert = str(out.expert)
        g = np.asarray(getattr(out, "gate", []), dtype=np.float64).reshape(-1)
        gate_now = float(g[0]) if len(g) else float("nan")
        new_gains = getattr(out, "gains", None)
        if new_gains is not None and (gains is None or new_gains.stiffness != gains.stiffness or new_gains.damping != gains.damping):
            backend.set_impedance(new_gains.K, new_gains.D)
            gains = new_gains

    try:
        while state.t - t_start < cfg.max_duration_s - 1e-9:
            t_obs = capture_time(state.t, cfg.timing)
            history.push(state.frame(), t=t_obs)
            replanned = False
            if state.t >= next_replan - 1e-9 and pending is None:
                replanned = True
                while next_replan <= state.t + 1e-9:
                    next_replan += cfg.replan_period_s
                calls += 1
                if executor is None:
                    w0 = time.perf_counter()
                    out, err = run_step(history.window(), t_obs)
                    step_ms.append((time.perf_counter() - w0) * 1000.0)
                    apply(out, err, t_obs, state.t)
                else:
                    pending = (executor.submit(run_step, history.window(), t_obs), t_obs, time.perf_counter())
            if pending is not None and pending[0].done():
                out, err = pending[0].result()
                step_ms.append((time.perf_counter() - pending[2]) * 1000.0)
                apply(out, err, pending[1], state.t)
                pending = None
            if safety.watchdog_expired(clock() if clock is not None else state.t):
                interp.hold(state.t)

            log.add(t=state.t, expert=1 if expert == "support" else 0, gate=gate_now,
                    stiffness=gains.stiffness if gains is not None else [np.nan] * 6,
                    damping=gains.damping if gains is not None else [np.nan] * 6,
                    desired_pose=last_cmd[0], desired_gripper=last_cmd[1], observed_pose=state.pose,
                    observed_gripper=state.gripper, force=state.force, replanned=replanned)
            frames += 1

            for tk in interp.ticks(state.t, state.t + backend.frame_dt):
                pose, grip = interp.step(tk)
                backend.set_target(pose, grip, tk)
                last_cmd = (pose, grip)
            state = backend.advance()
            backend_events.extend(dict(e) for e in (getattr(backend, "info", None) or {}).get("safety_events", []) or [])
            if cfg.stop_when_done and getattr(backend, "done", False):
                break
    finally:
        if executor is not None:
            if pending is not None:
                pending[0].result()  # let the step in flight finish before the episode ends
            executor.shutdown(wait=True)

    outcome = backend.outcome() if hasattr(backend, "outcome") else {}
    arr = log.arrays()
    summary = EpisodeSummary(
        frames=frames, policy_calls=calls, duration_s=float(state.t - t_start),
        support_fraction=float(arr["expert"].mean()) if frames else 0.0, switches=switches,
        chunks_rejected=rejected, actions_dropped=dropped, safety_counts=safety.counts(),
        backend_event_counts=_count_kinds(backend_events),
        mean_step_ms=float(np.mean(step_ms)) if step_ms else 0.0, max_step_ms=float(np.max(step_ms)) if step_ms else 0.0,
        outcome=outcome, log_path=str(log_path) if log_path is not None else None)
    if log_path is not None:
        meta = {"version": LOG_VERSION, "config": {**cfg.to_dict(), "safety": asdict(safety_cfg)}, "summary": summary.to_dict(), "seed": seed,
                "history": asdict(history.config), **(extra_meta or {})}
        arr["meta_json"] = np.asarray(json.dumps(meta, default=_json_default))
        arr["safety_events_json"] = np.asarray(json.dumps([e.to_dict() for e in safety.events], default=_json_default))
        arr["backend_events_json"] = np.asarray(json.dumps(backend_events, default=_json_default))
        write_npz_atomic(log_path, arr)
    return summary


def _count_kinds(events: list[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in events:
        k = str(e.get("type", e.get("kind", "event")))
        out[k] = out.get(k, 0) + 1
    return out


def reset_with_seed(policy, seed: int | None) -> None:
    """``policy.reset(seed=seed)`` where the policy takes a seed, else ``policy.reset()``."""
    if seed is not None:
        try:
            params = inspect.signature(policy.reset).parameters
        except (TypeError, ValueError):
            params = {}
        if "seed" in params:
            policy.reset(seed=seed)
            return
    policy.reset()


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)
