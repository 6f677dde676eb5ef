"""Reading flight logs: MAVLink telemetry logs (.tlog) and, where feasible, PX4 ULog (.ulg).

A .tlog is what a ground station (or our companion, companion/tlog.py) recorded: each
record is an 8-byte big-endian microsecond stamp and one raw MAVLink 1 or 2 frame, both
directions of the link interleaved. From it we rebuild

- the mission, from the mission-protocol traffic (MISSION_COUNT, MISSION_ITEM(_INT),
  MISSION_ACK; uploads and downloads alike), folding re-sent items and retried COUNTs;
- the flown path: LOCAL_POSITION_NED, else GLOBAL_POSITION_INT (both kept when present);
- flight modes from the vehicle's HEARTBEATs (pymavlink's mode tables);
- the setpoints a companion streamed (SET_POSITION_TARGET_LOCAL_NED) and what the vehicle
  reported it took (POSITION_TARGET_LOCAL_NED).

Times are the log records' stamps (seconds since the epoch), the only clock that every
message shares. A damaged log is read as far as it goes: bad frames are skipped, a torn
last record is dropped, and `FlightLog.warnings` says what was lost.

The log is read with pymavlink's own tlog reader (mavutil.mavlogfile) and our dialect
(common.xml plus the plan-id fields, companion.mavlink.dialect), which parses MAVLink 1 frames too.
We construct mavlogfile directly rather than through mavlink_connection(path): that helper
guesses from the name (a path containing ':' becomes a UDP socket, one containing '/bin/'
is executed).
"""
from __future__ import annotations

import math
import os
from collections import Counter

import numpy as np

from companion.logs.flightlog import (
    MAV_MISSION_TYPE_MISSION,
    FlightLog,
    LogError,
    LoggedCommand,
    MissionTransfer,
    ModeChange,
    Photo,
    Track,
)
from companion.mission.files import is_home_item
from companion.mission.model import Mission, MissionItem

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
# HEARTBEAT types that are not a vehicle: GCS, onboard controller, gimbal, ADSB, camera, ...
_NOT_VEHICLE_TYPES = {6, 18, 26, 27, 30, 31}
# a record stamped this much earlier (later) than the one before starts a new recording
SEGMENT_GAP_BACK_S = 2.0
SEGMENT_GAP_FORWARD_S = 6 * 3600.0
MAX_RECORD_BYTES = 8 + 280  # stamp + the longest MAVLink 2 frame (signed)


