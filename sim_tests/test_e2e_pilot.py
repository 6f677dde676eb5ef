"""The pilot stays in charge (issue 17): progress shown as the autopilot's own current item,
"go to waypoint k", edits in flight that continue, pause and resume, the companion's messages
in the ground station, with real GCS clients (MAVSDK, MAVProxy) on the simulator's GCS link.

Ground truth is the simulator's: the flown path, the set-current requests it took
(`sim.mission.set_current_log`), the mode changes, the camera commands it received.
"""
from __future__ import annotations

import contextlib

import numpy as np
import pytest
from conftest import (
    assert_the_pilot_keeps_control,
    closest_approach,
    MavproxyConsole,
    offset,
    pilot_takes_over,
    short_mission,
    sim_for,
    start_companion,
    waypoints_ned,
    write_wpl,
)

from companion import clock
from companion.mission.model import MissionItem
from companion.sim.gcs import Gcs

# a small survey: five waypoints 15 m apart, about 35 s of flight
SURVEY = ((15.0, 0.0), (15.0, 15.0), (30.0, 15.0), (30.0, 0.0), (45.0, 0.0))
RADIUS = 3.0   # the waypoints' acceptance radius: the square corners after a re-plan from a moving
               # state are flown up to 2.3 m off the corner with 2 m (the planner's corner cut plus the
               # vehicle's lag; the same on a fresh flight of the edited mission, see the report)


def survey(autopilot: str):
    items = short_mission(autopilot, legs=SURVEY)
    return [MissionItem(it.seq, it.frame, 16, param2=RADIUS, x=it.x, y=it.y, z=it.z) if it.command == 16
            and not (autopilot == "ardupilot" and it.seq == 0) else it for it in items]


def first_wp(autopilot: str) -> int:
    """Item of the first NAV_WAYPOINT in short_mission (PX4: 0 is the takeoff; ArduPilot: 0 home, 1 takeoff)."""
    return 1 if autopilot == "px4" else 2


def path_after(sim, t: float) -> np.ndarray:
    p = sim.flown_path()
    return p[p[:, 0] >= t]


def came_back(sim, point, t_from: float, near: float = 5.0) -> bool:
    """Did the vehicle, after t_from and after first being more than near + 2 m away, come within
    `near` again? (The 2 m keep a vehicle that slows down right at `near` from counting.)"""
    p = path_after(sim, t_from)
    d = np.linalg.norm(p[:, 1:] - point, axis=1)
    away = np.flatnonzero(d > near + 2.0)
    return bool(len(away) and (d[away[0]:] <= near).any())


def moved_last(items, east: float = 10.0):
    """The same mission with its last waypoint moved `east` metres."""
    out = list(items)
    k = max(i for i, it in enumerate(out) if it.command == 16)
    it = out[k]
    la, lo = offset(45.0, east)
    out[k] = MissionItem(it.seq, it.frame, 16, param2=it.param2, x=la, y=lo, z=it.z)
    return out


def upload_pymavlink(sim, items):
    with Gcs(sim.url("gcs")) as g:
        g.wait_heartbeat()
        assert g.upload(items).accepted


@pytest.mark.wallclock   # the MAVProxy upload must land mid-mission (conftest: Clock)
@pytest.mark.slow(40)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_reupload_with_last_waypoint_moved_continues_at_the_current_item(autopilot, mavsdk_gcs, tmp_path):
    items = survey(autopilot)
    k0 = first_wp(autopilot)
    with sim_for(autopilot) as sim, contextlib.ExitStack() as stack:
        gcs = mavsdk_gcs(sim) if autopilot == "px4" else None
        upload_pymavlink(sim, items) if gcs is None else gcs.upload(items)
        # MAVProxy, the pilot's ground station on ArduPilot, connected before the flight
        console = stack.enter_context(MavproxyConsole(sim, tmp_path)) if gcs is None else None
        fl = start_companion(sim)
        # two waypoints passed: the autopilot's current item (kept by the companion) is the third
        assert sim.wait_for(lambda s: s.mission.current_seq >= k0 + 2, timeout=60), fl.transcript()
        moved = moved_last(items)
        out: list = []
        if gcs is not None:
            gcs.upload(moved)
        else:   # MAVProxy `wp load` in flight (it prints the STATUSTEXT it gets while it runs)
            assert console.upload(f"wp load {write_wpl(tmp_path / 'm.txt', moved)}",
                                  expect="continuing at item", output=out) == 0
        line = fl.wait_line("the items up to it are unchanged", 10)
        assert line is not None, fl.transcript()
        t_dec = sim.now   # the items before k were passed by now (an upload on a slow link may take seconds)
        k = int(line.split("continuing at item ")[1].split(":")[0])
        assert k >= k0 + 2
        report = fl.finish(90)
        assert report.completed, report.summary()
        wps = waypoints_ned(sim, moved)
        for seq, p, r in wps:
            if seq < k:       # passed before the companion took the upload: never flown to again
                assert not came_back(sim, p, t_dec), f"item {seq} flown again:\n{fl.transcript()}"
            else:             # the rest, the moved one included
                assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p), fl.transcript())
        assert not sim.events_of("failsafe")
        # the pilot's ground station heard it
        if gcs is not None:
            assert gcs.wait_text(f"continuing at item {k}", 3), gcs.texts
        else:
            assert f"continuing at item {k}" in out[0], out[0][-1500:]


