"""The Trajectory a min-snap solve returns: evaluation, sampling, exact peaks (planner.solve makes it)."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.interpolate import PPoly

from . import minsnap


@dataclass(frozen=True)
class Samples:
    """A trajectory sampled at a fixed rate: t (K,), position/velocity/acceleration (K, D)."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


class Trajectory:
    """A piecewise 7th-order polynomial in time, evaluated through scipy's PPoly.

    Time runs from 0 to `total_time`. Peak speed, acceleration and jerk are exact: the
    maxima of |r^(k)(t)|^2 are found among the segment ends and the real roots of its
    derivative (PPoly.roots), not by sampling.
    """

    def __init__(self, waypoints: np.ndarray, durations: np.ndarray, coefficients: np.ndarray,
                 start: np.ndarray, end: np.ndarray, cost: float):
        self.waypoints = waypoints
        self.durations = durations
        self.coefficients = coefficients  # normalised, (m, 8, D); see planner.minsnap
        self.start = start
        self.end = end
        self.cost = cost

    @cached_property
    def breaks(self) -> np.ndarray:
        """Segment start times 0, t_1, ..., total_time."""
        return np.concatenate([[0.0], np.cumsum(self.durations)])

    @cached_property
    def ppoly(self) -> PPoly:
        """The trajectory as a scipy PPoly over t in [0, total_time], trailing axis = space."""
        return PPoly(minsnap.raw_coefficients(self.coefficients, self.durations), self.breaks, extrapolate=False)

    @cached_property
    def total_time(self) -> float:
        # the last break, not durations.sum(): the two can differ in the last bit, and PPoly is
        # NaN past its last break (the final sample would be NaN)
        return float(self.breaks[-1])

    @property
    def dim(self) -> int:
        return self.waypoints.shape[1]

    def __call__(self, t, derivative: int = 0) -> np.ndarray:
        """Position (or its `derivative`-th time derivative) at times t; t is clipped to [0, T]."""
        tt = np.clip(np.asarray(t, dtype=float), 0.0, self.total_time)
        return self.ppoly(tt, nu=derivative)

    def sample(self, rate_hz: float) -> Samples:
        """Samples at `rate_hz`, from 0 through total_time (the end point always included)."""
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"sample rate {rate_hz!r} Hz is not positive; pass a rate such as 50.")
        n = int(np.floor(self.total_time * rate_hz + 1e-9)) + 1
        t = np.arange(n) / rate_hz
        if t[-1] < self.total_time - 1e-12:
            t = np.append(t, self.total_time)
        return Samples(t, self(t), self(t, 1), self(t, 2))

    def peak_norm(self, k: int, axes=None) -> float:
        """max_t |r^(k)(t)| over the given axes (default all), exactly.

        |r^(k)|^2 is itself a piecewise polynomial; its maximum is at a segment end or at a
        real root of its derivative (PPoly.roots).
        """
        dk = self.ppoly.derivative(k)
        c = dk.c  # (deg+1, m, D), highest first
        deg = c.shape[0] - 1
        sq = np.zeros((2 * deg + 1, c.shape[1]))
        for d in (range(c.shape[2]) if axes is None else axes):  # per-segment polynomial products
            for i in range(deg + 1):
                sq[i:i + deg + 1] += c[i, :, d][None, :] * c[:, :, d]
        sq_pp = PPoly(sq, self.breaks, extrapolate=False)
        cand = [self.breaks]
        if 2 * deg >= 1:
            r = sq_pp.derivative().roots(discontinuity=False, extrapolate=False)
            cand.append(r[np.isfinite(r)])
        t = np.concatenate(cand)
        vals = sq_pp(np.clip(t, 0, self.total_time))
        return float(np.sqrt(max(0.0, np.nanmax(vals))))

    @cached_property
    def max_speed(self) -> float:
        return self.peak_norm(1)

    @cached_property
    def max_acceleration(self) -> float:
        return self.peak_norm(2)

    @cached_property
    def max_jerk(self) -> float:
        return self.peak_norm(3)

    def axis_extremes(self, k: int, axis: int) -> tuple[float, float]:
        """(min, max) over time of the k-th derivative of one axis, exactly (roots of the next one)."""
        dk = PPoly(self.ppoly.derivative(k).c[:, :, axis], self.breaks, extrapolate=False)
        r = dk.derivative().roots(discontinuity=False, extrapolate=False)
        t = np.concatenate([self.breaks, r[np.isfinite(r)]])
        v = dk(np.clip(t, 0, self.total_time))
        return float(np.nanmin(v)), float(np.nanmax(v))

    def __repr__(self) -> str:
        return (f"Trajectory({len(self.durations)} segments, {self.dim}D, T={self.total_time:.3f} s, "
                f"cost={self.cost:.6g})")
