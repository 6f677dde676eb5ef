"""The safety watchdog: when to stop streaming, and why, in plain words.

`check_vehicle(state, ...)` is called by the streamer before every setpoint once the
vehicle is engaged; `StallMonitor` runs in its own thread and catches what the streamer
cannot see about itself (a stream loop or a planner that stopped making progress).

Rules (each stop is final: the app never re-engages by itself):
- the pilot (or a failsafe) switched out of OFFBOARD/GUIDED -> stop; no hold request, the
  pilot's choice stands;
- the vehicle disarmed -> stop;
- no autopilot heartbeat for more than 1.5 s -> stop and request hold (the autopilot runs
  its own offboard-loss failsafe; we must not resume into it). On a lossy link two heartbeats
  in a row go missing often (at 40% loss, every few seconds) while its 30 Hz telemetry still
  arrives: a heartbeat gap counts as link loss when nothing else came from the autopilot for
  0.5 s either, and in any case past 5 s (the mode and armed state would be too old);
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

HEARTBEAT_TIMEOUT_S = 1.5
SILENCE_S = 0.5            # nothing at all from the autopilot for this long, with a heartbeat gap: link lost
HEARTBEAT_HARD_TIMEOUT_S = 5.0
POSITION_TIMEOUT_S = 1.0


@dataclass(frozen=True)
class Stop:
    reason: str        # one sentence for the user
    hold: bool         # request hold/loiter from the autopilot
    failsafe: bool = False  # the autopilot took over (mode change we did not ask for, link loss)


def check_vehicle(state, setpoint_position, *, engaged_since: float, stray_m: float,
                  now: float | None = None) -> Stop | None:
    now = time.monotonic() if now is None else now
    age = state.heartbeat_age(now)
    silent = state.last_rx_time is None or now - state.last_rx_time > SILENCE_S
    if age > HEARTBEAT_HARD_TIMEOUT_S or (age > HEARTBEAT_TIMEOUT_S and silent):
        return Stop(f"no heartbeat from the autopilot for {age:.1f} s (link lost): streaming stopped; "
                    "the autopilot runs its own failsafe.", hold=True, failsafe=True)
    if state.heartbeat_time is not None and state.heartbeat_time > engaged_since:
        if not state.armed:
            return Stop("the vehicle disarmed: streaming stopped.", hold=False)
        if not state.in_offboard:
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
        self.last_tick = time.monotonic()

    def planning(self, active: bool) -> None:
        self.planning_since = time.monotonic() if active else None

    def pause(self) -> None:
        """Streaming ended on purpose: stop watching it."""
        self.last_tick = None

    def close(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            now = time.monotonic()
            if self.last_tick is not None and now - self.last_tick > self.stall_s:
                self._stop.set()
                self.on_stop(Stop(f"the setpoint stream stalled for {now - self.last_tick:.2f} s: streaming "
                                  "stopped, hold requested.", hold=True))
            elif self.planning_since is not None and now - self.planning_since > self.planning_timeout_s:
                self._stop.set()
                self.on_stop(Stop(f"planning took longer than {self.planning_timeout_s:g} s: streaming stopped, "
                                  "hold requested.", hold=True))
