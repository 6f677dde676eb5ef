"""Log reading: the shared real .tlogs, and generated logs with retries, damage and MAVLink 1."""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as mav1
from shared_data import shared_file

from companion.logs.reader import LogError, read_log, read_mission
from companion.mavlink.dialect import mavlink as mav2
from companion.mission.files import MissionFileError

T0 = 1_700_000_000.0


def shared(name: str) -> Path:
    return shared_file("tlogs", name)


# ------------------------------------------------------------------ real logs

def test_37_item_mission_is_rebuilt_exactly():
    log = read_log(shared("arducopter-auto-37items-2021-12-08.tlog"))
    m = log.require_mission()
    assert len(m) == 37 and log.autopilot == "ardupilot" and log.vehicle == (10, 1)
    cmds = [it.command for it in m.items]
    assert cmds == [16, 22] + [16] * 34 + [20]
    assert [it.seq for it in m.items] == list(range(37))
    home, takeoff = m.items[0], m.items[1]
    assert home.frame == 0 and home.wire_xy() == (-158403208, -479262100) and home.z == pytest.approx(1050.38)
    assert takeoff.frame == 3 and takeoff.z == 30.0 and takeoff.param1 == 20.0
    # a few waypoints checked against the raw MISSION_ITEM_INT values in the log
    assert m.items[2].wire_xy() == (-158402215, -479276200) and m.items[2].z == 25.0
    assert m.items[24].wire_xy() == (-158401145, -479294845)
    assert m.items[35].wire_xy() == (-158392830, -479293405)
    assert all(it.frame == 3 and it.z == 25.0 for it in m.items[2:36])
    assert m.home == pytest.approx((-15.8403208, -47.92621, 1050.38), abs=1e-4)
    assert len(log.transfers) == 1 and log.transfers[0].direction == "download"
    assert log.transfers[0].ack == 0 and log.transfers[0].resent == 0


def test_37_item_log_flown_path_and_modes():
    from companion.mission.geodesy import LocalProjection
    log = read_log(shared("arducopter-auto-37items-2021-12-08.tlog"))
    assert log.duration == pytest.approx(326.1, abs=0.5)
    t, ned, source = log.flown_path(LocalProjection(*log.home))
    assert source == "LOCAL_POSITION_NED" and len(t) == 648
    assert t[-1] - t[0] == pytest.approx(325, abs=2)
    # this recording never armed (PreArm: throttle below failsafe): the "path" is a few metres of
    # GPS/EKF wander about home, which is what an honest reader must show
    assert all(not m.armed for m in log.modes) and log.modes[0].mode == "STABILIZE"
    extent = ned.max(0) - ned.min(0)
    assert np.all(extent < 15.0) and np.linalg.norm(ned.mean(0)[:2]) < 10.0


def test_modes_log_segments_and_real_flight():
    from companion.mission.geodesy import LocalProjection
    log = read_log(shared("arducopter-modes-2021-12-02.tlog"))
    assert len(log.segments) == 3 and log.segment == 0  # three recordings back to back in one file
    assert "3 recordings" in log.warnings[0]
    seq = [m.mode for m in log.modes]
    for mode in ("ALT_HOLD", "AUTO", "LOITER", "RTL"):
        assert mode in seq
    assert seq.index("AUTO") < seq.index("RTL")
    assert log.mission is None
    with pytest.raises(LogError, match="no mission transfer"):
        log.require_mission()
    t, ned, source = log.flown_path(LocalProjection(*log.home))
    assert source == "LOCAL_POSITION_NED"
    extent = ned.max(0) - ned.min(0)
    assert 100 < extent[0] < 1000 and 100 < extent[1] < 1000 and 10 < extent[2] < 100
    # LOCAL_POSITION_NED moved onto home agrees with the projected GLOBAL_POSITION_INT fixes
    g = log.global_
    gned = LocalProjection(*log.home).to_ned(g["lat"], g["lon"], g["alt"])
    inside = (g.t > t[0]) & (g.t < t[-1])
    at_fix = np.column_stack([np.interp(g.t[inside], t, ned[:, k]) for k in range(3)])
    assert inside.sum() > 400
    assert np.median(np.linalg.norm(gned[inside] - at_fix, axis=1)) < 3.0
    other = read_log(shared("arducopter-modes-2021-12-02.tlog"), segment=1)
    assert other.segment == 1 and other.duration == pytest.approx(488.2, abs=1)
    with pytest.raises(LogError, match="no segment 7"):
        read_log(shared("arducopter-modes-2021-12-02.tlog"), segment=7)


