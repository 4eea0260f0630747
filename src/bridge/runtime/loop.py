"""The closed loop: observe -> policy.step -> safety -> schedule -> interpolate -> back-end.

One call of :func:`run_episode` runs one episode on any :class:`~bridge.runtime.backends.Backend`
(sim, kinematic, Franka) with any :class:`~bridge.policy.interface.Policy` (a local `BridgePolicy`,
the scripted policy, or a :class:`bridge.runtime.client.RemotePolicy` talking to `bridge serve`).
It is what `bridge run` and `bridge.eval` roll out with, so it is deterministic given the
back-end's seed: time is the back-end's clock (the sim's, not the wall's) and nothing here draws
random numbers.

Per frame it logs the active expert, the gate, the commanded stiffness/damping, the desired
(commanded) and observed pose and gripper, and the EE force to an ``.npz`` that `bridge report`
plots (key list in docs/runtime.md); safety events go into the same file as JSON.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np

from bridge.atomic_io import json_default, write_npz_atomic
from bridge.control.gains import Gains
from bridge.control.interpolation import InterpolatorConfig, TrajectoryInterpolator
from bridge.control.safety import SafetyConfig, SafetyLayer
from bridge.errors import BridgeError
from bridge.policy.interface import Policy, PolicyOutput
from bridge.runtime.backends import Backend, RobotState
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
    safety: SafetyConfig | None = None  # None: the back-end's own limits (backend.default_safety())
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
    stale_ticks: int = 0  # 100 Hz ticks a late frame found already past and did not send (real-time back-ends)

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


def load_log(path: str | os.PathLike) -> dict:
    """Read a rollout log: arrays plus ``meta`` (dict) and ``safety_events`` (list of dicts)."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out.pop("meta_json")))
    out["safety_events"] = json.loads(str(out.pop("safety_events_json")))
    out["backend_events"] = json.loads(str(out.pop("backend_events_json", "[]")))
    return out


def run_episode(policy: Policy, backend: Backend, config: LoopConfig | None = None,
                log_path: str | os.PathLike | None = None, reset_policy: bool = True, seed: int | None = None,
                extra_meta: dict | None = None) -> EpisodeSummary:
    """Run one closed-loop episode from the back-end's current state (reset it before).

    ``seed`` seeds the policy's sampler (``policy.reset(seed=...)``) so a rollout repeats exactly.
    """
    cfg = check_config(config or LoopConfig())
    if reset_policy:
        policy.reset(seed=seed)
    episode = Episode(policy, backend, cfg)
    episode.run()
    summary = episode.summary(log_path)
    if log_path is not None:
        episode.write_log(log_path, summary, seed, extra_meta)
    return summary


def check_config(cfg: LoopConfig) -> LoopConfig:
    if cfg.replan_period_s <= 0 or cfg.max_duration_s <= 0:
        raise BridgeError(f"loop replan_period_s ({cfg.replan_period_s}) and max_duration_s "
                          f"({cfg.max_duration_s}) must be positive")
    return cfg


@dataclass
class _Pending:
    """A policy step running in the inference thread."""

    future: Future
    t_obs: float
    launched: float  # perf_counter at launch


