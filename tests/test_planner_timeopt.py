"""plan_leg: gradients vs finite differences, the optimiser vs an independent one, and the
returned plan checked on dense samples independently of the planner's own bounds."""
import re

import numpy as np
import pytest
from scipy.optimize import minimize

import planner
from planner import LegLimits, minsnap, plan_leg, stop_and_go_time
from planner.adjoint import chain, snap_cost_terms
from planner.penalties import PenaltySpec, penalty_terms
from planner import timeopt
from planner.timeopt import _Objective, _split

LIM = LegLimits()  # PX4 mission defaults


def survey(lines, length=60.0, spacing=25.0, alt=-20.0):
    pts = []
    for i in range(lines):
        xs = (0.0, length) if i % 2 == 0 else (length, 0.0)
        pts += [[xs[0], i * spacing, alt], [xs[1], i * spacing, alt]]
    return np.array(pts)


def dense(traj, rate=500.0):
    t = np.linspace(0.0, traj.total_time, int(traj.total_time * rate) + 2)
    return t, traj(t), traj(t, 1), traj(t, 2), traj(t, 3)


def seg_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def assert_within_limits(traj, lim=LIM, tol=1e-6):
    _, _, v, a, j = dense(traj)
    assert np.hypot(v[:, 0], v[:, 1]).max() <= lim.v_horizontal * (1 + tol)
    assert (-v[:, 2]).max() <= lim.v_up * (1 + tol) and v[:, 2].max() <= lim.v_down * (1 + tol)
    assert np.hypot(a[:, 0], a[:, 1]).max() <= lim.a_horizontal * (1 + tol)
    assert (-a[:, 2]).max() <= lim.a_up * (1 + tol) and a[:, 2].max() <= lim.a_down * (1 + tol)
    assert np.linalg.norm(j, axis=1).max() <= lim.jerk * (1 + tol)


def max_outside_deviation(traj, w, radius):
    """Largest distance to the drawn polyline (any segment) at dense samples outside every sphere."""
    _, p, *_ = dense(traj, 200.0)
    d = np.min([seg_distance(p, w[i], w[i + 1]) for i in range(len(w) - 1)], axis=0)
    outside = np.min(np.linalg.norm(p[:, None] - w[None], axis=2) - radius, axis=1) > 0
    return float(d[outside].max()) if outside.any() else 0.0


# ---------------------------------------------------------------- gradients


def test_adjoint_gradient_matches_finite_differences_with_moving_start():
    rng = np.random.default_rng(0)
    m = 6
    w, T = rng.normal(size=(m + 1, 3)) * 5, rng.uniform(0.5, 3, m)
    st, en = np.zeros((3, 3)), np.zeros((3, 3))
    st[0], st[1] = [1, 2, 0.5], [0.3, 0, 0]
    C = rng.normal(size=(m, 8, 3))

    def W(w, T, st=st, en=en):  # J + a linear function of the coefficients + an explicit T term
        a = minsnap.solve_coefficients(w, T, st, en)
        J, gJ, gT = snap_cost_terms(a, T)
        return J + (C * a).sum() + (T ** 2).sum(), a, gJ + C, gT + 2 * T

    _, a, ga, gT = W(w, T)
    dp, dT, dst, den = chain(a, T, ga, gT)
    h = 1e-6
    fdT = [(W(w, T + h * e)[0] - W(w, T - h * e)[0]) / (2 * h) for e in np.eye(m)]
    np.testing.assert_allclose(dT, fdT, rtol=1e-6, atol=1e-6 * np.abs(dT).max())
    fdp = np.zeros_like(w)
    for idx in np.ndindex(w.shape):
        e = np.zeros_like(w); e[idx] = h
        fdp[idx] = (W(w + e, T)[0] - W(w - e, T)[0]) / (2 * h)
    np.testing.assert_allclose(dp, fdp, rtol=1e-6, atol=1e-6 * np.abs(dp).max())
    for b, grad, name in ((st, dst, "st"), (en, den, "en")):  # boundary v, a, j
        fdb = np.zeros_like(b)
        for idx in np.ndindex(b.shape):
            e = np.zeros_like(b); e[idx] = h
            fdb[idx] = (W(w, T, **{name: b + e})[0] - W(w, T, **{name: b - e})[0]) / (2 * h)
        np.testing.assert_allclose(grad, fdb, rtol=1e-6, atol=1e-6 * np.abs(grad).max())


def test_adjoint_of_snap_cost_is_the_envelope_gradient():
    rng = np.random.default_rng(1)
    w, T = rng.normal(size=(5, 3)) * 4, rng.uniform(0.5, 2, 4)
    J, g = planner.cost_and_gradient(w, T)
    a = minsnap.solve_coefficients(w, T, np.zeros((3, 3)), np.zeros((3, 3)))
    J2, gJa, gJT = snap_cost_terms(a, T)
    assert J2 == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(chain(a, T, gJa, gJT)[1], g, rtol=1e-7)


def test_penalty_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    m = 4
    a, T = rng.normal(size=(m, 8, 3)) * 3, rng.uniform(0.5, 2, m)
    W = np.cumsum(rng.normal(size=(m + 1, 3)) * 3, 0)
    spec = PenaltySpec(1, 1, 1, 1, 1, 1, 1, W[:-1], W[1:], np.ones((m, 2)), 0.5, 10.0, 10.0, 8)
    P, ga, gT = penalty_terms(a, T, spec)
    assert P > 0
    h = 1e-6
    fa = np.zeros_like(a)
    for idx in np.ndindex(a.shape):
        e = np.zeros_like(a); e[idx] = h
        fa[idx] = (penalty_terms(a + e, T, spec)[0] - penalty_terms(a - e, T, spec)[0]) / (2 * h)
    fT = [(penalty_terms(a, T + h * e, spec)[0] - penalty_terms(a, T - h * e, spec)[0]) / (2 * h) for e in np.eye(m)]
    np.testing.assert_allclose(ga, fa, rtol=1e-5, atol=1e-7 * np.abs(ga).max())
    np.testing.assert_allclose(gT, fT, rtol=1e-5, atol=1e-7 * np.abs(gT).max())


def _objective(start=None):
    w = np.array([[0, 0, -10], [30, 0, -10], [30, 20, -14], [5, 25, -12.0]])
    st = np.zeros((3, 3)) if start is None else start
    sl = _split(w, np.full(4, 2.0), st, LIM)
    return _Objective(sl, LIM, 2.0, 1000.0, 1e3, 1e4, 6, 0.1)