def read_tlog(path: str | os.PathLike, *, segment: int | None = None) -> FlightLog:
    """Read a .tlog. Files that hold several recordings one after another (the clock jumps
    back) are split into segments; `segment` picks one (0-based), by default the one with the
    last complete mission transfer, else the longest. `FlightLog.segments` lists them all."""
    from pymavlink import mavutil

    from companion.mavlink.dialect import mavlink as dialect

    path = str(path)
    size = os.path.getsize(path)
    conn = mavutil.mavlogfile(path, robust_parsing=True)
    # our dialect: common + the plan-id fields; it parses MAVLink 1 and 2 frames alike
    conn.mav = dialect.MAVLink(conn, srcSystem=255, srcComponent=0, use_native=False)
    conn.mav.robust_parsing = True
    conn.first_byte = False  # stop mavutil from swapping in its global dialect
    segments: list[list] = [[]]
    bad = unknown = 0
    last_end = 0
    last_t = None
    stalls = 0
    try:
        while True:
            pos = conn.f.tell()
            msg = conn.recv_msg()
            if msg is None:
                if conn.f.tell() >= size or conn.f.tell() == pos:
                    stalls += 1
                    if stalls > 2:
                        break
                continue
            stalls = 0
            if msg.get_type() == "BAD_DATA":
                bad += 1
                continue
            if msg.get_type() == f"UNKNOWN_{CAMERA_FEEDBACK_ID}":
                feedback = _camera_feedback(msg)
                if feedback is not None:
                    segments[-1].append((float(getattr(msg, "_timestamp", last_t or 0.0)), feedback))
                    continue
            if msg.get_type().startswith("UNKNOWN_"):
                unknown += 1  # an id outside our dialect carries no CRC we can check: not evidence of a log
                if segments[-1]:
                    last_end = conn.f.tell()  # between real messages it is a whole frame (ArduPilot's own)
                continue
            last_end = conn.f.tell()
            t = float(msg._timestamp)
            if last_t is not None and (t < last_t - SEGMENT_GAP_BACK_S or t > last_t + SEGMENT_GAP_FORWARD_S):
                segments.append([])  # another recording starts here
            segments[-1].append((t, msg))
            last_t = t
    finally:
        conn.close()
    segments = [s for s in segments if s]
    if not segments:
        raise LogError(f"{path} contains no readable MAVLink messages; check that it is a .tlog "
                       "(8-byte timestamp + MAVLink frame records), not a DataFlash .bin or another file.")
    logs = []
    for seg in segments:
        builder = _TlogBuilder(path)
        for t, msg in seg:
            builder.add(msg, t)
        logs.append(builder.finish())
    if segment is None:
        with_mission = [i for i, lg in enumerate(logs) if lg.mission is not None]
        segment = with_mission[-1] if with_mission else max(range(len(logs)), key=lambda i: logs[i].duration)
    if not 0 <= segment < len(logs):
        raise LogError(f"{path} has {len(logs)} recording segment(s), there is no segment {segment}; "
                       f"pick one of 0..{len(logs) - 1}.")
    log = logs[segment]
    log.segments = [(lg.start_time, lg.end_time, sum(lg.message_counts.values())) for lg in logs]
    log.segment = segment
    if len(logs) > 1:
        log.warnings.insert(0, f"the file holds {len(logs)} recordings one after another (the clock jumps); "
                               f"segment {segment} ({log.duration:.0f} s) is used, pick another with segment=.")
    if bad:
        log.warnings.append(f"{bad} corrupt or unknown-CRC frame(s) were skipped.")
    tail = size - last_end
    if 0 < tail <= MAX_RECORD_BYTES:
        log.warnings.append(f"the log ends inside a record: the last {tail} bytes are a torn frame "
                            "and were dropped (the file was truncated).")
    elif tail > MAX_RECORD_BYTES:
        log.warnings.append(f"the last {tail} bytes of the file could not be read as MAVLink and were skipped "
                            "(corrupt or not part of the log).")
    log.unknown_messages = unknown  # e.g. ArduPilot's own messages (AHRS, HWSTATUS): expected, not damage
    return log


class _Feedback:
    """CAMERA_FEEDBACK decoded from an unknown frame: just what the builder reads."""

    def __init__(self, frame: bytes, fields: dict):
        self._frame = frame
        self.__dict__.update(fields)

    def get_type(self) -> str:
        return "CAMERA_FEEDBACK"

    def get_msgbuf(self) -> bytes:
        return self._frame

    def get_srcSystem(self) -> int:
        return self._frame[5] if self._frame[0] == 0xFD else self._frame[3]

    def get_srcComponent(self) -> int:
        return self._frame[6] if self._frame[0] == 0xFD else self._frame[4]


def _camera_feedback(msg) -> _Feedback | None:
    """ArduPilot's CAMERA_FEEDBACK from the raw frame (MAVLink 2 trims trailing zero bytes); the CRC
    cannot be checked without the message's CRC extra in the dialect, so the frame length is."""
    from companion.sim.camera import FEEDBACK_FIELDS, FEEDBACK_STRUCT
    frame = bytes(msg.data)
    if not frame:
        return None
    if frame[0] == 0xFD:
        header, trailer = 10, 2 + (13 if frame[2] & 0x01 else 0)
    else:
        header, trailer = 6, 2
    payload = frame[header:len(frame) - trailer]
    if len(payload) != frame[1] or len(payload) > FEEDBACK_STRUCT.size:
        return None
    values = FEEDBACK_STRUCT.unpack(payload.ljust(FEEDBACK_STRUCT.size, b"\0"))
    return _Feedback(frame, {n: v for (_, n), v in zip(FEEDBACK_FIELDS, values)})


