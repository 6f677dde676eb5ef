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


_PAUSED_CHILD = r"""
import sys, time
from companion import clock
with clock.scaled(4.0, paced=sys.argv[1] == "paced"):
    print("ready", flush=True)
    w0, c0 = time.monotonic(), clock.monotonic()
    last, worst = c0, 0.0
    while time.monotonic() - w0 < 1.5:
        c = clock.monotonic()
        worst, last = max(worst, c - last), c
        time.sleep(0.001)
    print(time.monotonic() - w0, clock.monotonic() - c0, worst, flush=True)
"""


def _run_paused(mode: str) -> tuple[float, float, float]:
    """A child process reading the clock, stopped by the OS (SIGSTOP) for 0.5 s of its 1.5 s."""
    import os
    import signal
    import subprocess
    import sys
    child = subprocess.Popen([sys.executable, "-c", _PAUSED_CHILD, mode], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    time.sleep(0.4)
    os.kill(child.pid, signal.SIGSTOP)
    time.sleep(0.5)
    os.kill(child.pid, signal.SIGCONT)
    out, _ = child.communicate(timeout=20)
    wall_s, clock_s, worst_step = map(float, out.split())
    return wall_s, clock_s, worst_step


def test_a_paced_clock_leaves_an_os_pause_out_and_an_unpaced_one_does_not():
    wall_s, clock_s, worst = _run_paused("paced")
    assert wall_s >= 1.5
    assert clock_s == pytest.approx(4.0 * (wall_s - 0.5), abs=0.4)     # the 0.5 s pause is not clock time
    assert worst < 4.0 * 0.1                                            # no jump over it
    wall_s, clock_s, worst = _run_paused("unpaced")
    assert clock_s == pytest.approx(4.0 * wall_s, abs=0.2)
    assert worst > 4.0 * 0.4                                            # the pause is one jump


def test_a_paced_clock_counts_a_thread_that_holds_the_gil_and_computes():
    # builtin sum over a range runs in C without releasing the GIL: the stall a GIL-holding
    # re-plan causes must stay visible as flight time, not be forgiven like an OS pause
    # (on a loaded machine the OS also pauses the computation: that share is left out, the CPU
    # time the process spent is not)
    with clock.scaled(4.0, paced=True):
        assert clock.paced()
        w0, c0, p0 = time.monotonic(), clock.monotonic(), time.process_time()
        sum(range(20_000_000))
        w1, c1, p1 = time.monotonic(), clock.monotonic(), time.process_time()
    assert p1 - p0 > 0.1
    assert 4.0 * 0.9 * (p1 - p0) <= c1 - c0 <= 4.0 * (w1 - w0) + 0.05
    assert not clock.paced() and abs(clock.monotonic() - time.monotonic()) < 0.05


def test_paced_sleep_wait_and_queue_get_last_their_clock_seconds():
    import queue

    from companion.mavlink.link import Subscription
    with clock.scaled(4.0, paced=True):
        c0 = clock.monotonic()
        clock.sleep(0.4)
        c1 = clock.monotonic()
        assert clock.wait(threading.Event(), 0.4) is False
        c2 = clock.monotonic()
        sub = Subscription.__new__(Subscription)
        sub.q = queue.Queue()
        assert sub.get(0.4) is None
        c3 = clock.monotonic()
        sub.q.put("m")
        assert sub.get(0.0) == "m"
    for d in (c1 - c0, c2 - c1, c3 - c2):
        assert 0.4 <= d < 0.6


def test_the_test_rate_halves_when_xdist_runs_more_workers_than_cores(monkeypatch):
    monkeypatch.setattr(clock.os, "cpu_count", lambda: 2)
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    assert clock.rate_for_tests() == 4.0                  # serial
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "2")
    assert clock.rate_for_tests() == 4.0                  # a core each
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "4")
    assert clock.rate_for_tests() == 2.0                  # two workers to a core
