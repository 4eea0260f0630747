"""What a demonstration episode holds (per-frame keys, per-episode metadata) and what a policy's
observation window holds (:class:`WindowSpec`).

The key names follow UMI's ``dataset.zarr.zip`` so that UMI datasets and ours are interchangeable;
the per-episode metadata (source, role, task, fixture, controller stiffness) is ours and lives in
the root attributes under ``bridge_episodes``, which UMI's reader never looks at.  Every module that
reads or writes these keys (sampler, policy processor, observation history, server) takes the names
from here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.errors import DataError

SOURCES = ("handheld", "teleop")
ROLES = ("base", "support", "full_teleop", "eval")

# Root attribute holding the list of per-episode metadata dicts (one per episode, in order).
EPISODES_ATTR = "bridge_episodes"
# Root attribute with the schema version of files we write.
VERSION_ATTR = "bridge_schema_version"
SCHEMA_VERSION = 1

# support_label value meaning "not known" (u8 storage; the sampler reports it as -1).
SUPPORT_UNKNOWN = 255


@dataclass(frozen=True)
class KeySpec:
    """Expected per-frame shape (after the time axis; None = any size) and dtype of one key.

    ``dtype`` is what we write; ``also`` lists other dtypes a valid file may hold (UMI's pipeline
    stores the demo start/end poses as float64, and other writers use float64 throughout).
    """

    name: str
    frame_shape: tuple[int | None, ...]
    dtype: str
    doc: str
    also: tuple[str, ...] = ()

    def check(self, arr: Any) -> str | None:
        """Return a problem description, or None if ``arr`` (T, *frame_shape) matches."""
        shape = tuple(arr.shape)
        if len(shape) != 1 + len(self.frame_shape):
            dims = ",".join(_dim(d) for d in self.frame_shape)
            return f"expected {1 + len(self.frame_shape)}-D (T,{dims}), got shape {shape}"
        for want, got in zip(self.frame_shape, shape[1:]):
            if want is not None and want != got:
                return f"expected shape (T,{','.join(_dim(d) for d in self.frame_shape)}), got {shape}"
        if np.dtype(arr.dtype) not in [np.dtype(d) for d in (self.dtype, *self.also)]:
            accepted = " or ".join((self.dtype, *self.also))
            return f"expected dtype {accepted}, got {np.dtype(arr.dtype)}"
        return None


def _dim(d: int | None) -> str:
    return "*" if d is None else str(d)


POS = "robot0_eef_pos"
ROT = "robot0_eef_rot_axis_angle"
GRIPPER = "robot0_gripper_width"
START_POSE = "robot0_demo_start_pose"
END_POSE = "robot0_demo_end_pose"
ACTION = "action"
FORCE = "robot0_eef_force"
RGB = "camera0_rgb"
SCENE = "scene_state"
SUPPORT_LABEL = "support_label"
TIMESTAMP = "timestamp"

F64 = ("float64",)  # float keys: we write float32, files may hold float64

KEYS: dict[str, KeySpec] = {
    s.name: s
    for s in (
        KeySpec(POS, (3,), "float32", "observed end-effector position (m)", also=F64),
        KeySpec(ROT, (3,), "float32", "observed end-effector orientation, axis-angle (rad)", also=F64),
        KeySpec(GRIPPER, (1,), "float32", "gripper width (m)", also=F64),
        KeySpec(START_POSE, (6,), "float32", "episode's first pose, repeated on every frame (UMI)", also=F64),
        KeySpec(END_POSE, (6,), "float32", "episode's last pose, repeated on every frame (UMI)", also=F64),
        KeySpec(ACTION, (7,), "float32", "desired (commanded) pos3 + rotvec3 + gripper (teleop)", also=F64),
        KeySpec(FORCE, (3,), "float32", "contact force in the EE frame (N)", also=F64),
        KeySpec(RGB, (None, None, 3), "uint8", "wrist camera RGB, HWC"),
        KeySpec(SCENE, (None,), "float32", "sim: low-dim scene state in the EE frame", also=F64),
        KeySpec(SUPPORT_LABEL, (), "uint8", "ground-truth phase: 1 contact-sensitive, 0 free, 255 unknown"),
        KeySpec(TIMESTAMP, (), "float64", "seconds since episode start", also=("float32",)),
    )
}

# Keys every episode of ours must have (a real UMI dataset has these too, except where noted).
REQUIRED_KEYS = (POS, ROT, GRIPPER, START_POSE, END_POSE)
# Keys additionally required for episodes recorded on the robot (desired actions).
REQUIRED_BY_SOURCE = {"handheld": (), "teleop": (ACTION,)}
# Keys that may be absent from some episodes of a mixed buffer: filled with these values.
FILL_VALUES = {ACTION: np.nan, SUPPORT_LABEL: SUPPORT_UNKNOWN}

# Plausibility limits used by validation.  (Rotation vectors have none: every finite one is a
# rotation, and those past pi -- e.g. SciPy's pi-rotations cast to float32 -- name the same one
# as their wrapped form; poses are read through rotation matrices.)
MAX_GRIPPER_WIDTH = 0.2  # m


def camera_keys(keys) -> list[str]:
    """The image keys among ``keys`` (UMI: ``camera<i>_rgb``)."""
    return sorted(k for k in keys if k.startswith("camera") and k.endswith("_rgb"))


def spec_for(key: str) -> KeySpec | None:
    if key in KEYS:
        return KEYS[key]
    if key.startswith("camera") and key.endswith("_rgb"):
        return KeySpec(key, (None, None, 3), "uint8", "RGB camera, HWC")
    return None


@dataclass
class EpisodeMeta:
    """Per-episode metadata (stored as JSON; UMI files without it read as handheld/base)."""

    source: str = "handheld"
    role: str = "base"
    task: str = ""
    fixture: str | None = None
    fixture_offset: list[float] | None = None
    stiffness: list[float] | None = None  # the controller's gains while recording (6 values each; N/m, N m/rad)
    damping: list[float] | None = None  # N s/m, N m s/rad
    start_time: float = 0.0
    fps: float = 30.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.source not in SOURCES:
            raise DataError(f"EpisodeMeta: source={self.source!r} is not one of {SOURCES}")
        if self.role not in ROLES:
            raise DataError(f"EpisodeMeta: role={self.role!r} is not one of {ROLES}")
        if not (isinstance(self.fps, (int, float)) and self.fps > 0):
            raise DataError(f"EpisodeMeta: fps={self.fps!r} must be a positive number")
        if self.fixture_offset is not None:
            self.fixture_offset = [float(x) for x in np.asarray(self.fixture_offset).reshape(-1)]
            if len(self.fixture_offset) != 3:
                raise DataError(f"EpisodeMeta: fixture_offset must have 3 values, got {self.fixture_offset}")
        for name in ("stiffness", "damping"):
            value = getattr(self, name)
            if value is not None:
                value = [float(x) for x in np.asarray(value).reshape(-1)]
                if len(value) != 6:
                    raise DataError(f"EpisodeMeta: {name} must have 6 values, got {value}")
                setattr(self, name, value)
        self.fps = float(self.fps)
        self.start_time = float(self.start_time)

    def to_dict(self) -> dict:
        """Plain JSON types only (numpy scalars/arrays in ``extra`` become numbers/lists)."""
        return to_jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> EpisodeMeta:
        names = {f.name for f in dataclasses.fields(cls)}
        known = {k: v for k, v in d.items() if k in names}
        unknown = {k: v for k, v in d.items() if k not in names}
        meta = cls(**known)
        if unknown:
            meta.extra = {**unknown, **meta.extra}
        return meta


def to_jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): to_jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [to_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return to_jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if o is None or isinstance(o, (str, int, float, bool)):
        return o
    raise DataError(f"EpisodeMeta: value {o!r} of type {type(o).__name__} cannot be stored as JSON")


def required_keys(meta: EpisodeMeta) -> tuple[str, ...]:
    return REQUIRED_KEYS + REQUIRED_BY_SOURCE[meta.source]


# ---------------------------------------------------------------------- observation windows
# A window is what a policy step reads: the last ``state_horizon`` frames of the state keys (oldest
# first), the episode's start pose under START_POSE (one (6,) pose, where an episode stores it on
# every frame) and, for an rgb policy, the last ``image_horizon`` images.
WINDOW_STATE_KEYS = (POS, ROT, GRIPPER)


@dataclass(frozen=True)
class WindowSpec:
    """Window geometry in frames of the recorded stream (paper defaults at 30 Hz).

    One definition for the training sampler, the live observation history and the policy: the
    policy config owns one and the others are built from it.
    """

    fps: float = 30.0
    action_horizon: int = 24
    action_step: int = 3
    state_horizon: int = 3
    state_step: int = 3
    image_horizon: int = 1
    image_step: int = 3
    latency_steps: float = 0.0                   # frames between observation and first action

    def __post_init__(self):
        for name in ("action_horizon", "action_step", "state_horizon", "state_step", "image_step"):
            if int(getattr(self, name)) < 1:
                raise DataError(f"window.{name} must be >= 1, got {getattr(self, name)}")
        if self.image_horizon < 0 or self.latency_steps < 0:
            raise DataError("window.image_horizon and window.latency_steps must be >= 0")
        if not self.fps > 0:
            raise DataError(f"window.fps must be > 0, got {self.fps}")

    @property
    def action_dt(self) -> float:
        """Seconds between two steps of an action chunk."""
        return self.action_step / self.fps

    def action_times(self, t: float) -> np.ndarray:
        """Execution times of a chunk's steps observed at ``t``: t + (latency + j * action_step) / fps."""
        j = np.arange(self.action_horizon, dtype=np.float64)
        return t + (self.latency_steps + j * self.action_step) / self.fps

    def state_times(self, t: float) -> np.ndarray:
        """Times of the state slots of a window ending at ``t``, oldest first."""
        return t - np.arange(self.state_horizon - 1, -1, -1) * (self.state_step / self.fps)

    def image_times(self, t: float) -> np.ndarray:
        return t - np.arange(self.image_horizon - 1, -1, -1) * (self.image_step / self.fps)

    @property
    def span_s(self) -> float:
        """Seconds of history a window reaches back."""
        return max((self.state_horizon - 1) * self.state_step, (self.image_horizon - 1) * self.image_step) / self.fps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def observation_keys(self, use_force: bool = False, scene_dim: int = 0, images: bool = False) -> dict[str, list]:
        """Every key a window for this geometry must carry, with its shape (-1: any size)."""
        To = self.state_horizon
        keys: dict[str, list] = {POS: [To, 3], ROT: [To, 3], GRIPPER: [To, 1], START_POSE: [6]}
        if use_force:
            keys[FORCE] = [To, 3]
        if scene_dim > 0:
            keys[SCENE] = [To, int(scene_dim)]
        if images:
            keys[RGB] = [self.image_horizon, -1, -1, 3]
        return keys


def check_window(window, keys: dict[str, list], where: str = "observation window") -> None:
    """The one window check: every key of ``keys`` present, its shape as declared, finite numbers.

    Raises :class:`DataError` naming the key.  A single image may come without its time axis.
    """
    missing = [k for k in keys if k not in window]
    if missing:
        raise DataError(f"{where}: missing key(s) {', '.join(missing)}")
    for k, shape in keys.items():
        a = np.asarray(window[k])
        if k == RGB and a.ndim == 3:
            a = a[None]
        if a.dtype.kind not in "fiu":
            raise DataError(f"{where}: key={k}: expected numbers, got dtype {a.dtype}")
        if a.ndim != len(shape) or any(w >= 0 and w != g for w, g in zip(shape, a.shape)):
            if k in WINDOW_STATE_KEYS and a.ndim == len(shape) and a.shape[0] != shape[0]:
                raise DataError(f"{where}: key={k}: {a.shape[0]} frames, the policy needs state_horizon={shape[0]}")
            raise DataError(f"{where}: key={k}: shape {tuple(a.shape)}, the policy needs {tuple(shape)}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise DataError(f"{where}: key={k}: non-finite values")
