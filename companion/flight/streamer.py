"""Fixed-rate SET_POSITION_TARGET_LOCAL_NED stream (position + velocity + acceleration + yaw).

One thread, absolute schedule (tick k at t0 + k / rate, so jitter never accumulates). Each
tick it takes the current plan (swapped in atomically by the app; the stream never waits
for planning) and sends its state at the plan's time, in MAV_FRAME_LOCAL_NED with
type_mask 0x0000 (position, velocity, acceleration, yaw and yaw rate used).

Without a plan - priming before the mode switch, or after the end - it sends a hold: the
held position with zero velocity and acceleration. A new plan can be scheduled to start at
a given time (`set_plan(plan, start_at)`): until then the old plan (or the hold) goes on,
so the new plan starts from the state the vehicle is in at that moment.

Yaw: along the track while moving faster than 0.5 m/s horizontally, the item's yaw while
holding at a point that sets one, otherwise the last yaw. A mission action may set
`yaw_goal` (companion.flight.actions): ("roi", ned) points the vehicle at a region of
interest, ("heading", rad, rate or None) holds a CONDITION_YAW heading. Then, and until the
yaw is back on the normal rule, the yaw is slewed (_steer_yaw): feed-forward of the goal's
own turn rate plus a correction, within `yaw_rate_max` (PX4 MPC_YAWRAUTO_MAX's default) and
`yaw_acc_max`, braking in time so it does not overshoot.

Time dilation: the plan is read on its own clock tau, which runs at a rate r <= 1 of real
time. While the vehicle follows, r = 1 (tau is the plan's time exactly). When it falls behind
the setpoint by more than `dilate_from_m` (speed saturation at the tilt limit, a head wind),
r is lowered - at most to MIN_RATE, by about 1 m/s^2 of feed-forward at a time - so the setpoint
waits for the vehicle on the same path instead of running away to the stray limit; it
recovers when the lag is gone. The commanded state is that of the dilated path: position
p(tau), velocity r p'(tau), acceleration r^2 p''(tau) + r' p'(tau). `stats.dilation_s` is how
many seconds the flight took longer because of it. The stray stop stays the last defence.

Drag feed-forward (`drag_ff`, 1/s, 0 = off): while following a plan, drag_ff x velocity is
added to the acceleration sent, so the autopilot's velocity integrator does not have to carry
the airframe's drag (and swing the vehicle wide after each corner when it points the old way).

Before every setpoint the watchdog checks the vehicle (when `guard` is on); a stop ends
the stream for good: `stopped` is set and nothing is sent afterwards. The pilot's pause
(Stop.pause, with `on_pause` given) does not: the stream drops its plan and sends the
vehicle's own present position (`follow_vehicle`), so that PX4 takes OFFBOARD again when the
pilot selects it; the app hands it a new plan on resuming.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion import clock
from companion.flight.watchdog import Stop, check_vehicle
from companion.mavlink.dialect import mavlink

TYPE_MASK_POS_VEL_ACC_YAW = 0x0800       # yaw rate ignored
TYPE_MASK_POS_VEL_ACC_YAW_RATE = 0x0000  # yaw and its rate (feed-forward) used: what is sent
YAW_ALONG_TRACK_MIN_SPEED = 0.5
INTERVALS_KEPT = 30_000
TRACK_EVERY = 5
MIN_RATE = 0.2          # the plan clock never runs slower than this
RATE_ACCEL = 1.0        # m/s^2: the most acceleration feed-forward a change of rate may add
RATE_RECOVER = 0.5      # 1/s: the plan clock returns to real time at most this fast
YAW_RATE_MAX = math.radians(60.0)   # rad/s: PX4 MPC_YAWRAUTO_MAX default (v1.17); set_yaw_limits
YAW_ACC_MAX = math.radians(20.0)    # rad/s^2: PX4 MPC_YAWRAUTO_ACC default
YAW_GAIN = 2.0                      # 1/s: how fast a yaw error is taken out


@dataclass
class StreamStats:
    sent: int = 0
    # seconds between consecutive sends: the latest ones only (about 10 min at 50 Hz), so a
    # multi-hour flight holds a bounded buffer; the count and the worst gap cover the whole flight
    intervals: deque = field(default_factory=lambda: deque(maxlen=INTERVALS_KEPT))
    interval_count: int = 0
    interval_max: float = 0.0
    track_sq_sum: float = 0.0
    track_n: int = 0
    track_max: float = 0.0
    dilation_s: float = 0.0      # real seconds minus plan seconds while following a plan
    # the vehicle's reported positions while following a plan, every TRACK_EVERY-th tick (about
    # 10 Hz; bounded like the intervals): what the report measures the flown path from
    track: deque = field(default_factory=lambda: deque(maxlen=INTERVALS_KEPT))
    min_rate: float = 1.0        # the slowest the plan clock ran

    def add_interval(self, dt: float) -> None:
        self.intervals.append(dt)
        self.interval_count += 1
        self.interval_max = max(self.interval_max, dt)

    def intervals_since(self, count: int) -> list[float]:
        """The intervals recorded after `interval_count` was `count` (as many as are still kept)."""
        n = min(self.interval_count - count, len(self.intervals))
        return list(self.intervals)[len(self.intervals) - n:] if n > 0 else []

    @property
    def tracking_rms(self) -> float | None:
        return math.sqrt(self.track_sq_sum / self.track_n) if self.track_n else None


class Streamer:
    def __init__(self, link, *, rate_hz: float = 50.0, stray_m: float = 8.0, on_stop=None, monitor=None,
                 dilate_from_m: float | None = 2.0, drag_ff: float = 0.0, on_pause=None):
        if not (math.isfinite(rate_hz) and 2.0 <= rate_hz <= 200.0):
            raise ValueError(f"setpoint rate {rate_hz!r} Hz is out of range; use 2..200 Hz (PX4 needs >= 2 Hz).")
        self.link = link
        self.rate_hz = rate_hz
        self.stray_m = stray_m
        if not (math.isfinite(drag_ff) and 0.0 <= drag_ff <= 5.0):
            raise ValueError(f"drag feed-forward {drag_ff!r} 1/s is out of range; use 0..5 (0: off).")
        self.drag_ff = float(drag_ff)
        # lag at which the plan clock starts to slow (None: never), and where it reaches MIN_RATE
        self.dilate_from_m = dilate_from_m
        self.dilate_full_m = None if dilate_from_m is None else max(dilate_from_m + 1.0, 0.6 * stray_m)
        self.on_stop = on_stop
        self.on_pause = on_pause
        self.follow_vehicle = False             # hold at the vehicle's present position (paused)
        self.monitor = monitor
        self.stats = StreamStats()
        self.stopped: Stop | None = None
        self.guard_since: float | None = None   # monotonic time from which the watchdog checks the vehicle
        self.targets: list = []                 # [(Target, min distance so far)]
        self._lock = threading.Lock()
        self._plan = None
        self._plan_t0 = 0.0
        # the plan clock: tau = tau_base + rate * (now - t_base); rate 1 keeps tau = now - t0 exactly
        self._tau_base, self._t_base, self._rate, self._rate_dot = 0.0, 0.0, 1.0, 0.0
        self._pending = None   # (plan, start_at)
        self._hold_pos: np.ndarray | None = None
        self._yaw = 0.0
        self.yaw_goal = None                    # set by the mission's actions (see the module docstring)
        self.yaw_rate_max, self.yaw_acc_max = YAW_RATE_MAX, YAW_ACC_MAX
        self._yaw_rate, self._yaw_slewing = 0.0, False
        self._hold_yaw: float | None = None     # where a hold brings the heading to rest
        self._yaw_prev: tuple | None = None     # (time, goal heading, goal) of the last tick
        self._last_sp = None
        self._last_rate_time: float | None = None
        self._done_event = threading.Event()
        self._quit = threading.Event()
        self._thread = threading.Thread(target=self._run, name="setpoints", daemon=True)
        self._t_boot = clock.monotonic()
        self.first_plan_setpoint_time: float | None = None  # monotonic time of the first setpoint of the latest plan
        self.first_send_time: float | None = None
        self._started: list = []  # (plan, monotonic time of its first setpoint), the last few

    # --- control from the app ------------------------------------------------------------
    def start(self, hold_position, yaw: float | None = None) -> "Streamer":
        # a planner thread running Python code keeps the GIL for up to the switch interval
        # (5 ms by default) after our sleep ends: 1 ms keeps the tick jitter within the budget
        if sys.getswitchinterval() > 0.001:
            sys.setswitchinterval(0.001)
        self._hold_pos = np.asarray(hold_position, float)
        if yaw is not None and math.isfinite(yaw):
            self._yaw = float(yaw)
        self._thread.start()
        return self

    def set_plan(self, plan, start_at: float | None = None) -> None:
        """Fly `plan` from monotonic time `start_at` (now if None)."""
        with self._lock:
            self._pending = (plan, clock.monotonic() if start_at is None else start_at)
            self.follow_vehicle = False
            self._done_event.clear()

    def set_yaw_limits(self, rate: float, acc: float) -> None:
        """The autopilot's yaw limits (rad/s, rad/s^2) for steering at an ROI / CONDITION_YAW and braking."""
        self.yaw_rate_max, self.yaw_acc_max = float(rate), float(acc)

    def yaw_state_at(self, when: float) -> tuple[float, float, float]:
        """(heading, rate, acceleration) the stream will command at monotonic time `when`: what a
        re-plan's heading continues from (rate and acceleration on the real clock)."""
        with self._lock:
            plan, tau, rate = self._plan, self._tau(when), self._rate
            if self._pending is not None and self._pending[1] <= when:
                plan, tau, rate = self._pending[0], when - self._pending[1], 1.0
        steering = self.yaw_goal is not None or self._yaw_slewing
        hs = getattr(plan, "heading_state", None) if plan is not None else None
        st = hs(tau) if hs is not None and not steering else None
        if st is None:
            return self._yaw, (self._yaw_rate if steering else 0.0), 0.0
        return st[0], rate * st[1], rate * rate * st[2]

    def hold(self, position=None) -> None:
        """Drop the plan and hold `position` (default: the last setpoint's position)."""
        with self._lock:
            r = self._yaw_rate
            # a turn in progress is braked at the yaw acceleration limit, not stopped in one tick
            self._hold_yaw = _wrap_pi(self._yaw + r * abs(r) / (2.0 * self.yaw_acc_max)) if r else self._yaw
            if r and self.yaw_goal is None:
                self._yaw_slewing = True
            self._plan, self._pending = None, None
            if position is not None:
                self._hold_pos = np.asarray(position, float)
            elif self._last_sp is not None:
                self._hold_pos = self._last_sp[0].copy()

    def pause(self) -> None:
        """Drop the plan, stop watching the mode, send the vehicle's present position each tick."""
        with self._lock:
            self._plan, self._pending = None, None
            self.follow_vehicle = True
        self.guard_since = None

    def guard(self, on: bool = True) -> None:
        self.guard_since = clock.monotonic() if on else None

    def plan_progress(self) -> tuple[object, float] | None:
        """(plan, seconds into it on the plan's clock) of the plan being flown."""
        with self._lock:
            if self._plan is None:
                return None
            return self._plan, self._tau(clock.monotonic())

    @property
    def rate(self) -> float:
        """How fast the plan clock runs now (1: real time)."""
        return self._rate

    def state_at(self, when: float):
        """(position, velocity, acceleration) the stream will command at monotonic time `when`
        (the plan clock going on at its present rate)."""
        with self._lock:
            plan, tau, rate = self._plan, self._tau(when), self._rate
            if self._pending is not None and self._pending[1] <= when:
                plan, tau, rate = self._pending[0], when - self._pending[1], 1.0
            hold = self._hold_pos
        if plan is None:
            z = np.zeros(3)
            return hold.copy(), z, z.copy()
        s = plan.state(tau)
        return s.position, rate * s.velocity, rate * rate * s.acceleration

    def plan_started_at(self, plan) -> float | None:
        """When the stream first sent a setpoint of `plan` (None if not yet)."""
        return next((t for p, t in reversed(self._started) if p is plan), None)

    def wait_done(self, timeout: float | None = None) -> bool:
        return clock.wait(self._done_event, timeout)

    def stop(self, why: Stop | None = None) -> None:
        """End the stream for good (watchdog, Ctrl-C, the app's end)."""
        if why is not None and self.stopped is None:
            self.stopped = why
        self._quit.set()
        self._done_event.set()
        if self.monitor is not None:
            self.monitor.pause()

    def join(self, timeout: float = 2.0) -> None:
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    # --- the loop ------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = clock.monotonic()
        last_send = None
        while not self._quit.is_set():
            delay = next_t - clock.monotonic()
            if delay > 0:
                clock.sleep(delay)
            if self._quit.is_set():
                break
            now = clock.monotonic()
            sp = self._setpoint(now)
            if self.guard_since is not None:
                why = check_vehicle(self.link.state, sp[0], engaged_since=self.guard_since, stray_m=self.stray_m,
                                    now=now)
                if why is not None and why.pause and self.on_pause is not None:
                    self.pause()
                    self.on_pause(why)
                    why = None
                if why is not None:
                    # the reason first, then the owner's stop, then "done": whoever waits on
                    # wait_done() must never see a stop as the plan's end (and fly the end action)
                    self._quit.set()
                    if self.stopped is None:
                        self.stopped = why
                    if self.on_stop is not None:
                        self.on_stop(why)
                    self._done_event.set()
                    break
            self._send(sp, now)
            if last_send is not None:
                self.stats.add_interval(now - last_send)
            last_send = now
            if self.monitor is not None:
                self.monitor.tick()
            self._account(sp, now)
            next_t += period
            if next_t < clock.monotonic() - 5 * period:  # we were suspended: restart the schedule, don't burst
                next_t = clock.monotonic() + period

    def _tau(self, now: float) -> float:
        return self._tau_base + self._rate * (now - self._t_base)

    def _set_rate(self, now: float, rate: float) -> None:
        self._tau_base, self._t_base = self._tau(now), now
        self._rate = rate

    def _lag(self, now: float) -> float | None:
        """How far the vehicle is from the last moving setpoint (None: no fresh position)."""
        st = self.link.state
        if self._last_sp is None or not self._last_sp[2] or st.position is None or st.position_time is None \
                or now - st.position_time > 0.2:
            return None
        return float(np.linalg.norm(np.asarray(st.position) - self._last_sp[0]))

    def _update_rate(self, now: float, plan) -> None:
        """Slow the plan clock while the vehicle lags, return to real time when it follows."""
        lag = self._lag(now) if self.dilate_from_m is not None else None
        if lag is None:
            target = 1.0
        else:
            x = (lag - self.dilate_from_m) / (self.dilate_full_m - self.dilate_from_m)
            target = 1.0 - (1.0 - MIN_RATE) * min(1.0, max(0.0, x))
        dt = 0.0 if self._last_rate_time is None else now - self._last_rate_time
        self._last_rate_time = now
        if target == self._rate or dt <= 0:
            self._rate_dot = 0.0
            return
        speed = float(np.linalg.norm(plan.state(self._tau(now)).velocity))
        step = (RATE_ACCEL / max(speed, 1.0)) * dt  # a rate change adds r' p'(tau) to the acceleration
        if target > self._rate:
            step = min(step, RATE_RECOVER * dt)
        new = min(target, self._rate + step) if target > self._rate else max(target, self._rate - step)
        self._rate_dot = (new - self._rate) / dt
        self._set_rate(now, new)

    def _setpoint(self, now: float):
        with self._lock:
            if self._pending is not None and self._pending[1] <= now:
                self._plan, self._plan_t0 = self._pending
                self._pending = None
                self.first_plan_setpoint_time = None
                self._started = (self._started + [(self._plan, now)])[-8:]
                self.targets = [[t, math.inf] for t in self._plan.targets]
                # a new plan starts from the dilated state handed over (state_at): on its own clock
                self._tau_base, self._t_base, self._rate, self._rate_dot = now - self._plan_t0, now, 1.0, 0.0
                self._last_rate_time = None
            plan = self._plan
            if plan is not None:
                last = self._last_rate_time
                prev = self._tau(last) if last is not None else None
                self._update_rate(now, plan)
                tau, rate, rate_dot = self._tau(now), self._rate, self._rate_dot
        if plan is None:
            z = np.zeros(3)
            st = self.link.state
            if self.follow_vehicle and st.position is not None and st.position_time is not None \
                    and now - st.position_time < 0.5:
                self._hold_pos = np.asarray(st.position, float)
            return self._hold_pos, z, z, None, False, None
        s = plan.state(tau)
        if self.first_plan_setpoint_time is None:
            self.first_plan_setpoint_time = now
        if s.phase == "done":
            self._done_event.set()
        moving = s.phase == "moving"
        if moving and prev is not None:
            self.stats.dilation_s += max(0.0, (now - last) - (tau - prev))
            self.stats.min_rate = min(self.stats.min_rate, rate)
        planned_yaw = None if getattr(s, "yaw", None) is None else (s.yaw, rate * s.yaw_rate)
        if rate == 1.0 and rate_dot == 0.0:
            vel, acc = s.velocity, s.acceleration
        else:
            vel, acc = rate * s.velocity, rate * rate * s.acceleration + rate_dot * s.velocity
        if self.drag_ff and moving:
            acc = acc + self.drag_ff * vel
        return s.position, vel, acc, s.yaw_deg, moving, planned_yaw

    @property
    def current_yaw(self) -> float:
        return self._yaw

    def _steer_yaw(self, yaw: float, pos, now: float, yaw_rate: float = 0.0) -> float:
        """The yaw to send: `yaw` (the plan's, turning at `yaw_rate`) unless a goal is set or we
        are still slewing back; `_yaw_rate` is left at the rate sent with it."""
        goal = self.yaw_goal
        if goal is None and not self._yaw_slewing:
            self._yaw_rate, self._yaw_prev = yaw_rate, None
            return yaw
        rate_max = self.yaw_rate_max
        target = yaw
        if goal is not None and goal[0] == "roi":
            d = np.asarray(goal[1], float)[:2] - np.asarray(pos, float)[:2]
            target = math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) > 1.0 else self._yaw
        elif goal is not None and goal[0] == "heading":
            target = goal[1]
            if len(goal) > 2 and goal[2]:
                rate_max = min(rate_max, goal[2])
        dt = 0.0 if self._yaw_prev is None else min(0.1, max(0.0, now - self._yaw_prev[0]))
        ff = 0.0
        if dt > 0 and self._yaw_prev[2] is goal:   # a new goal is a step, not a turn rate to follow
            ff = max(-rate_max, min(rate_max, _wrap_pi(target - self._yaw_prev[1]) / dt))
        self._yaw_prev = (now, target, goal)
        err = _wrap_pi(target - self._yaw)
        if goal is None and abs(err) < math.radians(1.0) and abs(self._yaw_rate - ff) < self.yaw_acc_max * 0.04:
            self._yaw_slewing, self._yaw_rate = False, yaw_rate
            return target
        self._yaw_slewing = True
        # the most rate that can still be braked to the goal's own rate within the error left
        fix = min(YAW_GAIN * abs(err), math.sqrt(2.0 * self.yaw_acc_max * abs(err)))
        want = max(-rate_max, min(rate_max, ff + math.copysign(fix, err)))
        step = self.yaw_acc_max * dt
        self._yaw_rate += max(-step, min(step, want - self._yaw_rate))
        return _wrap_pi(self._yaw + self._yaw_rate * dt)

    def _send(self, sp, now: float) -> None:
        pos, vel, acc, yaw_deg, moving, planned_yaw = sp
        yaw, yaw_rate = self._yaw, 0.0
        if planned_yaw is not None:
            yaw, yaw_rate = planned_yaw
            self._hold_yaw = None
        elif self._plan is None and self._hold_yaw is not None:
            yaw = self._hold_yaw
        elif moving and math.hypot(vel[0], vel[1]) > YAW_ALONG_TRACK_MIN_SPEED:
            yaw = math.atan2(vel[1], vel[0])
        elif yaw_deg is not None:
            yaw = math.radians(yaw_deg)
        self._yaw = self._steer_yaw(yaw, pos, now, yaw_rate)
        st = self.link.state
        msg = self.link.mav.set_position_target_local_ned_encode(
            int((now - self._t_boot) * 1000) & 0xFFFFFFFF, st.sysid or 1, st.compid or 1,
            mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POS_VEL_ACC_YAW_RATE,
            float(pos[0]), float(pos[1]), float(pos[2]), float(vel[0]), float(vel[1]), float(vel[2]),
            float(acc[0]), float(acc[1]), float(acc[2]), self._yaw, float(self._yaw_rate))
        self.link.send(msg)
        self.stats.sent += 1
        if self.first_send_time is None:
            self.first_send_time = now
        self._last_sp = (np.asarray(pos, float).copy(), now, moving)

    def _account(self, sp, now: float) -> None:
        st = self.link.state
        if st.position is None or st.position_time is None or now - st.position_time > 0.2:
            return
        p = np.asarray(st.position)
        if sp[4]:  # tracking error only while following a moving plan
            err = float(np.linalg.norm(p - sp[0]))
            self.stats.track_sq_sum += err * err
            self.stats.track_n += 1
            self.stats.track_max = max(self.stats.track_max, err)
            if self.stats.track_n % TRACK_EVERY == 0:
                self.stats.track.append(p.copy())
        for entry in self.targets:
            d = float(np.linalg.norm(p - entry[0].position))
            if d < entry[1]:
                entry[1] = d


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
