"""The one clock that the companion's flight code and the simulated autopilot read and wait on.

On a vehicle it is the wall clock (rate 1). A test that flies the bundled simulator in the same
process may run both faster than real time: `with clock.scaled(4.0): ...` makes every reading,
sleep, timeout and setpoint period in companion/ (and the simulator's physics) advance 4 simulated
seconds per wall second, so a 60 s flight takes 15 s and behaves the same, message for message.
Real peers in other processes (MAVProxy, mavsdk_server) keep the wall clock, which is why tests
that use them, and tests whose subject is wall-clock timing, stay at rate 1 (sim_tests/conftest.py).

Work is not flight time: CPU time spent planning is measured with time.perf_counter (seconds of
work); `from_wall` converts such a duration into clock seconds where it is compared with the clock
(a hand-over waits on the planning the way the vehicle would see it).

Paced (tests only, `scaled(rate, paced=True)`): a test process shares the CPU with other test
workers, and the OS may stop it for a few hundred milliseconds. At 4x that is over a second of
flight with no setpoint and no position, which a vehicle never sees from this cause. A paced
clock does not advance over a gap in which the process did no work: past GAP_S of wall time with
no reading, it credits only the CPU time the process spent (time.process_time) in the gap. A
thread that holds the GIL and computes is work, so such a stall still shows as flight time (the
bug class the in-flight re-plans had); an OS pause is not. A ticker thread reads the clock every
TICK_S so that the gaps seen are the OS's, not the sleepers'. On a vehicle the clock is never paced.
"""
from __future__ import annotations

import contextlib
import os
import threading
import time as _time

_lock = threading.Lock()
_rate = 1.0
_wall0 = _time.monotonic()   # anchor: clock reading _clock0 at wall reading _wall0
_clock0 = _wall0
_epoch0 = _time.time()

GAP_S = 0.02                 # paced: a longer wall gap between readings is an OS pause unless worked
TICK_S = 0.005               # paced: the ticker's period (wall)
_paced = False
_last_wall = _wall0          # paced: wall reading of the latest clock reading
_last_cpu = 0.0              # paced: process CPU time at the ticker's latest reading
_ticker: threading.Thread | None = None
_ticker_stop = threading.Event()


def rate() -> float:
    """Clock seconds per wall second (1 on a vehicle)."""
    return _rate


def paced() -> bool:
    """Whether OS pauses of the process are left off the clock (tests only)."""
    return _paced


def monotonic() -> float:
    """Seconds on the clock (time.monotonic's origin at rate 1); never jumps when the rate changes."""
    global _wall0, _last_wall, _last_cpu
    if not _paced:
        return _clock0 + (_time.monotonic() - _wall0) * _rate
    with _lock:
        w = _time.monotonic()
        gap = w - _last_wall
        if gap > GAP_S:
            cpu = _time.process_time()
            credit = min(gap, max(GAP_S, cpu - _last_cpu))
            _wall0 += gap - credit               # the pause is not clock time
            _last_cpu = cpu
        _last_wall = w
        return _clock0 + (w - _wall0) * _rate


def time() -> float:
    """Seconds since the epoch on the clock (tlog stamps): time.time() at rate 1."""
    if _rate == 1.0 and not _paced:
        return _time.time()
    return _epoch0 + (monotonic() - _clock0)


def wall(seconds: float | None) -> float | None:
    """The wall seconds that `seconds` of clock time take (for timeouts handed to the OS or to threading)."""
    return None if seconds is None else max(0.0, seconds) / _rate


def from_wall(seconds: float) -> float:
    """Clock seconds that pass while `seconds` of wall time do (e.g. a planning time from perf_counter)."""
    return seconds * _rate


def slices(seconds: float):
    """Wall timeouts for OS waits (sleep, Event.wait, Queue.get) that together last `seconds` on
    the clock: one wall wait covers less clock time when the paced clock left a pause out."""
    end = monotonic() + seconds
    while True:
        left = end - monotonic()
        if left <= 0:
            return
        yield left / _rate


def sleep(seconds: float) -> None:
    if not _paced:
        _time.sleep(wall(seconds))
        return
    for w in slices(seconds):
        _time.sleep(w)


def wait(event: threading.Event, seconds: float | None) -> bool:
    """event.wait with a timeout in clock seconds."""
    if not _paced or seconds is None:
        return event.wait(wall(seconds))
    for w in slices(seconds):
        if event.wait(w):
            return True
    return event.is_set()


def rate_for_tests(full: float = 4.0) -> float:
    """The scaled rate a test process flies at: `full` while every pytest-xdist worker has a core
    of its own, half of it when there are more workers than cores. A flight at 4x keeps most of a
    core busy; on a share of one (the OS slicing the time finer than GAP_S, so pacing cannot see
    it) it would fall behind its own clock: positions late, setpoints late, at random. A lower
    rate is closer to real time, never a weaker test."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    return full if workers <= (os.cpu_count() or 1) else full / 2.0


def set_rate(new_rate: float, paced: bool | None = None) -> None:
    """Run the clock at `new_rate` clock seconds per wall second from now on (continuous reading);
    `paced` switches the pacing (module docstring) on or off, None leaves it as it is."""
    global _rate, _wall0, _clock0, _epoch0, _paced, _last_wall, _last_cpu
    if not (new_rate > 0 and new_rate < 1e3):
        raise ValueError(f"clock rate {new_rate!r} must be a positive number of clock seconds per wall second (e.g. 4).")
    now_clock, now_epoch = monotonic(), time()
    with _lock:
        now_wall = _time.monotonic()
        _wall0, _clock0, _epoch0, _rate = now_wall, now_clock, now_epoch, float(new_rate)
        if paced is not None:
            _paced = bool(paced)
        _last_wall, _last_cpu = now_wall, _time.process_time()
    _run_ticker(_paced)


def _tick() -> None:
    global _last_cpu
    while not _ticker_stop.wait(TICK_S):
        monotonic()
        _last_cpu = _time.process_time()


def _run_ticker(on: bool) -> None:
    global _ticker
    if on and _ticker is None:
        _ticker_stop.clear()
        _ticker = threading.Thread(target=_tick, name="clock-ticker", daemon=True)
        _ticker.start()
    elif not on and _ticker is not None:
        _ticker_stop.set()
        _ticker.join()
        _ticker = None


def _to_wall() -> None:
    """Rate 1, not paced, and the wall clock's reading (time.monotonic, time.time) again."""
    global _rate, _wall0, _clock0, _epoch0, _paced
    with _lock:
        _wall0 = _clock0 = _time.monotonic()
        _epoch0, _rate, _paced = _time.time(), 1.0, False
    _run_ticker(False)


@contextlib.contextmanager
def scaled(new_rate: float, paced: bool = False):
    """Run the block at `new_rate` (paced or not), then back as before (tests). Leaving a block
    entered from the wall clock returns to its reading, so that code which reads time.monotonic()
    beside the clock agrees with it again (the block ran ahead of the wall)."""
    before, before_paced = _rate, _paced
    set_rate(new_rate, paced)
    try:
        yield
    finally:
        if before == 1.0 and not before_paced:
            _to_wall()
        else:
            set_rate(before, before_paced)
