"""Recording episodes in the sim: a scripted demonstrator, or a fixed trajectory replayed, frame by frame.

Frames are collected under the replay buffer's key names (``bridge.data.schema``) with its dtypes,
plus ``contact_force`` (the wrench magnitude, for analysis; not a dataset key).
"""

from __future__ import annotations

import numpy as np

from bridge.data.schema import ACTION, FORCE, GRIPPER, POS, RGB, ROT, SCENE, SUPPORT_LABEL, TIMESTAMP
from bridge.sim.scripts import make_script

CHUNK_EVERY = 3  # frames between scripted chunks
CONTACT_FORCE = "contact_force"
_OBS_KEYS = (POS, ROT, GRIPPER, FORCE, SCENE)


def record_frame(buf: dict, env, obs: dict, info: dict, cmd_width: float, rgb: bool,
                 offset: np.ndarray | None = None) -> None:
    """``offset``: the position perturbation in the executed command (m), taken out of the recorded
    action, so the action is what the demonstrator meant."""
    for k in _OBS_KEYS:
        buf.setdefault(k, []).append(obs[k])
    buf.setdefault(SUPPORT_LABEL, []).append(info["phase"])
    buf.setdefault(TIMESTAMP, []).append(obs[TIMESTAMP])
    desired = np.array(info["desired_pose"], dtype=np.float64)
    if offset is not None:
        desired[:3] -= offset
    buf.setdefault(ACTION, []).append(np.concatenate([desired, [cmd_width]]))  # np.r_[desired, cmd_width]
    buf.setdefault(CONTACT_FORCE, []).append(info["contact_force"])
    if rgb:
        buf.setdefault(RGB, []).append(obs[RGB] if RGB in obs else env.render_camera())


def finish(buf: dict) -> dict[str, np.ndarray]:
    out = {}
    for k, v in buf.items():
        a = np.asarray(v)
        if k == TIMESTAMP:
            out[k] = a.astype(np.float64)
        elif k in (SUPPORT_LABEL, RGB):
            out[k] = a.astype(np.uint8)
        else:
            out[k] = a.astype(np.float32)
    return out


class Perturbation:
    """A slowly wandering position offset added to the commands a demonstrator sends (DART, Laskey
    et al. 2017): the robot drifts off the demonstrator's path and the recorded actions, which are
    the demonstrator's own (offset removed), bring it back, so the demos show recoveries from the
    off-path states a learned policy reaches.  Ornstein-Uhlenbeck per axis with stationary standard
    deviation ``std`` (m, x/y; z at a third) and correlation time ``tau`` (s), scaled by what
    :meth:`step` is given: 0 (off, and the walk restarts from zero) where contact must be
    demonstrated as is (:data:`PERTURB_UNTIL`)."""

    def __init__(self, std: float, rng: np.random.Generator, tau: float = 0.5, dt: float = 0.1):
        self.sigma = std * np.array([1.0, 1.0, 1.0 / 3.0])
        self.rng, self.a = rng, float(np.exp(-dt / tau))
        self.value = self.rng.normal(0.0, 1.0, 3) * self.sigma

    def step(self, scale: float) -> np.ndarray:
        if scale <= 0.0:
            self.value = np.zeros(3)
            return self.value
        self.value = self.a * self.value + np.sqrt(1 - self.a ** 2) * self.rng.normal(0.0, 1.0, 3) * self.sigma
        return self.value if scale >= 1.0 else self.value * float(scale)


# where a perturbation stops: "phase" - off in the whole support phase (a battery or pipe from 20 mm
# above the rim and within 25 mm of the axis); "contact" - on until the part is about to touch the
# fixture (``Task.perturbation_scale``), so the demos also show the way back to the axis from the
# off-axis states over the opening where a policy stalls (docs/experiments.md)
PERTURB_UNTIL = ("phase", "contact")


def perturbation_scale(env, info: dict, until: str) -> float:
    return (0.0 if info["phase"] else 1.0) if until == "phase" else float(env.task.perturbation_scale())


def record_scripted(env, rng: np.random.Generator, kind: str, rgb: bool = False, max_time: float | None = None,
                    perturb: float = 0.0, perturb_until: str = "phase"):
    """One scripted episode from the env's current (just reset) state; returns (frames, final info, script).

    ``perturb`` > 0: the executed commands wander off the demonstrator's path by about that much
    (m, :class:`Perturbation`) until ``perturb_until`` (:data:`PERTURB_UNTIL`); the recorded
    actions are the demonstrator's."""
    script = make_script(env, rng, kind)
    if env.device == "handheld":
        env.set_grip_force(script.style.grip_force)
    noise = Perturbation(perturb, np.random.default_rng(rng.integers(2 ** 32))) if perturb > 0 else None
    offset = np.zeros(3)
    buf: dict = {}
    obs, info = env.observation(), env.info()
    record_frame(buf, env, obs, info, env.gripper_width(), rgb)
    max_time = max_time or env.task.spec.time_limit
    k = 0
    while True:
        if k % CHUNK_EVERY == 0:  # a new chunk at 10 Hz, as a policy with action step 3 sends them
            c = script.chunk(env.time)
            if c is None:
                break
            if noise is not None:
                times, poses, widths = c
                offset = noise.step(perturbation_scale(env, info, perturb_until))
                poses = poses.copy()
                poses[:, :3] += offset
                c = (times, poses, widths)
            env.set_action_chunk(*c)
        k += 1
        obs, _, term, trunc, info = env.step_frame()
        record_frame(buf, env, obs, info, env.desired_gripper(), rgb, offset)
        if term or trunc or env.time >= max_time:
            break
    return finish(buf), info, script


def record_replay(env, times: np.ndarray, poses6: np.ndarray, widths: np.ndarray, rgb: bool = False):
    """Command a recorded trajectory (absolute poses) as the desired trajectory, frame by frame."""
    buf: dict = {}
    obs, info = env.observation(), env.info()
    record_frame(buf, env, obs, info, float(widths[0]), rgb)
    horizon = 4
    for k in range(1, len(times)):
        j = slice(k, min(len(times), k + horizon))
        env.set_action_chunk(times[j], poses6[j], widths[j])
        obs, _, term, trunc, info = env.step_frame()
        record_frame(buf, env, obs, info, float(widths[k]), rgb)
        if term or trunc:
            break
    # let the final target settle, as a controller would hold it
    for _ in range(int(env.fps * 0.5)):
        if info["faulted"] or info["error"]:
            break
        obs, _, term, trunc, info = env.step_frame()
        record_frame(buf, env, obs, info, float(widths[-1]), rgb)
    return finish(buf), info
