"""The app against the project's simulated autopilot (companion.sim): fly, stop, refuse.

Short missions; the flights whose subject is not wall-clock timing run on the simulator's scaled
clock (tests/sim_clock.py); the pilot's takeover and the re-plan reaction time on the wall clock.
"""
import gc
import threading
import time

import numpy as np
import pytest

from sim_clock import sim_clock  # noqa: F401  (fixture)

from companion import clock
from companion.flight.app import Companion, CompanionConfig
from companion.flight.streamer import TYPE_MASK_POS_VEL_ACC_YAW_RATE
from companion.mission.model import MissionItem
from companion.sim import SimAutopilot
from companion.sim.gcs import Gcs

pytestmark = pytest.mark.timeout(120)


def square(sim, side=12.0, alt=8.0, ardupilot=False):
    lat0, lon0, alt0 = sim.origin
    dlat, dlon = 1 / 111195.0, 1 / (111195.0 * np.cos(np.radians(lat0)))
    items = [MissionItem(0, 3, 22, x=lat0, y=lon0, z=alt)]
    for n, e in [(side, 0), (side, side)]:
        items.append(MissionItem(0, 3, 16, x=lat0 + n * dlat, y=lon0 + e * dlon, z=alt))
    items.append(MissionItem(0, 2, 20))
    if ardupilot:
        items.insert(0, MissionItem(0, 0, 16, x=lat0, y=lon0, z=alt0))
    return items


def upload(sim, items):
    with Gcs(sim.url("gcs")) as g:
        g.wait_heartbeat()
        res = g.upload(items)
    return res


def config(sim, **kw):
    kw.setdefault("allocator", "timeopt")
    kw.setdefault("arm", True)
    kw.setdefault("mission_wait_s", 8.0)
    return CompanionConfig(connect=sim.url("onboard"), **kw)


@pytest.mark.usefixtures("sim_clock")
def test_px4_mission_is_flown_in_offboard_with_pos_vel_acc_yaw_setpoints():
    lines = []
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim)).accepted
        report = Companion(config(sim), status=lines.append).run()
        sps = [s for s in sim.setpoints if s.link == "onboard"]
        modes = sim.events_of("mode")
    assert report.completed, (report.stop_reason, lines)
    assert report.all_reached and len(report.waypoints) == 3
    # the realistic vehicle lags PX4's setpoints (1.5 m RMS in the calibrated sim, 1.77 m on the real
    # SITL log); beyond 2 m the companion slows its plan clock, so a followed plan stays under it
    assert report.tracking_rms_m is not None and report.tracking_rms_m < 2.0
    assert report.end_action == "rtl" and not report.failsafe_seen
    assert {s.type_mask for s in sps} == {TYPE_MASK_POS_VEL_ACC_YAW_RATE}
    # setpoints flowed at least 1 s before the offboard switch
    t_offboard = next(t for t, _, d in modes if "->OFFBOARD" in d)
    assert t_offboard - sps[0].t >= 1.0
    # fixed rate: 50 Hz
    ts = np.array([s.t for s in sps])
    assert np.median(np.diff(ts)) == pytest.approx(0.02, abs=0.004)
    assert any(line.startswith("planned") for line in lines) and any("%" in line for line in lines)
    assert lines[-1].startswith("done")


def test_pilot_mode_switch_stops_the_stream_for_good():
    lines = []
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim, side=40.0)).accepted
        app = Companion(config(sim), status=lines.append)
        result = {}
        th = threading.Thread(target=lambda: result.setdefault("r", app.run()))
        th.start()
        assert sim.wait_for(lambda s: s.mode == "OFFBOARD" and s.vehicle.position[2] < -3.0, timeout=40)
        sim.pilot_set_mode("POSCTL")
        t_switch = time.monotonic()
        th.join(20)
        n_after = len([s for s in sim.setpoints if s.link == "onboard"])
        time.sleep(1.5)
        n_later = len([s for s in sim.setpoints if s.link == "onboard"])
        mode_after = sim.mode
    report = result["r"]
    assert not report.completed
    assert "left offboard" in report.stop_reason and "POSCTL" in report.stop_reason
    assert n_later == n_after, "setpoints kept coming after the stop"
    assert mode_after == "POSCTL", "the app took control back"
    assert sum("stop:" in line for line in lines) == 1  # said once


def test_unflyable_mission_is_refused_and_the_vehicle_not_moved():
    lines = []
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        items = square(sim)
        items.insert(2, MissionItem(0, 2, 177, param1=1, param2=-1))  # DO_JUMP forever
        assert upload(sim, items).accepted
        report = Companion(config(sim, mission_wait_s=3.0), status=lines.append).run()
        armed_ever = bool(sim.events_of("armed"))
        sps = [s for s in sim.setpoints if s.link == "onboard"]
    assert not report.completed
    assert any("loop" in e for e in report.errors)
    assert "not moved" in report.stop_reason
    assert not armed_ever and not sps


