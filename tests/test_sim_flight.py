"""Modes, commands, parameters, streams and the vehicle model of the simulated autopilot."""
from __future__ import annotations

import struct
import threading
import time

import numpy as np
import pytest

from companion.sim import SimAutopilot
from companion.sim.gcs import Gcs

MASK_PVA = 0x0C00        # position + velocity + acceleration, yaw and yaw rate ignored
ACCEPTED, TEMP_REJECTED, FAILED = 0, 1, 4


class Streamer:
    """Sends SET_POSITION_TARGET_LOCAL_NED at a fixed rate from a thread, as a companion would."""

    def __init__(self, client: Gcs, rate: float = 20.0) -> None:
        self.c, self.period = client, 1.0 / rate
        self.pos, self.vel = np.zeros(3), np.zeros(3)
        self.mask = MASK_PVA
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.c.conn.mav.set_position_target_local_ned_send(0, 1, 1, 1, self.mask, *self.pos, *self.vel,
                                                                0, 0, 0, 0, 0)
            time.sleep(self.period)

    def __enter__(self) -> "Streamer":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)


def main_mode(hb) -> int:
    return (hb.custom_mode >> 16) & 0xFF


def test_px4_offboard_refused_without_setpoints_then_accepted_with_them():
    with SimAutopilot("px4") as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        assert c.set_mode(6) == TEMP_REJECTED
        assert any("Offboard" in t for _, _, t in sim.statustexts)
        with Streamer(c, rate=10):
            time.sleep(0.4)
            assert c.set_mode(6) == ACCEPTED
            hb = c.wait_message("HEARTBEAT", 2, pred=lambda m: main_mode(m) == 6)
            assert hb is not None and hb.autopilot == 12 and hb.type == 2 and hb.base_mode & 1


def test_px4_one_hz_setpoints_are_not_enough_for_offboard():
    with SimAutopilot("px4") as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        with Streamer(c, rate=1.0):
            time.sleep(1.2)
            assert c.set_mode(6) == TEMP_REJECTED


def test_px4_takes_off_from_offboard_setpoints_and_fails_safe_after_com_of_loss_t():
    with SimAutopilot("px4", params={"COM_OBL_RC_ACT": 5}) as sim, \
            Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        s = Streamer(c, rate=20)
        s.pos = np.array([0.0, 0.0, -3.0])
        with s:
            time.sleep(0.3)
            assert c.set_mode(6) == ACCEPTED
            assert c.command(400, 1) == ACCEPTED
            assert sim.wait_for(lambda v: v.vehicle.position[2] < -2.8, timeout=8)
            assert sim.mode == "OFFBOARD" and not sim.events_of("failsafe")
            s.stop()
            t_stop = time.monotonic()
            assert sim.wait_for(lambda v: v.mode != "OFFBOARD", timeout=3)
            waited = time.monotonic() - t_stop
        assert 0.9 <= waited <= 1.6                     # COM_OF_LOSS_T = 1 s
        assert sim.mode == "AUTO.LOITER" and sim.events_of("failsafe")
        z = sim.vehicle.position[2]
        time.sleep(0.5)
        assert abs(sim.vehicle.position[2] - z) < 0.3 and sim.armed      # holds, still flying


def test_px4_clamps_descent_to_mpc_z_vel_max_dn():
    with SimAutopilot("px4") as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        s = Streamer(c, rate=20)
        s.pos = np.array([0.0, 0.0, -12.0])
        with s:
            time.sleep(0.3)
            c.set_mode(6)
            c.command(400, 1)
            assert sim.wait_for(lambda v: v.vehicle.position[2] < -11.5, timeout=15)
            time.sleep(1.0)
            # a plan that wants 4 m/s down: flown at MPC_Z_VEL_MAX_DN = 1.5 m/s
            s.mask = 0x0C00
            s.pos, s.vel = np.array([0.0, 0.0, -4.0]), np.array([0.0, 0.0, 4.0])
            time.sleep(2.5)
            vz = max(smp.velocity[2] for smp in list(sim.history)[-40:])
        assert 1.3 < vz <= 1.6


def test_px4_int_params_are_bytewise_and_param_set_changes_limits():
    with SimAutopilot("px4") as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        c.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 4))[0], 6)
        pv = c.wait_message("PARAM_VALUE", 2, pred=lambda m: m.param_id == "COM_OBL_RC_ACT")
        assert pv is not None and pv.param_type == 6
        assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
        c.conn.mav.param_set_send(1, 1, b"MPC_Z_VEL_MAX_DN", 1.0, 9)
        pv = c.wait_message("PARAM_VALUE", 2, pred=lambda m: m.param_id == "MPC_Z_VEL_MAX_DN")
        assert pv.param_value == pytest.approx(1.0) and sim.params["MPC_Z_VEL_MAX_DN"] == 1.0
        assert sim._limits().z_dn == 1.0


