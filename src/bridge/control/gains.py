"""Cartesian impedance gain profiles.

Each expert of a BRIDGE policy carries one of these: the paper executes the support segment at a
different stiffness than the free-space scaffold.  Units: N/m for translation, N m/rad for rotation,
damping in N s/m and N m s/rad.  Defaults follow a Franka teleop set-up (K_trans = 1000 N/m).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


def _critical_damping(stiffness: np.ndarray, mass: np.ndarray) -> np.ndarray:
    return 2.0 * np.sqrt(np.asarray(stiffness) * np.asarray(mass))


@dataclass
class Gains:
    stiffness: list[float] = field(default_factory=lambda: [1000.0, 1000.0, 1000.0, 30.0, 30.0, 30.0])
    damping: list[float] | None = None  # None: critically damped for the nominal apparent mass

    # apparent mass/inertia used to derive damping (a Franka hand + object at the TCP)
    NOMINAL_MASS = (1.0, 1.0, 1.0, 0.01, 0.01, 0.01)

    def __post_init__(self) -> None:
        self.stiffness = [float(v) for v in np.broadcast_to(self.stiffness, (6,))]
        if self.damping is None:
            self.damping = [float(v) for v in _critical_damping(self.stiffness, self.NOMINAL_MASS)]
        else:
            self.damping = [float(v) for v in np.broadcast_to(self.damping, (6,))]
        k = np.asarray(self.stiffness)
        d = np.asarray(self.damping)
        if not (np.all(np.isfinite(k)) and np.all(k >= 0) and np.all(np.isfinite(d)) and np.all(d >= 0)):
            raise ValueError(f"gains must be finite and non-negative, got K={self.stiffness} D={self.damping}")

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.stiffness, dtype=np.float64)

    @property
    def D(self) -> np.ndarray:
        return np.asarray(self.damping, dtype=np.float64)

    def to_dict(self) -> dict:
        return {"stiffness": list(self.stiffness), "damping": list(self.damping)}

    @classmethod
    def from_dict(cls, d: dict) -> Gains:
        return cls(stiffness=d["stiffness"], damping=d.get("damping"))


def _profile(k_trans: float, k_rot: float) -> Gains:
    return Gains(stiffness=[k_trans] * 3 + [k_rot] * 3)


PROFILES: dict[str, Gains] = {
    "low": _profile(300.0, 10.0),
    "teleop": _profile(1000.0, 30.0),
    "high": _profile(4000.0, 120.0),
}


def profile(name: str) -> Gains:
    try:
        p = PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown stiffness profile {name!r}; choose one of {sorted(PROFILES)}") from None
    return Gains(**asdict(p))
