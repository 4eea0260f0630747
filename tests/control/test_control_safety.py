import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bridge.control.safety import JsonlEventSink, SafetyConfig, SafetyLayer, clamp_to_box
from bridge.errors import ConfigError

REF = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0])


def chunk(n=4, dx=0.01):
    a = np.zeros((n, 7))
    a[:, :6] = REF
    a[:, 0] += dx * np.arange(1, n + 1)
    a[:, 6] = 0.05
    return a


def test_clean_chunk_passes_unchanged_without_events():
    s = SafetyLayer()
    a = chunk()
    out = s.filter_chunk(a, 0.0, REF)
    assert np.allclose(out, a)
    assert s.events == []


def test_clamp_to_box_clips_per_axis_and_reports_the_largest_correction():
    p = np.array([[0.0, 0.0, 0.0], [1.5, -0.2, 0.1], [0.2, 0.3, -0.5]])
    out, worst = clamp_to_box(p, [-1.0, -1.0, -0.1], [1.0, 1.0, 1.0])
    assert np.allclose(out, [[0.0, 0.0, 0.0], [1.0, -0.2, 0.1], [0.2, 0.3, -0.1]])
    assert worst == pytest.approx(0.5)
    inside, none = clamp_to_box(p[:1], [-1.0] * 3, [1.0] * 3)
    assert none == 0.0 and np.array_equal(inside, p[:1])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_chunk_is_rejected(bad):
    s = SafetyLayer()
    a = chunk()
    a[2, 4] = bad
    assert s.filter_chunk(a, 1.5, REF) is None
    (ev,) = s.events
    assert ev.kind == "nonfinite_action" and ev.t == 1.5 and ev.data["rows"] == [2]


def test_bad_shape_is_rejected():
    s = SafetyLayer()
    assert s.filter_chunk(np.zeros((4, 6)), 0.0, REF) is None
    assert s.filter_chunk(np.zeros((0, 7)), 0.0, REF) is None
    assert [e.kind for e in s.events] == ["bad_shape", "bad_shape"]


def test_workspace_box_clamp():
    s = SafetyLayer(SafetyConfig(workspace_low=[0.0, -0.5, 0.29], workspace_high=[1.0, 0.5, 1.0],
                                 max_step_translation=1.0))
    a = chunk()
    a[1, 2] = 0.25  # below the floor
    a[3, 1] = 0.7  # beyond y
    out = s.filter_chunk(a, 0.0, REF)
    assert out[1, 2] == pytest.approx(0.29) and out[3, 1] == pytest.approx(0.5)
    assert np.all(out[:, :3] >= [0.0, -0.5, 0.29]) and np.all(out[:, :3] <= [1.0, 0.5, 1.0])
    (ev,) = s.events
    assert ev.kind == "workspace_clamp" and ev.data["n"] == 2
    assert ev.data["max_correction_m"] == pytest.approx(0.2)


def test_step_translation_limit_shortens_each_step():
    s = SafetyLayer(SafetyConfig(max_step_translation=0.02))
    a = chunk(n=3, dx=0.05)  # 5 cm per step
    out = s.filter_chunk(a, 0.0, REF)
    steps = np.linalg.norm(np.diff(np.vstack([REF[:3], out[:, :3]]), axis=0), axis=1)
    assert np.allclose(steps, 0.02)
    assert np.allclose(out[:, 1:3], REF[1:3])  # direction kept
    assert [e.kind for e in s.events] == ["step_translation_limit"] and s.events[0].data["n"] == 3


def test_step_rotation_limit():
    s = SafetyLayer(SafetyConfig(max_step_rotation=0.1))
    a = chunk(n=2, dx=0.0)
    r0 = Rotation.from_rotvec(REF[3:])
    a[0, 3:6] = (Rotation.from_rotvec([0, 0, 0.5]) * r0).as_rotvec()
    a[1, 3:6] = (Rotation.from_rotvec([0, 0, 0.55]) * r0).as_rotvec()
    out = s.filter_chunk(a, 0.0, REF)
    r = Rotation.from_rotvec(out[:, 3:6])
    assert (r[0] * r0.inv()).magnitude() == pytest.approx(0.1)
    assert (r[1] * r[0].inv()).magnitude() == pytest.approx(0.1)
    assert s.counts() == {"step_rotation_limit": 1}


def test_gripper_clamp():
    s = SafetyLayer(SafetyConfig(gripper_min=0.0, gripper_max=0.08))
    a = chunk()
    a[0, 6], a[1, 6] = -0.01, 0.2
    out = s.filter_chunk(a, 0.0, REF)
    assert out[0, 6] == 0.0 and out[1, 6] == 0.08
    assert s.counts() == {"gripper_clamp": 1}


