"""Streamer timing and content, watchdog rules, stall monitor, change detection - without a network."""
import math
import threading

import numpy as np
import pytest

from sim_clock import sim_clock  # noqa: F401  (fixture)

from companion import clock
from companion.flight.limits import Limits
from companion.flight.planning import plan_route
from companion.flight.streamer import (
    INTERVALS_KEPT,
    MIN_RATE,
    TYPE_MASK_POS_VEL_ACC_YAW_RATE,
    Streamer,
    StreamStats,
)
from companion.flight.watchdog import StallMonitor, check_vehicle
from companion.mavlink.change_detect import ChangeDetector, changed
from companion.mavlink.dialect import mavlink
from companion.mavlink.link import VehicleState
from companion.mission.model import Mission, MissionItem
from companion.mission.route import build_route

PX4_OFFBOARD = 6 << 16
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


class FakeLink:
    """What the streamer uses of a Link: state, mav (encoder), send(); records what was sent."""

    def __init__(self):
        self.state = VehicleState(sysid=1, compid=1, autopilot="px4")
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191, use_native=False)
        self.sent = []
        self.lock = threading.Lock()
        self.keep_fresh = True
        self._t = threading.Thread(target=self._refresh, daemon=True)
        self._t.start()

    def engaged(self, position=(0.0, 0.0, -5.0)):
        st = self.state
        st.base_mode, st.custom_mode, st.armed = CUSTOM | ARMED, PX4_OFFBOARD, True
        st.position = tuple(position)
        st.heartbeat_time = st.position_time = st.last_rx_time = clock.monotonic()

    def _refresh(self):  # the autopilot keeps talking
        while True:
            if self.keep_fresh and self.state.heartbeat_time is not None:
                self.state.heartbeat_time = self.state.position_time = self.state.last_rx_time = clock.monotonic()
            clock.sleep(0.02)

    def send(self, msg):
        with self.lock:
            self.sent.append((clock.monotonic(), msg))
        return True


