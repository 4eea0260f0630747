"""The simulated impedance robot: gains, seeding, fixtures, guards, faults, instability."""

import gymnasium
import mujoco
import numpy as np
import pytest

from bridge.errors import ConfigError
from bridge.sim import make_env


@pytest.fixture(scope="module")
def env():
    e = make_env("battery", seed=0)
    yield e
    e.close()


def test_gymnasium_make_and_spaces():
    e = gymnasium.make("bridge/BatteryInsertion-v0")
    obs, info = e.reset(seed=0)
    assert set(obs) == {"robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width", "robot0_eef_force",
                        "scene_state", "timestamp"}
    assert obs["scene_state"].shape == (18,)
    for k in ("outcome", "score", "success", "faulted", "fault_reason", "safety_events", "phase", "desired_pose",
              "contact_force"):
        assert k in info
    a = np.r_[obs["robot0_eef_pos"] + [0, 0, 0.01], obs["robot0_eef_rot_axis_angle"], 0.05]
    obs2, r, term, trunc, info = e.step(a)
    assert not term and obs2["timestamp"] == pytest.approx(1 / 30, abs=1e-3)
    e.close()


def test_impedance_is_a_true_cartesian_stiffness(env):
    """1 cm offset -> 10 N at K=1000; 4x that at K=4000; 0.1 rad -> 3 N m at 30 N m/rad."""
    env.reset(seed=0)
    m, d = env.model, env.data
    for K, want in ((1000.0, 10.0), (4000.0, 40.0)):
        env.set_impedance([K] * 3 + [30.0] * 3)
        d.mocap_pos[env.ids.mocap] = d.site_xpos[env.ids.tcp_site] + [0.01, 0, 0]
        d.qvel[:] = 0
        d.ctrl[env.ids.imp_act] = 0
        mujoco.mj_forward(m, d)
        f_world = d.site_xmat[env.ids.tcp_site].reshape(3, 3) @ d.actuator_force[env.ids.imp_act[:3]]
        # actuator forces are in the reference frame; the reference has the TCP's orientation here
        assert np.linalg.norm(d.actuator_force[env.ids.imp_act[:3]]) == pytest.approx(want, rel=0.02)
        assert abs(np.linalg.norm(f_world)) == pytest.approx(want, rel=0.02)
    env.set_impedance([1000.0] * 3 + [30.0] * 3)
    env.reset(seed=0)
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.array([0.0, 0.0, 1.0]), 0.1)
    qr = np.zeros(4)
    mujoco.mju_mulQuat(qr, q, d.xquat[env.ids.gripper_body])
    d.mocap_quat[env.ids.mocap] = qr
    d.mocap_pos[env.ids.mocap] = d.site_xpos[env.ids.tcp_site]
    mujoco.mj_forward(m, d)
    assert np.linalg.norm(d.actuator_force[env.ids.imp_act[3:]]) == pytest.approx(3.0, rel=0.03)


def test_seeded_reset_is_deterministic_and_seeds_differ():
    a, b = make_env("battery"), make_env("battery")
    sa, sb = a.reset(seed=5)[0], b.reset(seed=5)[0]
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k])
    for e in (a, b):
        p = e.tcp_pose()
        e.set_action_chunk([0.0, 0.5], np.stack([p, p + [0.03, 0, -0.02, 0, 0, 0]]), [0.08, 0.02])
        for _ in range(10):
            e.step_frame()
    np.testing.assert_array_equal(a.state_dict()["qpos"], b.state_dict()["qpos"])
    c = a.reset(seed=6)[0]
    assert not np.allclose(c["robot0_eef_pos"], sa["robot0_eef_pos"])


def test_fixture_positions_shift_the_rig(env):
    holes = {}
    for label in env.positions:
        env.reset(seed=1, options={"fixture": label})
        holes[label] = env.task.fixture_pose()[:3, 3]
    assert env.positions == ("L", "C", "R")
    np.testing.assert_allclose(holes["L"] - holes["C"], [0, 0.01, 0], atol=1e-9)
    np.testing.assert_allclose(holes["R"] - holes["C"], [0, -0.01, 0], atol=1e-9)
    env.reset(seed=1, options={"fixture_offset": [0.003, -0.004, 0.0]})
    np.testing.assert_allclose(env.task.fixture_pose()[:3, 3] - holes["C"], [0.003, -0.004, 0], atol=1e-9)
    with pytest.raises(ConfigError, match="unknown fixture"):
        env.reset(options={"fixture": "X"})
    assert env.rubric == {"full": 1.0, "not_fully_inserted": 0.75, "improperly_placed": 0.5,
                          "ejected_or_dropped": 0.25, "missed_pick": 0.0}


