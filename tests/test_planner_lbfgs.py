"""planner.lbfgs against scipy's L-BFGS-B and closed-form optima."""
import numpy as np
import pytest
from scipy.optimize import Bounds, minimize, rosen, rosen_der

from planner import lbfgs
from planner.timeopt import _Objective, _split
from planner import LegLimits


def quadratic(n=12, seed=0, spread=1.0):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    A = M @ M.T + n * np.eye(n)
    A *= np.outer(spread, spread)   # badly scaled variables when spread varies
    b = rng.normal(size=n) * 5
    return A, b, lambda x: (0.5 * x @ A @ x - b @ x, A @ x - b)


def test_unbounded_quadratic_reaches_the_linear_solve():
    A, b, f = quadratic()
    x, fx, it, nfev = lbfgs.minimize(f, np.zeros(len(b)), max_iter=200, ftol=0.0, gtol=1e-10)
    assert np.allclose(x, np.linalg.solve(A, b), atol=1e-8)
    assert nfev >= it >= 1


def test_bounded_quadratic_matches_scipy_lbfgsb():
    A, b, f = quadratic(seed=3)
    lo, hi = np.full(len(b), -0.2), np.full(len(b), 0.3)
    lo[:4], hi[:4] = -np.inf, np.inf
    x, fx, *_ = lbfgs.minimize(f, np.zeros(len(b)), lo, hi, max_iter=500, ftol=0.0, gtol=1e-11)
    ref = minimize(f, np.zeros(len(b)), jac=True, method="L-BFGS-B", bounds=Bounds(lo, hi),
                   options=dict(maxiter=5000, ftol=1e-15, gtol=1e-12))
    assert (x >= lo).all() and (x <= hi).all()
    assert np.any(np.isclose(x, lo) | np.isclose(x, hi))      # some bounds are active
    assert np.allclose(x, ref.x, atol=1e-6) and fx == pytest.approx(ref.fun, rel=1e-10)


def test_rosenbrock_from_the_classical_start():
    x0 = np.array([-1.2, 1.0, -1.2, 1.0])
    x, fx, it, _ = lbfgs.minimize(lambda x: (rosen(x), rosen_der(x)), x0, max_iter=500, ftol=0.0, gtol=1e-9)
    assert np.allclose(x, 1.0, atol=1e-6) and fx < 1e-12


def test_per_block_scaling_helps_badly_scaled_blocks():
    n = 40
    spread = np.r_[np.full(20, 1.0), np.full(20, 30.0)]      # two blocks with 900x different curvature
    A, b, f = quadratic(n, seed=1, spread=spread)
    blocks = np.repeat([0, 1], 20)
    ref = np.linalg.solve(A, b)
    its = {}
    for name, blk in (("one", None), ("blocks", blocks)):
        x, fx, it, _ = lbfgs.minimize(f, np.zeros(n), max_iter=400, memory=5, ftol=0.0, gtol=1e-9, blocks=blk)
        assert np.allclose(x, ref, atol=1e-6)
        its[name] = it
    assert its["blocks"] < its["one"]


def test_callback_and_max_iter_stop_it():
    _, _, f = quadratic()
    seen = []
    _, _, it, _ = lbfgs.minimize(f, np.zeros(12), max_iter=50, ftol=0.0, gtol=0.0,
                                 callback=lambda fx: seen.append(fx) or len(seen) == 3)
    assert it == 3 and seen == sorted(seen, reverse=True)
    _, _, it, _ = lbfgs.minimize(f, np.zeros(12), max_iter=2, ftol=0.0, gtol=0.0)
    assert it == 2


def test_planner_objective_optimum_agrees_with_scipy():
    # the time-optimal objective of a 3-waypoint leg (log-times, a sphere point, corridor
    # offsets, bounded end jerks): both minimisers end at the same value
    w = np.array([[0.0, 0, -10], [40.0, 0, -10], [40.0, 30, -10]])
    lim = LegLimits()
    sl = _split(w, np.full(3, 2.0), np.zeros((3, 3)), lim)
    obj = _Objective(sl, lim, 2.0, 1000.0, 1e3, 1e4, 6, 0.1)
    n = obj.n_vars()
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    lo[:obj.m], hi[:obj.m] = -4.0, 4.0
    lo[-6:], hi[-6:] = -1.0, 1.0
    x0 = np.zeros(n)
    x, fx, *_ = lbfgs.minimize(obj, x0, lo, hi, max_iter=3000, ftol=1e-14, gtol=1e-10,
                               blocks=np.repeat(np.arange(4), [obj.m, 3 * len(sl.wp_idx), 3 * len(sl.in_idx), 6]))
    ref = minimize(obj, x0, jac=True, method="L-BFGS-B", bounds=Bounds(lo, hi),
                   options=dict(maxiter=3000, ftol=1e-14, gtol=1e-10))
    assert fx < 0.9 * obj(x0)[0]
    assert fx == pytest.approx(ref.fun, rel=1e-3)
