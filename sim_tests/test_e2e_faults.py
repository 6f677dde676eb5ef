"""The companion against a misbehaving world: lossy and corrupting links, outages, a pilot who
takes over, a failing planner, a mission changed mid-flight. Fixed seeds throughout."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import (
    assert_flew,
    assert_the_pilot_keeps_control,
    closest_approach,
    pilot_takes_over,
    short_mission,
    sim_for,
    start_companion,
    waypoints_ned,
)

from companion import clock
from companion.sim import LinkFaults
from companion.sim.gcs import Gcs

# timing is the subject (loss, outages, watchdog, takeover): the wall clock (conftest.py)
pytestmark = pytest.mark.wallclock


def engaged_at(sim) -> float | None:
    ts = [s.t for s in list(sim.setpoints) if s.mode in ("OFFBOARD", "GUIDED")]
    return ts[0] if ts else None


def upload(sim, items):
    with Gcs(sim.url("gcs")) as g:
        g.wait_heartbeat()
        res = g.upload(items)
    assert res.accepted, res
    return res


@pytest.mark.parametrize("loss", [pytest.param(0.2, marks=pytest.mark.slow(20)),
                                  pytest.param(0.4, marks=pytest.mark.slow(40))])
def test_loss_each_way_during_download_and_flight(loss):
    items = short_mission("px4")
    with sim_for("px4", seed=11) as sim:
        upload(sim, items)
        sim.link("onboard").set_faults(to_peer=LinkFaults(drop=loss, seed=5), from_peer=LinkFaults(drop=loss, seed=6))
        report = start_companion(sim).finish(90)
        assert_flew(sim, items, report)
        assert sim.link("onboard").from_peer.dropped > 100 and sim.link("onboard").to_peer.dropped > 100


@pytest.mark.slow(21)
def test_corrupted_duplicated_reordered_delayed_link_ardupilot():
    items = short_mission("ardupilot")
    messy = dict(corrupt=0.05, duplicate=0.05, reorder=0.05, delay=0.01, jitter=0.01)
    with sim_for("ardupilot", seed=2) as sim:
        upload(sim, items)
        sim.link("onboard").set_faults(to_peer=LinkFaults(seed=7, **messy), from_peer=LinkFaults(seed=8, **messy))
        report = start_companion(sim).finish(90)
        assert_flew(sim, items, report)
        assert sim.link("onboard").stats.rx_bad > 0          # corrupted frames really arrived and were dropped
        assert not sim.handler_errors


@pytest.mark.slow(20)
def test_takeoff_ack_lost_and_the_retry_refused_in_the_air_ardupilot():
    """ArduPilot answers a second NAV_TAKEOFF FAILED once it has left the ground. When the first
    ACK is lost, the companion's retransmission gets that FAILED: the climb is the answer."""
    items = short_mission("ardupilot")
    with sim_for("ardupilot") as sim:
        upload(sim, items)
        cut = []

        def lose_the_takeoff_ack(s, link, m):
            if link == "onboard" and m.get_type() == "COMMAND_LONG" and m.command == 22 and not cut:
                cut.append(s.now)
                s.links["onboard"].cut(1.8)          # the ACK and the first retries are lost
        sim.observers.append(lose_the_takeoff_ack)
        report = start_companion(sim).finish(90)
        assert cut, "the companion never asked for a takeoff"
        assert [e for e in sim.events if e[1] == "takeoff"], "the first takeoff request was not taken"
        assert_flew(sim, items, report)


@pytest.mark.slow(20)
def test_three_second_outage_mid_download_then_flies():
    items = short_mission("px4", legs=[(6.0 * k, 2.0 * (k % 2)) for k in range(1, 5)])
    with sim_for("px4") as sim:
        upload(sim, items)
        cut = []

        def cut_on_first_item_request(s, link, m):
            if link == "onboard" and m.get_type() == "MISSION_REQUEST_INT" and m.seq == 2 and not cut:
                cut.append(s.now)
                s.links["onboard"].cut(3.0)
        sim.observers.append(cut_on_first_item_request)
        fl = start_companion(sim)
        report = fl.finish(90)
        assert cut, "the download never reached item 2"
        assert_flew(sim, items, report)
        assert engaged_at(sim) > cut[0] + 3.0


