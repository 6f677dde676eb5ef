"""min_snap against an independent dense KKT route, optimality conditions, invariances, gradient."""
from math import factorial

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import planner
from planner import cost_and_gradient, min_snap


def dense_kkt(w, T, start=None, end=None):
    """Independent route: raw monomial coefficients in t - t_i, minimise sum c^T Q(T_i) c with
    positions at waypoints, boundary derivatives and continuity only up to the 3rd derivative
    imposed (the C^4..C^6 conditions must come out of the optimisation). Returns (cost, c)."""
    m, D = len(T), w.shape[1]
    start = np.zeros((3, D)) if start is None else np.asarray(start, float)
    end = np.zeros((3, D)) if end is None else np.asarray(end, float)

    def drow(k, t):  # row giving the k-th derivative at local time t
        r = np.zeros(8)
        for j in range(k, 8):
            r[j] = factorial(j) / factorial(j - k) * t ** (j - k)
        return r

    def qmat(Ti):
        Q = np.zeros((8, 8))
        for j in range(4, 8):
            for k in range(4, 8):
                Q[j, k] = (factorial(j) / factorial(j - 4)) * (factorial(k) / factorial(k - 4)) * Ti ** (j + k - 7) / (j + k - 7)
        return Q

    n = 8 * m
    H = np.zeros((n, n))
    for i in range(m):
        H[8 * i:8 * i + 8, 8 * i:8 * i + 8] = 2 * qmat(T[i])
    rows, rhs = [], []
    for k in range(4):
        r = np.zeros(n); r[:8] = drow(k, 0.0); rows.append(r); rhs.append(w[0] if k == 0 else start[k - 1])
        r = np.zeros(n); r[-8:] = drow(k, T[-1]); rows.append(r); rhs.append(w[-1] if k == 0 else end[k - 1])
    for i in range(1, m):
        r = np.zeros(n); r[8 * (i - 1):8 * i] = drow(0, T[i - 1]); rows.append(r); rhs.append(w[i])
        r = np.zeros(n); r[8 * i:8 * i + 8] = drow(0, 0.0); rows.append(r); rhs.append(w[i])
        for k in range(1, 4):
            r = np.zeros(n); r[8 * (i - 1):8 * i] = drow(k, T[i - 1]); r[8 * i:8 * i + 8] = -drow(k, 0.0)
            rows.append(r); rhs.append(np.zeros(D))
    A = np.array(rows); b = np.array(rhs)
    K = np.block([[H, A.T], [A, np.zeros((len(A), len(A)))]])
    sol = np.linalg.solve(K, np.vstack([np.zeros((n, D)), b]))
    c = sol[:n]
    cost = sum(float(c[8 * i:8 * i + 8, d] @ qmat(T[i]) @ c[8 * i:8 * i + 8, d]) for i in range(m) for d in range(D))
    return cost, c


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("n", [2, 3, 6, 12])
def test_cost_matches_dense_kkt(dim, n):
    rng = np.random.default_rng(100 * dim + n)
    for _ in range(5):
        w = rng.normal(size=(n, dim)) * 3
        T = rng.uniform(0.5, 2.5, n - 1)
        start = rng.normal(size=(3, dim)) * 0.3
        end = rng.normal(size=(3, dim)) * 0.3
        ref, c = dense_kkt(w, T, start, end)
        tr = min_snap(w, T, start=start, end=end)
        assert tr.cost == pytest.approx(ref, rel=1e-8)
        # the trajectories themselves agree, not just the costs
        t = np.linspace(0, tr.total_time, 97)
        seg = np.clip(np.searchsorted(tr.breaks, t, side="right") - 1, 0, n - 2)
        tau = t - tr.breaks[seg]
        ref_pos = np.stack([sum(c[8 * seg + j, d] * tau ** j for j in range(8)) for d in range(dim)], axis=1)
        np.testing.assert_allclose(tr(t), ref_pos, atol=1e-7 * max(1, np.abs(w).max()))