@pytest.mark.parametrize("moving", [False, True])
def test_objective_gradient_in_all_variables_matches_finite_differences(moving):
    st = np.zeros((3, 3))
    if moving:
        st[0], st[1] = [3.0, 1.0, -0.5], [0.5, -0.5, 0.2]
    obj = _objective(st)
    rng = np.random.default_rng(3)
    x = rng.normal(size=obj.n_vars()) * 0.1  # times, sphere and corridor offsets, end jerks perturbed
    f, g = obj(x)
    h = 1e-5  # the objective is large here (penalties, T^-7): smaller steps are roundoff-bound
    fd = np.array([(obj(x + h * e)[0] - obj(x - h * e)[0]) / (2 * h) for e in np.eye(len(x))])
    assert np.max(np.abs(g - fd) / (np.abs(g) + 1e-3 * np.abs(g).max())) < 1e-3


def test_lbfgs_optimum_is_not_improved_by_an_independent_derivative_free_search():
    # Powell (no gradients) started at our optimum: the gradient that led there must be right
    # for it to find nothing better; BFGS (dense, another implementation) agrees on the value
    obj = _objective()
    x0 = np.zeros(obj.n_vars())
    ours = minimize(obj, x0, jac=True, method="L-BFGS-B", options=dict(maxiter=3000, ftol=1e-13, gtol=1e-11))
    assert ours.fun < 0.9 * obj(x0)[0]
    other = minimize(lambda x: obj(x)[0], ours.x, method="Powell", options=dict(maxfev=4000, xtol=1e-6, ftol=1e-12))
    assert other.fun >= ours.fun * (1 - 2e-4)
    bfgs = minimize(obj, x0, jac=True, method="BFGS", options=dict(maxiter=3000, gtol=1e-9))
    assert bfgs.fun == pytest.approx(ours.fun, rel=1e-2)


# ---------------------------------------------------------------- the returned plan


def test_survey_is_faster_than_stop_and_go_inside_corridor_and_limits():
    w = survey(4)
    traj = plan_leg(w)
    rep = traj.report
    assert isinstance(traj, planner.Trajectory)
    assert traj.total_time <= 0.95 * stop_and_go_time(w, LIM)
    assert rep.total_time == pytest.approx(traj.total_time)
    assert_within_limits(traj)
    assert max_outside_deviation(traj, w, 2.0) <= 2.0
    assert rep.corridor_bound <= 0 and rep.corridor_deviation <= 2.0 and rep.within_limits
    _, p, *_ = dense(traj, 200.0)  # every waypoint passed within its acceptance radius
    assert np.linalg.norm(p[:, None] - w[None], axis=2).min(axis=0).max() <= 2.0
    # the reported peaks are the polynomials' (dense samples come within 1 % from below)
    _, _, v, a, j = dense(traj, 2000.0)
    assert np.hypot(v[:, 0], v[:, 1]).max() == pytest.approx(rep.peaks["v_horizontal"], rel=1e-2)
    assert np.linalg.norm(j, axis=1).max() == pytest.approx(rep.peaks["jerk"], rel=1e-2)
    # it ends at rest on the last waypoint, starts at rest on the first
    np.testing.assert_allclose(traj(traj.total_time), w[-1], atol=1e-9)
    np.testing.assert_allclose(traj(0.0), w[0], atol=1e-9)
    assert np.abs(traj(traj.total_time, 1)).max() < 1e-8


def test_long_line_cruises_at_the_limit():
    w = np.array([[0, 0, -10], [357, 0, -10.0]])
    traj = plan_leg(w)
    sg = stop_and_go_time(w, LIM)
    assert traj.total_time <= 1.05 * sg  # the single-polynomial plan took 156 s here
    t = np.linspace(0.3, 0.7, 50) * traj.total_time
    assert np.hypot(*traj(t, 1)[:, :2].T).min() > 0.9 * LIM.v_horizontal


@pytest.mark.parametrize("angle_deg", [90.0, 150.0, 175.0])
def test_sharp_corner_is_slowed_for_not_cut_wide(angle_deg):
    th = np.radians(180.0 - angle_deg)  # turn angle
    w = np.array([[0, 0, -10], [40, 0, -10], [40 + 40 * np.cos(th), 40 * np.sin(th), -10]])
    traj = plan_leg(w, corridor=1.0, acceptance=1.0)
    assert max_outside_deviation(traj, w, 1.0) <= 1.0
    assert_within_limits(traj)
    # the trajectory passes the corner within its acceptance radius
    _, p, *_ = dense(traj)
    assert np.linalg.norm(p - w[1], axis=1).min() <= 1.0


def test_hold_is_passed_exactly_at_rest():
    w = np.array([[0, 0, -10], [30, 0, -10], [30, 30, -15], [0, 30, -10.0]])
    traj = plan_leg(w, stops=[False, True, False, False])
    hit = np.flatnonzero(np.linalg.norm(traj.waypoints - w[1], axis=1) < 1e-12)
    assert len(hit) == 1
    tb = traj.breaks[hit[0]]
    assert np.abs(traj(tb, 1)).max() < 1e-9 and np.abs(traj(tb, 2)).max() < 1e-9
    assert traj.report.sublegs == 2
    assert_within_limits(traj)


def test_moving_start_is_honoured():
    w = np.array([[0, 0, -10], [40, 10, -12], [60, 40, -12.0]])
    v0, a0 = np.array([3.0, -1.0, 0.5]), np.array([0.5, 0.8, -0.3])
    traj = plan_leg(w, start_velocity=v0, start_acceleration=a0)
    np.testing.assert_allclose(traj(0.0, 1), v0, atol=1e-9)
    np.testing.assert_allclose(traj(0.0, 2), a0, atol=1e-9)
    np.testing.assert_allclose(traj(traj.total_time), w[-1], atol=1e-9)
    assert_within_limits(traj)


def test_moving_start_against_the_first_segment_brakes_and_turns_inside_the_start_sphere():
    w = np.array([[0, 0, -10], [40, 0, -10], [40, 40, -10.0]])
    traj = plan_leg(w, start_velocity=[-4.0, 1.0, 0.0])
    np.testing.assert_allclose(traj(0.0, 1), [-4.0, 1.0, 0.0], atol=1e-9)
    assert_within_limits(traj)
    assert traj.report.corridor_bound <= 0.0


