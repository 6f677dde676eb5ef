"""Sending the mission's actions (camera, gimbal, servo, relay, ROI) at their place on the plan.

In offboard/guided the autopilot does not run the mission, so the companion does what AUTO
would: each action (companion.mission.actions) is due when the plan passes the waypoint before
it (`schedule`: closest approach on the plan's own timeline, companion.flight.timeline), and
`ActionRunner` sends it when the stream's plan clock gets there:

- COMMAND_LONG with the item's parameters (COMMAND_INT for a location ROI, whose x/y are
  1e7 degrees), to a MAVLink camera component for camera items when one is heard (HEARTBEAT
  type MAV_TYPE_CAMERA or component MAV_COMP_ID_CAMERA..CAMERA6), else to the autopilot;
- until COMMAND_ACK: ACCEPTED -> done; IN_PROGRESS -> wait longer; TEMPORARILY_REJECTED or
  no answer -> sent again (COMMAND_LONG confirmation 1, 2, ...: the command protocol's retry,
  which lets a receiver tell a repeat from a new request - a repeated "take a photo" is not
  harmless), at most `attempts` times; DENIED / UNSUPPORTED / FAILED -> one note, the flight
  goes on. Unanswered, it is reported as "sent N times, not acknowledged" with what to check
  (PX4 answers camera commands only where its camera trigger, TRIG_MODE, or a MAVLink camera
  runs; the command may still have been carried out), never as "not carried out";
- ROI and CONDITION_YAW also steer the stream's yaw (Streamer.yaw_goal): at the ROI from the
  ROI item on (until DO_SET_ROI_NONE), at the CONDITION_YAW heading until the next waypoint is
  passed. The path never changes.

A re-plan hands the runner the new plan (`set_plan`); actions already sent (by key: item seq
and DO_JUMP lap, in the `done` set it shares with companion.mission.progress) are not sent
again, nor are those a "go to waypoint k" skipped. Each action ends as an ActionResult in the
report.
"""
from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from companion import clock
from companion.flight.report import ActionResult
from companion.flight.timeline import pass_times, sample_plan
from companion.mavlink.dialect import mavlink
from companion.mission.actions import Action

log = logging.getLogger(__name__)

CAMERA_COMPONENTS = range(mavlink.MAV_COMP_ID_CAMERA, mavlink.MAV_COMP_ID_CAMERA6 + 1)
ROI_LOCATION = (195, 201)
FINAL_RESULTS = {mavlink.MAV_RESULT_DENIED: "DENIED", mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
                 mavlink.MAV_RESULT_FAILED: "FAILED"}


@dataclass
class Scheduled:
    action: Action
    t: float                  # plan time at which it is due
    position: np.ndarray      # the plan's position then
    miss_m: float             # how close the plan comes to the action's waypoint
    until_t: float | None = None   # CONDITION_YAW: when the next waypoint is passed


def schedule(plan, route) -> list[Scheduled]:
    """Every action of `route` with its time and position on `plan` (in the actions' order)."""
    actions = list(getattr(route, "actions", []) or [])
    if not actions:
        return []
    samples = sample_plan(plan)
    visits = list(route.visits)
    times = pass_times(samples, [v[0] for v in visits], [v[1] for v in visits]) if visits else []
    t0 = float(samples.t[0])
    out = []
    for a in actions:
        t, miss = (times[a.anchor_id] if 0 <= a.anchor_id < len(times) else (t0, 0.0))
        until = times[a.anchor_id + 1][0] if a.kind == "yaw" and a.anchor_id + 1 < len(times) else None
        j = int(np.searchsorted(samples.t, t).clip(0, len(samples.t) - 1))
        out.append(Scheduled(a, t, samples.position[j].copy(), miss, until))
    # AUTO runs them in mission order: keep the due times from going backwards
    for k in range(1, len(out)):
        out[k].t = max(out[k].t, out[k - 1].t)
    return out


