"""The speeds and accelerations a mission is flown at, and the ones never to exceed.

Two kinds of autopilot parameters, per axis (horizontal norm; climb and descent apart):

- mission settings, which the autopilot's own AUTO mode flies a mission at and which a pilot
  expects the mission to be flown at: PX4 MPC_XY_CRUISE, MPC_Z_V_AUTO_UP/DN, MPC_ACC_HOR,
  MPC_ACC_UP_MAX/DOWN_MAX, MPC_JERK_AUTO; ArduPilot WPNAV_SPEED, WPNAV_SPEED_UP/DN, WPNAV_ACCEL,
  WPNAV_ACCEL_Z (centimetres!), WPNAV_JERK (m/s^3);
- hard maxima, which PX4's controller clamps an offboard setpoint to: MPC_XY_VEL_MAX,
  MPC_Z_VEL_MAX_UP/DN, MPC_ACC_HOR_MAX, MPC_ACC_UP_MAX/DOWN_MAX, MPC_JERK_MAX. ArduPilot's guided
  mode has no separate set we can read: its WPNAV_* values are the ceiling too.

A plan is made at the mission settings; the user's flags and a mission's DO_CHANGE_SPEED
replace them (`Limits.override`), and the hard maxima times a margin (room for the controller
to correct errors) cap the result (`Limits.combine`). Every value remembers where it came from
(`Limits.sources`), so the status line can say which parameter set it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

# parameter name -> (Limits field, factor to SI)
PX4_MISSION = {
    "MPC_XY_CRUISE": ("v_horizontal", 1.0),
    "MPC_Z_V_AUTO_UP": ("v_up", 1.0),
    "MPC_Z_V_AUTO_DN": ("v_down", 1.0),
    "MPC_ACC_HOR": ("a_horizontal", 1.0),
    "MPC_ACC_UP_MAX": ("a_up", 1.0),
    "MPC_ACC_DOWN_MAX": ("a_down", 1.0),
    "MPC_JERK_AUTO": ("jerk", 1.0),
}
PX4_HARD = {
    "MPC_XY_VEL_MAX": ("v_horizontal", 1.0),
    "MPC_Z_VEL_MAX_UP": ("v_up", 1.0),
    "MPC_Z_VEL_MAX_DN": ("v_down", 1.0),
    "MPC_ACC_HOR_MAX": ("a_horizontal", 1.0),
    "MPC_ACC_UP_MAX": ("a_up", 1.0),
    "MPC_ACC_DOWN_MAX": ("a_down", 1.0),
    "MPC_JERK_MAX": ("jerk", 1.0),
}
ARDUPILOT_MISSION = {
    "WPNAV_SPEED": ("v_horizontal", 0.01),
    "WPNAV_SPEED_UP": ("v_up", 0.01),
    "WPNAV_SPEED_DN": ("v_down", 0.01),
    "WPNAV_ACCEL": ("a_horizontal", 0.01),
    "WPNAV_ACCEL_Z": ("a_up", 0.01),  # not in every version; vertical accel both ways
    "WPNAV_JERK": ("jerk", 1.0),      # m/s^3, not centimetres
}
ARDUPILOT_HARD = ARDUPILOT_MISSION
# kept for callers that read "the autopilot's limits" (PX4: its hard maxima)
PX4_PARAMS, ARDUPILOT_PARAMS = PX4_HARD, ARDUPILOT_HARD

# The parameters' documented defaults, used when a read gets no answer (and said so).
PX4_DEFAULTS = {"MPC_XY_CRUISE": 5.0, "MPC_Z_V_AUTO_UP": 3.0, "MPC_Z_V_AUTO_DN": 1.5, "MPC_ACC_HOR": 3.0,
                "MPC_JERK_AUTO": 4.0, "MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
                "MPC_ACC_HOR_MAX": 5.0, "MPC_ACC_UP_MAX": 4.0, "MPC_ACC_DOWN_MAX": 3.0, "MPC_JERK_MAX": 8.0}
ARDUPILOT_DEFAULTS = {"WPNAV_SPEED": 1000.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0,
                      "WPNAV_ACCEL": 250.0, "WPNAV_ACCEL_Z": 100.0, "WPNAV_JERK": 1.0}
# The heading rule AUTO follows, and its yaw limits (defaults of PX4 v1.17 / ArduCopter 4.x):
# PX4 MPC_YAW_MODE (0 towards the next waypoint, 1 towards home, 2 away from home, 3 along the
# trajectory, 4 towards the waypoint, yaw first), MPC_YAWRAUTO_MAX deg/s, MPC_YAWRAUTO_ACC deg/s^2;
# ArduPilot WP_YAW_BEHAVIOR (0 never change yaw, 1 face the next waypoint, 2 the same except in RTL,
# 3 along the GPS course), ATC_SLEW_YAW (centideg/s: how fast AUTO moves the yaw target),
# ATC_RATE_Y_MAX (deg/s, 0 = no limit), ATC_ACCEL_Y_MAX (centideg/s^2, 0 = no limit).
PX4_YAW_DEFAULTS = {"MPC_YAW_MODE": 0.0, "MPC_YAWRAUTO_MAX": 60.0, "MPC_YAWRAUTO_ACC": 20.0}
ARDUPILOT_YAW_DEFAULTS = {"WP_YAW_BEHAVIOR": 2.0, "ATC_SLEW_YAW": 6000.0, "ATC_RATE_Y_MAX": 0.0,
                          "ATC_ACCEL_Y_MAX": 27000.0}

DEFAULT_MARGIN = 0.9  # never plan above 90% of a hard maximum, so the controller can still correct errors
LIMIT_FIELDS = ("v_horizontal", "v_up", "v_down", "a_horizontal", "a_up", "a_down", "jerk")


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
    # field -> what set it ("MPC_XY_CRUISE", "0.9 x MPC_XY_VEL_MAX", "--vmax", "DO_CHANGE_SPEED")
    sources: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        for name in LIMIT_FIELDS:
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"limit {name}={v!r} must be a positive number (m/s, m/s^2) or None.")

    @classmethod
    def from_params(cls, autopilot: str, params: dict[str, float], kind: str = "hard") -> "Limits":
        """Limits from parameter values (names as PX4/ArduPilot spell them); kind "mission" for the
        mission settings, "hard" for the maxima."""
        table = param_table(autopilot, kind)
        values: dict[str, float] = {}
        sources: dict[str, str] = {}
        for name, (field_name, scale) in table.items():
            v = params.get(name)
            if v is not None and math.isfinite(v) and v > 0:
                values[field_name] = float(v) * scale
                sources[field_name] = name
        if autopilot != "px4" and "a_up" in values:
            values["a_down"] = values["a_up"]
            sources["a_down"] = sources["a_up"]
        return cls(**values, sources=sources)

    def scaled(self, factor: float) -> "Limits":
        return replace(self, **{n: (None if getattr(self, n) is None else getattr(self, n) * factor)
                                for n in LIMIT_FIELDS},
                       sources={n: (f"{factor:g} x {s}" if factor != 1 else s) for n, s in self.sources.items()})

    def combine(self, *others: "Limits | None") -> "Limits":
        """Field-wise minimum, ignoring None; each value keeps its source."""
        out, sources = {}, {}
        for n in LIMIT_FIELDS:
            cands = [x for x in (self, *others) if x is not None and getattr(x, n) is not None]
            if cands:
                best = min(cands, key=lambda x: getattr(x, n))
                out[n] = getattr(best, n)
                if n in best.sources:
                    sources[n] = best.sources[n]
            else:
                out[n] = None
        return Limits(**out, sources=sources)

    def override(self, other: "Limits | None", source: str | None = None) -> "Limits":
        """These limits with every value `other` sets replaced by it (user flags, DO_CHANGE_SPEED)."""
        if other is None:
            return self
        out = {n: (getattr(other, n) if getattr(other, n) is not None else getattr(self, n)) for n in LIMIT_FIELDS}
        sources = dict(self.sources)
        for n in LIMIT_FIELDS:
            if getattr(other, n) is not None:
                sources[n] = source or other.sources.get(n, "given")
        return Limits(**out, sources=sources)

    def capped(self, ceiling: "Limits | None") -> "Limits":
        """Every value this sets, lowered to the ceiling's where that is lower; unset stay unset."""
        if ceiling is None:
            return self
        out, sources = {}, dict(self.sources)
        for n in LIMIT_FIELDS:
            v, c = getattr(self, n), getattr(ceiling, n)
            out[n] = v if v is None or c is None or v <= c else c
            if v is not None and c is not None and c < v and n in ceiling.sources:
                sources[n] = ceiling.sources[n]
        return Limits(**out, sources=sources)

    def describe(self) -> str:
        def g(n, unit):
            v = getattr(self, n)
            if v is None:
                return "-"
            src = self.sources.get(n)
            return f"{v:.2f}{unit}" + (f" ({src})" if src else "")
        return (f"horizontal {g('v_horizontal', ' m/s')} / {g('a_horizontal', ' m/s^2')}, "
                f"up {g('v_up', ' m/s')} / {g('a_up', ' m/s^2')}, "
                f"down {g('v_down', ' m/s')} / {g('a_down', ' m/s^2')}, jerk {g('jerk', ' m/s^3')}")