def test_bad_actions_are_rejected_or_clamped(env):
    env.reset(seed=2)
    p = env.tcp_pose()
    assert not env.set_action_chunk([0.1], np.array([[np.nan, 0, 0, 0, 0, 0]]), [0.05])
    assert not env.set_action_chunk([0.1, 0.1], np.stack([p, p]), [0.05, 0.05])  # timestamps not increasing
    assert not env.set_action_chunk([0.1], np.array([np.r_[p[:3], np.inf, 0, 0]]), [0.05])
    _, _, _, _, info = env.step_frame()
    kinds = [e["type"] for e in info["safety_events"]]
    assert kinds.count("rejected") == 3
    far = p + [5.0, 0, 0, 0, 0, 0]  # 5 m away, outside the workspace, and a huge jump
    assert env.set_action_chunk([env.time + 0.05], far[None], [0.05])
    start = env.tcp_pose()[:3]
    _, _, _, _, info = env.step_frame()
    reasons = " ".join(e.get("reason", "") for e in info["safety_events"])
    assert "workspace" in reasons and "too fast" in reasons
    # the reference ramps at <= max_speed instead of jumping
    moved = np.linalg.norm(info["desired_pose"][:3] - start)
    assert moved <= env.cfg.max_speed * (1 / 30 + 0.011)
    assert np.all(env.desired_pose()[:3] <= np.asarray(env.cfg.workspace_high) + 1e-9)
    with pytest.raises(ConfigError):
        env.set_impedance([1000.0, -1, 0, 0, 0, 0])


def test_physics_instability_is_reported_not_continued(env):
    env.reset(seed=3)
    env.data.qvel[0] = np.nan
    obs, r, term, trunc, info = env.step_frame()
    assert term and info["error"].startswith("physics:")  # NaN, or MuJoCo's own bad-qvel reset
    t = env.time
    _, _, term2, _, _ = env.step_frame()
    assert term2 and env.time == t  # nothing is stepped after an error


def test_reflex_fault_on_excessive_contact_force(env):
    """Pressing the fingertips into the table at high stiffness trips the force reflex."""
    env.set_impedance([4000.0] * 3 + [120.0] * 3)
    env.reset(seed=4)
    p = env.tcp_pose()
    target = np.r_[p[:2], -0.02, p[3:]]  # 2 cm into the table
    env.set_action_chunk([env.time + 0.6], target[None], [0.0])
    faulted = False
    for _ in range(60):
        _, _, term, _, info = env.step_frame()
        if term:
            faulted = info["faulted"]
            break
    env.set_impedance([1000.0] * 3 + [30.0] * 3)
    assert faulted and "contact force" in info["fault_reason"]
    assert info["error"] is None


def test_handheld_device_looks_different(env):
    env.reset(seed=0, options={"device": "robot"})
    robot = env.model.geom_rgba[env.ids.geom_is_gripper].copy()
    env.reset(seed=0, options={"device": "handheld"})
    hand = env.model.geom_rgba[env.ids.geom_is_gripper].copy()
    assert np.abs(robot - hand).max() > 0.3
    env.reset(seed=0, options={"device": "robot"})


def test_place_gripper_and_settle_hold_a_hand_built_state(parked_pose):
    """On B (calibration error, 20 ms latency) the true TCP goes where asked and stays; in-flight chunks are dropped."""
    e = make_env("battery", seed=0, robot="B")
    with pytest.raises(ConfigError, match="reset"):
        e.place_gripper(parked_pose, 0.08)
    e.reset(seed=0)
    t0 = e.time
    start = e.desired_pose()
    far = start + [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]
    e.set_action_chunk([e.time + 0.1], far[None], [0.0])  # still pending: B's latency
    e.place_gripper(parked_pose, 0.06)
    info = e.settle(0.5)
    assert e.time == pytest.approx(t0 + 0.5, abs=1e-9) and info["error"] is None and not info["faulted"]
    np.testing.assert_allclose(e.tcp_pose()[:3], parked_pose[:3], atol=2e-4)
    np.testing.assert_allclose(e.desired_pose()[:3], e.true_to_believed(parked_pose)[:3], atol=1e-9)
    np.testing.assert_allclose(info["desired_pose"], e.desired_pose())
    assert e.gripper_width() == pytest.approx(0.06, abs=1e-3)
    assert e.settle(0)["outcome"] == info["outcome"] and e.time == pytest.approx(t0 + 0.5, abs=1e-9)
    with pytest.raises(ConfigError, match="pose6"):
        e.place_gripper(parked_pose[:3], 0.08)
    with pytest.raises(ConfigError, match="width"):
        e.place_gripper(parked_pose, -0.01)
    with pytest.raises(ConfigError, match="seconds"):
        e.settle(-1.0)
    e.close()