def test_ardupilot_streams_nothing_until_asked():
    with SimAutopilot("ardupilot", ekf_settle_s=0) as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        seen = c.drain(1.0)
        assert set(seen) <= {"HEARTBEAT", "STATUSTEXT"}
        c.conn.mav.request_data_stream_send(1, 1, 6, 4, 1)   # POSITION group at 4 Hz
        c.command(511, 32, 50_000)                     # then LOCAL_POSITION_NED every 50 ms
        seen = c.drain(1.0)
        assert 15 <= seen.get("LOCAL_POSITION_NED", 0) <= 25
        # 4 Hz over the 1 s drain, plus what queued during the command's round trip
        assert 2 <= seen.get("GLOBAL_POSITION_INT", 0) <= 9
        assert "ATTITUDE" not in seen


def test_ardupilot_arming_waits_for_ekf_with_real_statustext():
    with SimAutopilot("ardupilot", ekf_settle_s=1.5) as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        assert c.set_mode(4) == ACCEPTED
        assert c.command(400, 1) == FAILED
        assert any(t == "PreArm: Need Position Estimate" for _, _, t in sim.statustexts)
        assert c.command(512, 49) == FAILED            # no EKF origin yet
        assert sim.wait_for(lambda v: v.ekf_ready, timeout=3)
        assert c.command(512, 49) == ACCEPTED
        assert c.command(400, 1) == ACCEPTED and sim.armed
        assert any("is using GPS" in t for _, _, t in sim.statustexts)


def test_ardupilot_guided_needs_nav_takeoff_and_targets_time_out():
    with SimAutopilot("ardupilot", ekf_settle_s=0) as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        c.set_mode(4)
        c.command(400, 1)
        s = Streamer(c, rate=10)
        s.pos = np.array([0.0, 0.0, -5.0])
        with s:
            time.sleep(1.0)
            assert sim.vehicle.landed                  # setpoints alone do not take it off
            assert c.command(22, 0, 0, 0, 0, 0, 0, 4.0) == ACCEPTED
            assert sim.wait_for(lambda v: v.vehicle.position[2] < -3.8, timeout=8)
            s.mask = 0x0C00 | 0b111                    # velocity + acceleration only: 1 m/s north
            s.vel = np.array([1.0, 0.0, 0.0])
            time.sleep(1.5)
            assert sim.vehicle.velocity[0] > 0.7
        # stream stopped: GUID_TIMEOUT (3 s) later the vehicle stops
        assert sim.wait_for(lambda v: v.guided_timed_out, timeout=4.5)
        time.sleep(3.0)
        assert abs(sim.vehicle.velocity[0]) < 0.15 and sim.mode == "GUIDED"


def test_pilot_mode_switch_shows_in_heartbeat_and_events():
    with SimAutopilot("px4") as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        sim.pilot_set_mode("ALTCTL")
        hb = c.wait_message("HEARTBEAT", 2.5, pred=lambda m: main_mode(m) == 2)
        assert hb is not None
        assert sim.events_of("mode")[-1][2].endswith("by pilot")
        with pytest.raises(ValueError):
            sim.pilot_set_mode("GUIDED")               # not a PX4 mode


def test_request_message_answers_origin_and_home_px4():
    with SimAutopilot("px4", start_ned=(3.0, -2.0)) as sim, Gcs(sim.url("onboard"), sysid=1, compid=191) as c:
        c.wait_heartbeat()
        c.conn.mav.command_long_send(1, 1, 512, 0, 49, 0, 0, 0, 0, 0, 0)
        o = c.wait_message("GPS_GLOBAL_ORIGIN", 2)
        assert o.latitude == round(sim.origin[0] * 1e7)
        c.conn.mav.command_long_send(1, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)
        h = c.wait_message("HOME_POSITION", 2)
        assert (h.x, h.y) == pytest.approx((3.0, -2.0)) and h.latitude != o.latitude
        lp = c.wait_message("LOCAL_POSITION_NED", 2)
        assert (lp.x, lp.y) == pytest.approx((3.0, -2.0), abs=1e-3)
        assert c.command(31000, 0) == 3                # unknown command: UNSUPPORTED
