"""What a run reports: the waypoints reached, tracking, planning, the allocator flown, why it
stopped (FlightReport.summary() is the one line the CLI prints)."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class WaypointResult:
    seq: int
    position: tuple[float, float, float]
    acceptance_radius: float
    closest_m: float
    reached: bool


@dataclass
class ActionResult:
    """One mission action as carried out: when (plan time: due and sent), where the vehicle was, the answer."""

    seq: int
    name: str
    occurrence: int                       # DO_JUMP lap (0: first pass)
    due_t: float
    sent_t: float
    position: tuple[float, float, float]  # NED when sent
    component: int | None                 # who it was sent to (None: not sent, flown by the yaw setpoint)
    result: str                           # ACCEPTED | DENIED | UNSUPPORTED | FAILED | TEMPORARILY_REJECTED | no answer | ...
    attempts: int

    @property
    def ok(self) -> bool:
        return self.result == "ACCEPTED" or self.component is None

    def describe(self) -> str:
        lap = f" lap {self.occurrence + 1}" if self.occurrence else ""
        to = "" if self.component is None else f" to component {self.component}"
        n, e, d = self.position
        tries = f", {self.attempts} tries" if self.attempts > 1 else ""
        return (f"item {self.seq} {self.name}{lap} at {self.sent_t:.1f} s (due {self.due_t:.1f} s), "
                f"N {n:.1f} E {e:.1f} alt {-d:.1f} m{to}: {self.result}{tries}")


@dataclass
class FlightReport:
    autopilot: str | None = None
    sysid: int | None = None
    mission_items: int = 0
    waypoints: list[WaypointResult] = field(default_factory=list)
    tracking_rms_m: float | None = None
    tracking_max_m: float | None = None
    planning_time_s: float | None = None
    planned_duration_s: float | None = None
    stop_and_go_s: float | None = None          # the same route on the drawn lines, stopping at every point
    corridor_deviation_m: float | None = None   # the plan's farthest point from the drawn lines (outside spheres)
    flown_deviation_m: float | None = None      # the vehicle's (its reported position), first to last waypoint
    allocator_requested: str = ""
    allocator_flown: str = ""
    stop_reason: str = ""
    completed: bool = False
    failsafe_seen: bool = False
    end_action: str | None = None
    replans: int = 0
    time_dilation_s: float = 0.0        # seconds the plan clock was slowed for a lagging vehicle
    clock_rate_min: float = 1.0         # the slowest it ran (1: never slowed)
    setpoints_sent: int = 0
    notes: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    actions: list[ActionResult] = field(default_factory=list)   # every mission action, in the order sent
    skipped_actions: list[str] = field(default_factory=list)    # actions a "go to item k" jumped over (and why)
    pauses: int = 0                     # the pilot's HOLD/LOITER pauses resumed or not
    current_item: int | None = None     # the mission item flown to last (what MISSION_CURRENT was kept on)

    @property
    def all_reached(self) -> bool:
        return bool(self.waypoints) and all(w.reached for w in self.waypoints)

    def summary(self) -> str:
        n_ok = sum(w.reached for w in self.waypoints)
        rms = "-" if self.tracking_rms_m is None else f"{self.tracking_rms_m:.2f} m"
        pt = "-" if self.planning_time_s is None else f"{self.planning_time_s * 1e3:.1f} ms"
        return (f"{'completed' if self.completed else 'stopped'}: {self.stop_reason} | waypoints reached "
                f"{n_ok}/{len(self.waypoints)} | tracking RMS {rms} | planning {pt} with {self.allocator_flown or '-'}"
                f"{f' | flew {self.flown_deviation_m:.1f} m off the lines at most' if self.flown_deviation_m is not None else ''}"
                f"{f' | time dilation {self.time_dilation_s:.1f} s' if self.time_dilation_s >= 0.05 else ''}"
                f"{f' | actions {sum(a.ok for a in self.actions)}/{len(self.actions)} done' if self.actions else ''}"
                f"{f' | {len(self.skipped_actions)} skipped' if self.skipped_actions else ''}"
                f"{' | failsafe seen' if self.failsafe_seen else ''}")
