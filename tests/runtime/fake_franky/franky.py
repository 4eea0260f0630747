"""A stand-in for franky-control >= 2 that records every call: no arm, no network.

Only the part of franky's public API that `bridge.runtime.backends.FrankyBackend` touches, with
franky 2.0's names and signatures (python/bind_robot.cpp, python/bind_state_repr.cpp,
python/bind_motion_torque.cpp, franky/tracker.py in TimSchneider42/franky):

- ``Robot(fci_hostname, relative_dynamics_factor=1.0, ..., realtime_config=RealtimeConfig.Enforce)``,
  ``recover_from_errors()``, the ``relative_dynamics_factor`` property, ``current_pose`` /
  ``current_cartesian_state.pose`` (a ``RobotPose`` whose ``end_effector_pose`` is an ``Affine``),
  ``state.O_F_ext_hat_K`` (6,), ``is_in_control``, ``move(motion, asynchronous=False)``,
  ``join_motion(timeout=None)``, ``stop()``;
- ``Affine(translation, quaternion=[0, 0, 0, 1])`` (quaternion x, y, z, w) with ``translation`` and
  ``quaternion``;
- ``CartesianImpedanceGains.diagonal(stiffness, damping=None)``: 6x6 ``stiffness`` / ``damping``
  matrices (damping None = critical);
- ``CartesianImpedanceTracker(robot, *, gains=None, translational_stiffness=None, ...,
  gains_time_constant=0.1, period=None)``: seeded at the current pose, started with
  ``robot.move(motion, asynchronous=True)``; ``set_target(pose, twist=None, acceleration=None)``,
  ``set_gains(*, gains=None, ...)`` (``gains`` exclusive with the keywords), ``is_running``,
  ``stop()`` (``robot.move(TorqueStopMotion(), asynchronous=True)`` while in control, then
  ``join_motion()``);
- ``Gripper(fci_hostname)`` with ``width`` and ``move_async(width, speed)``.

The arm tracks its reference ideally: the pose read back is the last target set.  Every call lands
in ``CALLS`` as ``(name, args...)``; ``trigger_reflex()`` makes the controller stop as a reflex would.
"""

from __future__ import annotations

import enum
import time

import numpy as np

__version__ = "2.0.0-fake"

CALLS: list[tuple] = []
ROBOTS: list = []  # every Robot constructed, in order
START_TRANSLATION = (0.4, 0.0, 0.3)
START_QUATERNION = (1.0, 0.0, 0.0, 0.0)  # x, y, z, w: pointing down (rotvec [pi, 0, 0])


def reset_log() -> None:
    CALLS.clear()
    ROBOTS.clear()


def calls(name: str) -> list[tuple]:
    return [c for c in CALLS if c[0] == name]


def _record(*entry) -> None:
    CALLS.append((*entry, time.monotonic()))


class RealtimeConfig(enum.Enum):
    Enforce = 0
    Ignore = 1


class Affine:
    def __init__(self, translation=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0)):
        t = np.asarray(translation, dtype=float)
        q = np.asarray(quaternion, dtype=float)
        if t.shape != (3,) or q.shape != (4,):
            raise TypeError(f"Affine(translation (3,), quaternion (4,)), got {t.shape}, {q.shape}")
        self._t, self._q = t.copy(), q / np.linalg.norm(q)

    @property
    def translation(self) -> np.ndarray:
        return self._t.copy()

    @property
    def quaternion(self) -> np.ndarray:
        return self._q.copy()


class Twist:
    def __init__(self, linear_velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0)):
        self.linear, self.angular = np.asarray(linear_velocity, float), np.asarray(angular_velocity, float)


class RobotPose:
    def __init__(self, end_effector_pose: Affine, elbow_state=None):
        self.end_effector_pose = end_effector_pose
        self.elbow_state = elbow_state


class CartesianState:
    def __init__(self, pose: RobotPose, velocity=None):
        self.pose = pose
        self.velocity = velocity


class RobotState:
    def __init__(self, O_F_ext_hat_K):
        self.O_F_ext_hat_K = O_F_ext_hat_K


class ControlException(RuntimeError):
    pass


class CartesianImpedanceGains:
    def __init__(self, translational_stiffness: float = 500.0, rotational_stiffness: float = 50.0):
        self.stiffness = np.diag([translational_stiffness] * 3 + [rotational_stiffness] * 3).astype(float)
        self.damping = None

    @staticmethod
    def diagonal(stiffness, damping=None) -> CartesianImpedanceGains:
        k = np.asarray(stiffness, dtype=float)
        if k.shape != (6,) or (damping is not None and np.asarray(damping).shape != (6,)):
            raise TypeError("CartesianImpedanceGains.diagonal takes 6-vectors")
        g = CartesianImpedanceGains()
        g.stiffness = np.diag(k)
        g.damping = None if damping is None else np.diag(np.asarray(damping, dtype=float))
        return g


class TorqueStopMotion:
    pass


class CartesianImpedanceTrackingMotion:
    pass


