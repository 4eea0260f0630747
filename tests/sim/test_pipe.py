"""Pipe insertion: rubric on constructed states, scripted demos, the validity physics."""

import numpy as np
import pytest

from bridge.sim import make_env, validity
from bridge.sim.demos import record_episode
from bridge.sim.tasks import pipe as PP


@pytest.fixture(scope="module")
def env():
    e = make_env("pipe", seed=0)
    yield e
    e.close()


def _prepare(env, parked_pose):
    env.reset(seed=0, options={"fixture": "C"})
    env.place_gripper(parked_pose, 0.08)
    return env.task.hole_pos(), env.data.xpos[env.task.rig_id][2]


def test_pipe_geometry_and_positions(env):
    env.reset(seed=0, options={"fixture": "L"})
    left = env.task.hole_pos()
    env.reset(seed=0, options={"fixture": "R"})
    assert np.allclose(left - env.task.hole_pos(), [0, 0.04, 0])  # +-2 cm shifts
    assert PP.CLEARANCE <= 0.0005 and env.task.N_SIDES >= 24
    assert env.rubric == {"full": 1.0, "partial": 0.75, "aligned": 0.5, "failed": 0.0}


def test_pipe_rubric_on_constructed_states(env, parked_pose):
    hole, rz = _prepare(env, parked_pose)
    assert env.evaluate().label == "failed"  # still in its holder
    # dropped into the socket, resting on the collet: partial insert
    env.task.place_object(np.r_[hole[:2], rz + PP.PLUNGER_TOP + PP.LENGTH / 2 + 1e-4])
    env.settle()
    assert env.evaluate().label == "partial"
    # 7 mm off-axis: sits on the rim, more than half over the opening but not in it
    hole, rz = _prepare(env, parked_pose)
    env.task.place_object(np.r_[hole[0] + 0.007, hole[1], hole[2] + PP.LENGTH / 2 + 1e-4])
    env.data.xfrc_applied[env.task.obj_id, 2] = 0.0
    for _ in range(3):  # hold it upright on the rim for a moment (it would topple eventually)
        env.step_frame()
    out = env.evaluate()
    assert out.label == "aligned" and out.score == 0.5
    # pushed home: the collet clicks
    hole, rz = _prepare(env, parked_pose)
    env.task.place_object(np.r_[hole[:2], rz + PP.PLUNGER_TOP + PP.LENGTH / 2 + 1e-4])
    env.data.xfrc_applied[env.task.obj_id, 2] = -25.0
    env.settle(0.4)
    env.data.xfrc_applied[env.task.obj_id, 2] = 0.0
    env.settle(0.3)
    assert env.evaluate().label == "full" and env.evaluate().success


@pytest.mark.parametrize("kind", ["handheld", "support"])
def test_pipe_scripted_demos_succeed(env, kind):
    ok = [record_episode(env, "pipe", kind, s)[2]["success"] for s in (0, 1)]
    assert all(ok)


def test_pipe_validity_physics():
    rows = validity.run("pipe", trials=1, seed=0, out_dir=None, stiffness=("teleop", "high"))
    r = {(x.trajectory, x.stiffness): x for x in rows}
    assert r["observed", "teleop"].success_rate == 0.0 and r["observed", "teleop"].score == 0.75
    assert r["desired", "teleop"].success_rate == 1.0
    assert r["observed", "high"].peak_force_n > 1.4 * r["observed", "teleop"].peak_force_n
