"""Which expert is active: hard switch on the router gate with time-based debounce.

The appendix activates the support expert only when G(z_t) > eta (0.5) for a continuous 0.25 s, so
a transient spike cannot switch.  Leaving support is configurable: the same debounce on
gate <= eta_exit, or hysteresis (leave as soon as gate < eta_exit < eta).  Times are observation
timestamps in seconds (not step counts), so the rule does not depend on the control rate.

Optional smooth transitions (off by default, the paper switches hard): a linear gain ramp over
``ramp_s`` and an action blend over ``blend_s`` after each switch.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from bridge.control.gains import Gains
from bridge.data import poses
from bridge.policy.config import SwitchingConfig

_EPS = 1e-9  # timestamps are floats: 0.25 s measured as 0.2499999 still counts


class Switcher:
    """Debounce/hysteresis state machine; ``update(gate, t) -> "base" | "support"``."""

    def __init__(self, cfg: SwitchingConfig):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.active = "base"
        self.previous = "base"
        self.switch_time: float | None = None   # time of the last switch
        self._pending_since: float | None = None  # start of the current run towards a switch
        self.last_t: float | None = None
        self.switched = False                    # did the last update switch?

    def mask(self, gate) -> np.ndarray:
        """Per-step mask m_{t+j} = 1[g_{t+j} > eta] (for analysis and per-step mixing)."""
        return np.asarray(gate) > self.cfg.eta

    def update(self, gate: float, t: float) -> str:
        cfg = self.cfg
        gate = float(gate)
        if self.last_t is not None and t < self.last_t - _EPS:
            self.reset()  # time went backwards: a new episode
        self.last_t = t
        self.switched = False
        if cfg.pin is not None:  # one expert throughout: switched to at the first call
            if self.active != cfg.pin:
                self._switch(cfg.pin, t)
            return self.active
        if self.active == "base":
            if gate > cfg.eta:
                if self._pending_since is None:
                    self._pending_since = t
                if t - self._pending_since >= cfg.debounce_s - _EPS:
                    self._switch("support", t)
            else:
                self._pending_since = None
        else:
            eta_exit = cfg.exit_threshold()
            if cfg.exit_rule == "hysteresis":
                if gate < eta_exit:
                    self._switch("base", t)
            elif gate <= eta_exit:
                if self._pending_since is None:
                    self._pending_since = t
                if t - self._pending_since >= cfg.exit_duration() - _EPS:
                    self._switch("base", t)
            else:
                self._pending_since = None
        return self.active

    def decision_time(self) -> float | None:
        """When the run towards a switch would complete its debounce (None: no switch pending, or a
        rule that switches at once)."""
        if self._pending_since is None or self.cfg.pin is not None:
            return None
        if self.active == "base":
            return self._pending_since + self.cfg.debounce_s
        return self._pending_since + self.cfg.exit_duration()

    def _switch(self, to: str, t: float) -> None:
        self.previous, self.active = self.active, to
        self.switch_time = t
        self._pending_since = None
        self.switched = True

    # ------------------------------------------------------------- smooth options
    def ramp_weight(self, t: float) -> float:
        """Weight of the active expert's gains at time t: 1 (hard) unless a ramp is running."""
        if self.cfg.ramp_s <= 0 or self.switch_time is None:
            return 1.0
        return float(np.clip((t - self.switch_time) / self.cfg.ramp_s, 0.0, 1.0))

    def gains(self, t: float, gains: dict[str, Gains]) -> Gains:
        """Gains to command at t: the active expert's, ramped from the previous expert's if enabled."""
        new = gains[self.active]
        w = self.ramp_weight(t)
        if w >= 1.0 or self.previous not in gains:
            return new
        old = gains[self.previous]
        return Gains(stiffness=list((1 - w) * old.K + w * new.K), damping=list((1 - w) * old.D + w * new.D))


def blend_chunks(prev_ts: np.ndarray, prev_actions: np.ndarray, ts: np.ndarray, actions: np.ndarray,
                 t_switch: float, blend_s: float) -> np.ndarray:
    """Blend a new chunk into the previous expert's chunk over [t_switch, t_switch + blend_s].

    Weight of the new chunk rises linearly from 0 at the switch to 1 after ``blend_s``; positions
    and gripper blend linearly, rotations along the geodesic.  Steps outside the previous chunk's
    time span keep the new actions.
    """
    out = np.array(actions, dtype=np.float64, copy=True)
    if blend_s <= 0 or prev_ts is None or len(prev_ts) == 0:
        return out
    w = np.clip((np.asarray(ts) - t_switch) / blend_s, 0.0, 1.0)
    inside = (ts >= prev_ts[0]) & (ts <= prev_ts[-1]) & (w < 1.0)
    if not inside.any():
        return out
    q = np.asarray(ts)[inside]
    old_pose = poses.interpolate_poses(prev_ts, prev_actions[:, :6], q)
    old_grip = np.interp(q, prev_ts, prev_actions[:, 6])
    wi = w[inside][:, None]
    new = out[inside]
    pos = (1 - wi) * old_pose[:, :3] + wi * new[:, :3]
    r_old = Rotation.from_rotvec(old_pose[:, 3:6])
    delta = (r_old.inv() * Rotation.from_rotvec(new[:, 3:6])).as_rotvec()
    rot = (r_old * Rotation.from_rotvec(wi * delta)).as_rotvec()
    grip = (1 - wi[:, 0]) * old_grip + wi[:, 0] * new[:, 6]
    out[inside] = np.concatenate([pos, rot, grip[:, None]], axis=-1)
    return out
