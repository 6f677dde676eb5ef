"""Mission protocol of the simulated autopilot, driven by plain pymavlink clients."""
from __future__ import annotations

import struct
import zlib

import pytest

from companion.mission.model import MissionItem
from companion.sim import LinkFaults, SimAutopilot
from companion.sim.gcs import Gcs
from companion.sim.mission_crc import crc32part

LAT, LON = 47.397742, 8.545594


def square(alt: float = 10.0, frame: int = 3) -> list[MissionItem]:
    return [MissionItem(0, frame, 22, x=LAT, y=LON, z=alt),
            MissionItem(1, frame, 16, param2=1.5, param4=-90.0, x=LAT + 1e-4, y=LON, z=alt),
            MissionItem(2, frame, 16, x=LAT + 1e-4, y=LON + 1e-4, z=alt),
            MissionItem(3, 2, 20)]


@pytest.fixture
def px4():
    with SimAutopilot("px4") as sim:
        yield sim


@pytest.fixture
def ardupilot():
    with SimAutopilot("ardupilot", ekf_settle_s=0.0) as sim:
        yield sim


def download(client: Gcs, *, use_int: bool = True, mission_type: int = 0):
    client.heartbeat()
    client.conn.mav.mission_request_list_send(1, 1, mission_type)
    cnt = client.wait_message("MISSION_COUNT", 3)
    assert cnt is not None, "no MISSION_COUNT"
    items = []
    for seq in range(cnt.count):
        for _ in range(5):
            if use_int:
                client.conn.mav.mission_request_int_send(1, 1, seq, mission_type)
            else:
                client.conn.mav.mission_request_send(1, 1, seq, mission_type)
            m = client.wait_message("MISSION_ITEM_INT" if use_int else "MISSION_ITEM", 1,
                                    pred=lambda m, s=seq: m.seq == s)
            if m is not None:
                items.append(m)
                break
        else:
            raise AssertionError(f"item {seq} never came")
    client.conn.mav.mission_ack_send(1, 1, 0, mission_type)
    return cnt, items


def reference_crc(items: list[MissionItem]) -> int:
    """PX4's id recomputed independently: zlib's CRC-32 with its pre/post inversion undone."""
    data = b"".join(struct.pack("<BHB4fiif", it.frame, it.command, it.autocontinue, it.param1, it.param2,
                                it.param3, it.param4, *it.wire_xy(), it.z) for it in items)
    return ~zlib.crc32(data, 0xFFFFFFFF) & 0xFFFFFFFF


def test_crc32part_is_the_uninverted_crc32():
    assert crc32part(b"123456789") == ~zlib.crc32(b"123456789", 0xFFFFFFFF) & 0xFFFFFFFF
    assert crc32part(b"") == 0


def test_px4_upload_download_ids_agree_and_match_crc(px4):
    items = square()
    with Gcs(px4.url("gcs")) as gcs, Gcs(px4.url("onboard"), sysid=1, compid=191) as comp:
        gcs.wait_heartbeat()
        comp.heartbeat()
        res = gcs.upload(items)
        assert res.accepted and res.legacy_requests == 0
        assert res.opaque_id == reference_crc(items) != 0
        cur = comp.wait_message("MISSION_CURRENT", 3, pred=lambda m: m.mission_id == res.opaque_id)
        assert cur is not None and cur.total == 4
        cnt, got = download(comp)
        assert cnt.count == 4 and cnt.opaque_id == res.opaque_id
        back = [MissionItem.from_wire(m) for m in got]
        # PX4 reads frame 3 back as 6 (INT form), wraps yaw into [0, 360) and keeps the rest
        assert [b.frame for b in back] == [6, 6, 6, 2]
        assert back[1].param4 == pytest.approx(270.0) and back[1].param2 == pytest.approx(1.5)
        for a, b in zip(items, back):
            assert (a.command, round(a.x * 1e7), round(a.y * 1e7)) == (b.command, round(b.x * 1e7), round(b.y * 1e7))
        # same plan again -> same id; a changed plan -> another id
        assert gcs.upload(items).opaque_id == res.opaque_id
        changed = items[:2] + [MissionItem(2, 3, 16, x=LAT + 2e-4, y=LON, z=10.0), items[3]]
        assert gcs.upload(changed).opaque_id not in (0, res.opaque_id)


def test_px4_refuses_do_item_in_global_frame_and_keeps_old_mission(px4):
    with Gcs(px4.url("gcs")) as gcs:
        gcs.wait_heartbeat()
        ok = gcs.upload(square())
        bad = square()[:2] + [MissionItem(2, 3, 178, param2=3.0)]   # DO_CHANGE_SPEED in GLOBAL_RELATIVE_ALT
        res = gcs.upload(bad)
        assert res.result == 3                                     # MAV_MISSION_UNSUPPORTED
        assert any("IGN MISSION_ITEM: Invalid item" in t for _, _, t in px4.statustexts)
        assert px4.mission.count == 4 and px4.mission.mission_id() == ok.opaque_id
        # the same command in MAV_FRAME_MISSION, as QGC writes it, is fine
        good = square()[:2] + [MissionItem(2, 2, 178, param2=3.0)]
        assert gcs.upload(good).accepted


