"""Suite-wide hooks (they must live at the rootdir: pytest calls pytest_sessionstart only for
the conftests it loads first). The suite runs on pytest-xdist workers (README)."""
from __future__ import annotations

import os
import threading

import numpy as np
import pytest

CPU_BOUND_NICE = 10      # the cpu_bound group's test bodies run at this nice value under xdist


def pytest_sessionstart(session):
    """Compile the planner's numba kernels once, here in the controlling process, before the xdist
    workers start (xdist starts them after this hook): they then load numba's cache. On a fresh
    clone six workers compiling at once (about 18 s of CPU each) ate a minute of the real-time
    tests' budgets. Costs nothing when the cache is warm."""
    if hasattr(session.config, "workerinput"):
        return                                   # a worker: the controller did it
    import planner
    planner.plan_leg(np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 3.0, -1.0], [0.0, 5.0, -2.0]]),
                     start="learned")


def pytest_collection_modifyitems(session, config, items):
    """The full suite runs on pytest-xdist workers (README): start the tests marked `slow`
    (an expected wall time in seconds) first, longest first, so that the three-minute
    real-time flight overlaps everything else instead of ending the run alone. A stable sort:
    the rest keep their order. (Called with every collected item, tests/ included.)
    The CPU-bound modules (training, the long heading survey, headless Chromium) share the
    xdist_group "cpu_bound": one worker runs them one after another, so that a flight on the other
    workers, whose timing thresholds the scaled clock tightens (sim_tests/conftest.py), always has
    a core to run on."""
    def expected(item) -> float:
        m = item.get_closest_marker("slow")
        return float(m.args[0]) if m and m.args else 0.0
    items.sort(key=lambda it: -expected(it))


def _cpu_bound(item) -> bool:
    m = item.get_closest_marker("xdist_group")
    return m is not None and (m.args[:1] == ("cpu_bound",) or m.kwargs.get("name") == "cpu_bound")


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    """Under xdist, a cpu_bound test's body runs in a thread of its own at nice CPU_BOUND_NICE
    (Linux: a thread's nice value is its own, and a thread that ends needs no restoring, which an
    unprivileged process could not do; the subprocesses it starts, Chromium, inherit it). The
    flights on the other workers then get the cores first when they need them; the CPU-bound tests
    take what is left. Their fixtures and assertions are unchanged; only the OS's priority differs."""
    if not (_cpu_bound(pyfuncitem) and os.environ.get("PYTEST_XDIST_WORKER") and hasattr(os, "setpriority")):
        return None
    args = {a: pyfuncitem.funcargs[a] for a in pyfuncitem._fixtureinfo.argnames}
    failure = []

    def body():
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), CPU_BOUND_NICE)
        except OSError:
            pass                                 # not allowed here: run at the normal priority
        try:
            pyfuncitem.obj(**args)
        except BaseException as exc:             # re-raised in the test's own thread below
            failure.append(exc)

    worker = threading.Thread(target=body, name=f"cpu-bound:{pyfuncitem.name}")
    worker.start()
    worker.join()
    if failure:
        raise failure[0]
    return True
