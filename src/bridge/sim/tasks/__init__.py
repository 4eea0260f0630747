"""The paper's tasks: name -> Task class (pulley routing: see docs/sim.md)."""

from bridge.sim.tasks.battery import BatteryTask
from bridge.sim.tasks.pipe import PipeTask

TASKS = {"battery": BatteryTask, "pipe": PipeTask}
