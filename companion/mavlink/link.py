"""The MAVLink link to the autopilot: connection, identity, heartbeat, receive thread, state.

- Connection strings as pymavlink/MAVProxy users write them: udpin:0.0.0.0:14540,
  udpout:HOST:PORT, udp:HOST:PORT (= udpin), tcp:HOST:PORT, tcpin:HOST:PORT, and serial
  devices /dev/ttyACM0,921600 (or COM3,57600). Anything else is refused in one sentence.
- MAVLink 2 with our dialect (companion.mavlink.dialect: plan ids), optional signing.
- Identity: HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID,
  component 191 (MAV_COMP_ID_ONBOARD_COMPUTER), the vehicle's system id - found from the
  autopilot's own heartbeat (or given).
- One receive thread parses everything, keeps `VehicleState` current, records the .tlog
  (both directions: `send` records what we send) and hands messages to subscriptions.
  Messages from other systems are ignored; garbage bytes are counted and dropped.
"""
from __future__ import annotations

import logging
import queue
import re
import threading
from dataclasses import dataclass, field

from companion import clock
from companion.mavlink import dialect, signing
from companion.mavlink.dialect import mavlink
from companion.mavlink.tlog import TlogWriter

log = logging.getLogger(__name__)

ONBOARD_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_PX4 = mavlink.MAV_AUTOPILOT_PX4
AUTOPILOT_ARDUPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
NOT_VEHICLES = {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL,
                mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA, mavlink.MAV_TYPE_ANTENNA_TRACKER}

PX4_MAIN_OFFBOARD = 6
ARDUPILOT_GUIDED = 4
PX4_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
                  8: "RATTITUDE"}
PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                9: "PRECLAND"}
COPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                7: "CIRCLE", 9: "LAND", 16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS", 21: "SMART_RTL"}

_URL_HELP = ("use udpin:0.0.0.0:14540, udpout:HOST:PORT, tcp:HOST:PORT or a serial device such as "
             "/dev/ttyACM0,921600")


class LinkError(RuntimeError):
    """The link could not be opened or the autopilot does not answer; one sentence saying why."""


def parse_url(url: str) -> tuple[str, dict]:
    """(device for mavutil, extra keyword arguments); LinkError for a string we cannot use."""
    if not isinstance(url, str) or not url.strip():
        raise LinkError(f"no connection string given; {_URL_HELP}.")
    url = url.strip()
    m = re.fullmatch(r"(udpin|udpout|udp|tcp|tcpin):([^:\s]+):(\d+)", url)
    if m:
        kind, host, port = m.group(1), m.group(2), int(m.group(3))
        if not 0 <= port <= 65535 or (port == 0 and kind not in ("udpin", "udp")):
            raise LinkError(f"bad port {port} in connection string {url!r}; ports are 1..65535.")
        if kind == "udp":
            kind = "udpin"
        return f"{kind}:{host}:{port}", {}
    m = re.fullmatch(r"((?:/dev/|COM)[^,\s]+)(?:,(\d+))?", url)
    if m:
        return m.group(1), {"baud": int(m.group(2) or 57600)}
    raise LinkError(f"cannot use connection string {url!r}; {_URL_HELP}.")


