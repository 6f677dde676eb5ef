"""A heading (yaw) profile planned with the path: smooth, within the autopilot's yaw limits.

The profile is a sum of minimum-jerk turns on the plan's clock,

    psi(t) = psi0 + q0(t) + sum_k d_k s((t - t_k) / T_k),   s(u) = 10u^3 - 15u^4 + 6u^5 on [0, 1]

(s = 0 before a turn starts, 1 after it ends). Each turn k starts at t_k (when the heading goal
changes: the autopilot's waypoint switch) and turns by d_k (the shortest way, |d_k| <= pi) in
T_k seconds. s has zero rate and acceleration at both ends, so psi is C^2: continuous heading,
yaw rate and yaw acceleration, whatever the goals do; never a step. q0 is the quintic that
takes a moving start (psi0, rate r0, acceleration a0: the state handed over by the previous
plan) to rest at the first goal, so a re-plan continues the heading and its rate.

One turn alone peaks at 1.875 |d| / T in rate and 5.7735 |d| / T^2 (10 / sqrt(3)) in
acceleration, so T = max(1.875 |d| / rate_max, sqrt(5.7735 |d| / acc_max)) keeps it within
the limits; turns that overlap (a short leg between two corners) add up, and the profile is
then checked on a fine grid and the overlapping turns lengthened until the sum keeps the
limits too. Pure numerics; angles in radians, NED (0 = north, pi/2 = east).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RATE_PEAK = 1.875                     # max of s'(u)
ACC_PEAK = 10.0 / math.sqrt(3.0)      # max of |s''(u)| (at u = 1/2 -+ sqrt(3)/6)
CHECK_DT = 0.02                       # s: grid on which the summed profile is checked
STRETCH = 1.12                        # lengthening per check round of a turn that breaks a limit
MAX_ROUNDS = 60
MIN_TURN = 1e-3                       # rad: a smaller goal change is no turn (its minimum-time turn would sit at the
                                      # acceleration limit and, overlapping a real turn, get that one stretched)


@dataclass(frozen=True)
class YawLimits:
    rate: float        # rad/s   (PX4 MPC_YAWRAUTO_MAX, ArduPilot ATC_SLEW_YAW / ATC_RATE_Y_MAX)
    acc: float         # rad/s^2 (PX4 MPC_YAWRAUTO_ACC, ArduPilot ATC_ACCEL_Y_MAX)

    def __post_init__(self):
        for n in ("rate", "acc"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"yaw limit {n}={v!r} must be a positive number (rad/s, rad/s^2).")


def wrap_pi(a):
    """Angle(s) in [-pi, pi)."""
    return (np.asarray(a, float) + math.pi) % (2.0 * math.pi) - math.pi


def turn_time(delta: float, lim: YawLimits) -> float:
    """Shortest duration of a min-jerk turn by `delta` within the limits."""
    d = abs(delta)
    return max(RATE_PEAK * d / lim.rate, math.sqrt(ACC_PEAK * d / lim.acc), 1e-3)


def turn_share(u: float) -> float:
    """The share of its angle a min-jerk turn has done at u = (t - start) / duration (0 before, 1 after)."""
    return float(_s(np.array(float(u)), 0))


def turn_share_time(share: float) -> float:
    """u in [0, 1] where a min-jerk turn has done `share` of its angle: the inverse of s (monotone)."""
    x = min(max(float(share), 0.0), 1.0)
    if x > 0.5:                              # s(1 - u) = 1 - s(u): bisect where s is steep in x, not flat
        return 1.0 - turn_share_time(1.0 - x)
    if x == 0.0:
        return 0.0
    lo, hi = 0.0, 1.0
    for _ in range(60):                      # bisection: s is increasing on [0, 1]
        mid = 0.5 * (lo + hi)
        if float(_s(np.array(mid), 0)) < x:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


_EVAL_BLOCK = 1 << 16      # elements of the instants x turns matrix evaluated at once


def _s(u: np.ndarray, nu: int) -> np.ndarray:
    """s(u) (or its nu-th derivative in u) with u clipped to [0, 1]: 0 before, 1 (rates 0) after."""
    inside = (u > 0.0) & (u < 1.0)
    x = np.clip(u, 0.0, 1.0)
    if nu == 0:
        return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    if nu == 1:
        return np.where(inside, 30.0 * x * x * (1.0 - x) ** 2, 0.0)
    if nu == 2:
        return np.where(inside, 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x), 0.0)
    if nu == 3:
        return np.where(inside, 60.0 - 360.0 * x + 360.0 * x * x, 0.0)
    raise ValueError("derivative order 0..3")


def _start_quintic(r0: float, a0: float, delta: float, T: float) -> np.ndarray:
    """Coefficients c0..c5 of q(t) with q(0)=0, q'(0)=r0, q''(0)=a0, q(T)=delta, q'(T)=q''(T)=0."""
    c0, c1, c2 = 0.0, r0, 0.5 * a0
    A = np.array([[T ** 3, T ** 4, T ** 5], [3 * T ** 2, 4 * T ** 3, 5 * T ** 4], [6 * T, 12 * T ** 2, 20 * T ** 3]])
    b = np.array([delta - c0 - c1 * T - c2 * T * T, -c1 - 2 * c2 * T, -2 * c2])
    return np.r_[c0, c1, c2, np.linalg.solve(A, b)]


class HeadingProfile:
    """psi(t) as in the module docstring; call `profile(t, nu)` (unwrapped angle or a derivative)
    or `profile.state(t)` for (heading in [-pi, pi), rate, acceleration)."""

    def __init__(self, yaw0: float, q0: np.ndarray, T0: float, starts, deltas, durations) -> None:
        self.yaw0 = float(yaw0)
        self.q0 = np.asarray(q0, float)
        self.T0 = float(T0)
        self.starts = np.asarray(starts, float)
        self.deltas = np.asarray(deltas, float)
        self.durations = np.asarray(durations, float)

    @property
    def end_time(self) -> float:  # noqa: D401
        """When the last turn ends (the heading is constant afterwards)."""
        ends = self.starts + self.durations
        return float(max(self.T0, ends.max() if len(ends) else 0.0))

    def _q0(self, t: np.ndarray, nu: int) -> np.ndarray:
        c = self.q0
        x = np.clip(t, 0.0, self.T0)
        if nu == 0:
            v = np.polynomial.polynomial.polyval(x, c)
            return np.where(t >= self.T0, np.polynomial.polynomial.polyval(self.T0, c), v)
        dc = np.polynomial.polynomial.polyder(c, nu)
        return np.where((t >= 0.0) & (t < self.T0), np.polynomial.polynomial.polyval(x, dc), 0.0)

    def __call__(self, t, nu: int = 0):
        if np.ndim(t) == 0 and len(self.starts) > 8:
            return self._scalar(float(t), nu)
        return self._eval(t, nu, None, True)

    def _index(self):
        """Turns sorted by start, the cumulative turn of those ended by each end time, the longest turn."""
        key = (len(self.starts), float(self.durations.sum()))
        if getattr(self, "_ix_key", None) != key:      # durations change while _enforce lengthens turns
            by_start = np.argsort(self.starts, kind="stable")
            ends = self.starts + self.durations
            by_end = np.argsort(ends, kind="stable")
            self._ix = (by_start, self.starts[by_start], ends[by_end], np.r_[0.0, np.cumsum(self.deltas[by_end])],
                        float(self.durations.max()))
            self._ix_key = key
        return self._ix

    def _scalar(self, t: float, nu: int) -> float:
        """One instant in O(log n + turns running then): the turns that ended count whole (angle
        only), the running ones by s(u); the same sum as _eval (what the streamer calls 50 times a second)."""
        by_start, starts_sorted, ends_sorted, done_sum, longest = self._index()
        out = float(self._q0(np.array([t]), nu)[0]) + (self.yaw0 if nu == 0 else 0.0)
        if nu == 0:
            out += done_sum[int(np.searchsorted(ends_sorted, t, side="right"))]
        lo, hi = np.searchsorted(starts_sorted, [t - longest, t], side="right")
        idx = by_start[lo:hi]
        if len(idx):
            u = (t - self.starts[idx]) / self.durations[idx]
            run = u < 1.0
            if run.any():
                out += float((_s(u[run], nu) * self.deltas[idx][run] / self.durations[idx][run] ** nu).sum())
        return out

    def _eval(self, t, nu: int, idx, with_q0: bool):
        """The profile (or a derivative) from the turns `idx` only (None: all) and the start quintic."""
        t = np.asarray(t, float)
        flat = np.atleast_1d(t).reshape(-1)
        out = (self._q0(flat, nu) if with_q0 else np.zeros(len(flat))) + (self.yaw0 if nu == 0 and with_q0 else 0.0)
        starts, deltas, dur = self.starts, self.deltas, self.durations
        if idx is not None:
            starts, deltas, dur = starts[idx], deltas[idx], dur[idx]
        if len(starts):
            # only turns that have started matter for the angle; only running ones for its rates.
            # Every instant against every turn, in row blocks that keep the matrix in cache (a
            # long survey's 10^5 instants x 10^3 turns would otherwise be gigabytes)
            w = deltas / dur ** nu
            rows = max(1, _EVAL_BLOCK // len(starts))
            for a in range(0, len(flat), rows):
                u = (flat[a:a + rows, None] - starts[None, :]) / dur[None, :]
                out[a:a + rows] += _s(u, nu) @ w
        return out.reshape(t.shape) if t.ndim else float(out[0])

    def state(self, t: float) -> tuple[float, float, float]:
        return float(wrap_pi(self(t))), float(self(t, 1)), float(self(t, 2))

    def clusters(self) -> list[tuple[np.ndarray, bool, float, float]]:
        """Groups of turns that overlap in time: (turn indices, with the start quintic, t0, t1).
        A turn alone keeps the limits by its own duration; only a group's sum has to be checked."""
        ends = self.starts + self.durations
        out, cur, with_q0, t0, t1 = [], [], True, 0.0, self.T0
        for i in np.argsort(self.starts, kind="stable"):
            if self.starts[i] < t1:
                cur.append(i)
                t1 = max(t1, ends[i])
            else:
                out.append((np.array(cur, int), with_q0, t0, t1))
                cur, with_q0, t0, t1 = [i], False, float(self.starts[i]), float(ends[i])
        out.append((np.array(cur, int), with_q0, t0, t1))
        return out

    def peaks(self, dt: float = CHECK_DT / 2) -> tuple[float, float]:
        """(max |rate|, max |acceleration|): single turns from their closed form, overlapping
        groups (and the start) on a grid of `dt`."""
        rate = acc = 0.0
        for idx, with_q0, t0, t1 in self.clusters():
            if len(idx) == 1 and not with_q0:
                d, T = abs(self.deltas[idx[0]]), self.durations[idx[0]]
                rate, acc = max(rate, RATE_PEAK * d / T), max(acc, ACC_PEAK * d / (T * T))
                continue
            t = np.arange(t0, t1 + dt, dt)
            rate = max(rate, float(np.abs(self._eval(t, 1, idx, with_q0)).max()))
            acc = max(acc, float(np.abs(self._eval(t, 2, idx, with_q0)).max()))
        return rate, acc


