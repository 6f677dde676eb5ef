"""PX4 ULog (.ulg) through pyulog, into the same FlightLog a .tlog gives.

What a ULog can give and what it cannot:
- flown path: vehicle_local_position (x, y, z, vx, vy, vz; its ref_lat/ref_lon/ref_alt is the
  EKF origin) and vehicle_global_position (lat, lon, alt);
- modes: vehicle_status.nav_state and arming_state;
- setpoints: trajectory_setpoint (what offboard or the navigator commanded);
- mission: NOT the uploaded plan - PX4 keeps that in dataman, which is not logged. What is
  logged is navigator_mission_item, one record per item the navigator started; the items
  flown are rebuilt from it in order (a warning says so), so a mission cut short gives only
  the items reached.
Times: ULog stamps are microseconds since boot; they are moved to the epoch with the GPS
time (vehicle_gps_position.time_utc_usec) when logged, else left as seconds since boot.
"""
from __future__ import annotations

import math
from collections import Counter

import numpy as np

from companion.logs.flightlog import FlightLog, LoggedCommand, LogError, ModeChange, Photo, Track
from companion.mission.model import (
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    Mission,
    MissionItem,
)

TOPICS = ["vehicle_local_position", "vehicle_global_position", "vehicle_status", "navigator_mission_item",
          "vehicle_gps_position", "sensor_gps", "trajectory_setpoint", "home_position", "vehicle_command",
          "vehicle_command_ack", "vehicle_attitude", "vehicle_local_position_groundtruth", "camera_capture"]
NAV_STATE_NAMES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "MISSION", 4: "LOITER", 5: "RTL", 10: "ACRO",
                   12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STABILIZED", 17: "TAKEOFF", 18: "LAND",
                   19: "FOLLOW_TARGET", 20: "PRECLAND", 21: "ORBIT"}
ARMING_STATE_ARMED = 2


def read_ulog(path) -> FlightLog:
    try:
        from pyulog import ULog
    except ImportError:
        raise LogError("reading PX4 .ulg logs needs pyulog; install it with 'pip install pyulog' "
                       "(the 'replay' extra).") from None
    path = str(path)
    try:
        ulog = ULog(path, message_name_filter_list=TOPICS)
    except Exception as e:  # pyulog raises its own ULogException and struct/index errors on damage
        raise LogError(f"{path} is not a readable PX4 ULog ({type(e).__name__}: {e}); check that the file is "
                       "complete, or use the vehicle's .tlog instead.") from None
    topics = {d.name: d for d in ulog.data_list if d.multi_id == 0}
    log = FlightLog(path=path, kind="ulog", autopilot="px4", vehicle=(1, 1))
    log.message_counts = Counter({name: len(d.data["timestamp"]) for name, d in topics.items()})
    offset = _epoch_offset(topics)
    if offset == 0.0:
        log.warnings.append("no GPS time in the log: times are seconds since boot, not since the epoch.")
    if ulog.file_corruption:
        log.warnings.append("the ULog is damaged; the data before and after the damage was read.")

    def t(d):
        return d.data["timestamp"] * 1e-6 + offset

    if "vehicle_local_position" in topics:
        d = topics["vehicle_local_position"]
        log.local = Track(t=t(d), data={k: d.data[k].astype(float) for k in ("x", "y", "z", "vx", "vy", "vz")})
        if "ref_lat" in d.data and d.data.get("xy_global", np.ones(1)).any():
            ok = np.nonzero(d.data.get("xy_global", np.ones(len(d.data["ref_lat"]))))[0]
            if len(ok):
                i = ok[-1]
                log.origin = (float(d.data["ref_lat"][i]), float(d.data["ref_lon"][i]), float(d.data["ref_alt"][i]))
    if "vehicle_attitude" in topics:
        d = topics["vehicle_attitude"]
        q = [d.data[f"q[{i}]"].astype(float) for i in range(4)]   # w, x, y, z (Hamilton, body to NED)
        yaw = np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        log.attitude = Track(t=t(d), data={"yaw": yaw, "yaw_rate": _rate(t(d), np.unwrap(yaw))})
    if "vehicle_local_position_groundtruth" in topics:
        d = topics["vehicle_local_position_groundtruth"]
        log.truth = Track(t=t(d), data={k: d.data[k].astype(float) for k in ("x", "y", "z")})
    if "camera_capture" in topics:
        d = topics["camera_capture"]
        for k, ts in enumerate(t(d)):
            log.photos.append(Photo(float(ts), "camera_capture", int(d.data["seq"][k]),
                                    (float(d.data["lat"][k]), float(d.data["lon"][k]), float(d.data["alt"][k]))))
    if "vehicle_global_position" in topics:
        d = topics["vehicle_global_position"]
        n = len(d.data["timestamp"])
        vel = [d.data.get(k, np.zeros(n)).astype(float) for k in ("vel_n", "vel_e", "vel_d")]
        log.global_ = Track(t=t(d), data={"lat": d.data["lat"].astype(float), "lon": d.data["lon"].astype(float),
                                          "alt": d.data["alt"].astype(float),
                                          "relative_alt": np.full(n, math.nan),
                                          "vx": vel[0], "vy": vel[1], "vz": vel[2]})
    if "home_position" in topics:
        d = topics["home_position"]
        log.home = (float(d.data["lat"][-1]), float(d.data["lon"][-1]), float(d.data["alt"][-1]))
    if "vehicle_status" in topics:
        d = topics["vehicle_status"]
        for ts, nav, arm in zip(t(d), d.data["nav_state"], d.data.get("arming_state", np.zeros(len(t(d))))):
            mode = NAV_STATE_NAMES.get(int(nav), f"NAV_STATE_{int(nav)}")
            armed = int(arm) == ARMING_STATE_ARMED
            if not log.modes or (log.modes[-1].mode, log.modes[-1].armed) != (mode, armed):
                log.modes.append(ModeChange(t=float(ts), mode=mode, armed=armed))
    if "trajectory_setpoint" in topics:
        d = topics["trajectory_setpoint"]
        data = {}
        for name, key in (("x", "position"), ("y", "position"), ("z", "position"),
                          ("vx", "velocity"), ("vy", "velocity"), ("vz", "velocity"),
                          ("afx", "acceleration"), ("afy", "acceleration"), ("afz", "acceleration")):
            idx = "xyz".index(name[-1])
            col = d.data.get(f"{key}[{idx}]", d.data.get(name))
            if col is not None:
                data[name] = col.astype(float)
        log.setpoints = Track(t=t(d), data=data) if data else None
    if "vehicle_command" in topics:   # what the vehicle executed: the navigator's own and those received
        d = topics["vehicle_command"]
        ts = t(d)
        acks = topics.get("vehicle_command_ack")
        for k in range(len(ts)):
            c = LoggedCommand(float(ts[k]), (int(d.data["source_system"][k]), int(d.data["source_component"][k])),
                              (int(d.data["target_system"][k]), int(d.data["target_component"][k])),
                              int(d.data["command"][k]), tuple(float(d.data[f"param{i}"][k]) for i in range(1, 8)),
                              "vehicle_command")
            if acks is not None:
                later = np.flatnonzero((acks.data["command"] == c.command) & (acks.data["timestamp"] >= d.data["timestamp"][k]))
                if len(later):
                    c.result = int(acks.data["result"][later[0]])
            log.commands.append(c)
    if "navigator_mission_item" in topics:
        log.mission = _mission_from_navigator(topics["navigator_mission_item"], path)
        if log.mission is not None:
            log.warnings.append("a ULog does not hold the uploaded plan: the mission is rebuilt from the items the "
                                "navigator executed (navigator_mission_item), so items never reached are missing.")
            if log.home is not None:
                log.mission.home = log.home
    times = [tr.t for tr in (log.local, log.global_) if tr is not None and len(tr)]
    if times:
        log.start_time = float(min(x[0] for x in times))
        log.end_time = float(max(x[-1] for x in times))
    elif ulog.last_timestamp:
        log.start_time, log.end_time = ulog.start_timestamp * 1e-6 + offset, ulog.last_timestamp * 1e-6 + offset
    else:
        raise LogError(f"{path} holds no position or status data; log vehicle_local_position (PX4's default "
                       "logger profile does) or use the vehicle's .tlog instead.")
    log.segments = [(log.start_time, log.end_time, sum(log.message_counts.values()))]
    return log


