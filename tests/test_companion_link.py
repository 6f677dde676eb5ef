"""Link, mission download, tlog and signing against a tiny scripted autopilot (pymavlink peer).

`Peer` is also imported by the other companion tests.
"""
import random
import struct
import subprocess
import sys
import threading
import time

import pytest

from companion.mavlink import dialect
from companion.mavlink.dialect import mavlink
from companion.mavlink.link import Link, LinkError, parse_url
from companion.mavlink.mission_transfer import (
    DownloadConfig,
    DownloadError,
    download_mission,
)
from companion.mavlink.signing import SigningKeyError, load_key
from companion.mission.model import MissionItem


def make_items(n, lat0=47.3977, lon0=8.5456):
    return [MissionItem(i, 3, 16, x=lat0 + i * 1e-4, y=lon0 + i * 2e-4, z=10.0 + i) for i in range(n)]


class Peer:
    """A scripted autopilot: heartbeats, a mission server with seeded faults, whatever else a test adds."""

    def __init__(self, items=(), *, sysid=7, autopilot=mavlink.MAV_AUTOPILOT_PX4, opaque_id=0, drop=0.0,
                 dup=0.0, wrong_first=False, answer_items=True, key=None, seed=1, legacy=False):
        self.conn = dialect.connect("udpin:127.0.0.1:0", source_system=sysid, source_component=1)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.port = self.conn.port.getsockname()[1]
        self.url = f"udpout:127.0.0.1:{self.port}"
        self.items, self.opaque_id = list(items), opaque_id
        self.autopilot, self.drop, self.dup, self.wrong_first = autopilot, drop, dup, wrong_first
        self.answer_items, self.legacy = answer_items, legacy
        self.rng = random.Random(seed)
        self.received = []
        self.client = (255, 190)
        self.extra = None  # fn(peer, msg) for more behaviour
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def send(self, msg, lossy=True):
        if lossy and self.rng.random() < self.drop:
            return
        with self.lock:
            self.conn.mav.send(msg)

    def _run(self):
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.conn.clients and now >= next_hb:  # udpin: answer once a client has spoken
                self.send(self.conn.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, self.autopilot, 0, 0, 4),
                          lossy=False)
                next_hb = now + 0.2
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(0.01)
                continue
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append((time.monotonic(), m))
            if self.rng.random() < self.drop:
                continue  # lost on the way in
            self._handle(m)

    def _item(self, seq):
        it = self.items[seq]
        x, y = it.wire_xy()
        ts, tc = self.client
        if self.legacy:
            return self.conn.mav.mission_item_encode(ts, tc, seq, it.frame, it.command, 0, 1, it.param1,
                                                     it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)
        return self.conn.mav.mission_item_int_encode(ts, tc, seq, it.frame, it.command, 0, 1, it.param1,
                                                     it.param2, it.param3, it.param4, x, y, it.z, 0)

    def _handle(self, m):
        t = m.get_type()
        self.client = (m.get_srcSystem(), m.get_srcComponent())  # answer whoever asked, as autopilots do
        if t == "MISSION_REQUEST_LIST":
            self.send(self.conn.mav.mission_count_encode(*self.client, len(self.items), 0, self.opaque_id))
        elif t == "MISSION_REQUEST_INT" and self.answer_items and m.seq < len(self.items):
            if self.wrong_first and m.seq + 1 < len(self.items):
                self.send(self._item(m.seq + 1))  # out of order: the next one first
            if m.seq > 0 and self.wrong_first:
                self.send(self._item(m.seq - 1))  # and a stale duplicate
            self.send(self._item(m.seq))
            if self.rng.random() < self.dup:
                self.send(self._item(m.seq))
        if self.extra is not None:
            self.extra(self, m)

    def of_type(self, name):
        return [m for _, m in self.received if m.get_type() == name]

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.conn.close()


@pytest.fixture
def peer_factory():
    made = []

    def make(*a, **kw):
        p = Peer(*a, **kw)
        made.append(p)
        return p
    yield make
    for p in made:
        p.close()


def open_link(peer, **kw):
    link = Link(peer.url, **kw).open()
    link.wait_vehicle(5.0)
    return link


# --- connection strings -----------------------------------------------------------------------

@pytest.mark.parametrize("url,device,kw", [
    ("udpin:0.0.0.0:14540", "udpin:0.0.0.0:14540", {}),
    ("udp:0.0.0.0:14550", "udpin:0.0.0.0:14550", {}),
    ("udpout:10.0.0.2:14557", "udpout:10.0.0.2:14557", {}),
    ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760", {}),
    ("/dev/ttyACM0,921600", "/dev/ttyACM0", {"baud": 921600}),
    ("/dev/ttyUSB0", "/dev/ttyUSB0", {"baud": 57600}),
])
def test_connection_strings_people_use_are_accepted(url, device, kw):
    assert parse_url(url) == (device, kw)


@pytest.mark.parametrize("url", ["", "foo:bar", "udpin:0.0.0.0", "tcp:host:99999", "udpout:1.2.3.4:0", "http://x"])
def test_bad_connection_strings_get_one_clear_sentence(url):
    with pytest.raises(LinkError, match="connection string|port"):
        parse_url(url)


def test_silent_autopilot_is_reported_after_the_timeout():
    link = Link("udpin:127.0.0.1:0").open()
    try:
        t = time.monotonic()
        with pytest.raises(LinkError, match="no heartbeat"):
            link.wait_vehicle(0.5)
        assert time.monotonic() - t < 2.0
    finally:
        link.close()


# --- identity and heartbeat -------------------------------------------------------------------