def plan_heading(goal_times, goals, lim: YawLimits, *, start_yaw: float, start_rate: float = 0.0,
                 start_acc: float = 0.0) -> HeadingProfile:
    """The profile that turns to goals[k] from goal_times[k] on, each the shortest way.

    goal_times: non-decreasing plan times (the first may be 0); goals: headings (rad). The first
    goal is reached from the start state (start_yaw, start_rate, start_acc) by the start quintic;
    later goals by min-jerk turns that start at their time. Rate and acceleration stay within
    `lim` (or within the start state's own rate/acceleration where that is higher: a hand-over
    from a faster turn is brought down, not stepped)."""
    goal_times = np.asarray(goal_times, float).reshape(-1)
    goals = np.asarray(goals, float).reshape(-1)
    if goal_times.shape != goals.shape:
        raise ValueError("goal_times and goals must have the same length.")
    if not (np.all(np.isfinite(goal_times)) and np.all(np.isfinite(goals))):
        raise ValueError("heading goals and their times must be finite.")
    if len(goal_times) > 1 and np.any(np.diff(goal_times) < 0):
        raise ValueError("heading goal times must not decrease.")
    if not all(math.isfinite(x) for x in (start_yaw, start_rate, start_acc)):
        raise ValueError("the start heading, rate and acceleration must be finite.")
    rate_cap = max(lim.rate, abs(start_rate))
    acc_cap = max(lim.acc, abs(start_acc))
    # start: from the handed-over state to the first goal (or to rest where there is none)
    first = float(goals[0]) if len(goals) else start_yaw
    d0 = float(wrap_pi(first - start_yaw))
    T0 = max(turn_time(d0, lim), 2.0 * abs(start_rate) / lim.acc, math.sqrt(abs(start_acc) / lim.acc), 0.05)
    for _ in range(MAX_ROUNDS):
        q0 = _start_quintic(start_rate, start_acc, d0, T0)
        tt = np.linspace(0.0, T0, 200)
        pr = np.abs(np.polynomial.polynomial.polyval(tt, np.polynomial.polynomial.polyder(q0, 1))).max()
        pa = np.abs(np.polynomial.polynomial.polyval(tt, np.polynomial.polynomial.polyder(q0, 2))).max()
        if pr <= rate_cap * (1 + 1e-9) and pa <= acc_cap * (1 + 1e-9):
            break
        T0 *= STRETCH
    # later goals: a turn wherever the goal changes, from the previous goal, the shortest way
    starts, deltas = [], []
    prev = first
    for tk, g in zip(goal_times[1:], goals[1:]):
        d = float(wrap_pi(g - prev))
        if abs(d) > MIN_TURN:           # smaller changes (a collinear leg's rounding) add up until they are one
            starts.append(float(tk))
            deltas.append(d)
            prev = prev + d
    durations = np.array([turn_time(d, lim) for d in deltas])
    prof = HeadingProfile(start_yaw, q0, T0, starts, deltas, durations)
    _enforce(prof, rate_cap, acc_cap)
    return prof


def _enforce(prof: HeadingProfile, rate_cap: float, acc_cap: float) -> None:
    """Lengthen the turns of an overlapping group where their sum breaks a limit, until none does."""
    if not len(prof.starts):
        return
    for _ in range(MAX_ROUNDS):
        changed = False
        for idx, with_q0, t0, t1 in prof.clusters():
            if len(idx) + with_q0 < 2:
                continue               # a turn alone was sized to the limits
            t = np.arange(t0, t1 + CHECK_DT, CHECK_DT)
            bad = (np.abs(prof._eval(t, 1, idx, with_q0)) > rate_cap * (1 + 1e-6)) | \
                  (np.abs(prof._eval(t, 2, idx, with_q0)) > acc_cap * (1 + 1e-6))
            if not bad.any():
                continue
            tb = t[bad]
            s, e = prof.starts[idx], prof.starts[idx] + prof.durations[idx]
            active = ((tb[:, None] >= s[None, :]) & (tb[:, None] <= e[None, :])).any(axis=0)
            if active.any():
                prof.durations[idx[active]] *= STRETCH
                changed = True
        if not changed:
            return
    raise ValueError("the heading turns could not be brought within the yaw limits.")
