"""`bridge run --robot franka` / `bridge record --robot franka` against a fake `franky` that records
every call (tests/runtime/fake_franky/franky.py, franky-control 2.0's API): no arm, no network.

The loop runs on the wall clock here (the back-end is real-time), so each test takes a few seconds.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import main
from bridge.control.gains import profile
from bridge.control.interpolation import InterpolatorConfig
from bridge.control.safety import SafetyConfig
from bridge.data.schema import START_POSE
from bridge.errors import BridgeError
from bridge.runtime.loop import LoopConfig, load_log, run_episode
from bridge.runtime.scripted_policy import ScriptedPolicy
from bridge.runtime.server import PolicyServer, ServerConfig

FAKE = Path(__file__).parent / "fake_franky"
HOST = "172.16.0.2"
TICK = 1.0 / InterpolatorConfig().rate_hz


@pytest.fixture
def franky(monkeypatch):
    """The fake franky importable as ``franky``; ``franky.queued`` collects the (t, pose) targets
    the loop queued on the back-end (their times, which franky itself never sees)."""
    from bridge.runtime.backends import FrankyBackend

    monkeypatch.syspath_prepend(str(FAKE))
    monkeypatch.delitem(sys.modules, "franky", raising=False)
    import franky

    franky.reset_log()
    franky.queued = []
    queue = FrankyBackend.set_target

    def spy(self, pose, gripper, t):
        franky.queued.append((float(t), np.asarray(pose, dtype=np.float64).copy()))
        queue(self, pose, gripper, t)

    monkeypatch.setattr(FrankyBackend, "set_target", spy)
    yield franky
    sys.modules.pop("franky", None)


class Shuttle(ScriptedPolicy):
    """The scripted policy with a goal that moves: near the start (support), far above it (base),
    near again (support), by call count; its experts carry the high / low gain profiles."""

    PHASES = ((4, -0.03), (9, 0.15), (10**9, -0.03))  # (last call of the phase, goal z offset)

    def __init__(self):
        super().__init__(speed=0.1)

    def step(self, window, t):
        offset = next(dz for last, dz in self.PHASES if self.calls + 1 <= last)
        self.goal = np.asarray(window[START_POSE], dtype=np.float64).reshape(6) + [0, 0, offset, 0, 0, 0]
        return super().step(window, t)


class Raising(ScriptedPolicy):
    """Answers twice, then fails on every step (a policy whose server errors out)."""

    def step(self, window, t):
        if self.calls >= 2:
            self.calls += 1
            raise RuntimeError("network on fire")
        return super().step(window, t)


class Blocking(ScriptedPolicy):
    """Answers twice, then stops answering for ``block_s`` per step (a hung policy)."""

    block_s = 2.0

    def step(self, window, t):
        if self.calls >= 2:
            self.calls += 1
            time.sleep(self.block_s)
        return super().step(window, t)


def _targets(franky) -> np.ndarray:
    return np.array([c[1] for c in franky.calls("set_target")])


def _gains_sent(franky) -> list[tuple[list, list]]:
    return [(c[1], c[2]) for c in franky.calls("set_gains")]


def _assert_within_guards(franky, safety: SafetyConfig, episodes: int = 1) -> None:
    """Every target franky got is inside the workspace box, and (by the times the loop queued them
    for) none moves faster than the interpolator's speed limit."""
    pos = _targets(franky)
    lo, hi = np.asarray(safety.workspace_low), np.asarray(safety.workspace_high)
    assert np.all(pos >= lo - 1e-9) and np.all(pos <= hi + 1e-9)
    t = np.array([q[0] for q in franky.queued])
    queued = np.array([q[1][:3] for q in franky.queued])
    np.testing.assert_allclose(queued, pos, atol=1e-12)  # franky got exactly what was queued, in order
    dt = np.diff(t)
    assert int((dt <= 0).sum()) == episodes - 1  # the clock restarts with each episode only
    speed = np.linalg.norm(np.diff(queued, axis=0), axis=1)[dt > 0] / dt[dt > 0]
    assert speed.max() <= InterpolatorConfig().max_linear_velocity * (1 + 1e-6)