def test_reupload_changing_a_passed_item_restarts_at_the_autopilots_current_item(mavsdk_gcs):
    items = survey("px4")
    with sim_for("px4") as sim:
        gcs = mavsdk_gcs(sim)
        gcs.upload(items)
        fl = start_companion(sim)
        assert sim.wait_for(lambda s: s.mission.current_seq >= 3, timeout=60), fl.transcript()
        changed = list(items)
        la, lo = offset(15.0, -5.0)                  # item 1, passed, moved 5 m west
        changed[1] = MissionItem(1, 3, 16, param2=RADIUS, x=la, y=lo, z=items[1].z)
        gcs.upload(changed)                          # MAVSDK marks item 0 current: PX4 resets to it
        line = fl.wait_line("items before the current one changed", 10)
        assert line is not None and "restarting at item 0" in line, fl.transcript()   # MAVSDK marked item 0
        report = fl.finish(120)
        assert report.completed, report.summary()
        for seq, p, r in waypoints_ned(sim, changed):   # the whole new mission is flown again
            assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p))
        assert gcs.wait_text("restarting at item", 3), gcs.texts


@pytest.mark.wallclock   # "re-planned within 1 s": wall-clock timing is the subject (conftest.py)
@pytest.mark.reaction
@pytest.mark.slow(30)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_set_current_mid_flight_goes_to_that_item_and_skips_the_actions_between(autopilot, mavsdk_gcs, tmp_path):
    items = survey(autopilot)
    k0 = first_wp(autopilot)
    # a photo after the second waypoint: jumped over by the set-current, so skipped and listed
    items.insert(k0 + 2, MissionItem(0, 2, 203, x=1.0))
    items = [it.with_seq(i) for i, it in enumerate(items)]
    target = k0 + 4                                  # the fourth survey waypoint (30 N 0 E), set while flying
    #                                                  to the second: the second, the photo and the third skipped
    with sim_for(autopilot) as sim, contextlib.ExitStack() as stack:
        gcs = mavsdk_gcs(sim) if autopilot == "px4" else None
        upload_pymavlink(sim, items) if gcs is None else gcs.upload(items)
        console = stack.enter_context(MavproxyConsole(sim, tmp_path)) if gcs is None else None
        fl = start_companion(sim)
        assert sim.wait_for(lambda s: s.mission.current_seq >= k0 + 1, timeout=60), fl.transcript()
        n_before = len(sim.mission.set_current_log)
        if gcs is not None:
            gcs.set_current(target)                  # MAVSDK: MISSION_SET_CURRENT
        else:                                        # MAVProxy `wp set`: MAV_CMD_DO_SET_MISSION_CURRENT
            console.run(f"wp set {target}",
                        lambda s: any(q == target for _, q in s.mission.set_current_log[n_before:]), 30, 0.5)
        t_set = next(t for t, q in sim.mission.set_current_log[n_before:] if q == target)
        line = fl.wait_line(f"go to item {target}: re-planned in", 5)
        assert line is not None, fl.transcript()
        # re-planned within 1 s of the autopilot reporting it (PX4 reports MISSION_CURRENT at 1 Hz)
        t_line = next(t for t, l in fl.lines if f"go to item {target}: re-planned in" in l)
        t_line_sim = t_line + fl.t0 - sim._t0
        assert t_line_sim - t_set <= (1.0 if autopilot == "ardupilot" else 1.0 + 1.0), (t_line_sim - t_set)
        report = fl.finish(90)
        assert report.completed, report.summary()
        wps = {seq: (p, r) for seq, p, r in waypoints_ned(sim, items)}
        p, r = wps[target]
        assert closest_approach(sim, p) <= r
        skipped_wp, r_skip = wps[k0 + 3]            # between the present target and k: not flown to
        assert np.min(np.linalg.norm(path_after(sim, t_set + 1.0)[:, 1:] - skipped_wp, axis=1)) > r_skip
        assert any("DO_DIGICAM_CONTROL" in s and "skipped" in s for s in report.skipped_actions), report.skipped_actions
        assert not sim.photos()                      # the skipped photo was not taken
        assert "DO_DIGICAM_CONTROL" in line


