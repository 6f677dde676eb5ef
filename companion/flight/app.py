"""The companion app as a library: connect, download, plan, fly, watch, report.

    from companion.flight.app import Companion, CompanionConfig
    cfg = CompanionConfig(connect="udpin:127.0.0.1:14540", allocator="learned", arm=True)
    app = Companion(cfg, status=print)        # status: one human line per call
    report = app.run()                        # blocks; or run it in a thread and call app.stop()
    print(report.summary())

`run()` does, in order (each step says what it is doing through `status`):
1. open the link and wait for the autopilot's heartbeat (PX4 or ArduPilot, from its type);
   on ArduPilot ask for the messages we need (SET_MESSAGE_INTERVAL); request HOME_POSITION
   and GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE) and wait for them and for a position;
2. read the autopilot's speed/acceleration parameters (PARAM_REQUEST_READ; documented
   defaults when unanswered, said once) and plan within them per axis;
3. download the mission (waits for one to be uploaded if the vehicle has none), build the
   route and plan it; a mission that cannot be flown is reported in one sentence and the app
   waits for the next upload - the vehicle is not moved;
4. with `arm`: wait until the vehicle accepts arming (retrying, reporting the autopilot's
   reason); ArduPilot: GUIDED, arm, MAV_CMD_NAV_TAKEOFF, wait for the altitude. Without
   `arm`, a disarmed vehicle is waited for (the pilot arms);
5. stream setpoints (hold at the present position) for `prime_s` >= 1 s, then request
   OFFBOARD (PX4: DO_SET_MODE 1, 6) / GUIDED (ArduPilot: DO_SET_MODE 1, 4), re-plan from the
   present position and fly it;
6. while flying, watch for a new upload (change_detect); a new mission is planned beside the
   stream and taken over at a hand-over time from the state the stream is in then;
7. at the end: hold, land or RTL as the mission's last item says; or stop on a watchdog
   rule (watchdog.py), on `stop()` (requests hold) or on Ctrl-C in the CLI.

Learned allocator missing: the leg is planned with TVP and the report's notes say so.
`FlightReport` lists the waypoints reached with their closest distance, tracking RMS,
planning time, the allocator flown, the stop reason, whether a failsafe was seen.
"""
from __future__ import annotations

import concurrent.futures
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from companion.mavlink import mission_transfer
from companion.mavlink.change_detect import ChangeDetector, changed
from companion.mavlink.dialect import mavlink
from companion.flight.limits import DEFAULT_MARGIN, Limits, default_params, param_names
from companion.mavlink.link import ARDUPILOT_GUIDED, PX4_MAIN_OFFBOARD, Link, LinkError
from companion.mission.model import Mission
from companion.mavlink.mission_transfer import DownloadConfig, DownloadError
from companion.flight.planning import FlightPlan, PlanningError, plan_route
from companion.mission.route import Route, RouteError, build_route
from companion.mavlink.signing import load_key
from companion.flight.streamer import Streamer
from companion.flight.watchdog import StallMonitor, Stop

log = logging.getLogger(__name__)

PX4_AUTO = 4
PX4_AUTO_LOITER, PX4_AUTO_RTL, PX4_AUTO_LAND = 3, 5, 6
COPTER_LOITER, COPTER_RTL, COPTER_LAND = 5, 6, 9
ARDUPILOT_STREAMS = {  # message id -> Hz; ArduPilot sends little on a port until asked
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 2.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 5.0, mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
}


class CompanionError(RuntimeError):
    """A user-visible failure that ends the run (bad connection, autopilot never answers, refused mode)."""


