"""The safety watchdog: when to stop streaming, and why, in plain words.

`check_vehicle(state, ...)` is called by the streamer before every setpoint once the
vehicle is engaged; `StallMonitor` runs in its own thread and catches what the streamer
cannot see about itself (a stream loop or a planner that stopped making progress).

Rules (each stop is final - the app never re-engages by itself - except the pilot's pause):
- the pilot switched to HOLD (PX4 AUTO.LOITER, QGC's Pause) / LOITER or BRAKE (ArduCopter; QGC's Pause), with no
  failsafe in sight -> a pause (Stop.pause): the app keeps the mission and its progress,
  streams the vehicle's own position (PX4 takes OFFBOARD again only while setpoints arrive)
  and flies on when the pilot selects OFFBOARD/GUIDED again;
- the pilot (or a failsafe) switched to any other mode, or to hold in a failsafe (heartbeat
  system_status CRITICAL/EMERGENCY, or a "failsafe" STATUSTEXT just before) -> stop; no hold
  request, the pilot's choice stands;
- the vehicle disarmed -> stop;
- nothing at all from the autopilot for more than 1.5 s -> link lost: stop and request hold
  (the autopilot runs its own offboard-loss failsafe; we must not resume into it). Link loss
  is decided on all traffic: on a link losing 20 % of its datagrams the 1 Hz HEARTBEAT goes
  missing four in a row within minutes while hundreds of other messages a second arrive; a
  heartbeat gap then only means the mode is not known for that long (the autopilot ignores
  setpoints outside offboard/guided itself, and the next heartbeat ends the flight if the pilot
  took over);
- no position estimate for more than 1 s, or the vehicle further than `stray_m` from the
  setpoint -> stop and request hold;
- our own setpoint loop late by more than `stall_s`, or a plan not ready `planning_timeout_s`
  after it was needed -> stop and request hold (never resend a stale setpoint).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

from companion import clock

LINK_TIMEOUT_S = 1.5       # nothing at all from the autopilot for this long: link lost
POSITION_TIMEOUT_S = 1.0
# the pilot's pause: PX4's HOLD (QGC's Pause), ArduCopter's LOITER or BRAKE (QGC's Pause sets Brake:
# ArduCopterFirmwarePlugin::pauseVehicle); the pilot may also switch between them while paused
PAUSE_MODES = {"px4": ("AUTO.LOITER",), "ardupilot": ("LOITER", "BRAKE")}


def is_pause_mode(autopilot, mode_name) -> bool:
    return mode_name in PAUSE_MODES.get(autopilot, ())
FAILSAFE_STATES = (5, 6)     # MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY: both autopilots report a failsafe so
FAILSAFE_TEXT_S = 3.0        # a STATUSTEXT mentioning a failsafe this recently makes a hold a failsafe


@dataclass(frozen=True)
class Stop:
    reason: str        # one sentence for the user
    hold: bool         # request hold/loiter from the autopilot
    failsafe: bool = False  # the autopilot took over (mode change we did not ask for, link loss)
    pause: bool = False     # the pilot's HOLD/LOITER: not final, the pilot may give control back


def check_vehicle(state, setpoint_position, *, engaged_since: float, stray_m: float,
                  now: float | None = None) -> Stop | None:
    now = clock.monotonic() if now is None else now
    silent = math.inf if state.last_rx_time is None else now - state.last_rx_time
    if silent > LINK_TIMEOUT_S:
        return Stop(f"no heartbeat nor any other message from the autopilot for {silent:.1f} s (link lost): streaming stopped; "
                    "the autopilot runs its own failsafe.", hold=True, failsafe=True)
    if state.heartbeat_time is not None and state.heartbeat_time > engaged_since:
        if not state.armed:
            return Stop("the vehicle disarmed: streaming stopped.", hold=False)
        if not state.in_offboard:
            if is_pause_mode(state.autopilot, state.mode_name) and not in_failsafe(state, now):
                return Stop(f"paused by the pilot ({state.mode_name}): the mission and its progress are kept; "
                            "select offboard/guided again to fly on.", hold=False, pause=True)
            return Stop(f"the vehicle left offboard/guided control (now {state.mode_name}): streaming stopped, "
                        "the app will not take control back by itself.", hold=False, failsafe=True)
    if state.position_time is None or now - state.position_time > POSITION_TIMEOUT_S:
        return Stop("no position estimate from the autopilot for over 1 s: streaming stopped, hold requested.",
                    hold=True)
    if setpoint_position is not None and state.position is not None:
        err = math.dist(state.position, setpoint_position)
        if err > stray_m:
            return Stop(f"the vehicle is {err:.1f} m from its setpoint (limit {stray_m:g} m): streaming stopped, "
                        "hold requested.", hold=True)
    return None


def in_failsafe(state, now: float | None = None) -> bool:
    """The autopilot says it is in a failsafe: its heartbeat state, or a failsafe STATUSTEXT just now."""
    now = clock.monotonic() if now is None else now
    if state.system_status in FAILSAFE_STATES:
        return True
    return any(now - t <= FAILSAFE_TEXT_S and "failsafe" in text.lower() for t, _, text in state.statustext[-10:])


class StallMonitor:
    """Watches the streamer's heartbeat (`tick()`) and planning (`planning(started)`) from outside."""

    def __init__(self, on_stop, *, stall_s: float = 0.5, planning_timeout_s: float = 5.0):
        self.on_stop = on_stop
        self.stall_s = stall_s
        self.planning_timeout_s = planning_timeout_s
        self.last_tick: float | None = None
        self.planning_since: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)

    def start(self):
        self._thread.start()
        return self

    def tick(self) -> None:
        self.last_tick = clock.monotonic()

    def planning(self, active: bool) -> None:
        # planning is the companion computer's work, timed in its seconds (perf_counter), as the
        # app's own wait on the plan is: under a test's scaled clock the same plan would
        # otherwise face a budget SIM_RATE times tighter than on a vehicle (where both agree)
        self.planning_since = time.perf_counter() if active else None

    def pause(self) -> None:
        """Streaming ended on purpose: stop watching it."""
        self.last_tick = None

    def close(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        # A stall is the stream thread not ticking while this one runs on time. When the whole
        # process was paused (a starved CPU; a test's scaled clock turns a 0.1 s hiccup into
        # 0.4 s), every thread wakes late at once: that gap counts one period at most, so the
        # stream's own next tick decides. The autopilot judges the gap itself (COM_OF_LOSS_T;
        # its failsafe shows in the mode, which check_vehicle stops on).
        period = 0.05
        seen, silent, prev = None, 0.0, clock.monotonic()
        while not clock.wait(self._stop, period):
            now, tick = clock.monotonic(), self.last_tick
            if tick is None:
                silent = 0.0
            elif tick != seen:
                # the stream ticked since our last look: alive. Its tick may predate a pause of the
                # whole process that we wake from now, so the gap counts one period at most here too
                seen, silent = tick, min(now - tick, 2 * period)
            else:
                silent += min(now - prev, 2 * period)
            prev = now
            if tick is not None and silent > self.stall_s:
                self._stop.set()
                self.on_stop(Stop(f"the setpoint stream stalled for {silent:.2f} s: streaming "
                                  "stopped, hold requested.", hold=True))
            elif self.planning_since is not None and time.perf_counter() - self.planning_since > self.planning_timeout_s:
                self._stop.set()
                self.on_stop(Stop(f"planning took longer than {self.planning_timeout_s:g} s: streaming stopped, "
                                  "hold requested.", hold=True))