def test_start_state_that_must_overshoot_a_limit_is_refused():
    # 4.9 m/s and still accelerating at 2.5 m/s^2: with jerk 4 the speed passes 5 m/s first
    with pytest.raises(ValueError, match="cannot come to rest within the limits"):
        plan_leg([[0, 0, -10], [40, 0, -10]], start_velocity=[0, 4.9, 0], start_acceleration=[0, 2.5, 0])


def test_climb_and_descent_limits_are_separate():
    w = np.array([[0, 0, 0], [5, 0, -40], [10, 0, 0.0]])  # up 40 m, then down 40 m
    traj = plan_leg(w)
    _, _, v, *_ = dense(traj)
    assert (-v[:, 2]).max() == pytest.approx(LIM.v_up, rel=0.05)     # climb reaches its 3 m/s
    assert v[:, 2].max() <= LIM.v_down * (1 + 1e-6)                   # descent stays at 1.5 m/s
    assert v[:, 2].max() > 0.9 * LIM.v_down


# ---------------------------------------------------------------- stop-and-go reference


def test_stop_and_go_matches_the_s_curve_formula():
    d, v, a, j = 100.0, 5.0, 3.0, 4.0
    t_acc = v / a + a / j
    expect = 2 * t_acc + (d - v * t_acc) / v
    assert stop_and_go_time([[0, 0, 0], [d, 0, 0]], LIM) == pytest.approx(expect)
    # pure climb and pure descent use their own speeds: long enough to cruise
    up = stop_and_go_time([[0, 0, 0], [0, 0, -60]], LIM)
    down = stop_and_go_time([[0, 0, 0], [0, 0, 60]], LIM)
    assert down > up > 60 / LIM.v_up
    assert down > 60 / LIM.v_down
    # short segment: never reaches cruise; time grows with distance, stops add up
    short = stop_and_go_time([[0, 0, 0], [2, 0, 0]], LIM)
    assert short < stop_and_go_time([[0, 0, 0], [3, 0, 0]], LIM)
    assert stop_and_go_time([[0, 0, 0], [2, 0, 0], [4, 0, 0]], LIM) == pytest.approx(2 * short)


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, match", [
    (dict(waypoints=[[0, 0, 0]]), "at least 2"),
    (dict(waypoints=[[0, 0], [1, 1]]), r"\(N, 3\)"),
    (dict(waypoints=[[0, 0, 0], [0, 0, 0], [1, 0, 0]]), "same point"),
    (dict(waypoints=[[0, 0, 0], [np.nan, 0, 0]]), "NaN"),
    (dict(corridor=0.0), "corridor"),
    (dict(corridor=-1.0), "corridor"),
    (dict(acceptance=[1, 2, 3]), "one value per waypoint"),
    (dict(acceptance=-1.0), "acceptance"),
    (dict(stops=[True]), "stops"),
    (dict(start_velocity=[1, 2]), "start_velocity"),
    (dict(start_velocity=[9, 0, 0]), "exceeds its limit"),
    (dict(start_velocity=[0, 0, 2.0]), "descent speed"),
    (dict(limits={"v_horizontal": 5}), "LegLimits"),
    (dict(rho=0.0), "rho"),
    (dict(max_iter=-1), "max_iter"),
    (dict(conv_tol=-1.0), "conv_tol"),
    (dict(start=[1.0]), "LegStart"),
    (dict(start=planner.LegStart([1.0, 2.0])), "segment_times must be 1"),
    (dict(start=planner.LegStart([1.0], corner_cuts=[[0, 0, 0]])), "corner_cuts must be"),
    (dict(segment_times=[1.0], start=planner.LegStart([1.0])), "not both"),
    (dict(samples_per_piece=1), "samples_per_piece"),
])
def test_bad_input_gets_one_clear_sentence(kwargs, match):
    args = dict(waypoints=[[0, 0, 0], [10, 0, 0]])
    args.update(kwargs)
    with pytest.raises(ValueError, match=match) as exc:
        plan_leg(args.pop("waypoints"), **args)
    msg = str(exc.value)
    assert msg.endswith(".") and not re.search(r"\.\s+[A-Z]", msg)  # one sentence


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="LegLimits.jerk"):
        LegLimits(jerk=0.0)
    with pytest.raises(ValueError, match="LegLimits"):
        stop_and_go_time([[0, 0, 0], [1, 0, 0]], dict(v_horizontal=5))


# ---------------------------------------------------------------- independent checks of the pieces


def test_penalty_value_matches_an_independent_quadrature_on_the_trajectory():
    # the same integrand written directly on the scipy PPoly, trapezoid on the same instants
    rng = np.random.default_rng(4)
    w = np.cumsum(rng.normal(size=(5, 3)) * [10, 10, 3], 0)
    T = rng.uniform(1.0, 3.0, 4)
    traj = planner.min_snap(w, T)
    lim = LegLimits(v_horizontal=2.0, v_up=0.5, v_down=0.4, a_horizontal=1.0, a_up=0.6, a_down=0.5, jerk=0.8)
    radii = np.full((4, 2), 1.5)
    spec = PenaltySpec(lim.v_horizontal, lim.v_up, lim.v_down, lim.a_horizontal, lim.a_up, lim.a_down, lim.jerk,
                       w[:-1] + [0, 3, 0], w[1:] + [0, 3, 0], radii, 1.0, 7.0, 11.0, 6)  # shifted: corridor active
    P, _, _ = penalty_terms(traj.coefficients, T, spec)
    expect = 0.0
    for i in range(4):
        t = traj.breaks[i] + np.linspace(0, T[i], 7)
        t[-1] = min(t[-1], traj.breaks[-1])
        p, v, a, j = (traj(t, k) for k in range(4))
        cub = lambda g: np.maximum(g, 0) ** 3  # noqa: E731
        phi = 7.0 * (cub((v[:, :2] ** 2).sum(1) / 4.0 - 1) + cub(v[:, 2] / 0.4 - 1) + cub(-v[:, 2] / 0.5 - 1)
                     + cub((a[:, :2] ** 2).sum(1) / 1.0 - 1) + cub(a[:, 2] / 0.5 - 1) + cub(-a[:, 2] / 0.6 - 1)
                     + cub((j ** 2).sum(1) / 0.64 - 1))
        A, B = w[i] + [0, 3, 0], w[i + 1] + [0, 3, 0]
        caps = seg_distance(p, A, B) - 1.0
        balls = np.minimum(np.linalg.norm(p - A, axis=1), np.linalg.norm(p - B, axis=1)) - 1.5
        phi = phi + 11.0 * cub(np.minimum(caps, balls) / 1.0)
        wq = np.full(7, 1 / 6); wq[[0, -1]] = 1 / 12
        expect += T[i] * (wq * phi).sum()
    assert P == pytest.approx(expect, rel=1e-9)


