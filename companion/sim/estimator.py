"""What the autopilot believes: the true state seen through an estimator-like layer.

A navigation filter (PX4's EKF2 output predictor, ArduPilot's EKF3) reports position and
velocity with small noise and a short delay; controllers and telemetry both read this, never
the truth. The velocity derivative for PX4's D term is low-passed at MPC_VELD_LP (5 Hz).
Noise is a seeded first-order process per axis (GNSS-aided position errors wander, they do not
jump sample to sample); zero std makes the layer exact apart from the delay.
"""
from __future__ import annotations

import collections
import math
import random


class Estimator:
    def __init__(self, *, pos_std: float = 0.0, vel_std: float = 0.0, latency: float = 0.0,
                 noise_tau: float = 1.0, veld_lp_hz: float = 5.0, seed: int = 0) -> None:
        self.pos_std, self.vel_std, self.latency = float(pos_std), float(vel_std), float(latency)
        self.noise_tau, self.veld_lp_hz = float(noise_tau), float(veld_lp_hz)
        self._rng = random.Random(seed)
        self._buf: collections.deque = collections.deque()
        self._n = [0.0] * 6
        self.t = 0.0
        self.pos = (0.0, 0.0, 0.0)
        self.vel = (0.0, 0.0, 0.0)
        self.vel_dot = (0.0, 0.0, 0.0)
        self._last_vel: tuple[float, float, float] | None = None

    def reset(self, pos, vel) -> None:
        self._buf.clear()
        self.pos, self.vel = tuple(pos), tuple(vel)
        self.vel_dot = (0.0, 0.0, 0.0)
        self._last_vel = None

    def update(self, dt: float, pos, vel, at_rest: bool = False) -> None:
        """Feed the true state after a physics step of dt. At rest on the ground the error decays
        instead of wandering (simplification of the filters' zero-velocity / at-rest fusion),
        so a vehicle that has not flown reports exactly where it stands."""
        self.t += dt
        if self.latency > 0.0:
            self._buf.append((self.t, pos, vel))
            while len(self._buf) > 1 and self._buf[1][0] <= self.t - self.latency:
                self._buf.popleft()
            _, pos, vel = self._buf[0]
        if self.pos_std or self.vel_std:
            phi = math.exp(-dt / self.noise_tau)
            k = math.sqrt(1.0 - phi * phi)
            n, g = self._n, self._rng.gauss
            if at_rest:
                for i in range(6):
                    n[i] *= phi
            else:
                for i in range(3):
                    n[i] = phi * n[i] + k * self.pos_std * g(0.0, 1.0)
                for i in range(3, 6):
                    n[i] = phi * n[i] + k * self.vel_std * g(0.0, 1.0)
            pos = (pos[0] + n[0], pos[1] + n[1], pos[2] + n[2])
            vel = (vel[0] + n[3], vel[1] + n[4], vel[2] + n[5])
        lv = self._last_vel
        if lv is not None and dt > 0.0:
            a = dt / (dt + 1.0 / (2.0 * math.pi * self.veld_lp_hz))
            d = self.vel_dot
            self.vel_dot = (d[0] + a * ((vel[0] - lv[0]) / dt - d[0]),
                            d[1] + a * ((vel[1] - lv[1]) / dt - d[1]),
                            d[2] + a * ((vel[2] - lv[2]) / dt - d[2]))
        self._last_vel = vel
        self.pos, self.vel = pos, vel
