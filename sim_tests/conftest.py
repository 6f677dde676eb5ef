"""Shared pieces of the end-to-end tests: the simulated autopilot, real GCS clients, the
companion running in a thread, and checks against the simulator's ground truth (not the
companion's own report).

Clock. The simulated autopilot and the companion share one clock (companion/clock.py). Tests fly
on the simulator's own clock at SIM_RATE simulated seconds per wall second (4; 2 when pytest-xdist
runs more workers than there are cores: companion/clock.rate_for_tests) unless marked
`wallclock`: the same assertions, the same missions, in a fraction of the wall time. Scaling is
conservative for anything measured in flight time: the CPU work of planning, downloading and
checking takes the same wall time, so the vehicle sees it take SIM_RATE times longer. (The 5 s
planning budget is the companion computer's own seconds, perf_counter, on either clock: it bounds
the computer's work, not flight time, and the app's wait on the plan was in wall seconds already.)
Real time (`@pytest.mark.wallclock`) is kept where wall-clock timing is the subject:
- test_e2e_faults.py: link loss, outages, the watchdog, the pilot's takeover, a planner
  exception (timeouts and failsafes against a real-time peer);
- test_e2e_pilot.py's three-minute mission over a link losing 20 % each way, and its "go to
  item k re-planned within 1 s" (the reaction time is the subject);
- test_clock_equivalence.py, which flies the same mission on both clocks itself;
- test_e2e_pilot.py's re-upload mid-flight by MAVProxy: its upload is a wall-clock subprocess
  that must land while the vehicle is between given waypoints (at 4x, MAVProxy's start-up on a
  slow machine let the vehicle reach the moved last waypoint first);
- test_e2e_actions.py's MAVProxy fence load mid-flight, for the same reason (with four workers
  MAVProxy's start-up let the flight end first), and its "held within 2 s" is a reaction time.
  (Since 2026-12-22 MAVProxy connects before these flights and the command is typed on its
  console, MavproxyConsole: its start-up is no longer inside the flight's window.)
Of these, `reaction` marks the tests that time how soon the companion answers, within 2 s or
less (a go-to's re-plan, a new upload or fence noticed, the stream ending at a takeover): a
companion computer has its cores to itself, so .ci/test runs them apart, one per core. Beside
three other flights on two cores a go-to's 0.27 s re-plan took 1.6 s (2026-12-22).
(test_demo.py runs `companion demo` in its own process, as a user does: the wall clock by nature.)
Real GCS clients in their own processes (MAVProxy, mavsdk_server) keep the wall clock; they only
upload (their retries are slower than the simulator's, never faster), so the flights after their
uploads run scaled.
Every test's clock, scaled or wall, is paced (companion/clock.py): a pause of the whole test
process by the OS (another test worker or a CI neighbour took the CPU) is left off the clock,
because at 4x a 0.3 s pause would be 1.2 s without setpoints or positions, which no vehicle sees
from this cause. A thread that holds the GIL and computes is not a pause: that stall still counts,
as it would on a companion computer. On a vehicle the clock is never paced."""
from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from companion import clock
from companion.mission.model import MissionItem
from companion.sim import DEFAULT_ORIGIN, SimAutopilot
from companion.sim.geo import latlon_to_ned

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
LAT, LON, GROUND = DEFAULT_ORIGIN

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def shared_file(rel: str) -> Path:
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"{p} is absent: the real mission files live in ../shared/data next to the repository")
    return p


def offset(north: float, east: float) -> tuple[float, float]:
    """lat/lon `north`, `east` metres from the default origin (small offsets)."""
    return (LAT + math.degrees(north / 6371000.0),
            LON + math.degrees(east / (6371000.0 * math.cos(math.radians(LAT)))))


