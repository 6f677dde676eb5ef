"""report.html (companion.logs.flight_view + report_html): photos and yaw rate read from the logs, the
page for every kind of shared log (ours, other GCS/autopilots, PX4 ULog) with what each lacks said on
the page, and the page opened from disk in headless Chromium."""
from __future__ import annotations

import functools
import math
import re
import sys

import numpy as np
import pytest

from companion.mission.route import polyline_distance
from companion.logs.flight_view import MISSION_MODES, view_from_log
from companion.logs.reader import read_log
from companion.logs.report_html import render_html
from companion.mavlink.dialect import mavlink
from companion.mavlink.tlog import TlogWriter

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from browser_check import blank_fraction, distinct_colours, need_chromium, open_page  # noqa: E402
from shared_data import shared_file  # noqa: E402

# CPU-bound: one xdist worker runs the "cpu_bound" group (the root conftest.py)
pytestmark = pytest.mark.xdist_group("cpu_bound")

HOME = (47.397742, 8.545594, 488.0)
EARTH_R = 6371008.8   # mean radius: the small-offset check below does not use the code's projection


def test_polyline_distance_matches_dense_sampling():
    rng = np.random.default_rng(3)
    w = rng.normal(0, 20, (7, 3))
    p = rng.normal(0, 25, (300, 3))
    s = np.linspace(0, 1, 20001)[:, None]
    dense = np.concatenate([a + s * (b - a) for a, b in zip(w[:-1], w[1:])])
    brute = np.array([np.min(np.linalg.norm(dense - q, axis=1)) for q in p])
    step = max(np.linalg.norm(b - a) for a, b in zip(w[:-1], w[1:])) / 20000
    got = polyline_distance(p, w)
    assert np.all(got <= brute + 1e-9) and np.all(brute - got <= step)
    assert np.array_equal(polyline_distance(np.tile(p, (15, 1)), w), np.tile(got, 15))   # across its chunks


def _frames(msgs, sysid=1, compid=1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return [m.pack(mav) for m in msgs]


def _camera_tlog(path, t0=1_800_000_000.0):
    """A PX4-like vehicle (heartbeat, home, attitude, local position) that reports one photo each way."""
    from companion.sim.camera import feedback_message
    w = TlogWriter(path)
    north = 0.0001  # deg of latitude: 11.1 m north of home
    lat_n = int(round((HOME[0] + north) * 1e7))
    for k in range(40):
        t = t0 + 0.1 * k
        msgs = [mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3),
                mavlink.MAVLink_home_position_message(int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1e3),
                                                      0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
                mavlink.MAVLink_attitude_message(k * 100, 0, 0, 0.1 * k, 0, 0, math.radians(20.0)),
                mavlink.MAVLink_local_position_ned_message(k * 100, 1.0 * k, 0.0, -10.0, 10.0, 0.0, 0.0)]
        if k == 10:   # CAMERA_TRIGGER: no position, placed on the flown path at its time (north 10 m)
            msgs.append(mavlink.MAVLink_camera_trigger_message(int(t * 1e6), 1))
        if k == 20:
            msgs.append(mavlink.MAVLink_camera_image_captured_message(k * 100, int(t * 1e6), 0, lat_n,
                                                                      int(HOME[1] * 1e7), int((HOME[2] + 10) * 1e3),
                                                                      10000, [1, 0, 0, 0], 2, 1, b""))
        for f in _frames(msgs):
            w.record(f, t)
        if k == 30:   # ArduPilot's CAMERA_FEEDBACK (outside our dialect), 0.0002 deg north
            fb = feedback_message(mavlink, time_usec=int(t * 1e6), lat=lat_n + 1000, lng=int(HOME[1] * 1e7),
                                  alt_msl=HOME[2] + 10, alt_rel=10.0, roll=0.0, pitch=0.0, yaw=0.0, foc_len=0.0,
                                  img_idx=3, target_system=0, cam_idx=0, flags=0)
            w.record(fb.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=100)), t)
    w.close()


