"""Robot B of the cross-robot study: calibration error, scaled gains and latency show in the physics."""

import gymnasium
import numpy as np
import pytest

from bridge.control.gains import profile
from bridge.data import poses as P
from bridge.data.replay_buffer import ReplayBuffer
from bridge.errors import ConfigError
from bridge.sim import make_env
from bridge.sim.config import ROBOTS, SimConfig, robot_config
from bridge.sim.demos import gains_for, generate, record_episode
from bridge.sim.fastrot import pose6_to_mat
from bridge.sim.recording import record_replay, record_scripted

DOWN = np.array([np.pi, 0.0, 0.0])
FREE = np.r_[-0.25, 0.20, 0.12, DOWN]  # free space, away from the rig and the pipe holder


def _rot_angle(Ra, Rb):
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def _go(env, pose6, width=0.0, seconds=1.2):
    """Command ``pose6`` (believed frame) over 0.4 s and let it settle."""
    env.set_action_chunk([env.time + 0.4], np.asarray(pose6)[None], [width])
    info = None
    for _ in range(int(seconds * env.fps)):
        _, _, term, _, info = env.step_frame()
        assert not term, info
    return info


def _script_some(env, seed):
    """A fixed open-loop sequence: free-space moves and a press on the table."""
    obs, _ = env.reset(seed=seed)
    p = np.r_[obs["robot0_eef_pos"], obs["robot0_eef_rot_axis_angle"]].astype(np.float64)
    targets = [p + [0.03, -0.02, -0.05, 0, 0, 0.1], p + [0.0, 0.01, -0.16, 0, 0, -0.05]]
    out = []
    for k, tgt in enumerate(targets):
        env.set_action_chunk([env.time + 0.3, env.time + 0.6], np.stack([tgt, tgt]), [0.02 * k, 0.02 * k])
        for _ in range(20):
            out.append(env.step_frame()[0])
    return out


def test_robot_a_is_the_default_robot():
    """Robot A (named, or by default) gives bit-identical observations for the same seed and actions."""
    assert robot_config("A") == SimConfig()
    runs = []
    for kw in ({}, {"robot": "A"}, {"config": SimConfig()}):
        env = make_env("pipe", seed=0, **kw)
        assert env.robot == "A" and env.cfg.calibrated
        runs.append(_script_some(env, seed=11))
        env.close()
    for other in runs[1:]:
        for oa, ob in zip(runs[0], other):
            for k in oa:
                np.testing.assert_array_equal(oa[k], ob[k])