@dataclass
class CompanionConfig:
    connect: str = "udpin:0.0.0.0:14540"
    allocator: str = "learned"          # learned | learned+refine | optimal | bgd | tvp
    arm: bool = False                   # arm and take off ourselves (off: the pilot arms)
    rate_hz: float = 50.0
    log_path: str | None = None         # .tlog of both directions
    signing_key_file: str | None = None
    signing_key: bytes | None = None    # alternative to the file (tests)
    target_system: int | None = None    # default: the first autopilot heard
    # limits from the user; the autopilot's parameters (times margin) cap them
    vmax: float | None = None           # horizontal m/s
    amax: float | None = None           # horizontal m/s^2
    jmax: float | None = None
    v_up: float | None = None
    v_down: float | None = None
    limit_margin: float = DEFAULT_MARGIN
    # timing and thresholds
    connect_timeout_s: float = 10.0
    setup_timeout_s: float = 90.0       # waiting for origin/home/position (ArduPilot SITL: ~40 s after boot)
    mission_wait_s: float | None = None  # how long to wait for a flyable mission (None: forever)
    arm_timeout_s: float = 90.0         # ArduPilot's EKF takes ~40 s after boot
    takeoff_timeout_s: float = 60.0
    prime_s: float = 1.2                # setpoints before the mode request (PX4 wants >= 1 s of them)
    mode_timeout_s: float = 6.0
    stray_m: float = 8.0
    stall_s: float = 0.5
    planning_timeout_s: float = 5.0
    handover_s: float = 0.02            # least lead of a re-plan's hand-over (one tick at 50 Hz)
    poll_s: float = 1.0                 # ArduPilot mission re-download period
    download: DownloadConfig = field(default_factory=DownloadConfig)
    once: bool = True                   # end after the first mission is flown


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
    allocator_requested: str = ""
    allocator_flown: str = ""
    stop_reason: str = ""
    completed: bool = False
    failsafe_seen: bool = False
    end_action: str | None = None
    replans: int = 0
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
                f"{' | failsafe seen' if self.failsafe_seen else ''}")


