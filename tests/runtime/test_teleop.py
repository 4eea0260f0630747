import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bridge.cli import main
from bridge.control.gains import profile
from bridge.control.safety import SafetyConfig, SafetyLayer
from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.schema import EpisodeMeta
from bridge.data.validate import validate
from bridge.runtime.backends import KinematicBackend
from bridge.runtime.teleop import (
    DeviceSample,
    ScriptedDevice,
    TeleopConfig,
    TeleopMapper,
    record_episode,
    record_to_buffer,
)

ROBOT = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0])
DEV0 = np.array([1.0, 2.0, 0.5, 0.0, 0.0, 0.3])  # the device lives in its own (SLAM) frame


def dev(t, dx=0.0, dz=0.0, rz=0.0, grip=0.08, engaged=True):
    p = DEV0.copy()
    p[0] += dx
    p[2] += dz
    p[3:] = (Rotation.from_rotvec([0, 0, rz]) * Rotation.from_rotvec(DEV0[3:])).as_rotvec()
    return DeviceSample(t, p, grip, engaged)


def test_relative_motion_maps_device_displacement_to_the_robot():
    m = TeleopMapper()
    m.reset(ROBOT, 0.05)
    m.update(dev(0.0))  # engage: the target stays put
    assert np.allclose(m.target, ROBOT)
    tgt, g = m.update(dev(0.1, dx=0.02, dz=-0.01, rz=0.1, grip=0.07))
    assert np.allclose(tgt[:3], ROBOT[:3] + [0.02, 0.0, -0.01])
    rel = Rotation.from_rotvec(tgt[3:]) * Rotation.from_rotvec(ROBOT[3:]).inv()
    assert np.allclose(rel.as_rotvec(), [0, 0, 0.1], atol=1e-9)
    assert g == pytest.approx(0.05 - 0.01)  # relative gripper motion too


def test_clutch_engage_and_disengage_without_jumps():
    m = TeleopMapper()
    m.reset(ROBOT, 0.05)
    trace = []
    # engaged: move +3 cm; released: device goes back -5 cm (robot must not follow); re-engaged: +2 cm
    script = [(0.0, 0.0, True), (0.5, 0.03, True), (0.6, 0.03, False), (1.0, -0.02, False), (1.1, -0.02, True),
              (1.5, 0.0, True)]
    dev_script = ScriptedDevice([s[0] for s in script], [dev(0, dx=s[1]).pose for s in script],
                                [0.08] * len(script), [s[2] for s in script])
    for t in np.arange(0.0, 1.5 + 1e-9, 1 / 30):
        s = dev_script.read(t)
        tgt, _ = m.update(s)
        trace.append((t, s.pose[0], s.engaged, tgt[0]))
    trace = np.array(trace)
    steps = np.abs(np.diff(trace[:, 3]))
    dev_steps = np.abs(np.diff(trace[:, 1]))
    assert steps.max() <= dev_steps.max() + 1e-12  # never faster than the hand
    released = trace[:, 2] == 0
    assert np.ptp(trace[released, 3]) < 1e-12  # frozen while released, although the device moved 5 cm
    assert trace[-1, 3] == pytest.approx(ROBOT[0] + 0.03 + 0.02, abs=1e-9)


def test_scaling_and_safety_clamp_with_events():
    safety = SafetyLayer(SafetyConfig(workspace_low=[0.0, -0.5, 0.28], workspace_high=[1.0, 0.5, 1.0]))
    m = TeleopMapper(TeleopConfig(translation_scale=0.5), safety=safety)
    m.reset(ROBOT, 0.05)
    m.update(dev(0.0))
    tgt, _ = m.update(dev(0.1, dx=0.04))
    assert tgt[0] == pytest.approx(ROBOT[0] + 0.02)
    tgt, _ = m.update(dev(0.2, dx=0.04, dz=-0.1))  # would go 5 cm below the floor at scale 0.5
    assert tgt[2] == pytest.approx(0.28)
    assert [e.kind for e in safety.events] == ["workspace_clamp"]


def test_device_to_robot_rotation():
    m = TeleopMapper(TeleopConfig(device_to_robot=[0, 0, np.pi / 2]))  # device x = robot y
    m.reset(ROBOT, 0.05)
    m.update(dev(0.0))
    tgt, _ = m.update(dev(0.1, dx=0.01))
    assert np.allclose(tgt[:3], ROBOT[:3] + [0.0, 0.01, 0.0], atol=1e-12)


def test_record_episode_writes_a_valid_teleop_dataset(tmp_path):
    backend = KinematicBackend(ROBOT)
    device = ScriptedDevice.demo_pattern(duration=2.0)
    ep = record_episode(backend, device, 2.0, gains=profile("teleop"))
    assert len(ep["timestamp"]) == 60 and ep["action"].shape == (60, 7)
    # desired targets lead the observed pose (the gap a teleop demo records)
    assert np.abs(ep["action"][:, :3] - ep["robot0_eef_pos"]).max() > 1e-4
    out = tmp_path / "teleop.zarr"
    meta = EpisodeMeta(source="teleop", role="support", task="battery", stiffness=profile("teleop").stiffness, fps=30)
    assert record_to_buffer(out, [ep, ep], [meta, meta]) == 2
    assert validate(out) == []
    rb = ReplayBuffer.open(out)
    assert rb.episode_meta(1).role == "support" and rb.episode_meta(1).source == "teleop"
    assert np.allclose(rb.get_episode(0)["action"], ep["action"])


def test_bridge_record_cli_sim(tmp_path):
    pytest.importorskip("bridge.sim")
    out = tmp_path / "rec.zarr"
    assert main(["record", "--backend", "sim", "--task", "battery", "--out", str(out), "--duration", "4"]) == 0
    assert validate(out) == []
    rb = ReplayBuffer.open(out)
    ep = rb.get_episode(0)
    assert rb.n_episodes == 1 and len(ep["timestamp"]) == 120
    assert {"action", "scene_state", "support_label", "robot0_eef_force"} <= set(rb.keys)
    meta = rb.episode_meta(0)
    assert (meta.source, meta.role, meta.task) == ("teleop", "support", "battery")
    assert np.allclose(meta.stiffness, profile("teleop").stiffness)
    # the operator moved the robot: the observed pose changed and tracked the desired one
    assert np.linalg.norm(ep["robot0_eef_pos"][-1] - ep["robot0_eef_pos"][0]) > 0.02
    assert np.abs(ep["action"][:, :3] - ep["robot0_eef_pos"]).max() < 0.05


@pytest.mark.slow
def test_teleoperating_the_sim_through_mapper_safety_and_interpolator_completes_the_task():
    """The sim's scripted operator holds the device; everything between it and the arm is ours."""
    sim = pytest.importorskip("bridge.sim")
    from bridge.runtime.backends import SimBackend
    from bridge.runtime.teleop import SimOperator

    backend = SimBackend(sim.make_env("battery", seed=1), reset_seed=1)
    ep = record_episode(backend, SimOperator(backend.env, seed=1), 40.0, gains=profile("teleop"),
                        safety=backend.default_safety())
    out = backend.outcome()
    assert out["success"] and not out["faulted"], out
    lab = ep["support_label"]
    assert 0 < lab.mean() < 1  # both phases happened
    # in the contact phase the desired target leads the observed pose (the gap teleop data carries)
    gap = np.linalg.norm(ep["action"][:, :3] - ep["robot0_eef_pos"], axis=1)
    assert gap[lab == 1].max() > 3 * np.median(gap[lab == 0])
