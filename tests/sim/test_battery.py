"""Battery task: rubric on constructed states, the spring-gap physics, scripted demos, validity."""

import mujoco
import numpy as np
import pytest

from bridge.data.replay_buffer import ReplayBuffer
from bridge.sim import make_env, validity
from bridge.sim.demos import gains_for, generate, record_episode
from bridge.sim.tasks import battery as B
from bridge.sim.tasks.battery import SPEC


@pytest.fixture(scope="module")
def env():
    e = make_env("battery", seed=0)
    yield e
    e.close()


def test_rubric_on_constructed_states(env, parked_pose):
    env.reset(seed=0, options={"fixture": "C"})
    assert env.evaluate().label == "missed_pick"  # battery untouched in its tray
    env.settle(0.3)
    assert env.evaluate().label == "missed_pick"

    # upright in the hole, resting on the (uncompressed) spring terminal
    env.reset(seed=0, options={"fixture": "C"})
    env.place_gripper(parked_pose, 0.08)
    hole = env.task.hole_pos()
    env.task.place_object(np.r_[hole[:2], env.data.xpos[env.task.rig_id][2] + B.PLUNGER_TOP + B.LENGTH / 2 + 1e-4])
    env.settle()
    assert env.evaluate().label == "not_fully_inserted" and env.evaluate().score == 0.75

    # lying across the top of the compartment
    env.reset(seed=0, options={"fixture": "C"})
    env.place_gripper(parked_pose, 0.08)
    env.task.place_object(np.r_[hole[:2], hole[2] + B.RADIUS + 1e-4], (np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0))
    env.settle()
    out = env.evaluate()
    assert out.label == "improperly_placed" and out.score == 0.5

    # pushed down onto the seat: the latch clicks and keeps it after the push stops
    env.reset(seed=0, options={"fixture": "C"})
    env.place_gripper(parked_pose, 0.08)
    env.task.place_object(np.r_[hole[:2], env.data.xpos[env.task.rig_id][2] + B.PLUNGER_TOP + B.LENGTH / 2 + 1e-4])
    env.data.xfrc_applied[env.task.obj_id, 2] = -30.0
    env.settle(0.4)
    env.data.xfrc_applied[env.task.obj_id, 2] = 0.0
    env.settle(0.5)
    out = env.evaluate()
    assert out.label == "full" and out.success and out.score == 1.0


def test_dropped_battery_scores_a_quarter(env):
    env.reset(seed=1, options={"start": "pre_insert"})
    assert env.object_grasped()
    p = env.tcp_pose()
    away = np.r_[p[0] - 0.08, p[1] + 0.08, p[2] + 0.02, p[3:]]
    env.set_action_chunk([env.time + 1.0, env.time + 1.4], np.stack([away, away]), [0.0, 0.06])
    env.settle(2.5)
    assert env.evaluate().label == "ejected_or_dropped"


def _hold_battery_target(env, K, bottom_target_above_seat):
    """From a grasp above the hole, command the TCP so the battery bottom's *target* is given."""
    env.set_impedance([K] * 3 + [30.0 * K / 1000] * 3)
    env.reset(seed=3, options={"fixture": "C", "start": "pre_insert", "jitter": False})
    bottom, _ = env.task.battery_ends()
    offset = env.tcp_pose()[2] - bottom[2]
    seat = env.data.xpos[env.task.rig_id][2] + B.SEAT_Z
    hole = env.task.hole_pos()
    tgt = env.tcp_pose()
    tgt[:2] += hole[:2] - bottom[:2]
    tgt[2] = seat + bottom_target_above_seat + offset
    env.set_action_chunk([env.time + 2.0], tgt[None], [0.0])
    env.settle(3.0)
    bottom, _ = env.task.battery_ends()
    gap = bottom[2] - (seat + bottom_target_above_seat)
    tcp_gap = float(env.tcp_pose()[2] - env.desired_pose()[2])  # Delta = x - x_d at the TCP
    force = float(np.linalg.norm(env.data.actuator_force[env.ids.imp_act[:3]]))
    env.set_impedance([1000.0] * 3 + [30.0] * 3)
    return gap, force, env.evaluate().label, tcp_gap


