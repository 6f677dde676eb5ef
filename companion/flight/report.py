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

    @property
    def all_reached(self) -> bool:
        return bool(self.waypoints) and all(w.reached for w in self.waypoints)

    def summary(self) -> str:
        n_ok = sum(w.reached for w in self.waypoints)
        rms = "-" if self.tracking_rms_m is None else f"{self.tracking_rms_m:.2f} m"
        pt = "-" if self.planning_time_s is None else f"{self.planning_time_s * 1e3:.1f} ms"
        return (f"{'completed' if self.completed else 'stopped'}: {self.stop_reason} | waypoints reached "
                f"{n_ok}/{len(self.waypoints)} | tracking RMS {rms} | planning {pt} with {self.allocator_flown or '-'}"
                f"{f' | time dilation {self.time_dilation_s:.1f} s' if self.time_dilation_s >= 0.05 else ''}"
                f"{' | failsafe seen' if self.failsafe_seen else ''}")
