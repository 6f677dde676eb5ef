"""Replay report: what was flown (from a log) next to what each allocator would plan.

`write_report(log, offline, out_dir)` writes report.md and PNGs:

- map.png        planned trajectories (one line per allocator) and the flown path, top-down,
                 in local metres about home (north up, east right);
- speed.png      speed over time, planned per allocator and flown (from the log), and altitude;
- allocation.png seconds given to each segment by each allocator;
and the cost table (companion.logs.offline). Either side may be missing: a log without a mission
still gets its flown path and modes, a mission file without a log its plans.

Plots are drawn on matplotlib Figure objects with the Agg canvas, not pyplot, so nothing
global (backend, open figures) changes in a process that imports this module.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from companion.logs.flightlog import FlightLog, LogError
from companion.logs.offline import OfflinePlan
from companion.mission.geodesy import LocalProjection

FIG_SIZE_IN = (8.0, 6.0)
FIG_DPI = 100          # every PNG is 800 x 600 pixels
SAMPLE_HZ = 10.0
# modes in which the autopilot follows the mission or an offboard/guided companion
MISSION_MODES = {"AUTO", "MISSION", "OFFBOARD", "GUIDED"}
_COLORS = {"tvp": "tab:blue", "bgd": "tab:orange", "optimal": "tab:green", "learned": "tab:red",
           "learned+refine": "tab:purple"}


@dataclass
class FlownData:
    t: np.ndarray          # seconds from the start of the mission phase (or the log)
    ned: np.ndarray        # (K, 3) in the plan's local frame
    speed: np.ndarray      # (K,) m/s
    source: str
    t0: float              # epoch seconds of t = 0
    phase: str             # what t = 0 is


@dataclass
class ActionMatch:
    """A mission action and the logged command that carried it out (None: the vehicle never got it)."""

    seq: int
    name: str
    occurrence: int
    planned_t: float           # on the re-plan's timeline
    received_t: float | None   # log time, seconds from the log's start
    result: str | None         # the ack's MAV_RESULT name, if logged


def _same_params(a, b) -> bool:
    for x, y in zip(a, b):
        if math.isnan(x) or math.isnan(y):
            if not (math.isnan(x) and math.isnan(y)):
                return False
        elif abs(x - y) > 1e-3 * max(1.0, abs(x)):
            return False
    return True


def compare_actions(log: FlightLog, offline: OfflinePlan | None) -> tuple[list[ActionMatch], list]:
    """(each mission action with the command that carried it out, commands of action kinds the mission
    does not explain). A command matches an action with the same command id and param1..4, in order."""
    from companion.mavlink.dialect import mavlink
    from companion.mission.actions import kind_of
    res = next((r for r in offline.results if r.ok), None) if offline is not None else None
    cmds = [c for c in log.commands if kind_of(c.command) is not None]
    used: set[int] = set()
    out: list[ActionMatch] = []
    cursor = -math.inf
    for s in (res.actions if res is not None else []):
        a, it = s.action, s.action.item
        if not a.sent_to_vehicle:
            continue
        want = (it.param1, it.param2, it.param3, it.param4)
        k = next((k for k, c in enumerate(cmds) if k not in used and c.command == it.command and c.t >= cursor
                  and _same_params(want, c.params[:4])), None)
        if k is None:
            out.append(ActionMatch(it.seq, a.name, a.occurrence, s.t, None, None))
            continue
        used.add(k)
        c = cmds[k]
        cursor = c.t
        name = None
        if c.result is not None:
            entry = mavlink.enums["MAV_RESULT"].get(c.result)
            name = entry.name.removeprefix("MAV_RESULT_") if entry is not None else str(c.result)
        out.append(ActionMatch(it.seq, a.name, a.occurrence, s.t, c.t - log.start_time, name))
    extra = [c for k, c in enumerate(cmds) if k not in used]
    return out, extra


def actions_lines(matches: list[ActionMatch], extra: list, log: FlightLog) -> list[str]:
    lines = []
    for m in matches:
        lap = f" lap {m.occurrence + 1}" if m.occurrence else ""
        got = ("NOT received" if m.received_t is None else
               f"received {m.received_t:.1f} s into the log" + (f" ({m.result})" if m.result else ""))
        lines.append(f"item {m.seq} {m.name}{lap}, planned at {m.planned_t:.1f} s: {got}")
    for c in extra:
        from companion.mission.actions import ACTION_NAMES
        lines.append(f"{ACTION_NAMES.get(c.command, c.command)} ({', '.join(f'{v:g}' for v in c.params[:4])}) "
                     f"received {c.t - log.start_time:.1f} s into the log: not in the mission")
    return lines


def flown_data(log: FlightLog, origin: tuple[float, float, float] | None) -> FlownData:
    """The flown path in the local frame about `origin` (None: as logged), timed from the first
    armed entry into a mission/offboard/guided mode."""
    t, ned, source = log.flown_path(LocalProjection(*origin) if origin is not None else None)
    track = log.local if source == "LOCAL_POSITION_NED" else log.global_
    speed = np.linalg.norm(np.column_stack([track["vx"], track["vy"], track["vz"]]), axis=1)
    entry = next((m for m in log.modes if m.mode in MISSION_MODES and m.armed), None)
    t0, phase = (entry.t, f"entry into {entry.mode}") if entry else (float(t[0]), "start of the log")
    return FlownData(t=t - t0, ned=ned, speed=speed, source=source, t0=t0, phase=phase)


def _figure():
    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=FIG_DPI)  # no bbox_inches="tight": the pixel size stays fixed
    return path


def _plan_samples(result):
    t, p, v, _ = result.plan.sample(SAMPLE_HZ)
    return t, p, np.linalg.norm(v, axis=1)


def plot_map(path: Path, offline: OfflinePlan | None, flown: FlownData | None, title: str = "",
             sim: FlownData | None = None) -> Path:
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    if flown is not None:
        ax.plot(flown.ned[:, 1], flown.ned[:, 0], color="black", lw=1.0, alpha=0.7,
                label=f"flown ({flown.source})")
    if sim is not None:
        ax.plot(sim.ned[:, 1], sim.ned[:, 0], color="tab:cyan", lw=1.5, ls="--", label="flown again in the sim")
    if offline is not None:
        for r in offline.results:
            if r.ok:
                _, p, _ = _plan_samples(r)
                ax.plot(p[:, 1], p[:, 0], lw=1.2, color=_COLORS.get(r.allocator), label=f"planned: {r.allocator}")
        pts = np.array([tg.position for tg in offline.route.targets])
        if len(pts):
            ax.scatter(pts[:, 1], pts[:, 0], s=18, color="gray", zorder=5, label="route points")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_title(title or "planned vs flown (local frame about home)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def plot_speed(path: Path, offline: OfflinePlan | None, flown: FlownData | None, sim: FlownData | None = None) -> Path:
    fig = _figure()
    ax, az = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    for track, colour, label in ((flown, "black", "flown"), (sim, "tab:cyan", "sim")):
        if track is not None:
            ax.plot(track.t, track.speed, color=colour, lw=1.0, alpha=0.7, label=label)
            az.plot(track.t, -track.ned[:, 2], color=colour, lw=1.0, alpha=0.7, label=label)
    if offline is not None:
        for r in offline.results:
            if r.ok:
                t, p, s = _plan_samples(r)
                ax.plot(t, s, lw=1.2, color=_COLORS.get(r.allocator), label=r.allocator)
                az.plot(t, -p[:, 2], lw=1.2, color=_COLORS.get(r.allocator), label=r.allocator)
    ax.set_ylabel("speed [m/s]")
    az.set_ylabel("height above home [m]")
    az.set_xlabel("time [s]" + (f" from {flown.phase}" if flown is not None else ""))
    for a in (ax, az):
        a.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def plot_allocation(path: Path, offline: OfflinePlan) -> Path:
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    ok = [r for r in offline.results if r.ok]
    width = 0.8 / max(len(ok), 1)
    for k, r in enumerate(ok):
        d = r.durations
        ax.bar(np.arange(len(d)) + (k - (len(ok) - 1) / 2) * width, d, width=width,
               color=_COLORS.get(r.allocator), label=f"{r.allocator} (T = {r.total_time:.1f} s)")
    ax.set_xlabel("segment (legs one after another)")
    ax.set_ylabel("duration [s]")
    ax.set_title("time given to each segment, after feasibility scaling")
    ax.grid(True, axis="y", alpha=0.3)
    if ok:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def waypoint_misses(offline: OfflinePlan, flown: FlownData) -> list[tuple[int, float]]:
    """(mission seq, closest distance of the flown path to that route point) per point."""
    out = []
    for tg in offline.route.targets:
        if tg.seq < 0:
            continue
        out.append((tg.seq, float(np.min(np.linalg.norm(flown.ned - tg.position, axis=1)))))
    return out


def _md_table(offline: OfflinePlan) -> list[str]:
    rows = ["| allocator | flown | segments | total time [s] | cost J | peak speed [m/s] | peak accel [m/s²] | plan time [ms] |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in offline.results:
        if not r.ok:
            rows.append(f"| {r.allocator} | failed: {r.error} | | | | | | |")
            continue
        rows.append(f"| {r.allocator} | {r.plan.allocator_flown} | {r.segments} | {r.total_time:.2f} | {r.cost:.4g} | "
                    f"{r.peak_speed:.2f} | {r.peak_acceleration:.2f} | {r.plan.planning_time_s * 1e3:.1f} |")
    return rows


def write_report(out_dir: str | Path, *, log: FlightLog | None = None, offline: OfflinePlan | None = None,
                 title: str = "Replay", sim=None) -> Path:
    """Write report.md and its PNGs into out_dir; returns the report's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", ""]
    flown = None
    if log is not None:
        origin = offline.origin if offline is not None else _log_origin(log)
        lines += [f"Log: `{log.path}` ({log.kind}, segment {log.segment + 1} of {max(len(log.segments), 1)}), "
                  f"{log.duration:.1f} s, vehicle {log.vehicle}, autopilot {log.autopilot or 'unknown'}, "
                  f"MAVLink versions {dict(sorted(log.mavlink_versions.items()))}.", ""]
        if log.modes:
            lines.append("Modes: " + ", ".join(f"{m.t - log.start_time:.0f} s {m.mode}{' (armed)' if m.armed else ''}"
                                               for m in log.modes[:40]) + ("" if len(log.modes) <= 40 else ", ..."))
            lines.append("")
        try:
            flown = flown_data(log, origin)
        except LogError as e:
            lines += [f"No flown path: {e}", ""]
        if flown is not None:
            length = float(np.sum(np.linalg.norm(np.diff(flown.ned, axis=0), axis=1)))
            ext = flown.ned.max(0) - flown.ned.min(0)
            lines += [f"Flown path ({flown.source}): {len(flown.t)} samples over {flown.t[-1] - flown.t[0]:.1f} s, "
                      f"{length:.0f} m long, extent N {ext[0]:.1f} m x E {ext[1]:.1f} m x D {ext[2]:.1f} m; "
                      f"time 0 = {flown.phase}. Peak logged speed {flown.speed.max():.2f} m/s.", ""]
        if log.warnings:
            lines += ["Log warnings:", ""] + [f"- {w}" for w in log.warnings] + [""]
    if offline is not None:
        m = offline.mission
        lines += [f"Mission: {len(m)} items from {m.source}; autopilot conventions: {offline.autopilot}; "
                  f"{len(offline.route.legs)} leg(s), ends with {offline.route.end_action}. "
                  f"Limits: {offline.limits.describe()}.", ""]
        lines += ["## Plans", "", "Cost J is at TVP's total time per leg (before feasibility scaling), so "
                  "allocators compare at equal time; total time is after scaling to the limits.", ""]
        lines += _md_table(offline) + [""]
        if offline.notes:
            lines += ["Notes:", ""] + [f"- {n}" for n in offline.notes] + [""]
        matches, extra = compare_actions(log, offline) if log is not None else ([], [])
        if matches or extra:
            lines += ["## Mission actions", "", "Each action of the mission (camera, gimbal, servo, ROI) and the "
                      "COMMAND_LONG/INT (or PX4 vehicle_command) in the log that carried it out:", ""]
            lines += [f"- {line}" for line in actions_lines(matches, extra, log)] + [""]
        if flown is not None:
            misses = waypoint_misses(offline, flown)
            if misses:
                worst = max(misses, key=lambda x: x[1])
                lines += [f"Closest approach of the flown path to the route points: median "
                          f"{np.median([d for _, d in misses]):.1f} m, worst {worst[1]:.1f} m (item {worst[0]}).", ""]
        plot_allocation(out / "allocation.png", offline)
    sim_track = None
    if sim is not None:
        lines += ["## Flown again in the simulated autopilot", "", sim.summary().replace("\n", "  \n"), "",
                  f"The companion's own log of that flight: `{sim.tlog}`.", ""]
        if sim.comparison.get("note"):
            lines += [f"Note: {sim.comparison['note']}.", ""]
        try:
            sim_track = flown_data(sim.log, (offline.origin if offline is not None else None) or log.home)
        except LogError as e:
            lines += [f"No sim track: {e}", ""]
    plot_map(out / "map.png", offline, flown, sim=sim_track)
    plot_speed(out / "speed.png", offline, flown, sim=sim_track)
    lines += ["## Figures", "", "![planned vs flown](map.png)", "", "![speed and height](speed.png)", ""]
    if offline is not None:
        lines += ["![per-segment time allocation](allocation.png)", ""]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


def _log_origin(log: FlightLog):
    if log.home is not None:
        return log.home
    if log.global_ is not None and len(log.global_):
        g = log.global_
        return float(g["lat"][0]), float(g["lon"][0]), float(g["alt"][0] - g["relative_alt"][0])
    return None  # local positions only: they are shown in the EKF-origin frame


__all__ = ["write_report", "flown_data", "plot_map", "plot_speed", "plot_allocation", "waypoint_misses",
           "FIG_SIZE_IN", "FIG_DPI"]