def setpoints(link):
    with link.lock:
        return [(t, m) for t, m in link.sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def test_hold_stream_is_fixed_rate_with_pos_vel_acc_yaw_mask():
    link = FakeLink()
    s = Streamer(link, rate_hz=50).start((1.0, 2.0, -3.0), yaw=0.5)
    clock.sleep(1.0)
    s.stop()
    s.join()
    sps = setpoints(link)
    assert 40 <= len(sps) <= 52  # 50 expected; a loaded CI machine may delay the first ticks
    for _, m in sps:
        assert m.type_mask == TYPE_MASK_POS_VEL_ACC_YAW_RATE and m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
        assert (m.x, m.y, m.z) == pytest.approx((1.0, 2.0, -3.0)) and (m.vx, m.vy, m.vz) == (0, 0, 0)
        assert m.yaw == pytest.approx(0.5)
        assert (m.target_system, m.target_component) == (1, 1)
    gaps = np.diff([t for t, _ in sps])
    assert np.median(gaps) == pytest.approx(0.02, abs=0.002)


ORIGIN = (47.397742, 8.545594, 488.0)


def small_plan():
    dlat = 1 / 111195.0
    items = [MissionItem(0, 3, 16, x=ORIGIN[0], y=ORIGIN[1], z=5.0),
             MissionItem(1, 3, 16, x=ORIGIN[0] + 6 * dlat, y=ORIGIN[1], z=5.0)]
    r = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    return plan_route(r, "tvp", Limits(v_horizontal=4, a_horizontal=3, v_up=2, v_down=1, a_up=2, a_down=2))


def test_stream_interval_record_is_bounded_but_counts_the_whole_flight():
    st = StreamStats()
    for k in range(INTERVALS_KEPT + 500):
        st.add_interval(0.020 if k != 7 else 0.5)   # one long gap early in the flight
    assert len(st.intervals) == INTERVALS_KEPT
    assert st.interval_count == INTERVALS_KEPT + 500
    assert st.interval_max == 0.5                  # the worst gap is kept although its sample is gone
    assert max(st.intervals) == 0.020
    mark = st.interval_count
    st.add_interval(0.021)
    st.add_interval(0.019)
    assert st.intervals_since(mark) == [0.021, 0.019]
    assert len(st.intervals_since(0)) == INTERVALS_KEPT   # older than the buffer: what is kept
    assert st.intervals_since(st.interval_count) == []


def test_stream_follows_the_plan_and_yaws_along_the_track():
    link = FakeLink()
    plan = small_plan()
    s = Streamer(link, rate_hz=50).start((0.0, 0.0, -5.0))
    t0 = clock.monotonic() + 0.1
    s.set_plan(plan, t0)
    assert s.wait_done(plan.total_time + 2)
    s.stop()
    s.join()
    following = [(t, m) for t, m in setpoints(link) if t >= t0]
    assert following
    for _, m in following[::10]:
        st = plan.state(s._t_boot + m.time_boot_ms / 1000.0 - t0)  # the message's own stamp (1 ms steps)
        assert (m.x, m.y, m.z) == pytest.approx(tuple(st.position), abs=5e-3)
        assert (m.vx, m.vy, m.vz) == pytest.approx(tuple(st.velocity), abs=2e-2)
        assert (m.afx, m.afy, m.afz) == pytest.approx(tuple(st.acceleration), abs=5e-2)
    fast = [m for _, m in following if math.hypot(m.vx, m.vy) > 1.0]
    assert fast and all(abs(m.yaw) < 1e-6 for m in fast)  # heading north along the track


@pytest.mark.parametrize("change,needle", [
    (lambda st: (setattr(st, "heartbeat_time", clock.monotonic() - 2.0),
                 setattr(st, "last_rx_time", clock.monotonic() - 1.6)), "no heartbeat"),
    (lambda st: setattr(st, "custom_mode", 3 << 16), "left offboard"),
    (lambda st: setattr(st, "armed", False), "disarmed"),
    (lambda st: setattr(st, "position", (30.0, 0.0, -5.0)), "from its setpoint"),
])
def test_watchdog_stops_the_stream_at_once_and_for_good(change, needle):
    link = FakeLink()
    link.engaged()
    stops = []
    s = Streamer(link, rate_hz=50, stray_m=8.0, on_stop=stops.append).start((0.0, 0.0, -5.0))
    s.guard(True)
    clock.sleep(0.3)
    if needle == "no heartbeat":
        link.keep_fresh = False
    change(link.state)
    t_change = clock.monotonic()
    clock.sleep(0.5)
    sps = setpoints(link)
    assert len(stops) == 1 and needle in stops[0].reason
    assert s.stopped is stops[0]
    late = [t for t, _ in sps if t > t_change + 0.025]  # at most the tick already under way
    assert not late, f"{len(late)} setpoints after the stop"
    hold = stops[0].hold
    assert hold == (needle in ("no heartbeat", "from its setpoint"))


def test_a_heartbeat_gap_on_a_lossy_but_live_link_is_not_a_link_loss():
    now = clock.monotonic()
    st = VehicleState(sysid=1, compid=1, autopilot="px4", base_mode=CUSTOM | ARMED, custom_mode=PX4_OFFBOARD,
                      armed=True, position=(0, 0, -5), heartbeat_time=now - 2.5, position_time=now, last_rx_time=now)
    assert check_vehicle(st, (0, 0, -5), engaged_since=now - 10, stray_m=8, now=now) is None
    st.heartbeat_time = now - 8.0  # however long: the mode is only not known for that long
    assert check_vehicle(st, (0, 0, -5), engaged_since=now - 10, stray_m=8, now=now) is None
    st.last_rx_time = now - 1.6    # silence on all traffic is a lost link
    assert "link lost" in check_vehicle(st, (0, 0, -5), engaged_since=now - 10, stray_m=8, now=now).reason


def test_the_pilots_hold_is_a_pause_but_a_failsafe_hold_is_final():
    now = clock.monotonic()
    kw = dict(sysid=1, compid=1, autopilot="px4", base_mode=CUSTOM | ARMED, custom_mode=(4 << 16) | (3 << 24),
              armed=True, position=(0, 0, -5), heartbeat_time=now, position_time=now, last_rx_time=now)
    st = VehicleState(**kw)
    why = check_vehicle(st, (0, 0, -5), engaged_since=now - 10, stray_m=8, now=now)
    assert why.pause and not why.failsafe and "paused by the pilot (AUTO.LOITER)" in why.reason
    st = VehicleState(**kw, system_status=5)            # MAV_STATE_CRITICAL: PX4's failsafe
    why = check_vehicle(st, (0, 0, -5), engaged_since=now - 10, stray_m=8, now=now)
    assert not why.pause and why.failsafe
    st = VehicleState(**kw, statustext=[(now - 1.0, 2, "Failsafe activated: offboard control lost")])
    assert not check_vehicle(st, (0, 0, -5), engaged_since=now - 10, stray_m=8, now=now).pause
    st = VehicleState(**{**kw, "custom_mode": 3 << 16})  # POSCTL: the pilot took over, final
    why = check_vehicle(st, (0, 0, -5), engaged_since=now - 10, stray_m=8, now=now)
    assert not why.pause and "left offboard" in why.reason


def test_check_vehicle_accepts_a_healthy_engaged_vehicle():
    st = VehicleState(sysid=1, compid=1, autopilot="px4", base_mode=CUSTOM | ARMED, custom_mode=PX4_OFFBOARD,
                      armed=True, position=(0, 0, -5), heartbeat_time=clock.monotonic(), position_time=clock.monotonic(),
                      last_rx_time=clock.monotonic())
    assert check_vehicle(st, (0, 0, -5.5), engaged_since=clock.monotonic() - 1, stray_m=8) is None
    st.position_time = clock.monotonic() - 2
    assert "position" in check_vehicle(st, (0, 0, -5), engaged_since=0, stray_m=8).reason


def test_stall_monitor_catches_a_stream_that_stops_ticking_and_a_stuck_planner():
    stops = []
    m = StallMonitor(stops.append, stall_s=0.2, planning_timeout_s=0.3).start()
    for _ in range(10):
        m.tick()
        clock.sleep(0.02)
    assert not stops
    clock.sleep(0.4)
    assert len(stops) == 1 and "stalled" in stops[0].reason and stops[0].hold
    stops2 = []
    m2 = StallMonitor(stops2.append, stall_s=10, planning_timeout_s=0.2).start()
    m2.planning(True)
    clock.sleep(0.4)
    assert len(stops2) == 1 and "planning took longer" in stops2[0].reason
    m.close()
    m2.close()


def test_the_planning_budget_is_the_companion_computers_seconds_also_on_a_scaled_clock():
    # a test flying at 4x must not give a plan a budget four times tighter than a vehicle does
    # (the app's own wait on the plan is in wall seconds too)
    import time
    stops = []
    with clock.scaled(4.0):
        m = StallMonitor(stops.append, stall_s=100, planning_timeout_s=0.5).start()
        m.planning(True)
        t0 = time.perf_counter()
        clock.sleep(1.2)                     # 0.3 s of the computer's time: 1.2 s on the clock
        assert time.perf_counter() - t0 < 0.5 and not stops, stops
        clock.sleep(1.6)                     # 0.7 s in all: past the budget
        m.close()
    assert len(stops) == 1 and "planning took longer than 0.5 s" in stops[0].reason


def test_a_pause_of_the_whole_process_is_not_a_stall_but_a_stream_that_stays_silent_is(monkeypatch):
    # every thread sees the clock jump 1 s at once (the process was descheduled); the stream's
    # next tick comes within a period of waking: no stop. Then the stream really stops: a stop.
    from companion.flight import watchdog
    offset = [0.0]
    real = clock.monotonic
    monkeypatch.setattr(watchdog.clock, "monotonic", lambda: real() + offset[0])
    stops = []
    m = StallMonitor(stops.append, stall_s=0.3, planning_timeout_s=30).start()
    for _ in range(10):
        m.tick()
        clock.sleep(0.02)
    m.tick()
    offset[0] += 1.0       # right after a tick the watchdog has not seen yet: it sees it after the jump
    clock.sleep(0.1)       # the watchdog wakes (twice) before the stream's next tick
    for _ in range(10):
        m.tick()
        clock.sleep(0.02)
    assert not stops, stops[0].reason
    # the stream stays silent: a stop once the watchdog has counted 0.3 s of its own periods
    # (under a loaded CPU its 50 ms wakes come late, each counting at most two periods)
    end = clock.monotonic() + 3.0
    while not stops and clock.monotonic() < end:
        clock.sleep(0.05)
    assert len(stops) == 1 and "stalled" in stops[0].reason
    m.close()


class _StateOnly:
    def __init__(self, autopilot):
        self.state = VehicleState(sysid=1, compid=1, autopilot=autopilot)

    def subscribe(self, *a, **k):
        class Empty:
            def get(self, timeout):
                return None

            def close(self):
                pass
        return Empty()


def _mission(n, mission_id=None, shift=0.0):
    return Mission([MissionItem(i, 3, 16, x=47.0 + i * 1e-4 + shift, y=8.0, z=10) for i in range(n)],
                   mission_id=mission_id)


def test_px4_change_is_seen_from_the_mission_id():
    link = _StateOnly("px4")
    d = ChangeDetector(link, "px4", poll_s=0.01)
    assert d.reason_to_download() == "no mission downloaded yet"
    d.downloaded(_mission(5, 0x1234))
    link.state.mission_id, link.state.mission_total = 0x1234, 5
    clock.sleep(0.02)
    assert d.reason_to_download() is None  # ids in use: no polling
    link.state.mission_id = 0x9999
    assert "mission id changed" in d.reason_to_download()


def test_ardupilot_change_is_seen_from_the_total_and_by_polling():
    link = _StateOnly("ardupilot")
    d = ChangeDetector(link, "ardupilot", poll_s=0.2)
    d.downloaded(_mission(6))  # home + 5 items: MISSION_CURRENT.total is 5
    link.state.mission_total = 5
    assert d.reason_to_download() is None
    link.state.mission_total = 7
    assert "7 items instead of 5" in d.reason_to_download()
    link.state.mission_total = 5
    clock.sleep(0.25)
    assert "periodic" in d.reason_to_download()
    assert changed(_mission(6), _mission(6, shift=1e-3)) and not changed(_mission(6), _mission(6))


def long_plan(length=60.0, v=5.0):
    dlat = 1 / 111195.0
    items = [MissionItem(0, 3, 16, x=ORIGIN[0], y=ORIGIN[1], z=5.0),
             MissionItem(1, 3, 16, x=ORIGIN[0] + length * dlat, y=ORIGIN[1], z=5.0)]
    r = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    return plan_route(r, "tvp", Limits(v_horizontal=v, a_horizontal=3, v_up=2, v_down=1, a_up=2, a_down=2))


class SlowVehicle:
    """Chases the latest setpoint position at no more than `vmax` (a vehicle saturated below the plan's speed)."""

    def __init__(self, link, vmax):
        self.link, self.vmax, self.quit = link, vmax, threading.Event()
        self.pos = np.array(link.state.position, float)
        self.worst_lag = 0.0
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        last = clock.monotonic()
        while not self.quit.is_set():
            clock.sleep(0.01)
            now = clock.monotonic()
            sps = setpoints(self.link)
            if sps:
                m = sps[-1][1]
                d = np.array([m.x, m.y, m.z]) - self.pos
                n = float(np.linalg.norm(d))
                self.worst_lag = max(self.worst_lag, n)
                step = min(n, self.vmax * (now - last))
                if n > 0:
                    self.pos = self.pos + d / n * step
                self.link.state.position = tuple(self.pos)
                self.link.state.position_time = now
            last = now


@pytest.mark.usefixtures("sim_clock")
@pytest.mark.parametrize("dilate", [2.0, None])
def test_a_lagging_vehicle_slows_the_plan_clock_instead_of_straying(dilate):
    link = FakeLink()
    link.engaged(position=(0.0, 0.0, -5.0))
    plan = long_plan()
    stops = []
    s = Streamer(link, rate_hz=50, stray_m=8.0, on_stop=stops.append, dilate_from_m=dilate).start((0.0, 0.0, -5.0))
    car = SlowVehicle(link, vmax=2.5)   # half the plan's 5 m/s
    t_start = clock.monotonic()
    s.set_plan(plan, t_start)
    s.guard(True)
    try:
        done = s.wait_done(plan.total_time * 3 + 5)
        wall = clock.monotonic() - t_start
    finally:
        car.quit.set()
        s.stop()
        s.join()
    if dilate is None:  # the reference: a plan clock at real time runs away to the stray stop
        assert stops and "from its setpoint" in stops[0].reason
        return
    assert done and not stops, stops
    assert car.worst_lag < s.dilate_full_m + 0.5           # held near where the clock slows, far from 8 m
    # it waited for the vehicle, and says by how much: the flight's own overrun of the plan
    assert s.stats.dilation_s > 1.0
    assert s.stats.dilation_s == pytest.approx(wall - plan.total_time, abs=0.3)
    assert MIN_RATE <= s.stats.min_rate < 0.8
    sps = [m for _, m in setpoints(link) if math.hypot(m.vx, m.vy) > 0.05]
    # the same path: every commanded point on the straight north line, never past its end
    assert all(abs(m.y) < 1e-6 and m.x <= 60.0 + 1e-6 for m in sps)
    # the commanded velocity is the derivative of the commanded position (r p'(tau)), within 5 %
    t = np.array([m.time_boot_ms / 1000.0 for m in sps])
    x = np.array([m.x for m in sps])
    vx = np.array([m.vx for m in sps])
    k = np.nonzero(np.diff(t) > 0.015)[0][5:-5]
    fd = (x[k + 1] - x[k]) / (t[k + 1] - t[k])
    mid = 0.5 * (vx[k] + vx[k + 1])
    assert np.median(np.abs(fd - mid)) < 0.05 * np.max(vx)
