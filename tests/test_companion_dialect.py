"""The generated dialect carries PX4's plan ids and stays wire-compatible with stock pymavlink."""
import json
import struct
import subprocess
import sys

from pymavlink.dialects.v20 import common as stock

from companion.mavlink.dialect import connect, mavlink


def _encode(msg, sysid=1, compid=1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid, use_native=False)
    return msg.pack(mav)


def _parse_ours(buf):
    mav = mavlink.MAVLink(None, use_native=False)
    return mav.parse_buffer(buf)


def test_plan_ids_round_trip_through_our_encoder_and_decoder():
    frames = (_encode(mavlink.MAVLink_mission_current_message(4, 12, 2, 1, 0xDEADBEEF, 7, 0xFFFFFFFF))
              + _encode(mavlink.MAVLink_mission_count_message(255, 191, 12, 0, 0x12345678))
              + _encode(mavlink.MAVLink_mission_ack_message(255, 191, 0, 0, 0x0BADF00D)))
    cur, count, ack = _parse_ours(frames)
    assert (cur.seq, cur.total, cur.mission_id, cur.fence_id, cur.rally_points_id) == (4, 12, 0xDEADBEEF, 7, 0xFFFFFFFF)
    assert (count.count, count.opaque_id) == (12, 0x12345678)
    assert (ack.type, ack.opaque_id) == (0, 0x0BADF00D)


def test_crc_extra_is_unchanged_for_every_message():
    for msgid, cls in mavlink.mavlink_map.items():
        assert stock.mavlink_map[msgid].crc_extra == cls.crc_extra, cls.msgname


def test_stock_frames_without_extensions_decode_with_zero_ids():
    smav = stock.MAVLink(None, srcSystem=1, srcComponent=1, use_native=False)
    buf = stock.MAVLink_mission_current_message(2, 5, 0, 0).pack(smav)
    (msg,) = _parse_ours(buf)
    assert msg.seq == 2 and msg.total == 5 and msg.mission_id == 0


def test_pymavlink_stock_tlog_reader_parses_our_frames(tmp_path):
    path = tmp_path / "ours.tlog"
    frames = [_encode(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), 1, 191),
              _encode(mavlink.MAVLink_mission_current_message(4, 12, 2, 1, 0xDEADBEEF)),
              _encode(mavlink.MAVLink_mission_count_message(255, 191, 12, 0, 0x12345678))]
    with open(path, "wb") as f:
        for i, fr in enumerate(frames):
            f.write(struct.pack(">Q", 1_700_000_000_000_000 + i) + fr)
    # a fresh interpreter with pymavlink's default (stock) dialect, as any other tool would read it
    code = ("import json,sys; from pymavlink import mavutil; m=mavutil.mavlink_connection(sys.argv[1]); out=[]\n"
            "while True:\n x=m.recv_match()\n if x is None: break\n d=x.to_dict(); d.pop('mavpackettype'); out.append([x.get_type(), d])\n"
            "print(json.dumps(out))")
    res = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert [t for t, _ in got] == ["HEARTBEAT", "MISSION_CURRENT", "MISSION_COUNT"]
    assert got[0][1]["type"] == 18 and got[0][1]["autopilot"] == 8
    assert got[1][1]["seq"] == 4 and got[1][1]["total"] == 12
    assert "mission_id" not in got[1][1]  # the stock dialect cannot see it: why we generate ours
    assert got[2][1]["count"] == 12


def test_connect_gives_a_udp_pair_that_speaks_the_dialect():
    a = connect("udpin:127.0.0.1:0", source_system=1, source_component=1)
    try:
        port = a.port.getsockname()[1]
        b = connect(f"udpout:127.0.0.1:{port}", source_system=255, source_component=191)
        try:
            b.mav.mission_current_send(3, 10, 0, 0, 0xCAFE)
            m = a.recv_match(type="MISSION_CURRENT", blocking=True, timeout=2)
            assert m is not None and m.mission_id == 0xCAFE
            assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 191)
        finally:
            b.close()
    finally:
        a.close()
