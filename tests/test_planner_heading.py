"""planner.heading: the yaw profile is C^2, turns the shortest way, keeps the yaw limits, and
continues a handed-over heading state; derivatives checked by finite differences and the
turns' shape against scipy's quintic Hermite interpolation (an independent route)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import BPoly

from planner.heading import YawLimits, plan_heading, turn_share_time, turn_time, wrap_pi

# CPU-bound: one xdist worker runs the "cpu_bound" group (the root conftest.py)
pytestmark = pytest.mark.xdist_group("cpu_bound")

LIM = YawLimits(math.radians(60.0), math.radians(20.0))   # PX4 MPC_YAWRAUTO_MAX / _ACC defaults


def _fd_check(prof, t):
    h = 1e-4
    for nu in (0, 1):
        fd = (prof(t + h, nu) - prof(t - h, nu)) / (2 * h)
        assert np.allclose(fd, prof(t, nu + 1), atol=2e-5 * (1 + np.abs(fd).max())), nu


def test_single_turn_matches_scipy_quintic_hermite_and_keeps_the_limits():
    d = math.radians(90.0)
    prof = plan_heading([0.0, 3.0], [0.0, d], LIM, start_yaw=0.0)
    T = turn_time(d, LIM)
    # an independent quintic: value, rate, acceleration given at both ends (scipy BPoly)
    ref = BPoly.from_derivatives([3.0, 3.0 + T], [[0.0, 0.0, 0.0], [d, 0.0, 0.0]])
    t = np.linspace(3.0, 3.0 + T, 101)
    assert np.allclose(prof(t), ref(t), atol=1e-9)
    assert np.allclose(prof(t, 1), ref(t, 1), atol=1e-9)
    rate, acc = prof.peaks()
    assert rate <= LIM.rate * (1 + 1e-6) and acc <= LIM.acc * (1 + 1e-6)
    assert max(rate / LIM.rate, acc / LIM.acc) > 0.99      # the turn is as short as the limits allow
    assert prof(2.9) == pytest.approx(0.0) and prof(3.0 + T + 0.1) == pytest.approx(d)


def test_turns_the_shortest_way_across_north():
    prof = plan_heading([0.0, 1.0], [math.radians(170.0), math.radians(-170.0)], LIM,
                        start_yaw=math.radians(170.0))
    assert prof(prof.end_time + 1) - prof(0.0) == pytest.approx(math.radians(20.0))
    assert float(wrap_pi(prof(prof.end_time + 1))) == pytest.approx(math.radians(-170.0))


def test_overlapping_turns_are_lengthened_until_their_sum_keeps_the_limits():
    # survey turn: east -> north -> west with only 2 s between the two 90 deg switches
    goals = [math.radians(90.0), 0.0, math.radians(-90.0)]
    prof = plan_heading([0.0, 10.0, 12.0], goals, LIM, start_yaw=goals[0])
    rate, acc = prof.peaks()
    assert rate <= LIM.rate * (1 + 1e-5) and acc <= LIM.acc * (1 + 1e-5)
    # the same on a dense grid of the whole profile (peaks() samples only the overlapping group)
    td = np.arange(0.0, prof.end_time + 1.0, 1e-3)
    assert np.abs(prof(td, 1)).max() <= LIM.rate * (1 + 1e-4) and np.abs(prof(td, 2)).max() <= LIM.acc * (1 + 1e-3)
    assert max(np.abs(prof(td, 1)).max() / LIM.rate, np.abs(prof(td, 2)).max() / LIM.acc) > 0.9   # not overdone
    assert prof(prof.end_time + 1) == pytest.approx(math.radians(-90.0))
    _fd_check(prof, np.linspace(1e-3, prof.end_time + 1.0, 777))
    # C^2: no jump in rate or acceleration anywhere (finite differences on a fine grid)
    t = np.arange(0.0, prof.end_time + 1.0, 1e-3)
    assert np.abs(np.diff(prof(t, 1))).max() < LIM.acc * 1e-3 * 1.01
    assert np.abs(np.diff(prof(t, 2))).max() < 0.01


def test_a_moving_start_is_continued_not_stepped():
    r0, a0 = math.radians(50.0), math.radians(-10.0)
    prof = plan_heading([0.0], [math.radians(-30.0)], LIM, start_yaw=0.4, start_rate=r0, start_acc=a0)
    y, r, a = prof.state(0.0)
    assert (y, r, a) == pytest.approx((0.4, r0, a0))
    assert float(wrap_pi(prof(prof.end_time + 1))) == pytest.approx(math.radians(-30.0))
    rate, acc = prof.peaks()
    assert rate <= LIM.rate * (1 + 1e-6) and acc <= LIM.acc * (1 + 1e-6)
    _fd_check(prof, np.linspace(1e-3, prof.end_time, 301))


def test_bad_input_is_refused_with_a_sentence():
    with pytest.raises(ValueError, match="finite"):
        plan_heading([0.0, math.nan], [0.0, 1.0], LIM, start_yaw=0.0)
    with pytest.raises(ValueError, match="decrease"):
        plan_heading([2.0, 1.0], [0.0, 1.0], LIM, start_yaw=0.0)
    with pytest.raises(ValueError, match="positive"):
        YawLimits(0.0, 1.0)


@pytest.mark.slow(30)
def test_a_long_survey_of_isolated_and_overlapping_turns_keeps_the_limits_everywhere():
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.5, 12.0, 400))
    goals = rng.uniform(-math.pi, math.pi, 400)
    prof = plan_heading(np.r_[0.0, times], np.r_[0.0, goals], LIM, start_yaw=1.0, start_rate=0.3)
    td = np.arange(0.0, prof.end_time + 1.0, 5e-3)
    assert np.abs(prof(td, 1)).max() <= LIM.rate * (1 + 1e-3)
    assert np.abs(prof(td, 2)).max() <= LIM.acc * (1 + 1e-2)
    rate, acc = prof.peaks()
    assert rate == pytest.approx(np.abs(prof(td, 1)).max(), rel=1e-2)
    assert float(wrap_pi(prof(prof.end_time + 1) - goals[-1])) == pytest.approx(0.0, abs=1e-9)


def test_the_one_instant_path_gives_the_same_sum_as_the_vectorised_one():
    rng = np.random.default_rng(5)
    times = np.cumsum(rng.uniform(0.2, 6.0, 300))
    prof = plan_heading(np.r_[0.0, times], np.r_[0.0, rng.uniform(-math.pi, math.pi, 300)], LIM,
                        start_yaw=0.2, start_rate=0.1)
    for t in np.r_[0.0, rng.uniform(0.0, prof.end_time + 2.0, 400), prof.end_time + 5.0]:
        for nu in (0, 1, 2):
            assert prof(float(t), nu) == pytest.approx(float(prof(np.array([t]), nu)[0]), abs=1e-9)


def test_turn_share_time_inverts_the_turn_shape():
    """u where a turn has done a given share of its angle, against scipy's brentq on the
    quintic BPoly (an independent route); the shape's symmetry s(1 - u) = 1 - s(u) holds."""
    from scipy.optimize import brentq
    ref = BPoly.from_derivatives([0.0, 1.0], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    for share in (0.0, 0.02, 0.0556, 0.3, 0.5, 0.9, 1.0):
        u = turn_share_time(share)
        want = 0.0 if share == 0 else 1.0 if share == 1 else brentq(lambda x: ref(x) - share, 0.0, 1.0, xtol=1e-14)
        assert u == pytest.approx(want, abs=1e-9)
        assert turn_share_time(1.0 - share) == pytest.approx(1.0 - u, abs=1e-9)
    assert turn_share_time(-1.0) == 0.0 and turn_share_time(2.0) == 1.0


def test_rounding_sized_goal_changes_are_no_turn_but_still_add_up():
    """A collinear leg's bearing differs from the last by rounding (4e-6 rad): no turn of its own,
    so the real turn it overlaps keeps its minimum duration; many small changes add up."""
    big = plan_heading([0.0, 1.0, 2.0], [0.0, math.pi, math.pi - 4e-6], LIM, start_yaw=0.0)
    assert len(big.starts) == 1 and big.durations[0] == pytest.approx(turn_time(math.pi, LIM))
    steps = np.arange(40) * 4e-4                          # 0.4 mrad a step, 15.6 mrad in all
    drift = plan_heading(np.arange(40.0), steps, LIM, start_yaw=0.0)
    assert drift(60.0) == pytest.approx(steps[-1], abs=1e-3)
