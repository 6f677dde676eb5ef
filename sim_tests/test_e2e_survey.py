"""The shared survey (the one real PX4 flew, ../shared/data/px4-sitl/survey-px4.txt: take-off,
QGroundControl's survey with its camera items, RTL), uploaded by real ground-station clients
and flown by the companion in offboard, against the simulator's own AUTO flight of it.

What a pilot checks, each against AUTO flying the same file on the same simulated airframe:
- the photos (the simulator's camera: CAMERA_TRIGGER / CAMERA_FEEDBACK) lie on the drawn path,
  25 m apart (+-10 %) along each survey line, as many as AUTO takes (+-1), after the same
  DO_SET_CAM_TRIGG_DIST sequence. (This survey leaves the trigger on through its 25 m crossings
  between lines - no DO_SET_CAM_TRIGG_DIST 0 there - so AUTO too takes a photo on a crossing;
  the photos are therefore checked against the whole drawn path, their spacing on the lines.)
- first to last survey waypoint no slower than AUTO (entry into each 2 m acceptance radius);
- the flight itself passes assert_flew (every waypoint, the drawn lines, no failsafe);
- the heading at every survey waypoint is AUTO's choice within 10 deg (issue 18): AUTO's rule
  (the simulator's AUTO heading logic: towards the current waypoint from where the vehicle is,
  within MPC_YAWRAUTO_MAX / _ACC) run along the companion's own flown track.
"""
from __future__ import annotations

import numpy as np
import pytest
from conftest import (
    FLOWN_CORRIDOR_M,
    assert_flew,
    mavproxy_wp_load,
    shared_file,
    sim_for,
    start_companion,
    waypoints_ned,
)

from companion.logs.reader import read_mission
from companion.sim.auto_mission import AutoConfig, AutoMission
from companion.sim.calibration import entry_times, flight_figures, fly_mission

ORIGIN = (47.397742, 8.545594, 489.4)   # the SITL flights' home
# a quicker climb to the survey's 50 m (both flights alike) keeps each test near a minute
FAST_CLIMB = {"MPC_Z_V_AUTO_UP": 6.0, "MPC_Z_VEL_MAX_UP": 6.0, "MPC_ACC_UP_MAX": 6.0, "MPC_TKO_SPEED": 6.0}
TRIGG_DIST = 206
SPACING, SPACING_TOL = 25.0, 0.10


def survey_items():
    return read_mission(shared_file("px4-sitl/survey-px4.txt")).items


def survey_lines(sim, items):
    """The drawn survey lines: runs of consecutive waypoints at the same latitude (QGC's lines run
    east-west here), as NED segments."""
    wps = waypoints_ned(sim, items)
    lats = {it.seq: it.x for it in items}
    lines, run = [], [wps[0]]
    for prev, cur in zip(wps, wps[1:]):
        if abs(lats[cur[0]] - lats[prev[0]]) < 1e-7:
            run.append(cur)
        else:
            lines.append(run)
            run = [cur]
    lines.append(run)
    return [[p for _, p, _ in run] for run in lines if len(run) >= 2]


def distance_to_lines(p, lines) -> float:
    best = np.inf
    for run in lines:
        for a, b in zip(run, run[1:]):
            d = b - a
            u = np.clip(np.dot(p - a, d) / np.dot(d, d), 0.0, 1.0)
            best = min(best, float(np.linalg.norm(p - (a + u * d))))
    return best


def first_to_last(t, track, sim, items) -> float:
    pts = [p[:2] for _, p, _ in waypoints_ned(sim, items)]
    e = entry_times(t, track, pts, 2.0)
    assert e[0] is not None and e[-1] is not None, e
    return e[-1] - e[0]


@pytest.fixture(scope="module")
def auto_flight():
    """The simulator's AUTO.MISSION flying the file (simulated time: seconds of CPU)."""
    items = survey_items()
    sim, t, track = fly_mission("px4", items, ORIGIN, params=FAST_CLIMB, timeout=300.0)
    cmds = [p[0] for _, c, p, _ in sim.vehicle_commands if c == TRIGG_DIST]
    return dict(sim=sim, photos=sim.photos(), trigg=cmds, span=first_to_last(t, track, sim, items),
                command_times=[t for t, c, _, _ in sim.vehicle_commands if c == TRIGG_DIST])


