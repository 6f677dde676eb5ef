"""The autopilot's side of the MAVLink mission protocol, one instance per vehicle, shared by
all its links (an upload on the GCS link is what the companion then downloads on its own).

Upload (GCS -> vehicle): MISSION_COUNT -> we request item 0..n-1 (MISSION_REQUEST_INT on PX4,
the legacy MISSION_REQUEST on ArduPilot), re-requesting every `upload_retry_s` and giving up
after `upload_timeout_s` without progress -> MISSION_ACK (PX4: opaque_id = mission CRC32).
Each item is checked as the real autopilot checks it; the first bad item ends the upload
with the autopilot's MISSION_ACK result and the old mission stays.
Download (companion -> vehicle): MISSION_REQUEST_LIST -> MISSION_COUNT (PX4: opaque_id),
then every MISSION_REQUEST_INT / MISSION_REQUEST answered with MISSION_ITEM_INT / MISSION_ITEM
for as long as the client asks (the downloader owns retries). Items read back the way the
autopilot stores them (PX4: frame 3 -> 6 in INT, parameters re-formatted, yaw wrapped to
[0, 360); ArduPilot: item 0 is home, frames 5/6/11 -> 0/3/10).
Fence (mission_type 1) and rally (2) items are uploaded and downloaded the same way, kept
beside the mission (checked as both autopilots check them: fence/rally commands in a global
frame, a polygon of >= 3 vertices, a circle of radius > 0), stored as sent.
Simplification: ArduPilot writes uploaded items in place as they arrive; here both
personalities swap the whole mission in at the end of a successful upload.

The current item (MISSION_CURRENT.seq), checked against the autopilots' source:
- after an upload, PX4 (mavlink_mission.cpp, handle_mission_item_both) makes current the item
  the upload marked current (QGC, MAVProxy and MAVSDK mark the first); with none marked it
  passes -1 and the navigator (MissionBase::updateMavlinkMission) keeps its old index,
  constrained to the new count - and all this only when the plan's CRC changed (an identical
  upload touches nothing). The navigator takes a new current item while another mode is
  active too (on_inactive reads the mission topic) and AUTO starts there; ArduPilot (MissionItemProtocol_Waypoints::complete) says "Flight plan
  received" and leaves its current command alone unless the new mission is shorter than it;
- MISSION_SET_CURRENT is taken in any mode by both (PX4 handle_mission_set_current publishes
  it to the navigator, "WPM: WP CURR CMD: Not in list" past the end; ArduPilot
  AP_Mission::set_current_cmd works with the mission stopped too) and does not change the
  mode; MAV_CMD_DO_SET_MISSION_CURRENT is answered UNSUPPORTED by PX4 v1.17 (seen on SITL)
  and accepted by ArduPilot (autopilot.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from companion.mission.model import MissionItem
from companion.sim.mission_crc import mission_crc

# MAV_MISSION_RESULT
ACCEPTED, ERROR, UNSUPPORTED_FRAME, UNSUPPORTED, NO_SPACE, INVALID = 0, 1, 2, 3, 4, 5
INVALID_PARAM1, INVALID_PARAM5_X, INVALID_PARAM6_Y, INVALID_SEQUENCE = 6, 10, 11, 13

# commands PX4 accepts with a global frame (parse_mavlink_mission_item, global branch)
PX4_GLOBAL_CMDS = {16, 17, 19, 21, 22, 31, 80, 201, 195, 84, 85, 4501, 5000, 5001, 5002, 5003, 5004}
# commands PX4 accepts in MAV_FRAME_MISSION (2)
PX4_MISSION_FRAME_CMDS = {177, 80, 201, 42600, 211, 178, 179, 189, 2003, 203, 204, 205, 1000, 532, 1001,
                          2000, 2001, 2500, 2501, 200, 206, 260, 214, 530, 531, 3000, 93, 20, 196, 197,
                          112, 114, 187}
# ArduCopter mission commands (AP_Mission::mavlink_int_to_mission_cmd, copter subset)
AP_CMDS = {16, 17, 18, 19, 20, 21, 22, 30, 31, 82, 83, 92, 93, 94, 112, 113, 114, 115, 177, 178, 179, 181,
           183, 184, 189, 195, 196, 197, 200, 201, 202, 203, 205, 206, 207, 208, 209, 210, 211, 212, 213,
           214, 215, 216, 217, 218, 219, 220, 221, 222, 223, 2000, 2001, 2500, 2501, 3000, 42600, 42701, 42702}
AP_LOCATION_CMDS = {16, 17, 18, 19, 21, 22, 30, 31, 82, 94, 195, 201}
FENCE_CMDS = {5000, 5001, 5002, 5003, 5004}   # MISSION_TYPE_FENCE items
RALLY_CMDS = {5100}                           # MISSION_TYPE_RALLY items


def _deg_wrap360(v: float) -> float:
    if not math.isfinite(v):
        return v
    w = math.fmod(v, 360.0)
    return w + 360.0 if w < 0 else w


@dataclass
class _Upload:
    link: object
    partner: tuple[int, int]
    mission_type: int
    count: int
    use_int: bool
    expected: int = 0
    received: list = field(default_factory=list)      # (msg, is_int)
    last_request: float = -math.inf
    last_progress: float = 0.0


class MissionServer:
    def __init__(self, ap) -> None:
        self.ap = ap                         # SimAutopilot: personality, send helpers, home, clock
        self.p = ap.personality
        self.items: list[MissionItem] = []   # as uploaded (ArduPilot: incl. item 0)
        self.crc = 0
        self.current_seq = 0
        self.other_types: dict[int, list[MissionItem]] = {1: [], 2: []}   # fence, rally
        self._upload: _Upload | None = None
        self._last_done: tuple[object, tuple[int, int], int, int, int] | None = None  # link, partner, last seq, result, id
        self.uploads_completed = 0
        self.upload_results: list[int] = []  # MISSION_ACK result of every finished upload attempt
        self.set_current_log: list[tuple[float, int]] = []   # (sim time, item) of every set-current taken

    # --- what the vehicle reports -------------------------------------------------------
    @property
    def count(self) -> int:
        """Items a downloader gets (ArduPilot: always at least item 0, home)."""
        if self.p.home_is_item0:
            return max(1, len(self.items))
        return len(self.items)

    def mission_id(self) -> int:
        return self.crc if self.p.mission_ids else 0

    def readback(self, seq: int, *, as_int: bool) -> MissionItem:
        if self.p.home_is_item0 and seq == 0:
            lat, lon, alt = self.ap.home_global()
            return MissionItem(seq=0, frame=0, command=16, x=lat, y=lon, z=alt, current=0, autocontinue=1)
        it = self.items[seq]
        if self.p.name == "px4":
            it = self._px4_format(it, as_int)
        else:
            it = replace(it, frame={5: 0, 6: 3, 11: 10}.get(it.frame, it.frame))
        return replace(it, seq=seq, current=1 if seq == self.current_seq else 0)

    @staticmethod
    def _px4_format(it: MissionItem, as_int: bool) -> MissionItem:
        if it.frame == 2:
            return it
        rel = it.frame in (3, 6)
        frame = (6 if rel else 5) if as_int else (3 if rel else 0)
        p = [0.0, 0.0, 0.0, 0.0]
        c = it.command
        if c == 16:
            p = [it.param1, it.param2, 0.0, _deg_wrap360(it.param4)]
        elif c == 17:
            p = [0.0, 0.0, it.param3, _deg_wrap360(it.param4)]
        elif c == 19:
            p = [it.param1, float(it.param2 > 0), it.param3, float(it.param4 > 0)]
        elif c == 21:
            p = [0.0, it.param2, 0.0, _deg_wrap360(it.param4)]
        elif c in (22, 84, 85):
            p = [0.0, 0.0, 0.0, _deg_wrap360(it.param4)]
        elif c == 31:
            p = [float(it.param1 > 0), it.param2, 0.0, float(it.param4 > 0)]
        else:
            p = [it.param1, it.param2, it.param3, it.param4]
        return replace(it, frame=frame, param1=p[0], param2=p[1], param3=p[2], param4=p[3])

    # --- item checks as the autopilots do them ---------------------------------------------
    def check_item(self, m, is_int: bool, mission_type: int = 0) -> tuple[int, str | None]:
        frame, cmd = int(m.frame), int(m.command)
        if mission_type != 0:
            return self._check_fence_rally(m, is_int, mission_type)
        if self.p.name == "px4":
            glob = frame in (0, 3) or (is_int and frame in (5, 6))
            if glob:
                if cmd not in PX4_GLOBAL_CMDS:
                    return UNSUPPORTED, "IGN MISSION_ITEM: Invalid item"
                if cmd in (80, 201) and not (math.isfinite(m.param1) and int(m.param1) in (0, 3)):
                    return INVALID_PARAM1, "IGN MISSION_ITEM: Invalid item"
                return ACCEPTED, None
            if frame == 2:
                if cmd not in PX4_MISSION_FRAME_CMDS:
                    return UNSUPPORTED, "IGN MISSION_ITEM: Invalid item"
                return ACCEPTED, None
            return UNSUPPORTED_FRAME, "IGN MISSION_ITEM: Invalid item"
        # ArduPilot
        if frame not in (0, 2, 3, 5, 6, 10, 11):
            return UNSUPPORTED_FRAME, None
        if cmd not in AP_CMDS:
            return UNSUPPORTED, None
        if cmd in AP_LOCATION_CMDS and frame != 2:
            lat = m.x / 1e7 if is_int else m.x
            lon = m.y / 1e7 if is_int else m.y
            if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
                return INVALID_PARAM5_X, None
            if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
                return INVALID_PARAM6_Y, None
        return ACCEPTED, None

    @staticmethod
    def _check_fence_rally(m, is_int: bool, mission_type: int) -> tuple[int, str | None]:
        """Fence (1): return point, polygon vertices (param1 >= 3 vertices), circles (param1 > 0);
        rally (2): rally points; both in a global frame with a valid lat/lon (PX4 and ArduPilot alike)."""
        frame, cmd = int(m.frame), int(m.command)
        allowed = FENCE_CMDS if mission_type == 1 else RALLY_CMDS
        if cmd not in allowed:
            return UNSUPPORTED, "IGN MISSION_ITEM: Invalid item"
        if frame not in (0, 3, 5, 6):
            return UNSUPPORTED_FRAME, "IGN MISSION_ITEM: Invalid item"
        lat, lon = (m.x / 1e7, m.y / 1e7) if is_int else (m.x, m.y)
        if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
            return INVALID_PARAM5_X, None
        if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
            return INVALID_PARAM6_Y, None
        if cmd in (5001, 5002) and not (math.isfinite(m.param1) and m.param1 >= 3):
            return INVALID_PARAM1, None
        if cmd in (5003, 5004) and not (math.isfinite(m.param1) and m.param1 > 0):
            return INVALID_PARAM1, None
        return ACCEPTED, None

    # --- message handlers (called by the autopilot thread) -------------------------------
    def handle(self, link, m) -> None:
        t = m.get_type()
        fn = getattr(self, "_on_" + t.lower(), None)
        if fn is not None:
            fn(link, m)

    def _for_us(self, m) -> bool:
        return int(m.target_system) in (0, self.ap.sysid) and int(m.target_component) in (0, 1, 190)

    def _on_mission_count(self, link, m) -> None:
        if not self._for_us(m):
            return
        partner = (m.get_srcSystem(), m.get_srcComponent())
        mtype = int(getattr(m, "mission_type", 0) or 0)
        now = self.ap.now
        up = self._upload
        if up is not None:
            if up.link is link and up.partner == partner:
                if up.expected == 0 or up.count != int(m.count):
                    self._upload = None          # the GCS restarted: start over
                else:
                    self._request(up, now)       # a repeated COUNT: ask again for what we need
                    return
            else:
                self.ap.send_to(link, self._ack(partner, ERROR, mtype))   # busy with another partner
                return
        count = int(m.count)
        if count > self.p.max_items:
            self.ap.statustext("Mission rejected: too many items", severity=2)
            self._finish(link, partner, mtype, NO_SPACE, last_seq=-1)
            return
        if count == 0:
            self._commit(mtype, [], [])
            self._finish(link, partner, mtype, ACCEPTED, last_seq=-1)
            return
        self._upload = _Upload(link=link, partner=partner, mission_type=mtype, count=count,
                               use_int=self.p.upload_request_int, last_progress=now)
        self._request(self._upload, now)

    def _on_mission_item_int(self, link, m) -> None:
        self._on_item(link, m, True)

    def _on_mission_item(self, link, m) -> None:
        self._on_item(link, m, False)

    def _on_item(self, link, m, is_int: bool) -> None:
        if not self._for_us(m):
            return
        partner = (m.get_srcSystem(), m.get_srcComponent())
        up = self._upload
        seq = int(m.seq)
        if up is None or up.link is not link or up.partner != partner:
            done = self._last_done
            if done and done[0] is link and done[1] == partner and seq == done[2]:
                # our final MISSION_ACK was lost and the GCS re-sent the last item
                self.ap.send_to(link, self._ack(partner, done[3], int(getattr(m, "mission_type", 0) or 0),
                                                done[4]))
            return
        if seq != up.expected:
            self._request(up, self.ap.now)       # duplicate or out of order: ask for what we need
            return
        result, text = self.check_item(m, is_int, up.mission_type)
        if result != ACCEPTED:
            if text:
                self.ap.statustext(text, severity=2)
            self._upload = None
            self._finish(link, partner, up.mission_type, result, last_seq=-1)
            return
        up.received.append((m, is_int))
        up.expected += 1
        up.last_progress = self.ap.now
        if up.expected < up.count:
            self._request(up, self.ap.now)
            return
        items = [MissionItem.from_wire(msg, is_int=ii) for msg, ii in up.received]
        self._upload = None
        self._commit(up.mission_type, items, up.received)
        self._finish(link, partner, up.mission_type, ACCEPTED, last_seq=seq)

    def _commit(self, mtype: int, items: list[MissionItem], received: list) -> None:
        if mtype != 0:
            self.other_types[mtype] = items
            return
        crc = mission_crc(received) if items else 0
        changed = crc != self.crc or len(items) != len(self.items)
        self.items = items
        self.crc = crc
        if self.p.home_is_item0:
            if self.current_seq >= self.count:     # ArduPilot: kept unless the new mission is shorter
                self.current_seq = min(1, self.count - 1)
        elif changed:                              # PX4: the item marked current, else the old index (kept in range)
            self.current_seq = next((i for i, it in enumerate(items) if it.current),
                                    min(max(self.current_seq, 0), max(len(items) - 1, 0)))
        self.uploads_completed += 1
        if self.p.home_is_item0 and items:
            self.ap.statustext("Flight plan received", severity=6)
        self.ap.on_mission_changed()

    def _finish(self, link, partner, mtype: int, result: int, *, last_seq: int) -> None:
        oid = self.mission_id() if (result == ACCEPTED and mtype == 0) else 0
        self.upload_results.append(result)
        self._last_done = (link, partner, last_seq, result, oid)
        self.ap.send_to(link, self._ack(partner, result, mtype, oid))

    def _ack(self, partner, result: int, mtype: int, opaque_id: int = 0):
        return self.ap.msg("mission_ack", partner[0], partner[1], result, mtype, opaque_id=opaque_id)

    def _request(self, up: _Upload, now: float) -> None:
        up.last_request = now
        name = "mission_request_int" if up.use_int else "mission_request"
        self.ap.send_to(up.link, self.ap.msg(name, up.partner[0], up.partner[1], up.expected, up.mission_type))

    def _on_mission_request_list(self, link, m) -> None:
        if not self._for_us(m):
            return
        mtype = int(getattr(m, "mission_type", 0) or 0)
        n = self.count if mtype == 0 else len(self.other_types.get(mtype, []))
        oid = self.mission_id() if mtype == 0 else 0
        self.ap.send_to(link, self.ap.msg("mission_count", m.get_srcSystem(), m.get_srcComponent(), n, mtype,
                                          opaque_id=oid))

    def _on_mission_request_int(self, link, m) -> None:
        self._send_item(link, m, True)

    def _on_mission_request(self, link, m) -> None:
        self._send_item(link, m, False)

    def _send_item(self, link, m, as_int: bool) -> None:
        if not self._for_us(m):
            return
        mtype = int(getattr(m, "mission_type", 0) or 0)
        seq = int(m.seq)
        src = (m.get_srcSystem(), m.get_srcComponent())
        n = self.count if mtype == 0 else len(self.other_types.get(mtype, []))
        if seq >= n:
            self.ap.send_to(link, self._ack(src, INVALID_SEQUENCE, mtype))
            return
        it = self.readback(seq, as_int=as_int) if mtype == 0 else self.other_types[mtype][seq]
        if as_int:
            x, y = it.wire_xy()
            msg = self.ap.msg("mission_item_int", src[0], src[1], seq, it.frame, it.command, it.current,
                              it.autocontinue, it.param1, it.param2, it.param3, it.param4, x, y, it.z, mtype)
        else:
            msg = self.ap.msg("mission_item", src[0], src[1], seq, it.frame, it.command, it.current,
                              it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, mtype)
        self.ap.send_to(link, msg)

    def _on_mission_clear_all(self, link, m) -> None:
        if not self._for_us(m):
            return
        mtype = int(getattr(m, "mission_type", 0) or 0)
        self._commit(mtype, [], [])
        self.ap.send_to(link, self._ack((m.get_srcSystem(), m.get_srcComponent()), ACCEPTED, mtype))

    def _on_mission_set_current(self, link, m) -> None:
        if not self._for_us(m):
            return
        if self._upload is not None and self.p.name == "px4":
            self.ap.statustext("WPM: IGN WP CURR CMD: Busy", severity=2)
        elif self.set_current(int(m.seq)):
            self.ap.send_to(link, self.ap.make_message(42))
        elif self.p.name == "px4":
            self.ap.statustext("WPM: WP CURR CMD: Not in list", severity=2)

    def set_current(self, seq: int) -> bool:
        """Make item `seq` current (any mode; the mode is not changed). False when out of range."""
        if not 0 <= seq < self.count or (self.p.home_is_item0 and seq == 0):
            return False
        self.current_seq = seq
        self.set_current_log.append((self.ap.now, seq))
        self.ap.on_current_changed()
        return True

    def tick(self, now: float) -> None:
        up = self._upload
        if up is None:
            return
        if now - up.last_progress > self.p.upload_timeout_s:
            self._upload = None
            self.ap.statustext("Operation timeout", severity=2)   # PX4: "WPM: ..." timeout; old mission stays
            self.upload_results.append(-1)
            return
        if now - up.last_request > self.p.upload_retry_s:
            self._request(up, now)