@dataclass
class VehicleState:
    """What we know of the vehicle; updated by the receive thread (times are clock.monotonic())."""

    sysid: int | None = None
    compid: int | None = None
    autopilot: str | None = None          # "px4" | "ardupilot" | "other"
    vehicle_type: int | None = None
    heartbeat_time: float | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    armed: bool = False
    position: tuple[float, float, float] | None = None  # LOCAL_POSITION_NED
    velocity: tuple[float, float, float] | None = None
    position_time: float | None = None
    global_position: tuple[float, float, float] | None = None  # lat, lon, alt AMSL
    relative_alt: float | None = None
    home: tuple[float, float, float] | None = None      # HOME_POSITION lat, lon, alt AMSL
    origin: tuple[float, float, float] | None = None    # GPS_GLOBAL_ORIGIN
    mission_seq: int | None = None
    mission_total: int | None = None
    mission_id: int | None = None
    fence_id: int | None = None                         # MISSION_CURRENT.fence_id (PX4: CRC of the fence)
    mission_current_time: float | None = None
    landed_state: int | None = None
    yaw: float | None = None                            # ATTITUDE yaw, rad
    last_rx_time: float | None = None                   # any message from the autopilot component
    statustext: list[tuple[float, int, str]] = field(default_factory=list)  # (time, severity, text), last 50

    @property
    def mode_name(self) -> str:
        return mode_name(self.autopilot, self.base_mode, self.custom_mode)

    @property
    def in_offboard(self) -> bool:
        """PX4 OFFBOARD or ArduPilot GUIDED: the modes in which we fly the vehicle."""
        if not self.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return False
        if self.autopilot == "px4":
            return (self.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
        return self.custom_mode == ARDUPILOT_GUIDED

    def heartbeat_age(self, now: float | None = None) -> float:
        if self.heartbeat_time is None:
            return float("inf")
        return (clock.monotonic() if now is None else now) - self.heartbeat_time


def mode_name(autopilot: str | None, base_mode: int, custom_mode: int) -> str:
    if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"base mode {base_mode}"
    if autopilot == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_NAMES.get(main, f"main {main}")
        if main == 4:
            name += "." + PX4_AUTO_SUB.get(sub, str(sub))
        return name
    if autopilot == "ardupilot":
        return COPTER_MODES.get(custom_mode, f"mode {custom_mode}")
    return f"custom mode {custom_mode}"


class Subscription:
    """Messages of some types from the vehicle, queued as they arrive. Use as a context manager."""

    def __init__(self, link: "Link", types, predicate=None, maxsize: int = 1000):
        self.link = link
        self.types = {types} if isinstance(types, str) else set(types)
        self.predicate = predicate
        self.q: queue.Queue = queue.Queue(maxsize)

    def offer(self, msg) -> None:
        if msg.get_type() in self.types and (self.predicate is None or self.predicate(msg)):
            try:
                self.q.put_nowait(msg)
            except queue.Full:
                pass  # a consumer that stopped reading must not stall the receive thread

    def get(self, timeout: float):
        """Next message, or None after `timeout` seconds."""
        for w in clock.slices(timeout):
            try:
                return self.q.get(timeout=w)
            except queue.Empty:
                pass
        try:
            return self.q.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self.link._unsubscribe(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Link:
    """An open MAVLink connection to one autopilot. See the module docstring."""

    def __init__(self, url: str, *, source_system: int | None = None, source_component: int = ONBOARD_COMPONENT,
                 target_system: int | None = None, target_component: int | None = None,
                 signing_key: bytes | None = None, tlog_path=None, heartbeat_hz: float = 1.0):
        self.url = url
        self.device, self._kw = parse_url(url)
        self.source_component = source_component
        self._fixed_sysid = source_system
        self.target_system = target_system
        self.target_component = target_component
        self.signing_key = signing_key
        self.tlog = TlogWriter(tlog_path) if tlog_path else None
        self.heartbeat_hz = heartbeat_hz
        self.state = VehicleState()
        self.conn = None
        self._send_lock = threading.Lock()
        self._subs: list[Subscription] = []
        self._subs_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._discovered = threading.Event()
        self.bad_frames = 0
        self.received = 0
        self.callbacks = []  # fn(msg) called from the receive thread for every accepted message

    # --- opening and closing -------------------------------------------------------------
    def open(self) -> "Link":
        """Open the port and start the receive and heartbeat threads (no waiting for the vehicle)."""
        try:
            self.conn = dialect.connect(self.device, source_system=self._fixed_sysid or 1,
                                        source_component=self.source_component, **self._kw)
        except LinkError:
            raise
        except Exception as exc:  # mavutil raises OSError, socket.gaierror, serial errors, ValueError...
            raise LinkError(f"cannot open {self.url!r} ({type(exc).__name__}: {exc}); check the address and "
                            "that the autopilot or simulator is running.") from exc
        if self.signing_key is not None:
            signing.enable(self.conn, self.signing_key)
        for target, name in ((self._receive_loop, "mavlink-rx"), (self._heartbeat_loop, "mavlink-hb")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def wait_vehicle(self, timeout: float = 10.0) -> VehicleState:
        """Block until the autopilot's heartbeat arrives; LinkError after `timeout` seconds."""
        if not clock.wait(self._discovered, timeout):
            which = f"system {self.target_system}" if self.target_system else "an autopilot"
            raise LinkError(f"no heartbeat from {which} on {self.url} within {timeout:g} s; check the connection "
                            "string, the cable or network, and that the autopilot is powered.")
        return self.state

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass
        if self.tlog is not None:
            self.tlog.close()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # --- sending -------------------------------------------------------------------------
    @property
    def mav(self):
        """The dialect's MAVLink object: build messages with link.mav.<name>_encode(...)."""
        return self.conn.mav

    @property
    def sysid(self) -> int:
        return self.conn.mav.srcSystem

    def send(self, msg) -> bool:
        """Send (and log) one message; False if the port refused it (the link stays up)."""
        with self._send_lock:
            try:
                self.conn.mav.send(msg)
            except Exception as exc:  # a dead serial port or an unreachable UDP peer
                log.debug("send failed: %s", exc)
                return False
            if self.tlog is not None:
                self.tlog.record(msg.get_msgbuf())
        return True

    def command_long(self, command: int, *params: float, timeout: float = 1.0, retries: int = 3):
        """Send COMMAND_LONG and wait for its COMMAND_ACK; returns the ack, or None if none came.

        Retransmissions carry confirmation 1, 2, ... as the command protocol asks; an
        IN_PROGRESS ack extends the wait.
        """
        p = list(params) + [0.0] * (7 - len(params))
        with self.subscribe("COMMAND_ACK", lambda m: m.command == command) as sub:
            for confirmation in range(retries + 1):
                self.send(self.mav.command_long_encode(self.state.sysid or 1, self.state.compid or 1, command,
                                                       confirmation, *p))
                deadline = clock.monotonic() + timeout
                while True:
                    ack = sub.get(deadline - clock.monotonic())
                    if ack is None:
                        break
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = clock.monotonic() + timeout
                        continue
                    return ack
        return None

    def request_message(self, msgid: int, timeout: float = 1.0, retries: int = 2):
        """MAV_CMD_REQUEST_MESSAGE; returns the COMMAND_ACK (or None)."""
        return self.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, msgid, timeout=timeout, retries=retries)

    def set_message_interval(self, msgid: int, rate_hz: float) -> None:
        """Ask for a message at a rate (ArduPilot streams little on a port until asked). Fire and forget."""
        interval_us = int(1e6 / rate_hz) if rate_hz > 0 else -1
        self.send(self.mav.command_long_encode(self.state.sysid or 1, self.state.compid or 1,
                                               mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msgid, interval_us,
                                               0, 0, 0, 0, 0))

    # --- receiving -----------------------------------------------------------------------
    def subscribe(self, types, predicate=None) -> Subscription:
        sub = Subscription(self, types, predicate)
        with self._subs_lock:
            self._subs.append(sub)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._subs_lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def _receive_loop(self) -> None:
        conn = self.conn
        while not self._stop.is_set():
            try:
                msg = conn.recv_msg()
            except Exception as exc:  # parse errors on garbage, a closed socket during shutdown
                if self._stop.is_set():
                    return
                self.bad_frames += 1
                log.debug("receive error: %s", exc)
                clock.sleep(0.001)
                continue
            if msg is None:
                try:
                    conn.select(0.01)
                except Exception:
                    clock.sleep(0.01)
                continue
            try:
                self._accept(msg)
            except Exception as exc:  # an absurd but valid message must never kill the link
                self.bad_frames += 1
                log.debug("message %s dropped: %s", msg.get_type(), exc)

    def _accept(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            self.bad_frames += 1
            return
        src = msg.get_srcSystem()
        st = self.state
        if st.sysid is None:
            if mtype != "HEARTBEAT" or not self._is_autopilot(msg):
                return
            self._discover(msg)
        if src != st.sysid:
            return  # another system (a GCS, a second vehicle): not ours to act on
        self.received += 1
        if self.tlog is not None:
            self.tlog.record(msg.get_msgbuf())
        now = clock.monotonic()
        if msg.get_srcComponent() == st.compid:
            st.last_rx_time = now
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() == st.compid:
                st.base_mode, st.custom_mode = int(msg.base_mode), int(msg.custom_mode)
                st.system_status = int(msg.system_status)
                st.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                st.heartbeat_time = now
        elif mtype == "LOCAL_POSITION_NED":
            st.position, st.velocity, st.position_time = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), now
        elif mtype == "GLOBAL_POSITION_INT":
            st.global_position = (msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3)
            st.relative_alt = msg.relative_alt / 1e3
        elif mtype == "HOME_POSITION":
            st.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            st.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
        elif mtype == "MISSION_CURRENT":
            st.mission_seq, st.mission_total = int(msg.seq), int(msg.total)
            st.mission_id = int(getattr(msg, "mission_id", 0) or 0) or None
            st.fence_id = int(getattr(msg, "fence_id", 0) or 0) or None
            st.mission_current_time = now
        elif mtype == "ATTITUDE":
            st.yaw = float(msg.yaw)
        elif mtype == "EXTENDED_SYS_STATE":
            st.landed_state = int(msg.landed_state)
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            st.statustext = (st.statustext + [(now, int(msg.severity), text.rstrip("\x00"))])[-50:]
        with self._subs_lock:
            subs = list(self._subs)
        for sub in subs:
            sub.offer(msg)
        for cb in list(self.callbacks):
            try:
                cb(msg)
            except Exception as exc:
                log.warning("message callback failed: %s", exc)

    def _is_autopilot(self, msg) -> bool:
        if self.target_system is not None and msg.get_srcSystem() != self.target_system:
            return False
        if self.target_component is not None and msg.get_srcComponent() != self.target_component:
            return False
        return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in NOT_VEHICLES

    def _discover(self, hb) -> None:
        st = self.state
        st.sysid, st.compid = hb.get_srcSystem(), hb.get_srcComponent()
        st.autopilot = {AUTOPILOT_PX4: "px4", AUTOPILOT_ARDUPILOT: "ardupilot"}.get(hb.autopilot, "other")
        st.vehicle_type = int(hb.type)
        if self._fixed_sysid is None:
            self.conn.mav.srcSystem = st.sysid  # we speak as a component of the vehicle's system
        self._discovered.set()
        self._send_heartbeat()  # announce ourselves at once rather than up to a second later

    # --- heartbeat -----------------------------------------------------------------------
    def _send_heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, mavlink.MAV_STATE_ACTIVE))

    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_hz
        next_t = clock.monotonic()
        while not clock.wait(self._stop, max(0.0, next_t - clock.monotonic())):
            self._send_heartbeat()
            next_t += period
            if next_t < clock.monotonic() - period:
                next_t = clock.monotonic()