def test_current_item_follows_each_pass_and_auto_resumes_there(mavsdk_gcs):
    items = survey("px4")
    with sim_for("px4") as sim:
        mavsdk_gcs(sim).upload(items)
        fl = start_companion(sim)
        assert sim.wait_for(lambda s: s.mission.current_seq >= 4, timeout=60), fl.transcript()
        sim.pilot_set_mode("AUTO.MISSION")            # the pilot takes the autopilot's own mission mode
        t_switch = sim.now
        report = fl.finish(20)
        assert not report.completed and "left offboard" in report.stop_reason
        assert sim.wait_for(lambda s: s.mode == "AUTO.RTL" or not s.armed, timeout=60), sim.mode
        wps = waypoints_ned(sim, items)
        path = sim.flown_path()
        log = sim.mission.set_current_log
        for seq, p, r in wps:
            if seq >= 4:
                break
            d = np.linalg.norm(path[:, 1:] - p, axis=1)
            t_pass = path[int(np.argmin(d)), 0]           # the vehicle's closest approach
            # MISSION_CURRENT moved on to the next item within 1 s of the pass
            assert any(q == seq + 1 and abs(t - t_pass) <= 1.0 for t, q in log), (seq, t_pass, log)
        # AUTO went on at the current item: the passed waypoints were not flown again
        reached = [q for t, q, _ in sim.mission_reached if t > t_switch]
        assert reached and min(reached) >= 4, sim.mission_reached
        for seq, p, r in wps:
            if seq < 4:
                assert not came_back(sim, p, t_switch), seq


@pytest.mark.parametrize("autopilot,pilot_mode", [("px4", "POSCTL"), ("ardupilot", "POSHOLD")])
def test_a_takeover_is_never_taken_for_the_missions_end(autopilot, pilot_mode, monkeypatch):
    """The stream sees the pilot's mode first and tells the app; the flight loop, woken by the
    stream's end, must not take that end for the mission's and fly the end action (RTL) against
    the pilot. The app's stop handling is made slow here, as a loaded CPU once made it (a PX4
    vehicle in AUTO.RTL 2 s after the pilot's POSCTL): the race then shows every time."""
    from companion.flight.app import Companion
    halt = Companion._halt

    def slow_halt(self, why):
        clock.sleep(0.3)
        halt(self, why)

    monkeypatch.setattr(Companion, "_halt", slow_halt)
    with pilot_takes_over(autopilot, pilot_mode, upload_pymavlink) as (sim, fl, report, t_switch):
        assert not report.completed and "left offboard/guided" in report.stop_reason, report.summary()
        assert not any("mission done" in l for _, l in fl.lines), fl.transcript()
        assert_the_pilot_keeps_control(sim, pilot_mode, t_switch)


