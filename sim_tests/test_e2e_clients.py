"""Real ground stations upload, the companion downloads, plans and flies (offboard / guided).

Checks use the simulator's ground truth: the flown path passes every waypoint within its
acceptance radius, the RMS distance between setpoints and the real vehicle is bounded, no
failsafe, and the vehicle ends in the mode the mission's last item asks for.
"""
from __future__ import annotations

from conftest import (
    assert_flew,
    mavproxy_wp_load,
    shared_file,
    short_mission,
    sim_for,
    start_companion,
    waypoints_ned,
    write_wpl,
)


def test_mavsdk_upload_while_companion_waits_then_flies(autopilot, mavsdk_gcs):
    items = short_mission(autopilot)
    with sim_for(autopilot) as sim:
        gcs = mavsdk_gcs(sim)
        fl = start_companion(sim)
        assert fl.wait_line("upload", 20), fl.transcript()   # "waiting for an upload" (ArduPilot: home only)
        gcs.upload(items)
        report = fl.finish(60)
        out = assert_flew(sim, items, report)
        print(f"{autopilot}: truth RMS {out['rms']:.3f} m, companion says {out['reported_rms']:.3f} m")
        assert fl.wait_line("mission", 1)


def test_mavproxy_wp_load_then_companion_flies(autopilot, tmp_path):
    items = short_mission(autopilot, legs=((8.0, 6.0), (0.0, 12.0)), end=21)   # ends with LAND
    with sim_for(autopilot) as sim:
        assert mavproxy_wp_load(sim, write_wpl(tmp_path / "m.txt", items), tmp_path) == 0
        if autopilot == "ardupilot":
            assert sim.mission.count == len(items)
        report = fl_report = start_companion(sim).finish(60)
        assert_flew(sim, items, fl_report, end_modes=("AUTO.LAND", "LAND"))
        assert report.end_action == "land"
        # and it really lands and disarms
        assert sim.wait_for(lambda s: s.vehicle.landed and not s.armed, timeout=20)


def test_mavsdk_imports_real_qgc_plan_and_companion_flies_it(mavsdk_gcs):
    plan = shared_file("missions/qgroundcontrol_sample.plan")
    # a tuned airframe (faster than PX4's defaults) keeps this 50 m mission under a minute; the
    # companion reads these parameters and must plan within them
    fast = {"MPC_Z_VEL_MAX_UP": 6.0, "MPC_ACC_UP_MAX": 6.0, "MPC_ACC_HOR_MAX": 8.0, "MPC_TKO_SPEED": 6.0}
    with sim_for("px4", origin=(47.3977507, 8.5456075, 488.93), params=fast) as sim:
        gcs = mavsdk_gcs(sim)
        items = gcs.upload_plan(plan)
        assert sim.mission.count == len(items) == 6
        fl = start_companion(sim)
        report = fl.finish(120)
        assert_flew(sim, items, report)
        alt = -min(p[3] for p in sim.flown_path())
        assert 48.0 < alt < 53.0                       # the plan's 50 m
        assert len(waypoints_ned(sim, items)) == 3


def test_real_plan_with_survey_is_downloaded_and_planned(mavsdk_gcs):
    plan = shared_file("missions/qgroundcontrol_sample_with_survey.plan")
    with sim_for("px4", origin=(47.3977507, 8.5456075, 488.93)) as sim:
        gcs = mavsdk_gcs(sim)
        items = gcs.upload_plan(plan)
        fl = start_companion(sim, arm=False)
        assert fl.wait_line("planned", 20), fl.transcript()
        assert fl.wait_line(f"mission {len(items)} items", 1)
        fl.app.stop()
        fl.finish(10)
        assert not sim.armed and not sim.events_of("airborne")