class Robot:
    def __init__(self, fci_hostname: str, relative_dynamics_factor: float = 1.0,
                 default_torque_threshold: float = 20.0, default_force_threshold: float = 30.0,
                 controller_mode=None, realtime_config: RealtimeConfig = RealtimeConfig.Enforce):
        if not isinstance(realtime_config, RealtimeConfig):
            raise TypeError(f"realtime_config must be a RealtimeConfig, got {realtime_config!r}")
        self.fci_hostname = fci_hostname
        self._rdf = float(relative_dynamics_factor)
        self._pose = Affine(START_TRANSLATION, START_QUATERNION)
        self._force = np.zeros(6)
        self._in_control = False
        self._motion = None
        ROBOTS.append(self)
        _record("Robot", fci_hostname, realtime_config)

    def recover_from_errors(self) -> None:
        _record("recover_from_errors")

    @property
    def relative_dynamics_factor(self) -> float:
        return self._rdf

    @relative_dynamics_factor.setter
    def relative_dynamics_factor(self, v: float) -> None:
        self._rdf = float(v)
        _record("relative_dynamics_factor", float(v))

    @property
    def current_pose(self) -> RobotPose:
        _record("current_pose")
        return RobotPose(self._pose)

    @property
    def current_cartesian_state(self) -> CartesianState:
        _record("current_cartesian_state")
        return CartesianState(RobotPose(self._pose))

    @property
    def state(self) -> RobotState:
        _record("state")
        return RobotState(self._force.copy())

    @property
    def is_in_control(self) -> bool:
        return self._in_control

    def move(self, motion, asynchronous: bool = False) -> None:
        _record("move", type(motion).__name__, asynchronous)
        if isinstance(motion, TorqueStopMotion):
            self._in_control = False  # franky's stop damps the arm to rest, then finishes
        else:
            self._motion, self._in_control = motion, True

    def join_motion(self, timeout: float | None = None) -> bool:
        _record("join_motion", timeout)
        return True

    def stop(self) -> None:
        _record("robot_stop")
        self._in_control = False

    # -- test helpers, not franky API ----------------------------------------------------------
    def trigger_reflex(self) -> None:
        """The controller stops as after a collision reflex (franky: no longer in control)."""
        _record("reflex")
        self._in_control = False


class CartesianImpedanceTracker:
    def __init__(self, robot: Robot, *, translational_stiffness=None, rotational_stiffness=None, damping=None,
                 gains: CartesianImpedanceGains | None = None, gains_time_constant: float = 0.1,
                 period: float | None = None, **kwargs):
        if gains is not None and (translational_stiffness is not None or rotational_stiffness is not None
                                  or damping is not None):
            raise ValueError("Pass either `gains` or the isotropic keywords, not both.")
        self._robot = robot
        self._gains = gains or CartesianImpedanceGains(translational_stiffness or 500.0,
                                                       rotational_stiffness or 50.0)
        _record("tracker", robot.fci_hostname, _diag(self._gains.stiffness), _diag(self._gains.damping),
                gains_time_constant)
        self._target = robot.current_pose.end_effector_pose  # seeded at the current pose: no jump
        self._motion = CartesianImpedanceTrackingMotion()
        robot.move(self._motion, asynchronous=True)

    def set_target(self, pose: Affine, twist: Twist | None = None, acceleration=None) -> None:
        if not isinstance(pose, Affine):
            raise TypeError(f"set_target takes an Affine, got {type(pose).__name__}")
        _record("set_target", pose.translation, pose.quaternion)
        if self._robot.is_in_control:
            self._target = pose
            self._robot._pose = pose  # ideal tracking

    def set_gains(self, *, translational_stiffness=None, rotational_stiffness=None, damping=None,
                  gains: CartesianImpedanceGains | None = None, posture_stiffness=None,
                  nullspace_gains=None) -> None:
        if gains is not None and (translational_stiffness is not None or rotational_stiffness is not None
                                  or damping is not None):
            raise ValueError("Pass either `gains` or the isotropic keywords, not both.")
        if gains is None:
            raise NotImplementedError("the fake records full gains objects only")
        self._gains = gains
        _record("set_gains", _diag(gains.stiffness), _diag(gains.damping))

    @property
    def is_running(self) -> bool:
        return self._robot.is_in_control

    @property
    def current_pose(self) -> RobotPose:
        return self._robot.current_pose

    @property
    def motion(self) -> CartesianImpedanceTrackingMotion:
        return self._motion

    def stop(self, stop_motion: TorqueStopMotion | None = None) -> None:
        _record("tracker_stop")
        if self._robot.is_in_control:
            self._robot.move(stop_motion or TorqueStopMotion(), asynchronous=True)
        self._robot.join_motion()

    def __enter__(self) -> CartesianImpedanceTracker:
        return self

    def __exit__(self, *exc) -> bool:
        self.stop()
        return False


class Gripper:
    def __init__(self, fci_hostname: str):
        self.fci_hostname = fci_hostname
        self._width = 0.08
        _record("Gripper", fci_hostname)

    @property
    def width(self) -> float:
        return self._width

    @property
    def max_width(self) -> float:
        return 0.08

    def move_async(self, width: float, speed: float):
        _record("gripper_move_async", float(width), float(speed))
        self._width = float(np.clip(width, 0.0, 0.08))
        return None


def _diag(m) -> list[float] | None:
    return None if m is None else [float(v) for v in np.diag(np.asarray(m))]
