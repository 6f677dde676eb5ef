"""Scripted MAVLink autopilot (PX4 / ArduPilot Copter personalities) for tests and `companion demo`."""
from companion.sim.autopilot import DEFAULT_ORIGIN, SimAutopilot
from companion.sim.faults import LinkFaults

__all__ = ["SimAutopilot", "LinkFaults", "DEFAULT_ORIGIN"]