def _assert_stopped_last(franky) -> None:
    names = [c[0] for c in franky.CALLS]
    assert "tracker_stop" in names
    i_stop = names.index("tracker_stop")
    assert ("move", "TorqueStopMotion", True) in [c[:3] for c in franky.CALLS[i_stop:]]
    assert "set_target" not in names[i_stop:]  # nothing is streamed after the stop


def _serve(policy):
    return PolicyServer(policy, ServerConfig(port=0))


def test_run_franka_sends_each_experts_gains_on_every_switch(franky, tmp_path, capsys):
    log = tmp_path / "run.npz"
    with _serve(Shuttle()) as srv:
        rc = main(["run", "--robot", "franka", "--robot-host", HOST, "--policy", srv.url, "--duration", "4",
                   "--no-realtime-kernel", "--dynamics-factor", "0.2", "--log", str(log), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])[0]

    assert franky.calls("Robot")[0][1:3] == (HOST, franky.RealtimeConfig.Ignore)
    assert franky.calls("Gripper")[0][1] == HOST
    assert franky.calls("relative_dynamics_factor")[0][1] == pytest.approx(0.2)
    assert franky.calls("recover_from_errors")
    assert len(franky.calls("tracker")) == 1 and franky.calls("tracker")[0][1] == HOST
    assert len(franky.calls("current_cartesian_state")) >= 100 and len(franky.calls("state")) >= 100

    # base (high) -> support (low) -> base -> support: one impedance call per switch, both ways
    high, low = profile("high"), profile("low")
    want = [high, low, high, low]
    sent = _gains_sent(franky)
    assert summary["switches"] == 3
    assert len(sent) == len(want)
    for (k, d), g in zip(sent, want):
        np.testing.assert_allclose(k, g.stiffness)
        np.testing.assert_allclose(d, g.damping)
    data = load_log(log)
    experts = data["expert"][np.r_[True, np.diff(data["expert"]) != 0]]
    assert experts.tolist() == [0, 1, 0, 1]
    np.testing.assert_allclose(data["stiffness"][data["expert"] == 1], np.broadcast_to(low.stiffness, (
        int((data["expert"] == 1).sum()), 6)), rtol=1e-6)

    pos = _targets(franky)
    assert len(pos) >= 300  # 100 Hz for 4 s, less start-up
    _assert_within_guards(franky, SafetyConfig())
    assert pos[:, 2].max() > 0.3 + 0.05 and pos[:, 2].min() < 0.3 - 0.02  # it did shuttle
    assert len(franky.calls("gripper_move_async")) == 1  # constant width: inside the dead band after the first
    _assert_stopped_last(franky)