def param_table(autopilot: str, kind: str = "hard") -> dict:
    if kind not in ("mission", "hard"):
        raise ValueError(f"limit kind {kind!r} is neither 'mission' nor 'hard'.")
    if autopilot == "px4":
        return PX4_MISSION if kind == "mission" else PX4_HARD
    return ARDUPILOT_MISSION if kind == "mission" else ARDUPILOT_HARD


# The airframe's linear drag per unit mass, where the autopilot knows it: PX4's SIH simulator
# (SITL) has SIH_KDV (N s/m) and SIH_MASS (kg). Optional: a real vehicle does not answer them.
DRAG_PARAMS = {"px4": ("SIH_KDV", "SIH_MASS"), "ardupilot": ()}


def param_names(autopilot: str) -> list[str]:
    """Every parameter the limits are read from (mission settings, hard maxima, the heading rule,
    the drag where known), once each."""
    yaw = PX4_YAW_DEFAULTS if autopilot == "px4" else ARDUPILOT_YAW_DEFAULTS
    return list(dict.fromkeys([*param_table(autopilot, "mission"), *param_table(autopilot, "hard"), *yaw,
                               *DRAG_PARAMS.get(autopilot, ())]))


def drag_feedforward(autopilot: str, params: dict[str, float], user: float | None = None) -> tuple[float, str]:
    """(c in 1/s, where it came from): the streamer adds c x velocity to the acceleration
    feed-forward, so the autopilot's velocity integrator need not carry the drag force. Carried,
    it points along the old leg after a corner and pushes the vehicle off the line for seconds
    (1.9 m on the survey's crossing leg in the calibrated simulator, 1.1 m with it compensated).
    The user's value wins; else SIH_KDV / SIH_MASS where the autopilot reports them; else 0."""
    if user is not None:
        return float(user), "--drag-ff"
    names = DRAG_PARAMS.get(autopilot, ())
    if len(names) == 2 and all(params.get(n) is not None and math.isfinite(params[n]) for n in names) \
            and params[names[1]] > 0 and params[names[0]] >= 0:
        return params[names[0]] / params[names[1]], f"{names[0]} / {names[1]}"
    return 0.0, "unknown drag: none"