def test_calibration_error_splits_believed_and_true_tcp():
    """Commanding P on B puts the real TCP at P E while the robot reports P; the camera sees from P E."""
    e = robot_config("B")
    E = pose6_to_mat(np.r_[e.tcp_offset, e.tcp_rot_offset])
    assert 0.003 < np.linalg.norm(e.tcp_offset) < 0.006 and 0 < np.linalg.norm(e.tcp_rot_offset) < np.deg2rad(1)
    for robot in ("A", "B"):
        env = make_env("pipe", seed=0, robot=robot)
        env.reset(seed=1)
        cmd = FREE + [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        _go(env, cmd)
        d = env.data
        true = np.eye(4)
        true[:3, :3], true[:3, 3] = d.site_xmat[env.ids.tcp_site].reshape(3, 3), d.site_xpos[env.ids.tcp_site]
        want = pose6_to_mat(cmd) @ (E if robot == "B" else np.eye(4))
        np.testing.assert_allclose(true[:3, 3], want[:3, 3], atol=2e-4)  # static gap: gravcomp, ~0
        assert _rot_angle(true[:3, :3], want[:3, :3]) < 1e-3
        obs = env.observation()
        rep = pose6_to_mat(np.r_[obs["robot0_eef_pos"], obs["robot0_eef_rot_axis_angle"]])
        np.testing.assert_allclose(rep[:3, 3], cmd[:3], atol=2e-4)  # the report matches the command
        assert _rot_angle(rep[:3, :3], pose6_to_mat(cmd)[:3, :3]) < 1e-3
        np.testing.assert_allclose(env.desired_pose()[:3], cmd[:3], atol=1e-9)
        gap = np.linalg.norm(true[:3, 3] - cmd[:3])
        if robot == "B":
            assert gap == pytest.approx(np.linalg.norm(e.tcp_offset), abs=2e-4)
        else:
            assert gap < 2e-4
        # the wrist camera's view (scene_state) is relative to the real TCP
        rel = P.invert(true) @ env.task.fixture_pose()
        np.testing.assert_allclose(obs["scene_state"][:3], rel[:3, 3], atol=1e-5)
        env.close()


def test_stiffness_and_damping_scales_act_on_the_physics():
    """Same true press depth into the table: B's contact force is 0.7x A's; F / gap is the realised K."""
    forces = {}
    for robot in ("A", "B"):
        env = make_env("pipe", seed=0, robot=robot)
        env.set_impedance([1000.0] * 3 + [30.0] * 3)
        env.reset(seed=2, options={"gripper_pose": FREE})
        _go(env, env.true_to_believed(np.r_[FREE[:2], 0.03, DOWN]))  # pads 7 mm below the TCP: 23 mm clear
        d = env.data
        # a gravity-free push: the true reference 8 mm below where the pads touch the table
        info = _go(env, env.true_to_believed(np.r_[FREE[:2], -0.001, DOWN]), seconds=1.0)
        gap = float(d.site_xpos[env.ids.tcp_site][2] - d.mocap_pos[env.ids.mocap][2])
        forces[robot] = info["contact_force"]
        assert gap == pytest.approx(0.008, abs=4e-4)  # the TCP stopped on the table
        k_eff = 1000.0 * ROBOTS[robot]["stiffness_scale"]
        assert info["contact_force"] == pytest.approx(k_eff * gap, rel=0.04)
        assert info["faulted"] is False
        # damping: the controller's force on a TCP moving at 0.1 m/s through its reference
        _go(env, env.true_to_believed(FREE), width=0.0)
        d.qvel[env.ids.g_vadr:env.ids.g_vadr + 6] = [0.1, 0, 0, 0, 0, 0]
        d.mocap_pos[env.ids.mocap] = d.site_xpos[env.ids.tcp_site]
        d.ctrl[env.ids.imp_act] = 0.0
        import mujoco

        mujoco.mj_forward(env.model, d)
        drag = np.linalg.norm(d.actuator_force[env.ids.imp_act[:3]])
        want = 0.1 * 2.0 * np.sqrt(1000.0) * ROBOTS[robot]["damping_scale"]
        assert drag == pytest.approx(want, rel=0.02)
        assert env.gains.stiffness[0] == 1000.0  # what was commanded is kept as commanded
        env.close()
    assert forces["B"] / forces["A"] == pytest.approx(ROBOTS["B"]["stiffness_scale"], rel=0.05)


def test_command_latency_delays_the_reference():
    lag = 0.02
    traj = {}
    for name, cfg in (("A", SimConfig()), ("lag", SimConfig(command_latency=lag))):
        env = make_env("pipe", seed=0, config=cfg)
        env.reset(seed=3, options={"gripper_pose": FREE})
        t0 = env.time
        env.set_action_chunk([t0, t0 + 0.3], np.stack([FREE, FREE + [0.015, 0, 0, 0, 0, 0]]), [0.0, 0.0])
        xs = []
        for _ in range(8):
            env.step_frame()
            xs.append(env.desired_pose()[0] - FREE[0])
        traj[name] = np.array(xs)
        env.close()
    # a 5 cm/s ramp arriving 20 ms late is 1 mm behind
    np.testing.assert_allclose(traj["A"] - traj["lag"], 0.05 * lag, atol=1.5e-4)


def test_scripted_demos_succeed_on_b_and_a_commands_do_not(tmp_path):
    """The operator who watches the camera still inserts on B; A's exact support commands only align."""
    r = generate("pipe", "support", 2, seed=5, out=tmp_path / "b.zarr", progress=False, robot="B")
    assert r.kept == 2 and r.attempts == 2 and r.robot == "B"
    rb = ReplayBuffer.open(tmp_path / "b.zarr")
    assert rb.episode_meta(0).extra["robot"] == "B"
    env_a, env_b = make_env("pipe", seed=0), make_env("pipe", seed=0, robot="B")
    _, _, info = record_episode(env_b, "pipe", "teleop", 21)
    assert info["success"] and not info["faulted"]
    # A's support demo at the isotropic teleop profile, replayed on A and on B at that profile: its
    # exact commands only align on B (at the task's support gains, compliant across the insertion
    # axis, the chamfer can take up part of B's offset)
    env_a.set_gains(profile("teleop"))
    env_a.reset(seed=7, options={"device": "robot", "start": "pre_insert"})
    frames, info, _ = record_scripted(env_a, np.random.default_rng(7), "support")
    assert info["success"]
    a = frames["action"]
    for env, want in ((env_a, True), (env_b, False)):
        env.set_gains(profile("teleop"))
        env.reset(seed=7, options={"device": "robot", "start": "pre_insert"})
        _, out = record_replay(env, frames["timestamp"], a[:, :6], a[:, 6])
        assert out["success"] is want, out["outcome"]
    assert out["outcome"] in ("aligned", "partial")
    env_a.close()
    env_b.close()


def test_handheld_demos_do_not_depend_on_the_robot():
    """A person's hand has no robot kinematics or controller: same episode on A and B."""
    fa, _, _ = record_episode(make_env("pipe", seed=0), "pipe", "handheld", 9)
    fb, mb, _ = record_episode(make_env("pipe", seed=0, robot="B"), "pipe", "handheld", 9)
    assert mb["extra"]["robot"] == "B"
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k])


