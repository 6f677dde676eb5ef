"""Mission actions: their place on the plan's timeline, sending with COMMAND_ACK handling
(against a fake link that answers as scripted), re-plans, and the streamer's ROI yaw."""
import math
import threading
import time

import numpy as np
import pytest

from companion.flight.actions import ActionRunner, schedule
from companion.flight.planning import plan_route
from companion.flight.streamer import YAW_RATE_MAX, Streamer
from companion.mavlink.dialect import mavlink
from companion.mavlink.link import Subscription, VehicleState
from companion.mission.model import Mission, MissionItem
from companion.mission.route import build_route
from shared_data import shared_file

ORIGIN = (47.397742, 8.545594, 488.0)
DEG_N = 1 / 111195.0
DEG_E = 1 / (111195.0 * math.cos(math.radians(ORIGIN[0])))


def wp(seq, n, e, alt=10.0, cmd=16, **kw):
    return MissionItem(seq, 3, cmd, x=ORIGIN[0] + n * DEG_N, y=ORIGIN[1] + e * DEG_E, z=alt, **kw)


class AckLink:
    """A Link's surface for the action runner: state, mav, send, subscribe. Every COMMAND_LONG/INT
    sent is recorded and answered from `script[command]` (a list of results, one per try; None:
    no answer; an exhausted list repeats its last entry), as component `comp`."""

    def __init__(self, script=None):
        self.state = VehicleState(sysid=1, compid=1, autopilot="px4")
        self.state.position = (0.0, 0.0, -10.0)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191, use_native=False)
        self.script = dict(script or {})
        self.sent = []
        self._subs = []
        self._lock = threading.Lock()

    def subscribe(self, types, predicate=None):
        sub = Subscription(self, types, predicate)
        with self._lock:
            self._subs.append(sub)
        return sub

    def _unsubscribe(self, sub):
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def deliver(self, msg, comp=1):
        peer = mavlink.MAVLink(None, srcSystem=1, srcComponent=comp, use_native=False)
        msg.pack(peer)
        with self._lock:
            subs = list(self._subs)
        for s in subs:
            s.offer(msg)

    def send(self, msg):
        self.sent.append((time.monotonic(), msg))
        if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
            answers = self.script.get(msg.command, [mavlink.MAV_RESULT_ACCEPTED])
            res = answers.pop(0) if len(answers) > 1 else answers[0]
            if res is not None:
                self.deliver(self.mav.command_ack_encode(msg.command, res), comp=msg.target_component)
        return True

    def commands(self):
        return [m for _, m in self.sent if m.get_type() in ("COMMAND_LONG", "COMMAND_INT")]


class ClockStreamer:
    """What the runner reads of a Streamer: the plan and its clock (set by the test)."""

    def __init__(self, plan):
        self.plan, self.tau = plan, 0.0
        self.yaw_goal, self.current_yaw = None, 0.0
        self.stopped = None

    def plan_progress(self):
        return (self.plan, self.tau) if self.plan is not None else None


def survey():
    path = shared_file("missions/qgroundcontrol_sample_with_survey.plan")
    from companion.mission.files import read_mission
    m = read_mission(path)
    route = build_route(m, origin=m.home, home=m.home)
    return route, plan_route(route, "tvp")


