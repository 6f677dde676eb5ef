"""Point-mass quadrotor with a cascaded position -> velocity -> acceleration controller.

The structure follows PX4's multicopter position controller: a P loop on position gives a
velocity setpoint (plus the velocity feed-forward), which is clamped to the autopilot's
horizontal / climb / descent limits; a PI loop on velocity gives an acceleration setpoint
(plus the acceleration feed-forward), clamped to the acceleration limits; the achieved
acceleration follows it with a first-order lag (attitude and motor dynamics). So a
trajectory faster than the parameters is flown slower and visibly lags, as on the real thing.
NED frame, metres; z = 0 is the ground at the vehicle's start.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Target:
    """A setpoint; None means "not commanded" for that part (type_mask ignore bits)."""

    position: np.ndarray | None = None
    velocity: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    yaw: float | None = None


@dataclass
class Limits:
    xy_vel: float = 12.0
    z_up: float = 3.0
    z_dn: float = 1.5
    acc_xy: float = 5.0
    acc_up: float = 4.0
    acc_dn: float = 3.0


@dataclass
class VehicleModel:
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    landed: bool = True
    wind_accel: np.ndarray = field(default_factory=lambda: np.zeros(3))   # disturbance, m/s^2
    kp_pos: float = 1.0          # MPC_XY_P ~ 0.95
    kp_vel: float = 1.8          # MPC_XY_VEL_P_ACC
    ki_vel: float = 0.4          # MPC_XY_VEL_I_ACC
    tau_acc: float = 0.08        # attitude/thrust lag, s
    yaw_rate_max: float = math.radians(60.0)
    _vel_int: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def step(self, dt: float, target: Target | None, limits: Limits, *, armed: bool) -> None:
        if not armed or target is None:
            if self.landed or not armed:
                self._rest_on_ground_or_fall(dt, armed)
                return
            target = Target(position=self.position.copy())
        acc_sp = self._control(dt, target, limits)
        if self.landed:
            # leaves the ground only when commanded upwards (thrust beyond hover)
            if acc_sp[2] >= -0.05:
                self.velocity[:] = 0.0
                self.acceleration[:] = 0.0
                self._vel_int[:] = 0.0
                return
            self.landed = False
        alpha = min(1.0, dt / self.tau_acc)
        self.acceleration += alpha * (acc_sp - self.acceleration)
        self.velocity += (self.acceleration + self.wind_accel) * dt
        # the velocity controller saturates at the autopilot's limits: never flies faster
        self.velocity, _, _ = _clamp_velocity(self.velocity, limits)
        self.position += self.velocity * dt
        if target.yaw is not None and math.isfinite(target.yaw):
            err = (target.yaw - self.yaw + math.pi) % (2 * math.pi) - math.pi
            self.yaw += max(-self.yaw_rate_max * dt, min(self.yaw_rate_max * dt, err))
            self.yaw = (self.yaw + math.pi) % (2 * math.pi) - math.pi
        if self.position[2] >= 0.0 and self.velocity[2] >= 0.0:
            self.touch_down()

    def stopping_point(self) -> np.ndarray:
        """Where the position loop brings the vehicle to rest from its current velocity."""
        return self.position + self.velocity / self.kp_pos

    def touch_down(self) -> None:
        self.position[2] = 0.0
        self.velocity[:] = 0.0
        self.acceleration[:] = 0.0
        self._vel_int[:] = 0.0
        self.landed = True

    def _rest_on_ground_or_fall(self, dt: float, armed: bool) -> None:
        if self.landed:
            self.velocity[:] = 0.0
            self.acceleration[:] = 0.0
            return
        # disarmed in the air: motors off, falls
        self.acceleration[:] = 0.0
        self.velocity[2] += 9.81 * dt
        self.position += self.velocity * dt
        if self.position[2] >= 0.0:
            self.touch_down()

    def _position_loop(self, err: np.ndarray, lim: Limits) -> np.ndarray:
        out = np.zeros(3)
        h = math.hypot(err[0], err[1])
        if h > 1e-9:
            out[:2] = err[:2] / h * _sqrt_controller(h, self.kp_pos, 0.5 * lim.acc_xy)
        # braking uses half the weaker vertical limit: margin for the velocity loop's lag
        out[2] = _sqrt_controller(err[2], self.kp_pos, 0.5 * min(lim.acc_dn, lim.acc_up))
        return out

    def _control(self, dt: float, t: Target, lim: Limits) -> np.ndarray:
        vel_sp = np.zeros(3)
        if t.velocity is not None:
            vel_sp += np.nan_to_num(t.velocity)
        if t.position is not None:
            err = np.where(np.isfinite(t.position), t.position - self.position, 0.0)  # NaN axis: not controlled
            vel_sp += self._position_loop(err, lim)
        vel_sp, clamped_xy, clamped_z = _clamp_velocity(vel_sp, lim)
        acc_sp = np.zeros(3)
        if t.acceleration is not None:
            ff = np.nan_to_num(t.acceleration).copy()
            # a saturated velocity loop gets no feed-forward: the autopilot flies its limit, not the plan
            if clamped_xy:
                ff[:2] = 0.0
            if clamped_z:
                ff[2] = 0.0
            acc_sp += ff
        err = vel_sp - self.velocity
        trial = np.clip(self._vel_int + err * dt, -3.0, 3.0)
        raw = acc_sp + self.kp_vel * err + self.ki_vel * trial
        out = _clamp_acceleration(raw, lim)
        if np.allclose(out, raw):
            self._vel_int = trial       # conditional integration: no wind-up while saturated
        return out


def _sqrt_controller(err: float, kp: float, acc: float) -> float:
    """ArduPilot's sqrt_controller: P near the target, sqrt(2 a |e|) far from it, so that a large
    step is approached at the braking limit without overshoot."""
    a = max(acc, 1e-3)
    lin = a / (kp * kp)                 # where the two branches meet with equal slope
    e = abs(err)
    v = kp * e if e <= lin else math.sqrt(2.0 * a * (e - lin / 2.0))
    return math.copysign(v, err)


def _clamp_velocity(v: np.ndarray, lim: Limits) -> tuple[np.ndarray, bool, bool]:
    out = v.copy()
    h = math.hypot(v[0], v[1])
    cxy = h > lim.xy_vel
    if cxy:
        out[:2] *= lim.xy_vel / h
    cz = v[2] < -lim.z_up or v[2] > lim.z_dn
    out[2] = min(max(v[2], -lim.z_up), lim.z_dn)
    return out, cxy, cz


def _clamp_acceleration(a: np.ndarray, lim: Limits) -> np.ndarray:
    out = a.copy()
    h = math.hypot(a[0], a[1])
    if h > lim.acc_xy:
        out[:2] *= lim.acc_xy / h
    out[2] = min(max(a[2], -lim.acc_up), lim.acc_dn)
    return out
