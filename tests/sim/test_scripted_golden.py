"""Scripted demonstrators on fixed seeds reproduce the episodes stored in ``golden_scripted.json``.

The fixture pins the sim's behaviour (physics, controller, calibration, reflexes, scripts): a
change to any of them changes an outcome, a frame count, a phase label or a trajectory summary
here.  Discrete values are compared exactly; float summaries with tolerances, because MuJoCo's and
numpy's vectorised kernels round differently on other CPUs (an Intel Xeon with AMX and an AVX2-only
AMD EPYC agree on every discrete value; in contact, forces and the pulley ring's state drift apart
by up to ~3e-3 N and ~5e-5 per frame).  Rotations are summarised as matrices: a rotation vector
flips sign at pi, where a gripper pointing down sits, so rounding can flip a frame's.

Regenerate the fixture only when a behaviour change is intended:

    BRIDGE_RECORD_GOLDEN=1 MUJOCO_GL=egl python -m pytest tests/sim/test_scripted_golden.py
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from bridge.data.poses import rotvec_to_mat
from bridge.sim import make_env
from bridge.sim.demos import record_episode

FIXTURE = Path(__file__).with_name("golden_scripted.json")
RECORD = os.environ.get("BRIDGE_RECORD_GOLDEN") == "1"
KINDS = ("handheld", "teleop", "support")
SEEDS = (0, 1)
# robot B: the calibration error (believed vs true frame), gain scaling and command latency
CASES = ([(task, "A", kind, s) for task in ("battery", "pipe", "pulley") for kind in KINDS for s in SEEDS]
         + [("battery", "B", "teleop", 0), ("pulley", "B", "support", 0)])
RTOL, ATOL = 1e-5, 1e-5  # floats: final poses
FORCE_RTOL = 1e-3  # peak and max contact force
PER_FRAME = {"robot0_eef_force": 1e-2}  # sums over frames: this much per frame (N), else PER_FRAME_ATOL
PER_FRAME_ATOL = 2e-4


def _runs(labels: np.ndarray) -> list[list[int]]:
    """Run-length encoding [[label, count], ...] of the per-frame phase labels."""
    out: list[list[int]] = []
    for v in labels.tolist():
        if out and out[-1][0] == v:
            out[-1][1] += 1
        else:
            out.append([int(v), 1])
    return out


def _summary(frames: dict, info: dict) -> dict:
    s = {"outcome": info["outcome"], "success": bool(info["success"]), "faulted": bool(info["faulted"]),
         "error": info["error"], "frames": int(len(frames["timestamp"])), "keys": sorted(frames),
         "phases": _runs(frames["support_label"]), "score": float(info["score"]),
         "peak_force": float(info["peak_force"]),
         "final_desired_pose": _continuous("pose", [info["desired_pose"]])[0].tolist(),
         "final_pos": frames["robot0_eef_pos"][-1].astype(float).tolist(),
         "final_rot": _continuous("robot0_eef_rot_axis_angle", frames["robot0_eef_rot_axis_angle"][-1:])[0].tolist(),
         "max_force": float(np.linalg.norm(frames["robot0_eef_force"], axis=1).max()),
         "sums": {k: _continuous(k, v).sum(0).tolist() for k, v in sorted(frames.items()) if k != "support_label"}}
    return s


def _continuous(key: str, values) -> np.ndarray:
    """Per-frame values, rotation vectors as matrices (action: [pos, rotvec, width]; pose: [pos, rotvec])."""
    v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    if key == "robot0_eef_rot_axis_angle":
        return rotvec_to_mat(v).reshape(len(v), 9)
    if key in ("action", "pose"):  # [pos, rotvec(, width)]
        return np.concatenate([v[:, :3], rotvec_to_mat(v[:, 3:6]).reshape(len(v), 9), v[:, 6:]], axis=1)
    return v


def _run_case(task: str, robot: str, kind: str, seed: int) -> dict:
    env = make_env(task, seed=0, robot=robot)
    try:
        frames, _, info = record_episode(env, task, kind, 1000 + seed)
    finally:
        env.close()
    return _summary(frames, info)


def _jump_case() -> dict:
    """A chunk with a jump, a target outside the workspace and a width out of range: the guards act."""
    env = make_env("battery", seed=0)
    try:
        env.reset(seed=3)
        p = env.desired_pose()
        far = p + np.r_[0.3, -0.2, 5.0, 0.0, 0.0, 1.0]
        env.set_action_chunk([env.time + 0.05, env.time + 0.1], np.stack([p, far]), [0.05, 0.5])
        poses, events = [], []
        for _ in range(20):
            _, _, _, _, info = env.step_frame()
            poses.append(env.tcp_pose())
            events += [[e["type"], e["reason"]] for e in info["safety_events"]]
        return {"final_tcp": env.tcp_pose().tolist(), "final_desired_pose": env.desired_pose().tolist(),
                "sum_tcp": np.sum(poses, axis=0).tolist(), "width": env.gripper_width(),
                "desired_gripper": env.desired_gripper(), "events": events}
    finally:
        env.close()


def _case_id(c) -> str:
    return "-".join(str(v) for v in c)


def _close(a, b, atol: float = ATOL) -> bool:
    return np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=RTOL, atol=atol)


@pytest.fixture(scope="module")
def golden() -> dict:
    if RECORD:
        data = {"cases": {_case_id(c): _run_case(*c) for c in CASES}, "jump": _jump_case()}
        FIXTURE.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    return json.loads(FIXTURE.read_text())


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_scripted_episode_matches_golden(golden, case):
    want = golden["cases"][_case_id(case)]
    got = _run_case(*case)
    for k in ("outcome", "success", "faulted", "error", "frames", "keys", "phases"):
        assert got[k] == want[k], f"{_case_id(case)}: {k} {got[k]!r} != golden {want[k]!r}"
    for k in ("score", "final_desired_pose", "final_pos", "final_rot"):
        assert _close(got[k], want[k]), f"{_case_id(case)}: {k} {got[k]} != golden {want[k]}"
    for k in ("peak_force", "max_force"):
        assert np.isclose(got[k], want[k], rtol=FORCE_RTOL, atol=1e-4), \
            f"{_case_id(case)}: {k} {got[k]} != golden {want[k]}"
    n = want["frames"]
    for k, v in want["sums"].items():
        assert _close(got["sums"][k], v, atol=PER_FRAME.get(k, PER_FRAME_ATOL) * n), \
            f"{_case_id(case)}: sum of {k} {got['sums'][k]} != golden {v}"


def test_guarded_jump_matches_golden(golden):
    want, got = golden["jump"], _jump_case()
    assert got["events"] == want["events"] and len(want["events"]) == 3
    for k in ("final_tcp", "final_desired_pose", "sum_tcp", "width", "desired_gripper"):
        atol = ATOL * (20 if k == "sum_tcp" else 1)
        assert _close(got[k], want[k], atol=atol), f"jump: {k} {got[k]} != golden {want[k]}"
