"""Allocators, feasibility scaling and the OSQP-constrained variant."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import planner
from planner import (
    AxisLimit,
    InfeasibleProblem,
    allocate,
    corridor_distance,
    cost_and_gradient,
    min_snap,
    scale_to_limits,
    tvp_durations,
)


def _cost(w, t):
    return cost_and_gradient(w, t)[0]


def _problems(seed, count, n=12, dim=3):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield np.cumsum(rng.normal(size=(n, dim)) * rng.uniform(0.5, 20), axis=0)


def test_tvp_formula_both_regimes():
    # d = 1 < v^2/a = 10 -> 2 sqrt(d/a); d = 100 -> d/v + v/a
    t = tvp_durations(np.array([[0.0], [1.0], [101.0]]), vmax=5, amax=2.5)
    np.testing.assert_allclose(t, [2 * np.sqrt(1 / 2.5), 100 / 5 + 5 / 2.5])
    assert allocate([[0.0], [1.0], [101.0]]).sum() == pytest.approx(t.sum())


def test_allocations_sum_to_total_and_are_ordered():
    for w in _problems(10, 8):
        T = 37.5
        t_tvp = allocate(w, T, method="tvp")
        t_bgd = allocate(w, T, method="bgd")
        t_opt = allocate(w, T, method="optimal")
        for t in (t_tvp, t_bgd, t_opt):
            assert t.sum() == pytest.approx(T, rel=1e-12) and np.all(t > 0)
        J_tvp, J_bgd, J_opt = _cost(w, t_tvp), _cost(w, t_bgd), _cost(w, t_opt)
        assert J_bgd <= J_tvp
        assert J_opt <= J_bgd * (1 + 1e-9)


def test_optimal_is_stationary_on_the_simplex():
    w = next(_problems(11, 1))
    t = allocate(w, 20.0, method="optimal")
    _, g = cost_and_gradient(w, t)
    projected = g - g.mean()
    assert np.abs(projected).max() <= 1e-4 * np.abs(g).max()


def test_optimal_is_a_local_minimum_second_order():
    # the projected Hessian on the simplex (tangent space sum dt = 0) is positive semidefinite there
    w = next(_problems(13, 1))
    t = allocate(w, 20.0, method="optimal")
    m = len(t)
    P = np.eye(m) - 1.0 / m
    ev = np.linalg.eigvalsh(P @ planner.cost_hessian(w, t) @ P)
    assert ev.min() >= -1e-8 * ev.max()


@pytest.mark.parametrize("moving", [False, True])
def test_newton_objective_hessian_matches_differences_of_its_gradient(moving):
    from planner.allocation import _SimplexObjective
    rng = np.random.default_rng(4)
    w = np.cumsum(rng.normal(size=(9, 3)) * 5, axis=0)
    obj = _SimplexObjective(w, 20.0, {"velocity": [1.0, 0.5, 0.0]} if moving else None, None)
    z = rng.normal(size=8) * 0.5
    h = 1e-5
    fd = np.array([(obj.jac(z + h * e) - obj.jac(z - h * e)) / (2 * h) for e in np.eye(8)]).T
    assert np.abs(obj.hess(z) - fd).max() <= 1e-6 * np.abs(fd).max()
    gfd = np.array([(obj.fun(z + h * e) - obj.fun(z - h * e)) / (2 * h) for e in np.eye(8)])
    assert np.abs(obj.jac(z) - gfd).max() <= 1e-7


def test_fractions_do_not_depend_on_total_time_or_pose():
    rng = np.random.default_rng(12)
    w = next(_problems(12, 1))
    f1 = allocate(w, 10.0, method="optimal") / 10.0
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    f2 = allocate(2.5 * w @ R.T + 7, 55.0, method="optimal") / 55.0
    np.testing.assert_allclose(f1, f2, atol=1e-4)


def test_bgd_reports_iterations_and_learned_plugin_error_is_clear():
    w = next(_problems(13, 1))
    info = {}
    allocate(w, 10.0, method="bgd", info=info)
    assert 1 <= info["iterations"] <= 200 and info["evaluations"] >= info["iterations"]
    with pytest.raises(ValueError, match="unknown allocation method 'nope'; choose one of .*bgd.*optimal.*tvp"):
        allocate(w, 10.0, method="nope")


def test_register_allocator_from_outside():
    def equal(w, total_time, **_):
        return np.full(len(w) - 1, total_time / (len(w) - 1))
    planner.register_allocator("test-equal", equal, overwrite=True)
    assert "test-equal" in planner.available_allocators()
    np.testing.assert_allclose(allocate([[0, 0], [1, 0], [5, 0]], 4.0, method="test-equal"), [2, 2])
    with pytest.raises(ValueError, match="already registered"):
        planner.register_allocator("test-equal", equal)


@settings(max_examples=25, deadline=None)
@given(st.integers(3, 10), st.integers(0, 2**32 - 1), st.booleans())
def test_property_bgd_never_worse_than_tvp_and_optimal_never_worse_than_bgd(n, seed, degenerate):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n, 3)) * 5
    if degenerate:
        w[1] = w[0] + 1e-3  # a very short segment
        w[2:n:2] = w[0] + [4.0, 0, 0]  # back-and-forth: 180 degree turns
    w, _ = planner.merge_repeated(w)
    if len(w) < 2:
        return
    t_tvp = allocate(w, method="tvp")
    T = t_tvp.sum()
    J_tvp = _cost(w, t_tvp)
    J_bgd = _cost(w, allocate(w, T, method="bgd"))
    J_opt = _cost(w, allocate(w, T, method="optimal"))
    assert J_bgd <= J_tvp * (1 + 1e-12)
    assert J_opt <= J_bgd * (1 + 1e-9)


def _dense_peaks(tr, n=100_001):
    t = np.linspace(0, tr.total_time, n)
    return [np.linalg.norm(tr(t, k), axis=1).max() for k in (1, 2, 3)]


@pytest.mark.parametrize("limits", [dict(vmax=2.0, amax=10.0), dict(vmax=50.0, amax=1.0),
                                    dict(vmax=50.0, amax=50.0, jmax=0.5)])
def test_scale_to_limits_holds_and_is_tight(limits):
    w = next(_problems(20, 1, n=8))
    tr = min_snap(w, allocate(w, 30.0, method="optimal"))
    out = scale_to_limits(tr, **limits)
    v, a, j = _dense_peaks(out)
    used = [v / limits["vmax"], a / limits["amax"], j / limits["jmax"] if "jmax" in limits else 0]
    assert max(used) <= 1 + 1e-6
    assert max(used) >= 0.99  # at least one limit active
    # the path is the same, only slower or faster
    np.testing.assert_allclose(out(out.breaks), tr(tr.breaks), atol=1e-9)
    eta = out.total_time / tr.total_time
    assert out.max_speed == pytest.approx(tr.max_speed / eta, rel=1e-9)
    assert out.max_acceleration == pytest.approx(tr.max_acceleration / eta ** 2, rel=1e-9)


def test_scale_to_limits_per_axis_vertical():
    # NED: a long descent (+z) limited to 1.5 m/s, climb to 3 m/s, horizontal to 10 m/s
    w = np.array([[0, 0, -20.0], [5, 0, -3.0], [10, 0, -25.0]])
    tr = min_snap(w, allocate(w, 5.0, method="optimal"))
    out = scale_to_limits(tr, vmax=10.0, axes=(0, 1), axis_limits=[AxisLimit(2, v_pos=1.5, v_neg=3.0)])
    t = np.linspace(0, out.total_time, 100_001)
    vz = out(t, 1)[:, 2]
    assert vz.max() <= 1.5 * (1 + 1e-9) and -vz.min() <= 3.0 * (1 + 1e-9)
    assert max(vz.max() / 1.5, -vz.min() / 3.0) >= 0.99
    assert np.linalg.norm(out(t, 1)[:, :2], axis=1).max() <= 10.0


def test_scale_to_limits_with_moving_start_keeps_the_start_state():
    w = next(_problems(21, 1, n=6))
    tr = min_snap(w, allocate(w, 20.0, method="optimal"), start={"velocity": [1.0, 0.5, 0.0]})
    out = scale_to_limits(tr, vmax=2.0, amax=3.0)
    np.testing.assert_allclose(out(0.0, 1), [1.0, 0.5, 0.0], atol=1e-9)
    v, a, _ = _dense_peaks(out)
    assert max(v / 2.0, a / 3.0) <= 1 + 1e-6 and max(v / 2.0, a / 3.0) >= 0.99


def test_scale_to_limits_needs_a_limit():
    tr = min_snap([[0, 0], [1, 1]], [1.0])
    with pytest.raises(ValueError, match="no limits"):
        scale_to_limits(tr)
    with pytest.raises(ValueError, match="positive finite"):
        scale_to_limits(tr, vmax=-1)


def test_corridor_inactive_equals_unconstrained():
    w = next(_problems(30, 1, n=7))
    T = allocate(w, method="optimal")
    free = min_snap(w, T)
    qp = min_snap(w, T, corridor=1e6)
    assert qp.cost == pytest.approx(free.cost, rel=1e-7)
    t = np.linspace(0, free.total_time, 500)
    np.testing.assert_allclose(qp(t), free(t), atol=1e-5 * np.abs(w).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_corridor_holds_on_samples_and_costs_more(dim):
    w = next(_problems(31, 1, n=7, dim=dim))
    T = allocate(w, method="optimal")
    free = min_snap(w, T)
    r = 0.25 * corridor_distance(free).max()
    qp = min_snap(w, T, corridor=r)
    assert corridor_distance(qp).max() <= r * (1 + 1e-4)
    assert qp.cost > free.cost
    np.testing.assert_allclose(qp(qp.breaks), w, atol=1e-6)


def test_velocity_bound_and_infeasible_report():
    w = next(_problems(32, 1, n=6))
    T = allocate(w, method="optimal")
    free = min_snap(w, T)
    peak = max(max(abs(x) for x in free.axis_extremes(1, d)) for d in range(3))
    qp = min_snap(w, T, vmax=0.9 * peak, samples=32)
    s = (np.arange(32) + 0.5) / 32
    t = np.concatenate([b + s * d for b, d in zip(qp.breaks[:-1], qp.durations)])
    assert np.abs(qp(t, 1)).max() <= 0.9 * peak * (1 + 1e-4)
    with pytest.raises(InfeasibleProblem, match="infeasible.*lengthen the durations"):
        min_snap(w, T * 0.05, vmax=0.5)
