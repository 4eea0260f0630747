"""Run a scripted demonstrator (or a fixed trajectory) in an env and collect the frames."""

from __future__ import annotations

import numpy as np

from bridge.sim.scripted import make_script

CHUNK_EVERY = 3  # frames between scripted chunks


def record_frame(buf: dict, env, obs: dict, info: dict, cmd_width: float, rgb: bool) -> None:
    buf.setdefault("robot0_eef_pos", []).append(obs["robot0_eef_pos"])
    buf.setdefault("robot0_eef_rot_axis_angle", []).append(obs["robot0_eef_rot_axis_angle"])
    buf.setdefault("robot0_gripper_width", []).append(obs["robot0_gripper_width"])
    buf.setdefault("robot0_eef_force", []).append(obs["robot0_eef_force"])
    buf.setdefault("scene_state", []).append(obs["scene_state"])
    buf.setdefault("support_label", []).append(info["phase"])
    buf.setdefault("timestamp", []).append(obs["timestamp"])
    buf.setdefault("action", []).append(np.r_[info["desired_pose"], cmd_width])
    buf.setdefault("contact_force", []).append(info["contact_force"])
    if rgb:
        buf.setdefault("camera0_rgb", []).append(obs["camera0_rgb"] if "camera0_rgb" in obs else env.render_camera())


def finish(buf: dict) -> dict[str, np.ndarray]:
    out = {}
    for k, v in buf.items():
        a = np.asarray(v)
        if k == "timestamp":
            out[k] = a.astype(np.float64)
        elif k == "support_label":
            out[k] = a.astype(np.uint8)
        elif k == "camera0_rgb":
            out[k] = a.astype(np.uint8)
        else:
            out[k] = a.astype(np.float32)
    return out


def run_script(env, rng: np.random.Generator, kind: str, rgb: bool = False, max_time: float | None = None):
    """One scripted episode from the env's current (just reset) state; returns (frames, final info)."""
    script = make_script(env, rng, kind)
    if env.device == "handheld":
        env.set_grip_force(script.style.grip_force)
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
            env.set_action_chunk(*c)
        k += 1
        obs, _, term, trunc, info = env.step_frame()
        record_frame(buf, env, obs, info, env.desired_gripper(), rgb)
        if term or trunc or env.time >= max_time:
            break
    return finish(buf), info, script


def replay(env, times: np.ndarray, poses6: np.ndarray, widths: np.ndarray, rgb: bool = False):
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
