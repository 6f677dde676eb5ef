"""Time allocation: how much of the total time each segment gets.

Classical allocators live here; learned ones (package `models`) are found through the
"planner.allocators" entry-point group, so planner never imports them. Every allocator is
a callable ``fn(waypoints (N, D), total_time, **options) -> durations (N-1,)`` returning
positive durations that sum to ``total_time``.

Because J(a t) = a^-7 J(t), the optimal fractions t / T depend neither on T nor on the
rotation or scale of the waypoints; every allocator below works on the plane sum(t) = T.
"""
from __future__ import annotations

from importlib.metadata import entry_points
from typing import Callable

import numpy as np

from . import minsnap
from .hessian import hessian_from_coefficients
from .validation import as_boundary, as_durations, as_waypoints

Allocator = Callable[..., np.ndarray]

DEFAULT_VMAX = 5.0   # m/s, the seed paper's TVP guess
DEFAULT_AMAX = 2.5   # m/s^2

_REGISTRY: dict[str, Allocator] = {}
_PLUGINS_LOADED = False


def tvp_durations(waypoints: np.ndarray, vmax: float = DEFAULT_VMAX, amax: float = DEFAULT_AMAX) -> np.ndarray:
    """Trapezoidal velocity profile per segment, rest to rest (Liu et al. 2016).

    t = 2 sqrt(d / a) when the segment is too short to reach vmax (d < v^2 / a), else d / v + v / a.
    """
    if not (vmax > 0 and amax > 0 and np.isfinite(vmax) and np.isfinite(amax)):
        raise ValueError(f"TVP limits vmax={vmax!r}, amax={amax!r} must be positive and finite; pass e.g. vmax=5, amax=2.5.")
    d = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    return np.where(d < vmax ** 2 / amax, 2.0 * np.sqrt(d / amax), d / vmax + vmax / amax)


class _Problem:
    """Cost and exact gradient of one waypoint set, with the boundary conditions fixed."""

    def __init__(self, w: np.ndarray, start=None, end=None):
        self.w = w
        self.start = as_boundary(start, w.shape[1], "start")
        self.end = as_boundary(end, w.shape[1], "end")
        self.evaluations = 0

    def __call__(self, t: np.ndarray) -> tuple[float, np.ndarray]:
        self.evaluations += 1
        a = minsnap.solve_coefficients(self.w, t, self.start, self.end)
        return minsnap.cost_from_coefficients(a, t), minsnap.gradient_from_coefficients(a, t)


def _tvp(w, total_time, *, vmax=DEFAULT_VMAX, amax=DEFAULT_AMAX, **_):
    t = tvp_durations(w, vmax, amax)
    return t * (total_time / t.sum())


def _initial(w, total_time, initial, vmax, amax):
    if initial is None:
        return _tvp(w, total_time, vmax=vmax, amax=amax)
    t = as_durations(initial, w.shape[0] - 1)
    return t * (total_time / t.sum())


def _bgd(w, total_time, *, vmax=DEFAULT_VMAX, amax=DEFAULT_AMAX, initial=None, max_iter=200, rtol=1e-4,
         start=None, end=None, info=None, **_):
    """Backtracking gradient descent on sum(t) = T (Mellinger & Kumar 2011), from TVP.

    Direction: the exact gradient projected onto the plane sum(t) = T. Step: the largest
    that changes no duration by more than 50% of itself (so all stay positive), halved
    until the Armijo condition J(t + s d) <= J(t) - 1e-4 s |d|^2 holds (at most 30 times).
    Stopping rule: relative cost decrease below `rtol` (1e-4) in one iteration, a failed
    line search, or `max_iter` (200) iterations.
    """
    prob = _Problem(w, start, end)
    t = _initial(w, total_time, initial, vmax, amax)
    J, g = prob(t)
    it = 0
    for it in range(1, max_iter + 1):
        d = -(g - g.mean())
        dd = float(d @ d)
        if dd == 0.0:
            break
        step = 0.5 / np.max(np.abs(d) / t)
        for _ in range(30):
            t_new = t + step * d
            J_new, g_new = prob(t_new)
            if J_new <= J - 1e-4 * step * dd:
                break
            step *= 0.5
        else:
            break
        decrease = (J - J_new) / J
        t, J, g = t_new, J_new, g_new
        if decrease < rtol:
            break
    if info is not None:
        info.update(iterations=it, evaluations=prob.evaluations, cost=J)
    return t * (total_time / t.sum())