def _rate(t: np.ndarray, x: np.ndarray, window_s: float = 0.2) -> np.ndarray:
    """d x / d t by central differences over about window_s (the attitude topic runs at ~100 Hz)."""
    if len(t) < 3:
        return np.zeros(len(t))
    step = max(1, int(round(window_s / max(float(np.median(np.diff(t))), 1e-3) / 2)))
    i = np.arange(len(t))
    lo, hi = np.maximum(i - step, 0), np.minimum(i + step, len(t) - 1)
    dt = t[hi] - t[lo]
    return np.where(dt > 0, (x[hi] - x[lo]) / np.where(dt > 0, dt, 1.0), 0.0)


def _epoch_offset(topics) -> float:
    for name in ("vehicle_gps_position", "sensor_gps"):
        d = topics.get(name)
        if d is not None and "time_utc_usec" in d.data:
            good = d.data["time_utc_usec"] > 0
            if good.any():
                return float(np.median(d.data["time_utc_usec"][good] - d.data["timestamp"][good])) * 1e-6
    return 0.0


def _mission_from_navigator(d, path) -> Mission | None:
    seqs = d.data.get("sequence_current")
    if seqs is None or not len(seqs):
        return None
    items, seen = [], set()
    for i, seq in enumerate(seqs):
        seq = int(seq)
        if seq in seen:
            continue  # the same item published again (re-entry, state update)
        seen.add(seq)
        relative = bool(d.data["altitude_is_relative"][i]) if "altitude_is_relative" in d.data else True
        items.append(MissionItem(seq=seq, frame=FRAME_GLOBAL_RELATIVE_ALT_INT if relative else FRAME_GLOBAL_INT,
                                 command=int(d.data["nav_cmd"][i]),
                                 param1=float(d.data["time_inside"][i]) if "time_inside" in d.data else 0.0,
                                 param2=float(d.data["acceptance_radius"][i]) if "acceptance_radius" in d.data else 0.0,
                                 param4=math.degrees(float(d.data["yaw"][i])) if "yaw" in d.data else math.nan,  # rad in PX4
                                 x=float(d.data["latitude"][i]), y=float(d.data["longitude"][i]),
                                 z=float(d.data["altitude"][i])))
    items.sort(key=lambda it: it.seq)
    return Mission(items=items, source=f"{path} (navigator_mission_item)")