def test_run_franka_keeps_targets_inside_the_guards(franky, tmp_path, capsys):
    # a policy that asks for 2 m/s toward a point 60 cm below the floor of the --workspace box
    box = SafetyConfig(workspace_low=[0.2, -0.3, 0.1], workspace_high=[0.6, 0.3, 0.5])
    with _serve(ScriptedPolicy(goal=[0.4, 0.0, -0.5, np.pi, 0.0, 0.0], speed=2.0)) as srv:
        assert main(["run", "--robot", "franka", "--robot-host", HOST, "--server", srv.url, "--duration", "1.5",
                     "--workspace", "0.2,-0.3,0.1,0.6,0.3,0.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])[0]
    assert summary["safety_counts"]["workspace_clamp"] > 0
    assert summary["safety_counts"]["step_translation_limit"] > 0
    _assert_within_guards(franky, box)
    assert _targets(franky)[:, 2].min() == pytest.approx(0.1, abs=2e-3)  # reached the floor, no further
    _assert_stopped_last(franky)


def test_a_bad_workspace_is_one_line(franky, capsys):
    assert main(["run", "--robot", "franka", "--robot-host", HOST, "--workspace", "0,0,0,1,1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--workspace" in err[0]
    assert main(["run", "--robot", "franka", "--robot-host", HOST, "--workspace", "0,0,1,1,1,0.5"]) == 2
    assert "workspace_low" in capsys.readouterr().err
    assert franky.calls("Robot") == []  # refused before connecting to the arm


def test_run_franka_holds_the_arm_when_the_policy_fails(franky, tmp_path, capsys):
    log = tmp_path / "run.npz"
    with _serve(Raising(goal=[0.4, 0.0, 0.1, np.pi, 0.0, 0.0], speed=0.1)) as srv:
        assert main(["run", "--robot", "franka", "--robot-host", HOST, "--policy", srv.url, "--duration", "2.5",
                     "--log", str(log)]) == 0
    events = load_log(log)["safety_events"]
    kinds = [e["kind"] for e in events]
    assert "policy_error" in kinds and "watchdog_hold" in kinds
    assert "watchdog_resume" not in kinds
    pos = _targets(franky)
    # the last good chunk asked for 2.3 s more of downward motion; the hold stopped it: the arm
    # stands still for the rest of the episode (after braking within the acceleration limit)
    t_hold = next(e["t"] for e in events if e["kind"] == "watchdog_hold")
    n_still = int((2.5 - t_hold - 0.2) / TICK)
    assert n_still > 50
    assert np.ptp(pos[-n_still:], axis=0).max() < 1e-9
    assert pos[0, 2] - pos[-1, 2] > 0.01  # it had been moving
    _assert_stopped_last(franky)


def test_watchdog_holds_the_arm_while_the_policy_blocks(franky):
    from bridge.runtime.backends import FrankyBackend

    backend = FrankyBackend(HOST, realtime=False)
    policy = Blocking(goal=[0.4, 0.0, 0.1, np.pi, 0.0, 0.0], speed=0.1)
    try:
        s = run_episode(policy, backend, LoopConfig(max_duration_s=2.0, async_inference=True))
    finally:
        backend.close()
    assert s.safety_counts.get("watchdog_hold") == 1 and "watchdog_resume" not in s.safety_counts
    pos = _targets(franky)
    assert np.ptp(pos[-40:], axis=0).max() < 1e-9  # held still at the end (the plan still moved down)
    assert pos[0, 2] - pos[-1, 2] > 0.01
    assert s.frames >= 50  # the loop kept streaming at 30 Hz while the step was stuck
    _assert_within_guards(franky, SafetyConfig())
    _assert_stopped_last(franky)


def test_a_reflex_stops_the_run_with_one_line(franky, capsys):
    class Reflex(ScriptedPolicy):
        def step(self, window, t):
            if self.calls == 3:
                franky.ROBOTS[-1].trigger_reflex()
            return super().step(window, t)

    with _serve(Reflex()) as srv:
        assert main(["run", "--robot", "franka", "--robot-host", HOST, "--policy", srv.url, "--duration", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "controller stopped" in err[0] and HOST in err[0]
    assert franky.calls("tracker_stop")


def test_reset_after_a_reflex_recovers_and_restarts_the_controller(franky):
    from bridge.runtime.backends import FrankyBackend

    backend = FrankyBackend(HOST, use_gripper=False, realtime=False)
    franky.ROBOTS[-1].trigger_reflex()
    with pytest.raises(BridgeError, match="controller stopped"):
        backend.advance()
    n_recover = len(franky.calls("recover_from_errors"))
    backend.reset()
    assert len(franky.calls("recover_from_errors")) == n_recover + 1 and len(franky.calls("tracker")) == 2
    assert backend.tracker.is_running
    backend.close()


def test_record_franka_writes_desired_and_observed(franky, tmp_path, capsys):
    out = tmp_path / "support.zarr"
    assert main(["record", "--robot", "franka", "--robot-host", HOST, "--task", "battery", "--out", str(out),
                 "--duration", "2", "--episodes", "2", "--stiffness", "low", "--no-gripper"]) == 0
    assert len(franky.calls("Robot")) == 1  # one connection for both episodes
    assert franky.calls("Gripper") == []
    low = profile("low")
    sent = _gains_sent(franky)
    assert len(sent) == 2  # once per episode, before its first target
    for k, d in sent:
        np.testing.assert_allclose(k, low.stiffness)
        np.testing.assert_allclose(d, low.damping)
    _assert_within_guards(franky, SafetyConfig(), episodes=2)
    _assert_stopped_last(franky)

    from bridge.data.replay_buffer import ReplayBuffer

    rb = ReplayBuffer.open(out, mode="r")
    try:
        assert rb.n_episodes == 2
        meta = rb.episode_meta(0)
        assert meta.source == "teleop" and meta.extra["backend"] == "franka" and meta.extra["robot_host"] == HOST
        ep = rb.get_episode(0)
        assert ep["action"].shape[1] == 7 and len(ep["action"]) == len(ep["robot0_eef_pos"]) >= 50
        # the scripted hand moves 3 cm sideways and 4 cm down: the desired target leads, the arm follows
        assert np.ptp(ep["action"][:, 0]) > 0.02 and np.ptp(ep["robot0_eef_pos"][:, 2]) > 0.01
    finally:
        rb.close()


def test_record_franka_takeover_starts_where_the_policy_left_the_arm(franky, tmp_path):
    """--takeover: the policy drives at its experts' gains until the clutch engages; the operator's
    segment from there is recorded at --stiffness, and its first frame is the arm at the handover."""
    out = tmp_path / "takeover.zarr"
    assert main(["record", "--robot", "franka", "--robot-host", HOST, "--task", "battery", "--out", str(out),
                 "--duration", "4", "--takeover", "scripted", "--stiffness", "low", "--no-gripper"]) == 0
    high, low = profile("high"), profile("low")  # the scripted policy's base expert, the operator's profile
    sent = [k for k, _ in _gains_sent(franky)]
    np.testing.assert_allclose(sent[0], high.stiffness)
    np.testing.assert_allclose(sent[-1], low.stiffness)
    _assert_stopped_last(franky)
    from bridge.data.replay_buffer import ReplayBuffer

    rb = ReplayBuffer.open(out, mode="r")
    try:
        meta, ep = rb.episode_meta(0), rb.get_episode(0)
        assert meta.role == "support" and meta.extra["takeover"] and meta.extra["handover"] == "clutch"
        assert meta.stiffness == low.stiffness and meta.damping == low.damping
        assert 0.3 < meta.extra["handover_t"] < 0.6  # the stand-in device's clutch engages at 0.1 x duration
        # the policy moved the arm down before the clutch: the segment starts below where the arm began
        assert ep["timestamp"][0] == 0.0 and ep["action"].shape[1] == 7
        assert ep["robot0_eef_pos"][0][2] < franky.START_TRANSLATION[2] - 0.005
    finally:
        rb.close()


@pytest.mark.parametrize("command", [["run"], ["record", "--task", "battery", "--out", "x.zarr"]])
def test_without_franky_the_franka_exits_2_with_one_line(monkeypatch, capsys, tmp_path, command):
    monkeypatch.setitem(sys.modules, "franky", None)  # `import franky` raises ImportError
    monkeypatch.chdir(tmp_path)
    assert main([*command, "--robot", "franka", "--robot-host", HOST]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "franky-control" in err[0] and "Traceback" not in captured.err
    assert not (tmp_path / "x.zarr").exists()


def test_franka_without_a_host_is_refused(franky, capsys):
    assert main(["run", "--robot", "franka"]) == 2
    assert "--robot-host" in capsys.readouterr().err
    assert franky.calls("Robot") == []


def test_run_needs_a_sim_or_a_robot_not_both(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--sim", "kinematic", "--robot", "franka"])
    with pytest.raises(SystemExit):
        main(["run"])
