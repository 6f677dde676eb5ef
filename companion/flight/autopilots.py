"""What differs between PX4 and ArduPilot, in one place (as MAVROS and MAVSDK keep it).

Each adapter holds: the custom-mode numbers of the modes we ask for and how a heartbeat shows
them, the messages to request at connection, which parameters may go unanswered, and the two
moments where the firmwares want different things from us:

- `before_streaming` (step 4): PX4 needs nothing (it arms after the offboard switch and takes off
  from position setpoints); ArduPilot arms only in GUIDED, once its EKF has GPS, and leaves the
  ground only on MAV_CMD_NAV_TAKEOFF;
- `engage` (step 5, setpoints already flowing): PX4 OFFBOARD then arm; ArduPilot GUIDED.
"""
from __future__ import annotations

from companion.mavlink.dialect import mavlink
from companion.mavlink.link import ARDUPILOT_GUIDED, PX4_MAIN_OFFBOARD


class Px4:
    name = "PX4"
    key = "px4"
    engaged_line = "offboard engaged"
    # custom_mode: main mode in bits 16-23, AUTO's sub mode in bits 24-31
    AUTO = 4
    MODES = {"offboard": (PX4_MAIN_OFFBOARD, 0), "hold": (AUTO, 3), "rtl": (AUTO, 5), "land": (AUTO, 6)}
    LABELS = {"offboard": "OFFBOARD"}
    streams: dict[int, float] = {}  # PX4's onboard link streams what we need unasked

    def mode(self, mode: str) -> tuple[int, int]:
        return self.MODES[mode]

    def mode_label(self, mode: str) -> str:
        return self.LABELS.get(mode, mode)

    def in_mode(self, custom_mode: int, main: int, sub: int) -> bool:
        return ((custom_mode >> 16) & 0xFF) == main and (main != self.AUTO or ((custom_mode >> 24) & 0xFF) == sub)

    def may_go_unanswered(self, param: str) -> bool:
        return param.startswith("SIH_")   # only PX4's SIH simulator has them (flight/limits.DRAG_PARAMS)

    def before_streaming(self, app) -> bool:
        """Arm/take off before the stream starts, if this firmware needs it; True if it took off."""
        return False

    def after_pilot_armed(self, app) -> bool:
        """The pilot armed on the ground (no --arm): what this firmware needs before the stream
        lifts it; True if it took off. PX4 climbs on the offboard setpoints themselves."""
        return False

    def engage(self, app) -> None:
        app.commander.set_mode("offboard")
        if not app.link.state.armed and app.cfg.arm:
            app.commander.arm()


class ArduPilot:
    name = "ArduPilot"
    key = "ardupilot"
    engaged_line = "guided engaged"
    # Copter modes. The companion's hold is BRAKE (17), not LOITER (5): LOITER climbs and sinks with
    # the throttle stick, and with the stick low or no RC at all (SITL) a LOITER after a stop
    # descended into the ground; BRAKE holds position and height until the pilot picks a mode
    MODES = {"offboard": (ARDUPILOT_GUIDED, 0), "hold": (17, 0), "rtl": (6, 0), "land": (9, 0)}
    LABELS = {"offboard": "GUIDED"}
    streams = {  # message id -> Hz; ArduPilot sends little on a port until asked
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 10.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 5.0, mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    }

    def mode(self, mode: str) -> tuple[int, int]:
        return self.MODES[mode]

    def mode_label(self, mode: str) -> str:
        return self.LABELS.get(mode, mode)

    def in_mode(self, custom_mode: int, main: int, sub: int) -> bool:
        return custom_mode == main

    def may_go_unanswered(self, param: str) -> bool:
        return param == "WPNAV_ACCEL_Z"  # not in every ArduCopter version

    def before_streaming(self, app) -> bool:
        app.commander.set_mode_when_ready("offboard")
        app.commander.arm()
        alt = self._takeoff_altitude(app)
        return False if alt is None else app.commander.take_off(alt)

    def after_pilot_armed(self, app) -> bool:
        # ArduCopter leaves the ground in GUIDED only on NAV_TAKEOFF (setpoints to a landed vehicle
        # are ignored: on SITL the setpoint climbed away and the stray limit stopped the flight),
        # so the pilot's arming is taken as the go for the take-off that --arm would have done
        app._took_control = True
        return self.before_streaming(app)

    def engage(self, app) -> None:
        if not app.link.state.in_offboard:
            app.commander.set_mode("offboard")

    @staticmethod
    def _takeoff_altitude(app) -> float | None:
        st, route = app.link.state, app.route
        alt = route.takeoff_altitude if route is not None else None
        if alt is None and route is not None and route.legs and st.position is not None:
            # no takeoff item: ArduPilot still leaves the ground only on NAV_TAKEOFF, so climb to
            # the first point's height first (at least 2 m)
            alt = max(2.0, float(st.position[2] - route.legs[0].targets[0].position[2]))
            app.report.notes.append(f"the mission has no takeoff item: taking off to {alt:.1f} m first")
        return alt


ADAPTERS = {"px4": Px4, "ardupilot": ArduPilot}


def adapter_for(autopilot: str | None):
    """The adapter for a heartbeat's autopilot ('px4', 'ardupilot'), or None for any other."""
    cls = ADAPTERS.get(autopilot or "")
    return cls() if cls is not None else None