def test_photos_from_camera_trigger_feedback_and_image_captured(tmp_path):
    path = tmp_path / "camera.tlog"
    _camera_tlog(path)
    log = read_log(path)
    assert [(p.source, p.index) for p in log.photos] == [("CAMERA_TRIGGER", 1), ("CAMERA_IMAGE_CAPTURED", 2),
                                                         ("CAMERA_FEEDBACK", 3)]
    assert log.photos[2].position[0] == pytest.approx(HOME[0] + 0.0002, abs=1e-7)
    assert np.allclose(log.attitude["yaw_rate"], math.radians(20.0))
    view = view_from_log(log, None, title="camera")
    north = {p.index: p.ned[0] for p in view.photos}
    # small-offset geodesy by hand: d(lat) * R (the code uses its own projection)
    assert north[2] == pytest.approx(math.radians(0.0001) * EARTH_R, rel=5e-3)
    assert north[3] == pytest.approx(math.radians(0.0002) * EARTH_R, rel=5e-3)
    assert north[1] == pytest.approx(10.0, abs=0.2)   # the estimate at the trigger's time
    assert np.allclose(view.yaw_rate[1], 20.0)
    page = render_html(view)
    assert page.count("<tr>") >= 3 + 1 and "No mission in this log" in page
    assert "No photos" not in page


@functools.lru_cache(maxsize=None)
def _page_for(path, corridor=2.0):
    """(log, view, page) of a shared log, made once per module: the browser test opens the page
    of a log the table test has read already (a 27,000-message tlog parses in about 9 s)."""
    from companion.logs.offline import OfflinePlanError, limits_from_params, plan_offline
    log = read_log(path)
    offline = None
    if log.mission is not None:
        try:
            offline = plan_offline(log.mission, ["timeopt"], autopilot=log.autopilot,
                                   limits=limits_from_params(log.autopilot or "px4", log.params),
                                   origin=log.origin or log.home)
        except OfflinePlanError:
            offline = None
    view = view_from_log(log, offline, title=path.name, corridor=corridor)
    return log, view, render_html(view)


SHARED_LOGS = [("px4-sitl", "survey-companion.tlog"), ("px4-sitl", "survey-companion.ulg"),
               ("px4-sitl", "survey-auto.ulg"), ("tlogs", "arducopter-auto-37items-2021-12-08.tlog"),
               ("tlogs", "apm-mavlink1-2013-10-13.tlog"), ("tlogs", "arducopter-modes-2021-12-02.tlog")]


@pytest.mark.parametrize("parts", SHARED_LOGS, ids=[p[1] for p in SHARED_LOGS])
def test_page_for_every_shared_log_says_what_it_lacks(parts):
    path = shared_file(*parts)
    log, view, page = _page_for(path)
    assert "<script src" not in page and "Plotly.newPlot" in page and 'id="topview"' in page
    assert len(page) > 3_000_000   # plotly's bundle is inside
    assert view.estimate is not None and len(view.estimate.t) > 10
    wp_rows = len(re.findall(r"<tr>", page.split('id="waypoints"')[1].split("</table>")[0])) - 1 \
        if 'id="waypoints"' in page else 0
    assert wp_rows == len(view.waypoints)
    if log.mission is None:
        assert "No mission in this log" in page and view.plan is None
    else:
        assert view.waypoints and view.plan is not None and view.drawn is not None
        reached = [w for w in view.waypoints if w.closest_m is not None and w.closest_m <= w.radius]
        flew = any(m.mode in MISSION_MODES and m.armed for m in log.modes)
        # a log of a flown mission passes its waypoints; an upload on the ground (arducopter-auto) none
        assert bool(reached) == flew and all(w.t_reached is not None for w in reached)
    if log.kind == "ulog":
        assert view.truth is not None and "No ground truth" not in page
        # the SIH ground truth and the estimate agree to within the estimator's wander
        k = np.searchsorted(view.truth.t, view.estimate.t).clip(1, len(view.truth.t) - 1)
        err = np.linalg.norm(view.truth.ned[k] - view.estimate.ned, axis=1)
        assert np.median(err) < 2.0
    else:
        assert "No ground truth" in page
    assert view.yaw_rate is not None    # every shared log has ATTITUDE / vehicle_attitude
    assert "No photos in this log" in page   # none of them recorded camera messages


