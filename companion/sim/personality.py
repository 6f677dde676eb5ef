"""What differs between the simulated PX4 and the simulated ArduPilot Copter.

Only facts the companion depends on live here: heartbeat encoding of modes, parameters and
their wire encoding, what is streamed unasked, and the mission-upload rules. Values are the
autopilots' defaults (PX4 v1.14/1.15 parameter reference; ArduCopter 4.x).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from companion.sim.ardupilot_control import AP_CONTROL_DEFAULTS
from companion.sim.px4_control import PX4_CONTROL_DEFAULTS

# MAV_AUTOPILOT, MAV_TYPE
AUTOPILOT_ARDUPILOTMEGA = 3
AUTOPILOT_PX4 = 12
TYPE_QUADROTOR = 2

# MAV_PARAM_TYPE
PARAM_INT32 = 6
PARAM_REAL32 = 9

# what a mode does to the vehicle model
FOLLOW, HOLD, TAKEOFF, LAND, RTL, MISSION = "follow", "hold", "takeoff", "land", "rtl", "mission"

# PX4: custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h)
PX4_MODES = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0),
    "AUTO.READY": (4, 1), "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4),
    "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6), "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}
PX4_BEHAVIOUR = {"OFFBOARD": FOLLOW, "AUTO.TAKEOFF": TAKEOFF, "AUTO.LAND": LAND, "AUTO.RTL": RTL,
                 "AUTO.MISSION": MISSION}

# ArduCopter custom modes (mode.h)
AP_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
            "CIRCLE": 7, "LAND": 9, "POSHOLD": 16, "BRAKE": 17, "SMART_RTL": 21}
AP_BEHAVIOUR = {"GUIDED": FOLLOW, "LAND": LAND, "RTL": RTL, "SMART_RTL": RTL, "AUTO": MISSION}

# COM_OBL_RC_ACT (PX4): what the vehicle does when offboard is lost
PX4_OBL_ACTION = {0: "POSCTL", 1: "ALTCTL", 2: "STABILIZED", 3: "AUTO.RTL", 4: "AUTO.LAND", 5: "AUTO.LOITER"}

# base_mode flags
MODE_FLAG_CUSTOM = 1
MODE_FLAG_AUTO = 4
MODE_FLAG_GUIDED = 8
MODE_FLAG_STABILIZE = 16
MODE_FLAG_MANUAL_INPUT = 64
MODE_FLAG_SAFETY_ARMED = 128


@dataclass
class Personality:
    name: str
    autopilot: int
    params: dict[str, tuple[float, int]]            # name -> (default value, MAV_PARAM_TYPE)
    initial_mode: str
    hold_mode: str                                   # the mode a pilot/test means by "hold"
    follow_mode: str                                 # OFFBOARD / GUIDED
    streams_unasked: dict[str, dict[int, float]] = field(default_factory=dict)  # link role -> {msgid: Hz}
    home_is_item0: bool = False
    mission_ids: bool = False
    upload_request_int: bool = True                  # False: asks for items with legacy MISSION_REQUEST
    upload_retry_s: float = 0.25
    upload_timeout_s: float = 5.0
    max_items: int = 2000
    ekf_settle_s: float = 0.0                        # arming refused before this (ArduPilot)

    # --- modes ------------------------------------------------------------------------
    def mode_names(self) -> list[str]:
        return list(PX4_MODES if self.autopilot == AUTOPILOT_PX4 else AP_MODES)

    def behaviour(self, mode: str) -> str:
        table = PX4_BEHAVIOUR if self.autopilot == AUTOPILOT_PX4 else AP_BEHAVIOUR
        return table.get(mode, HOLD)

    def custom_mode(self, mode: str) -> int:
        if self.autopilot == AUTOPILOT_PX4:
            main, sub = PX4_MODES[mode]
            return (main << 16) | (sub << 24)
        return AP_MODES[mode]

    def mode_from_set_mode(self, base_mode: float, custom_main: float, custom_sub: float) -> str | None:
        """The mode a DO_SET_MODE (p1 base_mode, p2 custom mode / main mode, p3 sub mode) asks for."""
        if not (int(base_mode) & MODE_FLAG_CUSTOM):
            return None
        if self.autopilot == AUTOPILOT_PX4:
            main, sub = int(custom_main), int(custom_sub)
            if main == 4 and sub == 0:
                sub = 3                 # plain AUTO: PX4 holds (loiter)
            for name, (m, s) in PX4_MODES.items():
                if m == main and (m != 4 or s == sub):
                    return name
            return None
        for name, num in AP_MODES.items():
            if num == int(custom_main):
                return name
        return None

    def mode_from_custom(self, custom_mode: int) -> str | None:
        """Decode a SET_MODE message's custom_mode."""
        if self.autopilot == AUTOPILOT_PX4:
            return self.mode_from_set_mode(1, (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)
        return self.mode_from_set_mode(1, custom_mode, 0)

    def base_mode(self, mode: str, armed: bool) -> int:
        flags = MODE_FLAG_CUSTOM
        if armed:
            flags |= MODE_FLAG_SAFETY_ARMED
        if self.autopilot == AUTOPILOT_PX4:
            # PX4 commander: manual-input flag always, stabilize for all but manual/acro, guided+auto
            # for position-controlled modes, auto for AUTO.*
            flags |= MODE_FLAG_MANUAL_INPUT
            if mode not in ("MANUAL", "ACRO"):
                flags |= MODE_FLAG_STABILIZE
            if mode == "POSCTL" or mode == "OFFBOARD" or mode.startswith("AUTO"):
                flags |= MODE_FLAG_GUIDED
            if mode.startswith("AUTO"):
                flags |= MODE_FLAG_AUTO
        else:
            flags |= MODE_FLAG_STABILIZE | MODE_FLAG_MANUAL_INPUT
            if mode in ("GUIDED", "AUTO", "RTL", "LAND", "SMART_RTL"):
                flags |= MODE_FLAG_GUIDED
            if mode == "AUTO":
                flags |= MODE_FLAG_AUTO
        return flags

    # --- parameters -------------------------------------------------------------------
    def encode_param(self, value: float, ptype: int) -> float:
        """PX4 sends integer parameters byte-wise in the float field (MAVSDK/QGC know this);
        ArduPilot converts them to a float value."""
        if self.autopilot == AUTOPILOT_PX4 and ptype == PARAM_INT32:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def decode_param(self, wire_value: float, ptype: int) -> float:
        if self.autopilot == AUTOPILOT_PX4 and ptype == PARAM_INT32:
            return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
        return float(wire_value)

    # --- vehicle limits in SI units ------------------------------------------------------
    def limits(self, p: dict[str, float]) -> dict[str, float]:
        if self.autopilot == AUTOPILOT_PX4:
            return dict(xy_vel=p["MPC_XY_VEL_MAX"], z_up=p["MPC_Z_VEL_MAX_UP"], z_dn=p["MPC_Z_VEL_MAX_DN"],
                        acc_xy=p["MPC_ACC_HOR_MAX"], acc_up=p["MPC_ACC_UP_MAX"], acc_dn=p["MPC_ACC_DOWN_MAX"],
                        land_speed=p["MPC_LAND_SPEED"], takeoff_speed=p["MPC_TKO_SPEED"],
                        rtl_alt=p["RTL_RETURN_ALT"], disarm_landed_s=p["COM_DISARM_LAND"],
                        disarm_preflight_s=p["COM_DISARM_PRFLT"])
        cm = 0.01
        return dict(xy_vel=p["WPNAV_SPEED"] * cm, z_up=p["WPNAV_SPEED_UP"] * cm, z_dn=p["WPNAV_SPEED_DN"] * cm,
                    acc_xy=p["WPNAV_ACCEL"] * cm, acc_up=p["WPNAV_ACCEL_Z"] * cm, acc_dn=p["WPNAV_ACCEL_Z"] * cm,
                    land_speed=p["LAND_SPEED"] * cm, takeoff_speed=p["PILOT_TKOFF_SPD"] * cm if p.get("PILOT_TKOFF_SPD") else p["WPNAV_SPEED_UP"] * cm,
                    rtl_alt=p["RTL_ALT"] * cm, disarm_landed_s=1.0, disarm_preflight_s=p["DISARM_DELAY"])


# message ids
HEARTBEAT, SYS_STATUS, GPS_RAW_INT, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 0, 1, 24, 30, 32, 33
MISSION_CURRENT, GPS_GLOBAL_ORIGIN, POSITION_TARGET_LOCAL_NED = 42, 49, 85
EXTENDED_SYS_STATE, HOME_POSITION, AUTOPILOT_VERSION = 245, 242, 148

PX4 = Personality(
    name="px4", autopilot=AUTOPILOT_PX4, initial_mode="POSCTL", hold_mode="AUTO.LOITER", follow_mode="OFFBOARD",
    params={
        "MPC_XY_VEL_MAX": (12.0, PARAM_REAL32), "MPC_Z_VEL_MAX_UP": (3.0, PARAM_REAL32),
        "MPC_Z_VEL_MAX_DN": (1.5, PARAM_REAL32), "MPC_ACC_HOR_MAX": (5.0, PARAM_REAL32),
        "MPC_ACC_UP_MAX": (4.0, PARAM_REAL32), "MPC_ACC_DOWN_MAX": (3.0, PARAM_REAL32),
        "MPC_XY_CRUISE": (5.0, PARAM_REAL32), "MPC_LAND_SPEED": (0.7, PARAM_REAL32),
        "MPC_TKO_SPEED": (1.5, PARAM_REAL32), "MIS_TAKEOFF_ALT": (2.5, PARAM_REAL32),
        "NAV_ACC_RAD": (2.0, PARAM_REAL32), "RTL_RETURN_ALT": (60.0, PARAM_REAL32),
        "COM_OF_LOSS_T": (1.0, PARAM_REAL32), "COM_OBL_RC_ACT": (0, PARAM_INT32),
        "COM_DISARM_LAND": (2.0, PARAM_REAL32), "COM_DISARM_PRFLT": (10.0, PARAM_REAL32),
        "NAV_DLL_ACT": (0, PARAM_INT32), "MAV_SYS_ID": (1, PARAM_INT32),
    },
    # PX4's onboard mode streams LOCAL_POSITION_NED at 30 Hz; the rest at rates close to
    # mavlink_main.cpp's onboard/normal profiles, trimmed where a Python simulator would
    # only burn CPU.
    streams_unasked={
        "onboard": {HEARTBEAT: 1, SYS_STATUS: 5, ATTITUDE: 20, LOCAL_POSITION_NED: 30, GLOBAL_POSITION_INT: 10,
                    MISSION_CURRENT: 1, EXTENDED_SYS_STATE: 5, HOME_POSITION: 0.5, GPS_GLOBAL_ORIGIN: 0.2,
                    POSITION_TARGET_LOCAL_NED: 10, GPS_RAW_INT: 1},
        "gcs": {HEARTBEAT: 1, SYS_STATUS: 1, ATTITUDE: 10, LOCAL_POSITION_NED: 5, GLOBAL_POSITION_INT: 5,
                MISSION_CURRENT: 1, EXTENDED_SYS_STATE: 1, HOME_POSITION: 0.5, GPS_GLOBAL_ORIGIN: 0.2, GPS_RAW_INT: 1},
    },
    home_is_item0=False, mission_ids=True, upload_request_int=True, upload_retry_s=0.25, upload_timeout_s=5.0,
    max_items=2000,
)

ARDUPILOT = Personality(
    name="ardupilot", autopilot=AUTOPILOT_ARDUPILOTMEGA, initial_mode="STABILIZE", hold_mode="LOITER",
    follow_mode="GUIDED",
    params={
        "WPNAV_SPEED": (1000.0, PARAM_REAL32), "WPNAV_SPEED_UP": (250.0, PARAM_REAL32),
        "WPNAV_SPEED_DN": (150.0, PARAM_REAL32), "WPNAV_ACCEL": (250.0, PARAM_REAL32),
        "WPNAV_ACCEL_Z": (100.0, PARAM_REAL32), "WPNAV_RADIUS": (200.0, PARAM_REAL32),
        "LAND_SPEED": (50.0, PARAM_REAL32), "PILOT_TKOFF_SPD": (0.0, PARAM_REAL32),
        "RTL_ALT": (1500.0, PARAM_REAL32), "GUID_TIMEOUT": (3.0, PARAM_REAL32),
        "DISARM_DELAY": (10.0, PARAM_REAL32), "SYSID_THISMAV": (1.0, PARAM_REAL32),
    },
    streams_unasked={"onboard": {HEARTBEAT: 1}, "gcs": {HEARTBEAT: 1}},   # nothing else until asked
    home_is_item0=True, mission_ids=False, upload_request_int=False, upload_retry_s=1.0, upload_timeout_s=8.0,
    max_items=700, ekf_settle_s=5.0,
)


# the flight model's parameters (position controllers, AUTO trajectory), settable with PARAM_SET
for _name, _value in PX4_CONTROL_DEFAULTS.items():
    PX4.params.setdefault(_name, (float(_value), PARAM_INT32 if _name == "MPC_USE_HTE" else PARAM_REAL32))
for _name, _value in {"MPC_ACC_HOR": 3.0, "MPC_JERK_AUTO": 4.0, "MPC_XY_TRAJ_P": 0.5, "NAV_MC_ALT_RAD": 0.8,
                      "MPC_Z_V_AUTO_UP": 3.0, "MPC_Z_V_AUTO_DN": 1.5, "MPC_XY_ERR_MAX": 2.0,
                      "MPC_LAND_ALT1": 10.0, "MPC_LAND_ALT2": 5.0, "MPC_JERK_MAX": 8.0}.items():
    PX4.params.setdefault(_name, (_value, PARAM_REAL32))
for _name, _value in {**AP_CONTROL_DEFAULTS, "WPNAV_JERK": 1.0}.items():
    ARDUPILOT.params.setdefault(_name, (float(_value), PARAM_REAL32))
# heading: AUTO's rule and yaw limits, the attitude loop's yaw gain and rate limit (v1.17 / 4.x
# defaults); PX4 SITL's SIH airframe (which the simulated vehicle is) reports its mass and drag
for _name, _value in {"MPC_YAW_MODE": 0, "MPC_YAWRAUTO_MAX": 60.0, "MPC_YAWRAUTO_ACC": 20.0, "MC_YAW_P": 2.8,
                      "MC_YAWRATE_MAX": 200.0, "SIH_MASS": 1.0, "SIH_KDV": 1.0}.items():
    PX4.params.setdefault(_name, (float(_value), PARAM_INT32 if _name == "MPC_YAW_MODE" else PARAM_REAL32))
for _name, _value in {"WP_YAW_BEHAVIOR": 2, "ATC_SLEW_YAW": 6000.0, "ATC_RATE_Y_MAX": 0.0, "ATC_ACCEL_Y_MAX": 27000.0,
                      "ATC_ANG_YAW_P": 4.5}.items():
    ARDUPILOT.params.setdefault(_name, (float(_value), PARAM_INT32 if _name == "WP_YAW_BEHAVIOR" else PARAM_REAL32))


def personality(name: str) -> Personality:
    table = {"px4": PX4, "ardupilot": ARDUPILOT, "apm": ARDUPILOT, "arducopter": ARDUPILOT}
    try:
        return table[name.lower()]
    except KeyError:
        raise ValueError(f"unknown autopilot personality {name!r}: use 'px4' or 'ardupilot'") from None


# ArduPilot's MAV_DATA_STREAM groups (GCS_MAVLink stream groups, copter)
AP_STREAM_GROUPS = {
    1: [],                                                     # RAW_SENSORS
    2: [SYS_STATUS, MISSION_CURRENT, GPS_RAW_INT, POSITION_TARGET_LOCAL_NED],   # EXTENDED_STATUS
    3: [],                                                     # RC_CHANNELS
    6: [GLOBAL_POSITION_INT, LOCAL_POSITION_NED],              # POSITION
    10: [ATTITUDE],                                            # EXTRA1
    11: [],                                                    # EXTRA2 (VFR_HUD)
    12: [EXTENDED_SYS_STATE],                                  # EXTRA3
}
AP_STREAM_GROUPS[0] = sorted({m for v in AP_STREAM_GROUPS.values() for m in v})  # ALL

NAN = math.nan
