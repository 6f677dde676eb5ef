"""AUTO mission mode, camera trigger and the realistic vehicle of the simulated autopilot
(no reference data needed; missions flown in simulated time unless a MAVLink link is the point)."""
from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest

from companion.mission.model import MissionItem
from companion.sim import SimAutopilot
from companion.sim.calibration import fly_mission
from companion.sim.camera import (
    FEEDBACK_CRC_EXTRA,
    FEEDBACK_STRUCT,
    crc_extra,
    feedback_message,
)
from companion.sim.dynamics import Wind
from companion.sim.estimator import Estimator
from companion.sim.gcs import Gcs
from companion.sim.geo import ned_to_latlon
from companion.sim.personality import personality
from companion.sim.vehicle import Limits, Target, VehicleModel
from companion.sim.wire import load_dialect

ORIGIN = (47.397742, 8.545594, 488.0)
ACCEPTED, DENIED = 0, 2


def wp(seq, n, e, alt=20.0, hold=0.0, cmd=16, frame=3):
    lat, lon = ned_to_latlon(n, e, ORIGIN[0], ORIGIN[1])
    return MissionItem(seq, frame, cmd, param1=hold, x=lat, y=lon, z=alt)


def do(seq, cmd, *p):
    p = list(p) + [0.0] * (4 - len(p))
    return MissionItem(seq, 2, cmd, *p)


def speed_near(sim, t):
    """Horizontal speed of the flown path at time t."""
    path = sim.flown_path()
    k = int(np.argmin(np.abs(path[:, 0] - t)))
    d = path[min(k + 1, len(path) - 1)] - path[max(k - 1, 0)]
    return math.hypot(d[1], d[2]) / max(d[0], 1e-9)


def px4_params():
    return {k: v for k, (v, _) in personality("px4").params.items()}


# ----------------------------------------------------------------------------- AUTO
def test_px4_auto_takeoff_speed_change_hold_camera_and_land():
    items = [MissionItem(0, 3, 22, z=15.0),
             wp(1, 40, 0, 15),
             do(2, 206, 10.0, 0.0, 1.0),          # camera every 10 m from here
             do(3, 178, 1.0, 2.0, -1.0),         # DO_CHANGE_SPEED ground speed 2 m/s
             wp(4, 40, 40, 15, hold=3.0),
             wp(5, 0, 40, 15),
             do(6, 206, 0.0, 0.0, 0.0),           # camera off
             wp(7, 0, 0, 15, cmd=21)]             # NAV_LAND
    sim, t, track = fly_mission("px4", items, ORIGIN, timeout=200.0)
    reached = {s: (tt, p) for tt, s, p in sim.mission_reached}
    assert list(reached) == [0, 1, 4, 5]
    assert not sim.armed and sim.vehicle.landed                         # landed and auto-disarmed
    assert math.hypot(*sim.vehicle.position[:2]) < 1.0                 # at the land item
    # cruise before the speed change, 2 m/s after it
    t1, t4, t5 = reached[1][0], reached[4][0], reached[5][0]
    v = np.hypot(*np.diff(track[:, :2], axis=0).T) / np.diff(t)
    leg1 = v[(t[1:] > reached[0][0] + 3) & (t[1:] < t1)]
    leg2 = v[(t[1:] > t1 + 2) & (t[1:] < t4)]
    assert 4.0 < leg1.max() <= 5.0 * 1.05
    assert 1.6 < leg2.max() <= 2.0 * 1.1
    # the hold: the vehicle stays at wp 4 for param1 seconds
    at4 = (t > t4) & (t < t4 + 3.0)
    assert np.all(np.hypot(track[at4, 0] - 40, track[at4, 1] - 40) < 2.0)
    assert t5 - t4 > 3.0 + 40 / 2.0 * 0.9
    # photos every 10 m from wp 1 until the camera-off item at wp 5
    ph = sim.photos()
    pos = np.array([p for _, p in ph])
    assert len(ph) >= 7 and all(t1 - 0.1 <= tt <= t5 + 0.1 for tt, _ in ph)
    gaps = np.hypot(*np.diff(pos[:, :2], axis=0).T)
    assert np.all(gaps > 9.5) and np.all(gaps < 11.0)


