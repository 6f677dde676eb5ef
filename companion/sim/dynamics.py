"""Translational multicopter physics driven by a thrust vector (NED, metres, seconds).

The autopilot's position controller outputs a normalised thrust vector (PX4's thr_sp: unit 1 =
all motors at full thrust, pointing along -body_z). The airframe follows it with a first-order
lag (attitude loop + motor spin-up, one time constant), then

    m a = T_max * thrust + m g - k1 (v - w) - k2 |v - w| (v - w)

with w the wind (mean plus seeded first-order Gauss-Markov gusts). Defaults are PX4's SIH
quadrotor (sihsim_quadx: SIH_MASS 1 kg, 4 x SIH_T_MAX 5 N, SIH_KDV 1 N s/m linear drag); the
lag and the drag terms are fitted from the reference logs by bench/sim_calibration.py.
Plain floats, no numpy: a 3-vector in Python is cheaper as three floats than as an array.
"""
from __future__ import annotations

import collections
import math
import random
from dataclasses import dataclass

G = 9.80665           # PX4's CONSTANTS_ONE_G
# net upward acceleration needed to leave the ground: a deliberate climb command, not estimator
# noise around a hold on the ground (the autopilots' land detectors play this part)
LIFTOFF_ACCEL = 0.3


@dataclass
class Airframe:
    mass: float = 1.0               # kg (SIH_MASS)
    thrust_max: float = 20.0        # N, all motors (4 x SIH_T_MAX)
    # s, thrust-vector (attitude + motor) lag: SIH_T_TAU; the replay fit (bench/sim_calibration.py)
    # is flat in it (position RMS within 3 % for 0.03-0.25 s), so the SIH value stands
    tau: float = 0.05
    drag_lin: float = 1.0           # N per m/s (SIH_KDV); fitted
    drag_quad: float = 0.0          # N per (m/s)^2; fitted (SIH has none)
    delay: float = 0.0              # s, dead time from thrust command to response; fitted
    # yaw: the body yaw rate follows the attitude controller's rate setpoint with this lag and at
    # most this angular acceleration (yaw torque); fitted on both reference ULogs (rates setpoint
    # -> angular velocity, bench/sim_calibration.py --fit): SIH yaws slowly, a step overshoots ~17 %
    yaw_tau: float = 0.35           # s
    yaw_acc: float = math.radians(240.0)   # rad/s^2

    @property
    def hover_thrust(self) -> float:
        """Normalised thrust that holds altitude (PX4's hover-thrust estimate converges to it)."""
        return self.mass * G / self.thrust_max


class Wind:
    """Mean wind plus gusts: each axis a first-order Gauss-Markov process (std `gust_std`,
    correlation time `gust_tau`) from its own seeded generator, so a flight repeats exactly."""

    def __init__(self, mean=(0.0, 0.0, 0.0), gust_std: float = 0.0, gust_tau: float = 2.0, seed: int = 0) -> None:
        self.mean = tuple(float(v) for v in mean)
        self.gust_std, self.gust_tau = float(gust_std), float(gust_tau)
        self._rng = random.Random(seed)
        self.gust = [0.0, 0.0, 0.0]

    def step(self, dt: float) -> tuple[float, float, float]:
        if self.gust_std > 0.0:
            phi = math.exp(-dt / self.gust_tau)
            s = self.gust_std * math.sqrt(1.0 - phi * phi)
            g = self.gust
            for i in range(3):
                g[i] = phi * g[i] + s * self._rng.gauss(0.0, 1.0)
        m = self.mean
        g = self.gust
        return m[0] + g[0], m[1] + g[1], m[2] + g[2]


