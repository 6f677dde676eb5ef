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
6. while flying, keep the autopilot's current item on the item flown to (MISSION_SET_CURRENT
   as the plan passes each target: QGC shows the progress, AUTO resumes there), and watch:
   - a new upload (change_detect): one that leaves the items up to and including the current
     target as they were continues there (nothing passed is flown again, no done action
     repeated); one that changes an earlier item restarts at the autopilot's current item
     after the upload (what AUTO would do); planned beside the stream and taken over at a
     hand-over time from the state the stream is in then;
   - somebody else's set-current (QGC, MAVProxy `wp set`, MAVSDK): "go to item k", re-planned
     from the present moving state; the actions in between are skipped and listed;
   - the pilot's HOLD/LOITER: a pause (watchdog.py); the stream sends the vehicle's position,
     and when the pilot selects OFFBOARD/GUIDED again the flight goes on from the current
     target (a failsafe or a lost link stays a final stop);
   the state of all this is one MissionProgress (companion.mission.progress);
7. at the end: hold, land or RTL as the mission's last item says; or stop on a watchdog
   rule (watchdog.py), on `stop()` (requests hold) or on Ctrl-C in the CLI.

What the pilot should know is also sent as STATUSTEXT from the companion's component (mission
planned or refused, stopped, paused, continuing/restarting, go to item, an action not
acknowledged, done; companion.mavlink.statustext), so the ground station shows it.