def test_px4_corner_speed_falls_with_the_turn_angle():
    """PX4 slows for a corner by its angle: straight on > 45 > 90 > 150 degrees > reversal (a stop).
    Even straight on it dips below cruise: computeMaxSpeedFromDistance gives less than the
    waypoint's allowed speed close to it, as the reference log shows on its straight passes."""
    def pass_speed(turn_deg):
        r = math.radians(turn_deg)
        items = [MissionItem(0, 3, 22, z=20.0), wp(1, 60, 0), wp(2, 120, 0),
                 wp(3, 120 + 40 * math.cos(r), 40 * math.sin(r))]
        sim, t, track = fly_mission("px4", items, ORIGIN, timeout=120.0)
        t2 = next(tt for tt, s, _ in sim.mission_reached if s == 2)
        k = np.searchsorted(t, t2)
        return float(np.min(np.hypot(*np.diff(track[k - 10:k + 30, :2], axis=0).T) / 0.05))

    v = [pass_speed(a) for a in (0.0, 45.0, 90.0, 150.0, 180.0)]
    assert all(a > b + 0.3 for a, b in zip(v, v[1:])), v
    assert 2.5 < v[0] < 5.0 and v[-1] < 0.3
    # 90 degrees: sqrt(MPC_XY_TRAJ_P * MPC_ACC_HOR * NAV_ACC_RAD * tan 45) = 1.73 m/s allowed
    assert v[2] == pytest.approx(math.sqrt(0.5 * 3.0 * 2.0), abs=0.4)


def test_ardupilot_auto_starts_at_item_1_and_hands_over_to_rtl():
    home = MissionItem(0, 0, 16, x=ORIGIN[0], y=ORIGIN[1], z=ORIGIN[2])
    items = [home, MissionItem(1, 3, 22, z=10.0), wp(2, 30, 0, 10),
             MissionItem(3, 2, 203, x=1.0),                # DO_DIGICAM_CONTROL, param5 (x) = shoot
             wp(4, 30, 30, 10), MissionItem(5, 2, 20)]
    sim, t, track = fly_mission("ardupilot", items, ORIGIN, timeout=120.0)
    assert [s for _, s, _ in sim.mission_reached] == [1, 2, 4]
    assert sim.mode == "RTL"
    assert len(sim.photos()) == 1 and np.hypot(*(sim.photos()[0][1][:2] - [30, 0])) < 2.5
    # WPNAV_SPEED 10 m/s, but ANGLE_MAX 30 deg and the drag cap the speed
    v = np.hypot(*np.diff(track[:, :2], axis=0).T) / np.diff(t)
    assert 3.0 < v.max() < 9.81 * math.tan(math.radians(30.0)) * 1.05


# ----------------------------------------------------------------------------- camera
def test_px4_camera_commands_over_mavlink_trigger_and_ack():
    with SimAutopilot("px4") as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        assert c.command(206, -1.0) == DENIED                      # negative trigger distance
        assert c.command(2000, 0, 0.3, 3) == ACCEPTED              # IMAGE_START_CAPTURE 3 x 0.3 s
        seqs = set()
        end = time.monotonic() + 4
        while len(seqs) < 3 and time.monotonic() < end:
            m = c.wait_message("CAMERA_TRIGGER", 1)
            if m is not None:
                seqs.add(m.seq)
        cap = c.wait_message("CAMERA_IMAGE_CAPTURED", 2)
        assert seqs == {0, 1, 2}
        assert cap is not None and cap.lat == pytest.approx(ORIGIN[0] * 1e7, abs=20)
        time.sleep(0.5)
        assert len(sim.photos()) == 3                             # the count was honoured
        assert c.command(2001) == ACCEPTED
        assert any(cmd == 2000 for _, cmd, _ in sim.command_acks)


def test_camera_feedback_frame_is_valid_mavlink():
    d = load_dialect()
    # the CRC-extra rule reproduces the dialect's own value for CAMERA_TRIGGER
    assert crc_extra("CAMERA_TRIGGER", [("uint64_t", "time_usec"), ("uint32_t", "seq")]) == \
        d.MAVLink_camera_trigger_message.crc_extra
    sent = []

    class W:
        def write(self, b):
            sent.append(bytes(b))

    mav = d.MAVLink(W(), srcSystem=1, srcComponent=1)
    mav.send(feedback_message(d, time_usec=5, lat=473977420, lng=85455940, alt_msl=538.0, alt_rel=50.0, roll=0.0,
                              pitch=0.0, yaw=90.0, foc_len=0.0, img_idx=7, target_system=0, cam_idx=0, flags=0))
    f = sent[0]
    assert f[0] == 0xFD and f[7] | f[8] << 8 | f[9] << 16 == 180
    payload = f[10:10 + f[1]].ljust(FEEDBACK_STRUCT.size, b"\0")
    fields = FEEDBACK_STRUCT.unpack(payload)
    assert fields[1] == 473977420 and fields[9] == 7
    crc = d.x25crc(f[1:10 + f[1]])
    crc.accumulate(struct.pack("B", FEEDBACK_CRC_EXTRA))
    assert struct.unpack("<H", f[10 + f[1]:12 + f[1]])[0] == crc.crc


