"""Scripted demonstrator for pulley routing: hook the O-ring's free end, stretch it over pulley B.

The plan, with goals computed from what the person sees when each move starts: open above the
parked ring's free span, descend, close (the inner pad is now inside the loop: the ring hangs on it
like on a finger), lift off the pins, carry the ring end over pulley B (loaded: the two strands
pull back towards pulley A), lower it beyond B's far flange to groove height, open a little and
lift out of the loop so the ring snaps into B's groove, retreat.

``handheld``: a rigid hand; the person puts the ring end where it should go (only the achieved pose
is recorded).  ``teleop`` / ``support``: the operator watches the robot, sees it lag behind while the
ring pulls back, and keeps moving the command further (an integral correction of the observed
error) until the ring end is where it should be - so the commanded path runs past the target by
about the tension over the stiffness.  The correction is a smooth function of the observed state.

On a robot with a calibration error (robot B) the person plans in the world the wrist camera shows
and commands each goal through ``env.view_to_command``, as in :mod:`bridge.sim.scripts.base`; the lag
they correct is the seen one (the command's seen position minus the real gripper).  On a
calibrated robot (A) both maps are the identity and the episodes are unchanged.
"""

from __future__ import annotations

import numpy as np

from bridge.sim.scripts.base import Script, Segment, Style
from bridge.sim.tasks.battery import down_rotvec


def sample_pulley_style(kind: str, rng: np.random.Generator) -> Style:
    if kind == "handheld":
        return Style(speed=rng.uniform(0.08, 0.12), approach_height=rng.uniform(0.025, 0.04),
                     transfer_height=rng.uniform(0.013, 0.018), grasp_depth=rng.uniform(-0.0045, -0.0035),
                     grip_force=rng.uniform(30.0, 40.0), open_width=rng.uniform(0.028, 0.032),
                     pause=rng.uniform(0.15, 0.3), push_rate=0.0, push_past=rng.uniform(0.027, 0.031),
                     reaction=rng.uniform(0.1, 0.2), yaw_jitter=rng.uniform(-0.08, 0.08))
    return Style(speed=rng.uniform(0.04, 0.05), approach_height=rng.uniform(0.03, 0.035),
                 transfer_height=rng.uniform(0.014, 0.016), grasp_depth=rng.uniform(-0.0042, -0.0038),
                 grip_force=0.0, open_width=rng.uniform(0.029, 0.031), pause=rng.uniform(0.35, 0.5),
                 push_rate=0.0, push_past=rng.uniform(0.029, 0.031), reaction=rng.uniform(0.25, 0.35),
                 yaw_jitter=rng.uniform(-0.03, 0.03))


class PulleyScript(Script):
    """``push_past`` is how far beyond B's axis the person wants the ring end before lowering it."""

    CORRECTED = ("carry", "lower", "hold")  # moves in which a teleoperator corrects the lag
    GAIN = 4.0  # 1/s: how fast the operator's correction builds up
    MAX_CORRECTION = 0.06  # m

    def __init__(self, env, rng: np.random.Generator, kind: str, style: Style | None = None):
        self.bias = np.zeros(3)
        self._last_t = None
        super().__init__(env, rng, kind, style or sample_pulley_style(kind, rng))

    def plan(self) -> list:
        st, env = self.style, self.env
        wp = env.task.waypoints
        rot = down_rotvec(st.yaw_jitter)
        lateral = self.rng.uniform(-0.002, 0.002)
        self.twist_angle = self.rng.uniform(1.2, 1.4) if self.kind == "handheld" else self.rng.uniform(1.25, 1.35)

        cmd = env.view_to_command  # a goal seen in the world -> the command that reaches it
        seen = env.command_to_view  # a command -> where it is seen to put the gripper

        def above_span():
            g = wp()["grasp"]
            return cmd(np.r_[g[0], g[1] + lateral, wp()["groove_z"] + st.approach_height, rot])

        def grasp():
            g = wp()["grasp"]
            return cmd(np.r_[g[0], g[1] + lateral, wp()["groove_z"] + st.grasp_depth, rot])

        def lift():
            return cmd(np.r_[seen(self.cmd_pose)[:2], wp()["pin_top"] + st.transfer_height, rot])

        def over_b():
            w = wp()
            return cmd(np.r_[w["b_center"][0] + st.push_past, w["b_center"][1], w["b_top"] + st.transfer_height, rot])

        def lower():
            w = wp()
            return cmd(np.r_[w["b_center"][0] + st.push_past, w["b_center"][1], w["groove_z"] + st.grasp_depth, rot])

        def twist():
            # turn the wrist: the inner pad's face swings round and the ring slides off its edge
            turned = down_rotvec(st.yaw_jitter + self.twist_angle)
            return cmd(np.r_[seen(self.cmd_pose)[:3] + [0.0, 0.0, 0.002], turned])

        def out_of_loop():
            return np.r_[self.cmd_pose[:3] + [0.0, 0.0, 0.05], self.cmd_pose[3:6]]

        steps = []
        if self.kind != "support":
            steps += [self.move("approach", above_span, w1=st.open_width),
                      self.move("descend", grasp, speed=0.5 * st.speed, min_time=0.5),
                      self.wait("close", 0.45, w1=0.0),
                      self.wait("settle", st.pause),
                      self.move("lift", lift, speed=0.5 * st.speed, min_time=0.5)]
        else:
            self.cmd_width = 0.0
        steps += [self.move("carry", over_b, min_time=0.8),
                  self.move("lower", lower, speed=0.4 * st.speed, min_time=0.6),
                  self.wait("hold", st.pause),
                  self.wait("open", 0.4, w1=0.02),
                  self.move("twist", twist, min_time=0.7),
                  self.move("release", out_of_loop, min_time=0.6),
                  self.wait("end", 0.3)]
        return steps

    def chunk(self, t: float):
        """As Script.chunk, plus the teleoperator's correction of the lag in the loaded moves."""
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        if self.seg is None or self.segment_over(t):
            self._start_next(t)
        if self.seg is None:
            return None
        corrected = self.kind != "handheld" and self.seg.name in self.CORRECTED
        times = t + np.arange(0.0, self.lookahead + 1e-9, 0.01)
        poses, widths = self.seg.at(times)
        if corrected:
            # where it should be minus where it is, both as seen (the camera shows the real gripper)
            err = self.env.command_to_view(poses[0])[:3] - self.env.tcp_pose()[:3]
            self.bias = np.clip(self.bias + self.GAIN * err * dt, -self.MAX_CORRECTION, self.MAX_CORRECTION)
            poses = poses.copy()
            poses[:, :3] += self.bias
        self.cmd_pose, self.cmd_width = poses[0], float(widths[0])
        return times, poses, widths

    def move(self, name, goal, w1=None, speed=None, min_time=0.3):
        build = super().move(name, goal, w1=w1, speed=speed, min_time=min_time)

        def unbiased(t: float) -> Segment:
            # segments are planned on the nominal path; the running correction is added on top
            seg = build(t)
            if self.kind != "handheld" and name in self.CORRECTED:
                seg.start = seg.start.copy()
                seg.start[:3] -= self.bias
            return seg
        return unbiased

    def wait(self, name, duration, w1=None):
        build = super().wait(name, duration, w1=w1)

        def unbiased(t: float) -> Segment:
            seg = build(t)
            if self.kind != "handheld" and name in self.CORRECTED:
                seg.start, seg.goal = seg.start.copy(), seg.goal.copy()
                seg.start[:3] -= self.bias
                seg.goal[:3] -= self.bias
            return seg
        return unbiased
