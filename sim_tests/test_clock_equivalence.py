"""The scaled clock changes how long a test takes, not what it sees: the same mission flown on the
wall clock and at the sim_tests' rate gives the same flight (in simulated seconds and metres)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import SIM_RATE, assert_flew, closest_approach, short_mission, sim_for, start_companion, waypoints_ned

from companion import clock
from companion.sim.gcs import Gcs


def _fly(rate: float) -> dict:
    items = short_mission("px4", legs=((15.0, 0.0), (15.0, 12.0), (0.0, 12.0)))
    with clock.scaled(rate, paced=True), sim_for("px4", seed=3) as sim:
        with Gcs(sim.url("gcs")) as g:
            g.wait_heartbeat()
            assert g.upload(items).accepted
        w0 = clock.wall(clock.monotonic())
        report = start_companion(sim).finish(90)
        wall_s = clock.wall(clock.monotonic()) - w0
        figures = assert_flew(sim, items, report)
        wps = waypoints_ned(sim, items)
        path = sim.flown_path()
        reached = [path[np.argmin(np.linalg.norm(path[:, 1:] - p, axis=1)), 0] for _, p, _ in wps]
        return dict(first_to_last=reached[-1] - reached[0], rms=figures["rms"], wall_s=wall_s,
                    closest=[closest_approach(sim, p) for _, p, _ in wps])


@pytest.mark.wallclock
@pytest.mark.slow(32)
def test_the_same_flight_on_the_wall_clock_and_scaled():
    wall, scaled = _fly(1.0), _fly(SIM_RATE)
    assert scaled["first_to_last"] == pytest.approx(wall["first_to_last"], rel=0.03, abs=0.2)
    assert scaled["rms"] == pytest.approx(wall["rms"], rel=0.15, abs=0.1)
    assert np.allclose(scaled["closest"], wall["closest"], atol=0.3)
    # and it is the point: far less wall time (a half at 4x; at 2x, under xdist, less)
    assert scaled["wall_s"] < wall["wall_s"] * 2.0 / SIM_RATE
