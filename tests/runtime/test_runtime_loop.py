"""The closed loop on the kinematic arm and in the MuJoCo sim."""

import numpy as np
import pytest

from bridge.control.gains import profile
from bridge.control.safety import SafetyConfig
from bridge.policy.interface import PolicyOutput
from bridge.runtime.backends import KinematicBackend, SimBackend
from bridge.runtime.client import RemotePolicy
from bridge.runtime.loop import LoopConfig, load_log, run_episode
from bridge.runtime.scripted_policy import ScriptedPolicy
from bridge.runtime.server import PolicyServer, ServerConfig
from bridge.runtime.timing import TimingConfig

START = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0])
GOAL = np.array([0.46, 0.04, 0.24, np.pi, 0.0, 0.0])

LOG_KEYS = {"t", "expert", "gate", "stiffness", "damping", "desired_pose", "desired_gripper", "observed_pose",
            "observed_gripper", "force", "replanned", "meta", "safety_events", "backend_events"}


def test_scripted_policy_reaches_its_goal_and_switches_gains(tmp_path):
    backend = KinematicBackend(START)
    policy = ScriptedPolicy(goal=GOAL, speed=0.05)
    s = run_episode(policy, backend, LoopConfig(max_duration_s=4.0), log_path=tmp_path / "log.npz")
    assert s.frames == 120 and s.policy_calls == 20
    assert np.linalg.norm(backend.get_state().pose[:3] - GOAL[:3]) < 1e-3
    assert s.switches == 1 and 0.2 < s.support_fraction < 0.8
    log = load_log(tmp_path / "log.npz")
    assert LOG_KEYS <= set(log)
    assert log["desired_pose"].shape == (120, 6) and log["force"].shape == (120, 3)
    sw = np.argmax(log["expert"] == 1)
    assert np.allclose(log["stiffness"][sw - 1], profile("high").stiffness)
    assert np.allclose(log["stiffness"][sw:], profile("low").stiffness)
    assert np.allclose(backend.K, profile("low").K)  # the back-end really got the support gains
    assert log["meta"]["summary"]["policy_calls"] == 20
    # the commanded reference is continuous: one frame moves at most v_max / fps
    steps = np.linalg.norm(np.diff(log["desired_pose"][:, :3], axis=0), axis=1)
    assert steps.max() <= 0.5 / 30 + 1e-6


def test_the_loop_is_deterministic(tmp_path):
    for name in ("a", "b"):
        run_episode(ScriptedPolicy(goal=GOAL), KinematicBackend(START), LoopConfig(max_duration_s=2.0),
                    log_path=tmp_path / f"{name}.npz")
    a, b = load_log(tmp_path / "a.npz"), load_log(tmp_path / "b.npz")
    for k in ("desired_pose", "observed_pose", "expert", "stiffness", "force"):
        assert np.array_equal(a[k], b[k], equal_nan=True)


def test_remote_policy_through_the_server_matches_the_local_loop(tmp_path):
    local = run_episode(ScriptedPolicy(goal=GOAL), KinematicBackend(START), LoopConfig(max_duration_s=2.0),
                        log_path=tmp_path / "local.npz")
    with PolicyServer(ScriptedPolicy(goal=GOAL), ServerConfig(port=0)) as srv:
        remote = RemotePolicy.connect(srv.url)
        s = run_episode(remote, KinematicBackend(START), LoopConfig(max_duration_s=2.0),
                        log_path=tmp_path / "remote.npz")
        remote.close()
    a, b = load_log(tmp_path / "local.npz"), load_log(tmp_path / "remote.npz")
    assert s.policy_calls == local.policy_calls
    assert np.allclose(a["desired_pose"], b["desired_pose"], atol=1e-6)  # float32 on the wire
    assert np.array_equal(a["expert"], b["expert"])


class FailingPolicy:
    """Valid chunks for the first ``good`` calls, then NaN (a diverged network)."""

    metadata: dict = {}

    def __init__(self, good=2):
        self.good, self.calls = good, 0
        self.inner = ScriptedPolicy(goal=GOAL, speed=0.05)

    def fork(self):
        return FailingPolicy(self.good)

    def reset(self, seed=None):
        self.calls = 0

    def step(self, window, t):
        self.calls += 1
        out = self.inner.step(window, t)
        if self.calls > self.good:
            out = PolicyOutput(np.full_like(out.actions, np.nan), out.timestamps, out.expert, out.gate, out.mask,
                               out.gains)
        return out


def test_nan_chunks_are_rejected_and_the_watchdog_holds(tmp_path):
    cfg = LoopConfig(max_duration_s=3.0, safety=SafetyConfig(watchdog_timeout_s=0.5))
    s = run_episode(FailingPolicy(good=2), KinematicBackend(START), cfg, log_path=tmp_path / "log.npz")
    log = load_log(tmp_path / "log.npz")
    kinds = [e["kind"] for e in log["safety_events"]]
    assert s.chunks_rejected == s.policy_calls - 2
    assert kinds.count("nonfinite_action") == s.chunks_rejected
    assert kinds.count("watchdog_hold") == 1
    t_hold = next(e["t"] for e in log["safety_events"] if e["kind"] == "watchdog_hold")
    assert t_hold == pytest.approx(0.2 + 0.5, abs=0.05)  # last good chunk at 0.2 s
    after = log["desired_pose"][log["t"] > t_hold + 0.2, :3]
    assert np.ptp(after, axis=0).max() < 1e-9  # holding the last safe pose
    before = log["desired_pose"][log["t"] < t_hold, :3]
    assert np.ptp(before, axis=0).max() > 0.01  # it was moving before (the chunk ran 2.4 s)


