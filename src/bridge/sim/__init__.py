"""MuJoCo benchmark of the paper's contact-rich tasks on a simulated Cartesian-impedance robot.

``make_env(task, obs_mode, image_size, seed, robot)`` builds one; importing this package also registers
``bridge/BatteryInsertion-v0``, ``bridge/PipeInsertion-v0`` and ``bridge/PulleyRouting-v0`` with
gymnasium (``gymnasium.make(id, robot="B")`` picks the robot).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

GYM_IDS = {"battery": "bridge/BatteryInsertion-v0", "pipe": "bridge/PipeInsertion-v0",
           "pulley": "bridge/PulleyRouting-v0"}


def make_env(task: str = "battery", obs_mode: str = "lowdim", image_size: int = 96, seed: int | None = None,
             robot: str | None = None, **kw):
    """``robot``: a name in ``bridge.sim.config.ROBOTS`` (None: the config's, by default "A")."""
    from bridge.sim.env import BridgeSimEnv

    return BridgeSimEnv(task=task, obs_mode=obs_mode, image_size=image_size, seed=seed, robot=robot, **kw)


def _register() -> None:
    try:
        import gymnasium
    except ImportError:  # pragma: no cover - the sim extra is not installed
        return
    from bridge.sim.tasks import TASKS

    for task, gid in GYM_IDS.items():
        if task in TASKS and gid not in gymnasium.registry:
            gymnasium.register(id=gid, entry_point="bridge.sim.env:BridgeSimEnv", kwargs={"task": task},
                               max_episode_steps=None)


_register()

__all__ = ["make_env", "GYM_IDS"]