class _SimplexObjective:
    """f(z) = log J(T softmax(z)) with its exact gradient and Hessian.

    log J makes the objective scale-free; softmax keeps every duration positive with the
    sum fixed. f is invariant to z + c; `penalised` adds (sum z)^2 / 2m, which removes that
    null direction without moving the minimiser in durations (the gradient of f is
    orthogonal to it), so a Newton step is well defined.
    """

    def __init__(self, w, total_time, start, end):
        self.w, self.T = w, total_time
        self.start = as_boundary(start, w.shape[1], "start")
        self.end = as_boundary(end, w.shape[1], "end")
        self.evaluations = 0
        self._last = None

    def durations(self, z):
        # no duration below e^-25 of the longest: keeps J finite where a line search overshoots
        e = np.exp(np.maximum(z - z.max(axis=-1, keepdims=True), -25.0))
        return self.T * e / e.sum(axis=-1, keepdims=True)

    def _solve(self, z):
        if self._last is None or not np.array_equal(self._last[0], z):
            t = self.durations(z)
            self.evaluations += 1
            a = minsnap.solve_coefficients(self.w, t, self.start, self.end)
            self._last = (z.copy(), t, a, minsnap.cost_from_coefficients(a, t), minsnap.gradient_from_coefficients(a, t))
        return self._last[1:]

    def __call__(self, z):
        """(f, df/dz) at z (m,)."""
        t, _, J, g = self._solve(z)
        frac = t / self.T
        # d log J / dz_k = t_k (g_k - frac . g) / J
        return float(np.log(J)), t * (g - frac @ g) / J

    # the penalised objective for the trust-region Newton method
    def fun(self, z):
        return self(z)[0] + 0.5 * z.sum() ** 2 / z.size

    def jac(self, z):
        return self(z)[1] + z.sum() / z.size

    def hess(self, z):
        t, a, J, g = self._solve(z)
        s = t / self.T
        gbar = s @ g
        dT = np.diag(t) - np.outer(t, s)                     # dT_i / dz_k
        H = hessian_from_coefficients(a, t)
        second = dT.T @ (H / J - np.outer(g, g) / J ** 2) @ dT
        # the curvature of softmax itself, weighted by dlogJ/dT = g / J
        curv = (self.T / J) * (np.diag(s * (g - gbar)) - np.outer(s, s) * (g[:, None] + g[None, :] - 2 * gbar))
        return second + curv + 1.0 / z.size