def test_mavlink1_log_reads_global_path_modes_and_home():
    from companion.mission.geodesy import LocalProjection
    log = read_log(shared("apm-mavlink1-2013-10-13.tlog"))
    assert set(log.mavlink_versions) == {1}
    assert log.autopilot == "ardupilot" and log.local is None and len(log.global_) == 702
    assert [m.mode for m in log.modes][:2] == ["STABILIZE", "LOITER"]
    assert log.home[:2] == pytest.approx((41.1857490, -96.0104675), abs=1e-6)
    assert 290 < log.home[2] < 320  # item 0 says 0 m; taken from the position reports instead
    t, ned, source = log.flown_path(LocalProjection(*log.home))
    assert source == "GLOBAL_POSITION_INT"
    assert np.all(np.abs(ned[:, :2]) < 500) and -200 < ned[:, 2].min() and ned[:, 2].max() < 20
    with pytest.raises(LogError, match="no mission transfer"):
        log.require_mission()


def test_read_mission_takes_a_tlog():
    m = read_mission(shared("arducopter-auto-37items-2021-12-08.tlog"))
    assert len(m) == 37


# ------------------------------------------------------------------ generated logs

class LogWriter:
    """Writes tlog records (8-byte big-endian usec stamp + frame) from any pymavlink dialect."""

    def __init__(self, path: Path, dialect=mav2):
        self.path, self.dialect, self.buf, self.t = path, dialect, bytearray(), T0
        self.encoders = {}

    def send(self, sysid, compid, msg, dt=0.01):
        key = (sysid, compid)
        if key not in self.encoders:
            self.encoders[key] = self.dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        frame = msg.pack(self.encoders[key])
        self.encoders[key].seq = (self.encoders[key].seq + 1) % 256
        self.t += dt
        self.buf += struct.pack(">Q", int(self.t * 1e6)) + frame

    def close(self):
        self.path.write_bytes(bytes(self.buf))
        return self.path


VEH, GCS = (1, 1), (255, 190)
WAYPOINTS = [(47.0 + 1e-4 * i, 8.0 + 2e-4 * i, 10.0 + i) for i in range(5)]


def _item(d, seq, lat, lon, alt, cmd=16):
    return d.MAVLink_mission_item_int_message(VEH[0], VEH[1], seq, 6, cmd, 0, 1, 0, 0, 0, 0,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0)


def _flight(path: Path, *, retries: bool = True, upload_refused: bool = False) -> Path:
    w = LogWriter(path)
    d = mav2
    hb = d.MAVLink_heartbeat_message(2, 12, 128 | 1, 6 << 16, 4, 3)  # PX4 quad, armed, offboard
    w.send(*VEH, hb)
    # an upload by a GCS: COUNT sent twice (first lost), item 2 sent twice, then accepted
    w.send(*GCS, d.MAVLink_mission_count_message(VEH[0], VEH[1], len(WAYPOINTS), 0, 0xABCDEF))
    if retries:
        w.send(*GCS, d.MAVLink_mission_count_message(VEH[0], VEH[1], len(WAYPOINTS), 0, 0xABCDEF), dt=1.5)
    for seq, (lat, lon, alt) in enumerate(WAYPOINTS):
        w.send(*VEH, d.MAVLink_mission_request_int_message(GCS[0], GCS[1], seq, 0))
        if retries and seq == 2:
            w.send(*GCS, _item(d, seq, lat, lon, alt))
            w.send(*VEH, d.MAVLink_mission_request_int_message(GCS[0], GCS[1], seq, 0), dt=0.25)
        w.send(*GCS, _item(d, seq, lat, lon, alt))
    w.send(*VEH, d.MAVLink_mission_ack_message(GCS[0], GCS[1], 0, 0, 0xABCDEF))
    if upload_refused:  # a second, different upload that the vehicle refuses must not replace it
        w.send(*GCS, d.MAVLink_mission_count_message(VEH[0], VEH[1], 2, 0, 0))
        w.send(*GCS, _item(d, 0, 10, 10, 10))
        w.send(*GCS, _item(d, 1, 10, 10, 10, cmd=178))
        w.send(*VEH, d.MAVLink_mission_ack_message(GCS[0], GCS[1], 3, 0, 0))  # MAV_MISSION_UNSUPPORTED
    for k in range(50):
        w.send(*VEH, d.MAVLink_local_position_ned_message(k * 100, 0.5 * k, 0.1 * k, -5.0, 5.0, 1.0, 0.0), dt=0.1)
        if k % 10 == 0:
            w.send(*VEH, hb)
    return w.close()


