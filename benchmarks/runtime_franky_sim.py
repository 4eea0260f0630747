"""The Franka path without a Franka: FrankyBackend + run_episode against franky-sim on loopback.

    pip install "franky-control>=2" franky-sim      # not part of CI (franky-sim pulls in pinocchio)
    python benchmarks/runtime_franky_sim.py [--duration 3]

franky-sim serves libfranka's network protocol from a MuJoCo FR3 on 127.0.0.1, so this runs the
exact code a real arm would (franky's 1 kHz Cartesian impedance tracker fed by our 100 Hz stream in
wall-clock time).  The scripted policy moves 3 cm in x and -5 cm in z; printed per gain profile:
frame period (mean / max), desired-observed gap and final error.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3.0)
    args = ap.parse_args()

    from franky_sim import SimulationServer
    from franky_sim.mujoco_simulator import MujocoSimulator

    from bridge.control.gains import profile
    from bridge.control.safety import SafetyConfig
    from bridge.runtime.backends import FrankyBackend
    from bridge.runtime.loop import LoopConfig, load_log, run_episode
    from bridge.runtime.scripted_policy import ScriptedPolicy

    rows = []
    for name in ("low", "teleop", "high"):
        with MujocoSimulator(enable_visualization=False) as sim:
            robot = sim.add_robot()
            with SimulationServer(sim) as server:
                server.run_async()
                b = FrankyBackend(robot.hostname, use_gripper=True, realtime=False, gains=profile(name))
                try:
                    s0 = b.get_state()
                    goal = s0.pose.copy()
                    goal[0] += 0.03
                    goal[2] -= 0.05
                    g = profile(name)
                    policy = ScriptedPolicy(goal=goal, speed=0.05, gripper=0.04, gains={"base": g, "support": g})
                    limits = SafetyConfig(workspace_low=[0.0, -0.6, 0.05], workspace_high=[0.9, 0.6, 1.0],
                                          gripper_max=0.08)
                    cfg = LoopConfig(max_duration_s=args.duration, async_inference=True, safety=limits)
                    w0 = time.perf_counter()
                    with tempfile.TemporaryDirectory() as tmp:
                        s = run_episode(policy, b, cfg, log_path=f"{tmp}/log.npz")
                        log = load_log(f"{tmp}/log.npz")
                    wall = time.perf_counter() - w0
                    end = b.get_state()
                    period = np.diff(log["t"])
                    gap = np.linalg.norm(log["desired_pose"][:, :3] - log["observed_pose"][:, :3], axis=1)
                    rows.append((name, g.stiffness[0], s.frames, wall, period.mean() * 1000, period.max() * 1000,
                                 gap.max() * 1000, float(np.linalg.norm(end.pose[:3] - goal[:3]) * 1000)))
                finally:
                    b.close()
    print(f"FrankyBackend on franky-sim (FR3, loopback), {args.duration:.1f} s episodes")
    print(f"{'profile':<8}{'K (N/m)':>9}{'frames':>8}{'wall (s)':>10}{'frame ms mean/max':>19}"
          f"{'max gap (mm)':>14}{'final error (mm)':>18}")
    for name, k, n, wall, pm, px, gap, err in rows:
        print(f"{name:<8}{k:>9.0f}{n:>8d}{wall:>10.2f}{pm:>11.1f} / {px:<5.1f}{gap:>14.2f}{err:>18.2f}")


if __name__ == "__main__":
    main()