def test_corridor_bound_is_above_the_dense_sampled_violation():
    # the old single-polynomial plan swings out of a survey's corridor: the bound must see it
    from planner.verify import corridor_check, limit_peaks, speed_bound
    w = survey(3)
    traj = planner.min_snap(w, planner.allocate(w, None, "tvp"))
    n = len(w) - 1
    s = np.arange(n)
    cand = np.stack([s, np.maximum(s - 1, 0), np.minimum(s + 1, n - 1)], 1)
    sets = (w[cand], w[cand + 1], np.stack([w[s], w[s + 1]], 1), np.full((n, 2), 2.0))
    bound, dev = corridor_check(traj, sets, 2.0, vmax=speed_bound(limit_peaks(traj)))
    t, p, *_ = dense(traj, 1000.0)
    piece = np.clip(np.searchsorted(traj.breaks, t, side="right") - 1, 0, n - 1)
    g = np.full(len(t), np.inf)
    for q in range(3):
        A, B = w[cand[piece, q]], w[cand[piece, q] + 1]
        ab = B - A
        tt = np.clip(((p - A) * ab).sum(1) / (ab * ab).sum(1), 0, 1)
        g = np.minimum(g, np.linalg.norm(p - A - tt[:, None] * ab, axis=1) - 2.0)
    for c in (w[s[piece]], w[s[piece] + 1]):
        g = np.minimum(g, np.linalg.norm(p - c, axis=1) - 2.0)
    assert g.max() > 1.0                      # it does leave the corridor
    assert bound >= g.max() and bound <= g.max() + 0.1
    assert dev >= g.max() + 2.0 - 1e-9


def test_exact_peaks_match_dense_samples():
    from planner.verify import limit_peaks
    w = np.array([[0, 0, 0], [20, 5, -15], [35, -5, 4], [50, 0, -2.0]])
    traj = planner.min_snap(w, [6.0, 7.0, 5.0])
    pk = limit_peaks(traj)
    _, _, v, a, j = dense(traj, 5000.0)
    assert pk["v_horizontal"] == pytest.approx(np.hypot(v[:, 0], v[:, 1]).max(), rel=1e-5)
    assert pk["v_up"] == pytest.approx((-v[:, 2]).max(), rel=1e-5)
    assert pk["v_down"] == pytest.approx(v[:, 2].max(), rel=1e-5)
    assert pk["a_horizontal"] == pytest.approx(np.hypot(a[:, 0], a[:, 1]).max(), rel=1e-5)
    assert pk["a_up"] == pytest.approx((-a[:, 2]).max(), rel=1e-5)
    assert pk["a_down"] == pytest.approx(a[:, 2].max(), rel=1e-5)
    assert pk["jerk"] == pytest.approx(np.linalg.norm(j, axis=1).max(), rel=1e-5)


def test_report_maps_pieces_to_drawn_segments():
    w = survey(2)
    traj = plan_leg(w, stops=[False, True, False, False])
    seg = traj.report.piece_segment
    assert len(seg) == len(traj.durations) and seg[0] == 0 and seg[-1] == len(w) - 2
    assert np.all(np.diff(seg) >= 0)


def test_a_warm_start_is_taken_and_checked():
    """segment_times sets the optimiser's start (one value per drawn segment); the plan is still
    verified, and a wrong-shaped or non-positive warm start is refused in one sentence."""
    w = np.array([[0.0, 0, -10], [40, 0, -10], [40, 30, -12], [0, 30, -10]])
    cold = planner.plan_leg(w, max_iter=3)
    warm = planner.plan_leg(w, max_iter=3, segment_times=[30.0, 30.0, 30.0])
    assert warm.report.within_limits and cold.report.within_limits
    assert warm.report.total_time != pytest.approx(cold.report.total_time, rel=1e-6)  # the start mattered
    with pytest.raises(ValueError, match="segment_times must be 3 positive"):
        planner.plan_leg(w, segment_times=[1.0, 2.0])
    with pytest.raises(ValueError, match="segment_times must be 3 positive"):
        planner.plan_leg(w, segment_times=[1.0, -2.0, 1.0])


# ---------------------------------------------------------------- fast paths (issue 13: scale)


def _random_problem(m, seed, moving=True):
    from planner.penalties import PenaltySpec as Spec
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(size=(m + 1, 3)) * 4, 0)
    T = rng.uniform(0.4, 2.5, m)
    st, en = np.zeros((3, 3)), np.zeros((3, 3))
    if moving:
        st[0], st[1], st[2] = [2, -1, 0.5], [0.3, 0.2, -0.1], [0.1, 0, 0.2]
        en[2] = [0.2, -0.1, 0.05]
    # tight limits and a narrow corridor: every penalty term is active somewhere
    spec = Spec(1.0, 0.5, 0.4, 0.8, 0.6, 0.5, 0.7, p[:-1] + 0.3, p[1:] - 0.2, np.full((m, 2), 0.5), 0.3, 10.0, 20.0, 6)
    return p, T, st, en, spec


@pytest.mark.parametrize("m", [1, 2, 5, 40])
def test_fused_objective_equals_the_public_building_blocks(m):
    from planner.fasteval import Evaluator
    p, T, st, en, spec = _random_problem(m, 10 + m)
    a = minsnap.solve_coefficients(p, T, st, en)
    J, gJa, gJT = snap_cost_terms(a, T)
    P, gPa, gPT = penalty_terms(a, T, spec)
    assert P > 0
    ref = (100.0 * T.sum() + J + P,) + chain(a, T, gJa + gPa, gJT + gPT + 100.0)
    for compiled in (False, True):
        ev = Evaluator(m, spec, 100.0, compiled=compiled)
        got = ev.gradient(p, T, st, en)
        assert got[0] == pytest.approx(ref[0], rel=1e-9)
        for g, r in zip(got[1:], ref[1:]):
            np.testing.assert_allclose(g, r, rtol=1e-7, atol=1e-9 * np.abs(r).max())
    A = Evaluator(m, spec, 100.0, compiled=False)(p, T, st, en)[5]
    np.testing.assert_allclose(A.reshape(8, 3, m).transpose(2, 0, 1), a, rtol=1e-8, atol=1e-10 * np.abs(a).max())