def test_heartbeat_identity_uses_the_vehicle_sysid_and_component_191(peer_factory):
    peer = peer_factory(sysid=7)
    link = open_link(peer)
    try:
        assert link.state.sysid == 7 and link.state.autopilot == "px4"
        time.sleep(2.3)
        hbs = [m for m in peer.of_type("HEARTBEAT") if m.get_srcSystem() == 7]
        assert hbs, "no heartbeat with the vehicle's system id"
        assert all(m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER and m.autopilot == mavlink.MAV_AUTOPILOT_INVALID
                   and m.get_srcComponent() == 191 for m in hbs)
        times = [t for t, m in peer.received if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 7]
        gaps = [b - a for a, b in zip(times, times[1:])]
        assert gaps and all(0.8 < g < 1.2 for g in gaps), gaps  # 1 Hz
    finally:
        link.close()


def test_tlog_records_both_directions_and_pymavlink_reads_it(peer_factory, tmp_path):
    peer = peer_factory(make_items(3))
    path = tmp_path / "flight.tlog"
    link = open_link(peer, tlog_path=path)
    try:
        download_mission(link)
    finally:
        link.close()
    code = ("import sys,json; from pymavlink import mavutil; m=mavutil.mavlink_connection(sys.argv[1]); out=[]\n"
            "while True:\n x=m.recv_match()\n if x is None: break\n out.append([x.get_type(), x.get_srcSystem(), x.get_srcComponent()])\n"
            "print(json.dumps(out))")
    res = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=60)
    import json
    got = json.loads(res.stdout)
    sent = {t for t, s, c in got if c == 191}
    recv = {t for t, s, c in got if c == 1}
    assert {"HEARTBEAT", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_ACK"} <= sent
    assert {"HEARTBEAT", "MISSION_COUNT", "MISSION_ITEM_INT"} <= recv
    raw = path.read_bytes()
    usec = struct.unpack(">Q", raw[:8])[0]
    assert abs(usec / 1e6 - time.time()) < 120  # big-endian wall-clock microseconds


# --- mission download -------------------------------------------------------------------------

def test_download_returns_the_items_and_the_plan_id(peer_factory):
    items = make_items(12)
    peer = peer_factory(items, opaque_id=0xABCDEF01)
    link = open_link(peer)
    try:
        m = download_mission(link)
    finally:
        link.close()
    assert m.mission_id == 0xABCDEF01
    assert m.same_items(items)
    acks = peer.of_type("MISSION_ACK")
    assert acks and acks[-1].type == mavlink.MAV_MISSION_ACCEPTED


def test_download_survives_loss_duplicates_and_out_of_order_answers(peer_factory):
    items = make_items(15)
    peer = peer_factory(items, drop=0.3, dup=0.3, wrong_first=True, seed=3)
    link = open_link(peer)
    try:
        m = download_mission(link, DownloadConfig(retries=15))
    finally:
        link.close()
    assert m.same_items(items)
    seqs = [m.seq for m in peer.of_type("MISSION_REQUEST_INT")]
    assert len(set(seqs)) < len(seqs)  # some requests were lost and really had to be repeated


def test_download_accepts_legacy_mission_item_answers(peer_factory):
    items = make_items(4)
    peer = peer_factory(items, legacy=True)
    link = open_link(peer)
    try:
        m = download_mission(link)
    finally:
        link.close()
    assert [round(i.x, 5) for i in m.items] == [round(i.x, 5) for i in items]


def test_download_gives_up_in_bounded_time_and_says_which_item(peer_factory):
    peer = peer_factory(make_items(5), answer_items=False)
    link = open_link(peer)
    cfg = DownloadConfig(item_timeout=0.05, retries=3, attempts=2)
    try:
        t = time.monotonic()
        with pytest.raises(DownloadError, match="item 0 of 5 never arrived"):
            download_mission(link, cfg)
        assert time.monotonic() - t < 3.0
        time.sleep(0.1)
    finally:
        link.close()
    assert peer.of_type("MISSION_ACK")[-1].type == mavlink.MAV_MISSION_ERROR


def test_absurd_count_is_refused(peer_factory):
    peer = peer_factory(make_items(2))
    peer.items = peer.items * 6000  # 12000 items
    link = open_link(peer)
    try:
        with pytest.raises(DownloadError, match="more than"):
            download_mission(link)
    finally:
        link.close()


# --- signing ----------------------------------------------------------------------------------

def test_signing_key_file_forms(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "k.bin").write_bytes(raw)
    (tmp_path / "k.hex").write_text(raw.hex() + "\n")
    (tmp_path / "bad").write_text("short")
    assert load_key(tmp_path / "k.bin") == raw == load_key(tmp_path / "k.hex")
    with pytest.raises(SigningKeyError, match="32 raw bytes"):
        load_key(tmp_path / "bad")
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key(tmp_path / "missing")


def test_signed_link_signs_and_refuses_unsigned_frames(peer_factory):
    key = bytes(range(32))
    signed_peer = peer_factory(make_items(2), key=key)
    link = open_link(signed_peer, signing_key=key)
    try:
        assert download_mission(link).same_items(make_items(2))
    finally:
        link.close()
    assert all(m.get_signed() for m in signed_peer.of_type("MISSION_REQUEST_LIST"))
    unsigned_peer = peer_factory(make_items(2))
    link = Link(unsigned_peer.url, signing_key=key).open()
    try:
        with pytest.raises(LinkError):
            link.wait_vehicle(1.0)  # its unsigned heartbeats are dropped
        assert link.bad_frames > 0
    finally:
        link.close()
