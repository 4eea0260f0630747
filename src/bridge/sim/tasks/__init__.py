"""The paper's tasks: name -> Task class (pulley routing: see docs/sim.md)."""

from bridge.sim.tasks.battery import BatteryTask
from bridge.sim.tasks.pipe import PipeTask
from bridge.sim.tasks.pulley import PulleyTask

TASKS = {"battery": BatteryTask, "pipe": PipeTask, "pulley": PulleyTask}
