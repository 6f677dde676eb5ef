"""The mission's actions, loops and geofence end to end, against the simulated autopilot and real
GCS clients (MAVSDK's geofence plugin, MAVProxy's `fence load`).

The photo positions (CAMERA_FEEDBACK) are checked once the simulator has a camera; here the
checks are on what the autopilot received: which command, when, and where the vehicle was then
(ground truth from the simulator's own history), and that its COMMAND_ACK ends the retries.
"""
from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import pytest
from conftest import (
    assert_flew,
    assert_not_moved,
    MavproxyConsole,
    offset,
    shared_file,
    short_mission,
    sim_for,
    start_companion,
    waypoints_ned,
)

from companion import clock
from companion.mission.model import MissionItem
from companion.sim.gcs import Gcs


def _upload(sim, items, mission_type=0):
    with Gcs(sim.url("gcs")) as g:
        g.wait_heartbeat()
        res = g.upload(items, mission_type=mission_type)
    assert res.accepted, res.result


def test_camera_items_reach_the_autopilot_when_their_waypoint_is_passed(autopilot):
    base = short_mission(autopilot, legs=((12.0, 0.0), (12.0, 10.0), (0.0, 10.0)))
    k = 2 if autopilot == "ardupilot" else 1          # first waypoint after the takeoff
    frame = 2 if autopilot == "px4" else 3            # PX4 wants DO items in MAV_FRAME_MISSION
    items = base[:k + 1] + [MissionItem(0, frame, 206, param1=25.0, param3=1.0)] + base[k + 1:k + 3] \
        + [MissionItem(0, frame, 206, param1=0.0, param3=1.0)] + base[k + 3:]
    items = [it.with_seq(i) for i, it in enumerate(items)]
    with sim_for(autopilot) as sim:
        _upload(sim, items)
        report = start_companion(sim).finish(90)
        assert_flew(sim, items, report)
        acks = [(t, r) for t, c, r in sim.command_acks if c == 206]
        path = sim.flown_path()
    wps = {seq: p for seq, p, _ in waypoints_ned(sim, items)}
    # one command each (the sim's answer, even a refusal, ends the retries), in order, at the places
    assert len(acks) == 2, sim.command_acks
    for (t, _), before in zip(acks, (k, k + 3)):
        where = path[np.argmin(np.abs(path[:, 0] - t)), 1:]
        assert np.linalg.norm(where - wps[before]) < 3.0, (before, where, wps[before])
    got = [a for a in report.actions if a.name == "DO_SET_CAM_TRIGG_DIST"]
    assert [a.seq for a in got] == [k + 1, k + 4] and all(a.attempts == 1 for a in got)
    assert all(a.result in ("ACCEPTED", "UNSUPPORTED", "DENIED") for a in got)


def _cmac_scaled(repeat: int, scale: float = 0.12):
    """The shared CMAC circuit shrunk about its takeoff point (a lap of ~60 m) with a finite DO_JUMP."""
    from companion.mission.files import read_mission
    m = read_mission(shared_file("missions/ardupilot_cmac_copter_circuit.txt"))
    lat0, lon0 = m.items[1].x, m.items[1].y
    out = []
    for it in m.items:
        if it.command == 177:
            out.append(replace(it, param2=float(repeat)))
        elif it.seq > 0 and it.frame == 3:
            out.append(replace(it, x=lat0 + (it.x - lat0) * scale, y=lon0 + (it.y - lon0) * scale, z=6.0))
        else:
            out.append(it)
    return m, out


@pytest.mark.slow(26)
def test_cmac_circuit_with_a_finite_jump_flies_every_lap():
    m, items = _cmac_scaled(repeat=1)
    home = m.items[0]
    with sim_for("ardupilot", origin=(home.x, home.y, home.z)) as sim:
        _upload(sim, items)
        report = start_companion(sim).finish(150)
        assert report.completed, report.summary()
        path = sim.flown_path()
    lap = [2, 3, 4, 5]
    got = [w.seq for w in report.waypoints]
    assert got == [1] + lap * 2, got                 # two laps of the circuit, in order
    assert report.all_reached
    # ground truth: each corner passed twice, the passes a lap apart
    for seq, p, r in waypoints_ned(sim, items):
        if seq not in (3, 4):
            continue
        d = np.linalg.norm(path[:, 1:] - p, axis=1)
        near = path[d < r, 0]
        assert len(near) and near.max() - near.min() > 10.0, (seq, "passed only once")


def test_mavsdk_geofence_that_cuts_the_mission_is_refused_and_the_vehicle_not_moved(mavsdk_gcs):
    items = short_mission("px4", legs=((12.0, 0.0), (12.0, 10.0)))
    with sim_for("px4") as sim:
        gcs = mavsdk_gcs(sim)
        # an inclusion polygon that stops 4 m short of the waypoint at 12 m north
        corners = [offset(-6, -6), offset(8, -6), offset(8, 16), offset(-6, 16)]
        gcs.upload_geofence([corners])
        assert len(sim.mission.other_types[1]) == 4
        gcs.upload(items)
        fl = start_companion(sim, mission_wait_s=6.0)
        report = fl.finish(40)
        assert_not_moved(sim)
    err = next((e for e in report.errors if "geofence" in e), None)
    assert err and "inclusion polygon (fence items 0-3)" in err, (report.errors, fl.transcript())
    assert "not moved" in report.stop_reason