def test_compiled_objective_is_used_when_numba_is_installed():
    pytest.importorskip("numba")
    from planner.fasteval import Evaluator
    p, T, st, en, spec = _random_problem(6, 3)
    assert Evaluator(6, spec, 1.0).compiled


def test_objective_gradient_matches_finite_differences_on_the_numpy_path():
    obj = _objective()
    obj.fast.compiled = False
    rng = np.random.default_rng(4)
    x = rng.normal(size=obj.n_vars()) * 0.1
    f, g = obj(x)
    h = 1e-5
    fd = np.array([(obj(x + h * e)[0] - obj(x - h * e)[0]) / (2 * h) for e in np.eye(len(x))])
    assert np.max(np.abs(g - fd) / (np.abs(g) + 1e-3 * np.abs(g).max())) < 1e-3


def test_warm_start_sphere_coordinates_invert_the_sphere_map():
    from planner.timeopt import _sphere_map
    from planner.warmstart import sphere_coordinates
    rng = np.random.default_rng(5)
    f = rng.normal(size=(20, 3))
    f *= (rng.uniform(0, 0.95, 20) / np.linalg.norm(f, axis=1))[:, None]
    f[0] = 0.0
    np.testing.assert_allclose(_sphere_map(sphere_coordinates(f))[0], f, atol=1e-12)


def test_warm_start_begins_faster_than_stop_and_go_and_within_the_sampled_limits():
    from planner.penalties import piece_factors
    w = survey(4)
    sl = _split(w, np.full(len(w), 2.0), np.zeros((3, 3)), LIM)
    assert sl.T0.sum() < stop_and_go_time(w, LIM)
    q = sl.Q0.copy()
    q[sl.wp_idx] = _Objective(sl, LIM, 2.0, 1000.0, 1e3, 1e4, 6, 0.1).unpack(
        np.r_[np.zeros(len(sl.T0)), sl.xi0.ravel(), np.zeros(3 * len(sl.in_idx) + 6)])[1][sl.wp_idx]
    a = minsnap.solve_coefficients(q, sl.T0, np.zeros((3, 3)), np.zeros((3, 3)))
    assert piece_factors(a, sl.T0, LIM).max() <= 1.0 + 1e-9


def test_compiled_corridor_check_equals_the_numpy_sampling():
    pytest.importorskip("numba")
    from planner.timeopt import _piece_sets
    from planner.verify import corridor_check
    w = survey(3)
    traj = plan_leg(w, limits=LIM, max_iter=10)
    sl = _split(w, np.full(len(w), 2.0), np.zeros((3, 3)), LIM)
    sets = _piece_sets(sl)
    for corridor in (0.3, 2.0):  # one that the plan leaves, one that it keeps
        a = corridor_check(traj, sets, corridor, compiled=True)
        b = corridor_check(traj, sets, corridor, compiled=False)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_pruned_exact_peaks_equal_the_roots_on_every_piece():
    from planner.verify import limit_peaks
    rng = np.random.default_rng(6)
    w = np.cumsum(rng.normal(size=(40, 3)) * [20, 20, 4], 0)
    moving = planner.min_snap(w[:9], rng.uniform(1, 5, 8), start={"velocity": [4.0, -2.0, 1.0],
                                                                  "acceleration": [1.0, 0.5, -2.0]})
    for traj in (planner.min_snap(w, rng.uniform(2, 9, 39)), plan_leg(w[:12], limits=LIM, max_iter=15), moving,
                 planner.min_snap(w[:2], [3.0])):
        a, b = limit_peaks(traj), limit_peaks(traj, prune=False)   # (compiled when numba is installed)
        for k in b:
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("moving", [False, True])
def test_compiled_packing_equals_the_numpy_objective(moving):
    pytest.importorskip("numba")
    st = np.zeros((3, 3))
    if moving:
        st[0], st[1] = [3.0, 1.0, -0.5], [0.5, -0.5, 0.2]
    obj = _objective(st)
    x = np.random.default_rng(7).normal(size=obj.n_vars()) * 0.1
    f1, g1 = obj(x)
    obj.fast.compiled = False
    f0, g0 = obj(x)
    assert f1 == pytest.approx(f0, rel=1e-9)
    np.testing.assert_allclose(g1, g0, rtol=1e-7, atol=1e-9 * np.abs(g0).max())


# ---------------------------------------------------------------------------------------------
# a complete start (issue 16): used as given, the convergence stop, the start providers


def _zigzag(n=9, seed=3):
    rng = np.random.default_rng(seed)
    w = np.cumsum(np.c_[rng.uniform(15, 40, n), rng.choice([-1, 1], n) * rng.uniform(10, 30, n), np.zeros(n)], axis=0)
    return w - [0, 0, 20]


def _converged_start(w, traj):
    rep = traj.report
    end = np.cumsum(np.bincount(rep.piece_segment))
    cuts = np.zeros((len(w), 3))
    cuts[1:-1] = (traj.waypoints[end[:-1]] - w[1:-1]) / 2.0
    return planner.LegStart(np.bincount(rep.piece_segment, weights=traj.durations), cuts, traj.durations,
                            traj.waypoints, source="converged")


def test_a_converged_start_is_used_as_given_not_rescaled():
    """Starting from a converged plan's pieces, k = 0 (no iterations) flies that plan: within
    0.5 % of its time (a global stretch to the drawn-corner polynomial's limits would cost 5-20 %)."""
    w = _zigzag()
    ref = plan_leg(w, max_iter=150, conv_tol=0)
    k0 = plan_leg(w, max_iter=0, start=_converged_start(w, ref))
    assert k0.report.iterations == 0 and k0.report.start == "converged"
    assert k0.report.within_limits and k0.report.corridor_bound <= 0.0
    assert abs(k0.report.total_time / ref.report.total_time - 1) < 0.005
    # the hand-made start at k = 0 is verified the same way, and is further away
    cold0 = plan_leg(w, max_iter=0)
    assert cold0.report.within_limits and cold0.report.total_time > k0.report.total_time