def wait_until(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


# --- the timeline -------------------------------------------------------------------------------

def test_survey_camera_items_are_due_when_the_waypoint_before_them_is_passed():
    route, plan = survey()
    sched = schedule(plan, route)
    trig = [s for s in sched if s.action.item.command == 206]
    assert [s.action.item.param1 for s in trig] == [25, 25, 25, 0]     # what PX4's AUTO issued
    passed = {tg.seq: t for tg, t in plan.target_times()}
    for s, before in zip(trig, (1, 3, 8, 11)):
        assert s.action.anchor_seq == before
        assert s.t == pytest.approx(passed[before], abs=0.05)
        assert s.miss_m < 0.1
    assert sched[0].action.item.command == 530 and sched[0].t == 0.0   # SET_CAMERA_MODE before any waypoint
    assert [s.t for s in sched] == sorted(s.t for s in sched)


def test_pass_time_comes_from_the_trajectory_not_from_segment_boundaries():
    """The anchor waypoint merged into a straight line still gets its pass time (closest approach)."""
    items = [wp(0, 0, 0), wp(1, 30, 0), MissionItem(2, 2, 2000, param2=1, param3=1), wp(3, 30, 30)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    (s,) = schedule(plan, route)
    p = plan.state(s.t).position
    assert np.linalg.norm(p - route.targets[1].position) < 0.05
    # the closest approach, not just within the radius
    for dt in (-0.3, 0.3):
        assert np.linalg.norm(plan.state(s.t + dt).position - route.targets[1].position) > np.linalg.norm(
            p - route.targets[1].position)


def test_an_action_after_a_hold_is_due_when_the_hold_ends():
    items = [wp(0, 0, 0), wp(1, 20, 0, param1=3.0), MissionItem(2, 2, 183, param1=9, param2=1500), wp(3, 40, 0)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    (s,) = schedule(plan, route)
    assert s.t == pytest.approx(plan.legs[0].t_end + 3.0, abs=0.05)


# --- sending ------------------------------------------------------------------------------------

def run_to_end(link, streamer, route, plan, **kw):
    runner = ActionRunner(link, streamer, attempts=kw.pop("attempts", 3), timeout_s=kw.pop("timeout_s", 0.05),
                          **kw).start()
    runner.set_plan(plan, route)
    streamer.tau = plan.total_time + 1
    try:
        assert wait_until(lambda: runner.pending() == 0 and not runner._due_now(), 10)
        runner.finish(5)
    finally:
        runner.stop()
    return runner


def test_survey_trigger_sequence_is_sent_in_order_with_the_item_parameters_and_acked():
    route, plan = survey()
    link = AckLink()
    st = ClockStreamer(plan)
    runner = ActionRunner(link, st, timeout_s=0.05).start()
    runner.set_plan(plan, route)
    sched = schedule(plan, route)
    try:
        # nothing is sent before its time; each goes at its time
        st.tau = sched[2].t - 0.5
        assert wait_until(lambda: len(runner.results) == 2)
        time.sleep(0.2)
        assert [m.command for m in link.commands()] == [530, 206]
        for s in sched[2:]:
            st.tau = s.t + 0.01
            assert wait_until(lambda: len(runner.results) >= sched.index(s) + 1)
    finally:
        runner.stop()
    cmds = link.commands()
    assert [m.command for m in cmds] == [530, 206, 206, 206, 206]
    assert [m.param1 for m in cmds[1:]] == [25, 25, 25, 0]
    assert all(m.get_type() == "COMMAND_LONG" and (m.target_system, m.target_component) == (1, 1) for m in cmds)
    assert [r.result for r in runner.results] == ["ACCEPTED"] * 5
    assert [r.seq for r in runner.results] == [0, 2, 4, 9, 12]
    assert all(r.sent_t >= r.due_t - 1e-9 for r in runner.results)


def test_ack_handling_retry_on_temporarily_rejected_and_silence_one_note_on_denied():
    T, A, D = mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
    items = [wp(0, 0, 0), MissionItem(1, 2, 2000, param3=1), wp(2, 20, 0), MissionItem(3, 2, 183, param1=5),
             MissionItem(4, 2, 181, param1=1, param2=1)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    lines = []
    link = AckLink({2000: [T, T, A], 183: [None], 181: [D]})
    runner = run_to_end(link, ClockStreamer(plan), route, plan, status=lines.append, attempts=4)
    by_cmd = {}
    for m in link.commands():
        by_cmd.setdefault(m.command, []).append(m)
    assert len(by_cmd[2000]) == 3 and [m.confirmation for m in by_cmd[2000]] == [0, 1, 2]
    assert len(by_cmd[183]) == 4                 # no answer: tried `attempts` times
    assert len(by_cmd[181]) == 1                 # denied: not tried again
    res = {r.seq: r for r in runner.results}
    assert res[1].result == "ACCEPTED" and res[1].attempts == 3
    assert res[3].result == "no answer" and res[4].result == "DENIED"
    notes = [l for l in lines if l.startswith("note:")]
    assert len(notes) == 2 and any("item 4" in l and "DENIED" in l for l in notes)


def test_camera_items_go_to_a_camera_component_and_a_location_roi_as_command_int():
    items = [wp(0, 0, 0), MissionItem(1, 2, 2000, param3=1), wp(2, 20, 0),
             wp(3, 40, 40, alt=0.0, cmd=195), MissionItem(4, 2, 197)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    link = AckLink()
    st = ClockStreamer(plan)
    runner = ActionRunner(link, st, timeout_s=0.05)
    hb = link.mav.heartbeat_encode(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    link.deliver(hb, comp=mavlink.MAV_COMP_ID_CAMERA)
    assert runner.camera == mavlink.MAV_COMP_ID_CAMERA
    runner.start()
    runner.set_plan(plan, route)
    st.tau = 1e3
    try:
        assert wait_until(lambda: len(runner.results) == 3)
    finally:
        runner.stop()
    cam, roi, none = link.commands()
    assert cam.command == 2000 and cam.target_component == mavlink.MAV_COMP_ID_CAMERA
    assert roi.get_type() == "COMMAND_INT" and roi.command == 195 and roi.target_component == 1
    assert (roi.x, roi.y) == (round(items[3].x * 1e7), round(items[3].y * 1e7))
    assert none.get_type() == "COMMAND_LONG" and none.command == 197
    assert st.yaw_goal is None          # the ROI ended with DO_SET_ROI_NONE


def test_a_replan_does_not_send_again_what_was_sent():
    items = [wp(0, 0, 0), MissionItem(1, 2, 2000, param3=1), wp(2, 20, 0), MissionItem(3, 2, 2001), wp(4, 40, 0)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    link = AckLink()
    st = ClockStreamer(plan)
    runner = ActionRunner(link, st, timeout_s=0.05).start()
    runner.set_plan(plan, route)
    try:
        st.tau = 0.5
        assert wait_until(lambda: len(runner.results) == 1)
        # a new upload, handed over from mid-leg: its plan starts at the vehicle, its own clock from 0
        plan2 = plan_route(route, "tvp", start=np.array([10.0, 0.0, -10.0]), start_velocity=np.array([3.0, 0, 0]))
        sched2 = runner.set_plan(plan2, route)
        st.plan, st.tau = plan2, 0.0
        stop_t = next(s.t for s in sched2 if s.action.item.seq == 3)
        assert stop_t > 0.5             # placed on the new plan's timeline (hand-over shift)
        time.sleep(0.2)
        st.tau = plan2.total_time + 1
        assert wait_until(lambda: len(runner.results) == 2)
        time.sleep(0.1)
    finally:
        runner.stop()
    assert [m.command for m in link.commands()] == [2000, 2001]


def test_nothing_is_sent_once_the_stream_stopped_on_a_watchdog_rule():
    items = [wp(0, 0, 0), wp(1, 20, 0), MissionItem(2, 2, 2000, param3=1), wp(3, 40, 0)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    link = AckLink()
    st = ClockStreamer(plan)
    runner = ActionRunner(link, st, timeout_s=0.05).start()
    runner.set_plan(plan, route)
    try:
        st.stopped = "left offboard"
        st.tau = plan.total_time + 1      # the plan clock would go on; the vehicle is the pilot's now
        time.sleep(0.3)
    finally:
        runner.stop()
    assert link.commands() == [] and runner.results == []


def test_condition_yaw_is_flown_by_the_yaw_setpoint_until_the_next_waypoint_and_not_sent():
    items = [wp(0, 0, 0), wp(1, 20, 0), MissionItem(2, 2, 115, param1=90.0, param2=20.0, param4=0.0),
             wp(3, 40, 0), wp(4, 40, 20)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    link = AckLink()
    st = ClockStreamer(plan)
    runner = ActionRunner(link, st, timeout_s=0.05).start()
    (s,) = runner.set_plan(plan, route)
    passed3 = next(t for tg, t in plan.target_times() if tg.seq == 3)
    assert s.until_t == pytest.approx(passed3, abs=0.05)
    try:
        st.tau = s.t + 0.01
        assert wait_until(lambda: st.yaw_goal is not None)
        kind, heading, rate = st.yaw_goal
        assert kind == "heading" and heading == pytest.approx(math.pi / 2) and rate == pytest.approx(math.radians(20))
        st.tau = passed3 + 0.01
        assert wait_until(lambda: st.yaw_goal is None)
    finally:
        runner.stop()
    assert link.commands() == []
    assert runner.results[0].result == "flown by the yaw setpoint" and runner.results[0].ok


# --- yaw at a region of interest ----------------------------------------------------------------

class _NullLink:
    def __init__(self):
        self.state = VehicleState(sysid=1, compid=1, autopilot="px4")


def test_streamer_points_at_the_roi_within_5_deg_once_settled_within_the_yaw_rate_limit():
    items = [wp(0, 0, 0), wp(1, 60, 0), wp(2, 60, 40)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    plan = plan_route(route, "tvp")
    roi = np.array([30.0, 25.0, 0.0])
    s = Streamer(_NullLink(), rate_hz=50)
    s._yaw = math.pi   # facing away: a large first turn
    rate = 50.0
    yaws, errs, t_settle = [], [], None
    s.yaw_goal = ("roi", roi)
    for k in range(int(plan.total_time * rate)):
        now = k / rate
        st = plan.state(now)
        yaw = s._steer_yaw(math.atan2(st.velocity[1], st.velocity[0]), st.position, now)
        s._yaw = yaw
        want = math.atan2(roi[1] - st.position[1], roi[0] - st.position[0])
        err = abs((yaw - want + math.pi) % (2 * math.pi) - math.pi)
        yaws.append(yaw)
        errs.append(err)
        if t_settle is None and err < math.radians(2):
            t_settle = now
    assert t_settle is not None and t_settle < 6.0
    settled = np.array(errs)[int((t_settle + 1.0) * rate):]
    assert np.degrees(settled.max()) < 5.0
    rates = np.abs((np.diff(yaws) + math.pi) % (2 * math.pi) - math.pi) * rate
    assert rates.max() <= YAW_RATE_MAX * 1.001
    assert np.abs(np.diff(rates)).max() * rate < math.radians(95)   # smooth: bounded yaw acceleration


def test_without_a_yaw_goal_the_streamer_yaws_along_the_track_as_before():
    s = Streamer(_NullLink(), rate_hz=50)
    assert s._steer_yaw(1.0, np.zeros(3), 0.0) == 1.0
    assert s._steer_yaw(-2.0, np.zeros(3), 0.02) == -2.0