@pytest.mark.usefixtures("sim_clock")
def test_stop_while_flying_requests_hold(monkeypatch):
    # the stop comes from another thread (Ctrl-C, SIGTERM) and its hold request is made slow, as a
    # loaded CPU once made it: the app's own thread ends meanwhile and must not close the link under it
    request = Companion._request_end_action

    def slow_request(self, action, persist_s=0.0):
        time.sleep(0.5)
        return request(self, action, persist_s)

    monkeypatch.setattr(Companion, "_request_end_action", slow_request)
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim, side=40.0)).accepted
        app = Companion(config(sim))
        result = {}
        th = threading.Thread(target=lambda: result.setdefault("r", app.run()))
        th.start()
        assert sim.wait_for(lambda s: s.mode == "OFFBOARD" and s.vehicle.position[2] < -3.0, timeout=40)
        app.stop()
        th.join(10)
        assert sim.wait_for(lambda s: s.mode == "AUTO.LOITER", timeout=3)
    assert "stopped by the user" in result["r"].stop_reason


@pytest.mark.usefixtures("sim_clock")
def test_the_heap_from_before_the_stream_is_frozen_out_of_collections_while_flying_and_back_after():
    # a full collection of what the imports, the model and the plans leave held the interpreter
    # 0.25-0.4 s in flight (12-20 missed setpoints); the app freezes it (gc.freeze) before
    # streaming. A cyclic object made before the flight: out of every generation while streaming
    # (no collection walks it), back after the flight (a long-lived process can free it).
    marker = []
    marker.append(marker)

    def tracked():
        return any(o is marker for o in gc.get_objects())
    assert tracked()
    seen = {}
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim)).accepted
        app = Companion(config(sim))
        result = {}
        th = threading.Thread(target=lambda: result.setdefault("r", app.run()))
        th.start()
        assert sim.wait_for(lambda s: s.mode == "OFFBOARD", timeout=40)
        seen["frozen"], seen["tracked"] = gc.get_freeze_count(), tracked()
        th.join(60)
    assert result["r"].completed, result["r"].stop_reason
    assert seen["frozen"] > 10_000 and not seen["tracked"], seen
    assert gc.get_freeze_count() == 0 and tracked()


# "re-planned within 2 s" is a reaction time: the wall clock
def test_ardupilot_guided_takeoff_then_a_new_upload_is_replanned_within_2_s():
    lines = []
    with SimAutopilot("ardupilot", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim, side=40.0, ardupilot=True)).accepted
        app = Companion(config(sim), status=lines.append)
        result = {}
        th = threading.Thread(target=lambda: result.setdefault("r", app.run()))
        th.start()
        assert sim.wait_for(lambda s: s.mode == "GUIDED" and len(s.setpoints) > 50, timeout=60), lines
        took_off = bool(sim.events_of("takeoff"))
        moved = square(sim, side=25.0, alt=10.0, ardupilot=True)  # same number of items: needs the compare
        assert upload(sim, moved).accepted
        t_up = clock.monotonic()
        while app.report.replans == 0 and clock.monotonic() - t_up < 5:
            clock.sleep(0.02)
        dt = clock.monotonic() - t_up
        app.stop()
        th.join(10)
    assert took_off, "ArduPilot must take off with MAV_CMD_NAV_TAKEOFF in GUIDED"
    assert app.report.replans >= 1 and dt <= 2.0, (dt, lines)
    assert any("new mission detected" in line for line in lines)


@pytest.mark.usefixtures("sim_clock")
def test_learned_allocator_that_cannot_load_falls_back_to_tvp_with_one_note(monkeypatch):
    import planner
    real = planner.allocate
    calls = []

    def allocate(w, T=None, method="tvp", **kw):
        if method.startswith("learned"):
            calls.append(method)
            time.sleep(2.0)  # slow like a torch import, so the mission arrives while the warm-up runs
            raise RuntimeError("model weights x.pt: the file is missing")
        return real(w, T, method, **kw)

    monkeypatch.setattr(planner, "allocate", allocate)
    lines = []
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim)).accepted
        report = Companion(config(sim, allocator="learned"), status=lines.append).run()
    assert report.completed, (report.stop_reason, lines)
    assert calls == ["learned"], "the plan queued behind the warm-up tried the broken allocator again"
    assert report.allocator_flown == "tvp (learned unavailable)"
    notes = [n for n in report.notes if "not available" in n]
    assert len(notes) == 1 and "the file is missing" in notes[0]
