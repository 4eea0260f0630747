"""A LeRobot DiffusionPolicy as a peer of our teleop base: the conversions between our observation
window and LeRobot's batches, and a :class:`~bridge.policy.interface.Policy` that runs the peer in
a separate process (LeRobot's own virtual environment, which pins another torch).

The peer conditions on what our teleop base conditions on, computed by the same functions
(:mod:`bridge.data.features`, the processor steps), and predicts what our base predicts:

* ``observation.state`` (To, 16): the window's poses relative to the current pose (pos3 + rot6d),
  orientation relative to the episode start pose (rot6d), gripper width;
* ``observation.environment_state`` (To, D): the recorded ``scene_state``;
* ``action`` (H, 10): the desired poses relative to the current observed pose, pos3 + rot6d +
  gripper, at our window's action times (H = 24 steps of 3 frames from the current frame).

``bridge data convert --to lerobot`` exports absolute per-frame columns (state, action,
``observation.scene_state``, ``observation.demo_start_pose``); the relative features depend on
the window's current frame, so they cannot be stored per frame: :func:`training_batch` turns a
LeRobotDataset window (loaded with :func:`delta_timestamps`) into them, and at run time
:class:`LeRobotPeerPolicy` builds them from the live window with our processor's steps.  The
peer's relative chunk goes back to absolute, timestamped actions through our processor's
``relative_to_absolute`` and ``timestamps`` steps.

This module imports only numpy/scipy code of ours at load time, so the LeRobot-side worker can
import it for :func:`training_batch`; the run-time policy imports the processor (torch) lazily.
"""

from __future__ import annotations

import io
import struct
import subprocess
import threading
from collections.abc import Mapping, Sequence

import numpy as np

from bridge.data import features, poses
from bridge.data.schema import GRIPPER, POS, ROT, SCENE, START_POSE, WindowSpec
from bridge.errors import BridgeError

OBS_STATE = "observation.state"
OBS_ENV = "observation.environment_state"
ACTION = "action"
# columns of our LeRobot export (bridge.data.convert)
EXPORT_STATE = "observation.state"
EXPORT_SCENE = "observation.scene_state"
EXPORT_START = "observation.demo_start_pose"


def delta_timestamps(window: WindowSpec, scene: bool = True) -> dict[str, list[float]]:
    """Offsets (s) a LeRobotDataset loads around each anchor frame: our window's state slots
    (oldest first, the last is the anchor) and its action times (latency + j * action_step)."""
    state = [float(v) for v in window.state_times(0.0)]
    out = {EXPORT_STATE: state, ACTION: [float(v) for v in window.action_times(0.0)]}
    if scene:
        out[EXPORT_SCENE] = list(state)
    return out


def window_from_export(state7: np.ndarray, start_pose: np.ndarray, scene: np.ndarray | None = None) -> dict:
    """An observation window (our schema keys) from exported columns: ``state7`` (..., To, 7) =
    pos3 + rotvec3 + gripper, ``start_pose`` (..., 6), ``scene`` (..., To, D)."""
    state7 = np.asarray(state7, dtype=np.float64)
    win = {POS: state7[..., :3], ROT: state7[..., 3:6], GRIPPER: state7[..., 6:7],
           START_POSE: np.asarray(start_pose, dtype=np.float64)}
    if scene is not None:
        win[SCENE] = np.asarray(scene, dtype=np.float32)
    return win