def _trust_region_newton(obj: _SimplexObjective, z: np.ndarray, max_iter: int, gtol: float) -> tuple[np.ndarray, int]:
    """Minimise obj.fun by trust-region Newton steps with the exact Hessian (Nocedal & Wright,
    ch. 4): each step minimises the quadratic model within a ball, solved exactly in the
    Hessian's eigenbasis (m is small: one eigh per step is cheaper than scipy's trust-exact
    machinery), so indefinite Hessians on the non-convex parts are handled. Returns (z, steps)."""
    f, g, H = obj.fun(z), obj.jac(z), obj.hess(z)
    radius, rejected = 1.0, 0
    for it in range(max_iter):
        if not np.linalg.norm(g) > gtol:  # also stops on NaN
            return z, it
        lam, Q = np.linalg.eigh(H)
        gq = Q.T @ g
        p = _trust_step(lam, gq, radius)
        step = Q @ p
        predicted = gq @ p + 0.5 * (lam * p * p).sum()    # model change, < 0
        if not predicted < -1e-12:
            # nothing left that f (log J) can show: on very uneven durations the solve's rounding
            # puts noise of ~1e-9..1e-5 in J, below which steps cannot be judged
            return z, it
        z_new = z + step
        f_new = obj.fun(z_new)
        rho = (f_new - f) / predicted if predicted < 0 else -1.0
        if not np.isfinite(f_new) or rho < 0.25:
            radius = 0.25 * np.linalg.norm(p)
        elif rho > 0.75 and np.linalg.norm(p) > 0.99 * radius:
            radius = min(2.0 * radius, 1e3)
        if np.isfinite(f_new) and rho > 1e-4:
            z, f = z_new, f_new
            g, H = obj.jac(z), obj.hess(z)
            rejected = 0
        else:
            rejected += 1
            if rejected == 4:  # the model predicts a gain that f does not show even on tiny steps:
                return z, it + 1  # the solve's rounding noise, not curvature (see above)
    return z, max_iter


def _trust_step(lam: np.ndarray, gq: np.ndarray, radius: float) -> np.ndarray:
    """argmin of g.p + p.diag(lam).p / 2 subject to |p| <= radius, in the eigenbasis."""
    if lam[0] > 0:
        p = -gq / lam
        if np.linalg.norm(p) <= radius:
            return p  # the Newton step
    # on the boundary: p(s) = -g / (lam + s) with s > max(0, -lam_min) and |p(s)| = radius
    lo = max(0.0, -lam[0])
    norm_at = lambda s: np.linalg.norm(gq / (lam + s))
    if abs(gq[0]) < 1e-12 * (np.abs(gq).max() + 1e-300) and norm_at(lo + 1e-12 * (1 + abs(lo))) < radius:
        # hard case: no s reaches the boundary; go along the lowest eigenvector for the rest
        p = -gq / np.where(np.arange(len(lam)) == 0, np.inf, lam + lo)
        p[0] = np.sqrt(max(radius ** 2 - p @ p, 0.0))
        return p
    # Newton on the secular equation 1/|p(s)| = 1/radius (Moré & Sorensen), kept inside the
    # bracket [lo, hi] with a bisection step whenever it would leave it
    hi = lo + np.linalg.norm(gq) / radius + 1e-12
    s = hi
    for _ in range(50):
        d = lam + s
        n = np.linalg.norm(gq / d)
        if abs(n - radius) <= 1e-6 * radius:
            break
        (lo, hi) = (s, hi) if n > radius else (lo, s)
        s_new = s + (n / radius - 1.0) * n * n / ((gq * gq / d ** 3).sum())
        s = s_new if lo < s_new < hi else 0.5 * (lo + hi)
    return -gq / (lam + s)


def _optimal(w, total_time, *, vmax=DEFAULT_VMAX, amax=DEFAULT_AMAX, initial=None, max_iter=200,
             starts=("tvp", "uniform"), start=None, end=None, info=None, gtol=1e-6, **_):
    """Trust-region Newton on z with t = T softmax(z), minimising log J with its exact gradient
    and exact Hessian (planner.hessian).

    Starts from `initial` alone when given (learned+refine uses it with a small max_iter),
    otherwise from each of `starts` ("tvp", "uniform"), keeping the best; at most `max_iter`
    iterations per start. J(t) is not convex: on densely collocated curves with very uneven
    segments (the handwriting sets) different starts can end in different local minima,
    hence several starts; the trust region keeps the steps sound where the Hessian is
    indefinite. (L-BFGS with the exact gradient needed 5-10x the iterations on those sets.)
    """
    m = w.shape[0] - 1
    if m == 1:
        return np.array([float(total_time)])
    obj = _SimplexObjective(w, total_time, start, end)
    if initial is not None:
        guesses = [_initial(w, total_time, initial, vmax, amax)]
    else:
        table = {"tvp": lambda: _tvp(w, total_time, vmax=vmax, amax=amax),
                 "uniform": lambda: np.full(m, total_time / m)}
        unknown = set(starts) - set(table)
        if unknown:
            raise ValueError(f"unknown start(s) {sorted(unknown)} for the optimal allocator; use 'tvp' and/or 'uniform'.")
        guesses = [table[name]() for name in starts]
    best, best_f, iterations = None, np.inf, 0
    for t0 in guesses:
        z0 = np.log(t0 / total_time)
        z0 -= z0.mean()
        z, nit = _trust_region_newton(obj, z0, max_iter, gtol)
        iterations += nit
        for candidate in (z, z0):  # the start too: never return worse than it
            f = obj(candidate)[0]
            if np.isfinite(f) and f < best_f:
                best, best_f = candidate, f
    if info is not None:
        info.update(iterations=iterations, evaluations=obj.evaluations, cost=float(np.exp(best_f)))
    return obj.durations(best)