def flight_limits(autopilot: str, params: dict[str, float], user: "Limits | None" = None,
                  margin: float = DEFAULT_MARGIN) -> tuple["Limits", "Limits"]:
    """(limits to plan at, ceiling). The mission settings (what AUTO flies; never above the hard
    maxima) where the user gave no flag; a flag replaces its setting but stays under margin x the
    hard maximum, which is also the ceiling a mission's DO_CHANGE_SPEED may reach."""
    hard = Limits.from_params(autopilot, params, "hard")
    ceiling = hard.scaled(margin)
    mission = Limits.from_params(autopilot, params, "mission").capped(hard)
    return mission.override(user.capped(ceiling) if user is not None else None), ceiling


def default_params(autopilot: str) -> dict[str, float]:
    """Documented defaults of the parameters read (the optional drag parameters have none)."""
    if autopilot == "px4":
        return {**PX4_DEFAULTS, **PX4_YAW_DEFAULTS}
    return {**ARDUPILOT_DEFAULTS, **ARDUPILOT_YAW_DEFAULTS}


PX4_YAW_MODES = {0: "next_waypoint", 1: "home", 2: "away_from_home", 3: "along_track", 4: "next_waypoint"}
ARDUPILOT_YAW_BEHAVIORS = {0: "hold", 1: "next_waypoint", 2: "next_waypoint", 3: "along_track"}
RULE_WORDS = {"next_waypoint": "towards the next waypoint", "home": "towards home",
              "away_from_home": "away from home", "along_track": "along the track", "hold": "unchanged"}