def test_unknown_robot_and_bad_settings_are_config_errors():
    with pytest.raises(ConfigError, match=r"robot='C'.*\['A', 'B'\]"):
        make_env("pipe", robot="C")
    with pytest.raises(ConfigError, match="robot='C'"):
        robot_config("C")
    with pytest.raises(ConfigError, match="stiffness_scale"):
        SimConfig(stiffness_scale=0.0)
    with pytest.raises(ConfigError, match="tcp_offset"):
        SimConfig(tcp_offset=(0.001, 0.0))
    with pytest.raises(ConfigError, match="command_latency"):
        SimConfig(command_latency=-0.01)
    e = gymnasium.make("bridge/PipeInsertion-v0", robot="B")
    assert e.unwrapped.robot == "B" and e.unwrapped.cfg.stiffness_scale == ROBOTS["B"]["stiffness_scale"]
    e.close()


# Robot A, pulley support demo, episode seed 0, recorded before the pulley operator learned robot B's
# frame (A's frame maps are the identity): frame count and the TCP part of the first commands.
A_PULLEY_SUPPORT_SEED0 = {"frames": 346, 0: (0.0941430, -0.0111617, 0.0586104), 15: (0.1043466, -0.0113375, 0.0606873),
                          30: (0.1254864, -0.0114535, 0.0605979), "width": 0.000811918}


def test_pulley_demos_succeed_on_b_and_robot_a_is_unchanged(tmp_path):
    """Support and teleop pulley demos route the ring on B; A's support episode is the one it was."""
    r = generate("pulley", "support", 2, seed=0, out=tmp_path / "b.zarr", progress=False, robot="B")
    assert r.kept == 2 and r.attempts == 2 and r.robot == "B"  # episode 0 failed before (plan ignored the frame)
    m = ReplayBuffer.open(tmp_path / "b.zarr").episode_meta(0)
    assert m.extra["robot"] == "B" and m.role == "support"
    env_b = make_env("pulley", seed=0, robot="B")
    _, _, info = record_episode(env_b, "pulley", "teleop", 2)
    assert info["success"] and not info["faulted"] and info["error"] is None
    env_b.close()
    env_a = make_env("pulley", seed=0)
    frames, _, info = record_episode(env_a, "pulley", "support", 0)
    env_a.close()
    want = A_PULLEY_SUPPORT_SEED0
    assert info["outcome"] == "routed" and len(frames["timestamp"]) == want["frames"]
    for i in (0, 15, 30):
        np.testing.assert_allclose(frames["action"][i, :3], want[i], atol=2e-6)
    assert frames["action"][0, 6] == pytest.approx(want["width"], abs=1e-8)


def _tcp_when_closing(robot: str, seed: int = 2) -> np.ndarray:
    """True TCP position when the scripted pulley teleoperator starts closing on the ring's span."""
    from bridge.sim.recording import CHUNK_EVERY
    from bridge.sim.scripts import make_script

    env = make_env("pulley", seed=0, robot=robot)
    g = gains_for(env.task.spec, "teleop")
    env.set_gains(g)
    env.reset(seed=seed, options={"device": "robot"})
    script = make_script(env, np.random.default_rng(seed), "teleop")
    k = 0
    while script.seg is None or script.seg.name != "close":
        if k % CHUNK_EVERY == 0:
            env.set_action_chunk(*script.chunk(env.time))
        k += 1
        assert not env.step_frame()[2] and env.time < 10.0
    pos = env.tcp_pose()[:3]
    env.close()
    return pos


def test_pulley_operator_grasps_where_it_sees_on_b():
    """Same episode on A and B: the real gripper closes on the same spot (commanding the seen goal
    directly, as before, put B's gripper 3.7 mm off: its calibration error)."""
    gap = np.linalg.norm(_tcp_when_closing("B") - _tcp_when_closing("A"))
    assert gap < 0.001, gap