def test_filter_target_applies_the_same_guards():
    s = SafetyLayer(SafetyConfig(max_step_translation=0.01))
    pose = REF.copy()
    pose[2] += 0.1
    p, g = s.filter_target(pose, 0.5, 0.0, REF)
    assert p[2] == pytest.approx(REF[2] + 0.01) and g == pytest.approx(0.11)
    bad = REF.copy()
    bad[0] = np.nan
    assert s.filter_target(bad, 0.05, 0.0, REF) is None


def test_watchdog_holds_once_and_resumes():
    s = SafetyLayer(SafetyConfig(watchdog_timeout_s=1.0))
    s.feed(0.0)
    assert not s.watchdog_expired(0.5)
    assert not s.watchdog_expired(1.0)
    assert s.watchdog_expired(1.05)
    assert s.holding
    assert not s.watchdog_expired(1.5)  # one event per expiry
    s.feed(2.0)
    assert not s.holding
    assert [e.kind for e in s.events] == ["watchdog_hold", "watchdog_resume"]
    assert s.events[0].data["age_s"] == pytest.approx(1.05)


def test_events_stream_to_jsonl(tmp_path):
    path = tmp_path / "events.jsonl"
    sink = JsonlEventSink(path)
    s = SafetyLayer(sink=sink)
    a = chunk()
    a[0, 0] = np.nan
    s.filter_chunk(a, 0.25, REF)
    s.filter_chunk(chunk(dx=0.1), 0.5, REF)
    sink.close()
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert [d["kind"] for d in lines] == ["nonfinite_action", "step_translation_limit"]
    assert lines[0]["t"] == 0.25


def test_config_validation():
    with pytest.raises(ConfigError, match="workspace_low"):
        SafetyConfig(workspace_low=[0, 0, 1], workspace_high=[1, 1, 0.5])
    with pytest.raises(ConfigError, match="max_step_translation"):
        SafetyConfig(max_step_translation=-1)
    with pytest.raises(ConfigError, match="gripper"):
        SafetyConfig(gripper_min=0.1, gripper_max=0.05)


def scipy_step_limits(a, ref, cfg):
    """The step limits written with scipy's Rotation: the reference the float path must match."""
    a = a.copy()
    prev_p, prev_r = ref[:3].copy(), Rotation.from_rotvec(ref[3:6])
    n_trans = n_rot = 0
    for i in range(len(a)):
        d = a[i, :3] - prev_p
        n = float(np.linalg.norm(d))
        if n > cfg.max_step_translation:
            a[i, :3] = prev_p + d * (cfg.max_step_translation / n)
            n_trans += 1
        r = Rotation.from_rotvec(a[i, 3:6])
        rel = (r * prev_r.inv()).as_rotvec()
        ang = float(np.linalg.norm(rel))
        if ang > cfg.max_step_rotation:
            r = Rotation.from_rotvec(rel * (cfg.max_step_rotation / ang)) * prev_r
            a[i, 3:6] = r.as_rotvec()
            n_rot += 1
        prev_p, prev_r = a[i, :3], r
    return a, n_trans, n_rot


def test_step_limits_match_a_scipy_reference_on_random_chunks():
    rng = np.random.default_rng(0)
    cfg = SafetyConfig(workspace_low=[-10] * 3, workspace_high=[10] * 3)
    for trial in range(300):
        H = int(rng.integers(1, 30))
        ref = np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 1.5, 3)]
        scale = rng.choice([1e-4, 0.01, 0.1, 1.0, 3.0])
        a = np.c_[ref[:3] + np.cumsum(rng.normal(0, scale * 0.05, (H, 3)), 0),
                  ref[3:] + np.cumsum(rng.normal(0, scale * 0.2, (H, 3)), 0), rng.uniform(0, 0.08, H)]
        if trial % 7 == 0:
            a[:, 3:6] = ref[3:]
        s = SafetyLayer(cfg)
        got = s.filter_chunk(a, 0.0, ref)
        want, n_trans, n_rot = scipy_step_limits(a, ref, cfg)
        counts = {e.kind: e.data["n"] for e in s.events}
        assert counts.get("step_translation_limit", 0) == n_trans and counts.get("step_rotation_limit", 0) == n_rot
        np.testing.assert_allclose(got[:, :3], want[:, :3], atol=1e-12, rtol=0)
        # compared as rotations: a rotation vector near pi has two spellings
        dr = (Rotation.from_rotvec(got[:, 3:6]) * Rotation.from_rotvec(want[:, 3:6]).inv()).magnitude()
        assert dr.max() < 1e-12, (trial, dr.max())


def test_an_overflowing_rotation_vector_is_rejected_not_passed_on():
    s = SafetyLayer()
    a = chunk(n=3)
    a[1, 3] = 1e160  # finite, but its norm overflows
    assert s.filter_chunk(a, 0.0, REF) is None
    assert s.events[-1].kind == "nonfinite_action"
