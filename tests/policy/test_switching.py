"""Debounce timing, exit rules, mask and the optional smooth transitions."""

import numpy as np
import pytest

from bridge.control.gains import profile
from bridge.policy.config import SwitchingConfig
from bridge.policy.switching import Switcher, blend_chunks


def run(sw, gates_and_times):
    return [sw.update(g, t) for g, t in gates_and_times]


def high_for(duration, dt=0.02, t0=1.0, gate=0.9):
    n = int(round(duration / dt))
    return [(gate, t0 + i * dt) for i in range(n + 1)]  # spans exactly `duration`


def test_gate_above_eta_for_0_24_s_does_not_switch_but_0_26_s_does():
    sw = Switcher(SwitchingConfig())
    assert run(sw, high_for(0.24))[-1] == "base"
    sw.reset()
    out = run(sw, high_for(0.26))
    assert out[-1] == "support"
    # the switch happens once 0.25 s has elapsed: at 0.26 s with a 20 ms step (0.24 -> 0.26)
    assert out.index("support") == 13 and sw.switch_time == pytest.approx(1.26)


def test_debounce_is_time_based_not_step_based():
    for dt in (0.005, 0.05, 0.125):
        sw = Switcher(SwitchingConfig())
        assert run(sw, high_for(0.25 - dt, dt=dt))[-1] == "base"
        assert sw.update(0.9, 1.0 + 0.25) == "support"


def test_a_dip_restarts_the_debounce_and_threshold_is_strict():
    sw = Switcher(SwitchingConfig())
    seq = high_for(0.2) + [(0.4, 1.22)] + [(0.9, 1.24 + 0.02 * i) for i in range(12)]  # 0.22 s after the dip
    assert run(sw, seq)[-1] == "base"
    assert sw.update(0.9, 1.50) == "support"
    sw.reset()
    assert run(sw, high_for(1.0, gate=0.5))[-1] == "base"  # g = eta is not > eta


def test_exit_rule_debounce():
    sw = Switcher(SwitchingConfig(exit_rule="debounce", exit_debounce_s=0.25))
    run(sw, high_for(0.3))
    assert sw.active == "support"
    t = 2.0
    assert run(sw, [(0.1, t + 0.02 * i) for i in range(12)])[-1] == "support"  # low for 0.22 s
    assert sw.update(0.9, t + 0.24) == "support"  # spike back up: exit timer restarts
    assert run(sw, [(0.1, t + 0.26 + 0.02 * i) for i in range(13)])[-1] == "support"  # 0.24 s
    assert sw.update(0.1, t + 0.26 + 0.26) == "base"


def test_exit_rule_hysteresis():
    sw = Switcher(SwitchingConfig(exit_rule="hysteresis", eta_exit=0.3))
    run(sw, high_for(0.3))
    assert sw.active == "support"
    # between eta_exit and eta: stays (no chatter at the boundary)
    assert run(sw, [(g, 2.0 + 0.02 * i) for i, g in enumerate([0.45, 0.55, 0.35, 0.49, 0.31] * 4)])[-1] == "support"
    assert sw.update(0.29, 3.0) == "base"  # below eta_exit: leaves at once
    assert sw.switched


def test_mask_and_reset_on_time_going_backwards():
    sw = Switcher(SwitchingConfig(eta=0.5))
    np.testing.assert_array_equal(sw.mask([0.2, 0.5, 0.51, 0.9]), [False, False, True, True])
    run(sw, high_for(0.3))
    assert sw.active == "support"
    assert sw.update(0.9, 0.0) == "base"  # new episode clock: state cleared, debounce restarts


def test_gain_ramp_off_by_default_and_linear_when_enabled():
    gains = {"base": profile("low"), "support": profile("high")}
    hard = Switcher(SwitchingConfig())
    run(hard, high_for(0.26))
    np.testing.assert_allclose(hard.gains(hard.switch_time, gains).K, profile("high").K)
    smooth = Switcher(SwitchingConfig(ramp_s=0.5))
    run(smooth, high_for(0.26))
    ts = smooth.switch_time
    np.testing.assert_allclose(smooth.gains(ts, gains).K, profile("low").K)
    np.testing.assert_allclose(smooth.gains(ts + 0.25, gains).K, 0.5 * (profile("low").K + profile("high").K))
    np.testing.assert_allclose(smooth.gains(ts + 0.6, gains).K, profile("high").K)


def test_blend_chunks_starts_at_the_old_chunk_and_ends_at_the_new():
    ts_old = np.linspace(0.0, 2.3, 24)
    old = np.zeros((24, 7))
    old[:, 0] = ts_old  # moving in x
    ts_new = np.linspace(0.5, 2.8, 24)
    new = np.zeros((24, 7))
    new[:, 1] = 0.1
    new[:, 5] = 0.4  # rotated about z
    new[:, 6] = 0.08
    out = blend_chunks(ts_old, old, ts_new, new, t_switch=0.5, blend_s=0.5)
    np.testing.assert_allclose(out[0, :3], [0.5, 0.0, 0.0], atol=1e-9)  # = old chunk at the switch
    np.testing.assert_allclose(out[0, 3:6], 0.0, atol=1e-9)
    np.testing.assert_allclose(out[-1], new[-1])  # after the window: the new chunk
    w = 0.1 / 0.5
    np.testing.assert_allclose(out[1, :3], (1 - w) * np.array([0.6, 0, 0]) + w * np.array([0, 0.1, 0]), atol=1e-9)
    np.testing.assert_allclose(out[1, 5], w * 0.4, atol=1e-9)
    np.testing.assert_array_equal(blend_chunks(ts_old, old, ts_new, new, 0.5, 0.0), new)  # off


def test_a_pinned_expert_runs_from_the_first_call_whatever_the_gate():
    sw = Switcher(SwitchingConfig(pin="support"))
    assert run(sw, [(0.0, 0.0), (0.0, 0.1), (0.9, 0.2), (0.0, 5.0)]) == ["support"] * 4
    assert sw.switch_time == 0.0  # the support segment starts where the episode does
    sw = Switcher(SwitchingConfig(pin="base"))
    assert run(sw, high_for(1.0)) == ["base"] * 51


def test_decision_time_is_when_the_pending_debounce_would_end():
    sw = Switcher(SwitchingConfig(debounce_s=0.25, exit_debounce_s=0.5))
    assert sw.update(0.2, 1.0) == "base" and sw.decision_time() is None  # nothing pending
    assert sw.update(0.9, 1.1) == "base" and sw.decision_time() == pytest.approx(1.35)
    assert sw.update(0.9, 1.35) == "support" and sw.decision_time() is None  # decided
    assert sw.update(0.1, 2.0) == "support" and sw.decision_time() == pytest.approx(2.5)  # exit debounce
    hyst = Switcher(SwitchingConfig(exit_rule="hysteresis"))
    run(hyst, high_for(0.26))
    assert hyst.update(0.1, 2.0) == "base" and hyst.decision_time() is None  # hysteresis leaves at once
    pinned = Switcher(SwitchingConfig(pin="support"))
    pinned.update(0.0, 1.0)
    assert pinned.decision_time() is None