def target_passes(plan) -> list[tuple[float, int]]:
    """(plan time, mission item) at which `plan` passes each of its mission targets, in flying
    order: the pass rule of the action timeline (closest approach within the acceptance radius,
    companion.flight.timeline); consecutive targets of one item (a loiter's circle) count once,
    at the last of them."""
    targets = [t for t in plan.targets if t.seq >= 0]
    if not targets:
        return []
    times = pass_times(sample_plan(plan), [t.position for t in targets], [t.acceptance_radius for t in targets])
    out: list[tuple[float, int]] = []
    for tg, (t, _) in zip(targets, times):
        if out and out[-1][1] == tg.seq:
            out[-1] = (max(out[-1][0], t), tg.seq)
        else:
            out.append((t, tg.seq))
    for k in range(1, len(out)):     # in flying order, never backwards
        out[k] = (max(out[k][0], out[k - 1][0]), out[k][1])
    return out


def _result_name(code: int | None) -> str:
    if code is None:
        return "no answer"
    entry = mavlink.enums["MAV_RESULT"].get(code)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"result {code}"


def unanswered_note(a: Action, res: ActionResult) -> str | None:
    """One sentence for an action the vehicle did not confirm (None when it did)."""
    if res.result == "no answer":
        check = ("check that PX4's camera trigger is configured (TRIG_MODE) or that a MAVLink camera component "
                 "runs" if a.kind == "camera" else "check that the autopilot supports this command")
        return (f"{a.describe()} sent {res.attempts} times, not acknowledged ({check}); the flight goes on.")
    if res.result in FINAL_RESULTS.values() or res.result == "TEMPORARILY_REJECTED":
        return f"{a.describe()} was refused ({res.result}); the flight goes on without it."
    return None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class ActionRunner:
    """Fires the scheduled actions on the stream's plan clock, one at a time, in order."""

    def __init__(self, link, streamer, *, status=None, results: list | None = None, timeout_s: float = 0.5,
                 attempts: int = 4, poll_s: float = 0.02, done: set | None = None, notify=None):
        self.link = link
        self.streamer = streamer
        self.status = status or (lambda line: None)
        self.notify = notify or (lambda text, severity: None)   # STATUSTEXT to the pilot
        self.results: list[ActionResult] = results if results is not None else []
        self.timeout_s, self.attempts, self.poll_s = timeout_s, attempts, poll_s
        self.camera: int | None = None          # component id of a MAVLink camera, once heard
        self._lock = threading.Lock()
        self._plans: list = []                  # [(plan, [Scheduled])], newest last
        self._done: set = done if done is not None else set()   # keys sent, given up on or skipped
        self._yaw_until: float | None = None    # CONDITION_YAW's end, on the plan clock
        self._quit = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._hb = link.subscribe("HEARTBEAT", self._is_camera)
        self._thread = threading.Thread(target=self._run, name="actions", daemon=True)

    # --- control from the app ------------------------------------------------------------
    def start(self) -> "ActionRunner":
        self._thread.start()
        return self

    def set_plan(self, plan, route) -> list[Scheduled]:
        """Actions of the plan the stream flies (now or from its hand-over); returns its schedule."""
        sched = schedule(plan, route)
        with self._lock:
            self._plans = (self._plans + [(plan, sched)])[-4:]
        return sched

    def pending(self) -> int:
        with self._lock:
            return sum(1 for _, sched in self._plans[-1:] for s in sched if s.action.key not in self._done)

    def finish(self, timeout: float = 5.0) -> None:
        """Wait (at the plan's end) until every action that is due has been sent."""
        deadline = clock.monotonic() + timeout
        while clock.monotonic() < deadline and (self._due_now() or not self._idle.is_set()):
            clock.sleep(0.02)

    def stop(self) -> None:
        self._quit.set()
        self._hb.close()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(2.0)

    # --- the loop ------------------------------------------------------------------------
    def _is_camera(self, hb) -> bool:
        comp = hb.get_srcComponent()
        if self.camera is None and (hb.type == mavlink.MAV_TYPE_CAMERA or comp in CAMERA_COMPONENTS):
            self.camera = comp
        return False   # nothing is queued: the predicate did the work

    def halt(self) -> None:
        """Send nothing more (a watchdog stop); callable from any thread, does not wait."""
        self._quit.set()

    def _current(self):
        if getattr(self.streamer, "stopped", None) is not None:
            return None, None, None     # the stream ended on a stop: the plan is no longer being flown
        pp = self.streamer.plan_progress()
        if pp is None:
            return None, None, None
        plan, tau = pp
        with self._lock:
            sched = next((s for p, s in reversed(self._plans) if p is plan), None)
        return plan, tau, sched

    def _due_now(self) -> list[Scheduled]:
        plan, tau, sched = self._current()
        if sched is None:
            return []
        return [s for s in sched if s.t <= tau and s.action.key not in self._done]

    def _run(self) -> None:
        while not clock.wait(self._quit, self.poll_s):
            self._idle.clear()
            try:
                plan, tau, _ = self._current()
                if self._yaw_until is not None and tau is not None and tau >= self._yaw_until:
                    self._yaw_until = None
                    if self.streamer.yaw_goal is not None and self.streamer.yaw_goal[0] == "heading":
                        self.streamer.yaw_goal = None
                for s in self._due_now():
                    if self._quit.is_set():
                        break
                    self._done.add(s.action.key)
                    self._fire(s, tau)
            except Exception as exc:  # an action must never take the flight down
                log.warning("action runner: %s", exc)
            finally:
                self._idle.set()

    def _fire(self, s: Scheduled, tau: float) -> None:
        a = s.action
        st = self.link.state
        pos = tuple(float(v) for v in (st.position if st.position is not None else s.position))
        self._steer(s)
        t_sent = tau
        if not a.sent_to_vehicle:
            res = ActionResult(a.item.seq, a.name, a.occurrence, s.t, t_sent, pos, None, "flown by the yaw setpoint", 0)
        else:
            comp = self.camera if (a.kind == "camera" and self.camera is not None) else (st.compid or 1)
            result, attempts = self._send(a, comp)
            res = ActionResult(a.item.seq, a.name, a.occurrence, s.t, t_sent, pos, comp, _result_name(result),
                               attempts)
        self.results.append(res)
        self.status(f"action {res.describe()}")
        note = unanswered_note(a, res)
        if note:
            self.status(f"note: {note}")
            self.notify(note, mavlink.MAV_SEVERITY_WARNING)

    def _steer(self, s: Scheduled) -> None:
        a, it = s.action, s.action.item
        if a.kind == "roi":
            self.streamer.yaw_goal = None if a.roi_clears else ("roi", np.asarray(a.roi, float))
        elif a.kind == "yaw":
            angle = math.radians(float(it.param1)) if math.isfinite(it.param1) else 0.0
            if math.isfinite(it.param4) and int(it.param4) == 1:   # relative to the present heading
                angle = self.streamer.current_yaw + (-angle if it.param3 < 0 else angle)
            rate = math.radians(it.param2) if math.isfinite(it.param2) and it.param2 > 0 else None
            self.streamer.yaw_goal = ("heading", _wrap(angle), rate)
            self._yaw_until = s.until_t

    def _send(self, a: Action, comp: int) -> tuple[int | None, int]:
        """(final MAV_RESULT or None, attempts) for one action."""
        it = a.item
        link, st = self.link, self.link.state
        ts = st.sysid or 1
        cmd = it.command
        location = cmd in ROI_LOCATION and a.roi is not None
        p = [float(v) for v in (it.param1, it.param2, it.param3, it.param4)]
        last = None
        with link.subscribe("COMMAND_ACK", lambda m: m.command == cmd and m.get_srcComponent() == comp) as sub:
            for attempt in range(self.attempts):
                if location:
                    x, y = int(round(it.x * 1e7)), int(round(it.y * 1e7))
                    frame = {5: 0, 6: 3}.get(it.frame, it.frame)
                    msg = link.mav.command_int_encode(ts, comp, frame, cmd, 0, 0, *p, x, y, float(it.z))
                else:
                    msg = link.mav.command_long_encode(ts, comp, cmd, min(attempt, 255), *p,
                                                       float(it.x), float(it.y), float(it.z))
                link.send(msg)
                deadline = clock.monotonic() + self.timeout_s
                while True:
                    ack = sub.get(deadline - clock.monotonic())
                    if ack is None:
                        break
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = clock.monotonic() + 3.0 * self.timeout_s
                        continue
                    last = int(ack.result)
                    if last == mavlink.MAV_RESULT_ACCEPTED or last in FINAL_RESULTS:
                        return last, attempt + 1
                    break   # TEMPORARILY_REJECTED (or an unknown result): try again
                if last == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and clock.wait(self._quit, self.timeout_s):
                    break
        return last, self.attempts