# ----------------------------------------------------------------------------- the vehicle
def fly(v: VehicleModel, tgt: Target, seconds: float, dt: float = 0.005, lim: Limits | None = None):
    out = []
    for _ in range(int(seconds / dt)):
        v.step(dt, tgt, lim or Limits(), armed=True)
        out.append((*v.position, *v.velocity))
    return np.array(out)


def test_tilt_limit_parameter_caps_the_speed_live():
    p = px4_params()
    v = VehicleModel(position=(0, 0, -30), params=p)
    tgt = Target(position=np.array([np.nan, np.nan, -30.0]), velocity=np.array([11.0, 0.0, 0.0]))
    fast = fly(v, tgt, 20)[-200:, 3].mean()
    p["MPC_TILTMAX_AIR"] = 20.0                      # PARAM_SET writes this dict
    slow = fly(v, tgt, 20)[-200:, 3].mean()
    assert 9.3 < fast < 10.3                         # g tan 45 / (SIH_KDV / mass)
    assert slow == pytest.approx(9.80665 * math.tan(math.radians(20.0)), rel=0.05)


def test_controller_reads_the_autopilots_live_parameters():
    for ap, names in (("px4", ("MPC_TILTMAX_AIR", "MPC_XY_VEL_P_ACC", "MPC_JERK_AUTO", "MPC_XY_TRAJ_P")),
                      ("ardupilot", ("ANGLE_MAX", "PSC_POSXY_P", "PSC_VELXY_P", "WPNAV_JERK"))):
        sim = SimAutopilot(ap)
        try:
            assert sim.vehicle.control.params is sim.params          # PARAM_SET lands here
            assert all(n in sim.params for n in names)
        finally:
            for l in sim.links.values():
                l.close()


def test_autopilot_wind_option_blows_the_hover_away_only_briefly():
    sim = SimAutopilot("px4", wind_speed=(0.0, 5.0, 0.0), gust_std=0.5, seed=3)
    try:
        sim._arm(True, False)
        sim._takeoff(math.nan)                                     # AUTO.TAKEOFF to MIS_TAKEOFF_ALT
        sim.step_sim(30.0)
        assert sim.mode == "AUTO.LOITER"
        drift = np.hypot(*(sim.vehicle.position[:2] - sim.home_ned[:2]))
        assert drift < 2.0 and sim.vehicle.body.tilt() > math.radians(10)   # leaning into 5 m/s
    finally:
        for l in sim.links.values():
            l.close()