# ------------------------------------------------------------------ tlog assembly

_TRACKED = {"HEARTBEAT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN",
            "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_CLEAR_ALL",
            "SET_POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_LOCAL_NED", "STATUSTEXT", "PARAM_VALUE",
            "COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK", "ATTITUDE", "CAMERA_TRIGGER", "CAMERA_IMAGE_CAPTURED",
            "CAMERA_FEEDBACK"}
CAMERA_FEEDBACK_ID = 180  # ardupilotmega, outside our dialect: decoded by hand (companion.sim.camera's layout)
_SETPOINT_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate", "type_mask",
                    "coordinate_frame")


class _TlogBuilder:
    def __init__(self, path: str):
        self.path = path
        self.good = 0
        self.t_first = math.nan
        self.t_last = math.nan
        self.out_of_order = 0
        self.counts: Counter = Counter()
        self.versions: Counter = Counter()
        self.heartbeats: list = []           # (t, sys, comp, msg)
        self.rows: dict[str, list] = {k: [] for k in ("local", "global", "setpoint", "target")}
        self.sources: dict[str, Counter] = {k: Counter() for k in self.rows}
        self.home = None
        self.origin = None
        self.transfers: list[MissionTransfer] = []
        self.statustext: list = []
        self.lone_items: list = []           # (t, src, MissionItem) outside any transfer
        self.params: list = []               # (src, name, value) from PARAM_VALUE
        self.commands: list = []             # LoggedCommand, acks filled in as they come
        self.rows["attitude"] = []
        self.sources["attitude"] = Counter()
        self.photos: list = []               # (t, src, Photo)

    def add(self, msg, t: float) -> None:
        self.good += 1
        mtype = msg.get_type()
        self.counts[mtype] += 1
        buf = msg.get_msgbuf()
        if buf:
            self.versions[2 if buf[0] == 0xFD else 1] += 1
        if math.isnan(self.t_first):
            self.t_first = t
        if not math.isnan(self.t_last) and t < self.t_last - 1.0:
            self.out_of_order += 1
        self.t_last = max(t, self.t_last) if not math.isnan(self.t_last) else t
        if mtype not in _TRACKED:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT":
            self.heartbeats.append((t, src, msg))
        elif mtype == "LOCAL_POSITION_NED":
            self.rows["local"].append((t, src, (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)))
        elif mtype == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:
                return  # no fix yet
            self.rows["global"].append((t, src, (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                                                 msg.relative_alt * 1e-3, msg.vx * 1e-2, msg.vy * 1e-2,
                                                 msg.vz * 1e-2)))
        elif mtype == "HOME_POSITION":
            self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self.rows["setpoint"].append((t, src, tuple(float(getattr(msg, f)) for f in _SETPOINT_FIELDS)))
        elif mtype == "POSITION_TARGET_LOCAL_NED":
            self.rows["target"].append((t, src, tuple(float(getattr(msg, f)) for f in _SETPOINT_FIELDS)))
        elif mtype == "ATTITUDE":
            self.rows["attitude"].append((t, src, (float(msg.yaw), float(msg.yawspeed))))
        elif mtype == "CAMERA_TRIGGER":
            self.photos.append((t, src, Photo(t, mtype, int(msg.seq))))
        elif mtype == "CAMERA_IMAGE_CAPTURED":
            self.photos.append((t, src, Photo(t, mtype, int(msg.image_index),
                                              (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3))))
        elif mtype == "CAMERA_FEEDBACK":
            self.photos.append((t, src, Photo(t, mtype, int(msg.img_idx), (msg.lat * 1e-7, msg.lng * 1e-7,
                                                                           float(msg.alt_msl)))))
        elif mtype == "STATUSTEXT":
            self.statustext.append((t, int(msg.severity), str(msg.text)))
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            p = (msg.param1, msg.param2, msg.param3, msg.param4) + (
                (msg.param5, msg.param6, msg.param7) if mtype == "COMMAND_LONG" else (msg.x, msg.y, msg.z))
            self.commands.append(LoggedCommand(t, src, (int(msg.target_system), int(msg.target_component)),
                                               int(msg.command), tuple(float(v) for v in p), mtype))
        elif mtype == "COMMAND_ACK":
            # the ack answers the latest unanswered command of that id sent to its sender
            for c in reversed(self.commands):
                if c.command == msg.command and c.result is None and c.target[0] in (0, src[0]):
                    c.result = int(msg.result)
                    break
        elif mtype == "PARAM_VALUE":
            name = msg.param_id.decode(errors="replace") if isinstance(msg.param_id, bytes) else str(msg.param_id)
            self.params.append((src, name.rstrip("\x00"), float(msg.param_value)))
        else:
            self._mission_message(mtype, msg, src, t)

    # ---- mission protocol
    def _open(self, sender, receiver, mission_type):
        for tr in reversed(self.transfers):
            if (tr.t_end is None and tr.sender[0] == sender[0] and tr.receiver[0] == receiver[0]
                    and tr.mission_type == mission_type
                    and (0 in (tr.sender[1], sender[1]) or tr.sender[1] == sender[1])):
                return tr
        return None

    def _mission_message(self, mtype, msg, src, t):
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        target = (int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0)))
        if mtype == "MISSION_COUNT":
            tr = self._open(src, target, mission_type)
            if tr is not None and not tr.items and tr.count == msg.count:
                tr.count_retries += 1  # the receiver did not answer in time; same transfer
                return
            if tr is not None:
                tr.t_end = t  # abandoned: a new transfer started before it finished
            self.transfers.append(MissionTransfer(t_start=t, sender=src, receiver=target, count=int(msg.count),
                                                  mission_type=mission_type,
                                                  opaque_id=int(getattr(msg, "opaque_id", 0) or 0)))
        elif mtype in ("MISSION_ITEM", "MISSION_ITEM_INT"):
            tr = self._open(src, target, mission_type)
            item = MissionItem.from_wire(msg, is_int=(mtype == "MISSION_ITEM_INT"))
            if tr is None or not 0 <= msg.seq < tr.count:
                # a lone item (a guided "goto", a single item read): not part of a mission transfer
                self.lone_items.append((t, src, item))
                return
            if msg.seq in tr.items:
                tr.resent += 1
            tr.items[int(msg.seq)] = item  # a re-sent item replaces the earlier copy
        elif mtype == "MISSION_ACK":
            # the receiver of the items acknowledges to their sender
            tr = self._open(target, src, mission_type)
            if tr is not None:
                tr.ack = int(msg.type)
                tr.t_end = t
        elif mtype == "MISSION_CLEAR_ALL":
            self.transfers.append(MissionTransfer(t_start=t, sender=src, receiver=target, count=0,
                                                  mission_type=mission_type, t_end=t, direction="clear"))

    # ---- result
    def finish(self) -> FlightLog:
        log = FlightLog(path=self.path, start_time=self.t_first, end_time=self.t_last,
                        mavlink_versions=self.versions, message_counts=self.counts, home=self.home,
                        origin=self.origin, statustext=self.statustext, commands=self.commands)
        self._vehicle(log)
        vsys = log.vehicle[0] if log.vehicle else None
        log.local = self._track("local", ("x", "y", "z", "vx", "vy", "vz"), vsys)
        log.global_ = self._track("global", ("lat", "lon", "alt", "relative_alt", "vx", "vy", "vz"), vsys)
        log.targets = self._track("target", _SETPOINT_FIELDS, vsys)
        log.attitude = self._track("attitude", ("yaw", "yaw_rate"), vsys)
        log.photos = [p for _, src, p in self.photos if vsys is None or src[0] == vsys]
        log.setpoints = self._track("setpoint", _SETPOINT_FIELDS, None)  # from whoever sent them
        for tr in self.transfers:
            if tr.direction == "?":
                tr.direction = "download" if vsys is not None and tr.sender[0] == vsys else "upload"
        log.transfers = self.transfers
        log.params = {name: v for src, name, v in self.params if vsys is None or src[0] == vsys}
        self._mission(log)
        if log.home is None and log.autopilot == "ardupilot":
            homes = [it for _, src, it in self.lone_items if src[0] == vsys and is_home_item(it)]
            if homes:
                log.home = (homes[-1].x, homes[-1].y, homes[-1].z)
        self._check_home_altitude(log)
        if self.out_of_order:
            log.warnings.append(f"{self.out_of_order} record(s) have timestamps earlier than the ones before them.")
        for tr in self.transfers:
            if tr.mission_type == MAV_MISSION_TYPE_MISSION and tr.direction != "clear" and not tr.succeeded:
                log.warnings.append(f"incomplete or refused mission transfer at t={tr.t_start - self.t_first:.1f} s: "
                                    f"{tr.describe()}.")
        return log

    def _check_home_altitude(self, log: FlightLog) -> None:
        # GLOBAL_POSITION_INT carries AMSL and above-home altitude: their difference is home's AMSL
        # altitude. Old ArduPilot firmware reports item 0 (home) at altitude 0; trust the fixes then.
        if log.home is None or log.global_ is None or self.home is not None:
            return
        g = log.global_
        est = float(np.median(g["alt"] - g["relative_alt"]))
        if abs(est - log.home[2]) > 5.0:
            log.warnings.append(f"home altitude {log.home[2]:.1f} m from mission item 0 disagrees with the "
                                f"position reports ({est:.1f} m AMSL); the latter is used.")
            log.home = (log.home[0], log.home[1], est)

    def _vehicle(self, log: FlightLog) -> None:
        votes: Counter = Counter()
        kinds = {}
        for _, src, hb in self.heartbeats:
            if hb.autopilot != MAV_AUTOPILOT_INVALID and hb.type not in _NOT_VEHICLE_TYPES:
                votes[src] += 1
                kinds[src] = hb.autopilot
        if not votes:
            return
        log.vehicle = votes.most_common(1)[0][0]
        ap = kinds[log.vehicle]
        log.autopilot = {MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", MAV_AUTOPILOT_PX4: "px4"}.get(ap)
        from pymavlink import mavutil
        for t, src, hb in self.heartbeats:
            if src != log.vehicle:
                continue
            mode = mavutil.mode_string_v10(hb)
            armed = bool(hb.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
            if not log.modes or (log.modes[-1].mode, log.modes[-1].armed) != (mode, armed):
                log.modes.append(ModeChange(t=t, mode=mode, armed=armed))

    def _track(self, key, names, sysid) -> Track | None:
        rows = [r for r in self.rows[key] if sysid is None or r[1][0] == sysid]
        if not rows:
            return None
        rows.sort(key=lambda r: r[0])
        t = np.array([r[0] for r in rows])
        values = np.array([r[2] for r in rows], dtype=float)
        return Track(t=t, data={n: values[:, i] for i, n in enumerate(names)})

    def _mission(self, log: FlightLog) -> None:
        done = [tr for tr in self.transfers if tr.mission_type == MAV_MISSION_TYPE_MISSION
                and (tr.direction == "clear" or tr.succeeded)]
        if not done or done[-1].direction == "clear":
            return
        tr = done[-1]
        items = [tr.items[s] for s in range(tr.count)]
        home = log.home
        if home is None and log.autopilot == "ardupilot" and items:
            if is_home_item(items[0]):
                home = (items[0].x, items[0].y, items[0].z)
        if log.home is None:
            log.home = home
        log.mission = Mission(items=items, home=home, mission_id=tr.opaque_id or None,
                              source=f"{self.path} ({tr.direction} at t={tr.t_start - self.t_first:.1f} s)")