# the pilot's pause: PX4 HOLD (QGC's Pause), ArduCopter LOITER and BRAKE (QGC's Pause on ArduCopter)
@pytest.mark.parametrize("autopilot,hold", [("px4", "AUTO.LOITER"), ("ardupilot", "LOITER"), ("ardupilot", "BRAKE")])
def test_pause_then_resume_flies_on_from_the_current_target(autopilot, hold):
    items = survey(autopilot)
    k0 = first_wp(autopilot)
    items.insert(k0 + 1, MissionItem(0, 2, 203, x=1.0))   # a photo after the first waypoint
    items = [it.with_seq(i) for i, it in enumerate(items)]
    follow = 6 if autopilot == "px4" else 4
    with sim_for(autopilot) as sim:
        upload_pymavlink(sim, items)
        fl = start_companion(sim)
        assert sim.wait_for(lambda s: s.mission.current_seq >= k0 + 3, timeout=60), fl.transcript()
        photos = len(sim.photos())
        assert photos == 1
        sim.pilot_set_mode(hold)                       # QGC's Pause
        t_pause = sim.now
        assert fl.wait_line("paused by the pilot", 3), fl.transcript()
        clock.sleep(3.0)
        held = sim.vehicle.position.copy()
        assert fl.thread.is_alive()
        # PX4 takes OFFBOARD only while setpoints arrive: the companion streams the present position
        if autopilot == "px4":
            assert sim.offboard_signal_ok()
        with Gcs(sim.url("gcs")) as g:                 # the pilot selects offboard/guided again
            g.wait_heartbeat()
            assert g.set_mode(follow) == 0
        t_resume = sim.now
        assert fl.wait_line("resumed: flying on to item", 3), fl.transcript()
        report = fl.finish(90)
        assert report.completed and report.pauses == 1, report.summary()
        for seq, p, r in waypoints_ned(sim, items):
            if seq < k0 + 3:
                assert not came_back(sim, p, t_resume), seq     # nothing passed is flown again
            else:
                assert closest_approach(sim, p) <= r, seq
        assert len(sim.photos()) == photos            # the photo was not taken again
        # while paused the vehicle held where the pilot stopped it
        p = sim.flown_path()
        still = p[(p[:, 0] > t_pause + 2.0) & (p[:, 0] < t_resume)]
        assert np.max(np.linalg.norm(still[:, 1:] - held, axis=1)) < 1.0
        assert not sim.events_of("failsafe")


@pytest.mark.parametrize("forwarding", [True, False])
def test_the_companions_statustext_reaches_the_gcs_only_where_the_autopilot_forwards(forwarding, mavsdk_gcs):
    # a mission the companion refuses (a NAV_SPLINE_WAYPOINT-free but unflyable one: 0 N 0 E) is
    # reported to the pilot's ground station; PX4 passes it on only with forwarding on
    items = short_mission("px4")
    la, lo = 0.0, 0.0
    items[1] = MissionItem(1, 3, 16, param2=2.0, x=la, y=lo, z=5.0)
    with sim_for("px4", forwarding=forwarding) as sim:
        gcs = mavsdk_gcs(sim)
        gcs.upload(items)
        fl = start_companion(sim, mission_wait_s=4.0)
        assert fl.wait_line("mission refused", 15), fl.transcript()
        text = gcs.wait_text("mission refused", 3)
        if forwarding:
            assert text is not None, gcs.texts
        else:
            assert text is None and not [t for _, t in gcs.texts if "mission" in t], gcs.texts
        fl.finish(20)


@pytest.mark.slow(210)
@pytest.mark.wallclock   # link loss: the wall clock (conftest.py)
@pytest.mark.endurance   # it must complete, no reaction time is measured: runs beside the CPU-bound pass (.ci/test)
def test_a_three_minute_mission_over_a_link_losing_20_percent_each_way_completes():
    # a lawnmower of four 190 m lines 50 m apart: about 200 s of flight
    legs = ((190.0, 0.0), (190.0, 50.0), (0.0, 50.0), (0.0, 100.0), (190.0, 100.0), (190.0, 150.0), (0.0, 150.0))
    items = short_mission("px4", legs=legs, end=0)
    from companion.sim import LinkFaults
    with sim_for("px4", seed=3) as sim:
        upload_pymavlink(sim, items)
        sim.link("onboard").set_faults(to_peer=LinkFaults(drop=0.2, seed=21), from_peer=LinkFaults(drop=0.2, seed=22))
        fl = start_companion(sim)
        report = fl.finish(330)
        assert report.completed and not report.failsafe_seen, report.summary() + "\n" + fl.transcript()[-3000:]
        flown = [s.t for s in list(sim.history) if s.mode == "OFFBOARD" and np.linalg.norm(s.velocity) > 0.3]
        assert flown[-1] - flown[0] >= 180.0, flown[-1] - flown[0]
        for seq, p, r in waypoints_ned(sim, items):
            assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p))
        assert not sim.events_of("failsafe")
        link = sim.link("onboard")
        for pipe in (link.to_peer, link.from_peer):      # the loss really was 20 % each way
            assert pipe.delivered > 5_000 and 0.18 < pipe.dropped / (pipe.dropped + pipe.delivered) < 0.22
        # the autopilot's current item was kept in step despite the loss: it ended on the last waypoint
        assert sim.mission.current_seq == len(items) - 1, sim.mission.set_current_log[-5:]


