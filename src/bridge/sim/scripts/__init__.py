"""The scripted demonstrators (a person with the handheld device, a teleoperator), one plan per task.

``make_script(env, rng, kind)`` builds the one for ``env``'s task; :mod:`.base` holds what they
share, :mod:`.battery` (battery and pipe) and :mod:`.pulley` the task plans.
"""

from __future__ import annotations

import numpy as np

from bridge.sim.scripts.base import Script
from bridge.sim.scripts.battery import BatteryScript
from bridge.sim.scripts.pulley import PulleyScript

KINDS = ("handheld", "teleop", "support", "eval")
SCRIPTS: dict[str, type[Script]] = {"battery": BatteryScript, "pipe": BatteryScript, "pulley": PulleyScript}


def make_script(env, rng: np.random.Generator, kind: str) -> Script:
    """The demonstrator of ``env``'s task (KeyError for a task without one: callers name the remedy)."""
    return SCRIPTS[env.task_name](env, rng, kind)


__all__ = ["KINDS", "SCRIPTS", "Script", "make_script"]
