"""The scaled clock for unit tests that fly the simulator and the companion in one process.

sim_tests/conftest.py explains the clock (companion/clock.py) and why flying on it is
conservative: CPU work takes the same wall time, so in flight time it takes RATE times longer.
A test opts in with `@pytest.mark.usefixtures("sim_clock")` after `from sim_clock import sim_clock`.
"""
import pytest

from companion import clock

RATE = clock.rate_for_tests()   # the same rate as sim_tests/conftest.py's SIM_RATE


@pytest.fixture
def sim_clock():
    with clock.scaled(RATE, paced=True):   # OS pauses left out, as in sim_tests
        yield RATE