def test_c6_at_interior_waypoints_and_boundaries():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(9, 3)) * 5
    T = rng.uniform(0.3, 3, 8)
    start = {"velocity": [1, -2, 0.5], "acceleration": [0.1, 0, -0.3], "jerk": [0, 0.2, 0]}
    tr = min_snap(w, T, start=start)
    knots = tr.breaks[1:-1]
    np.testing.assert_allclose(tr(tr.breaks), w, atol=1e-9)
    for k in range(1, 7):
        scale = max(1.0, np.abs(tr.ppoly.derivative(k).c).max())
        left = _eval_piece(tr, k, knots, side=-1)
        right = _eval_piece(tr, k, knots, side=+1)
        np.testing.assert_allclose(left, right, atol=1e-7 * scale)
    # the 7th derivative jumps in general: the test above would catch an over-smooth solution
    assert np.abs(_eval_piece(tr, 7, knots, -1) - _eval_piece(tr, 7, knots, +1)).max() > 1e-3
    np.testing.assert_allclose(tr(0.0, 1), start["velocity"], atol=1e-9)
    np.testing.assert_allclose(tr(0.0, 2), start["acceleration"], atol=1e-9)
    np.testing.assert_allclose(tr(0.0, 3), start["jerk"], atol=1e-8)
    for k in (1, 2, 3):
        np.testing.assert_allclose(tr(tr.total_time, k), 0.0, atol=1e-8)


def _eval_piece(tr, k, knots, side):
    """k-th derivative at the knots taken from the piece on the left (-1) or the right (+1)."""
    pp = tr.ppoly.derivative(k)
    out = []
    for x in knots:
        i = int(np.searchsorted(tr.breaks, x)) - (1 if side < 0 else 0)
        dt = x - tr.breaks[i]
        out.append(sum(pp.c[p, i] * dt ** (pp.c.shape[0] - 1 - p) for p in range(pp.c.shape[0])))
    return np.array(out)


def test_time_scaling_law_and_rigid_invariance():
    rng = np.random.default_rng(4)
    w = rng.normal(size=(10, 3)) * 4
    T = rng.uniform(0.5, 2, 9)
    J = min_snap(w, T).cost
    for a in (0.3, 1.7, 10.0):
        assert min_snap(w, a * T).cost == pytest.approx(a ** -7 * J, rel=1e-9)
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    assert min_snap(w @ R.T + [5, -3, 100], T).cost == pytest.approx(J, rel=1e-9)
    assert min_snap(3 * w, T).cost == pytest.approx(9 * J, rel=1e-9)


def test_gradient_matches_central_differences():
    rng = np.random.default_rng(5)
    for dim in (1, 2, 3):
        w = rng.normal(size=(8, dim)) * 3
        T = rng.uniform(0.5, 2.0, 7)
        J, g = cost_and_gradient(w, T)
        h = 1e-6
        fd = np.array([(cost_and_gradient(w, T + h * e)[0] - cost_and_gradient(w, T - h * e)[0]) / (2 * h)
                       for e in np.eye(7)])
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * np.abs(g).max())
        assert (T @ g) == pytest.approx(-7 * J, rel=1e-9)  # Euler's relation for J(aT) = a^-7 J


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_hessian_matches_central_differences_of_the_exact_gradient(dim):
    rng = np.random.default_rng(11 + dim)
    for m, moving in [(1, False), (2, False), (7, False), (7, True), (25, False)]:
        w = rng.normal(size=(m + 1, dim)) * 4
        T = rng.uniform(0.3, 3.0, m)
        ends = dict(start=rng.normal(size=(3, dim)), end=rng.normal(size=(3, dim))) if moving else {}
        H = planner.cost_hessian(w, T, **ends)
        fd = np.empty((m, m))
        for j in range(m):
            h = 1e-4 * T[j]  # truncation ~1e-8 relative; smaller steps drown in the solve's rounding
            e = np.zeros(m); e[j] = h
            fd[:, j] = (cost_and_gradient(w, T + e, **ends)[1] - cost_and_gradient(w, T - e, **ends)[1]) / (2 * h)
        assert np.abs(H - fd).max() <= 1e-6 * np.abs(fd).max()
        np.testing.assert_allclose(H, H.T, rtol=1e-9, atol=1e-12 * np.abs(H).max())
        if not moving:  # dJ/dT is homogeneous of degree -8: Euler's relation H T = -8 g
            np.testing.assert_allclose(H @ T, -8 * cost_and_gradient(w, T)[1], rtol=1e-7,
                                       atol=1e-9 * np.abs(H @ T).max())


def test_hessian_matches_second_differences_of_the_dense_kkt_cost():
    # an independent route: the dense monomial KKT's cost, differenced twice
    rng = np.random.default_rng(3)
    w = rng.normal(size=(5, 2)) * 3
    T = rng.uniform(0.6, 1.8, 4)
    J = lambda t: dense_kkt(w, t)[0]
    h = 1e-3
    fd = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            ei, ej = np.eye(4)[i] * h, np.eye(4)[j] * h
            fd[i, j] = (J(T + ei + ej) - J(T + ei - ej) - J(T - ei + ej) + J(T - ei - ej)) / (4 * h * h)
    np.testing.assert_allclose(planner.cost_hessian(w, T), fd, rtol=2e-4, atol=1e-5 * np.abs(fd).max())


