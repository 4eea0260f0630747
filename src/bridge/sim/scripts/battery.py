"""Scripted demonstrator for battery and pipe insertion: pick, carry, push into a sprung seat.

The person pushes past the contact surface until the part latches, then reacts (``Style.reaction``)
and releases; a support demo starts near contact and covers the contact phase only.
"""

from __future__ import annotations

import numpy as np

from bridge.sim.scripts.base import Script, Segment
from bridge.sim.tasks.battery import down_rotvec


class BatteryScript(Script):
    """Pick the battery from its tray, carry it over the compartment, push it down until it clicks."""

    def plan(self) -> list:
        st, env = self.style, self.env
        task = env.task
        yaw = self.rng.uniform(-0.2, 0.2) + st.yaw_jitter
        rot = down_rotvec(yaw)
        wp = task.waypoints

        cmd = env.view_to_command  # a goal seen in the world -> the command that reaches it
        seen = env.command_to_view  # a command -> where it is seen to put the gripper

        def above_object():
            top = wp()["object_top"]
            return cmd(np.r_[top[:2], top[2] + st.approach_height, rot])

        def grasp():
            top = wp()["object_top"]
            return cmd(np.r_[top[:2], top[2] - st.grasp_depth, rot])

        def in_hand_offset():
            """TCP minus battery bottom, as seen now (the person looks at the battery in the hand)."""
            return env.tcp_pose()[:3] - wp()["object_bottom"]

        def lift():
            w = wp()
            z = w["rim_z"] + st.transfer_height + 0.01 + in_hand_offset()[2]
            return cmd(np.r_[seen(self.cmd_pose)[:2], z, rot])

        def over_hole():
            w = wp()
            off = in_hand_offset()
            return cmd(np.r_[w["hole"][:2] + off[:2], seen(self.cmd_pose)[2], rot])

        def align():
            w = wp()
            off = in_hand_offset()
            return cmd(np.r_[w["hole"][:2] + off[:2], w["rim_z"] + 0.008 + off[2], rot])

        def enter():
            w = wp()
            off = in_hand_offset()
            return cmd(np.r_[w["hole"][:2] + off[:2], w["contact_z"] - 0.0005 + off[2], rot])

        def clear(t: float) -> Segment | None:
            """A takeover can start low beside the opening: rise above the rim before aligning.
            (None, skipped, where the battery is already above the rim or over the opening.)"""
            w = wp()
            lateral = float(np.linalg.norm(w["object_bottom"][:2] - w["hole"][:2]))
            if w["object_bottom"][2] > w["rim_z"] + 0.005 or lateral < 0.0015:
                return None
            goal = seen(self.cmd_pose)
            goal[2] = w["rim_z"] + 0.008 + in_hand_offset()[2]
            return self.move("clear", cmd(np.r_[goal[:3], rot]), speed=0.5 * st.speed, min_time=0.5)(t)

        def push(t: float) -> Segment:
            w = wp()
            start = self.cmd_pose.copy()
            seat_tcp = w["seat_z"] + in_hand_offset()[2]
            limit = max(0.0, seen(start)[2] - seat_tcp) + st.push_past
            return Segment("push", t, limit / st.push_rate, start, start.copy(), self.cmd_width, self.cmd_width,
                           push_rate=st.push_rate, push_limit=limit)

        steps = []
        if self.kind != "support":
            steps += [self.move("approach", above_object, w1=st.open_width),
                      self.move("descend", grasp, speed=0.5 * st.speed, min_time=0.5),
                      self.wait("close", 0.45, w1=0.0),
                      self.wait("settle", st.pause),
                      self.move("lift", lift, min_time=0.5),
                      self.move("transfer", over_hole, min_time=0.6)]
        else:
            self.cmd_width = 0.0
            steps.append(clear)
        steps += [self.move("align", align, speed=0.5 * st.speed, min_time=0.5),
                  self.move("enter", enter, speed=0.35 * st.speed, min_time=0.5),
                  push,
                  self.wait("hold", st.pause),
                  self.wait("release", 0.45, w1=st.open_width)]
        if self.kind != "support":  # a support demo covers the contact phase only: it ends at the release
            steps += [self.move("retreat", lambda: self.cmd_pose + np.r_[0, 0, 0.06, 0, 0, 0], min_time=0.6),
                      self.wait("end", 0.2)]
        self._latch_seen = None
        return steps

    def segment_over(self, t: float) -> bool:
        if self.seg.name == "push":
            if self.env.task.latched and self._latch_seen is None:
                self._latch_seen = t
            if self._latch_seen is not None:
                return t >= self._latch_seen + self.style.reaction
            return t >= self.seg.t1 + 0.5
        return super().segment_over(t)