def test_pieces_given_match_plan_legs_split():
    from planner.timeopt import leg_pieces
    w = _zigzag(6)
    lp = leg_pieces(w, 2.0)
    tr = plan_leg(w, max_iter=5)
    assert len(lp["time"]) == len(tr.durations) and np.array_equal(lp["segment"], tr.report.piece_segment)
    assert np.all(lp["time"] > 0) and np.allclose(lp["frac"][np.r_[np.diff(lp["segment"]) != 0, True]], 1.0)


def test_convergence_stop_ends_early_close_to_the_capped_result():
    w = _zigzag(7, seed=5)
    full = plan_leg(w, max_iter=100, conv_tol=0)
    early = plan_leg(w, max_iter=100, conv_tol=1e-3)
    assert early.report.iterations < full.report.iterations
    assert early.report.within_limits and early.report.corridor_bound <= 0
    assert early.report.total_time >= full.report.total_time * (1 - 0.01)
    assert early.report.total_time <= full.report.total_time * 1.03


def test_segment_level_start_and_corner_cuts_are_used():
    """Times plus corner cuts (no pieces): the waypoints start cut, and the plan stays verified."""
    w = _zigzag(6, seed=8)
    ref = plan_leg(w, max_iter=150, conv_tol=0)
    st = _converged_start(w, ref)
    given = planner.LegStart(st.segment_times, st.corner_cuts, source="cuts")
    tr = plan_leg(w, max_iter=0, start=given)
    end = np.cumsum(np.bincount(tr.report.piece_segment))
    moved = np.linalg.norm(tr.waypoints[end[:-1]] - w[1:-1], axis=1)
    assert tr.report.start == "cuts" and moved.max() > 0.5   # the corners start cut, not on the drawn points
    assert tr.report.within_limits and tr.report.corridor_bound <= 0.0


def test_a_missing_start_provider_falls_back_to_the_hand_made_start_and_says_so():
    w = _zigzag(5)
    tr = plan_leg(w, max_iter=5, start="no-such-model")
    assert tr.report.start.startswith("hand-made (no-such-model start unavailable")
    assert tr.report.within_limits and "hand-made" in str(tr.report)
    cold = plan_leg(w, max_iter=5)
    assert np.isclose(tr.report.total_time, cold.report.total_time)


def test_a_registered_start_provider_is_called_with_the_leg():
    seen = []

    def provider(waypoints, limits, corridor, acceptance):
        seen.append((len(waypoints), corridor, np.asarray(acceptance).shape))
        return planner.LegStart(np.full(len(waypoints) - 1, 20.0), source="fixture")

    planner.register_start("fixture", provider)
    w = _zigzag(5)
    tr = plan_leg(w, max_iter=3, start="fixture", corridor=1.5)
    assert seen == [(5, 1.5, (5,))] and tr.report.start == "fixture"
    assert tr.report.within_limits


