"""The paper's three tasks: name -> Task class."""

from bridge.sim.tasks.battery import BatteryTask

TASKS = {"battery": BatteryTask}