class Multicopter:
    """State: position p, velocity v (true, NED), achieved thrust vector t; `landed` while on the
    ground (z = 0 is the ground). `accel` is the last computed acceleration (what an IMU-fed
    estimator sees)."""

    def __init__(self, frame: Airframe | None = None, position=(0.0, 0.0, 0.0), wind: Wind | None = None) -> None:
        self.frame = frame or Airframe()
        self.px, self.py, self.pz = (float(c) for c in position)
        self.vx = self.vy = self.vz = 0.0
        self.ax = self.ay = self.az = 0.0
        h = self.frame.hover_thrust
        self.tx, self.ty, self.tz = 0.0, 0.0, -h if self.pz < 0.0 else 0.0
        self.wind = wind or Wind()
        self.extra_accel = (0.0, 0.0, 0.0)      # a constant disturbance (the old `wind_accel` hook), m/s^2
        self.landed = self.pz >= 0.0
        self._cmds: collections.deque = collections.deque()
        self._t = 0.0

    # --- the airframe --------------------------------------------------------------------
    def step(self, dt: float, thrust_sp: tuple[float, float, float] | None) -> None:
        """Advance dt with the commanded thrust vector (None: motors off)."""
        f = self.frame
        sx, sy, sz = thrust_sp if thrust_sp is not None else (0.0, 0.0, 0.0)
        self._t += dt
        if f.delay > 0.0:
            # dead time: the command issued `delay` ago acts now (uORB/attitude-loop transport)
            q = self._cmds
            q.append((self._t, sx, sy, sz))
            while len(q) > 1 and q[1][0] <= self._t - f.delay:
                q.popleft()
            _, sx, sy, sz = q[0]
        k = dt / f.tau if f.tau > dt else 1.0
        self.tx += k * (sx - self.tx)
        self.ty += k * (sy - self.ty)
        self.tz += k * (sz - self.tz)
        wx, wy, wz = self.wind.step(dt)
        rx, ry, rz = self.vx - wx, self.vy - wy, self.vz - wz
        drag = f.drag_lin
        if f.drag_quad:
            drag += f.drag_quad * math.sqrt(rx * rx + ry * ry + rz * rz)
        c = f.thrust_max / f.mass
        dm = drag / f.mass
        ex, ey, ez = self.extra_accel
        ax = c * self.tx - dm * rx + ex
        ay = c * self.ty - dm * ry + ey
        az = c * self.tz + G - dm * rz + ez
        if self.landed:
            if az >= -LIFTOFF_ACCEL:           # the ground carries what thrust does not lift
                self.vx = self.vy = self.vz = 0.0
                self.ax = self.ay = self.az = 0.0
                return
            self.landed = False
        self.ax, self.ay, self.az = ax, ay, az
        # semi-implicit Euler: stable for the drag term at any step we use
        self.vx += ax * dt
        self.vy += ay * dt
        self.vz += az * dt
        self.px += self.vx * dt
        self.py += self.vy * dt
        self.pz += self.vz * dt
        if self.pz >= 0.0 and self.vz >= 0.0:
            self.touch_down()

    def touch_down(self) -> None:
        self.pz = 0.0
        self.vx = self.vy = self.vz = 0.0
        self.ax = self.ay = self.az = 0.0
        self.landed = True

    def set_state(self, position, velocity, thrust=None) -> None:
        """Place the vehicle (replays start from a logged state); thrust defaults to hover."""
        self.px, self.py, self.pz = (float(c) for c in position)
        self.vx, self.vy, self.vz = (float(c) for c in velocity)
        if thrust is None:
            thrust = (0.0, 0.0, -self.frame.hover_thrust)
        self.tx, self.ty, self.tz = (float(c) for c in thrust)
        self.landed = self.pz >= 0.0 and self.vz >= 0.0

    @property
    def position(self) -> tuple[float, float, float]:
        return self.px, self.py, self.pz

    @property
    def velocity(self) -> tuple[float, float, float]:
        return self.vx, self.vy, self.vz

    def tilt(self) -> float:
        """Angle of the achieved thrust vector from vertical, rad."""
        h = math.hypot(self.tx, self.ty)
        return math.atan2(h, -self.tz) if (h or self.tz) else 0.0