def test_spring_gap_matches_impedance_theory(env):
    """x_d at the seat stops short by Delta = k(T+p)/(K+k) once the preload is overcome (else T)."""
    k, T, p = B.SPRING_K, B.TRAVEL, B.PRELOAD
    gap_teleop, f_teleop, label, tcp_teleop = _hold_battery_target(env, 1000.0, 0.0)
    # K=1000: K*T = 5 N < preload k*p = 6.25 N, so the terminal does not move: the gap is the whole travel
    assert gap_teleop == pytest.approx(T, abs=0.0007)
    assert f_teleop == pytest.approx(1000.0 * tcp_teleop, rel=0.05)  # F = K Delta
    assert label == "not_fully_inserted"
    gap_high, f_high, label, tcp_high = _hold_battery_target(env, 4000.0, 0.0)
    assert gap_high == pytest.approx(k * (T + p) / (4000.0 + k), abs=0.0007)
    assert f_high == pytest.approx(4000.0 * tcp_high, rel=0.05)
    assert f_high == pytest.approx(k * (T + p - gap_high), rel=0.15)  # balances the spring
    assert f_high > 1.6 * f_teleop
    assert label == "not_fully_inserted"
    # pushing the target far enough past the seat seats it at teleop stiffness
    gap, _, label, _ = _hold_battery_target(env, 1000.0, -0.024)
    assert label == "full"


def test_support_start_lateral_widens_the_intermediate_start(env):
    """Support demos start in hand above the opening: within 3 mm by default, within start_lateral when given."""
    def offsets(**opts):
        out = []
        for seed in range(12):
            env.reset(seed=seed, options={"fixture": "C", "start": "pre_insert", **opts})
            bottom, _ = env.task.battery_ends()
            out.append(np.abs(bottom[:2] - env.task.hole_pos()[:2]).max())
        return np.array(out)

    default, wide = offsets(), offsets(start_lateral=0.010)
    assert default.max() < 0.0035 and wide.max() < 0.0105
    assert wide.max() > 0.006 and np.median(wide) > 2 * np.median(default)


def test_contact_stats_count_pushes_until_the_seat(env):
    """Two pushes that stop short of the seat (as a target near an observed trajectory does), then
    one far enough past it: three pushes, seated on the third; at the seat itself nothing moves."""
    env.set_impedance([1000.0] * 3 + [30.0] * 3)
    env.reset(seed=3, options={"fixture": "C", "start": "pre_insert", "jitter": False})
    bottom, _ = env.task.battery_ends()
    offset = env.tcp_pose()[2] - bottom[2]
    seat = env.data.xpos[env.task.rig_id][2] + B.SEAT_Z
    tgt = env.tcp_pose()
    tgt[:2] += env.task.hole_pos()[:2] - bottom[:2]
    plan = [0.0, -0.006, 0.010, -0.006, 0.010, -0.024]  # battery-bottom targets relative to the seat (m)
    times = env.time + 1.5 * (1 + np.arange(len(plan)))
    poses = np.stack([np.r_[tgt[:2], seat + z + offset, tgt[3:]] for z in plan])
    env.set_action_chunk(times[:1], poses[:1], [0.0])
    env.settle(1.6)
    c = env.contact_stats()
    # K T = 5 N < preload k p = 6.25 N: a target at the seat does not even move the terminal
    assert not c["touched"] and c["pushes"] == 0 and not c["seated"]
    env.set_action_chunk(times[1:] - 1.5, poses[1:], [0.0] * (len(plan) - 1))
    env.settle(1.5 * (len(plan) - 1) + 1.0)
    c = env.contact_stats()
    assert env.evaluate().label == "full"
    assert c["touched"] and c["seated"] and c["pushes"] == 3, c
    # first touch in the first short push (~1.5 s after the at-seat hold), the click in the third
    assert 4.5 < c["contact_to_seat_s"] < 7.5, c
    assert c["max_compression_mm"] < B.TRAVEL * 1e3 and c["travel_mm"] == pytest.approx(B.TRAVEL * 1e3)