@pytest.mark.slow(40)
def test_replay_page_in_headless_chromium(tmp_path):
    need_chromium()
    from companion.cli import main
    path = shared_file("px4-sitl", "survey-companion.tlog")
    out = tmp_path / "replay"
    assert main(["replay", str(path), "--report", str(out), "--allocator", "timeopt"]) == 0
    _, view, _ = _page_for(path)
    got = open_page(out / "report.html", tmp_path / "shot.png")
    severe = [m for level, m in got["console"] if level == "SEVERE"]
    assert severe == [], severe
    assert got["fetched"] == []                       # nothing from the network
    assert got["plot_divs"] == ["topview", "timeplots"]
    assert got["topview_traces"] >= 7 and got["timeplot_traces"] >= 10
    assert got["rows"]["waypoints"] == len(view.waypoints) > 0
    assert got["rows"]["summary"] >= 5 and got["rows"]["actions"] >= 1 and got["rows"]["limits"] >= 3
    assert any("No photos" in m for m in got["missing"])
    assert got["hovermode"] == "closest"
    assert blank_fraction(got["pixels"]) < 0.9 and distinct_colours(got["pixels"]) > 100


def test_the_console_capture_sees_a_javascript_error(tmp_path):
    """The browser check above is only worth something if it catches an error when there is one."""
    need_chromium()
    page = tmp_path / "broken.html"
    page.write_text("<html><body><div class='js-plotly-plot'><svg class='main-svg'></svg></div>"
                    "<script>null.boom();</script></body></html>")
    got = open_page(page, tmp_path / "shot.png")
    assert any(level == "SEVERE" and "boom" in m for level, m in got["console"])


def test_plan_is_put_on_the_flights_clock_and_distance_kept_to_the_route():
    """The plan starts when the companion engages (after ArduPilot's take-off, after priming): its clock
    is shifted onto the setpoints sent; the distance from the lines is shown only on the route."""
    from companion.logs.flight_view import FlightView, Path, WaypointRow, _align
    t = np.arange(0, 20, 0.1)
    ned = np.column_stack([10 * np.sin(t / 3), t, -np.minimum(t, 5)])
    plan = Path.from_positions("plan", t, ned)
    held = np.repeat(ned[:1], 73, axis=0)      # 7.3 s of priming at the start point, then the plan
    sent = Path.from_positions("sent", np.concatenate([np.arange(73) * 0.1, t + 7.3]), np.vstack([held, ned]))
    _align(plan, sent)
    assert plan.t[0] == pytest.approx(7.3, abs=0.051)
    drawn = np.array([[0.0, 0, -10], [0, 50, -10]])
    view = FlightView("t", "s", drawn=drawn, waypoints=[WaypointRow(1, (0, 0, -10), 2.0, None, None),
                                                         WaypointRow(2, (0, 50, -10), 2.0, None, None)])
    climb = Path.from_positions("flown", np.arange(0, 20, 0.1),
                                np.column_stack([np.zeros(200), np.clip(np.arange(200) * 0.5 - 40, 0, 55),
                                                 -np.minimum(np.arange(200) * 0.5, 10)]))
    d = view.distance_from_lines(climb)
    first = np.flatnonzero(np.linalg.norm(climb.ned - drawn[0], axis=1) <= 2.0)[0]
    assert np.isnan(d[:first]).all() and np.isfinite(d[first]) and np.nanmax(d) <= 2.0 + 1e-9
