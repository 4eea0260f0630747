"""Always-on guards between a policy's action chunk and the controller.

Whatever a policy (or a teleoperator) asks for, what reaches the controller is finite, inside the
workspace box, moves at most a bounded distance and angle per waypoint, and keeps the gripper in
its range; if no fresh chunk arrives in time, the watchdog holds the last safe pose.  Every
intervention is recorded as a :class:`SafetyEvent` (a plain dict on disk) so that a rollout log
says exactly when and why the command was altered.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from bridge.control.rotations import (
    Quat,
    Vec3,
    quat_mul_conj_f,
    quat_mul_f,
    quat_normalize_f,
    quat_to_rotvec_f,
    rotvec_to_quat_f,
)
from bridge.errors import ConfigError

EVENT_KINDS = (
    "nonfinite_action",  # NaN/Inf anywhere in a chunk (or a rotation past float range): rejected
    "bad_shape",  # chunk is not (H, 7): rejected
    "workspace_clamp",  # positions clamped into the workspace box
    "step_translation_limit",  # a waypoint moved too far from the previous one: shortened
    "step_rotation_limit",  # a waypoint rotated too far from the previous one: shortened
    "gripper_clamp",  # gripper width outside [gripper_min, gripper_max]
    "watchdog_hold",  # no fresh chunk in time: holding the last safe pose
    "watchdog_resume",  # a fresh chunk arrived after a hold
    "policy_error",  # the policy (or the server behind it) failed to produce a chunk
)


@dataclass
class SafetyConfig:
    """Limits applied to every command (m, rad, s)."""

    workspace_low: list[float] = field(default_factory=lambda: [-1.0, -1.0, -0.05])
    workspace_high: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.2])
    max_step_translation: float = 0.05  # m between consecutive waypoints (10 Hz: 0.5 m/s)
    max_step_rotation: float = 0.35  # rad between consecutive waypoints
    gripper_min: float = 0.0
    gripper_max: float = 0.11
    watchdog_timeout_s: float = 1.0  # hold if no accepted chunk for this long

    def __post_init__(self) -> None:
        lo = np.asarray(self.workspace_low, dtype=np.float64)
        hi = np.asarray(self.workspace_high, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ConfigError("safety workspace_low/high must be 3 finite numbers each, "
                              f"got {self.workspace_low} / {self.workspace_high}")
        if np.any(lo >= hi):
            raise ConfigError(f"safety workspace_low {self.workspace_low} must be below "
                              f"workspace_high {self.workspace_high} on every axis")
        for name in ("max_step_translation", "max_step_rotation", "watchdog_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"safety {name} must be a positive number, got {v!r}")
        if not (0 <= self.gripper_min < self.gripper_max):
            raise ConfigError(f"safety gripper range [{self.gripper_min}, {self.gripper_max}] is invalid")
        self.workspace_low = [float(v) for v in lo]
        self.workspace_high = [float(v) for v in hi]


@dataclass
class SafetyEvent:
    t: float
    kind: str
    message: str
    data: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def clamp_to_box(positions: np.ndarray, low, high) -> tuple[np.ndarray, float]:
    """Positions (N, 3) clamped into the box [low, high], and the largest correction made (m).

    The one workspace clamp: the safety layer applies it to policy chunks, the simulated
    controller to every chunk it is sent.
    """
    p = np.asarray(positions, dtype=np.float64)
    clamped = np.clip(p, np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64))
    return clamped, float(np.max(np.abs(clamped - p))) if p.size else 0.0


def _limit_rotation(q_prev: Quat, q: Quat, max_angle: float) -> tuple[Quat, Vec3 | None]:
    """``q`` if it is within ``max_angle`` of ``q_prev``; otherwise the rotation ``max_angle`` from
    ``q_prev`` towards it along the geodesic, with its rotation vector (angle in [0, pi])."""
    rx, ry, rz = quat_to_rotvec_f(*quat_mul_conj_f(q, q_prev))  # q * q_prev^-1, the shorter way
    ang = math.sqrt(rx * rx + ry * ry + rz * rz)
    if ang <= max_angle:
        return q, None
    k = max_angle / ang
    r = quat_normalize_f(quat_mul_f(rotvec_to_quat_f(rx * k, ry * k, rz * k), q_prev))
    return r, quat_to_rotvec_f(*r)


class SafetyLayer:
    """Filters chunks and single targets; owns the watchdog; collects events.

    ``sink`` (optional) is called with each event as it happens, e.g. a JSONL writer or a logger.
    """

    def __init__(self, config: SafetyConfig | None = None, sink: Callable[[SafetyEvent], None] | None = None):
        self.config = config or SafetyConfig()
        self.sink = sink
        self.events: list[SafetyEvent] = []
        self._last_fresh: float | None = None
        self._holding = False

    # -- events --------------------------------------------------------------------------------
    def record(self, t: float, kind: str, message: str, **data) -> SafetyEvent:
        """Log an intervention (also used by the loop for ``policy_error``)."""
        return self._emit(t, kind, message, **data)

    def _emit(self, t: float, kind: str, message: str, **data) -> SafetyEvent:
        ev = SafetyEvent(float(t), kind, message, {k: _plain(v) for k, v in data.items()})
        self.events.append(ev)
        if self.sink is not None:
            self.sink(ev)
        return ev

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for ev in self.events:
            out[ev.kind] = out.get(ev.kind, 0) + 1
        return out

    # -- chunks --------------------------------------------------------------------------------
    def filter_chunk(self, actions: np.ndarray, t: float, reference_pose: np.ndarray) -> np.ndarray | None:
        """Return a safe copy of an (H, 7) absolute chunk, or None if it must be rejected.

        ``reference_pose`` is the pose the first waypoint is limited against (the current
        commanded reference); each later waypoint is limited against the previous one.
        """
        a = np.asarray(actions)
        if a.ndim != 2 or a.shape[1] != 7 or a.shape[0] == 0:
            self._emit(t, "bad_shape", f"action chunk has shape {tuple(a.shape)}, expected (H, 7)", shape=list(a.shape))
            return None
        a = a.astype(np.float64, copy=True)
        bad = ~np.isfinite(a)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            self._emit(t, "nonfinite_action",
                       f"action chunk has NaN/Inf in {len(rows)} of {len(a)} waypoints: rejected",
                       rows=rows[:16].tolist())
            return None
        cfg = self.config
        clamped, worst = clamp_to_box(a[:, :3], cfg.workspace_low, cfg.workspace_high)
        n_box = int(np.any(clamped != a[:, :3], axis=1).sum())
        if n_box:
            self._emit(t, "workspace_clamp",
                       f"{n_box} waypoints clamped into the workspace box (max {worst * 1000:.1f} mm)",
                       n=n_box, max_correction_m=worst)
        a[:, :3] = clamped

        # waypoint by waypoint on plain floats (bridge.control.rotations' *_f): numpy's (or scipy's)
        # per-call overhead would be most of the cost of a few 3-vectors and quaternions
        ref = np.asarray(reference_pose, dtype=np.float64).reshape(6).tolist()
        px, py, pz = ref[:3]
        q_prev = rotvec_to_quat_f(*ref[3:6])
        max_tr, max_rot = cfg.max_step_translation, cfg.max_step_rotation
        n_tr = n_rot = 0
        for i, (x, y, z, rx, ry, rz, _) in enumerate(a.tolist()):
            dx, dy, dz = x - px, y - py, z - pz
            n = math.sqrt(dx * dx + dy * dy + dz * dz)
            if n > max_tr:
                k = max_tr / n
                x, y, z = px + dx * k, py + dy * k, pz + dz * k
                a[i, :3] = (x, y, z)
                n_tr += 1
            if rx * rx + ry * ry + rz * rz == math.inf:  # finite, but its angle overflows: no rotation
                self._emit(t, "nonfinite_action",
                           f"waypoint {i}'s rotation vector is too long to be a rotation: chunk rejected",
                           rows=[i])
                return None
            q, rv = _limit_rotation(q_prev, rotvec_to_quat_f(rx, ry, rz), max_rot)
            if rv is not None:
                a[i, 3:6] = rv
                n_rot += 1
            px, py, pz, q_prev = x, y, z, q
        if n_tr:
            self._emit(t, "step_translation_limit",
                       f"{n_tr} waypoints shortened to {cfg.max_step_translation * 1000:.0f} mm per step", n=n_tr)
        if n_rot:
            self._emit(t, "step_rotation_limit",
                       f"{n_rot} waypoints limited to {cfg.max_step_rotation:.2f} rad per step", n=n_rot)

        g = np.clip(a[:, 6], cfg.gripper_min, cfg.gripper_max)
        n_g = int((g != a[:, 6]).sum())
        if n_g:
            self._emit(t, "gripper_clamp",
                       f"{n_g} gripper widths clamped to [{cfg.gripper_min}, {cfg.gripper_max}] m", n=n_g)
        a[:, 6] = g
        return a

    def filter_target(self, pose: np.ndarray, gripper: float, t: float,
                      reference_pose: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The same guards for one target (teleoperation)."""
        chunk = np.concatenate([np.asarray(pose, dtype=np.float64).reshape(6), [gripper]])[None]
        out = self.filter_chunk(chunk, t, reference_pose)
        if out is None:
            return None
        return out[0, :6], float(out[0, 6])

    # -- watchdog ------------------------------------------------------------------------------
    def feed(self, t: float) -> None:
        """A fresh chunk was accepted at time ``t``."""
        if self._holding:
            self._emit(t, "watchdog_resume", "fresh chunk after a watchdog hold")
        self._holding = False
        self._last_fresh = float(t)

    def watchdog_expired(self, t: float) -> bool:
        """True (once per expiry, with an event) when no fresh chunk arrived within the timeout.

        Returns True only on the transition into the hold; ``holding`` tells the ongoing state.
        """
        if self._last_fresh is None:
            self._last_fresh = float(t)
            return False
        if not self._holding and t - self._last_fresh > self.config.watchdog_timeout_s:
            self._holding = True
            self._emit(t, "watchdog_hold",
                       f"no fresh chunk for {t - self._last_fresh:.3f} s "
                       f"(> {self.config.watchdog_timeout_s} s): holding the last safe pose",
                       age_s=t - self._last_fresh)
            return True
        return False

    @property
    def holding(self) -> bool:
        return self._holding

    def reset(self) -> None:
        self.events.clear()
        self._last_fresh = None
        self._holding = False


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


class JsonlEventSink:
    """Appends events to a JSONL file (one object per line), flushing each line."""

    def __init__(self, path):
        self.path = path
        self._f = open(path, "a", encoding="utf-8")

    def __call__(self, ev: SafetyEvent) -> None:
        self._f.write(ev.to_json() + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()