def test_scripted_demos_write_a_valid_buffer(tmp_path):
    out = tmp_path / "hh.zarr"
    r = generate("battery", "handheld", 3, seed=0, out=out, progress=False)
    assert r.kept == 3 and r.yield_rate >= 0.75
    rb = ReplayBuffer.open(out)
    assert rb.n_episodes == 3
    assert "action" not in rb.keys and {"scene_state", "support_label", "robot0_eef_force"} <= set(rb.keys)
    metas = rb.episode_metas()
    assert all(m.source == "handheld" and m.role == "base" and m.task == "battery" for m in metas)
    for i in range(3):
        ep = rb.get_episode(i)
        dur = ep["timestamp"][-1]
        assert 7.0 < dur < 15.0
        lab = ep["support_label"]
        assert 0.05 < lab.mean() < 0.4 and lab[0] == 0 and lab[-1] == 0  # contact phase in the middle
        off = np.asarray(metas[i].extra["slam_offset"])
        assert 0.001 < np.linalg.norm(off[:3]) < 0.1  # SLAM's per-episode absolute offset
    # support: teleop of the contact phase only, from an intermediate state, desired actions recorded
    out2 = tmp_path / "sup.zarr.zip"
    r2 = generate("battery", "support", 2, seed=1, out=out2, progress=False)
    assert r2.kept == 2
    rb2 = ReplayBuffer.open(out2)
    m = rb2.episode_meta(0)
    # recorded at the contact phase's gains: compliant across the insertion axis, stiff along it
    assert m.source == "teleop" and m.role == "support" and m.stiffness == [300.0, 300.0, 2000.0, 30.0, 30.0, 30.0]
    assert m.damping == gains_for(SPEC, "support").damping
    ep = rb2.get_episode(0)
    assert ep["support_label"].mean() > 0.5
    # desired goes past the observed pose while pushing against the spring: at least the spring's
    # force over the axial stiffness, k (T + p) / K_z
    gap = ep["action"][:, 2] - ep["robot0_eef_pos"][:, 2]
    assert gap.min() < -SPEC.extra["spring_k"] * (SPEC.extra["travel"] + SPEC.extra["preload"]) / 2000.0


def test_teleop_is_slower_than_handheld(env):
    _, hh, info_h = record_episode(env, "battery", "handheld", 11)
    _, tel, info_t = record_episode(env, "battery", "teleop", 11)
    assert info_h["success"] and info_t["success"]
    assert tel["extra"]["duration_s"] > 1.8 * hh["extra"]["duration_s"]


def test_validity_physics_observed_vs_desired(tmp_path):
    rows = validity.run("battery", trials=2, seed=0, out_dir=tmp_path, plot=True, stiffness=("teleop", "high"))
    r = {(x.trajectory, x.stiffness): x for x in rows}
    # teleop stiffness: observed (handheld) replay fails the contact phase; desired (teleop) replay succeeds
    assert r["observed", "teleop"].success_rate == 0.0
    assert r["observed", "teleop"].score == 0.75  # stops short: "not fully inserted"
    assert r["desired", "teleop"].success_rate == 1.0
    # high stiffness: the observed replay presses much harder
    assert r["observed", "high"].peak_force_n > 1.5 * r["observed", "teleop"].peak_force_n
    # and the desired trajectory (which pushes past the seat) faults the reflex at high stiffness
    assert r["desired", "high"].faults >= 1
    assert (tmp_path / "validity.json").exists() and (tmp_path / "validity.png").stat().st_size > 10_000


@pytest.mark.parametrize("task", ["battery", "pipe"])
def test_scene_state_ignores_the_parts_invisible_roll(task):
    from scipy.spatial.transform import Rotation

    env = make_env(task, seed=0)
    env.reset(seed=0, options={"fixture": "C"})
    t = env.task
    pos = env.data.xpos[t.obj_id].copy()
    q0 = Rotation.from_matrix(env.data.xmat[t.obj_id].reshape(3, 3))
    states = []
    for roll in (0.0, 1.3):  # spin the part about its own symmetry axis
        q = (q0 * Rotation.from_rotvec([0.0, 0.0, roll])).as_quat()  # x y z w
        t.place_object(pos, (q[3], q[0], q[1], q[2]))
        mujoco.mj_forward(env.model, env.data)
        states.append(env.scene_state())
    np.testing.assert_allclose(states[0], states[1], atol=1e-5)
    # ...while tilting the axis is seen
    q = (q0 * Rotation.from_rotvec([0.3, 0.0, 0.0])).as_quat()
    t.place_object(pos, (q[3], q[0], q[1], q[2]))
    mujoco.mj_forward(env.model, env.data)
    assert np.abs(env.scene_state()[9:] - states[0][9:]).max() > 0.1