class Companion:
    def __init__(self, config: CompanionConfig, *, status=None):
        self.cfg = config
        self._status_cb = status or (lambda line: print(line, flush=True))
        self.report = FlightReport(allocator_requested=config.allocator)
        self.link: Link | None = None
        self.streamer: Streamer | None = None
        self.monitor: StallMonitor | None = None
        self._stop_event = threading.Event()
        self._stop_why: Stop | None = None
        self._stop_lock = threading.Lock()
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self.mission: Mission | None = None
        self.route: Route | None = None
        self.plan: FlightPlan | None = None
        self.limits: Limits | None = None
        self._last_progress = -1
        self._allocator = config.allocator   # what we plan with (tvp if the learned one cannot load)
        self._unavailable: str | None = None
        self.timing: dict = {}  # monotonic times: last_item (of the latest download), for the benchmark

    # --- public ----------------------------------------------------------------------------
    def status(self, line: str) -> None:
        log.info(line)
        try:
            self._status_cb(line)
        except Exception:  # a broken status sink must not take the flight down
            pass

    def stop(self, reason: str = "stopped by the user: streaming stopped, hold requested.") -> None:
        """Stop from any thread: ends streaming and requests hold (also what Ctrl-C does)."""
        self._halt(Stop(reason, hold=True))

    def run(self) -> FlightReport:
        try:
            self._run()
        except CompanionError as exc:
            self._finish_reason(str(exc))
            self.report.errors.append(str(exc))
            self.status(f"error: {exc}")
        except LinkError as exc:
            self._finish_reason(str(exc))
            self.report.errors.append(str(exc))
            self.status(f"error: {exc}")
        finally:
            self._shutdown()
        return self.report

    # --- steps -----------------------------------------------------------------------------
    def _warm_up(self) -> None:
        """Load the allocator before a mission arrives (the learned one imports torch: seconds)."""
        import planner
        w = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 3.0, -1.0], [0.0, 5.0, -2.0]])
        try:
            planner.allocate(w, None, self.cfg.allocator)
        except Exception as exc:
            if self.cfg.allocator in ("learned", "learned+refine"):
                self._allocator = "tvp"  # don't pay for a failing load on every plan
                self._unavailable = f"the {self.cfg.allocator} allocator is not available ({exc}); planned with tvp"
                self.report.notes.append(self._unavailable)
                self.status(f"note: {self._unavailable}")
            else:
                self.status(f"note: the {self.cfg.allocator} allocator failed a warm-up run ({exc})")

    def _run(self) -> None:
        cfg = self.cfg
        from companion.flight.planning import ALLOCATORS
        if cfg.allocator not in ALLOCATORS:
            raise CompanionError(f"unknown allocator {cfg.allocator!r}; choose one of {', '.join(ALLOCATORS)}.")
        key = cfg.signing_key
        if key is None and cfg.signing_key_file:
            try:
                key = load_key(cfg.signing_key_file)
            except ValueError as exc:
                raise CompanionError(str(exc)) from exc
        try:
            self.link = Link(cfg.connect, target_system=cfg.target_system, signing_key=key,
                             tlog_path=cfg.log_path).open()
        except OSError as exc:
            raise CompanionError(str(exc)) from exc
        self._pool.submit(self._warm_up)  # overlaps with waiting for the vehicle
        st = self.link.wait_vehicle(cfg.connect_timeout_s)
        self.report.autopilot, self.report.sysid = st.autopilot, st.sysid
        if st.autopilot not in ("px4", "ardupilot"):
            raise CompanionError(f"system {st.sysid} is an autopilot this app does not know (MAV_AUTOPILOT "
                                 "other than PX4 or ArduPilot); connect to a PX4 or ArduPilot vehicle.")
        self.status(f"connected to {'PX4' if st.autopilot == 'px4' else 'ArduPilot'} sysid {st.sysid}")
        self._setup_streams()
        self._wait_setup()
        self.limits = self._read_limits()
        self.status(f"limits: {self.limits.describe()}")
        detector = ChangeDetector(self.link, st.autopilot, poll_s=cfg.poll_s)
        try:
            if not self._get_first_plan(detector):
                return
            if self._stopped():
                return
            self._engage_and_fly(detector)
        finally:
            detector.close()

    def _setup_streams(self) -> None:
        link = self.link
        if link.state.autopilot == "ardupilot":
            for msgid, hz in ARDUPILOT_STREAMS.items():
                link.set_message_interval(msgid, hz)

    def _wait_setup(self) -> None:
        st = self.link.state
        deadline = time.monotonic() + self.cfg.setup_timeout_s
        next_request = 0.0
        said = None
        while time.monotonic() < deadline and not self._stopped():
            missing = [name for name, v in (("EKF origin", st.origin), ("home position", st.home),
                                            ("local position", st.position)) if v is None]
            if not missing:
                return
            if time.monotonic() >= next_request:
                if st.origin is None:
                    self._fire_request(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
                if st.home is None:
                    self._fire_request(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
                if st.position is None and st.autopilot == "ardupilot":
                    self._setup_streams()
                next_request = time.monotonic() + 1.0
            line = f"waiting for the {', '.join(missing)} (GPS fix / EKF)"
            if line != said:
                self.status(line)
                said = line
            time.sleep(0.05)
        if not self._stopped():
            raise CompanionError(f"the autopilot gave no {', '.join(missing)} within {self.cfg.setup_timeout_s:g} s; "
                                 "it needs a GPS fix and a healthy EKF before a mission can be flown.")

    def _fire_request(self, msgid: int) -> None:
        st = self.link.state
        self.link.send(self.link.mav.command_long_encode(st.sysid, st.compid, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                         msgid, 0, 0, 0, 0, 0, 0))

    def _read_limits(self) -> Limits:
        st, link = self.link.state, self.link
        names = param_names(st.autopilot)
        values: dict[str, float] = {}
        with link.subscribe("PARAM_VALUE") as sub:
            for attempt in range(6):
                missing = [n for n in names if n not in values]
                if not missing:
                    break
                for n in missing:
                    link.send(link.mav.param_request_read_encode(st.sysid, st.compid, n.encode(), -1))
                deadline = time.monotonic() + 0.5
                while time.monotonic() < deadline and any(n not in values for n in names):
                    m = sub.get(deadline - time.monotonic())
                    if m is None:
                        break
                    pid = m.param_id if isinstance(m.param_id, str) else bytes(m.param_id).decode("ascii", "replace")
                    pid = pid.rstrip("\x00")
                    if pid in names and math.isfinite(m.param_value):
                        values[pid] = float(m.param_value)
        defaults = default_params(st.autopilot)
        unanswered = [n for n in names if n not in values and not (st.autopilot == "ardupilot" and n == "WPNAV_ACCEL_Z")]
        if unanswered:
            self.report.notes.append(f"the autopilot did not report {', '.join(unanswered)}: planning with their "
                                     "documented defaults")
            self.status(self.report.notes[-1])
        for n in names:
            values.setdefault(n, defaults[n])
        ap = Limits.from_params(st.autopilot, values).scaled(self.cfg.limit_margin)
        c = self.cfg
        user = Limits(v_horizontal=c.vmax, v_up=c.v_up, v_down=c.v_down, a_horizontal=c.amax, jerk=c.jmax)
        return ap.combine(user)

    # --- missions and plans ------------------------------------------------------------------
    def _download(self, detector: ChangeDetector) -> Mission | None:
        try:
            m = mission_transfer.download_mission(self.link, self.cfg.download, timing=self.timing)
        except DownloadError as exc:
            self.status(f"mission download failed: {exc}")
            detector.downloaded(detector.known)  # wait a poll period before trying again
            return None
        detector.downloaded(m)
        return m

    def _make_plan(self, mission: Mission, *, start=None, start_velocity=None, start_acceleration=None,
                   skip_takeoff=False) -> tuple[Route, FlightPlan]:
        st = self.link.state
        route = build_route(mission, origin=st.origin, home=st.home, autopilot=st.autopilot)
        if skip_takeoff:
            route = route.without_takeoff()
        # the allocator is read when the job runs: the warm-up queued ahead of it may have found
        # the learned one unavailable and switched to tvp
        fut = self._pool.submit(lambda: plan_route(route, self._allocator, self.limits, start=start,
                                                   start_velocity=start_velocity,
                                                   start_acceleration=start_acceleration))
        if self.monitor is not None:
            self.monitor.planning(True)
        try:
            plan = fut.result(timeout=self.cfg.planning_timeout_s)
        except concurrent.futures.TimeoutError as exc:
            raise PlanningError(f"planning took longer than {self.cfg.planning_timeout_s:g} s") from exc
        finally:
            if self.monitor is not None:
                self.monitor.planning(False)
        return route, plan

    def _get_first_plan(self, detector: ChangeDetector) -> bool:
        """Download and plan until a mission can be flown; False if we gave up (stop reason set)."""
        deadline = None if self.cfg.mission_wait_s is None else time.monotonic() + self.cfg.mission_wait_s
        said_waiting = False
        refused: Mission | None = None
        while not self._stopped():
            if deadline is not None and time.monotonic() > deadline:
                last = self.report.errors[-1] if self.report.errors else "no mission on the vehicle"
                self._finish_reason(f"no flyable mission within {self.cfg.mission_wait_s:g} s ({last}); "
                                    "the vehicle was not moved.")
                return False
            reason = detector.reason_to_download()
            if reason is None:
                time.sleep(0.05)
                continue
            m = self._download(detector)
            if m is None:
                continue
            if not m.items:
                if not said_waiting:
                    self.status("the vehicle has no mission: waiting for an upload")
                    said_waiting = True
                continue
            if refused is not None and not changed(refused, m):
                continue
            self.report.mission_items = len(m.items)
            self.status(f"mission {len(m.items)} items" + (f" (id {m.mission_id:#010x})" if m.mission_id else ""))
            try:
                st = self.link.state
                route, plan = self._make_plan(m, start=np.asarray(st.position, float))
            except (RouteError, PlanningError, ValueError) as exc:
                msg = f"mission refused: {exc}"
                self.report.errors.append(msg)
                self.status(msg + " Waiting for a new upload; the vehicle was not moved.")
                refused = m
                continue
            except Exception as exc:  # a planner bug must not move the vehicle either
                msg = f"planning failed ({type(exc).__name__}: {exc})"
                self.report.errors.append(msg)
                self.status(msg + "; waiting for a new upload, the vehicle was not moved.")
                refused = m
                continue
            self.mission, self.route, self.plan = m, route, plan
            self._note_plan(plan)
            self.status(f"planned {plan.total_time:.1f} s in {plan.planning_time_s * 1e3:.1f} ms "
                        f"({self.report.allocator_flown})")
            return True
        return False

    def _note_plan(self, plan: FlightPlan) -> None:
        self.report.planning_time_s = plan.planning_time_s
        self.report.planned_duration_s = plan.total_time
        self.report.allocator_flown = plan.allocator_flown
        if self._unavailable and plan.allocator_flown == "tvp":
            self.report.allocator_flown = f"tvp ({self.cfg.allocator} unavailable)"
        self.report.end_action = plan.end_action
        for n in plan.notes:
            if n not in self.report.notes:
                self.report.notes.append(n)

    # --- engaging ------------------------------------------------------------------------------
    def _engage_and_fly(self, detector: ChangeDetector) -> None:
        cfg, link, st = self.cfg, self.link, self.link.state
        ardupilot = st.autopilot == "ardupilot"
        took_off = False
        if not st.armed:
            if not cfg.arm:
                self.status("planned; the vehicle is disarmed - waiting for the pilot to arm (or pass --arm)")
                while not st.armed and not self._stopped():
                    time.sleep(0.1)
                    self._check_link()
                if self._stopped():
                    return
            elif ardupilot:
                self._guided_when_ready()
                self._arm()
                took_off = self._takeoff_ardupilot()
            # PX4 arms after the offboard switch below (setpoints already flowing)
        if self._stopped():
            return
        self.monitor = StallMonitor(self._halt, stall_s=cfg.stall_s,
                                    planning_timeout_s=cfg.planning_timeout_s).start()
        self.streamer = Streamer(link, rate_hz=cfg.rate_hz, stray_m=cfg.stray_m, on_stop=self._halt,
                                 monitor=self.monitor)
        self.streamer.start(st.position, st.yaw)
        self.status(f"streaming setpoints at {cfg.rate_hz:g} Hz")
        if self._sleep(cfg.prime_s):
            return
        if ardupilot:
            if not st.in_offboard:
                self._set_mode(ARDUPILOT_GUIDED, 0, "GUIDED")
        else:
            self._set_mode(PX4_MAIN_OFFBOARD, 0, "OFFBOARD")
            if not st.armed and cfg.arm:
                self._arm()
        self.status("offboard engaged" if not ardupilot else "guided engaged")
        # plan again from where the vehicle is now (it may have taken off or drifted)
        try:
            route, plan = self._make_plan(self.mission, start=np.asarray(st.position, float),
                                          skip_takeoff=took_off)
        except Exception as exc:
            self._halt(Stop(f"planning failed at engagement ({exc}): hold requested.", hold=True))
            return
        self.route, self.plan = route, plan
        self._note_plan(plan)
        self.streamer.set_plan(plan)
        self.streamer.guard(True)
        self._fly(detector)

    def _fly(self, detector: ChangeDetector) -> None:
        while not self._stopped():
            if self.streamer.wait_done(0.1):
                if self._stopped():
                    return
                self._end_of_mission()
                return
            self._progress()
            reason = detector.reason_to_download()
            if reason is None:
                continue
            m = self._download(detector)
            if m is None or not changed(self.mission, m):
                continue
            self.status(f"new mission detected ({reason}): {len(m.items)} items, re-planning")
            self._replan(m)

    def _replan(self, m: Mission) -> None:
        # take over as soon as a plan can be ready: two ticks, or twice the last planning time
        last = self.plan.planning_time_s if self.plan is not None else 0.05
        lead = max(self.cfg.handover_s, min(0.5, 2.0 * last + 0.005))
        handover = time.monotonic() + lead
        pos, vel, acc = self.streamer.state_at(handover)
        try:
            route, plan = self._make_plan(m, start=pos, start_velocity=vel, start_acceleration=acc)
        except (RouteError, PlanningError, ValueError) as exc:
            self.report.errors.append(f"new mission refused: {exc}")
            self._halt(Stop(f"the new mission cannot be flown ({exc}): hold requested.", hold=True))
            return
        except Exception as exc:
            self._halt(Stop(f"re-planning failed ({type(exc).__name__}: {exc}): hold requested.", hold=True))
            return
        if time.monotonic() > handover:
            # planning overran the hand-over: the state it started from is gone; plan from the present
            self.streamer.hold()
            try:
                route, plan = self._make_plan(m, start=np.asarray(self.link.state.position, float))
            except Exception as exc:
                self._halt(Stop(f"re-planning failed ({exc}): hold requested.", hold=True))
                return
            handover = time.monotonic()
        self.mission, self.route, self.plan = m, route, plan
        self.report.mission_items = len(m.items)
        self.report.replans += 1
        self._note_plan(plan)
        self.streamer.set_plan(plan, handover)
        self._last_progress = -1
        self.status(f"re-planned {plan.total_time:.1f} s in {plan.planning_time_s * 1e3:.1f} ms ({self.report.allocator_flown})")

    def _progress(self) -> None:
        pp = self.streamer.plan_progress()
        if pp is None:
            return
        plan, t = pp
        pct = int(100 * min(1.0, max(0.0, t / plan.total_time))) if plan.total_time > 0 else 100
        step = pct // 10 * 10
        if step > self._last_progress and 0 < step < 100:
            self._last_progress = step
            self.status(f"{step}%")

    def _end_of_mission(self) -> None:
        action = self.plan.end_action if self.plan else "hold"
        self._collect()
        # keep sending the final (rest) setpoint until the autopilot has switched: a stream that
        # ended before the mode change would trip PX4's offboard-loss failsafe on a lossy link
        self.streamer.guard(False)
        self._request_end_action(action, persist_s=10.0)
        self.streamer.stop()
        self.monitor.pause()
        self.report.completed = True
        self._finish_reason(f"mission done, {action} requested")
        self.status(f"done ({action})")

    # --- commands ------------------------------------------------------------------------------
    def _set_mode(self, main: int, sub: int, name: str) -> None:
        """DO_SET_MODE until the heartbeat shows the mode (an ack lost on a lossy link is not a refusal)."""
        st = self.link.state
        want_px4 = st.autopilot == "px4"

        def there() -> bool:
            cm = st.custom_mode
            if want_px4:
                return ((cm >> 16) & 0xFF) == main and (main != PX4_AUTO or ((cm >> 24) & 0xFF) == sub)
            return cm == main

        deadline = time.monotonic() + self.cfg.mode_timeout_s
        accepted = False
        while time.monotonic() < deadline and not self._stopped():
            if there():
                return
            ack = self.link.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                         main, sub, timeout=0.5, retries=0)
            if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                accepted = True
                t = time.monotonic()
                while time.monotonic() - t < 1.0 and not there():
                    time.sleep(0.02)
            elif ack is not None:
                raise CompanionError(f"the autopilot refused {name} mode ({_result(ack.result)}{self._why()}); "
                                     "check its pre-flight status and parameters.")
        if there() or self._stopped():
            return
        if accepted:
            raise CompanionError(f"the autopilot accepted {name} mode but its heartbeat still shows {st.mode_name}; "
                                 "check the mode switch on the transmitter.")
        raise CompanionError(f"the autopilot did not answer the {name} mode request within "
                             f"{self.cfg.mode_timeout_s:g} s; check the link.")

    def _guided_when_ready(self) -> None:
        """ArduPilot refuses GUIDED until its EKF has a position: retry, saying why, until arm_timeout_s."""
        deadline = time.monotonic() + self.cfg.arm_timeout_s
        last = None
        while not self._stopped():
            try:
                self._set_mode(ARDUPILOT_GUIDED, 0, "GUIDED")
                return
            except CompanionError as exc:
                if time.monotonic() > deadline:
                    raise
                line = f"waiting for GUIDED to be accepted: {exc}"
                if line != last:
                    self.status(line)
                    last = line
                self._sleep(2.0)

    def _arm(self) -> None:
        st = self.link.state
        deadline = time.monotonic() + self.cfg.arm_timeout_s
        last_line = None
        while not self._stopped():
            if st.armed:  # an ack lost on the way back
                self.status("armed")
                return
            ack = self.link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.5, retries=3)
            if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                t = time.monotonic()
                while not st.armed and time.monotonic() - t < 2.0:
                    time.sleep(0.02)
                if st.armed:
                    self.status("armed")
                    return
            why = "no answer" if ack is None else _result(ack.result)
            line = f"waiting to arm: the autopilot says {why}{self._why()}"
            if line != last_line:
                self.status(line)
                last_line = line
            if time.monotonic() > deadline:
                raise CompanionError(f"the vehicle refused to arm for {self.cfg.arm_timeout_s:g} s ({why}{self._why()}); "
                                     "fix what its pre-arm checks report and try again.")
            self._sleep(2.0)

    def _takeoff_ardupilot(self) -> bool:
        st = self.link.state
        alt = self.route.takeoff_altitude if self.route is not None else None
        if alt is None and self.route is not None and self.route.legs and st.position is not None:
            # no takeoff item: ArduPilot still leaves the ground only on NAV_TAKEOFF, so climb to
            # the first point's height first (at least 2 m)
            alt = max(2.0, float(st.position[2] - self.route.legs[0].targets[0].position[2]))
            self.report.notes.append(f"the mission has no takeoff item: taking off to {alt:.1f} m first")
        if alt is None:
            return False
        ack = self.link.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt, timeout=0.5, retries=5)
        if ack is None or ack.result != mavlink.MAV_RESULT_ACCEPTED:
            raise CompanionError(f"the autopilot refused the takeoff to {alt:.1f} m "
                                 f"({'no answer' if ack is None else _result(ack.result)}{self._why()}).")
        self.status(f"taking off to {alt:.1f} m")
        start_z = st.position[2] if st.position else 0.0
        deadline = time.monotonic() + self.cfg.takeoff_timeout_s
        while time.monotonic() < deadline and not self._stopped():
            if st.position is not None and start_z - st.position[2] >= 0.95 * alt:
                return True
            self._check_link()
            time.sleep(0.05)
        if not self._stopped():
            raise CompanionError(f"the vehicle did not reach the takeoff altitude {alt:.1f} m within "
                                 f"{self.cfg.takeoff_timeout_s:g} s.")
        return False

    def _request_end_action(self, action: str, persist_s: float = 0.0) -> None:
        """Ask for hold/land/RTL. With persist_s, keep asking (the stream still running) until the
        heartbeat shows the vehicle out of offboard/guided, at most persist_s seconds."""
        st = self.link.state
        if st.autopilot == "px4":
            sub = {"hold": PX4_AUTO_LOITER, "land": PX4_AUTO_LAND, "rtl": PX4_AUTO_RTL}[action]
            main = PX4_AUTO
        else:
            main = {"hold": COPTER_LOITER, "land": COPTER_LAND, "rtl": COPTER_RTL}[action]
            sub = 0
        ack = self.link.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                     main, sub, timeout=0.4, retries=5)
        deadline = time.monotonic() + persist_s
        while persist_s and st.in_offboard and time.monotonic() < deadline:
            # accepted but not yet seen, or lost on the way: ask again until the heartbeat agrees
            again = self.link.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           main, sub, timeout=0.4, retries=0)
            ack = again or ack
        if persist_s and not st.in_offboard:
            return
        if ack is None or ack.result != mavlink.MAV_RESULT_ACCEPTED:
            self.report.errors.append(f"the {action} request was not accepted "
                                      f"({'no answer' if ack is None else _result(ack.result)})")
            self.status(f"warning: {self.report.errors[-1]}; take control with the transmitter.")

    def _why(self) -> str:
        """The autopilot's latest warning text (STATUSTEXT), if a recent one exists."""
        texts = self.link.state.statustext
        if texts and time.monotonic() - texts[-1][0] < 5.0:
            return f": \"{texts[-1][2]}\""
        return ""

    # --- stopping ------------------------------------------------------------------------------
    def _halt(self, why: Stop) -> None:
        with self._stop_lock:
            if self._stop_why is not None:
                return
            self._stop_why = why
        self._stop_event.set()
        if self.streamer is not None:
            self.streamer.stop(why)
        if self.monitor is not None:
            self.monitor.close()
        self.report.failsafe_seen |= why.failsafe
        self._finish_reason(why.reason)
        self.status(f"stop: {why.reason}")
        engaged = self.streamer is not None and self.streamer.guard_since is not None
        if why.hold and engaged and self.link is not None and self.link.state.sysid is not None:
            try:
                self._request_end_action("hold")
            except Exception as exc:
                log.warning("hold request failed: %s", exc)

    def _stopped(self) -> bool:
        return self._stop_event.is_set()

    def _sleep(self, seconds: float) -> bool:
        """Sleep unless stopped; True if a stop came."""
        return self._stop_event.wait(seconds)

    def _check_link(self) -> None:
        if self.link.state.heartbeat_age() > 1.5 * 2:
            raise CompanionError("the autopilot stopped sending heartbeats; check the link.")

    def _finish_reason(self, reason: str) -> None:
        if not self.report.stop_reason:
            self.report.stop_reason = reason

    def _collect(self) -> None:
        s = self.streamer
        if s is None:
            return
        self.report.tracking_rms_m = s.stats.tracking_rms
        self.report.tracking_max_m = s.stats.track_max if s.stats.track_n else None
        self.report.setpoints_sent = s.stats.sent
        self.report.waypoints = [WaypointResult(t.seq, tuple(float(v) for v in t.position), t.acceptance_radius,
                                                float(d), bool(d <= t.acceptance_radius))
                                 for t, d in s.targets if t.seq >= 0]

    def _shutdown(self) -> None:
        if self.streamer is not None:
            self.streamer.stop()
            self.streamer.join()
            self._collect()
        if self.monitor is not None:
            self.monitor.close()
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self.link is not None:
            self.link.close()
        if not self.report.stop_reason:
            self.report.stop_reason = "ended"


def _result(code: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(code)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"result {code}"