def short_mission(autopilot: str, *, alt: float = 5.0, legs=((12.0, 0.0), (12.0, 10.0)), end: int = 20,
                  origin=(LAT, LON)) -> list[MissionItem]:
    """Takeoff, a few waypoints metres apart, then RTL (or LAND/none): a flight of ~15 s."""
    items = [MissionItem(0, 3, 22, x=origin[0], y=origin[1], z=alt)]
    for n, e in legs:
        la, lo = offset(n, e)
        items.append(MissionItem(len(items), 3, 16, param2=2.0, x=la, y=lo, z=alt))
    if end == 21:      # NAV_LAND carries a position (PX4 refuses it in MAV_FRAME_MISSION): land at the last point
        items.append(MissionItem(len(items), 3, 21, x=items[-1].x, y=items[-1].y, z=0.0))
    elif end:
        items.append(MissionItem(len(items), 2, end))
    if autopilot == "ardupilot":
        items = [MissionItem(0, 0, 16, x=origin[0], y=origin[1], z=GROUND)] + [it.with_seq(i + 1) for i, it in enumerate(items)]
    return items


def sim_for(autopilot: str, **kw) -> SimAutopilot:
    # RTL altitudes low enough that the end state comes within seconds; ArduPilot's vertical
    # acceleration raised from 1 m/s^2 so its flights stay short
    params = {"RTL_RETURN_ALT": 6.0} if autopilot == "px4" else {"RTL_ALT": 600.0, "WPNAV_ACCEL_Z": 250.0}
    params.update(kw.pop("params", {}))
    kw.setdefault("ekf_settle_s", 1.0)
    return SimAutopilot(autopilot, params=params, **kw)


SIM_RATE = clock.rate_for_tests()   # 4x; 2x when xdist runs more workers than cores (clock.py)


@pytest.fixture(autouse=True)
def sim_clock(request):
    """The test's clock: SIM_RATE x real time, or the wall clock for tests marked wallclock; paced."""
    rate = 1.0 if request.node.get_closest_marker("wallclock") else SIM_RATE
    with clock.scaled(rate, paced=True):
        yield rate


@pytest.fixture(params=["px4", "ardupilot"])
def autopilot(request) -> str:
    return request.param


# ---------------------------------------------------------------- the companion in a thread
@dataclass
class Flight:
    sim: SimAutopilot
    app: object
    thread: threading.Thread
    lines: list = field(default_factory=list)
    t0: float = field(default_factory=clock.monotonic)

    def wait_line(self, text: str, timeout: float) -> str | None:
        end = clock.monotonic() + timeout
        while clock.monotonic() < end:
            for _, l in list(self.lines):
                if text in l:
                    return l
            if not self.thread.is_alive():
                break
            clock.sleep(0.05)
        return next((l for _, l in list(self.lines) if text in l), None)

    def finish(self, timeout: float):
        self.thread.join(clock.wall(timeout))
        if self.thread.is_alive():
            self.app.stop("test timeout")
            self.thread.join(clock.wall(10))
            raise AssertionError(f"companion did not finish within {timeout:.0f} s; last lines: {self.lines[-8:]}")
        return self.app.report

    def transcript(self) -> str:
        return "\n".join(f"[{t:6.2f}] {l}" for t, l in self.lines)


def start_companion(sim: SimAutopilot, **cfg) -> Flight:
    from companion.flight.app import Companion, CompanionConfig
    cfg.setdefault("connect", sim.url("onboard"))
    cfg.setdefault("allocator", "timeopt")  # what the product flies by default
    cfg.setdefault("arm", True)
    lines: list = []
    t0 = clock.monotonic()
    app = Companion(CompanionConfig(**cfg), status=lambda l: lines.append((clock.monotonic() - t0, l)))
    th = threading.Thread(target=app.run, name="companion", daemon=True)
    fl = Flight(sim, app, th, lines, t0)
    th.start()
    return fl


# ---------------------------------------------------------------- ground truth checks
def waypoints_ned(sim: SimAutopilot, items: list[MissionItem]) -> list[tuple[int, np.ndarray, float]]:
    """(seq, NED about the EKF origin, acceptance radius) of every NAV_WAYPOINT, computed here
    with the simulator's own projection (independent of the companion's geodesy)."""
    out = []
    home_alt = sim.home_global()[2]
    for it in items:
        if it.command != 16 or (sim.personality.home_is_item0 and it.seq == 0):
            continue
        n, e = latlon_to_ned(it.x, it.y, sim.origin[0], sim.origin[1])
        alt = it.z + home_alt if it.frame in (3, 6) else it.z
        radius = it.param2 if it.param2 > 0 else 2.0
        out.append((it.seq, np.array([n, e, sim.origin[2] - alt]), radius))
    return out