def test_hover_holds_against_wind_and_gusts_repeat_with_the_seed():
    def run(seed):
        v = VehicleModel(position=(0, 0, -20), params=px4_params(),
                         wind=Wind(mean=(4.0, 0.0, 0.0), gust_std=1.0, gust_tau=2.0, seed=seed))
        tr = fly(v, Target(position=np.array([0.0, 0.0, -20.0])), 30)
        return tr, v.body.tilt()

    a, tilt = run(1)
    b, _ = run(1)
    c, _ = run(2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    late = a[-2000:, :3] - [0.0, 0.0, -20.0]
    assert np.sqrt(np.mean(np.sum(late ** 2, axis=1))) < 1.0       # the integrators hold the point
    assert tilt > math.radians(5)                    # leaning into 4 m/s of wind (4 N of drag)


def test_estimator_is_noisy_and_late():
    est = Estimator(pos_std=0.05, vel_std=0.02, latency=0.1, seed=4)
    v = VehicleModel(position=(0, 0, -20), params=px4_params(), estimator=est)
    tgt = Target(position=np.array([np.nan, np.nan, -20.0]), velocity=np.array([5.0, 0.0, 0.0]))
    fly(v, tgt, 10)
    lag = v.position[0] - v.est_position[0]
    assert lag == pytest.approx(5.0 * 0.1, abs=0.2)
    assert 0.0 < abs(v.est_position[1] - v.position[1]) < 0.2


def test_offboard_step_is_flown_with_the_real_lag():
    """A 20 m step in position: PX4's controller and the airframe need several seconds and the
    speed stays under MPC_XY_VEL_MAX; the old ideal vehicle covered it in ~2 s."""
    v = VehicleModel(position=(0, 0, -20), params=px4_params())
    tr = fly(v, Target(position=np.array([20.0, 0.0, -20.0])), 12)
    t_arrive = np.argmax(tr[:, 0] > 19.5) * 0.005
    assert 2.5 < t_arrive < 8.0
    assert tr[:, 3].max() < 12.0
    assert abs(tr[-1, 0] - 20.0) < 0.5 and abs(tr[-1, 2] + 20.0) < 0.3


# ----------------------------------------------------------------------------- over MAVLink
def test_px4_auto_mission_over_mavlink_in_the_real_time_loop():
    """The same AUTO code in SimAutopilot's real-time thread: a GCS uploads, sets AUTO.MISSION and
    arms; the vehicle flies, reports MISSION_ITEM_REACHED / MISSION_CURRENT, photographs, RTLs."""
    items = [MissionItem(0, 3, 22, z=5.0), wp(1, 12, 0, 5), do(2, 206, 4.0, 0.0, 1.0), wp(3, 12, 10, 5),
             do(4, 206, 0.0, 0.0, 0.0), MissionItem(5, 2, 20)]
    with SimAutopilot("px4", speedup=3.0, params={"RTL_RETURN_ALT": 5.0}) as sim, \
            Gcs(sim.url("gcs"), sysid=255, compid=190) as c:
        c.wait_heartbeat()
        assert c.upload(items).accepted
        assert c.set_mode(4, 4) == ACCEPTED                      # AUTO.MISSION
        assert c.command(400, 1) == ACCEPTED                     # arm
        reached, triggers = set(), []
        end = time.monotonic() + 30
        while 3 not in reached and time.monotonic() < end:
            m = c.conn.recv_match(type=["MISSION_ITEM_REACHED", "CAMERA_TRIGGER"], blocking=True, timeout=0.5)
            if m is not None and m.get_type() == "MISSION_ITEM_REACHED":
                reached.add(m.seq)
            elif m is not None:
                triggers.append(m.seq)
        assert reached >= {0, 1, 3}
        assert sim.wait_for(lambda s: s.mode == "AUTO.RTL", timeout=5)
        n = len(sim.photos())
        assert n >= 3                                           # at wp 1, then every 4 m of the 10 m leg
        assert triggers == list(range(n))                       # each announced, in order
        with sim._lock:
            assert [cmd for _, cmd, _, _ in sim.vehicle_commands] == [206, 206, 20]


# ----------------------------------------------------------------------------- AUTO heading (issue 18)
SQUARE_NE = [(60, 0), (60, 60), (0, 60)]


def _square(yaw):
    items = [MissionItem(0, 3, 22, z=20.0)]
    for i, (n, e) in enumerate(SQUARE_NE):
        lat, lon = ned_to_latlon(n, e, ORIGIN[0], ORIGIN[1])
        items.append(MissionItem(i + 1, 3, 16, param4=yaw, x=lat, y=lon, z=20.0))
    return items


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_auto_faces_the_next_waypoint_turning_within_the_yaw_limits(autopilot):
    items = _square(math.nan)
    if autopilot == "ardupilot":
        items = [MissionItem(0, 0, 16, x=ORIGIN[0], y=ORIGIN[1], z=ORIGIN[2])] + \
            [MissionItem(i + 1, it.frame, it.command, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
             for i, it in enumerate(items)]
    sim, t, track, yaw = fly_mission(autopilot, items, ORIGIN, timeout=120.0, sample=0.02, with_yaw=True)
    headings = []
    for (n0, e0), (n1, e1) in zip(SQUARE_NE, SQUARE_NE[1:]):
        k = int(np.argmin(np.hypot(track[:, 0] - 0.5 * (n0 + n1), track[:, 1] - 0.5 * (e0 + e1))))
        headings.append(math.degrees(yaw[k, 0]) % 360.0)
    assert headings == pytest.approx([90.0, 180.0], abs=5.0)     # mid-leg: the bearing of the leg
    if autopilot == "px4":   # calibrated on PX4's logs; ArduPilot's yaw loop has no reference log here
        p99 = math.degrees(np.percentile(np.abs(yaw[:, 1]), 99))
        assert 20.0 < p99 <= 60.0 * 1.1                            # MPC_YAWRAUTO_MAX, the airframe's overshoot


def test_px4_auto_holds_the_param4_heading_the_whole_mission():
    sim, t, track, yaw = fly_mission("px4", _square(0.0), ORIGIN, timeout=120.0, sample=0.02, with_yaw=True)
    assert sim.auto is None or sim.auto.finished or sim.mode == "AUTO.RTL"
    assert math.degrees(np.abs(yaw[:, 0]).max()) < 1.0          # north from takeoff to the last waypoint


def test_a_yaw_step_is_flown_at_the_attitude_loops_rate_with_the_fitted_lag():
    v = VehicleModel(position=(0, 0, -20), params=px4_params())
    tgt = Target(position=np.array([0.0, 0, -20]), yaw=math.radians(100.0))
    peak = 0.0
    for _ in range(int(3.0 / 0.005)):
        v.step(0.005, tgt, Limits(), armed=True)
        peak = max(peak, v.yaw_rate)
    # the real SIH (survey-companion.ulg, a 98 deg step): peak ~144 deg/s, overshoot to ~114 deg
    assert 120.0 < math.degrees(peak) < 200.0
    assert math.degrees(v.yaw) == pytest.approx(100.0, abs=5.0)