def test_generated_upload_with_retries_is_folded(tmp_path):
    log = read_log(_flight(tmp_path / "f.tlog"))
    m = log.require_mission()
    assert log.autopilot == "px4" and log.vehicle == VEH
    assert len(m) == 5 and m.mission_id == 0xABCDEF
    for it, (lat, lon, alt) in zip(m.items, WAYPOINTS):
        assert it.x == pytest.approx(lat, abs=1e-7) and it.y == pytest.approx(lon, abs=1e-7) and it.z == alt
    tr = log.transfers[0]
    assert tr.direction == "upload" and tr.count_retries == 1 and tr.resent == 1 and tr.ack == 0
    assert log.modes[0].mode == "OFFBOARD" and log.modes[0].armed
    assert len(log.local) == 50 and log.local.duration == pytest.approx(4.9, abs=0.05)
    assert log.warnings == []


def test_refused_upload_does_not_replace_the_mission(tmp_path):
    log = read_log(_flight(tmp_path / "f.tlog", upload_refused=True))
    assert len(log.require_mission()) == 5
    assert any("refused (MAV_MISSION_RESULT 3)" in w for w in log.warnings)


def test_truncated_log_keeps_what_was_read(tmp_path):
    full = _flight(tmp_path / "f.tlog").read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(full[:-7])  # ends inside the last frame
    log = read_log(cut)
    assert len(log.require_mission()) == 5 and len(log.local) == 49
    assert any("truncated" in w and "torn frame" in w for w in log.warnings)


def test_log_cut_during_the_mission_transfer_says_so(tmp_path):
    full = _flight(tmp_path / "f.tlog", retries=False).read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(full[:300])
    log = read_log(cut)
    assert log.mission is None and log.transfers and not log.transfers[0].complete
    with pytest.raises(LogError, match=r"no complete mission: the last transfer was a upload of [0-4]/5 items"):
        log.require_mission()
    with pytest.raises(LogError, match="no complete mission"):
        read_mission(cut)


def test_corrupt_bytes_in_the_middle_are_skipped(tmp_path):
    data = bytearray(_flight(tmp_path / "f.tlog").read_bytes())
    mid = len(data) * 3 // 4
    data[mid:mid + 40] = bytes(40)  # zeroes over a stretch of position records
    p = tmp_path / "bad.tlog"
    p.write_bytes(bytes(data))
    log = read_log(p)
    assert len(log.require_mission()) == 5
    assert 40 <= len(log.local) < 50
    assert any("corrupt" in w for w in log.warnings)
    assert np.all(np.diff(log.local.t) > 0)


def test_mavlink1_generated_mission_download(tmp_path):
    w = LogWriter(tmp_path / "v1.tlog", dialect=mav1)
    w.send(*VEH, mav1.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3))  # ArduPilot copter, STABILIZE
    w.send(*GCS, mav1.MAVLink_mission_request_list_message(VEH[0], VEH[1]))
    w.send(*VEH, mav1.MAVLink_mission_count_message(GCS[0], GCS[1], 3))
    items = [(0, 0, 16, -35.36, 149.16, 584.0), (1, 3, 22, 0, 0, 20.0), (2, 3, 16, -35.361, 149.161, 20.0)]
    for seq, frame, cmd, lat, lon, alt in items:
        w.send(*GCS, mav1.MAVLink_mission_request_message(VEH[0], VEH[1], seq))
        w.send(*VEH, mav1.MAVLink_mission_item_message(GCS[0], GCS[1], seq, frame, cmd, 0, 1, 0, 0, 0, 0,
                                                       lat, lon, alt))
    w.send(*GCS, mav1.MAVLink_mission_ack_message(VEH[0], VEH[1], 0))
    log = read_log(w.close())
    m = log.require_mission()
    assert set(log.mavlink_versions) == {1}
    assert [it.command for it in m.items] == [16, 22, 16]
    assert m.items[2].x == pytest.approx(-35.361, abs=1e-5)  # float32 on the MAVLink 1 wire
    assert m.home == pytest.approx((-35.36, 149.16, 584.0), abs=1e-5)
    assert log.transfers[0].direction == "download"


@pytest.mark.parametrize("content, pattern", [
    (b"", "is empty"),
    (b'{"fileType": "Plan"}', "is a mission file, not a flight log"),
    (b"QGC WPL 110\n", "is a mission file, not a flight log"),
    (b"hello, this is not a log at all " * 20, "no readable MAVLink messages"),
])
def test_unusable_logs(tmp_path, content, pattern):
    p = tmp_path / "x.tlog"
    p.write_bytes(content)
    with pytest.raises(LogError, match=pattern):
        read_log(p)