@pytest.mark.slow(14)
def test_outage_mid_stream_autopilot_fails_safe_app_stops_and_says_so():
    items = short_mission("px4", legs=((25.0, 0.0), (25.0, 20.0)))
    with sim_for("px4", params={"COM_OBL_RC_ACT": 5}) as sim:          # failsafe action: hold
        upload(sim, items)
        fl = start_companion(sim)
        assert fl.wait_line("offboard engaged", 30), fl.transcript()
        clock.sleep(2.0)
        sim.link("onboard").cut(4.0)
        t_cut = sim.now
        report = fl.finish(30)
        assert sim.wait_for(lambda s: s.events_of("failsafe"), timeout=5)
        fs_t = sim.events_of("failsafe")[0][0]
        assert 0.9 <= fs_t - t_cut <= 1.6                               # COM_OF_LOSS_T = 1 s
        assert sim.mode == "AUTO.LOITER"
        # the app notices the silence (no heartbeat / no position), stops streaming and says so
        assert not report.completed, report.summary()
        assert "stopped" in report.stop_reason and ("heartbeat" in report.stop_reason
                                                    or "position" in report.stop_reason), report.stop_reason
        clock.sleep(4.0)                                                  # link back: never re-engages
        assert sim.mode == "AUTO.LOITER"
        assert not [s for s in list(sim.setpoints) if s.t > t_cut + 4.0]


# (HOLD / LOITER is the pilot's pause, which the app can resume from: test_e2e_pilot.py)
@pytest.mark.slow(12)
@pytest.mark.reaction     # the stream ends within a heartbeat period of the pilot's switch
@pytest.mark.parametrize("autopilot,pilot_mode", [("px4", "POSCTL"), ("ardupilot", "POSHOLD")])
def test_pilot_switches_out_app_stops_and_does_not_reengage(autopilot, pilot_mode):
    with pilot_takes_over(autopilot, pilot_mode, upload) as (sim, fl, report, t_switch):
        late = [s.t - t_switch for s in list(sim.setpoints) if s.t > t_switch]
        # the app learns the mode from the 1 Hz heartbeat: at most one heartbeat period + one setpoint period
        assert not late or max(late) <= 1.0 + 0.05, max(late)
        assert "left offboard/guided" in report.stop_reason and "will not take control back" in report.stop_reason
        assert_the_pilot_keeps_control(sim, pilot_mode, t_switch)


@pytest.mark.slow(22)
@pytest.mark.reaction     # the new upload noticed within 2 s
def test_second_upload_mid_flight_is_replanned(autopilot):
    first = short_mission(autopilot, legs=((30.0, 0.0),), end=0)
    second_legs = ((20.0, 10.0), (5.0, 15.0))
    with sim_for(autopilot) as sim:
        upload(sim, first)
        fl = start_companion(sim)
        assert fl.wait_line("engaged", 40), fl.transcript()
        clock.sleep(1.5)
        second = short_mission(autopilot, legs=second_legs)
        t_up = clock.monotonic() - fl.t0
        upload(sim, second)
        line = fl.wait_line("new mission detected", 5)
        assert line is not None, fl.transcript()
        t_seen = next(t for t, l in fl.lines if "new mission detected" in l)
        assert t_seen - t_up <= 2.0
        report = fl.finish(90)
        assert report.replans >= 1 and report.completed
        for seq, p, r in waypoints_ned(sim, second):
            assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p))
        assert not sim.events_of("failsafe")
        far = waypoints_ned(sim, first)[-1][1]
        assert closest_approach(sim, far) > 3.0                           # the old plan was abandoned


def test_planner_exception_mid_flight_holds(monkeypatch):
    import companion.flight.app as app_mod
    real = app_mod.plan_route
    calls = []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) >= 3:                                               # the re-plan after a new upload
            raise RuntimeError("injected planner failure")
        return real(*a, **k)
    monkeypatch.setattr(app_mod, "plan_route", flaky)
    first = short_mission("px4", legs=((30.0, 0.0),), end=0)
    with sim_for("px4") as sim:
        upload(sim, first)
        fl = start_companion(sim)
        assert fl.wait_line("engaged", 30), fl.transcript()
        clock.sleep(1.0)
        upload(sim, short_mission("px4", legs=((10.0, 10.0),)))
        report = fl.finish(30)
        assert "injected planner failure" in report.stop_reason and "hold" in report.stop_reason
        assert sim.wait_for(lambda s: s.mode == "AUTO.LOITER", timeout=3)
        v = np.linalg.norm(sim.vehicle.velocity)
        clock.sleep(2.0)
        assert np.linalg.norm(sim.vehicle.velocity) < max(v, 0.5) and sim.armed
        assert not sim.events_of("failsafe")
