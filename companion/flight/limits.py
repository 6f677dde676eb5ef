"""What the autopilot itself will fly: its speed/acceleration parameters, per axis.

In offboard, PX4's position controller clamps the velocity it follows to MPC_XY_VEL_MAX,
MPC_Z_VEL_MAX_UP and MPC_Z_VEL_MAX_DN (and accelerations to MPC_ACC_*); ArduPilot guided
uses WPNAV_SPEED, WPNAV_SPEED_UP/DN and WPNAV_ACCEL (centimetres!). A plan faster than
these is not flown as planned, so we plan within them, vertical apart from horizontal.

`Limits` holds one set of bounds in SI units; `Limits.combine` takes the smallest of the
autopilot's (times a margin that leaves the controller room to correct errors), the user's
flags and a mission's DO_CHANGE_SPEED.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

# parameter name -> (Limits field, factor to SI)
PX4_PARAMS = {
    "MPC_XY_VEL_MAX": ("v_horizontal", 1.0),
    "MPC_Z_VEL_MAX_UP": ("v_up", 1.0),
    "MPC_Z_VEL_MAX_DN": ("v_down", 1.0),
    "MPC_ACC_HOR_MAX": ("a_horizontal", 1.0),
    "MPC_ACC_UP_MAX": ("a_up", 1.0),
    "MPC_ACC_DOWN_MAX": ("a_down", 1.0),
}
ARDUPILOT_PARAMS = {
    "WPNAV_SPEED": ("v_horizontal", 0.01),
    "WPNAV_SPEED_UP": ("v_up", 0.01),
    "WPNAV_SPEED_DN": ("v_down", 0.01),
    "WPNAV_ACCEL": ("a_horizontal", 0.01),
    "WPNAV_ACCEL_Z": ("a_up", 0.01),  # not in every version; vertical accel both ways
}

# The parameters' documented defaults, used when a read gets no answer (and said so).
PX4_DEFAULTS = {"MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
                "MPC_ACC_HOR_MAX": 5.0, "MPC_ACC_UP_MAX": 4.0, "MPC_ACC_DOWN_MAX": 3.0}
ARDUPILOT_DEFAULTS = {"WPNAV_SPEED": 1000.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0,
                      "WPNAV_ACCEL": 250.0, "WPNAV_ACCEL_Z": 100.0}

DEFAULT_MARGIN = 0.9  # plan at 90% of what the autopilot allows, so it can still correct errors


@dataclass(frozen=True)
class Limits:
    """Bounds in m/s and m/s^2; None = no bound from this source. Up/down are positive numbers."""

    v_horizontal: float | None = None
    v_up: float | None = None
    v_down: float | None = None
    a_horizontal: float | None = None
    a_up: float | None = None
    a_down: float | None = None
    jerk: float | None = None

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"limit {f.name}={v!r} must be a positive number (m/s, m/s^2) or None.")

    @classmethod
    def from_params(cls, autopilot: str, params: dict[str, float]) -> "Limits":
        """The autopilot's limits from its parameter values (names as PX4/ArduPilot spell them)."""
        table = PX4_PARAMS if autopilot == "px4" else ARDUPILOT_PARAMS
        values: dict[str, float] = {}
        for name, (field_name, scale) in table.items():
            v = params.get(name)
            if v is not None and math.isfinite(v) and v > 0:
                values[field_name] = float(v) * scale
        if autopilot != "px4" and "a_up" in values:
            values["a_down"] = values["a_up"]
        return cls(**values)

    def scaled(self, factor: float) -> "Limits":
        return replace(self, **{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name) * factor)
                               for f in fields(self)})

    def combine(self, *others: "Limits | None") -> "Limits":
        """Field-wise minimum, ignoring None."""
        out = {}
        for f in fields(self):
            vals = [getattr(x, f.name) for x in (self, *others) if x is not None and getattr(x, f.name) is not None]
            out[f.name] = min(vals) if vals else None
        return Limits(**out)

    def describe(self) -> str:
        def g(v, unit):
            return "-" if v is None else f"{v:.2f}{unit}"
        return (f"horizontal {g(self.v_horizontal, ' m/s')} / {g(self.a_horizontal, ' m/s^2')}, "
                f"up {g(self.v_up, ' m/s')} / {g(self.a_up, ' m/s^2')}, "
                f"down {g(self.v_down, ' m/s')} / {g(self.a_down, ' m/s^2')}")


def param_names(autopilot: str) -> list[str]:
    return list(PX4_PARAMS if autopilot == "px4" else ARDUPILOT_PARAMS)


def default_params(autopilot: str) -> dict[str, float]:
    return dict(PX4_DEFAULTS if autopilot == "px4" else ARDUPILOT_DEFAULTS)
