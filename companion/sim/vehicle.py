"""The simulated vehicle as the autopilot sees it: airframe + estimator + position controller.

`VehicleModel` joins dynamics.Multicopter (thrust-vector physics with lag, drag, wind),
estimator.Estimator (what the autopilot believes: small noise, short delay) and the
autopilot's own position controller (px4_control / ardupilot_control), stepped together in
simulated time. A setpoint (Target) is flown the way the real autopilot flies it: saturating at
its speed limits, tilt limit and thrust, and visibly lagging a trajectory faster than the
airframe. NED frame, metres; z = 0 is the ground at the vehicle's start.
The attributes the autopilot reads (position, velocity, acceleration: numpy 3-vectors of the
true state; est_position / est_velocity: the estimate) are refreshed after every step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.sim.ardupilot_control import ArduPilotPositionControl
from companion.sim.dynamics import Airframe, Multicopter, Wind
from companion.sim.estimator import Estimator
from companion.sim.px4_control import PX4PositionControl


@dataclass
class Target:
    """A setpoint; None means "not commanded" for that part (type_mask ignore bits)."""

    position: np.ndarray | None = None
    velocity: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    yaw: float | None = None
    yaw_rate: float | None = None      # feed-forward (PX4 yawspeed), rad/s


@dataclass
class Limits:
    xy_vel: float = 12.0
    z_up: float = 3.0
    z_dn: float = 1.5
    acc_xy: float = 5.0
    acc_up: float = 4.0
    acc_dn: float = 3.0


def default_estimator(seed: int = 0) -> Estimator:
    """EKF-like output: a few cm of slowly wandering position error, a 20 ms delay."""
    return Estimator(pos_std=0.03, vel_std=0.02, latency=0.02, noise_tau=2.0, seed=seed)


# the attitude controller's yaw loop: rate setpoint = P x yaw error + yawspeed feed-forward,
# limited to the yaw rate maximum (PX4 MC_YAW_P, MC_YAWRATE_MAX; ArduPilot ATC_ANG_YAW_P,
# ATC_RATE_Y_MAX with 0 = none); the airframe then follows it (Airframe.yaw_tau, yaw_acc)
YAW_LOOP = {"px4": (("MC_YAW_P", 2.8), ("MC_YAWRATE_MAX", 200.0)),
            "ardupilot": (("ATC_ANG_YAW_P", 4.5), ("ATC_RATE_Y_MAX", 0.0))}
UNLIMITED_YAW_RATE = 360.0   # deg/s where the autopilot sets no yaw rate limit


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _tuple(v) -> tuple | None:
    return None if v is None else (float(v[0]), float(v[1]), float(v[2]))


class VehicleModel:
    def __init__(self, position=None, wind_accel=None, *, autopilot: str = "px4", params: dict | None = None,
                 airframe: Airframe | None = None, wind: Wind | None = None, estimator: Estimator | None = None,
                 seed: int = 0) -> None:
        pos = (0.0, 0.0, 0.0) if position is None else tuple(float(c) for c in position)
        self.params = params if params is not None else {}        # the autopilot's live parameters
        self.body = Multicopter(airframe or Airframe(), pos, wind or Wind(seed=seed + 1))
        self.estimator = estimator or default_estimator(seed)
        self.estimator.reset(self.body.position, self.body.velocity)
        ctl = PX4PositionControl if autopilot == "px4" else ArduPilotPositionControl
        self.control = ctl(self.params)
        self.control.hover_thrust = self.body.frame.hover_thrust    # hover-thrust estimate converged
        self.autopilot = autopilot
        self.yaw = 0.0
        self.yaw_rate = 0.0                 # body yaw rate, rad/s (true)
        self.position = np.array(pos, float)
        self.velocity = np.zeros(3)
        self.acceleration = np.zeros(3)
        self.est_position = self.position.copy()
        self.est_velocity = np.zeros(3)
        if wind_accel is not None:
            self.wind_accel = wind_accel

    # --- compatibility with the autopilot's hooks ----------------------------------------
    @property
    def landed(self) -> bool:
        return self.body.landed

    @property
    def wind_accel(self) -> np.ndarray:
        return np.array(self.body.extra_accel)

    @wind_accel.setter
    def wind_accel(self, a) -> None:
        self.body.extra_accel = _tuple(a)

    def stopping_point(self) -> np.ndarray:
        """Where a hold brings the vehicle to rest from its current velocity (about v / kp)."""
        return self.position + self.velocity / 1.0

    def touch_down(self) -> None:
        self.body.touch_down()
        self.control.reset()
        self._sync()

    # --- the step -------------------------------------------------------------------------
    def step(self, dt: float, target: Target | None, limits: Limits, *, armed: bool) -> None:
        b = self.body
        if not armed or (target is None and b.landed):
            b.step(dt, None)                  # motors off: rests on the ground, or falls
            self.control.reset()
        else:
            if target is None:
                target = Target(position=self.position.copy())
            est = self.estimator
            thr = self.control.update(dt, est.pos, est.vel, est.vel_dot, _tuple(target.position),
                                      _tuple(target.velocity), _tuple(target.acceleration),
                                      limits.xy_vel, limits.z_up, limits.z_dn)
            b.step(dt, thr)
            if b.landed:
                self.control.reset()          # PX4/ArduPilot hold their integrators at zero on the ground
            self._step_yaw(dt, target)
        self.estimator.update(dt, b.position, b.velocity, at_rest=b.landed)
        self._sync()

    def yaw_loop(self) -> tuple[float, float]:
        """(yaw P gain 1/s, yaw rate limit rad/s) from the autopilot's parameters."""
        (pn, pd), (rn, rd) = YAW_LOOP["px4" if self.autopilot == "px4" else "ardupilot"]
        kp = self.params.get(pn, pd)
        rmax = self.params.get(rn, rd)
        return float(kp), math.radians(rmax if rmax and rmax > 0 else UNLIMITED_YAW_RATE)

    def _step_yaw(self, dt: float, target: Target) -> None:
        if self.body.landed:
            self.yaw_rate = 0.0
            return
        kp, rmax = self.yaw_loop()
        ff = target.yaw_rate if target.yaw_rate is not None and math.isfinite(target.yaw_rate) else 0.0
        if target.yaw is not None and math.isfinite(target.yaw):
            rate_sp = kp * _wrap(target.yaw - self.yaw) + ff
        else:
            rate_sp = ff                       # no heading commanded: hold it (or turn at the rate given)
        rate_sp = max(-rmax, min(rmax, rate_sp))
        f = self.body.frame
        a = (rate_sp - self.yaw_rate) / f.yaw_tau if f.yaw_tau > dt else (rate_sp - self.yaw_rate) / dt
        a = max(-f.yaw_acc, min(f.yaw_acc, a))
        self.yaw_rate += a * dt
        self.yaw = _wrap(self.yaw + self.yaw_rate * dt)

    def _sync(self) -> None:
        b, e = self.body, self.estimator
        p, v, a = self.position, self.velocity, self.acceleration
        p[0], p[1], p[2] = b.px, b.py, b.pz
        v[0], v[1], v[2] = b.vx, b.vy, b.vz
        a[0], a[1], a[2] = b.ax, b.ay, b.az
        ep, ev = self.est_position, self.est_velocity
        ep[0], ep[1], ep[2] = e.pos
        ev[0], ev[1], ev[2] = e.vel