def test_action_latency_is_compensated():
    """An arm whose commands take 0.1 s to act lags the plan unless the loop sends 0.1 s early."""
    def observed_x(delay, latency):
        cfg = LoopConfig(max_duration_s=2.0, timing=TimingConfig(action_latency_s=latency))
        b = KinematicBackend(START, command_delay_s=delay)
        run_episode(ScriptedPolicy(goal=START + [0.5, 0, 0, 0, 0, 0], speed=0.05), b, cfg, log_path=None)
        return b.get_state().pose[0]

    base = observed_x(0.0, 0.0)
    late = observed_x(0.1, 0.0)
    compensated = observed_x(0.1, 0.1)
    assert base - late > 0.003  # uncompensated: behind by about speed * delay (5 mm)
    assert abs(compensated - base) < 0.2 * (base - late)


def test_observation_latency_is_compensated():
    class Recorder(ScriptedPolicy):
        def step(self, window, t):
            self.ts = getattr(self, "ts", []) + [t]
            return super().step(window, t)

    p = Recorder(goal=GOAL)
    run_episode(p, KinematicBackend(START), LoopConfig(max_duration_s=1.0, timing=TimingConfig(obs_latency_s=0.05)))
    assert np.allclose(p.ts, np.arange(5) * 0.2 - 0.05)


def test_sim_backend_closed_loop(tmp_path):
    sim = pytest.importorskip("bridge.sim")
    env = sim.make_env("battery", seed=0)
    backend = SimBackend(env, reset_seed=0)
    s0 = backend.get_state()
    goal = s0.pose.copy()
    goal[2] -= 0.03  # 3 cm straight down, in free space
    cfg = LoopConfig(max_duration_s=2.0, safety=backend.default_safety())
    s = run_episode(ScriptedPolicy(goal=goal, speed=0.05), backend, cfg, log_path=tmp_path / "sim.npz")
    log = load_log(tmp_path / "sim.npz")
    assert s.frames == 60
    assert abs(backend.get_state().pose[2] - goal[2]) < 0.003  # the impedance-controlled gripper got there
    gap = np.linalg.norm(log["desired_pose"][:, :3] - log["observed_pose"][:, :3], axis=1)
    assert gap.max() < 0.02  # free-space tracking
    assert np.allclose(env.gains.stiffness, log["stiffness"][-1])
    assert "outcome" in s.outcome and s.outcome["faulted"] is False
    backend.close()


def test_a_failing_policy_becomes_safety_events_not_a_crash():
    from bridge.errors import BridgeError

    class Raising(ScriptedPolicy):
        def step(self, window, t):
            if t > 0.3:
                raise BridgeError("server at ws://127.0.0.1:1: error: policy step failed")
            return super().step(window, t)

    cfg = LoopConfig(max_duration_s=2.0, safety=SafetyConfig(watchdog_timeout_s=0.5))
    s = run_episode(Raising(goal=GOAL), KinematicBackend(START), cfg)
    assert s.frames == 60
    assert s.safety_counts["policy_error"] == s.policy_calls - 2 == s.chunks_rejected
    assert s.safety_counts["watchdog_hold"] == 1


class SlowPolicy(ScriptedPolicy):
    """A policy whose step takes 0.3 s of wall time (a big network on a small computer)."""

    def step(self, window, t):
        import time

        time.sleep(0.3)
        return super().step(window, t)


@pytest.mark.parametrize("async_inference", [False, True])
def test_async_inference_keeps_a_realtime_arm_streaming(async_inference, tmp_path):
    from bridge.runtime.backends import RealtimeKinematicBackend

    cfg = LoopConfig(max_duration_s=1.5, async_inference=async_inference,
                     timing=TimingConfig(action_latency_s=0.0))
    b = RealtimeKinematicBackend(START)
    s = run_episode(SlowPolicy(goal=GOAL, speed=0.05), b, cfg, log_path=tmp_path / "log.npz")
    log = load_log(tmp_path / "log.npz")
    gaps = np.diff(log["t"])
    assert s.policy_calls >= 3 and s.chunks_rejected == 0
    moved = np.linalg.norm(log["desired_pose"][-1, :3] - START[:3])
    if async_inference:
        assert gaps.max() < 0.2  # the loop kept its 30 Hz while the policy thought
        assert s.actions_dropped > s.policy_calls  # the late chunks' past actions were dropped
        assert moved > 0.02
    else:
        assert gaps.max() > 0.25  # synchronous: the loop stalls for the whole step ...
        assert moved < 0.005  # ... and every chunk is replaced before its first on-time action