class Episode:
    """One episode's state; :meth:`run` steps it frame by frame until the time is up or the back-end is done.

    A frame has two halves so that a driver of many episodes (:mod:`bridge.eval.trials`) can step
    the policies of all of them in one batched call between the halves: :meth:`begin_frame` pushes
    the observation and says whether a chunk is due (with the window), :meth:`end_frame` applies
    the answer (:meth:`_apply`: safety filter -> schedule -> interpolator, gains on change), logs
    the frame, then streams the interpolated 100 Hz targets of the frame to the back-end and
    advances it.  :meth:`run` does both halves with a plain ``policy.step`` in between.
    """

    def __init__(self, policy: Policy, backend: Backend, cfg: LoopConfig):
        self.policy, self.backend, self.cfg = policy, backend, cfg
        self.history = ObsHistory(cfg.history or history_config_for(policy))
        self.safety_cfg = cfg.safety if cfg.safety is not None else backend.default_safety()
        self.safety = SafetyLayer(self.safety_cfg)
        self.interp = TrajectoryInterpolator(cfg.interpolator)
        self.state: RobotState = backend.get_state()
        self.t_start = self.state.t
        self.interp.reset(self.state.pose, self.state.gripper, self.state.t)
        self.last_cmd = (self.state.pose.copy(), self.state.gripper)
        self.gains: Gains | None = None  # the gains last commanded (None: the back-end's own)
        self.expert, self.gate_now = "base", float("nan")
        self.next_replan = self.state.t
        self._streamed_to = self.state.t  # time of the last 100 Hz tick streamed
        self.stale_ticks = 0  # ticks a late frame found in the past and did not send
        self.calls = self.switches = self.rejected = self.dropped = self.frames = 0
        self.step_ms: list[float] = []
        self.backend_events: list[dict] = []  # the back-end's own interventions (the sim's clamps, rejections)
        self.log = _Log()
        # a real-time back-end can keep streaming while the policy thinks; the sim's clock stops anyway
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bridge-step") \
            if cfg.async_inference and backend.realtime else None
        self.pending: _Pending | None = None
        self._replanned = False
        self._request_t: float | None = None  # obs time of the step begin_frame asked for

    def run(self) -> None:
        try:
            while not self.time_up():
                self.frame()
                if self.over():
                    break
        finally:
            self.close()

    def close(self) -> None:
        if self.executor is not None:
            if self.pending is not None:
                self.pending.future.result()  # let the step in flight finish before the episode ends
            self.executor.shutdown(wait=True)
            self.executor = None

    def time_up(self) -> bool:
        return not self.state.t - self.t_start < self.cfg.max_duration_s - 1e-9

    def over(self) -> bool:
        """Checked after each frame: the time is up, or the back-end ended the episode."""
        return self.time_up() or (self.cfg.stop_when_done and self.backend.done)

    def frame(self) -> None:
        """One frame with a plain ``policy.step`` between the halves (a takeover drives it frame by frame)."""
        request = self.begin_frame()
        answer = None
        if request is not None:
            w0 = time.perf_counter()
            answer = self.step_policy(*request)
            self.step_ms.append((time.perf_counter() - w0) * 1000.0)
        self.end_frame(answer)

    def begin_frame(self) -> tuple[dict, float] | None:
        """The first half of a frame: push the observation; when a chunk is due, return the window
        and its time for the caller to step the policy on (None: no step this frame, or the step
        went to the inference thread).  :meth:`end_frame` finishes the frame with the answer."""
        state = self.state
        t_obs = capture_time(state.t, self.cfg.timing)
        self.history.push(state.frame(), t=t_obs)
        self._replanned = state.t >= self.next_replan - 1e-9 and self.pending is None
        self._request_t = None
        if not self._replanned:
            return None
        while self.next_replan <= self.state.t + 1e-9:
            self.next_replan += self.cfg.replan_period_s
        self.calls += 1
        if self.executor is not None:
            self.pending = _Pending(self.executor.submit(self.step_policy, self.history.window(), t_obs), t_obs,
                                    time.perf_counter())
            return None
        self._request_t = t_obs
        return self.history.window(), t_obs

    def end_frame(self, answer: tuple[PolicyOutput | None, BridgeError | None] | None = None) -> None:
        """The second half: apply the answer to :meth:`begin_frame`'s request (safety filter ->
        schedule -> interpolator, gains on change), log the frame, stream its targets, advance."""
        state = self.state
        if self._request_t is not None:
            if answer is None:
                raise BridgeError("loop: begin_frame asked for a policy step; end_frame got no answer")
            self._apply(*answer, self._request_t, state.t)
            self._request_t = None
        if self.pending is not None and self.pending.future.done():
            out, err = self.pending.future.result()
            self.step_ms.append((time.perf_counter() - self.pending.launched) * 1000.0)
            self._apply(out, err, self.pending.t_obs, state.t)
            self.pending = None
        if self.safety.watchdog_expired(self.backend.now()):
            self.interp.hold(state.t)
        self._log_frame(self._replanned)
        self._stream()

    def step_policy(self, window: dict, t_obs: float) -> tuple[PolicyOutput | None, BridgeError | None]:
        """This episode's policy on one window: the answer :meth:`end_frame` takes (an error included)."""
        try:
            return self.policy.step(window, t_obs), None
        except BridgeError as e:  # e.g. the server answered with an error: keep the arm safe, go on
            return None, e

    def _apply(self, out: PolicyOutput | None, err: BridgeError | None, t_obs: float, t_event: float) -> None:
        now = self.backend.now()
        if err is not None:
            self.safety.record(t_event, "policy_error", str(err))
            self.rejected += 1
            return
        safe = self.safety.filter_chunk(out.actions, now, self.interp.pose)
        if safe is None:
            self.rejected += 1
            return
        ts = np.asarray(out.timestamps, dtype=np.float64)
        if len(ts) != len(safe):
            ts = action_timestamps(t_obs, len(safe), self.cfg.timing.action_dt)
        sched = schedule(safe, ts, now, self.cfg.timing)
        self.dropped += sched.n_dropped
        if not sched.empty:
            accepted = self.interp.set_chunk(sched.send_times, sched.actions[:, :6], sched.actions[:, 6], now)
            if accepted > 0:
                self.safety.feed(now)
        if out.expert != self.expert and self.calls > 1:
            self.switches += 1
        self.expert = str(out.expert)
        g = np.asarray(out.gate, dtype=np.float64).reshape(-1)
        self.gate_now = float(g[0]) if len(g) else float("nan")
        if out.gains is not None and out.gains != self.gains:
            self.backend.set_impedance(out.gains)
            self.gains = out.gains
        if out.decide_by is not None:  # a pending switch is decided then: the next call comes no later
            lag = self.state.t - capture_time(self.state.t, self.cfg.timing)  # state clock - observation clock
            self.next_replan = min(self.next_replan, float(out.decide_by) + lag)

    def _log_frame(self, replanned: bool) -> None:
        state, gains = self.state, self.gains
        self.log.add(t=state.t, expert=1 if self.expert == "support" else 0, gate=self.gate_now,
                     stiffness=gains.stiffness if gains is not None else [np.nan] * 6,
                     damping=gains.damping if gains is not None else [np.nan] * 6,
                     desired_pose=self.last_cmd[0], desired_gripper=self.last_cmd[1], observed_pose=state.pose,
                     observed_gripper=state.gripper, force=state.force, replanned=replanned)
        self.frames += 1

    def _stream(self) -> None:
        """The frame's 100 Hz targets to the back-end, then let the frame pass.

        The grid continues from the last tick sent, not from this frame's start: on a real-time
        back-end a frame that starts late (or early) would otherwise skip (or repeat) ticks.  Ticks
        already in the past when the frame starts are stale; only the latest of them is sent (the
        reference steps there in one go), so a late loop does not flush a burst of old targets."""
        t = self.state.t
        ticks = self.interp.ticks(self._streamed_to, t + self.backend.frame_dt)
        stale = int(np.searchsorted(ticks, t, side="right"))
        if stale > 1:
            self.stale_ticks += stale - 1
            ticks = ticks[stale - 1:]
        for tk in ticks:
            pose, grip = self.interp.step(tk)
            self.backend.set_target(pose, grip, tk)
            self.last_cmd = (pose, grip)
        if len(ticks):
            self._streamed_to = float(ticks[-1])
        self.state = self.backend.advance()
        self.backend_events.extend(self.backend.frame_events())

    def summary(self, log_path: str | os.PathLike | None) -> EpisodeSummary:
        expert = np.asarray(self.log.cols["expert"], dtype=np.uint8)
        ms = self.step_ms
        return EpisodeSummary(
            frames=self.frames, policy_calls=self.calls, duration_s=float(self.state.t - self.t_start),
            support_fraction=float(expert.mean()) if self.frames else 0.0, switches=self.switches,
            chunks_rejected=self.rejected, actions_dropped=self.dropped, safety_counts=self.safety.counts(),
            backend_event_counts=_count_kinds(self.backend_events),
            mean_step_ms=float(np.mean(ms)) if ms else 0.0, max_step_ms=float(np.max(ms)) if ms else 0.0,
            outcome=self.backend.outcome(), log_path=str(log_path) if log_path is not None else None,
            stale_ticks=self.stale_ticks)

    def write_log(self, log_path: str | os.PathLike, summary: EpisodeSummary, seed: int | None,
                  extra_meta: dict | None) -> None:
        meta = {"version": LOG_VERSION, "config": {**self.cfg.to_dict(), "safety": asdict(self.safety_cfg)},
                "summary": summary.to_dict(), "seed": seed, "history": asdict(self.history.config),
                **(extra_meta or {})}
        arr = self.log.arrays()
        arr["meta_json"] = np.asarray(json.dumps(meta, default=json_default))
        events = [e.to_dict() for e in self.safety.events]
        arr["safety_events_json"] = np.asarray(json.dumps(events, default=json_default))
        arr["backend_events_json"] = np.asarray(json.dumps(self.backend_events, default=json_default))
        write_npz_atomic(log_path, arr)


def _count_kinds(events: list[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in events:
        k = str(e.get("type", e.get("kind", "event")))
        out[k] = out.get(k, 0) + 1
    return out