def training_batch(state7: np.ndarray, action7: np.ndarray, start_pose: np.ndarray,
                   scene: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """LeRobotDataset windows (B, To, 7) state, (B, H, 7) absolute actions, (B, 6) start pose
    [, (B, To, D) scene] -> the peer's inputs and targets in our representation (see module doc):
    the arithmetic of our sampler (``features.*_from_mats``) on the same frames."""
    state7 = np.asarray(state7, dtype=np.float64)
    action7 = np.asarray(action7, dtype=np.float64)
    mats = poses.pose_to_mat(state7[..., :6])
    start = poses.pose_to_mat(np.asarray(start_pose, dtype=np.float64)[..., :6])
    out = {
        OBS_STATE: features.state_features_from_mats(mats, start, state7[..., 6:7]),
        ACTION: features.actions_to_relative_from_mats(mats[..., -1, :, :], poses.pose_to_mat(action7[..., :6]),
                                                       action7[..., 6]),
    }
    if scene is not None:
        out[OBS_ENV] = np.asarray(scene, dtype=np.float32)
    return out


# ---------------------------------------------------------------------- the worker pipe
def pack(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Length-prefixed npz (no pickles): the message both sides of the worker pipe exchange."""
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    data = buf.getvalue()
    return struct.pack("<Q", len(data)) + data


def read_message(stream) -> dict[str, np.ndarray] | None:
    """One :func:`pack` message from a binary stream; None at end of stream."""
    head = stream.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    data = stream.read(n)
    if len(data) < n:
        raise BridgeError(f"peer worker pipe: message cut short ({len(data)} of {n} bytes)")
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


class WorkerBackend:
    """A peer worker process (``<python> <script> serve <checkpoint>``): sends normalised-free
    inputs and initial noise, gets the unnormalised relative chunk back; its metadata (window,
    scene width) comes in the first message."""

    def __init__(self, command: Sequence[str], env: Mapping[str, str] | None = None):
        self.command = [str(c) for c in command]
        self._proc = subprocess.Popen(self.command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._lock = threading.Lock()
        hello = read_message(self._proc.stdout)
        if hello is None:
            raise BridgeError(f"peer worker {' '.join(self.command)}: exited before it was ready "
                              f"(rc={self._proc.wait()})")
        self.info = {k: v.tolist() for k, v in hello.items()}

    def infer(self, state: np.ndarray, env_state: np.ndarray | None, noise: np.ndarray) -> np.ndarray:
        msg = {OBS_STATE: state.astype(np.float32), "noise": noise.astype(np.float32)}
        if env_state is not None:
            msg[OBS_ENV] = env_state.astype(np.float32)
        with self._lock:
            self._proc.stdin.write(pack(msg))
            self._proc.stdin.flush()
            reply = read_message(self._proc.stdout)
        if reply is None:
            raise BridgeError(f"peer worker {' '.join(self.command)}: exited (rc={self._proc.wait()})")
        return reply[ACTION]

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


# ---------------------------------------------------------------------- the run-time policy
class LeRobotPeerPolicy:
    """Our :class:`~bridge.policy.interface.Policy` over a peer backend: our processor's
    observation steps in, the peer's relative chunk through our processor's post-steps out.

    Each stream draws its chunk's initial noise from its own generator (seeded by ``reset``):
    LeRobot's DDIM sampler is deterministic given that noise, so a stream's actions do not depend
    on which other streams share its batch.  ``gains``: the stiffness the chunk is commanded with
    (our teleop base sends its teleop profile; the peer gets the same)."""

    def __init__(self, backend, window: WindowSpec, scene_dim: int, gains=None, name: str = "lerobot_dp"):
        from bridge.policy import processor as P

        self.backend = backend
        self.window = window
        self.scene_dim = int(scene_dim)
        self.gains = gains
        self.name = name
        keys = window.observation_keys(scene_dim=self.scene_dim)
        self._pre = [P.CheckWindow(keys), P.StateFeatures(False)] + (
            [P.SceneInput(self.scene_dim)] if self.scene_dim > 0 else [])
        self._post = [P.RelativeToAbsolute(), P.Timestamps(window)]
        self._rng = np.random.default_rng()

    @property
    def metadata(self) -> dict:
        return {"history": {"window": self.window.to_dict(), "use_images": False}, "name": self.name,
                "observation_keys": self.window.observation_keys(scene_dim=self.scene_dim)}

    def fork(self) -> LeRobotPeerPolicy:
        other = LeRobotPeerPolicy.__new__(LeRobotPeerPolicy)
        other.__dict__.update(self.__dict__)
        other._rng = np.random.default_rng()
        return other

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def observation(self, window: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The peer's unnormalised inputs from a live window: (To, 16) state [, (To, D) scene]."""
        data = {"window": window, "start_pose": None, "inputs": {}}
        for step in self._pre:
            data = step(data)
        out = {OBS_STATE: np.asarray(data["inputs"]["state"], dtype=np.float32)}
        if "scene" in data["inputs"]:
            out[OBS_ENV] = np.asarray(data["inputs"]["scene"], dtype=np.float32)
        return out

    def output(self, rel: np.ndarray, window: Mapping[str, np.ndarray], t: float):
        """The peer's (H, 10) relative chunk -> our PolicyOutput (absolute actions, timestamps)."""
        from bridge.policy.interface import PolicyOutput

        data = {"window": window, "t": float(t), "action": np.asarray(rel, dtype=np.float64)}
        for step in self._post:
            data = step(data)
        return PolicyOutput(actions=data["action"], timestamps=data["timestamps"], expert="base", gains=self.gains)

    def step(self, window: Mapping[str, np.ndarray], t: float):
        return self.step_batch([self], [window], [t])[0]

    @classmethod
    def step_batch(cls, policies: Sequence[LeRobotPeerPolicy], windows: Sequence[Mapping[str, np.ndarray]],
                   ts: Sequence[float]) -> list:
        """Every stream's chunk in one backend call (the streams are forks of one policy)."""
        if not policies:
            return []
        obs = [p.observation(w) for p, w in zip(policies, windows)]
        shape = (policies[0].window.action_horizon, features.ACTION_DIM)
        noise = np.stack([p._rng.standard_normal(shape) for p in policies])
        state = np.stack([o[OBS_STATE] for o in obs])
        env_state = np.stack([o[OBS_ENV] for o in obs]) if OBS_ENV in obs[0] else None
        rel = policies[0].backend.infer(state, env_state, noise)
        return [p.output(rel[i], w, t) for i, (p, w, t) in enumerate(zip(policies, windows, ts))]