@pytest.mark.parametrize("stop_on_success", [False, True])
def test_sim_backend_ends_a_trial_at_success_only_when_asked(stop_on_success):
    sim = pytest.importorskip("bridge.sim")
    env = sim.make_env("battery", seed=0)
    backend = SimBackend(env, reset_seed=0, stop_on_success=stop_on_success)
    goal = backend.get_state().pose.copy()
    cfg = LoopConfig(max_duration_s=0.5, safety=backend.default_safety())
    first = run_episode(ScriptedPolicy(goal=goal, speed=0.05), backend, cfg, reset_policy=True)
    assert first.frames == 15 and not backend.done  # nothing succeeded yet: both run the full time
    backend.info["success"] = True  # as the env reports once the task's rubric says "done"
    assert backend.done is stop_on_success
    backend.close()


def test_every_backend_and_policy_presents_the_whole_protocol():
    """The loop calls the protocols' members without probing: every implementation must have all of them."""
    from bridge.policy.interface import Policy
    from bridge.runtime.backends import Backend, FrankyBackend, RealtimeKinematicBackend

    sim = pytest.importorskip("bridge.sim")
    backends = [KinematicBackend(START), RealtimeKinematicBackend(START),
                SimBackend(sim.make_env("battery", seed=0), reset_seed=0)]
    for b in backends:
        assert isinstance(b, Backend), type(b).__name__
        assert b.now() == pytest.approx(b.get_state().t, abs=0.05)
        assert b.frame_events() == [] and b.done is False
    assert [b.realtime for b in backends] == [False, True, False]
    members = [m for m in dir(Backend) if not m.startswith("_")]
    assert {"now", "set_impedance", "frame_events", "outcome", "default_safety", "reset", "done"} <= set(members)
    assert [m for m in members if m not in ("frame_dt",) and not hasattr(FrankyBackend, m)] == []
    backends[2].close()
    with PolicyServer(ScriptedPolicy(goal=GOAL), ServerConfig(port=0)) as srv:
        remote = RemotePolicy.connect(srv.url)
        try:
            assert isinstance(ScriptedPolicy(), Policy) and isinstance(remote, Policy)
        finally:
            remote.close()


class JitteryBackend(KinematicBackend):
    """A kinematic arm whose frames start off the 30 Hz grid, as a real arm's do: each observation
    arrives a few ms early or late (and once a whole frame late), and every target is recorded."""

    realtime = True

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.rng = np.random.default_rng(0)
        self.sent: list[float] = []
        self.frames_seen = 0

    def set_target(self, pose, gripper, t):
        self.sent.append(float(t))
        super().set_target(pose, gripper, t)

    def advance(self):
        state = super().advance()
        self.frames_seen += 1
        jitter = 1.6 * self.frame_dt if self.frames_seen == 20 else self.rng.uniform(-0.004, 0.006)
        self.t += jitter
        state.t = self.t
        return state


def test_a_late_or_early_frame_neither_skips_nor_repeats_a_100hz_tick():
    b = JitteryBackend(START)
    s = run_episode(ScriptedPolicy(goal=GOAL, speed=0.05), b, LoopConfig(max_duration_s=2.0))
    sent = np.asarray(b.sent)
    k = np.round(sent / 0.01).astype(int)
    assert np.allclose(sent, k * 0.01, atol=1e-9)  # on the 100 Hz grid
    assert np.all(np.diff(k) >= 1)  # never repeated, never backwards
    gaps = np.diff(k)
    # the one frame that came a whole frame late skips the ticks already past (stale), nothing else
    assert s.stale_ticks == int((gaps - 1).sum()) and 1 <= s.stale_ticks <= 6
    assert (gaps > 1).sum() == 1


def test_a_pending_switch_brings_the_next_call_forward():
    """A policy whose output names when its pending switch is decided (``decide_by``) is called
    again at the first frame from then, between two replanning periods, and the period counts on
    from there; without it, only at the period."""
    class Deciding(ScriptedPolicy):
        def __init__(self, decide, **kw):
            super().__init__(**kw)
            self.decide, self.ts = decide, []

        def step(self, window, t):
            self.ts.append(t)
            out = super().step(window, t)
            out.decide_by = 0.25 if self.decide and t < 0.2 else None  # asked at 0: decided at 0.25 s
            return out

    backend = KinematicBackend(START)
    dt = backend.frame_dt
    first_frame_from = lambda t: np.ceil(t / dt - 1e-9) * dt  # noqa: E731
    p = Deciding(True, goal=GOAL)
    run_episode(p, backend, LoopConfig(max_duration_s=1.0, replan_period_s=0.4))
    assert np.allclose(p.ts, [0.0, first_frame_from(0.25), first_frame_from(0.65)])
    plain = Deciding(False, goal=GOAL)
    run_episode(plain, KinematicBackend(START), LoopConfig(max_duration_s=1.0, replan_period_s=0.4))
    assert np.allclose(plain.ts, [0.0, first_frame_from(0.4), first_frame_from(0.8)])