def test_a_vehicle_already_flying_is_not_taken_over_until_the_pilot_selects_offboard(autopilot):
    # the service restarted in the air: the vehicle holds in the pilot's mode until they choose
    hold, control = ("AUTO.LOITER", "OFFBOARD") if autopilot == "px4" else ("BRAKE", "GUIDED")   # the companion's hold
    items = short_mission(autopilot, legs=((25.0, 0.0), (25.0, 20.0)))
    with sim_for(autopilot, seed=4) as sim:
        upload_pymavlink(sim, items)
        first = start_companion(sim)
        assert sim.wait_for(lambda s: s.mode == control and s.vehicle.position[2] < -3.0, timeout=90), \
            (sim.mode, sim.vehicle.position, first.transcript())
        first.app.stop("restart")
        first.finish(10)
        assert sim.wait_for(lambda s: s.mode == hold and s.armed, timeout=5), (sim.mode, first.transcript())
        second = start_companion(sim)
        assert second.wait_line("already flying", 20), second.transcript()
        n_modes = len(sim.events_of("mode"))
        clock.sleep(3.0)
        assert sim.mode == hold and len(sim.events_of("mode")) == n_modes, sim.events_of("mode")
        assert [s for s in list(sim.setpoints)[-20:] if s.mode == hold], "no setpoints while waiting"
        sim.pilot_set_mode(control)
        report = second.finish(90)
        assert report.completed, report.summary() + "\n" + second.transcript()
        for seq, p, r in waypoints_ned(sim, items):
            assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p))


def test_ardupilot_rewriting_its_home_item_at_arming_is_no_edit():
    """ArduPilot's item 0 is home, which it sets again where it arms (from its estimate, so it
    moves by centimetres): the periodic re-download sees item 0 changed. That is no edit of the
    mission: no re-plan, no restart (a restart would fly the done camera items again), as on
    ArduPilot SITL, where this restart happened once a flight before the fix."""
    items = short_mission("ardupilot", legs=SURVEY)
    items.insert(3, MissionItem(0, 2, 203, x=1.0))      # a photo after the first survey waypoint
    items = [it.with_seq(i) for i, it in enumerate(items)]
    with sim_for("ardupilot") as sim:
        upload_pymavlink(sim, items)
        home_before = sim.mission.readback(0, as_int=True)
        fl = start_companion(sim)
        report = fl.finish(120)
        assert report.completed, report.summary()
        home_after = sim.mission.readback(0, as_int=True)
        assert not home_after.same_as(home_before)       # the autopilot did rewrite its home item
        assert not any("new mission detected" in l or "restarting at item" in l for _, l in fl.lines), fl.transcript()
        assert len(sim.photos()) == 1, sim.photos()


def _fly_and_upload_moved_last(sim, items):
    """The companion flying `items` (PX4), then an upload with the last waypoint moved, mid-flight."""
    upload_pymavlink(sim, items)
    fl = start_companion(sim)
    assert sim.wait_for(lambda s: s.mission.current_seq >= 3, timeout=60), fl.transcript()
    upload_pymavlink(sim, moved_last(items))
    return fl