def test_perturbed_teleop_demos_wander_off_the_path_and_record_the_recovery(env):
    """DART-style data: outside the support phase the executed commands carry a wandering offset, so
    the observed pose leaves the recorded (the demonstrator's own) actions by millimetres, where an
    unperturbed teleop demo tracks them to a fraction of one; inside the phase nothing is added,
    and the demo still seats the battery."""
    from bridge.errors import ConfigError
    from bridge.sim.recording import Perturbation

    gaps = {}
    for perturb in (0.0, 0.003):
        frames, meta, info = record_episode(env, "battery", "teleop", 3, fixture="C", perturb=perturb)
        assert info["success"] and not info["faulted"], (perturb, info["outcome"])
        free = frames["support_label"] == 0
        gap = frames["action"][free, :2] - frames["robot0_eef_pos"][free, :2]  # lateral: no contact push there
        gaps[perturb] = float(np.abs(gap).mean())
        assert ("perturb_m" in meta["extra"]) == (perturb > 0)
    assert gaps[0.0] < 0.0005 and gaps[0.003] > 0.0015, gaps
    noise = Perturbation(0.003, np.random.default_rng(0))
    walk = np.array([noise.step(1.0) for _ in range(2000)])
    assert walk[:, 0].std() == pytest.approx(0.003, rel=0.2) and walk[:, 2].std() == pytest.approx(0.001, rel=0.2)
    assert np.abs(np.diff(walk[:, 0])).mean() < 0.003  # correlated over chunks, not white
    assert not noise.step(0.0).any()
    half = Perturbation(0.003, np.random.default_rng(1))
    full = Perturbation(0.003, np.random.default_rng(1))
    assert np.allclose(half.step(0.5), 0.5 * full.step(1.0))  # a fade scales the same walk
    with pytest.raises(ConfigError, match="only robot demos"):
        generate("battery", "handheld", 1, out="unused.zarr", perturb=0.003)


def test_perturbations_until_contact_fade_out_over_the_opening_before_the_rim(env, parked_pose):
    """``perturb_until="contact"``: the perturbation is whole away from the opening and over it down
    to PERTURB_FLOOR + PERTURB_RAMP above the rim (the approach inside the support phase, where a
    policy arrives off axis), fades linearly, and is off from PERTURB_FLOOR down (the contact as
    demonstrated); a perturbed demo recorded that way still seats the battery."""
    from bridge.sim.recording import perturbation_scale

    env.reset(seed=0, options={"fixture": "C"})
    env.place_gripper(parked_pose, 0.08)
    hole, rig_z = env.task.hole_pos(), float(env.data.xpos[env.task.rig_id][2])

    def scale_at(dx, above_rim):  # the battery's bottom dx off the axis, this far above the rim
        env.task.place_object(np.r_[hole[0] + dx, hole[1], rig_z + B.RIM_Z + above_rim + B.LENGTH / 2])
        mujoco.mj_forward(env.model, env.data)
        return env.task.perturbation_scale()

    top = B.PERTURB_FLOOR + B.PERTURB_RAMP
    assert scale_at(0.0, top + 0.005) == 1.0 and scale_at(0.006, top + 0.001) == 1.0
    assert scale_at(0.0, B.PERTURB_FLOOR + B.PERTURB_RAMP / 2) == pytest.approx(0.5, abs=0.02)
    assert scale_at(0.0, B.PERTURB_FLOOR - 0.001) == 0.0 and scale_at(0.008, 0.0) == 0.0
    assert scale_at(0.05, 0.0) == 1.0  # beside the rig, not over the opening
    info = {"phase": 1}  # the phase begins 20 mm above the rim: "phase" stops there, "contact" does not
    assert perturbation_scale(env, info, "phase") == 0.0 and perturbation_scale(env, info, "contact") == 1.0
    frames, meta, out = record_episode(env, "battery", "teleop", 3, fixture="C", perturb=0.003, perturb_until="contact")
    assert out["success"] and not out["faulted"], out["outcome"]
    assert meta["extra"]["perturb_until"] == "contact" and meta["extra"]["perturb_m"] == 0.003
    gap = np.linalg.norm(frames["action"][:, :2] - frames["robot0_eef_pos"][:, :2], axis=1)
    settled = np.flatnonzero(frames["support_label"] == 1)[10:]  # from 1 s into the support phase
    assert gap[settled].max() > 0.002  # recoveries over the opening, which "phase" never shows
    frames, _, out = record_episode(env, "battery", "teleop", 3, fixture="C", perturb=0.003)
    gap = np.linalg.norm(frames["action"][:, :2] - frames["robot0_eef_pos"][:, :2], axis=1)
    settled = np.flatnonzero(frames["support_label"] == 1)[10:]  # 1 s into the phase: the offset is gone
    assert out["success"] and gap[settled].max() < 0.001