def test_single_segment_and_long_chain():
    tr = min_snap([[0.0], [1.0]], [2.0])
    # rest-to-rest degree-7 minimum-snap over one segment has cost 100800 d^2 / T^7 (1D)
    assert tr.cost == pytest.approx(100800 / 2 ** 7, rel=1e-9)
    rng = np.random.default_rng(6)
    w = np.cumsum(rng.normal(size=(10_000, 3)), axis=0)
    T = rng.uniform(0.5, 1.5, 9_999)
    tr = min_snap(w, T)
    np.testing.assert_allclose(tr(tr.breaks), w, atol=1e-6)
    assert np.isfinite(tr.cost)


def test_exact_peaks_against_dense_sampling():
    rng = np.random.default_rng(7)
    w = rng.normal(size=(7, 3)) * 4
    tr = min_snap(w, rng.uniform(0.5, 2, 6))
    t = np.linspace(0, tr.total_time, 200_001)
    for k, peak in ((1, tr.max_speed), (2, tr.max_acceleration), (3, tr.max_jerk)):
        dense = np.linalg.norm(tr(t, k), axis=1).max()
        assert dense <= peak * (1 + 1e-9)
        assert peak == pytest.approx(dense, rel=1e-6)


def test_sample_rate_and_end_point():
    tr = min_snap([[0, 0], [1, 2], [3, 1]], [1.0, 1.3])
    s = tr.sample(50)
    assert s.t[0] == 0 and s.t[-1] == pytest.approx(2.3)
    assert np.allclose(np.diff(s.t)[:-1], 0.02)
    np.testing.assert_allclose(s.position[-1], [3, 1], atol=1e-9)
    assert s.velocity.shape == s.acceleration.shape == s.position.shape


@pytest.mark.parametrize("bad, match", [
    (([[0, 0]], [1.0]), "at least 2"),
    (([[0, np.nan], [1, 1]], [1.0]), "NaN or infinite"),
    (([[0, 0], [1, 1]], [0.0]), "positive finite"),
    (([[0, 0], [1, 1]], [np.inf]), "positive finite"),
    (([[0, 0], [1, 1], [2, 2]], [1.0]), "one duration per segment"),
    ((np.zeros((3, 4)), [1.0, 1.0]), "D = 1, 2 or 3"),
    (([[0, 0], [0, 0], [1, 1]], [1.0, 1.0]), "same point"),
    (("abc", [1.0]), "could not be read"),
])
def test_bad_input_is_one_clear_sentence(bad, match):
    with pytest.raises(ValueError, match=match) as info:
        min_snap(*bad)
    msg = str(info.value)
    assert msg.count(". ") == 0 and msg.endswith(".")


def test_merge_repeated_removes_zero_length_segments():
    w, idx = planner.merge_repeated([[0, 0], [0, 0], [1, 1], [1, 1], [2, 0]])
    assert idx.tolist() == [0, 2, 4]
    min_snap(w, [1, 1])


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 12), st.integers(1, 3), st.integers(0, 2**32 - 1),
       st.sampled_from(["normal", "short", "reversal"]))
def test_property_interpolates_and_matches_kkt(n, dim, seed, kind):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n, dim)) * 5
    if kind == "short" and n > 2:  # one very short segment among normal ones
        w[1] = w[0] + 1e-3 * rng.normal(size=dim)
    if kind == "reversal" and n > 2:  # 180 degree turns: go and come straight back
        w[2::2] = w[0]
        w[1::2] = w[0] + 3.0
    T = rng.uniform(0.2, 3.0, n - 1)
    tr = min_snap(w, T)
    np.testing.assert_allclose(tr(tr.breaks), w, atol=1e-7 * max(1, np.abs(w).max()))
    ref, _ = dense_kkt(w, T)
    assert tr.cost == pytest.approx(ref, rel=1e-6)


def test_batched_solve_equals_single_solves():
    from planner import minsnap
    rng = np.random.default_rng(8)
    w = rng.normal(size=(9, 3))
    T = rng.uniform(0.2, 3, (5, 8))
    s, e = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    batch = minsnap.solve_coefficients_batch(w, T, s, e)
    for b in range(5):
        np.testing.assert_allclose(batch[b], minsnap.solve_coefficients(w, T[b], s, e), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(minsnap.cost_from_coefficients(batch, T),
                               [min_snap(w, T[b], start=s, end=e).cost for b in range(5)], rtol=1e-12)