def closest_approach(sim: SimAutopilot, point: np.ndarray) -> float:
    path = sim.flown_path()
    return float(np.min(np.linalg.norm(path[:, 1:] - point, axis=1))) if len(path) else math.inf


def truth_tracking_rms(sim: SimAutopilot) -> float:
    """RMS distance between each accepted position setpoint and where the vehicle really was then."""
    path = sim.flown_path()
    sps = [s for s in list(sim.setpoints) if s.mode in ("OFFBOARD", "GUIDED") and np.all(np.isfinite(s.position))]
    if not sps or len(path) < 2:
        return math.nan
    t = np.array([s.t for s in sps])
    sp = np.array([s.position for s in sps])
    flown = np.column_stack([np.interp(t, path[:, 0], path[:, k]) for k in (1, 2, 3)])
    return float(np.sqrt(np.mean(np.sum((flown - sp) ** 2, axis=1))))


def flown_deviation(sim: SimAutopilot, items: list[MissionItem]) -> float:
    """Farthest the vehicle really flew (ground truth) from the drawn lines between the mission's
    waypoints, outside their acceptance spheres, from reaching the first waypoint to the last."""
    wps = waypoints_ned(sim, items)
    path = sim.flown_path()
    if len(wps) < 2 or len(path) < 2:
        return 0.0
    w = np.array([p for _, p, _ in wps])
    r = np.array([rad for _, _, rad in wps])
    p = path[:, 1:]
    near_first = np.nonzero(np.linalg.norm(p - w[0], axis=1) <= r[0])[0]
    near_last = np.nonzero(np.linalg.norm(p - w[-1], axis=1) <= r[-1])[0]
    if not len(near_first) or not len(near_last):
        return math.inf
    p = p[near_first[0]:near_last[-1] + 1]
    a, d = w[:-1], np.diff(w, axis=0)
    u = np.clip(((p[:, None] - a[None]) * d[None]).sum(2) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(p[:, None] - (a[None] + u[..., None] * d[None]), axis=2).min(axis=1)
    inside = (np.linalg.norm(p[:, None] - w[None], axis=2) <= r[None]).any(axis=1)
    return float(dist[~inside].max()) if (~inside).any() else 0.0


# Bounds re-derived for the realistic vehicle (companion.sim: airframe, estimator and PX4's
# position controller calibrated against the real SITL logs, tests/test_sim_calibration.py):
# - TRACKING_RMS_M: PX4 lags the companion's setpoints by 1.77 m RMS on the real log (1.52 m in
#   the sim, same setpoints); the companion slows its plan clock from 2 m of lag on, so a flight
#   above 2 m RMS would have spent most of its time dilated rather than flying the plan.
# - FLOWN_CORRIDOR_M: what the pilot sees. The plan stays within 2 m of the drawn lines (the
#   corridor) and the lagging vehicle flies inside the planned corners, never outside; 1 m more
#   for the estimator's wander (0.3 m on the log) and wind.
# - FLOWN_CORRIDOR_M (issue 18): the ground truth itself within the 2 m corridor, first to last
#   waypoint: the plan keeps a reserve for the lag and the drag feed-forward takes the corner
#   swing out (1.1 m on the shared survey in the calibrated simulator, offline).
# - YAW_RATE_P99_DEG: the vehicle's yaw-rate p99 while the companion flies, within PX4's
#   MPC_YAWRAUTO_MAX (60 deg/s by default): the heading is planned within it, never stepped.
#   ArduPilot: ATC_SLEW_YAW (60 deg/s) + 20 %: the SIH airframe's fitted yaw (240 deg/s^2, 0.35 s
#   lag) with ATC_ANG_YAW_P 4.5 overshoots a turn by ~15 % (no ArduPilot log to calibrate its yaw
#   loop against); the companion plans at 0.9 x the slew (flight/limits.heading_rule), p99 ~62.
TRACKING_RMS_M = 2.0
FLOWN_CORRIDOR_M = 2.0
YAW_RATE_P99_DEG = {"px4": 60.0, "ardupilot": 72.0}


def assert_flew(sim: SimAutopilot, items: list[MissionItem], report, *, rms_bound: float = TRACKING_RMS_M,
                end_modes=("AUTO.RTL", "RTL"), corridor_bound: float | None = FLOWN_CORRIDOR_M) -> dict:
    assert report.completed and not report.failsafe_seen, report.summary()
    wps = waypoints_ned(sim, items)
    assert wps, "mission has no waypoints"
    misses = {seq: round(closest_approach(sim, p), 2) for seq, p, r in wps if closest_approach(sim, p) > r}
    assert not misses, f"waypoints missed (closest m): {misses}"
    assert not sim.events_of("failsafe"), sim.events_of("failsafe")
    assert report.completed and not report.failsafe_seen, report.summary()
    rms = truth_tracking_rms(sim)
    assert rms <= rms_bound, f"tracking RMS {rms:.2f} m > {rms_bound} m"
    assert report.tracking_rms_m is not None and report.tracking_rms_m <= rms_bound
    dev = flown_deviation(sim, items)
    if corridor_bound is not None:
        assert dev <= corridor_bound, f"flew {dev:.2f} m off the drawn lines (bound {corridor_bound} m)"
    yaw_p99, yaw_bound = followed_yaw_rate_p99(sim), YAW_RATE_P99_DEG[sim.personality.name]
    assert yaw_p99 <= yaw_bound, f"yaw rate p99 {yaw_p99:.1f} deg/s > {yaw_bound} deg/s"
    assert sim.wait_for(lambda s: s.mode in end_modes, timeout=3), f"end mode {sim.mode}"
    return {"rms": rms, "reported_rms": report.tracking_rms_m, "flown_deviation": dev, "yaw_rate_p99": yaw_p99}


def followed_yaw_rate_p99(sim: SimAutopilot) -> float:
    """p99 of the vehicle's |yaw rate| (deg/s, ground truth) while it followed the companion."""
    r = [abs(s.yaw_rate) for s in list(sim.history) if s.mode in ("OFFBOARD", "GUIDED") and s.armed]
    assert r, "the vehicle never followed the companion"
    return float(np.degrees(np.percentile(r, 99)))


def assert_not_moved(sim: SimAutopilot) -> None:
    assert not sim.armed and sim.vehicle.landed
    assert np.linalg.norm(sim.vehicle.position[:2] - sim.home_ned[:2]) < 0.01
    assert not any(s.mode in ("OFFBOARD", "GUIDED") for s in list(sim.setpoints))
    assert not sim.events_of("airborne")


# ---------------------------------------------------------------- real GCS clients
class MavsdkGcs:
    """MAVSDK 4.x (native binding) as the ground station on the simulator's GCS link."""

    def __init__(self, sim: SimAutopilot) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.mission_raw import MissionRaw
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self.mavsdk.add_any_connection(f"udpout://127.0.0.1:{sim.port('gcs')}")
        system = self.mavsdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        self.system = system
        self.mission = MissionRaw(system)
        self.texts: list[tuple[float, str]] = []       # every STATUSTEXT MAVSDK passed on: (monotonic, text)
        from mavsdk.plugins.telemetry import Telemetry
        self.telemetry = Telemetry(system)
        self.telemetry.subscribe_status_text(lambda st, _ud: self.texts.append((clock.monotonic(), str(st.text))))

    def wait_text(self, needle: str, timeout: float) -> str | None:
        """The first STATUSTEXT containing `needle` MAVSDK delivers within `timeout` s (None if none)."""
        end = clock.monotonic() + timeout
        while True:
            hit = next((t for _, t in list(self.texts) if needle in t), None)
            if hit is not None or clock.monotonic() > end:
                return hit
            clock.sleep(0.05)

    def set_current(self, index: int) -> None:
        """MAVSDK's set_current_mission_item (it sends MISSION_SET_CURRENT and waits for MISSION_CURRENT)."""
        self.mission.set_current_mission_item(index)

    def upload_geofence(self, polygons: list[list[tuple[float, float]]], fence_type: str = "INCLUSION"):
        """MAVSDK's geofence plugin: each polygon a list of (lat, lon)."""
        from mavsdk.plugins.geofence import (
            FenceType,
            Geofence,
            GeofenceData,
            Point,
            Polygon,
        )
        kind = getattr(FenceType, fence_type)
        data = GeofenceData(polygons=[Polygon(points=[Point(latitude_deg=la, longitude_deg=lo) for la, lo in poly],
                                              fence_type=kind) for poly in polygons], circles=[])
        return Geofence(self.system).upload_geofence(data)

    def upload(self, items: list[MissionItem]):
        from mavsdk.plugins.mission_raw import MissionItem as RawItem
        raw = []
        for i, it in enumerate(items):
            x, y = it.wire_xy()
            raw.append(RawItem(seq=i, frame=it.frame, command=it.command, current=int(i == 0), autocontinue=1,
                               param1=it.param1, param2=it.param2, param3=it.param3, param4=it.param4,
                               x=x, y=y, z=it.z, mission_type=0))
        return self.mission.upload_mission(raw)

    def upload_plan(self, path: Path):
        data = self.mission.import_qgroundcontrol_mission(str(path))
        self.mission.upload_mission(data.mission_items)
        return [MissionItem(seq=i.seq, frame=i.frame, command=i.command, param1=i.param1, param2=i.param2,
                            param3=i.param3, param4=i.param4,
                            x=i.x / 1e7 if i.frame in (0, 3, 5, 6) else i.x / 1e4,
                            y=i.y / 1e7 if i.frame in (0, 3, 5, 6) else i.y / 1e4, z=i.z)
                for i in data.mission_items]

    def close(self) -> None:
        self.mavsdk.destroy()


@pytest.fixture
def mavsdk_gcs():
    made = []

    def make(sim):
        g = MavsdkGcs(sim)
        made.append(g)
        return g
    yield make
    for g in made:
        g.close()


def write_wpl(path: Path, items: list[MissionItem]) -> Path:
    lines = ["QGC WPL 110"]
    for i, it in enumerate(items):
        lines.append("\t".join(str(v) for v in (i, int(i == 0), it.frame, it.command, it.param1, it.param2, it.param3,
                                                it.param4, f"{it.x:.7f}", f"{it.y:.7f}", f"{it.z:.6f}", 1)))
    path.write_text("\n".join(lines) + "\n")
    return path


def mavproxy_wp_load(sim: SimAutopilot, wpl: Path, workdir: Path, timeout: float = 40.0) -> int:
    """MAVProxy's `wp load FILE`, typed in a MAVProxy started for it (MavproxyConsole); the
    MISSION_ACK result the simulator gave (0 accepted)."""
    with MavproxyConsole(sim, workdir) as console:
        return console.upload(f"wp load {wpl}", timeout)


@contextlib.contextmanager
def pilot_takes_over(autopilot: str, pilot_mode: str, upload):
    """A two-leg mission uploaded with upload(sim, items) and flown; 2 s after the companion
    engaged, the pilot flips the RC mode switch to pilot_mode. Yields (sim, flight, the report,
    the switch's time on the simulator's clock)."""
    items = short_mission(autopilot, legs=((25.0, 0.0), (25.0, 20.0)))
    with sim_for(autopilot) as sim:
        upload(sim, items)
        fl = start_companion(sim)
        assert fl.wait_line("engaged", 40), fl.transcript()
        clock.sleep(2.0)
        sim.pilot_set_mode(pilot_mode)
        t_switch = sim.now
        yield sim, fl, fl.finish(20), t_switch


def assert_the_pilot_keeps_control(sim, pilot_mode: str, t_switch: float) -> None:
    """2 s on, the vehicle is still in the pilot's mode, and nobody changed the mode since."""
    clock.sleep(2.0)
    assert sim.mode == pilot_mode, sim.mode                      # not fought, not re-engaged
    assert [e for e in sim.events_of("mode") if e[0] > t_switch] == []


GCS_NICE = 10   # MAVProxy's nice value: see _ground_station_priority


def _ground_station_priority() -> None:
    """In the MAVProxy child before it starts: the pilot's ground station runs on another computer;
    here it shares the two cores with the companion whose reaction times the wall-clock tests take
    (MAVProxy's start alone is seconds of CPU). At a lower priority it gets what the flights leave."""
    try:
        os.nice(GCS_NICE)
    except OSError:
        pass


class MavproxyConsole:
    """MAVProxy on the GCS link, connected before anything is asked of it and given its commands on
    its console (stdin), as a pilot types them: a command sent mid-flight goes out when it is typed.
    (Started for the command instead, MAVProxy's start-up, seconds of CPU at nice 10, came first:
    on a loaded machine a mission ended before the upload it was to receive.)"""

    def __init__(self, sim: SimAutopilot, workdir: Path, connect_timeout: float = 40.0):
        exe = Path(sys.executable).with_name("mavproxy.py")
        if not exe.exists():
            pytest.skip("mavproxy.py is not installed in this environment (pip install MAVProxy)")
        self.sim = sim
        self.proc = subprocess.Popen([sys.executable, str(exe), f"--master=udpout:127.0.0.1:{sim.port('gcs')}",
                                      "--target-system=1", f"--state-basedir={workdir}"], cwd=workdir,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     preexec_fn=_ground_station_priority)
        self.chunks: list[bytes] = []
        self._grew = threading.Condition()
        self._reader = threading.Thread(target=self._read, name="mavproxy-output", daemon=True)
        self._reader.start()
        if not self._printed(b"Detected vehicle", 0, connect_timeout):
            self.close()
            raise AssertionError(f"MAVProxy did not hear the vehicle within {connect_timeout:.0f} s:\n{self.output()[-2000:]}")

    def _read(self):                  # MAVProxy's output as it comes, so that a wait can end on a text
        for line in iter(self.proc.stdout.readline, b""):
            with self._grew:
                self.chunks.append(line)
                self._grew.notify_all()
        self.proc.stdout.close()

    def _printed(self, text: bytes, since: int, timeout: float) -> bool:
        with self._grew:
            return self._grew.wait_for(lambda: any(text in c for c in self.chunks[since:]), timeout)

    def output(self, since: int = 0) -> str:
        return b"".join(self.chunks[since:]).decode(errors="replace")

    def run(self, cmd: str, done, timeout: float = 40.0, linger_s: float = 0.3, *, expect: str | None = None) -> str:
        """Type CMD; wait until done(sim) holds, then `linger_s` wall seconds more, or, with `expect`,
        until MAVProxy printed that text (at most `timeout` wall seconds: a pilot's ground station
        stays connected; how soon the companion answers is another test's subject). Returns what it
        printed meanwhile (it prints the vehicle's STATUSTEXT as it gets them)."""
        since = len(self.chunks)
        self.proc.stdin.write(cmd.encode() + b"\n")
        self.proc.stdin.flush()
        ok = self.sim.wait_for(done, timeout=timeout)
        if expect is None:
            time.sleep(linger_s)      # MAVProxy's own time to hear what follows: it runs on the wall clock
        elif ok:
            self._printed(expect.encode(), since, timeout)
        out = self.output(since)
        assert ok, f"MAVProxy did not finish `{cmd}` within {timeout:.0f} s:\n{out[-2000:]}"
        return out

    def upload(self, cmd: str, timeout: float = 40.0, *, linger_s: float = 0.3, expect: str | None = None,
               output: list | None = None) -> int:
        """run() for a command that uploads (wp load, fence load): the MISSION_ACK result the
        simulator gave (0 accepted); what MAVProxy printed goes into `output`."""
        before = len(self.sim.mission.upload_results)
        out = self.run(cmd, lambda s: len(s.mission.upload_results) > before, timeout, linger_s, expect=expect)
        if output is not None:
            output.append(out)
        return self.sim.mission.upload_results[before]

    def close(self):
        self.proc.kill()              # its console ignores SIGTERM; it keeps nothing a test reads
        self.proc.wait()
        self._reader.join(10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