@dataclass(frozen=True)
class HeadingRule:
    """How AUTO chooses the heading on this autopilot, and how fast it may turn.

    mode: next_waypoint | home | away_from_home | along_track | hold; param4: whether a
    waypoint's param4 (an absolute heading, NaN = the mode) is honoured (PX4 yes, ArduCopter no:
    it uses CONDITION_YAW); rate in rad/s, acc in rad/s^2."""

    autopilot: str = "px4"
    mode: str = "next_waypoint"
    param4: bool = True
    rate: float = math.radians(60.0)
    acc: float = math.radians(20.0)
    source: str = "MPC_YAW_MODE 0, MPC_YAWRAUTO_MAX 60, MPC_YAWRAUTO_ACC 20"

    def describe(self) -> str:
        p4 = "param4 headings honoured" if self.param4 else "param4 ignored"
        return (f"{RULE_WORDS.get(self.mode, self.mode)} ({p4}), at most {math.degrees(self.rate):.0f} deg/s and "
                f"{math.degrees(self.acc):.0f} deg/s^2 ({self.source})")


def heading_rule(autopilot: str, params: dict[str, float]) -> HeadingRule:
    """The heading rule from the autopilot's parameters (documented defaults where absent)."""
    p = {**default_params(autopilot), **{k: v for k, v in params.items() if v is not None and math.isfinite(v)}}
    if autopilot == "px4":
        mode = int(p["MPC_YAW_MODE"])
        rate, acc = p["MPC_YAWRAUTO_MAX"], p["MPC_YAWRAUTO_ACC"]
        rate = rate if rate > 0 else PX4_YAW_DEFAULTS["MPC_YAWRAUTO_MAX"]
        acc = acc if acc > 0 else PX4_YAW_DEFAULTS["MPC_YAWRAUTO_ACC"]
        return HeadingRule("px4", PX4_YAW_MODES.get(mode, "next_waypoint"), True, math.radians(rate),
                           math.radians(acc), f"MPC_YAW_MODE {mode}, MPC_YAWRAUTO_MAX {rate:g}, MPC_YAWRAUTO_ACC {acc:g}")
    beh = int(p["WP_YAW_BEHAVIOR"])
    slew = p["ATC_SLEW_YAW"] * 0.01
    rmax = p["ATC_RATE_Y_MAX"]
    rate = min(slew, rmax) if rmax > 0 else slew
    acc = p["ATC_ACCEL_Y_MAX"] * 0.01
    acc_src = f"ATC_ACCEL_Y_MAX {p['ATC_ACCEL_Y_MAX']:g}"
    if acc <= 0:   # 0 disables ArduPilot's limit: plan at its documented default instead
        acc, acc_src = ARDUPILOT_YAW_DEFAULTS["ATC_ACCEL_Y_MAX"] * 0.01, "ATC_ACCEL_Y_MAX 0 (off): 27000 assumed"
    # ArduPilot's attitude controller follows a yaw target slewing at exactly ATC_SLEW_YAW with a
    # rate overshoot (p99 70-72 deg/s at 60 in the simulator's fitted yaw loop, up to 74.5 under
    # load; no ArduPilot log to calibrate it against): DEFAULT_MARGIN of it, as for the linear
    # maxima, keeps the flown rate at the slew (p99 ~62) with room to correct
    rate *= DEFAULT_MARGIN
    return HeadingRule("ardupilot", ARDUPILOT_YAW_BEHAVIORS.get(beh, "next_waypoint"), False,
                       math.radians(max(rate, 1.0)), math.radians(acc),
                       f"WP_YAW_BEHAVIOR {beh}, {DEFAULT_MARGIN:g} x ATC_SLEW_YAW {p['ATC_SLEW_YAW']:g} / ATC_RATE_Y_MAX {rmax:g}, {acc_src}")
