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
"""
from __future__ import annotations

import contextlib
import threading
import time as _time

_lock = threading.Lock()
_rate = 1.0
_wall0 = _time.monotonic()   # anchor: clock reading _clock0 at wall reading _wall0
_clock0 = _wall0
_epoch0 = _time.time()


def rate() -> float:
    """Clock seconds per wall second (1 on a vehicle)."""
    return _rate


def monotonic() -> float:
    """Seconds on the clock (time.monotonic's origin at rate 1); never jumps when the rate changes."""
    return _clock0 + (_time.monotonic() - _wall0) * _rate


def time() -> float:
    """Seconds since the epoch on the clock (tlog stamps): time.time() at rate 1."""
    if _rate == 1.0:
        return _time.time()
    return _epoch0 + (monotonic() - _clock0)


def wall(seconds: float | None) -> float | None:
    """The wall seconds that `seconds` of clock time take (for timeouts handed to the OS or to threading)."""
    return None if seconds is None else max(0.0, seconds) / _rate


def from_wall(seconds: float) -> float:
    """Clock seconds that pass while `seconds` of wall time do (e.g. a planning time from perf_counter)."""
    return seconds * _rate


def sleep(seconds: float) -> None:
    _time.sleep(wall(seconds))


def wait(event: threading.Event, seconds: float | None) -> bool:
    """event.wait with a timeout in clock seconds."""
    return event.wait(wall(seconds))


def set_rate(new_rate: float) -> None:
    """Run the clock at `new_rate` clock seconds per wall second from now on (continuous reading)."""
    global _rate, _wall0, _clock0, _epoch0
    if not (new_rate > 0 and new_rate < 1e3):
        raise ValueError(f"clock rate {new_rate!r} must be a positive number of clock seconds per wall second (e.g. 4).")
    with _lock:
        now_wall, now_clock, now_epoch = _time.monotonic(), monotonic(), time()
        _wall0, _clock0, _epoch0, _rate = now_wall, now_clock, now_epoch, float(new_rate)


def _to_wall() -> None:
    """Rate 1 and the wall clock's reading (time.monotonic, time.time) again."""
    global _rate, _wall0, _clock0, _epoch0
    with _lock:
        _wall0 = _clock0 = _time.monotonic()
        _epoch0, _rate = _time.time(), 1.0


@contextlib.contextmanager
def scaled(new_rate: float):
    """Run the block at `new_rate`, then back at the rate before (tests). Leaving a block entered
    from rate 1 returns to the wall clock's reading, so that code which reads time.monotonic()
    beside the clock agrees with it again (the scaled block ran ahead of the wall)."""
    before = _rate
    set_rate(new_rate)
    try:
        yield
    finally:
        if before == 1.0:
            _to_wall()
        else:
            set_rate(before)
