"""Bad missions and garbage on the link: one clear error, the vehicle never moves, the app never crashes."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from conftest import (
    LAT,
    LON,
    assert_not_moved,
    shared_file,
    short_mission,
    sim_for,
    start_companion,
)

from companion import clock
from companion.mission.model import MissionItem
from companion.sim.fuzz import absurd_message, random_bytes
from companion.sim.gcs import Gcs


def _bad(kind: str, autopilot: str) -> list[MissionItem]:
    items = short_mission(autopilot, end=0)
    k = 2 if autopilot == "ardupilot" else 1
    if kind == "nan_altitude":
        items[k] = MissionItem(k, 3, 16, x=items[k].x, y=items[k].y, z=math.nan)
    elif kind == "latitude_out_of_range":
        items[k] = MissionItem(k, 3, 16, x=123.0, y=LON, z=5.0)
    elif kind == "zero_items":
        items = items[:1] if autopilot == "ardupilot" else []
    elif kind == "2000_items":
        base = items[: (2 if autopilot == "ardupilot" else 1)]
        items = base + [MissionItem(len(base) + i, 3, 16, x=LAT + 1e-6 * (i % 50), y=LON + 1e-6 * (i // 50), z=5.0)
                        for i in range(2000 - len(base))]
    elif kind == "terrain_frame":
        items[k] = MissionItem(k, 10, 16, x=items[k].x, y=items[k].y, z=5.0)
    return items


# PX4 refuses terrain frames at upload and cannot carry a latitude outside +-90 in an int32 scaled
# by 1e7 beyond what we send here; ArduPilot refuses |lat| > 90 itself. So each bad mission goes to
# the autopilot that accepts it, and the companion is the one that has to say no.
CASES = [("nan_altitude", "px4"), ("latitude_out_of_range", "px4"), ("zero_items", "px4"),
         ("2000_items", "px4"), ("terrain_frame", "ardupilot")]


@pytest.mark.parametrize("kind,autopilot", CASES)
def test_bad_mission_clear_error_vehicle_not_moved(kind, autopilot):
    items = _bad(kind, autopilot)
    with sim_for(autopilot) as sim:
        with Gcs(sim.url("gcs")) as g:
            g.wait_heartbeat()
            res = g.upload(items, timeout=60)
        assert res.accepted, f"the simulated {autopilot} refused the test mission itself ({res.result})"
        fl = start_companion(sim, mission_wait_s=8.0)
        report = fl.finish(30)
        assert_not_moved(sim)
        assert not report.completed
        said = " ".join(report.errors + [report.stop_reason])
        assert said, fl.transcript()
        # one sentence a person can act on: names the problem
        hint = {"nan_altitude": "altitude", "latitude_out_of_range": "latitude", "zero_items": "mission",
                "2000_items": "", "terrain_frame": "terrain"}[kind]
        assert hint in said, said
        assert "Traceback" not in fl.transcript()


def test_real_looping_mission_is_refused_without_moving():
    path = shared_file("missions/ardupilot_cmac_copter_circuit.txt")
    from companion.mission.files import read_mission
    mission = read_mission(path)
    with sim_for("ardupilot", origin=mission.home or (mission.items[0].x, mission.items[0].y, mission.items[0].z)) as sim:
        with Gcs(sim.url("gcs")) as g:
            g.wait_heartbeat()
            assert g.upload(mission.items).accepted
        report = start_companion(sim, mission_wait_s=6.0).finish(40)
        assert_not_moved(sim)
        # its DO_JUMP repeats forever (-1): still refused; a finite repeat count is unrolled and flown
        # (tests/test_mission_loops.py, sim_tests/test_e2e_actions.py)
        assert any("loop forever" in e and "finite repeat count" in e for e in report.errors), report.errors


def test_random_bytes_and_absurd_messages_no_crash_no_setpoint():
    """No mission on the vehicle: whatever garbage arrives, nothing may be streamed."""
    rng = random.Random(1234)
    with sim_for("px4") as sim:
        fl = start_companion(sim, arm=True)
        assert fl.wait_line("waiting for an upload", 20), fl.transcript()
        end = clock.monotonic() + 8.0
        n = 0
        while clock.monotonic() < end:
            if rng.random() < 0.5:
                sim.inject("onboard", random_bytes(rng))
            else:
                sim.inject("onboard", absurd_message(rng, sim.links["onboard"].mav))
            n += 1
            if n % 20 == 0:
                clock.sleep(0.01)
        assert fl.thread.is_alive(), "the companion died on garbage:\n" + fl.transcript()
        fl.app.stop()
        report = fl.finish(15)
        assert n > 500
        assert len(sim.setpoints) == 0 and sim.rejected_setpoints == 0, "a setpoint was sent from garbage"
        assert_not_moved(sim)
        assert "Traceback" not in fl.transcript()
        print(f"{n} garbage datagrams; companion said: {report.stop_reason}")


def test_absurd_telemetry_during_flight_never_becomes_a_setpoint():
    """Flying: absurd positions (NaN, 1e30, far away) are injected; every setpoint the autopilot
    receives stays finite and near the mission."""
    rng = random.Random(99)
    items = short_mission("px4", legs=((15.0, 0.0), (15.0, 10.0)))
    with sim_for("px4") as sim:
        with Gcs(sim.url("gcs")) as g:
            g.wait_heartbeat()
            assert g.upload(items).accepted
        fl = start_companion(sim)
        assert fl.wait_line("offboard engaged", 30), fl.transcript()
        mav = sim.links["onboard"].mav
        end = clock.monotonic() + 4.0
        while clock.monotonic() < end and fl.thread.is_alive():
            bad = rng.choice([math.nan, math.inf, -math.inf, 1e30, -1e30, 5e6])
            sim.inject("onboard", mav.local_position_ned_encode(int(rng.random() * 1e6), bad, 0.0, -5.0, 0.0, 0.0, 0.0))
            sim.inject("onboard", absurd_message(rng, mav))
            clock.sleep(0.02)
        report = fl.finish(60)
        pos = np.array([s.position for s in list(sim.setpoints)])
        vel = np.array([s.velocity for s in list(sim.setpoints)])
        assert len(pos) and np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))
        assert np.max(np.abs(pos[:, :2])) < 60.0 and np.max(np.abs(vel)) < 15.0
        assert sim.rejected_setpoints == 0
        assert "Traceback" not in fl.transcript()
        print(f"companion: {report.summary()}")