def test_missing_log(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        read_log(tmp_path / "none.tlog")


def test_tlog_without_mission_through_read_mission_is_a_clear_error(tmp_path):
    w = LogWriter(tmp_path / "hb.tlog")
    w.send(*VEH, mav2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    with pytest.raises(LogError, match="no mission transfer") as e:
        read_mission(w.close())
    assert isinstance(e.value, ValueError) and not isinstance(e.value, MissionFileError)


# ------------------------------------------------------------------ a tlog the companion wrote itself

def test_companion_written_tlog_reads_back_mission_and_setpoints(tmp_path):
    """Companion link (B's Link + TlogWriter) against the simulated PX4 (A's): the log it
    records, both directions, gives back the downloaded mission, its PX4 id and our setpoints."""
    import time

    from companion.mission.files import for_autopilot
    link_mod = pytest.importorskip("companion.mavlink.link", reason="the companion link has not landed")
    transfer = pytest.importorskip("companion.mavlink.mission_transfer", reason="mission download has not landed")
    sim_mod = pytest.importorskip("companion.sim", reason="the simulated autopilot has not landed")
    from companion.sim.gcs import Gcs

    plan = shared_file("missions", "qgroundcontrol_sample.plan")
    if not plan.exists():
        pytest.skip("shared sample qgroundcontrol_sample.plan not present")
    items = for_autopilot(read_mission(plan), "px4").items
    path = tmp_path / "companion.mavlink.tlog"
    sent = []
    with sim_mod.SimAutopilot("px4") as sim:
        with Gcs(sim.url("gcs")) as gcs:
            gcs.wait_heartbeat()
            up = gcs.upload(items)
        assert up.accepted
        with link_mod.Link(sim.url("onboard"), tlog_path=path) as link:
            link.wait_vehicle(5.0)
            downloaded = transfer.download_mission(link)
            for k in range(30):
                p = (0.1 * k, -0.05 * k, -2.0 - 0.01 * k)
                v = (1.0, -0.5, -0.1)
                a = (0.0, 0.01 * k, 0.0)
                link.send(link.mav.set_position_target_local_ned_encode(
                    int(k * 20), sim.sysid, 1, 1, 0x0C00, *p, *v, *a, 0.0, 0.0))
                sent.append(p + v + a)
                time.sleep(0.02)
    log = read_log(path)
    assert log.vehicle == (1, 1) and log.autopilot == "px4"
    m = log.require_mission()
    assert m.same_items(downloaded)
    # PX4 reads back what it stored (frame 3 -> 6, takeoff pitch dropped); the path is the same
    assert [it.command for it in m.items] == [it.command for it in items]
    assert [it.wire_xy() for it in m.items] == [it.wire_xy() for it in items]
    assert m.mission_id == up.opaque_id != 0  # PX4's CRC32 plan id, read with our dialect
    tr = [t for t in log.transfers if t.mission_type == 0][-1]
    assert tr.direction == "download" and tr.ack == 0 and tr.sender == (1, 1)
    sp = log.setpoints
    got = np.column_stack([sp[k] for k in ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")])
    assert got.shape == (30, 9)
    np.testing.assert_allclose(got, np.array(sent), atol=1e-6)  # float32 on the wire
    assert np.all(sp["type_mask"] == 0x0C00) and np.all(sp["coordinate_frame"] == 1)
    assert len(log.local) > 5  # the vehicle's own LOCAL_POSITION_NED was recorded too
    assert log.warnings == []


# ------------------------------------------------------------------ PX4 ULog

_ULOG_TYPES = {"uint64_t": "Q", "uint16_t": "H", "uint8_t": "B", "bool": "?", "float": "f", "double": "d"}


class ULogWriter:
    """A minimal ULog (file format v1: header, flag bits, formats, subscriptions, data) for tests."""

    def __init__(self):
        self.defs, self.data, self.formats, self.ids = bytearray(), bytearray(), {}, {}

    @staticmethod
    def _msg(kind: bytes, payload: bytes) -> bytes:
        return struct.pack("<HB", len(payload), kind[0]) + payload

    def topic(self, name: str, fields: list[tuple[str, str]]):
        spec = name + ":" + "".join(f"{t} {f};" for t, f in [("uint64_t", "timestamp")] + fields)
        self.defs += self._msg(b"F", spec.encode())
        self.formats[name] = "<" + "Q" + "".join(_ULOG_TYPES[t] for t, _ in fields)
        self.ids[name] = len(self.ids)

    def write(self, name: str, t_us: int, *values):
        self.data += self._msg(b"D", struct.pack("<H", self.ids[name]) + struct.pack(self.formats[name], t_us, *values))

    def save(self, path: Path) -> Path:
        head = b"ULog\x01\x12\x35" + b"\x01" + struct.pack("<Q", 0)
        flags = self._msg(b"B", bytes(16) + bytes(24))
        subs = b"".join(self._msg(b"A", struct.pack("<BH", 0, i) + n.encode()) for n, i in self.ids.items())
        path.write_bytes(head + flags + bytes(self.defs) + subs + bytes(self.data))
        return path


def _ulog(path: Path) -> Path:
    u = ULogWriter()
    u.topic("vehicle_local_position", [("float", "x"), ("float", "y"), ("float", "z"), ("float", "vx"),
                                       ("float", "vy"), ("float", "vz"), ("double", "ref_lat"),
                                       ("double", "ref_lon"), ("float", "ref_alt"), ("bool", "xy_global")])
    u.topic("vehicle_status", [("uint8_t", "nav_state"), ("uint8_t", "arming_state")])
    u.topic("navigator_mission_item", [("float", "latitude"), ("float", "longitude"), ("float", "altitude"),
                                       ("float", "yaw"), ("uint16_t", "sequence_current"), ("uint16_t", "nav_cmd"),
                                       ("bool", "altitude_is_relative")])
    u.topic("vehicle_gps_position", [("uint64_t", "time_utc_usec")])
    boot = 5_000_000
    u.write("vehicle_gps_position", boot, int(T0 * 1e6) + boot)
    u.write("vehicle_status", boot, 2, 1)       # POSCTL, disarmed
    u.write("vehicle_status", boot + 1_000_000, 3, 2)  # MISSION, armed
    for seq, (lat, lon, alt, cmd) in enumerate([(47.0, 8.0, 10.0, 22), (47.0001, 8.0, 10.0, 16),
                                                (47.0001, 8.0002, 12.0, 16)]):
        for _ in range(2):  # published twice per item, as the navigator does on updates
            u.write("navigator_mission_item", boot + 1_000_000 + seq * 3_000_000, lat, lon, alt, math.pi / 2,
                    seq, cmd, True)
    for k in range(100):
        u.write("vehicle_local_position", boot + k * 100_000, 0.1 * k, 0.2 * k, -10.0, 1.0, 2.0, 0.0,
                47.0, 8.0, 488.0, True)
    return u.save(path)


def test_ulog_path_modes_origin_and_executed_items(tmp_path):
    pytest.importorskip("pyulog", reason="pyulog (the 'replay' extra) is not installed")
    log = read_log(_ulog(tmp_path / "f.ulg"))
    assert log.kind == "ulog" and log.autopilot == "px4"
    assert len(log.local) == 100 and log.local["y"][-1] == pytest.approx(19.8, rel=1e-6)
    assert log.start_time == pytest.approx(T0 + 5.0, abs=1e-3)  # GPS time moved the boot clock to the epoch
    assert log.duration == pytest.approx(9.9, abs=1e-3)
    assert log.origin == pytest.approx((47.0, 8.0, 488.0))
    assert [(m.mode, m.armed) for m in log.modes] == [("POSCTL", False), ("MISSION", True)]
    m = log.require_mission()
    assert [it.command for it in m.items] == [22, 16, 16] and [it.seq for it in m.items] == [0, 1, 2]
    assert m.items[2].x == pytest.approx(47.0001, abs=1e-5) and m.items[2].z == 12.0
    assert m.items[0].param4 == pytest.approx(90.0)
    assert any("does not hold the uploaded plan" in w for w in log.warnings)


def test_damaged_ulog_is_a_clear_error(tmp_path):
    pytest.importorskip("pyulog", reason="pyulog (the 'replay' extra) is not installed")
    p = tmp_path / "bad.ulg"
    p.write_bytes(b"ULog\x01\x12\x35\x01" + bytes(3))
    with pytest.raises(LogError, match="not a readable PX4 ULog"):
        read_log(p)


def test_truncated_ulog_keeps_what_was_read(tmp_path):
    pytest.importorskip("pyulog", reason="pyulog (the 'replay' extra) is not installed")
    full = _ulog(tmp_path / "f.ulg").read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(full[:-30])  # ends inside the last position record
    log = read_log(cut)
    assert 97 <= len(log.local) < 100 and len(log.require_mission()) == 3


def test_real_logs_have_no_damage_warnings():
    for name in ("arducopter-auto-37items-2021-12-08.tlog", "apm-mavlink1-2013-10-13.tlog"):
        warnings = " ".join(read_log(shared(name)).warnings)
        assert not any(w in warnings for w in ("corrupt", "torn", "truncated", "could not be read"))
