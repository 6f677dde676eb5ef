"""companion.clock: the one clock of the flight code and the simulator, wall or scaled."""
import threading
import time

import pytest

from companion import clock


def test_rate_one_is_the_wall_clock():
    assert clock.rate() == 1.0
    assert abs(clock.monotonic() - time.monotonic()) < 0.05
    assert abs(clock.time() - time.time()) < 0.05
    assert clock.wall(2.5) == 2.5 and clock.from_wall(2.5) == 2.5


def test_scaled_clock_runs_faster_and_is_continuous():
    before = clock.monotonic()
    with clock.scaled(5.0):
        assert clock.rate() == 5.0
        t0, w0 = clock.monotonic(), time.monotonic()
        assert t0 >= before and t0 - before < 0.05        # no jump when the rate changes
        time.sleep(0.2)
        t1, w1 = clock.monotonic(), time.monotonic()
        assert (t1 - t0) / (w1 - w0) == pytest.approx(5.0, rel=0.05)
        e0 = clock.time()
        time.sleep(0.1)
        assert clock.time() - e0 == pytest.approx(0.5, rel=0.2)
        assert clock.wall(1.0) == pytest.approx(0.2) and clock.from_wall(0.2) == pytest.approx(1.0)
        inner_end = clock.monotonic()
    assert clock.rate() == 1.0
    assert abs(clock.monotonic() - time.monotonic()) < 0.05   # the wall clock's reading again
    assert inner_end - clock.monotonic() > 0.5                # the scaled block had run ahead of it


def test_sleep_and_wait_take_clock_seconds():
    with clock.scaled(4.0):
        w0 = time.monotonic()
        clock.sleep(0.4)                                   # 0.1 s of wall time
        slept = time.monotonic() - w0
        ev = threading.Event()
        w0 = time.monotonic()
        assert clock.wait(ev, 0.4) is False
        waited = time.monotonic() - w0
    assert 0.09 <= slept < 0.3
    assert 0.09 <= waited < 0.3


def test_a_bad_rate_is_refused_in_one_sentence():
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="positive number of clock seconds per wall second"):
            clock.set_rate(bad)
    assert clock.rate() == 1.0
