"""Commands to the vehicle that must be seen to take effect: mode changes, arming, take-off.

An ACK lost on a lossy link is not a refusal, so each command is repeated until the vehicle's
own state (heartbeat mode, armed flag, altitude) shows it, and a refusal is reported in one
sentence with the autopilot's latest STATUSTEXT. What differs between PX4 and ArduPilot (mode
numbers, which mode means what) comes from the adapter (companion.flight.autopilots).
"""
from __future__ import annotations

import math
import threading
from typing import Callable

from companion import clock
from companion.mavlink.dialect import mavlink
from companion.mavlink.link import Link


class CompanionError(RuntimeError):
    """A user-visible failure that ends the run (bad connection, autopilot never answers, refused mode)."""


def result_name(code: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(code)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"result {code}"


class Commander:
    def __init__(self, link: Link, adapter, cfg, *, status: Callable[[str], None], stop_event: threading.Event):
        self.link, self.adapter, self.cfg = link, adapter, cfg
        self.status = status
        self._stop = stop_event

    def stopped(self) -> bool:
        return self._stop.is_set()

    def sleep(self, seconds: float) -> bool:
        """Sleep unless stopped; True if a stop came."""
        return clock.wait(self._stop, seconds)

    def why(self) -> str:
        """The autopilot's latest warning text (STATUSTEXT), if a recent one exists."""
        texts = self.link.state.statustext
        if texts and clock.monotonic() - texts[-1][0] < 5.0:
            return f": \"{texts[-1][2]}\""
        return ""

    def check_link(self) -> None:
        st = self.link.state
        # decided on all traffic: a lossy link drops several heartbeats in a row while the rest arrives
        if st.last_rx_time is None or clock.monotonic() - st.last_rx_time > 3.0:
            raise CompanionError("the autopilot stopped sending (no heartbeat nor any other message for 3 s); "
                                 "check the link.")

    def set_current(self, seq: int) -> None:
        """Ask the autopilot to make mission item `seq` current (QGC highlights it; AUTO resumes
        there). MISSION_SET_CURRENT, which both take in any mode: PX4 v1.17 answers the
        MAV_CMD_DO_SET_MISSION_CURRENT command UNSUPPORTED but takes the message (mavlink_mission.cpp
        handle_mission_set_current publishes it to the navigator whatever the mode); ArduPilot's
        handle_mission_set_current calls AP_Mission::set_current_cmd, which also works while the
        mission is not running. No answer but MISSION_CURRENT: the caller re-sends until that
        shows it (companion.mission.progress)."""
        st = self.link.state
        self.link.send(self.link.mav.mission_set_current_encode(st.sysid or 1, st.compid or 1, int(seq)))

    def request_message(self, msgid: int) -> None:
        st = self.link.state
        self.link.send(self.link.mav.command_long_encode(st.sysid, st.compid, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                         msgid, 0, 0, 0, 0, 0, 0))

    def set_mode(self, mode: str) -> None:
        """DO_SET_MODE until the heartbeat shows `mode` (the adapter's name: offboard, hold, ...)."""
        st, ad = self.link.state, self.adapter
        main, sub = ad.mode(mode)
        name = ad.mode_label(mode)

        def there() -> bool:
            return ad.in_mode(st.custom_mode, main, sub)

        deadline = clock.monotonic() + self.cfg.mode_timeout_s
        accepted = False
        while clock.monotonic() < deadline and not self.stopped():
            if there():
                return
            ack = self.link.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                         main, sub, timeout=0.5, retries=0)
            if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                accepted = True
                t = clock.monotonic()
                while clock.monotonic() - t < 1.0 and not there():
                    clock.sleep(0.02)
            elif ack is not None:
                raise CompanionError(f"the autopilot refused {name} mode ({result_name(ack.result)}{self.why()}); "
                                     "check its pre-flight status and parameters.")
        if there() or self.stopped():
            return
        if accepted:
            raise CompanionError(f"the autopilot accepted {name} mode but its heartbeat still shows {st.mode_name}; "
                                 "check the mode switch on the transmitter.")
        raise CompanionError(f"the autopilot did not answer the {name} mode request within "
                             f"{self.cfg.mode_timeout_s:g} s; check the link.")

    def set_mode_when_ready(self, mode: str) -> None:
        """Retry a mode the autopilot refuses until its EKF is ready (ArduPilot GUIDED), saying why,
        until arm_timeout_s."""
        deadline = clock.monotonic() + self.cfg.arm_timeout_s
        last = None
        while not self.stopped():
            try:
                self.set_mode(mode)
                return
            except CompanionError as exc:
                if clock.monotonic() > deadline:
                    raise
                line = f"waiting for {self.adapter.mode_label(mode)} to be accepted: {exc}"
                if line != last:
                    self.status(line)
                    last = line
                self.sleep(2.0)

    def arm(self) -> None:
        st = self.link.state
        deadline = clock.monotonic() + self.cfg.arm_timeout_s
        last_line = None
        while not self.stopped():
            if st.armed:  # an ack lost on the way back
                self.status("armed")
                return
            ack = self.link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.5, retries=3)
            if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                t = clock.monotonic()
                while not st.armed and clock.monotonic() - t < 2.0:
                    clock.sleep(0.02)
                if st.armed:
                    self.status("armed")
                    return
            why = "no answer" if ack is None else result_name(ack.result)
            line = f"waiting to arm: the autopilot says {why}{self.why()}"
            if line != last_line:
                self.status(line)
                last_line = line
            if clock.monotonic() > deadline:
                raise CompanionError(f"the vehicle refused to arm for {self.cfg.arm_timeout_s:g} s ({why}{self.why()}); "
                                     "fix what its pre-arm checks report and try again.")
            self.sleep(2.0)

    def take_off(self, alt: float) -> bool:
        """MAV_CMD_NAV_TAKEOFF to `alt` metres and wait until 95 % of it; False if stopped first."""
        st = self.link.state
        start_z = st.position[2] if st.position else 0.0
        ack = self.link.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt, timeout=0.5, retries=5)
        if (ack is None or ack.result != mavlink.MAV_RESULT_ACCEPTED) and not self._leaving_ground(start_z):
            raise CompanionError(f"the autopilot refused the takeoff to {alt:.1f} m "
                                 f"({'no answer' if ack is None else result_name(ack.result)}{self.why()}).")
        self.status(f"taking off to {alt:.1f} m")
        deadline = clock.monotonic() + self.cfg.takeoff_timeout_s
        while clock.monotonic() < deadline and not self.stopped():
            if st.position is not None and start_z - st.position[2] >= 0.95 * alt:
                return True
            self.check_link()
            clock.sleep(0.05)
        if not self.stopped():
            raise CompanionError(f"the vehicle did not reach the takeoff altitude {alt:.1f} m within "
                                 f"{self.cfg.takeoff_timeout_s:g} s.")
        return False

    def _leaving_ground(self, start_z: float, within_s: float = 3.0) -> bool:
        """Whether the vehicle is climbing anyway after a takeoff request that was not acknowledged
        as accepted: the accepting ACK was lost and a retransmission (or a duplicate on the link)
        reached an autopilot already off the ground, which refuses a second takeoff (ArduPilot:
        FAILED once not landed). Evidence: EXTENDED_SYS_STATE says TAKEOFF/IN_AIR, or 0.3 m of climb."""
        st = self.link.state
        deadline = clock.monotonic() + within_s
        while clock.monotonic() < deadline and not self.stopped():
            if st.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF):
                return True
            if st.position is not None and start_z - st.position[2] >= 0.3:
                return True
            clock.sleep(0.05)
        return False

    def request_end_action(self, action: str, persist_s: float = 0.0):
        """Ask for hold/land/RTL; the last ACK (None: no answer). With persist_s, keep asking (the
        stream still running) until the heartbeat shows the vehicle out of offboard/guided, at
        most persist_s seconds; then None is returned once it is out."""
        st = self.link.state
        main, sub = self.adapter.mode(action)
        ack = self.link.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                     main, sub, timeout=0.4, retries=5)
        deadline = clock.monotonic() + persist_s
        while persist_s and st.in_offboard and clock.monotonic() < deadline:
            # accepted but not yet seen, or lost on the way: ask again until the heartbeat agrees
            again = self.link.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           main, sub, timeout=0.4, retries=0)
            ack = again or ack
        return ack