def register_allocator(name: str, fn: Allocator, *, overwrite: bool = False) -> None:
    """Make `fn` available as planner.allocate(..., method=name)."""
    if not callable(fn):
        raise TypeError(f"allocator {name!r} must be callable as fn(waypoints, total_time, **options).")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"an allocator named {name!r} is already registered; pass overwrite=True to replace it.")
    _REGISTRY[name] = fn


def _load_plugins() -> None:
    """Register allocators advertised by installed packages (group "planner.allocators")."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    for ep in entry_points(group="planner.allocators"):
        if ep.name not in _REGISTRY:
            _REGISTRY[ep.name] = _LazyEntryPoint(ep)


class _LazyEntryPoint:
    """Imports the plugin on first use, so a broken plugin only breaks its own method."""

    def __init__(self, ep):
        self.ep = ep
        self.fn = None

    def __call__(self, *args, **kwargs):
        if self.fn is None:
            try:
                self.fn = self.ep.load()
            except Exception as exc:  # import errors of optional plugins become one clear message
                raise RuntimeError(f"allocator {self.ep.name!r} from {self.ep.value} could not be loaded "
                                   f"({type(exc).__name__}: {exc}); reinstall the package that provides it "
                                   "or choose another method.") from exc
        return self.fn(*args, **kwargs)


def available_allocators() -> list[str]:
    """Names accepted by planner.allocate(method=...)."""
    _load_plugins()
    return sorted(_REGISTRY)


def allocate(waypoints, total_time=None, method: str = "tvp", *, vmax: float = DEFAULT_VMAX,
             amax: float = DEFAULT_AMAX, **options) -> np.ndarray:
    """Segment durations for `waypoints` that sum to `total_time`.

    total_time None means TVP's total with (vmax, amax). Options are passed to the method
    (bgd/optimal: initial, max_iter, start, end, and info=dict() to receive iterations,
    evaluations and cost).
    """
    w = as_waypoints(waypoints)
    if total_time is None:
        total_time = float(tvp_durations(w, vmax, amax).sum())
    elif not (np.isfinite(total_time) and total_time > 0):
        raise ValueError(f"total_time {total_time!r} is not a positive number of seconds; pass one, or None for TVP's total.")
    fn = _REGISTRY.get(method)
    if fn is None:
        _load_plugins()
        fn = _REGISTRY.get(method)
    if fn is None:
        raise ValueError(f"unknown allocation method {method!r}; choose one of {', '.join(available_allocators())}.")
    t = np.asarray(fn(w, float(total_time), vmax=vmax, amax=amax, **options), dtype=float)
    if t.shape != (w.shape[0] - 1,) or not np.all(np.isfinite(t) & (t > 0)):
        raise RuntimeError(f"allocator {method!r} returned invalid durations (shape {t.shape}); "
                           "it must return one positive duration per segment.")
    return t * (total_time / t.sum())


for _name, _fn in (("tvp", _tvp), ("bgd", _bgd), ("optimal", _optimal)):
    register_allocator(_name, _fn)