def test_a_replan_that_overruns_its_hand_over_plans_again_and_the_vehicle_flies_on(monkeypatch):
    """A busy computer: the first re-plan of an in-flight upload takes longer than its hand-over
    lead. The old plan is still being flown, so the companion plans again from its state at a
    later hand-over; it must not stop the moving vehicle at the last setpoint (on ArduPilot SITL
    that braked a 5 m/s vehicle towards a point behind it, and the stray limit stopped the flight)."""
    from companion.flight.app import Companion
    make = Companion._make_plan
    slowed = []

    def slow_make(self, m, **kw):
        out = make(self, m, **kw)
        if kw.get("start_velocity") is not None and not slowed:
            slowed.append(clock.monotonic())
            clock.sleep(0.8)                     # planning "took" 0.8 s more than it did
        return out

    monkeypatch.setattr(Companion, "_make_plan", slow_make)
    items = survey("px4")
    with sim_for("px4") as sim:
        fl = _fly_and_upload_moved_last(sim, items)
        line = fl.wait_line("planning again for a hand-over", 10)
        assert line is not None, fl.transcript()
        report = fl.finish(90)
        assert report.completed, report.summary()
        assert fl.wait_line("continuing at item", 1) is not None, fl.transcript()
        for seq, p, r in waypoints_ned(sim, moved_last(items)):
            assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p))
        # the vehicle flew on through the overrun: no braking to a stop around it
        path = sim.flown_path()
        t_slow = slowed[0] - sim._t0                 # (the flown path's clock is the simulator's)
        near = path[(path[:, 0] >= t_slow - 0.5) & (path[:, 0] <= t_slow + 2.0)]
        speed = np.linalg.norm(np.diff(near[:, 1:3], axis=0), axis=1) / np.diff(near[:, 0])
        assert speed.min() > 1.0, speed.min()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_pilot_arms_and_the_companion_flies_the_mission(autopilot):
    """Without --arm the companion waits for the pilot's arming. Then it flies, on ArduPilot too,
    where a landed vehicle in GUIDED ignores setpoints until a NAV_TAKEOFF (on SITL the setpoint
    climbed away from the vehicle on the ground and the stray limit stopped the flight)."""
    items = survey(autopilot)
    with sim_for(autopilot) as sim:
        upload_pymavlink(sim, items)
        fl = start_companion(sim, arm=False)
        assert fl.wait_line("waiting for the pilot to arm", 20), fl.transcript()
        clock.sleep(1.0)
        assert not sim.armed
        with Gcs(sim.url("gcs")) as g:                 # the pilot arms from the ground station
            g.wait_heartbeat()
            assert g.command(400, 1.0) == 0            # MAV_CMD_COMPONENT_ARM_DISARM
        report = fl.finish(90)
        assert report.completed, report.summary()
        for seq, p, r in waypoints_ned(sim, items):
            assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p))


def test_an_empty_ardupilot_mission_is_waited_for_not_refused():
    """ArduPilot's empty mission still has item 0 (home): that is no mission yet, not an error
    (on SITL it was refused at error severity and stayed in the report of the flight that came)."""
    with sim_for("ardupilot") as sim:
        fl = start_companion(sim, arm=False)
        assert fl.wait_line("the vehicle has no mission: waiting for an upload", 20), fl.transcript()
        upload_pymavlink(sim, survey("ardupilot"))
        assert fl.wait_line("planned", 20), fl.transcript()
        fl.app.stop()
        report = fl.finish(10)
        assert not report.errors, report.errors
        assert not any("refused" in l for _, l in fl.lines), fl.transcript()


def test_a_moving_state_that_cannot_be_braked_is_planned_again_from_a_later_one(monkeypatch):
    """ArduPilot SITL: near 10 m/s and still accelerating at 1 m/s^3 no brake keeps the limits, and
    an in-flight upload was refused with a hold. The old plan is still good to fly: the companion
    plans again from a later state of it."""
    from companion.flight import app as app_module
    from companion.flight.planning import HandOverError
    real = app_module.plan_route
    refused = []

    def first_refused(*a, **kw):
        if kw.get("start_velocity") is not None and not refused:
            refused.append(1)
            raise HandOverError("cannot hand over to the new plan: the vehicle cannot come to rest within the "
                                "limits from this start state.")
        return real(*a, **kw)

    monkeypatch.setattr(app_module, "plan_route", first_refused)
    items = survey("px4")
    with sim_for("px4") as sim:
        fl = _fly_and_upload_moved_last(sim, items)
        assert fl.wait_line("Planning again for a hand-over", 10) is not None, fl.transcript()
        assert fl.wait_line("continuing at item", 5) is not None, fl.transcript()
        report = fl.finish(90)
        assert report.completed and not report.errors, report.summary()
        for seq, p, r in waypoints_ned(sim, moved_last(items)):
            assert closest_approach(sim, p) <= r, (seq, closest_approach(sim, p))
