"""Suite-wide hooks (they must live at the rootdir: pytest calls pytest_sessionstart only for
the conftests it loads first). The suite runs on pytest-xdist workers (README)."""
from __future__ import annotations

import numpy as np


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