def test_corner_frames_are_orthonormal_and_point_inside_the_turn():
    w = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [20, 10, -5], [30, 10, -10.0]])
    F = planner.corner_frames(w)
    for f in F:
        np.testing.assert_allclose(f @ f.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(f[2], np.cross(f[1], f[0]), atol=1e-12)
    np.testing.assert_allclose(F[1, 0], -np.array([1, -1, 0]) / np.sqrt(2), atol=1e-12)  # towards the inside
    # the straight-through waypoint 3 gets a horizontal bisector, perpendicular to the travel
    assert abs(F[3, 0, 2]) < 1e-12 and abs(F[3, 0] @ (w[4] - w[3])) < 1e-9


def test_scurve_time_closed_form_matches_a_bisection_on_the_peak_speed():
    """The no-cruise S-curve's peak speed in closed form against an independent bisection of
    u * t_acc(u) = d (the form scurve_time used before)."""
    from planner.stopandgo import _accel_phase, scurve_time
    rng = np.random.default_rng(2)
    d = np.exp(rng.uniform(-3, 6, 5000))
    v, a, j = rng.uniform(0.5, 10, d.size), rng.uniform(0.3, 5, d.size), rng.uniform(0.5, 10, d.size)
    ta, da = _accel_phase(v, a, j)
    lo, hi = np.zeros_like(v), v.copy()
    for _ in range(80):
        mid = (lo + hi) / 2
        big = mid * _accel_phase(mid, a, j)[0] > d
        hi, lo = np.where(big, mid, hi), np.where(big, lo, mid)
    ref = np.where(2 * da <= d, 2 * ta + (d - 2 * da) / v, 2 * _accel_phase(hi, a, j)[0])
    np.testing.assert_allclose(scurve_time(d, v, a, j), ref, rtol=1e-12)


def test_corner_speeds_equal_the_sequential_forward_and_backward_passes():
    # warmstart.corner_profile's running-minimum form against the passes written out
    from planner import warmstart
    from planner.stopandgo import _accel_phase, line_limits
    rng = np.random.default_rng(11)
    for n, v0 in ((2, 0.0), (3, 2.0), (25, 0.0), (200, 4.0)):
        W = np.cumsum(rng.normal(size=(n, 3)) * [25, 25, 3], 0)
        vc, v, a_r, L, _ = warmstart.corner_profile(W, np.full(n, 1.8), v0, LIM)
        d = np.diff(W, axis=0)
        vl, al, jl = line_limits(d, LIM)
        assert np.allclose(a_r, vl / _accel_phase(vl, al, jl)[0])
        # the caps before the passes: corner arcs (recomputed from the same formula's inputs)
        e = d / np.linalg.norm(d, axis=1)[:, None]
        ref = np.zeros(n)
        if n > 2:
            half = np.arccos(np.clip((e[:-1] * e[1:]).sum(1), -1, 1)) / 2
            c = np.cos(half)
            with np.errstate(divide="ignore", invalid="ignore"):
                R = np.where(c < 1 - 1e-12, warmstart.DEPTH * 1.8 / (1 / np.maximum(c, 1e-9) - 1), np.inf)
            ref[1:-1] = np.minimum(np.minimum(vl[:-1], vl[1:]), np.sqrt(warmstart.K_CORNER * LIM.a_horizontal * R))
        ref[0] = min(v0, vl[0])
        for i in range(1, n):
            ref[i] = min(ref[i], np.sqrt(ref[i - 1] ** 2 + 2 * a_r[i - 1] * L[i - 1]))
        for i in range(n - 2, -1, -1):
            ref[i] = min(ref[i], np.sqrt(ref[i + 1] ** 2 + 2 * a_r[i] * L[i]))
        np.testing.assert_allclose(vc, ref, rtol=1e-9, atol=1e-9)


def test_compiled_coefficients_equal_the_hermite_banded_solve():
    pytest.importorskip("numba")
    from planner.fasteval import coefficients
    rng = np.random.default_rng(12)
    for m in (1, 2, 7, 300):
        p = rng.normal(size=(m + 1, 3)) * 10
        T = rng.uniform(0.3, 4.0, m)
        st, en = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        ref = minsnap.solve_coefficients(p, T, st, en)     # planner.minsnap: a general band solve (dgbsv)
        np.testing.assert_allclose(coefficients(p, T, st, en), ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())


def test_local_fit_keeps_the_points_meets_every_limit_and_beats_one_factor():
    """The repair after the optimiser: pieces over a limit stretched on their own, then one
    factor; the result passes the same points, meets every limit on dense samples (not the
    planner's own peak code) and is no slower than the one-factor repair of the same plan."""
    from planner import timeopt
    w = survey(3)
    sl = _split(w, np.full(len(w), 2.0), np.zeros((3, 3)), LIM)
    T = sl.T0.copy()
    T[[3, 9, 15]] *= 0.6                                   # three pieces far over the limits
    traj = timeopt._trajectory(sl.Q0, T, np.zeros((3, 3)))
    sets = timeopt._piece_sets(sl)
    fixed, peaks, bound, dev = timeopt._fit_and_check(traj, LIM, sets, 10.0)
    one, _ = timeopt._fit_limits(traj, LIM)
    np.testing.assert_allclose(fixed.waypoints, traj.waypoints)
    assert_within_limits(fixed)
    assert fixed.total_time <= one.total_time * (1 + 1e-12)
    assert fixed.total_time < 0.99 * one.total_time        # here the local stretch pays clearly
    assert peaks["jerk"] <= LIM.jerk * (1 + 1e-9) and bound <= 0.0


@pytest.mark.parametrize("seed", [0, 1, 3, 4])
def test_a_moving_starts_time_fit_lands_on_the_binding_limit_found_by_brentq(seed):
    """_fit_limits from a moving start (v, a kept, times scaled): the total it settles on is the
    smallest feasible one to within its 0.5 % band, against scipy's brentq on the densely
    sampled worst limit ratio (not the planner's own peak code), in a handful of solves."""
    from scipy.optimize import brentq

    from planner import timeopt
    rng = np.random.default_rng(seed)
    w = np.cumsum(np.r_[[[0.0, 0.0, -10.0]], rng.uniform(-15, 15, (6, 3)) * [1, 1, 0.1]], axis=0)
    st = np.zeros((3, 3))
    st[0], st[1] = [2.0, -1.0, 0.2], [0.4, 0.3, 0.0]
    T = np.linalg.norm(np.diff(w, axis=0), axis=1) / 4.0     # too fast: a stretch is needed
    traj = timeopt._trajectory(w, T, st)

    def worst(total):   # the dense-sampled max over the limits of peak / limit, minus 1
        s = st.copy()
        s[2] *= total ** -3.0
        _, _, v, a, j = dense(timeopt._trajectory(w, T * total, s))
        return max(np.hypot(v[:, 0], v[:, 1]).max() / LIM.v_horizontal, (-v[:, 2]).max() / LIM.v_up,
                   v[:, 2].max() / LIM.v_down, np.hypot(a[:, 0], a[:, 1]).max() / LIM.a_horizontal,
                   (-a[:, 2]).max() / LIM.a_up, a[:, 2].max() / LIM.a_down,
                   np.linalg.norm(j, axis=1).max() / LIM.jerk) - 1.0

    root = brentq(worst, 1.0, 4.0, xtol=1e-6)
    solves = []
    real = timeopt.limit_peaks
    try:
        timeopt.limit_peaks = lambda tr: solves.append(1) or real(tr)
        fit, _ = timeopt._fit_limits(traj, LIM)
    finally:
        timeopt.limit_peaks = real
    np.testing.assert_allclose(fit(0.0, 1), st[0], atol=1e-9)     # the vehicle's state kept
    np.testing.assert_allclose(fit(0.0, 2), st[1], atol=1e-9)
    ratio = fit.total_time / (T.sum() * root)
    assert 1.0 - 1e-3 <= ratio <= 1.0 / 0.995 + 1e-3, ratio
    assert_within_limits(fit)
    assert len(solves) <= 10, len(solves)


def test_the_default_stop_is_chosen_by_the_start():
    from planner.timeopt import CONV_TOL, CONV_TOL_GIVEN, leg_pieces
    w = survey(3)
    lp = leg_pieces(w, 2.0, LIM)
    st = planner.LegStart(np.bincount(lp["segment"], weights=lp["time"]), source="segment times")
    assert CONV_TOL_GIVEN != CONV_TOL
    for start, tol in ((None, CONV_TOL), (st, CONV_TOL_GIVEN)):
        a, b = plan_leg(w, start=start), plan_leg(w, start=start, conv_tol=tol)
        assert a.report.iterations == b.report.iterations and a.total_time == b.total_time
    other = plan_leg(w, start=st, conv_tol=CONV_TOL)
    assert other.report.iterations != plan_leg(w, start=st).report.iterations


def test_compiled_piece_factors_equal_the_numpy_samples():
    pytest.importorskip("numba")
    from planner.fasteval import piece_factors
    from planner.penalties import piece_factors as numpy_factors
    rng = np.random.default_rng(13)
    w = np.cumsum(rng.normal(size=(30, 3)) * [15, 15, 3], 0)
    traj = planner.min_snap(w, rng.uniform(2.0, 20.0, 29))
    for K in (6, 24):
        a = piece_factors(traj.coefficients, traj.durations, LIM, K)
        b = numpy_factors(traj.coefficients, traj.durations, LIM, K)
        np.testing.assert_allclose(a, b, rtol=1e-10)
        assert (b > 1).any() and (b < 1).any()     # both sides of the limits are exercised


def test_a_provider_plans_each_rest_to_rest_sub_leg_of_a_leg_with_holds():
    """With holds the provider is asked for every sub-leg on its own (a leg from rest to rest, all
    its pieces), not for the whole polyline as if it flew through the hold."""
    from planner import warmstart as ws
    w = survey(3)
    stops = np.zeros(len(w), bool)
    stops[3] = True
    seen = []

    def provider(wp, limits, corridor, acceptance):
        seen.append(np.array(wp))
        lp = leg_pieces_of(wp, acceptance, limits)
        Q = np.vstack([wp[:1], wp[lp["segment"]] + lp["frac"][:, None] * (wp[lp["segment"] + 1] - wp[lp["segment"]])])
        return ws.LegStart(np.bincount(lp["segment"], weights=lp["time"]), None, lp["time"], Q, source="recording")

    from planner.timeopt import leg_pieces as leg_pieces_of
    ws.register_start("recording", provider)
    try:
        tr = plan_leg(w, stops=stops, start="recording")
    finally:
        ws._STARTS.pop("recording", None)
    assert len(seen) == 2
    np.testing.assert_allclose(seen[0], w[:4])
    np.testing.assert_allclose(seen[1], w[3:])
    rep = tr.report
    assert rep.start == "recording" and rep.sublegs == 2 and rep.within_limits and rep.corridor_bound <= 0.0
    assert not any("not accepted" in x for x in rep.repairs)


def test_compiled_branch_and_bound_finds_the_polynomials_maximum():
    pytest.importorskip("numba")
    from planner import _nbverify
    from planner.verify import _bernstein
    rng = np.random.default_rng(14)
    for deg in (3, 8, 12):
        c = rng.normal(size=(25, deg + 1))                     # ascending monomials on [0, 1]
        ref = -np.inf
        for row in c:                                          # numpy's roots of the derivative, and the ends
            r = np.roots(np.polynomial.polynomial.polyder(row)[::-1])
            r = r[np.isclose(r.imag, 0, atol=1e-9)].real
            s = np.r_[0.0, 1.0, r[(r >= 0) & (r <= 1)]]
            ref = max(ref, np.polynomial.polynomial.polyval(s, row).max())
        got = _nbverify._max_bernstein(np.ascontiguousarray(c @ _bernstein(deg).T), -np.inf, 1e-13, 60)
        assert got == pytest.approx(ref, rel=1e-11)


def test_arducopter_defaults_on_a_tight_corridor_beat_stopping_at_every_waypoint():
    """ArduCopter's WPNAV defaults (10 m/s, 2.5 m/s^2, 1 m/s^3) take 6.5 s to reach cruise speed;
    with pieces of 2 d_acc (65 m) the plan of this SITL mission, on the companion's corridor
    (0.5 m) and half spheres (1 m), was 1.27-1.39x stop-and-go. Pieces of at most PIECE_SECONDS
    at line speed let each segment speed up, cruise and slow down."""
    w = np.array([[0.0, 0.0, -20.0], [79.9, 0.0, -25.0], [79.9, 99.8, -25.0], [0.0, 119.8, -30.0],
                  [-59.9, 40.0, -20.0], [-26.6, -29.9, -25.0]])
    ap = LegLimits(v_horizontal=10.0, v_up=2.5, v_down=1.5, a_horizontal=2.5, a_up=1.0, a_down=1.0, jerk=1.0)
    tr = plan_leg(w, limits=ap, corridor=0.5, acceptance=1.0, rho=30.0)
    rep = tr.report
    assert rep.within_limits and rep.corridor_bound <= 0.0, rep
    assert rep.ratio < 0.95, rep
    from planner.timeopt import PIECE_SECONDS
    drawn = np.linalg.norm(np.diff(w, axis=0), axis=1)     # each segment cut into pieces of <= 25 m
    assert rep.pieces >= np.ceil(drawn / (PIECE_SECONDS * ap.v_horizontal)).sum(), rep.pieces


def test_from_a_moving_start_the_learned_start_never_flies_slower_than_the_hand_made_one():
    """The learned model knows rest starts only: from 8.9 m/s mid-leg at ArduCopter's limits its
    plan alone braked to rest and ran back along the line (46 s where the hand-made start's took
    35, as a mid-flight upload on SITL did). From a moving start both are planned, the faster flies."""
    w = np.array([[30.0, 0.0, -25.0], [79.9, 0.0, -25.0], [79.9, 99.8, -25.0], [0.0, 119.8, -30.0]])
    ap = LegLimits(v_horizontal=10.0, v_up=2.5, v_down=1.5, a_horizontal=2.5, a_up=1.0, a_down=1.0, jerk=1.0)
    kw = dict(limits=ap, corridor=0.77, acceptance=1.0, rho=30.0, start_velocity=[8.9, 0.0, 0.0])
    learned, hand = plan_leg(w, start="learned", **kw), plan_leg(w, **kw)
    assert learned.report.within_limits and learned.report.corridor_bound <= 0.0
    assert learned.total_time <= hand.total_time * 1.001, (learned.total_time, hand.total_time, learned.report.start)
    # along the first line the vehicle keeps going forward until it is near the corner
    t = np.linspace(0.0, learned.total_time, 2000)
    p, v = np.asarray(learned(t)), np.asarray(learned(t, 1))
    before_corner = p[:, 0] < 79.9 - 5.0
    first = np.flatnonzero(~before_corner)[0]
    assert v[:first, 0].min() > 0.5, v[:first, 0].min()


def test_a_moving_start_at_the_speed_limit_still_accelerating_is_planned():
    """Cruising at ArduCopter's 10 m/s and still speeding up a little: no zero-jerk brake keeps the
    limits, which plan_leg used to size the start's room, and it raised (SITL: 9.985 m/s, +0.09 along and 0.16 m/s^2 across: an upload refused)."""
    w = np.array([[30.0, 0.0, -25.0], [79.9, 0.0, -25.0], [79.9, 99.8, -25.0], [0.0, 119.8, -30.0]])
    ap = LegLimits(v_horizontal=10.0, v_up=2.5, v_down=1.5, a_horizontal=2.5, a_up=1.0, a_down=1.0, jerk=1.0)
    with pytest.raises(ValueError):
        timeopt._brake(w[0], np.array([[9.985, 0.0, 0.0], [0.09, -0.16, 0.0], [0.0, 0.0, 0.0]]), ap)
    tr = plan_leg(w, limits=ap, corridor=0.8, acceptance=1.0, rho=30.0, start_velocity=[9.985, 0.0, 0.0],
                  start_acceleration=[0.09, -0.16, 0.0], start="learned")
    assert tr.report.corridor_bound <= 0.0 and tr.report.total_time < 60.0, tr.report