def test_px4_rejects_terrain_frame_and_rtl_in_global_frame(px4):
    with Gcs(px4.url("gcs")) as gcs:
        gcs.wait_heartbeat()
        assert gcs.upload([MissionItem(0, 10, 16, x=LAT, y=LON, z=5)]).result == 2   # UNSUPPORTED_FRAME
        assert gcs.upload([MissionItem(0, 5, 20, x=LAT, y=LON, z=5)]).result == 3    # RTL needs frame 2


def test_ardupilot_upload_uses_legacy_requests_item0_home_frame6_reads_3(ardupilot):
    items = [MissionItem(0, 0, 16, x=LAT, y=LON, z=488.0)] + [it.with_seq(i + 1) for i, it in enumerate(square(frame=6))]
    with Gcs(ardupilot.url("gcs")) as gcs, Gcs(ardupilot.url("onboard"), sysid=1, compid=191) as comp:
        gcs.wait_heartbeat()
        comp.heartbeat()
        res = gcs.upload(items)
        assert res.accepted and res.legacy_requests == len(items) and res.opaque_id == 0
        cnt, got = download(comp)
        assert cnt.count == 5 and getattr(cnt, "opaque_id", 0) == 0
        back = [MissionItem.from_wire(m) for m in got]
        home = ardupilot.home_global()
        assert back[0].command == 16 and back[0].frame == 0
        assert back[0].x == pytest.approx(home[0], abs=2e-7) and back[0].z == pytest.approx(home[2], abs=1e-3)
        assert [b.frame for b in back[1:]] == [3, 3, 3, 2]


def test_ardupilot_accepts_do_item_in_frame3_and_rejects_bad_latitude(ardupilot):
    with Gcs(ardupilot.url("gcs")) as gcs:
        gcs.wait_heartbeat()
        home = MissionItem(0, 0, 16, x=LAT, y=LON, z=488.0)
        assert gcs.upload([home, MissionItem(1, 3, 178, param2=3.0)]).accepted
        assert gcs.upload([home, MissionItem(1, 3, 16, x=95.0, y=LON, z=10)]).result == 10  # INVALID_PARAM5_X


def test_legacy_download_gets_mission_item_floats(px4):
    with Gcs(px4.url("gcs")) as gcs, Gcs(px4.url("onboard"), sysid=1, compid=191) as comp:
        gcs.wait_heartbeat()
        comp.heartbeat()
        gcs.upload(square())
        _, got = download(comp, use_int=False)
        assert [m.get_type() for m in got] == ["MISSION_ITEM"] * 4
        assert got[1].frame == 3 and got[1].x == pytest.approx(LAT + 1e-4, abs=1e-5)


def test_request_past_end_gets_invalid_sequence(px4):
    with Gcs(px4.url("onboard"), sysid=1, compid=191) as comp:
        comp.heartbeat()
        comp.conn.mav.mission_request_int_send(1, 1, 7, 0)
        ack = comp.wait_message("MISSION_ACK", 2)
        assert ack is not None and ack.type == 13


def test_too_many_items_no_space(px4):
    with Gcs(px4.url("gcs")) as gcs:
        gcs.wait_heartbeat()
        many = [MissionItem(i, 3, 16, x=LAT, y=LON + i * 1e-6, z=10) for i in range(2001)]
        assert gcs.upload(many).result == 4


def test_upload_completes_through_40pct_loss_each_way():
    with SimAutopilot("px4", seed=3) as sim:
        link = sim.link("gcs")
        with Gcs(sim.url("gcs")) as gcs:
            gcs.wait_heartbeat()
            link.set_faults(to_peer=LinkFaults(drop=0.4, seed=1), from_peer=LinkFaults(drop=0.4, seed=2))
            items = [MissionItem(i, 3, 16, x=LAT + i * 1e-5, y=LON, z=10) for i in range(15)]
            res = gcs.upload(items, timeout=40, retry=0.3)
            assert res.accepted and res.requests > len(items)       # losses were really retried
            assert sim.mission.count == 15 and link.from_peer.dropped > 0


def test_stalled_upload_times_out_and_keeps_old_mission(px4):
    with Gcs(px4.url("gcs")) as gcs:
        gcs.wait_heartbeat()
        gcs.upload(square())
        gcs.conn.mav.mission_count_send(1, 1, 3, 0)     # then never answer the requests
        first = gcs.wait_message("MISSION_REQUEST_INT", 2)
        assert first is not None and first.seq == 0
        assert px4.wait_for(lambda s: -1 in s.mission.upload_results, timeout=8)
        assert px4.mission.count == 4