Learned allocator missing: the leg is planned with TVP and the report's notes say so.
`FlightReport` lists the waypoints reached with their closest distance, tracking RMS,
planning time, the allocator flown, the stop reason, whether a failsafe was seen.
"""
from __future__ import annotations

import concurrent.futures
import gc
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from companion import clock
from companion.flight.actions import ActionRunner, target_passes
from companion.flight.autopilots import adapter_for
from companion.flight.commander import Commander, CompanionError, result_name
from companion.flight.fence import fence_violation
from companion.flight.limits import (DEFAULT_MARGIN, HeadingRule, Limits, default_params, drag_feedforward, flight_limits,
                                     heading_rule, param_names)
from companion.flight.planning import (ALLOCATORS, DEFAULT_CORRIDOR, TIMEOPT, TIMEOPT_START, FlightPlan, HandOverError,
                                       PlanningError,
                                       corridor_reserve, plan_route)
from companion.flight.report import FlightReport, WaypointResult
from companion.flight.streamer import Streamer
from companion.flight.watchdog import StallMonitor, Stop, is_pause_mode
from companion.mavlink import mission_transfer
from companion.mavlink.change_detect import ChangeDetector, FenceWatch, changed, fence_changed
from companion.mavlink.dialect import mavlink
from companion.mavlink.link import Link, LinkError
from companion.mavlink.mission_transfer import DownloadConfig, DownloadError
from companion.mavlink.signing import load_key
from companion.mavlink.statustext import StatusTexts
from companion.mission.geofence import Fence, FenceError, fence_from_items
from companion.mission.model import Mission
from companion.mission.progress import MissionProgress
from companion.mission.route import Route, RouteError, build_route, flown_deviation

log = logging.getLogger(__name__)
# a re-plan whose planning overruns its hand-over plans again for a later one, at most this many
# times in all, with a lead of at most REPLAN_MAX_LEAD_S (companion seconds) while the old plan flies on
REPLAN_TRIES = 3
REPLAN_MAX_LEAD_S = 2.0


def already_flying(st) -> bool:
    """Armed and in the air (EXTENDED_SYS_STATE; without it, more than 1 m above home)."""
    if not st.armed:
        return False
    if st.landed_state is not None and st.landed_state != mavlink.MAV_LANDED_STATE_UNDEFINED:
        return st.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND
    return st.relative_alt is not None and st.relative_alt > 1.0

__all__ = ["Companion", "CompanionConfig", "CompanionError", "FlightReport", "WaypointResult"]


@dataclass
class CompanionConfig:
    connect: str = "udpin:0.0.0.0:14540"
    allocator: str = TIMEOPT            # timeopt (time-optimal corridor planner) | learned | ... | tvp
    corridor: float = DEFAULT_CORRIDOR  # m either side of the drawn lines (timeopt)
    drag_ff: float | None = None        # 1/s drag feed-forward (None: SIH_KDV / SIH_MASS where reported, else 0)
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
    warmup_timeout_s: float = 120.0     # loading the planner: the learned model's torch, numba's first compile
    handover_s: float = 0.02            # least lead of a re-plan's hand-over (one tick at 50 Hz)
    poll_s: float = 1.0                 # ArduPilot mission re-download period
    set_current_retry_s: float = 1.2    # re-send MISSION_SET_CURRENT until MISSION_CURRENT shows it (PX4: 1 Hz)
    set_current_attempts: int = 5
    fence_margin_m: float = 2.0         # how far inside the geofence every plan must stay (the corridor)
    download: DownloadConfig = field(default_factory=DownloadConfig)
    once: bool = True                   # end after the first mission is flown


class Companion:
    def __init__(self, config: CompanionConfig, *, status=None):
        self.cfg = config
        self._status_cb = status or (lambda line: print(line, flush=True))
        self.report = FlightReport(allocator_requested=config.allocator)
        self.link: Link | None = None
        self.adapter = None                 # companion.flight.autopilots: PX4 or ArduPilot
        self.commander: Commander | None = None
        self.streamer: Streamer | None = None
        self.monitor: StallMonitor | None = None
        self.actions: ActionRunner | None = None   # the mission's camera/gimbal/servo/ROI items (flight/actions.py)
        self._stop_event = threading.Event()
        self._stop_why: Stop | None = None
        self._took_control = False   # we armed, took off or engaged: a stop requests hold from then on
        self._heap_frozen = False    # _settle_heap froze the heap before streaming (undone at shutdown)
        self._stop_lock = threading.Lock()
        self._halted = threading.Event()   # the first stop's work (hold request) is over: the link may close
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._warm: concurrent.futures.Future | None = None  # the planner's warm-up (first plan waits for it)
        self.mission: Mission | None = None
        self.route: Route | None = None
        self.plan: FlightPlan | None = None
        self.limits: Limits | None = None   # what the mission is planned at
        self.ceiling: Limits | None = None  # margin x the hard maxima: what DO_CHANGE_SPEED may reach
        self.heading: HeadingRule | None = None   # AUTO's heading rule and yaw limits (the parameters)
        self.drag_ff: tuple[float, str] = (0.0, "none")   # (1/s, source): flight/limits.drag_feedforward
        self._last_progress = -1
        self._allocator = config.allocator   # what we plan with (tvp if the learned one cannot load)
        self._unavailable: str | None = None
        self.timing: dict = {}  # monotonic times: last_item (of the latest download), for the benchmark
        self.fence: Fence | None = None          # the vehicle's geofence (every plan is checked against it)
        self.fence_items: list | None = None
        self.rally_items: list | None = None     # downloaded for the record
        self._fence_version = 0                  # bumped on every new fence (a refused mission may now fit)
        self._fence_watch: FenceWatch | None = None
        self._plan_wall_s = 0.05      # the latest _make_plan from its start to its fence check (a hand-over waits on it)
        self.progress = MissionProgress()        # current item, passes, actions done/skipped, pause
        self.texts: StatusTexts | None = None    # STATUSTEXT to the ground station
        self._detector: ChangeDetector | None = None
        self._set_current_asks = (None, 0, 0.0)  # (item, times asked, when last)
        self._earlier_targets: dict = {}          # seq -> (Target, closest m) of the plans flown before

    # --- public ----------------------------------------------------------------------------
    def status(self, line: str) -> None:
        log.info(line)
        try:
            self._status_cb(line)
        except Exception:  # a broken status sink must not take the flight down
            pass

    def tell(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """A STATUSTEXT to the pilot's ground station (rate-limited; see companion.mavlink.statustext)."""
        if self.texts is not None:
            try:
                self.texts.send(text, severity)
            except Exception as exc:   # never let a message take the flight down
                log.warning("statustext failed: %s", exc)

    def stop(self, reason: str = "stopped by the user: streaming stopped, hold requested.") -> None:
        """Stop from any thread: ends streaming and requests hold (also what Ctrl-C does)."""
        self._halt(Stop(reason, hold=True))

    def run(self) -> FlightReport:
        """The seven steps of the module docstring; a user-visible failure ends it in one sentence."""
        try:
            self._connect()                                   # 1
            self.limits = self._read_limits()                 # 2
            self.status(f"limits: {self.limits.describe()}")
            self.status(f"heading: {self.heading.describe()}; drag feed-forward {self.drag_ff[0]:g}/s ({self.drag_ff[1]})")
            detector = ChangeDetector(self.link, self.adapter.key, poll_s=self.cfg.poll_s, progress=self.progress)
            self._detector = detector
            self._fence_watch = FenceWatch(self.link, poll_s=self.cfg.poll_s)
            try:
                if self._first_plan(detector) and not self._stopped():       # 3
                    took_off = self._prepare_vehicle()                           # 4
                    if not self._stopped() and self._engage(took_off):          # 5
                        self._fly(detector)                                      # 6, 7
            finally:
                detector.close()
                self._fence_watch.close()
        except (CompanionError, LinkError) as exc:
            self._finish_reason(str(exc))
            self.report.errors.append(str(exc))
            self.status(f"error: {exc}")
        finally:
            self._shutdown()
        return self.report

    # --- 1: connect ----------------------------------------------------------------------------
    def _connect(self) -> None:
        """Open the link, wait for the autopilot, pick its adapter, ask for what we need."""
        cfg = self.cfg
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
        self.texts = StatusTexts(self.link)
        self._warm = self._pool.submit(self._warm_up)  # overlaps with waiting for the vehicle
        st = self.link.wait_vehicle(cfg.connect_timeout_s)
        self.report.autopilot, self.report.sysid = st.autopilot, st.sysid
        self.adapter = adapter_for(st.autopilot)
        if self.adapter is None:
            raise CompanionError(f"system {st.sysid} is an autopilot this app does not know (MAV_AUTOPILOT "
                                 "other than PX4 or ArduPilot); connect to a PX4 or ArduPilot vehicle.")
        self.commander = Commander(self.link, self.adapter, cfg, status=self.status, stop_event=self._stop_event)
        self.status(f"connected to {self.adapter.name} sysid {st.sysid}")
        self._request_streams()
        self._wait_setup()

    def _request_streams(self) -> None:
        for msgid, hz in self.adapter.streams.items():
            self.link.set_message_interval(msgid, hz)

    # --- helpers of step 1 ---------------------------------------------------------------------
    def _warm_up(self) -> None:
        """Load the allocator before a mission arrives (the learned one imports torch: seconds)."""
        import planner
        w = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 3.0, -1.0], [0.0, 5.0, -2.0]])
        try:
            if self.cfg.allocator == TIMEOPT:
                planner.plan_leg(w, start=TIMEOPT_START)   # loads the learned start's model too
            else:
                planner.allocate(w, None, self.cfg.allocator)
        except Exception as exc:
            if self.cfg.allocator in ("learned", "learned+refine"):
                self._allocator = "tvp"  # don't pay for a failing load on every plan
                self._unavailable = f"the {self.cfg.allocator} allocator is not available ({exc}); planned with tvp"
                self.report.notes.append(self._unavailable)
                self.status(f"note: {self._unavailable}")
            else:
                self.status(f"note: the {self.cfg.allocator} allocator failed a warm-up run ({exc})")

    def _wait_setup(self) -> None:
        st = self.link.state
        deadline = clock.monotonic() + self.cfg.setup_timeout_s
        next_request = 0.0
        said = None
        while clock.monotonic() < deadline and not self._stopped():
            missing = [name for name, v in (("EKF origin", st.origin), ("home position", st.home),
                                            ("local position", st.position)) if v is None]
            if not missing:
                return
            if clock.monotonic() >= next_request:
                if st.origin is None:
                    self.commander.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
                if st.home is None:
                    self.commander.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
                if st.position is None:
                    self._request_streams()
                next_request = clock.monotonic() + 1.0
            line = f"waiting for the {', '.join(missing)} (GPS fix / EKF)"
            if line != said:
                self.status(line)
                said = line
            clock.sleep(0.05)
        if not self._stopped():
            raise CompanionError(f"the autopilot gave no {', '.join(missing)} within {self.cfg.setup_timeout_s:g} s; "
                                 "it needs a GPS fix and a healthy EKF before a mission can be flown.")

    # --- 2: limits -----------------------------------------------------------------------------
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
                deadline = clock.monotonic() + 0.5
                while clock.monotonic() < deadline and any(n not in values for n in names):
                    m = sub.get(deadline - clock.monotonic())
                    if m is None:
                        break
                    pid = m.param_id if isinstance(m.param_id, str) else bytes(m.param_id).decode("ascii", "replace")
                    pid = pid.rstrip("\x00")
                    if pid in names and math.isfinite(m.param_value):
                        values[pid] = float(m.param_value)
        defaults = default_params(st.autopilot)
        unanswered = [n for n in names if n not in values and not self.adapter.may_go_unanswered(n)]
        if unanswered:
            self.report.notes.append(f"the autopilot did not report {', '.join(unanswered)}: planning with their "
                                     "documented defaults")
            self.status(self.report.notes[-1])
        for n in names:
            if n in defaults:
                values.setdefault(n, defaults[n])
        c = self.cfg
        flags = {"v_horizontal": ("--vmax", c.vmax), "v_up": ("--v-up", c.v_up), "v_down": ("--v-down", c.v_down),
                 "a_horizontal": ("--amax", c.amax), "jerk": ("--jmax", c.jmax)}
        user = Limits(**{k: v for k, (_, v) in flags.items()},
                      sources={k: flag for k, (flag, v) in flags.items() if v is not None})
        limits, self.ceiling = flight_limits(st.autopilot, values, user, self.cfg.limit_margin)
        self.heading = heading_rule(st.autopilot, values)
        self.drag_ff = drag_feedforward(st.autopilot, values, self.cfg.drag_ff)
        return limits

    # --- 3: the mission and its plan --------------------------------------------------------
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
                   skip_takeoff=False, start_yaw=None, from_item: int | None = None) -> tuple[Route, FlightPlan]:
        st = self.link.state
        # the heading goes on from the streamed one (a hand-over) or turns from the vehicle's own
        yaw, yaw_rate, yaw_acc = start_yaw if start_yaw is not None else (st.yaw, 0.0, 0.0)
        route = build_route(mission, origin=st.origin, home=st.home, autopilot=st.autopilot)
        if skip_takeoff:
            route = route.without_takeoff()
        first = next((t.seq for t in route.targets if t.seq >= 0), None)
        if from_item is not None and first is not None and from_item > first:
            route = route.from_item(from_item)   # what AUTO flies after a set-current: straight to item k
        # a plan's time budget starts once the planner is loaded: a fresh install's first plan
        # compiles the time-optimal planner's kernel (numba, seconds; cached afterwards)
        warm = self._warm
        if warm is not None and not warm.done():
            self.status("loading the planner (a first run after installing compiles it: seconds)")
            try:
                warm.result(timeout=self.cfg.warmup_timeout_s)
            except concurrent.futures.TimeoutError as exc:
                raise PlanningError(f"the planner did not load within {self.cfg.warmup_timeout_s:g} s") from exc
        # the allocator is read when the job runs: the warm-up queued ahead of it may have found
        # the learned one unavailable and switched to tvp
        t_plan = time.perf_counter()
        fut = self._pool.submit(lambda: plan_route(route, self._allocator, self.limits, start=start,
                                                   start_velocity=start_velocity,
                                                   start_acceleration=start_acceleration,
                                                   ceiling=self.ceiling, corridor=self.cfg.corridor,
                                                   heading=self.heading, start_yaw=yaw, start_yaw_rate=yaw_rate,
                                                   start_yaw_acc=yaw_acc,
                                                   corridor_reserve_m=corridor_reserve(self.drag_ff[0] > 0,
                                                                                       self.link.state.autopilot)))
        if self.monitor is not None:
            self.monitor.planning(True)
        try:
            plan = fut.result(timeout=self.cfg.planning_timeout_s)
        except concurrent.futures.TimeoutError as exc:
            raise PlanningError(f"planning took longer than {self.cfg.planning_timeout_s:g} s") from exc
        finally:
            if self.monitor is not None:
                self.monitor.planning(False)
        why = fence_violation(plan, self.fence, margin=self.cfg.fence_margin_m, autopilot=st.autopilot)
        # all of it, not only the planner's own figure: the heading, the turn room and the
        # checks around it took as long again on a go-to, and a lead from the planner's figure
        # alone was overrun (the plan then made twice)
        self._plan_wall_s = time.perf_counter() - t_plan
        if why:
            raise PlanningError(why)
        return route, plan

    # --- the geofence (downloaded with the mission, watched like it) --------------------------
    def _update_fence(self) -> bool:
        """Download the fence when it may have changed; True if a new fence is now in force."""
        watch = self._fence_watch
        reason = watch.reason_to_download() if watch is not None else None
        if reason is None:
            return False
        quick = DownloadConfig(list_timeout=0.5, item_timeout=0.25, retries=2, attempts=1)
        try:
            fm = mission_transfer.download_mission(self.link, quick, mission_type=mavlink.MAV_MISSION_TYPE_FENCE)
        except DownloadError as exc:
            if watch.known is None and not watch.failed:
                self.status(f"note: the geofence could not be downloaded ({exc}); plans are not checked "
                            "against it (the autopilot still enforces its own)")
            watch.downloaded(None)
            return False
        watch.downloaded(fm.items)
        if self.rally_items is None:
            try:
                self.rally_items = mission_transfer.download_mission(
                    self.link, quick, mission_type=mavlink.MAV_MISSION_TYPE_RALLY).items
            except DownloadError:
                self.rally_items = []
        if not fence_changed(self.fence_items, fm.items):
            return False
        first = self.fence_items is None
        self.fence_items = list(fm.items)
        try:
            fence = fence_from_items(fm.items, self.link.state.origin)
        except FenceError as exc:
            msg = f"geofence not usable: {exc}"
            self.report.errors.append(msg)
            self.status(msg + " Plans are checked against the last good fence.")
            return False
        if not first or fence:
            self.status(f"geofence{'' if first else ' changed'} ({reason}): {fence.describe()}")
        self.fence = fence
        self._fence_version += 1
        return not first

    def _recheck_fence(self) -> None:
        """A new fence while flying: what is left of the plan must keep to it, else hold."""
        pp = self.streamer.plan_progress() if self.streamer is not None else None
        if pp is None:
            return
        plan, tau = pp
        why = fence_violation(plan, self.fence, margin=self.cfg.fence_margin_m, autopilot=self.link.state.autopilot,
                              t_from=tau)
        if why:
            self.report.errors.append(f"the new geofence is broken by the plan: {why}")
            self._halt(Stop(f"the new geofence is broken by the plan ({why}): hold requested.", hold=True))
        else:
            self.status("the rest of the plan keeps to the new geofence")

    def _first_plan(self, detector: ChangeDetector) -> bool:
        """Download and plan until a mission can be flown; False if we gave up (stop reason set)."""
        deadline = None if self.cfg.mission_wait_s is None else clock.monotonic() + self.cfg.mission_wait_s
        said_waiting = False
        refused: Mission | None = None
        while not self._stopped():
            if deadline is not None and clock.monotonic() > deadline:
                last = self.report.errors[-1] if self.report.errors else "no mission on the vehicle"
                self._finish_reason(f"no flyable mission within {self.cfg.mission_wait_s:g} s ({last}); "
                                    "the vehicle was not moved.")
                return False
            reason = detector.reason_to_download()
            retry = None
            if refused is not None and self._update_fence():
                retry, refused = refused, None   # a new fence: the refused mission may fit it now
            if reason is None and retry is None:
                clock.sleep(0.05)
                continue
            m = retry if reason is None else self._download(detector)
            if m is None:
                continue
            version = self._fence_version
            self._update_fence()
            if version != self._fence_version:
                refused = None
            if len(m.items) <= m.drawn_from():   # none, or only ArduPilot's home item: nothing uploaded yet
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
                self.tell(msg, mavlink.MAV_SEVERITY_ERROR)
                refused = m
                continue
            except Exception as exc:  # a planner bug must not move the vehicle either
                msg = f"planning failed ({type(exc).__name__}: {exc})"
                self.report.errors.append(msg)
                self.status(msg + "; waiting for a new upload, the vehicle was not moved.")
                refused = m
                continue
            self.mission, self.route, self.plan = m, route, plan
            self.progress.restart(m)
            self._note_plan(plan)
            self.status(f"planned {plan.total_time:.1f} s in {plan.planning_time_s * 1e3:.1f} ms "
                        f"({self.report.allocator_flown}; {plan.figures()})")
            self.tell(f"mission planned: {len(m.items)} items, {plan.total_time:.0f} s of flight, "
                      f"within {self.cfg.corridor:g} m of the lines")
            return True
        return False

    def _note_plan(self, plan: FlightPlan) -> None:
        self.report.planning_time_s = plan.planning_time_s
        self.report.planned_duration_s = plan.total_time
        self.report.allocator_flown = plan.allocator_flown
        if self._unavailable and plan.allocator_flown == "tvp":
            self.report.allocator_flown = f"tvp ({self.cfg.allocator} unavailable)"
        self.report.end_action = plan.end_action
        self.report.stop_and_go_s = plan.stop_and_go_time
        self.report.corridor_deviation_m = plan.corridor_deviation
        for n in plan.notes:
            if n not in self.report.notes:
                self.report.notes.append(n)

    # --- 4: arm and take off (where the firmware wants it before the stream) ------------------
    def _prepare_vehicle(self) -> bool:
        """With `arm`, whatever the adapter needs before streaming (ArduPilot: GUIDED, arm, take
        off); without it, wait for the pilot to arm, then what the adapter needs on the ground
        (ArduPilot: GUIDED, take off). True if the vehicle took off here."""
        st = self.link.state
        if st.armed:
            return False
        if not self.cfg.arm:
            self.status("planned; the vehicle is disarmed - waiting for the pilot to arm (or pass --arm)")
            while not st.armed and not self._stopped():
                clock.sleep(0.1)
                self.commander.check_link()
            if self._stopped() or already_flying(st):
                return False            # (taken off by hand: _engage leaves it to the pilot)
            return self.adapter.after_pilot_armed(self)
        self._took_control = True
        return self.adapter.before_streaming(self)  # PX4 arms after the offboard switch (step 5)

    # --- 5: stream, engage, plan from where the vehicle is ---------------------------------------
    def _engage(self, took_off: bool) -> bool:
        """Prime the stream, switch to offboard/guided, re-plan from the present state and start
        flying it; False if a stop came on the way."""
        cfg, st = self.cfg, self.link.state
        self._settle_heap()
        self.monitor = StallMonitor(self._halt, stall_s=cfg.stall_s,
                                    planning_timeout_s=cfg.planning_timeout_s).start()
        self.streamer = Streamer(self.link, rate_hz=cfg.rate_hz, stray_m=cfg.stray_m, on_stop=self._halt,
                                 drag_ff=self.drag_ff[0], monitor=self.monitor, on_pause=self._on_pause)
        self.streamer.start(st.position, st.yaw)
        if self.heading is not None:
            self.streamer.set_yaw_limits(self.heading.rate, self.heading.acc)
        self.status(f"streaming setpoints at {cfg.rate_hz:g} Hz")
        if self._sleep(cfg.prime_s):
            return False
        if not took_off and already_flying(st) and not st.in_offboard and not self._wait_for_the_pilot():
            return False
        self._took_control = True
        self.adapter.engage(self)
        self.status(self.adapter.engaged_line)
        # plan again from where the vehicle is now (it may have taken off or drifted)
        try:
            route, plan = self._make_plan(self.mission, start=np.asarray(st.position, float),
                                          skip_takeoff=took_off, start_yaw=self.streamer.yaw_state_at(clock.monotonic()))
        except Exception as exc:
            self._halt(Stop(f"planning failed at engagement ({exc}): hold requested.", hold=True))
            return False
        self.route, self.plan = route, plan
        self._note_plan(plan)
        self.streamer.set_plan(plan)
        self.streamer.guard(True)
        self.actions = ActionRunner(self.link, self.streamer, status=self.status, results=self.report.actions,
                                    done=self.progress.done, notify=self.tell).start()
        self._schedule_actions(route, plan)
        self._follow_plan(plan)
        return True

    def _settle_heap(self) -> None:
        """Freeze what the imports, the model and the plan left on the heap (gc.freeze) before the
        stream starts. It is ~10^5 objects or more: an automatic full collection of them in flight
        held the interpreter 0.25-0.4 s on a 2-core computer (measured with gc.callbacks in the
        sim_tests' processes), 12-20 missed setpoints at 50 Hz and a tripped stall watchdog. Later
        collections see only what the flight itself allocates. No gc.collect() first: on a large
        heap (one process that has run hundreds of flights) it held the interpreter for seconds
        itself. Undone at shutdown, so that a long-lived process can free it."""
        gc.freeze()
        self._heap_frozen = True

    def _wait_for_the_pilot(self) -> bool:
        """The vehicle was flying when we came (a restart of the service in the air, a pilot who
        took off by hand): it is the pilot's until they select offboard/guided. Stream its present
        position meanwhile (PX4 takes OFFBOARD only while setpoints arrive); False on a stop."""
        st, label = self.link.state, self.adapter.mode_label("offboard")
        msg = (f"the vehicle is already flying ({st.mode_name}): the companion does not take it over; "
               f"select {label} to fly the mission from where it is")
        self.status(msg)
        self.tell(msg, mavlink.MAV_SEVERITY_NOTICE)
        self.streamer.follow_vehicle = True
        while not st.in_offboard:
            if self._stopped():
                return False
            if not st.armed:
                self._halt(Stop("the vehicle disarmed before the pilot selected "
                                f"{label}: the mission was not flown.", hold=False))
                return False
            self.commander.check_link()
            clock.sleep(0.05)
        self.status(f"the pilot selected {label}: flying the mission from the vehicle's position")
        return True

    def _schedule_actions(self, route: Route, plan: FlightPlan) -> None:
        """Give the action runner the plan's actions (after the stream has it: never delays a hand-over)."""
        sched = self.actions.set_plan(plan, route)
        if sched:
            self.status(f"{len(sched)} mission action(s) on the timeline: " + ", ".join(
                f"item {s.action.item.seq} {s.action.name} at {s.t:.1f} s" for s in sched[:8])
                + (" ..." if len(sched) > 8 else ""))

    # --- 6: fly, watching for a new upload; 7: the end action --------------------------------
    def _fly(self, detector: ChangeDetector) -> None:
        while not self._stopped():
            if self.progress.paused:
                self._while_paused()
                continue
            if self.streamer.wait_done(0.1):
                if self._stopped() or self.streamer.stopped is not None:
                    return
                if self.progress.paused:
                    continue
                self._end_of_mission()
                return
            self._progress()
            self._keep_current()
            if self._update_fence():
                self._recheck_fence()
                if self._stopped():
                    return
            k = detector.foreign_current()
            if k is not None:
                self._go_to(k, detector)
                continue
            reason = detector.reason_to_download()
            if reason is None:
                continue
            m = self._download(detector)
            if m is None or not changed(self.mission, m):
                continue
            self.status(f"new mission detected ({reason}): {len(m.items)} items, re-planning")
            self._new_upload(m)

    # --- the current item, "go to item k", edits in flight ------------------------------------
    def _follow_plan(self, plan: FlightPlan) -> None:
        """The plan the stream flies (now or from its hand-over): its passes set the current item."""
        self._remember_targets()
        self.progress.set_schedule(plan, target_passes(plan))
        self.report.current_item = self.progress.target
        self._set_current_asks = (None, 0, 0.0)
        if self._detector is not None:
            self._detector.resync()
        self._keep_current()

    def _keep_current(self) -> None:
        """Move the target on as the plan passes it; (re-)send MISSION_SET_CURRENT until the
        autopilot's MISSION_CURRENT shows it (the mission protocol's retry: no ack but that)."""
        pp = self.streamer.plan_progress() if self.streamer is not None else None
        if pp is not None:
            self.progress.advance(*pp)
        pr = self.progress
        k = pr.target
        if k is None or not pr.needs_setting() or self.commander is None:
            return
        item, n, last = self._set_current_asks
        now = clock.monotonic()
        if item != k:
            item, n, last = k, 0, -math.inf
        if now - last < self.cfg.set_current_retry_s:
            return
        if n >= self.cfg.set_current_attempts:
            if n == self.cfg.set_current_attempts:
                self.report.notes.append(f"the autopilot did not show item {k} as current after {n} requests")
                self.status(f"note: {self.report.notes[-1]} (MISSION_SET_CURRENT); the flight goes on")
                self._set_current_asks = (item, n + 1, now)
            return
        pr.ask(k, now)
        self.commander.set_current(k)
        self.report.current_item = k
        self._set_current_asks = (item, n + 1, now)

    def _go_to(self, k: int, detector: ChangeDetector) -> None:
        """Somebody else made item k current: fly there from the present moving state."""
        if not detector.uses_ids():
            # no mission ids (ArduPilot): an upload also moves the current item - look first
            m = self._download(detector)
            if m is not None and changed(self.mission, m):
                self.status(f"new mission detected (the current item moved to {k}): {len(m.items)} items, re-planning")
                self._new_upload(m)
                return
        full = build_route(self.mission, origin=self.link.state.origin, home=self.link.state.home,
                           autopilot=self.link.state.autopilot)
        if not any(t.seq >= k for t in full.targets):
            self.status(f"note: item {k} was made current, but no waypoint is at or after it; flying on as before")
            self.tell(f"set-current to item {k} ignored: no waypoint at or after it", mavlink.MAV_SEVERITY_WARNING)
            return
        t0 = clock.monotonic()
        if not self._replan(self.mission, from_item=k, label=f"go to item {k}"):
            return
        skipped = self.progress.skip_before(k, full.actions, f"go to item {k}")
        for sk in skipped:
            self.report.skipped_actions.append(f"{sk.what}: skipped ({sk.why})")
        line = f"go to item {k}: re-planned in {(clock.monotonic() - t0) * 1e3:.0f} ms"
        if skipped:
            line += "; skipped " + ", ".join(sk.what for sk in skipped)
        self.status(line)
        self.tell(line, mavlink.MAV_SEVERITY_NOTICE)

    def _new_upload(self, m: Mission) -> None:
        """An upload in flight: continue at the current target if everything up to it is
        unchanged, else restart where the autopilot's current item now is."""
        verdict, k = self.progress.upload_verdict(m)
        if verdict == "continue":
            self.progress.keep(m)
            if self._replan(m, from_item=k, label=f"continuing at item {k}"):
                line = f"continuing at item {k}: the items up to it are unchanged"
                self.status(line)
                self.tell(f"continuing at item {k}", mavlink.MAV_SEVERITY_NOTICE)
            return
        st = self.link.state
        k = st.mission_seq if st.mission_seq is not None else 0
        first = next((it.seq for it in m.items if it.seq > 0 or st.autopilot != "ardupilot"), 0)
        k = max(k, first)
        self.progress.restart(m)
        if self._replan(m, from_item=k, label=f"restarting at item {k}"):
            self._earlier_targets = {}     # the old mission's points are not this one's
            line = f"restarting at item {k}: items before the current one changed"
            self.status(line)
            self.tell(line, mavlink.MAV_SEVERITY_NOTICE)

    def _replan(self, m: Mission, *, from_item: int | None = None, label: str = "re-planned") -> bool:
        # take over as soon as a plan can be ready: two ticks, or twice the last planning time
        last = clock.from_wall(self._plan_wall_s)
        lead = max(self.cfg.handover_s, min(0.5, 2.0 * last + 0.005))
        for attempt in range(REPLAN_TRIES):
            handover = clock.monotonic() + lead
            pos, vel, acc = self.streamer.state_at(handover)
            yaw = self.streamer.yaw_state_at(handover)
            t0 = clock.monotonic()
            try:
                route, plan = self._make_plan(m, start=pos, start_velocity=vel, start_acceleration=acc,
                                              start_yaw=yaw, from_item=from_item)
            except (RouteError, PlanningError, ValueError) as exc:
                if isinstance(exc, HandOverError) and attempt + 1 < REPLAN_TRIES:
                    # this state cannot be braked within the limits (ArduPilot SITL: near 10 m/s, still
                    # accelerating, at 1 m/s^3): the old plan flies on; plan again from a later state of it
                    lead = min(REPLAN_MAX_LEAD_S, lead + 0.5)
                    self.status(f"{label}: {exc} Planning again for a hand-over {lead * 1e3:.0f} ms ahead")
                    continue
                self.report.errors.append(f"new mission refused: {exc}")
                self._halt(Stop(f"the new mission cannot be flown ({exc}): hold requested.", hold=True))
                return False
            except Exception as exc:
                self._halt(Stop(f"re-planning failed ({type(exc).__name__}: {exc}): hold requested.", hold=True))
                return False
            if clock.monotonic() <= handover:
                break
            # planning overran the hand-over (a busy computer): the old plan is still being flown,
            # so plan again from its state at a later hand-over (ArduPilot SITL: once in 9 re-plans;
            # stopping at the last setpoint there braked a 5 m/s vehicle to a point behind it)
            took = clock.monotonic() - t0
            lead = min(REPLAN_MAX_LEAD_S, max(2.0 * lead, 1.5 * took + 0.05))
            if attempt + 1 < REPLAN_TRIES:
                self.status(f"{label}: planning took {took * 1e3:.0f} ms, past the hand-over; planning again for "
                            f"a hand-over {lead * 1e3:.0f} ms ahead")
        else:
            # overrun every time: the state it started from is gone; plan from the present
            self.streamer.hold()
            try:
                route, plan = self._make_plan(m, start=np.asarray(self.link.state.position, float),
                                              start_yaw=self.streamer.yaw_state_at(clock.monotonic()), from_item=from_item)
            except Exception as exc:
                self._halt(Stop(f"re-planning failed ({exc}): hold requested.", hold=True))
                return False
            handover = clock.monotonic()
        self.mission, self.route, self.plan = m, route, plan
        self.report.mission_items = len(m.items)
        self.report.replans += 1
        self._note_plan(plan)
        self.streamer.set_plan(plan, handover)
        if self.actions is not None:
            self._schedule_actions(route, plan)   # actions already sent are not sent again (by seq)
        self._follow_plan(plan)
        self._last_progress = -1
        self.status(f"{label}: {plan.total_time:.1f} s planned in {plan.planning_time_s * 1e3:.1f} ms "
                    f"({self.report.allocator_flown})")
        return True

    # --- the pilot's pause ------------------------------------------------------------------------
    def _on_pause(self, why: Stop) -> None:
        """From the stream's thread: the pilot selected HOLD/LOITER (watchdog.py)."""
        self.progress.pause()
        self.report.pauses += 1
        k = self.progress.target
        self.status(f"{why.reason} (next: item {k})")
        self.tell(f"paused by the pilot at item {k}; select {self.adapter.mode_label('offboard')} to fly on",
                  mavlink.MAV_SEVERITY_NOTICE)

    def _while_paused(self) -> None:
        """Wait for the pilot: OFFBOARD/GUIDED again -> fly on from the current target; another
        mode, a disarm or a lost link -> the end (a final stop)."""
        st = self.link.state
        since = self.progress.paused_since or 0.0
        if self._sleep(0.05):
            return
        silent = math.inf if st.last_rx_time is None else clock.monotonic() - st.last_rx_time
        if silent > 1.5:
            self._halt(Stop(f"no heartbeat nor any other message from the autopilot for {silent:.1f} s while paused "
                            "(link lost): the mission is ended.", hold=False, failsafe=True))
            return
        if st.heartbeat_time is None or st.heartbeat_time <= since:
            return
        if not st.armed:
            self._halt(Stop("the vehicle disarmed while paused: the mission is ended.", hold=False))
            return
        if st.in_offboard:
            self._resume()
            return
        if not is_pause_mode(st.autopilot, st.mode_name):
            self._halt(Stop(f"the pilot switched to {st.mode_name} while paused: streaming stopped, the app will not "
                            "take control back by itself.", hold=False, failsafe=True))

    def _resume(self) -> None:
        """The pilot gave control back: plan from the present state to the current target and go on."""
        st = self.link.state
        k = self.progress.target
        cur = st.mission_seq
        if cur is not None and k is not None and cur != k and not self.progress.is_own(cur):
            # the pilot chose another item while paused (a set-current in HOLD): that is where to go
            full = build_route(self.mission, origin=st.origin, home=st.home, autopilot=st.autopilot)
            if any(t.seq >= cur for t in full.targets):
                for sk in self.progress.skip_before(cur, full.actions, f"go to item {cur}"):
                    self.report.skipped_actions.append(f"{sk.what}: skipped ({sk.why})")
                self.status(f"the current item was set to {cur} while paused: flying on to it")
                k = cur
        pos = np.asarray(st.position, float)
        vel = np.asarray(st.velocity if st.velocity is not None else (0.0, 0.0, 0.0), float)
        try:
            route, plan = self._make_plan(self.mission, start=pos, start_velocity=vel, start_acceleration=np.zeros(3),
                                          from_item=k)
        except Exception as exc:
            self.progress.resume()
            self._halt(Stop(f"cannot fly on after the pause ({exc}): hold requested.", hold=True))
            return
        self.progress.resume()
        self.route, self.plan = route, plan
        self.report.replans += 1
        self._note_plan(plan)
        self.streamer.set_plan(plan)
        self.streamer.guard(True)
        if self.actions is not None:
            self._schedule_actions(route, plan)
        self._follow_plan(plan)
        line = f"resumed: flying on to item {k} ({plan.total_time:.1f} s planned)"
        self.status(line)
        self.tell(f"resumed at item {k}", mavlink.MAV_SEVERITY_NOTICE)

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
        if self.actions is not None:
            self.actions.finish()    # the items after the last waypoint, before the end action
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
        self.tell(f"mission done: {sum(w.reached for w in self.report.waypoints)}/{len(self.report.waypoints)} "
                  f"waypoints reached, {action}")

    def _request_end_action(self, action: str, persist_s: float = 0.0) -> None:
        """Ask for hold/land/RTL (commander); an unanswered or refused request is reported."""
        ack = self.commander.request_end_action(action, persist_s)
        if persist_s and not self.link.state.in_offboard:
            return
        if ack is None or ack.result != mavlink.MAV_RESULT_ACCEPTED:
            self.report.errors.append(f"the {action} request was not accepted "
                                      f"({'no answer' if ack is None else result_name(ack.result)})")
            self.status(f"warning: {self.report.errors[-1]}; take control with the transmitter.")

    # --- stopping ------------------------------------------------------------------------------
    def _halt(self, why: Stop) -> None:
        with self._stop_lock:
            if self._stop_why is not None:
                return
            self._stop_why = why
        try:
            self._halt_work(why)
        finally:
            self._halted.set()

    def _halt_work(self, why: Stop) -> None:
        self._stop_event.set()
        if self.actions is not None:
            self.actions.halt()
        if self.streamer is not None:
            self.streamer.stop(why)
        if self.monitor is not None:
            self.monitor.close()
        self.report.failsafe_seen |= why.failsafe
        self._finish_reason(why.reason)
        self.status(f"stop: {why.reason}")
        self.tell(f"companion stopped: {why.reason}", mavlink.MAV_SEVERITY_WARNING)
        # a vehicle we set moving (armed, taking off, engaging) is asked to hold; one that was the
        # pilot's all along (we were waiting for them) is left alone
        engaged = self.streamer is not None and self.streamer.guard_since is not None
        ours = self._took_control and self.link is not None and self.link.state.armed
        if why.hold and (engaged or ours) and self.link is not None and self.link.state.sysid is not None:
            try:
                self._request_end_action("hold")
            except Exception as exc:
                log.warning("hold request failed: %s", exc)

    def _stopped(self) -> bool:
        return self._stop_event.is_set()

    def _sleep(self, seconds: float) -> bool:
        """Sleep unless stopped; True if a stop came."""
        return clock.wait(self._stop_event, seconds)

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
        self.report.time_dilation_s = s.stats.dilation_s
        self.report.clock_rate_min = s.stats.min_rate
        if self.route is not None and self.route.visits and s.stats.track:
            w = [v[0] for v in self.route.visits]
            self.report.flown_deviation_m = flown_deviation(list(s.stats.track), w, [v[1] for v in self.route.visits])
        # the last plan's targets in flying order (a DO_JUMP's laps each), after the items only
        # earlier plans flew (passed before a "continue", skipped by a "go to")
        final = [(t, d) for t, d in s.targets if t.seq >= 0]
        seqs = {t.seq for t, _ in final}
        earlier = [self._earlier_targets[k] for k in sorted(self._earlier_targets) if k not in seqs]
        self.report.waypoints = [WaypointResult(t.seq, tuple(float(v) for v in t.position), t.acceptance_radius,
                                                float(d), bool(d <= t.acceptance_radius))
                                 for t, d in earlier + final]

    def _remember_targets(self) -> None:
        """Keep how close the plans flown so far came to their targets (the report lists them all)."""
        s = self.streamer
        for t, d in (list(s.targets) if s is not None else []):
            if t.seq >= 0 and (t.seq not in self._earlier_targets or d < self._earlier_targets[t.seq][1]):
                self._earlier_targets[t.seq] = (t, d)

    def _shutdown(self) -> None:
        if self._heap_frozen:
            gc.unfreeze()
            self._heap_frozen = False
        if self.actions is not None:
            self.actions.stop()
        if self.streamer is not None:
            self.streamer.stop()
            self.streamer.join()
            self._collect()
        if self.monitor is not None:
            self.monitor.close()
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self._stop_why is not None:
            # a stop from another thread (Ctrl-C, SIGTERM, the stream) may still be asking for
            # hold: closing the link under it would leave the vehicle at the last setpoint
            clock.wait(self._halted, 5.0)
        if self.link is not None:
            self.link.close()
        if not self.report.stop_reason:
            self.report.stop_reason = "ended"