def check_photos(shots, sim, items, auto_photos, command_times):
    """shots: [(t, NED)]; command_times: when the camera got each DO_SET_CAM_TRIGG_DIST (a new
    distance starts with a photo on the spot, as PX4's trigger does, so that gap is not 25 m)."""
    photos = [p for _, p in shots]
    on_command = [any(0.0 <= t - tc <= 0.5 for tc in command_times) for t, _ in shots]
    assert len(photos) >= 4, f"only {len(photos)} photos"
    assert abs(len(photos) - len(auto_photos)) <= 1, (len(photos), len(auto_photos))
    drawn = [[p for _, p, _ in waypoints_ned(sim, items)]]
    off = [distance_to_lines(p, drawn) for p in photos]
    assert max(off) <= FLOWN_CORRIDOR_M, f"a photo {max(off):.1f} m off the drawn path"
    # spacing along each survey line (consecutive photos both on the same line)
    lines = survey_lines(sim, items)
    line_of = [next((k for k, run in enumerate(lines) if distance_to_lines(p, [run]) <= FLOWN_CORRIDOR_M), -1)
               for p in photos]
    gaps = [float(np.linalg.norm(b - a)) for a, b, la, lb, cmd in zip(photos, photos[1:], line_of, line_of[1:],
                                                                      on_command[1:]) if la == lb >= 0 and not cmd]
    assert gaps, "no two photos on one line"
    assert all(abs(g - SPACING) <= SPACING_TOL * SPACING for g in gaps), [round(g, 1) for g in gaps]


HEADING_TOL_DEG = 10.0


def assert_heading_as_auto(sim, items):
    """The vehicle's heading at each waypoint's closest approach against AUTO's rule run along
    the same flown track (the heading AUTO would have chosen on this flight). The track is the
    autopilot's estimate, as PX4's own rule reads it: near a waypoint the bearing to it turns
    fast, and the estimate's wander about the truth (tenths of a metre, as EKF2's) would turn it."""
    hist = [s for s in list(sim.history) if s.armed]
    t = np.array([s.t for s in hist])
    pos = np.array([s.est_position for s in hist])
    yaw = np.unwrap([s.yaw for s in hist])
    rule = AutoMission(items, sim.origin, tuple(sim.home_ned), AutoConfig.from_params("px4", sim.params),
                       vehicle_pos=tuple(pos[0]), vehicle_yaw=float(yaw[0]))
    ref = [rule.yaw_sp]
    for k in range(1, len(t)):
        rule.step(float(t[k] - t[k - 1]), tuple(pos[k]), (0.0, 0.0, 0.0))
        ref.append(rule.yaw_sp)
    w = np.array([p for _, p, _ in waypoints_ned(sim, items)])
    ours = flight_figures(t, pos, t, yaw, np.zeros(len(t)), w, 2.0).headings
    auto = flight_figures(t, pos, t, np.unwrap(ref), np.zeros(len(t)), w, 2.0).headings
    off = [abs((a - b + 180.0) % 360.0 - 180.0) for a, b in zip(ours, auto)]
    assert len(off) == len(w) and max(off) <= HEADING_TOL_DEG, [round(x, 1) for x in off]


def fly_companion(sim, items, auto_flight):
    report = start_companion(sim).finish(240)
    assert_flew(sim, items, report)
    assert_heading_as_auto(sim, items)
    path = sim.flown_path()
    check_photos(sim.photos(), sim, items, auto_flight["photos"],
                 [t for t, c, _ in sim.command_acks if c == TRIGG_DIST])
    by_seq = {it.seq: it for it in items}
    sent = [by_seq[a.seq].param1 for a in report.actions if a.name == "DO_SET_CAM_TRIGG_DIST" and a.ok]
    assert sent == auto_flight["trigg"] == [25.0, 25.0, 25.0, 0.0], (sent, auto_flight["trigg"])
    ours = first_to_last(path[:, 0], path[:, 1:], sim, items)
    assert ours <= auto_flight["span"], f"companion {ours:.1f} s vs AUTO {auto_flight['span']:.1f} s"
    return report


def test_the_autopilots_own_auto_flight_is_the_reference(auto_flight):
    """The baseline itself behaves like real PX4's AUTO on this file (calibrated separately)."""
    items = survey_items()
    sim = auto_flight["sim"]
    check_photos(auto_flight["photos"], sim, items, auto_flight["photos"], auto_flight["command_times"])
    assert auto_flight["trigg"] == [25.0, 25.0, 25.0, 0.0]


def test_survey_uploaded_by_mavsdk_is_flown_with_its_photos(mavsdk_gcs, auto_flight):
    items = survey_items()
    with sim_for("px4", origin=ORIGIN, params=FAST_CLIMB) as sim:
        gcs = mavsdk_gcs(sim)
        gcs.upload(items)
        assert sim.mission.count == len(items)
        fly_companion(sim, items, auto_flight)


def test_survey_loaded_by_mavproxy_is_flown_with_its_photos(tmp_path, auto_flight):
    items = survey_items()
    with sim_for("px4", origin=ORIGIN, params=FAST_CLIMB) as sim:
        assert mavproxy_wp_load(sim, shared_file("px4-sitl/survey-px4.txt"), tmp_path) == 0
        assert sim.mission.count == len(items)
        fly_companion(sim, items, auto_flight)