@pytest.mark.wallclock   # the MAVProxy upload must land mid-flight, and the 2 s is a reaction time (conftest: Clock)
@pytest.mark.reaction
@pytest.mark.slow(12)
def test_mavproxy_fence_load_mid_flight_is_rechecked_within_2_s_and_holds(tmp_path):
    items = short_mission("ardupilot", alt=6.0, legs=((25.0, 0.0), (25.0, 25.0), (0.0, 25.0)))
    with sim_for("ardupilot") as sim, contextlib.ExitStack() as stack:
        _upload(sim, items)
        # the pilot's ground station, connected before the flight
        console = stack.enter_context(MavproxyConsole(sim, tmp_path))
        fl = start_companion(sim)
        assert sim.wait_for(lambda s: s.mode == "GUIDED" and s.vehicle.position[2] < -4.0
                            and np.hypot(*s.vehicle.position[:2]) > 3.0, timeout=60), fl.transcript()
        # MAVProxy's legacy fence file: return point, the polygon, the closing point; it cuts off (25, 25)
        pts = [offset(0, 0), offset(-8, -8), offset(32, -8), offset(32, 12), offset(-8, 12), offset(-8, -8)]
        fence = tmp_path / "fence.txt"
        fence.write_text("".join(f"{la:.7f} {lo:.7f}\n" for la, lo in pts))
        assert console.upload(f"fence load {fence}") == 0
        t_up = sim.now
        assert sim.wait_for(lambda s: s.mode == "BRAKE", timeout=6), fl.transcript()   # ArduPilot's hold
        t_hold = sim.now
        report = fl.finish(20)
    assert [it.command for it in sim.mission.other_types[1]][:2] == [5000, 5001]
    assert t_hold - t_up < 2.0, (t_hold - t_up, fl.transcript())
    assert "new geofence" in report.stop_reason and not report.completed


def test_roi_turns_the_vehicle_to_face_it_while_the_path_stays():
    import threading
    base = short_mission("px4", legs=((15.0, 0.0), (15.0, 15.0), (0.0, 15.0)))
    roi_lat, roi_lon = offset(30.0, -10.0)
    items = base[:1] + [MissionItem(0, 3, 195, x=roi_lat, y=roi_lon, z=0.0)] + base[1:4] \
        + [MissionItem(0, 2, 197)] + base[4:]
    items = [it.with_seq(i) for i, it in enumerate(items)]
    samples = []
    with sim_for("px4") as sim:
        _upload(sim, items)
        done = threading.Event()

        def watch():
            while not done.is_set():
                samples.append((sim.now, sim.vehicle.position.copy(), float(sim.vehicle.yaw)))
                clock.sleep(0.05)
        th = threading.Thread(target=watch, daemon=True)
        th.start()
        report = start_companion(sim).finish(90)
        done.set()
        th.join(2)
        assert_flew(sim, items, report)
        acks = {c: t for t, c, r in sim.command_acks if c in (195, 197)}
    assert set(acks) == {195, 197}, sim.command_acks
    roi = np.array(waypoints_ned(sim, [MissionItem(0, 3, 16, x=roi_lat, y=roi_lon, z=0.0)])[0][1][:2])
    errs = []
    for t, p, yaw in samples:
        if acks[195] + 3.0 <= t <= acks[197]:
            want = np.arctan2(roi[1] - p[1], roi[0] - p[0])
            errs.append(abs((yaw - want + np.pi) % (2 * np.pi) - np.pi))
    assert len(errs) > 40
    assert np.degrees(max(errs)) < 5.0, np.degrees(max(errs))


def test_a_new_upload_mid_flight_does_not_send_done_actions_again():
    base = short_mission("px4", legs=((15.0, 0.0), (15.0, 15.0), (0.0, 15.0)))
    items = base[:2] + [MissionItem(0, 2, 206, param1=25.0, param3=1.0)] + base[2:4] \
        + [MissionItem(0, 2, 206, param1=0.0, param3=1.0)] + base[4:]
    items = [it.with_seq(i) for i, it in enumerate(items)]
    with sim_for("px4") as sim:
        _upload(sim, items)
        fl = start_companion(sim)
        assert sim.wait_for(lambda s: any(c == 206 for _, c, _ in s.command_acks), timeout=60), fl.transcript()
        # the pilot moves the last waypoint: same items otherwise, a new plan from where the vehicle is
        la, lo = offset(0.0, 20.0)
        moved = [replace(it, x=la, y=lo) if it.seq == 4 else it for it in items]
        _upload(sim, moved)
        report = fl.finish(90)
        # the re-plan flies from where the vehicle is back into the new mission: that connection is
        # not a drawn line, so the flown-corridor check does not apply to this flight
        assert_flew(sim, moved, report, corridor_bound=None)
        sent = [(t, r) for t, c, r in sim.command_acks if c == 206]
    assert report.replans >= 1, fl.transcript()
    assert len(sent) == 2, sent                 # item 2 once (before the re-plan), item 5 once (after it)
    assert [a.seq for a in report.actions] == [2, 5]
