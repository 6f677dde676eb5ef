"""A scripted MAVLink autopilot with PX4 and ArduPilot Copter personalities.

It runs in its own thread with its own UDP sockets: an "onboard" link for the companion and
a "gcs" link for QGroundControl / MAVSDK / MAVProxy, like the separate MAVLink instances of
a SITL. Everything the companion relies on behaves as on the real autopilots (see
DESIGN.md and personality.py). The vehicle is vehicle.VehicleModel (airframe physics, estimator,
the autopilot's own position controller); AUTO flies the uploaded mission (auto_mission.py) and
the camera trigger answers camera commands (camera.py).

    with SimAutopilot("px4") as sim:
        url = f"udpout:127.0.0.1:{sim.port('onboard')}"   # the companion connects here
        ...
        sim.wait_for(lambda s: s.armed, timeout=10)

Test hooks: `pilot_set_mode()`, `link(name).cut()/set_faults()`, `setpoints` (every
SET_POSITION_TARGET_LOCAL_NED taken), `history` (flown path), `events`, `statustexts`.

Forwarding between the links (`forwarding`): what a companion sends that is not addressed to
the autopilot itself (its STATUSTEXT, its heartbeat) reaches the GCS link and the other way
round. PX4 does this only between MAVLink instances that both have forwarding on (the `-f`
of `mavlink start`, which PX4 SITL's px4-rc.mavlink gives both its GCS and its onboard
instance; MAV_x_FORWARD on a serial port, off by default on the companion's TELEM2); ArduPilot
always routes (MAVLink_routing: broadcasts to every link). `forwarding=False` is a PX4 with
it off. A failsafe shows in the heartbeat's system_status as MAV_STATE_CRITICAL until the
mode is changed again, as both autopilots report it.
"""
from __future__ import annotations

import collections
import inspect
import math
import random
import select
import threading
from dataclasses import dataclass

import numpy as np

from companion import clock
from companion.sim import personality as P
from companion.sim.auto_mission import AutoConfig, AutoMission
from companion.sim.camera import CAMERA_COMMANDS, Camera, feedback_message
from companion.sim.dynamics import Wind
from companion.sim.geo import ned_to_latlon
from companion.sim.mission_server import MissionServer
from companion.sim.vehicle import Limits, Target, VehicleModel
from companion.sim.wire import SimLink, load_dialect

# MAV_RESULT
RESULT_ACCEPTED, RESULT_TEMP_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED = 0, 1, 2, 3, 4

# MAV_CMD
CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_ARM_DISARM = 176, 400
CMD_DO_SET_MISSION_CURRENT = 224
HOME_DRIFT_AT_ARMING = np.array([0.011, 0.0, -0.01])   # NED metres (see the arming handler)
CMD_GET_MESSAGE_INTERVAL, CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 510, 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_MAGIC = 21196

# MAV_LANDED_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4

DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)   # PX4 SITL's default location, Zurich


@dataclass
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED the autopilot accepted."""

    t: float
    link: str
    type_mask: int
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw: float
    mode: str


@dataclass
class Sample:
    t: float
    position: np.ndarray
    velocity: np.ndarray
    mode: str
    armed: bool
    yaw: float = 0.0          # heading (rad) and body yaw rate (rad/s)
    yaw_rate: float = 0.0
    est_position: np.ndarray | None = None   # what the autopilot believes (its AUTO rules run on this)


class SimAutopilot:
    def __init__(self, autopilot: str = "px4", *, onboard_port: int = 0, gcs_port: int = 0,
                 onboard_peer: tuple[str, int] | None = None, gcs_peer: tuple[str, int] | None = None,
                 origin: tuple[float, float, float] = DEFAULT_ORIGIN, start_ned: tuple[float, float] = (0.0, 0.0),
                 params: dict[str, float] | None = None, speedup: float = 1.0, seed: int = 0,
                 position_noise: float = 0.0, wind: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 ekf_settle_s: float | None = None, sysid: int = 1, tick_hz: float = 100.0,
                 wind_speed: tuple[float, float, float] = (0.0, 0.0, 0.0), gust_std: float = 0.0,
                 forwarding: bool = True) -> None:
        self.personality = P.personality(autopilot)
        self.forwarding = forwarding or self.personality.name == "ardupilot"
        self.forwarded: list[tuple[float, str, str]] = []     # (t, from link, message type) passed across
        self.failsafe_active = False
        self.sysid = sysid
        self.compid = 1
        self.dialect = load_dialect()
        self.speedup = float(speedup)
        self.tick = 1.0 / tick_hz
        self._rng = random.Random(seed)
        self.position_noise = position_noise
        # EKF origin (lat, lon, ground altitude AMSL) = where the estimator started; the vehicle may
        # start some metres away from it (start_ned), so home != origin as on a real vehicle.
        self.origin = tuple(float(v) for v in origin)
        self.params: dict[str, float] = {k: float(v) for k, (v, _) in self.personality.params.items()}
        self.param_types = {k: t for k, (_, t) in self.personality.params.items()}
        for k, v in (params or {}).items():
            if k not in self.params:
                raise ValueError(f"{self.personality.name} has no parameter {k!r}")
            self.params[k] = float(v)
        # airframe + estimator + this autopilot's position controller, reading self.params live
        self.vehicle = VehicleModel(position=np.array([start_ned[0], start_ned[1], 0.0]),
                                    wind_accel=np.asarray(wind, float), autopilot=self.personality.name,
                                    params=self.params, seed=seed,
                                    wind=Wind(mean=wind_speed, gust_std=gust_std, seed=seed + 1))
        self.home_ned = self.vehicle.position.copy()
        self.camera = Camera()
        self.camera.on_photo = self._on_photo
        self.auto: AutoMission | None = None          # the mission being flown in AUTO
        self.vehicle_commands: list[tuple[float, int, list, int]] = []  # (t, cmd, params, item seq) AUTO issued
        self.mission_reached: list[tuple[float, int, np.ndarray]] = []  # (t, seq, true position) in AUTO
        self.ekf_settle_s = self.personality.ekf_settle_s if ekf_settle_s is None else ekf_settle_s
        self.links: dict[str, SimLink] = {
            "onboard": SimLink("onboard", port=onboard_port, peer=onboard_peer, sysid=sysid, dialect=self.dialect),
            "gcs": SimLink("gcs", port=gcs_port, peer=gcs_peer, sysid=sysid, dialect=self.dialect),
        }
        self._streams: dict[str, dict[int, list[float]]] = {}
        for name in self.links:
            rates = self.personality.streams_unasked.get(name, {})
            self._streams[name] = {mid: [1.0 / hz, 0.0] for mid, hz in rates.items() if hz > 0}
        self.mission = MissionServer(self)
        self._encoders: dict[str, tuple] = {}

        # vehicle state
        self.mode = self.personality.initial_mode
        self.armed = False
        self.arm_time = -math.inf
        self.landed_since = 0.0
        self.ekf_ready = self.ekf_settle_s <= 0
        self._hold_point: np.ndarray | None = None
        self._takeoff_alt: float | None = None      # ArduPilot guided takeoff / PX4 AUTO.TAKEOFF target (m up)
        self._takeoff_done = self.personality.name == "px4"
        self._rtl_phase = 0
        self._target: Target | None = None           # latest offboard/guided setpoint
        self._target_has_rates = False
        self._sp_times: collections.deque[float] = collections.deque(maxlen=64)
        self.last_setpoint_t = -math.inf
        self.guided_timed_out = False
        self._flew_since_arm = False
        self._rtl_alt_z = 0.0

        # records for tests / the demo
        self.setpoints: collections.deque[Setpoint] = collections.deque(maxlen=200_000)
        self.rejected_setpoints = 0
        self.history: collections.deque[Sample] = collections.deque(maxlen=200_000)
        self.events: list[tuple[float, str, str]] = []
        self.statustexts: list[tuple[float, int, str]] = []
        self.command_acks: list[tuple[float, int, int]] = []      # (t, command, result)
        self.peer_heartbeats: dict[str, float] = {}
        self.handler_errors: list[str] = []
        self.observers: list = []            # callables (sim, link_name, msg), e.g. to cut a link mid-download

        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0 = 0.0
        self.now = 0.0            # sim seconds since start
        self._last_hist = -math.inf
        self._ekf_announced = False
        self._step_dt = 0.0
        self._takeoff_xy: np.ndarray | None = None

    # ------------------------------------------------------------------ lifecycle
    def port(self, link: str = "onboard") -> int:
        return self.links[link].port

    def url(self, link: str = "onboard") -> str:
        """pymavlink connection string a client uses to reach this link."""
        return f"udpout:127.0.0.1:{self.links[link].port}"

    def link(self, name: str) -> SimLink:
        return self.links[name]

    def start(self) -> "SimAutopilot":
        self._t0 = clock.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"sim-{self.personality.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for l in self.links.values():
            l.close()

    def __enter__(self) -> "SimAutopilot":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ test hooks
    def pilot_set_mode(self, mode: str) -> None:
        """The pilot flips the mode switch on the RC (no MAVLink involved)."""
        with self._lock:
            self._set_mode(mode, source="pilot")

    def inject(self, link: str, data) -> None:
        """Send raw bytes or a message object to the peer of `link` as if the autopilot sent it
        (fuzzing the client); passes through that link's faults like everything else."""
        with self._lock:
            l = self.links[link]
            if isinstance(data, (bytes, bytearray)):
                l._outgoing(bytes(data))
            else:
                l.send(data)

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            self.params[name] = float(value)

    def set_wind(self, accel_ned: tuple[float, float, float]) -> None:
        with self._lock:
            self.vehicle.wind_accel = np.asarray(accel_ned, float)

    def set_mission(self, items) -> None:
        """Install a mission as if it had been uploaded (companion.mission.model.MissionItem list)."""
        with self._lock:
            self.mission.items = list(items)
            self.mission.current_seq = 0

    def step_sim(self, seconds: float, dt: float = 0.005) -> None:
        """Advance the simulation by `seconds` of simulated time without the real-time thread
        (tests and benches: no sockets read, no streams sent, no sleeping)."""
        with self._lock:
            for _ in range(max(1, int(round(seconds / dt)))):
                self._physics(dt)

    def snapshot(self) -> dict:
        with self._lock:
            return dict(t=self.now, mode=self.mode, armed=self.armed, landed=self.vehicle.landed,
                        position=self.vehicle.position.copy(), velocity=self.vehicle.velocity.copy(),
                        mission_count=self.mission.count, mission_id=self.mission.mission_id())

    def wait_for(self, pred, timeout: float, poll: float = 0.02) -> bool:
        """Wait until pred(self) is true (evaluated under the lock); False on timeout."""
        end = clock.monotonic() + timeout
        while clock.monotonic() < end:
            with self._lock:
                if pred(self):
                    return True
            clock.sleep(poll)
        with self._lock:
            return bool(pred(self))

    def events_of(self, kind: str) -> list[tuple[float, str, str]]:
        with self._lock:
            return [e for e in self.events if e[1] == kind]

    def photos(self) -> list[tuple[float, np.ndarray]]:
        """Every photo the camera took: (sim time, true NED position)."""
        with self._lock:
            return [(t, np.array(p)) for t, p, _ in self.camera.photos]

    def flown_path(self) -> np.ndarray:
        with self._lock:
            return np.array([[s.t, *s.position] for s in self.history]) if self.history else np.zeros((0, 4))

    # ------------------------------------------------------------------ geometry
    def home_global(self) -> tuple[float, float, float]:
        lat, lon = ned_to_latlon(self.home_ned[0], self.home_ned[1], self.origin[0], self.origin[1])
        return lat, lon, self.origin[2] - self.home_ned[2]

    def _global(self, pos: np.ndarray) -> tuple[float, float, float]:
        lat, lon = ned_to_latlon(pos[0], pos[1], self.origin[0], self.origin[1])
        return lat, lon, self.origin[2] - pos[2]

    def _limits(self) -> Limits:
        l = self.personality.limits(self.params)
        return Limits(xy_vel=l["xy_vel"], z_up=l["z_up"], z_dn=l["z_dn"], acc_xy=l["acc_xy"],
                      acc_up=l["acc_up"], acc_dn=l["acc_dn"])

    # ------------------------------------------------------------------ sending
    def msg(self, name: str, *args, **ext):
        """Build a message with the dialect's encoder; extension fields the dialect lacks are dropped."""
        enc = self._encoders.get(name)
        if enc is None:
            fn = getattr(self.links["onboard"].mav, name + "_encode")
            enc = (fn, set(inspect.signature(fn).parameters))
            self._encoders[name] = enc
        fn, names = enc
        return fn(*args, **{k: v for k, v in ext.items() if k in names})

    def send_to(self, link: SimLink, msg) -> None:
        if msg is not None:
            link.send(msg)

    def broadcast(self, msg) -> None:
        for l in self.links.values():
            l.send(msg)

    def statustext(self, text: str, severity: int = 6) -> None:
        self.statustexts.append((self.now, severity, text))
        self.broadcast(self.msg("statustext", severity, text.encode()[:50]))

    def _event(self, kind: str, detail: str) -> None:
        self.events.append((self.now, kind, detail))

    # ------------------------------------------------------------------ the loop
    def _run(self) -> None:
        socks = {l.sock: l for l in self.links.values()}
        last = clock.monotonic()
        while not self._stop.is_set():
            try:
                select.select(list(socks), [], [], clock.wall(self.tick))
            except (OSError, ValueError):
                break
            wall = clock.monotonic()
            with self._lock:
                elapsed = wall - self._t0
                for l in self.links.values():
                    l.now = elapsed
                dt_total = (wall - last) * self.speedup
                last = wall
                for l in self.links.values():
                    for m in l.receive():
                        self._forward(l, m)
                        self._dispatch(l, m)
                n = max(1, int(math.ceil(dt_total / 0.005)))
                for _ in range(n):
                    self._physics(dt_total / n)
                self.mission.tick(self.now)
                self._send_streams()
                for l in self.links.values():
                    l.flush()

    def _forward(self, src: SimLink, m) -> None:
        """Pass a message not addressed to the autopilot alone on to the other links (see the docstring)."""
        if not self.forwarding:
            return
        ts, tc = getattr(m, "target_system", None), getattr(m, "target_component", None)
        if ts == self.sysid and tc == self.compid:
            return                               # for the autopilot only
        buf = bytes(m.get_msgbuf())
        for l in self.links.values():
            if l is not src and l.peer is not None:
                l._outgoing(buf)
        if len(self.forwarded) < 100_000:
            self.forwarded.append((self.now, src.name, m.get_type()))

    def _dispatch(self, link: SimLink, m) -> None:
        try:
            self._handle(link, m)
        except Exception as e:    # garbage from a peer must never stop the autopilot
            self.handler_errors.append(f"{m.get_type()}: {type(e).__name__}: {e}")

    def _handle(self, link: SimLink, m) -> None:
        for obs in list(self.observers):     # test hooks see every message first (sim thread, under the lock)
            obs(self, link.name, m)
        t = m.get_type()
        if t == "HEARTBEAT":
            self.peer_heartbeats[link.name] = self.now
            return
        if t.startswith("MISSION_"):
            self.mission.handle(link, m)
            return
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(link, m)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(link, m)
        elif t == "SET_MODE":
            if int(m.target_system) == self.sysid:
                mode = self.personality.mode_from_custom(int(m.custom_mode))
                if mode is not None:
                    self._request_mode(mode, source=link.name)
        elif t == "PARAM_REQUEST_READ":
            self._on_param_read(link, m)
        elif t == "PARAM_REQUEST_LIST":
            if int(m.target_system) in (0, self.sysid):
                for i, name in enumerate(self.params):
                    self.send_to(link, self._param_value(name, i))
        elif t == "PARAM_SET":
            self._on_param_set(link, m)
        elif t == "REQUEST_DATA_STREAM":
            self._on_request_data_stream(link, m)

    # ------------------------------------------------------------------ setpoints
    def _on_setpoint(self, link: SimLink, m) -> None:
        if int(m.target_system) != self.sysid:
            return
        # only MAV_FRAME_LOCAL_NED is simulated (ArduPilot also takes body/offset frames)
        if int(m.coordinate_frame) != 1:
            self.rejected_setpoints += 1
            return
        mask = int(m.type_mask)
        pos = np.array([m.x, m.y, m.z], float)
        vel = np.array([m.vx, m.vy, m.vz], float)
        acc = np.array([m.afx, m.afy, m.afz], float)
        use_pos = [not (mask & b) for b in (1, 2, 4)]
        use_vel = [not (mask & b) for b in (8, 16, 32)]
        use_acc = [not (mask & b) for b in (64, 128, 256)]
        use_yaw = not (mask & 1024)
        used = np.concatenate([pos[use_pos], vel[use_vel], acc[use_acc]] + ([np.array([m.yaw])] if use_yaw else []))
        if not any(use_pos + use_vel + use_acc) or not np.all(np.isfinite(used)) or np.any(np.abs(used) > 1e6):
            self.rejected_setpoints += 1     # nothing usable, NaN/inf or absurd: ignored, as the autopilots do
            return
        tgt = Target(position=np.where(use_pos, pos, np.nan) if any(use_pos) else None,
                     velocity=np.where(use_vel, vel, 0.0) if any(use_vel) else None,
                     acceleration=np.where(use_acc, acc, 0.0) if any(use_acc) else None,
                     yaw=float(m.yaw) if use_yaw else None,
                     yaw_rate=float(m.yaw_rate) if not (mask & 2048) and math.isfinite(m.yaw_rate) else None)
        self._target = tgt
        self._target_has_rates = any(use_vel) or any(use_acc)
        self._sp_times.append(self.now)
        self.last_setpoint_t = self.now
        self.guided_timed_out = False
        self.setpoints.append(Setpoint(self.now, link.name, mask, pos, vel, acc, float(m.yaw), self.mode))

    def offboard_signal_ok(self) -> bool:
        """PX4: setpoints arrived within the last 0.5 s at >= 2 Hz (two in the last second)."""
        recent = [t for t in self._sp_times if self.now - t <= 1.0]
        return bool(recent) and self.now - recent[-1] <= 0.5 and len(recent) >= 2

    # ------------------------------------------------------------------ modes
    def _request_mode(self, mode: str, source: str) -> int:
        p = self.personality
        if mode == p.follow_mode and p.name == "px4" and not self.offboard_signal_ok():
            self.statustext("Switching to Offboard is currently not available", severity=4)
            return RESULT_TEMP_REJECTED
        self._set_mode(mode, source=source)
        return RESULT_ACCEPTED

    def _set_mode(self, mode: str, source: str) -> None:
        if mode not in self.personality.mode_names():
            raise ValueError(f"{self.personality.name} has no mode {mode!r}; modes: {self.personality.mode_names()}")
        if mode == self.mode:
            return
        old = self.mode
        self.mode = mode
        self.failsafe_active = False
        self._hold_point = None if self.vehicle.landed else self.vehicle.stopping_point()
        self._takeoff_xy = None
        self._rtl_phase = 0
        beh = self.personality.behaviour(mode)
        if beh == P.TAKEOFF and self._takeoff_alt is None:
            self._takeoff_alt = self.params.get("MIS_TAKEOFF_ALT", 2.5)
        if beh == P.FOLLOW:
            self.guided_timed_out = False
        self.auto = self._start_mission() if beh == P.MISSION else None
        self._event("mode", f"{old}->{mode} by {source}")

    # ------------------------------------------------------------------ commands
    def _on_command(self, link: SimLink, m) -> None:
        if int(m.target_system) not in (0, self.sysid) or int(m.target_component) not in (0, self.compid):
            return
        cmd = int(m.command)
        p = [m.param1, m.param2, m.param3, m.param4]
        if m.get_type() == "COMMAND_LONG":
            p += [m.param5, m.param6, m.param7]
        else:
            p += [m.x, m.y, m.z]
        self._after_ack: list = []
        result = self._command(link, cmd, p)
        self.command_acks.append((self.now, cmd, result))
        self.send_to(link, self.msg("command_ack", cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        for msg in self._after_ack:          # a requested message follows its COMMAND_ACK
            self.send_to(link, msg)

    def _command(self, link: SimLink, cmd: int, p: list[float]) -> int:
        ap = self.personality
        if cmd == CMD_DO_SET_MODE:
            if not all(math.isfinite(v) for v in p[:3]):
                return RESULT_DENIED
            mode = ap.mode_from_set_mode(p[0], p[1], p[2])
            if mode is None:
                return RESULT_UNSUPPORTED if ap.name == "px4" else RESULT_FAILED
            return self._request_mode(mode, source=link.name)
        if cmd == CMD_ARM_DISARM:
            return self._arm(p[0] == 1.0, force=p[1] == FORCE_MAGIC)
        if cmd == CMD_NAV_TAKEOFF:
            return self._takeoff(p[6])
        if cmd == CMD_NAV_LAND:
            self._set_mode("AUTO.LAND" if ap.name == "px4" else "LAND", source=link.name)
            return RESULT_ACCEPTED
        if cmd == CMD_NAV_RTL:
            self._set_mode("AUTO.RTL" if ap.name == "px4" else "RTL", source=link.name)
            return RESULT_ACCEPTED
        if cmd in CAMERA_COMMANDS:
            return self.camera.command(self.now, cmd, p, tuple(self.vehicle.position))
        if cmd == CMD_DO_SET_MISSION_CURRENT:
            if ap.name == "px4":
                return RESULT_UNSUPPORTED        # PX4 v1.17 SITL: takes only the MISSION_SET_CURRENT message
            if not math.isfinite(p[0]) or not self.mission.set_current(int(p[0])):
                return RESULT_DENIED
            self._after_ack.append(self.make_message(P.MISSION_CURRENT))
            return RESULT_ACCEPTED
        if cmd == CMD_REQUEST_MESSAGE:
            if not math.isfinite(p[0]):
                return RESULT_DENIED
            mid = int(p[0])
            if mid == P.GPS_GLOBAL_ORIGIN and not self.ekf_ready:
                return RESULT_FAILED         # ArduPilot: no EKF origin yet
            msg = self.make_message(mid)
            if msg is None:
                return RESULT_UNSUPPORTED
            self._after_ack.append(msg)
            return RESULT_ACCEPTED
        if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._after_ack.append(self.make_message(P.AUTOPILOT_VERSION))
            return RESULT_ACCEPTED
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return RESULT_DENIED
            mid, interval_us = int(p[0]), p[1]
            if self.make_message(mid) is None:
                return RESULT_UNSUPPORTED
            streams = self._streams[link.name]
            if interval_us < 0:
                streams.pop(mid, None)
            elif interval_us == 0:
                hz = ap.streams_unasked.get(link.name, {}).get(mid)
                if hz:
                    streams[mid] = [1.0 / hz, 0.0]
                else:
                    streams.pop(mid, None)
            else:
                streams[mid] = [max(interval_us * 1e-6, 0.002), 0.0]
            return RESULT_ACCEPTED
        if cmd == CMD_GET_MESSAGE_INTERVAL:
            if not math.isfinite(p[0]):
                return RESULT_DENIED
            mid = int(p[0])
            s = self._streams[link.name].get(mid)
            self._after_ack.append(self.msg("message_interval", mid, int(s[0] * 1e6) if s else -1))
            return RESULT_ACCEPTED
        return RESULT_UNSUPPORTED

    def _arm(self, arm: bool, force: bool) -> int:
        ap = self.personality
        if arm:
            if self.armed:
                return RESULT_ACCEPTED
            if ap.name == "ardupilot":
                if not self.ekf_ready and not force:
                    self.statustext("PreArm: Need Position Estimate", severity=2)
                    return RESULT_FAILED
                if self.mode in ("AUTO", "RTL", "LAND", "SMART_RTL", "CIRCLE") and not force:
                    self.statustext("Arm: Mode not armable", severity=2)
                    return RESULT_FAILED
            if not self.vehicle.landed:
                return RESULT_DENIED
            self.armed = True
            self.arm_time = self.now
            self.landed_since = self.now
            # both autopilots set home where they arm, from their estimate, which has drifted on
            # the ground since boot (barometer, GPS): on ArduPilot SITL home moved 1.1 cm north
            # and 1 cm up at arming, and its mission item 0 (home) with it; the same drift here
            self.home_ned = self.vehicle.est_position + (HOME_DRIFT_AT_ARMING if ap.name == "ardupilot" else 0.0)
            self._flew_since_arm = False
            self._takeoff_done = ap.name == "px4"
            self._event("armed", "")
            return RESULT_ACCEPTED
        if not self.armed:
            return RESULT_ACCEPTED
        if not self.vehicle.landed and not force:
            if ap.name == "px4":
                self.statustext("Disarming denied: not landed", severity=4)
                return RESULT_DENIED
            return RESULT_FAILED
        self._disarm("command")
        return RESULT_ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._takeoff_alt = None
        self._event("disarmed", why)

    def _takeoff(self, alt: float) -> int:
        ap = self.personality
        if not self.armed:
            return RESULT_FAILED if ap.name == "ardupilot" else RESULT_TEMP_REJECTED
        if ap.name == "ardupilot":
            if self.mode not in ("GUIDED", "LOITER", "POSHOLD", "ALT_HOLD") or not self.vehicle.landed:
                return RESULT_FAILED
            if not (math.isfinite(alt) and 0 < alt < 10000):
                return RESULT_FAILED
            self._takeoff_alt = float(alt)           # relative to home, m
            self._event("takeoff", f"{alt:.1f} m")
            return RESULT_ACCEPTED
        # PX4: param7 is AMSL; NaN = MIS_TAKEOFF_ALT above home
        rel = self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(alt) else alt - self.home_global()[2]
        self._takeoff_alt = max(1.0, float(rel))
        self._set_mode("AUTO.TAKEOFF", source="command")
        return RESULT_ACCEPTED

    # ------------------------------------------------------------------ params
    def _param_value(self, name: str, index: int):
        ptype = self.param_types[name]
        wire = self.personality.encode_param(self.params[name], ptype)
        return self.msg("param_value", name.encode(), wire, ptype, len(self.params), index)

    def _on_param_read(self, link: SimLink, m) -> None:
        if int(m.target_system) not in (0, self.sysid):
            return
        names = list(self.params)
        idx = int(m.param_index)
        if idx >= 0:
            if idx < len(names):
                self.send_to(link, self._param_value(names[idx], idx))
            return
        pid = m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
        pid = pid.rstrip("\x00")
        if pid in self.params:
            self.send_to(link, self._param_value(pid, names.index(pid)))

    def _on_param_set(self, link: SimLink, m) -> None:
        if int(m.target_system) not in (0, self.sysid):
            return
        pid = m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
        pid = pid.rstrip("\x00")
        if pid not in self.params:
            return
        value = self.personality.decode_param(float(m.param_value), self.param_types[pid])
        if math.isfinite(value):
            self.params[pid] = value
        self.broadcast(self._param_value(pid, list(self.params).index(pid)))

    def _on_request_data_stream(self, link: SimLink, m) -> None:
        if self.personality.name == "px4":
            return                             # PX4 ignores this deprecated message
        group = P.AP_STREAM_GROUPS.get(int(m.req_stream_id))
        if group is None:
            return
        streams = self._streams[link.name]
        rate = int(m.req_message_rate)
        for mid in group:
            if int(m.start_stop) and rate > 0:
                streams[mid] = [1.0 / rate, 0.0]
            else:
                streams.pop(mid, None)

    # ------------------------------------------------------------------ telemetry
    def make_message(self, mid: int):
        v = self.vehicle
        ap = self.personality
        tb = int(self.now * 1000) & 0xFFFFFFFF
        noise = (np.array([self._rng.gauss(0, self.position_noise) for _ in range(3)])
                 if self.position_noise else np.zeros(3))
        pos = v.est_position + noise          # telemetry reports what the estimator believes
        if mid == P.HEARTBEAT:
            status = 5 if self.failsafe_active else (4 if self.armed else 3)   # CRITICAL / ACTIVE / STANDBY
            return self.msg("heartbeat", P.TYPE_QUADROTOR, ap.autopilot, ap.base_mode(self.mode, self.armed),
                            ap.custom_mode(self.mode), status, 3)
        if mid == P.SYS_STATUS:
            sensors = 0x0020FC3F
            return self.msg("sys_status", sensors, sensors, sensors, 250, 16000, 1000, 90, 0, 0, 0, 0, 0, 0)
        if mid == P.GPS_RAW_INT:
            lat, lon, alt = self._global(pos)
            return self.msg("gps_raw_int", int(self.now * 1e6), 3 if self.ekf_ready else 1, int(lat * 1e7),
                            int(lon * 1e7), int(alt * 1000), 80, 120, 0, 0, 12)
        if mid == P.ATTITUDE:
            b = v.body                # the attitude is where the achieved thrust vector points
            up = max(-b.tz, 1e-6)
            roll = math.atan2(-b.tx * math.sin(v.yaw) + b.ty * math.cos(v.yaw), up)
            pitch = -math.atan2(b.tx * math.cos(v.yaw) + b.ty * math.sin(v.yaw), up)
            return self.msg("attitude", tb, roll, pitch, v.yaw, 0.0, 0.0, v.yaw_rate)
        if mid == P.LOCAL_POSITION_NED:
            return self.msg("local_position_ned", tb, *map(float, pos), *map(float, v.est_velocity))
        if mid == P.GLOBAL_POSITION_INT:
            lat, lon, alt = self._global(pos)
            rel = self.home_ned[2] - pos[2]
            hdg = int(math.degrees(v.yaw) % 360 * 100)
            return self.msg("global_position_int", tb, int(round(lat * 1e7)), int(round(lon * 1e7)),
                            int(alt * 1000), int(rel * 1000), *[int(c * 100) for c in v.est_velocity], hdg)
        if mid == P.MISSION_CURRENT:
            total = self.mission.count if self.mission.count else (0xFFFF if ap.name == "px4" else 0)
            if ap.name != "px4":
                total = max(0, self.mission.count - 1)   # ArduPilot: items excluding home
            return self.msg("mission_current", self.mission.current_seq, total=total, mission_state=0,
                            mission_mode=0, mission_id=self.mission.mission_id())
        if mid == P.GPS_GLOBAL_ORIGIN:
            if not self.ekf_ready:
                return None
            return self.msg("gps_global_origin", int(round(self.origin[0] * 1e7)), int(round(self.origin[1] * 1e7)),
                            int(round(self.origin[2] * 1000)), time_usec=int(self.now * 1e6))
        if mid == P.HOME_POSITION:
            if not self.ekf_ready:
                return None
            lat, lon, alt = self.home_global()
            return self.msg("home_position", int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                            *map(float, self.home_ned), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                            time_usec=int(self.now * 1e6))
        if mid == P.EXTENDED_SYS_STATE:
            return self.msg("extended_sys_state", 0, self._landed_state())
        if mid == P.POSITION_TARGET_LOCAL_NED:
            t = self._target
            if t is None:
                return None
            pz = t.position if t.position is not None else np.full(3, np.nan)
            vz = t.velocity if t.velocity is not None else np.zeros(3)
            az = t.acceleration if t.acceleration is not None else np.zeros(3)
            return self.msg("position_target_local_ned", tb, 1, 0, *map(float, pz), *map(float, vz),
                            *map(float, az), float(t.yaw or 0.0), 0.0)
        if mid == P.AUTOPILOT_VERSION:
            # MISSION_FLOAT|PARAM_FLOAT|MISSION_INT|COMMAND_INT|SET_POSITION_TARGET_LOCAL_NED|MAVLINK2|MISSION_RALLY/FENCE
            caps = 1 | 2 | 4 | 8 | 128 | 8192 | 65536 | 32768
            if ap.name == "px4":
                caps |= 2048   # PARAM_ENCODE_BYTEWISE
            else:
                caps |= 4096   # PARAM_ENCODE_C_CAST
            return self.msg("autopilot_version", caps, 0x010F0000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                            0, 0, self.sysid)
        return None

    def _landed_state(self) -> int:
        if self.vehicle.landed:
            return LANDED_ON_GROUND
        beh = self.personality.behaviour(self.mode)
        if beh == P.LAND or (beh == P.RTL and self._rtl_phase == 2):
            return LANDED_LANDING
        if beh == P.TAKEOFF:
            return LANDED_TAKEOFF
        return LANDED_IN_AIR

    def _send_streams(self) -> None:
        for name, streams in self._streams.items():
            link = self.links[name]
            for mid, slot in list(streams.items()):
                interval, due = slot
                if self.now >= due:
                    slot[1] = max(due + interval, self.now - interval)
                    msg = self.make_message(mid)
                    if msg is not None:
                        link.send(msg)

    def on_current_changed(self) -> None:
        """A set-current: a running AUTO mission goes on to the new item on the shortest path."""
        if self.personality.behaviour(self.mode) == P.MISSION:
            self.auto = self._start_mission()

    def on_mission_changed(self) -> None:
        # PX4 announces a new plan by streaming the new mission_id; ArduPilot only changes the count
        self.broadcast(self.make_message(P.MISSION_CURRENT))

    # ------------------------------------------------------------------ physics & rules
    def _physics(self, dt: float) -> None:
        self.now += dt
        ap = self.personality
        if not self.ekf_ready and self.now >= self.ekf_settle_s:
            self.ekf_ready = True
        if self.ekf_ready and not self._ekf_announced and ap.name == "ardupilot":
            self._ekf_announced = True
            self.statustext("EKF3 IMU0 is using GPS", severity=6)
        beh = ap.behaviour(self.mode)
        # PX4 offboard loss: COM_OF_LOSS_T without setpoints -> failsafe action COM_OBL_RC_ACT
        if ap.name == "px4" and beh == P.FOLLOW and self.now - self.last_setpoint_t > self.params["COM_OF_LOSS_T"]:
            action = P.PX4_OBL_ACTION.get(int(self.params["COM_OBL_RC_ACT"]), "POSCTL")
            self.statustext("Failsafe activated: offboard control lost", severity=2)
            self._event("failsafe", f"offboard lost -> {action}")
            self._set_mode(action, source="failsafe")
            self.failsafe_active = True
            beh = ap.behaviour(self.mode)
        # ArduPilot guided: velocity/acceleration targets time out after GUID_TIMEOUT -> stop
        if (ap.name == "ardupilot" and beh == P.FOLLOW and self._target_has_rates and not self.guided_timed_out
                and self.now - self.last_setpoint_t > self.params["GUID_TIMEOUT"]):
            self.guided_timed_out = True
            self._hold_point = self.vehicle.stopping_point()
            self._event("guided_timeout", "")
        self._step_dt = dt
        target = self._mode_target(beh)
        was_landed = self.vehicle.landed
        self.vehicle.step(dt, target, self._limits_for(beh), armed=self.armed)
        if self.vehicle.landed and not was_landed:
            self.landed_since = self.now
            self._event("landed", "")
        if was_landed and not self.vehicle.landed:
            self._flew_since_arm = True
            self._event("airborne", "")
        # auto-disarm: on the ground after a flight, or armed but never took off
        if self.armed and self.vehicle.landed:
            lim = ap.limits(self.params)
            wait = lim["disarm_landed_s"] if self._flew_since_arm else lim["disarm_preflight_s"]
            if wait > 0 and self.now - max(self.landed_since, self.arm_time) > wait:
                self._disarm("auto disarm on ground")
        self.camera.update(self.now, self.vehicle.position)
        if self.now - self._last_hist >= 0.05:
            self._last_hist = self.now
            self.history.append(Sample(self.now, self.vehicle.position.copy(), self.vehicle.velocity.copy(),
                                       self.mode, self.armed, self.vehicle.yaw, self.vehicle.yaw_rate,
                                       self.vehicle.est_position.copy()))

    def _limits_for(self, beh: str) -> Limits:
        lim = self._limits()
        l = self.personality.limits(self.params)
        if beh == P.TAKEOFF or (self._takeoff_alt is not None and not self._takeoff_done):
            lim.z_up = min(lim.z_up, l["takeoff_speed"])
        if beh == P.LAND or (beh == P.RTL and self._rtl_phase == 2):
            lim.z_dn = min(lim.z_dn, l["land_speed"])
        if beh == P.RTL:
            lim.xy_vel = min(lim.xy_vel, 5.0)
        return lim

    def _hold(self) -> Target | None:
        if self.vehicle.landed:
            return None
        if self._hold_point is None:
            self._hold_point = self.vehicle.stopping_point()
        return Target(position=self._hold_point.copy())

    def _mode_target(self, beh: str) -> Target | None:
        v = self.vehicle
        ap = self.personality
        if not self.armed:
            return None
        if beh == P.FOLLOW:
            if ap.name == "ardupilot":
                if self._takeoff_alt is not None and not self._takeoff_done:
                    goal = self.home_ned[2] - self._takeoff_alt
                    if v.position[2] <= goal + 0.1 and not v.landed:
                        self._takeoff_done = True
                        self._hold_point = np.array([v.position[0], v.position[1], goal])
                        self._event("takeoff_done", "")
                    else:
                        return Target(position=np.array([self.home_ned[0] if v.landed else v.position[0],
                                                         self.home_ned[1] if v.landed else v.position[1], goal]))
                if v.landed and not self._takeoff_done:
                    return None                   # GUIDED: leaves the ground only after NAV_TAKEOFF
                if self.guided_timed_out or self._target is None:
                    return self._hold()
                return self._target
            return self._target if self._target is not None else self._hold()
        if beh == P.HOLD:
            return self._hold()
        if beh == P.TAKEOFF:
            goal = self.home_ned[2] - (self._takeoff_alt or 2.5)
            if v.position[2] <= goal + 0.1 and not v.landed:
                self._takeoff_alt = None
                self._set_mode("AUTO.LOITER", source="takeoff complete")
                return self._hold()
            if v.landed or self._takeoff_xy is None:
                # climbs over the spot it took off from (does not drift off with the wind)
                self._takeoff_xy = (self.home_ned[:2] if v.landed else v.position[:2]).copy()
            xy = self._takeoff_xy
            return Target(position=np.array([xy[0], xy[1], goal]))
        if beh == P.LAND:
            if v.landed:
                return None
            if self._hold_point is None:
                self._hold_point = v.position.copy()
            return Target(position=np.array([self._hold_point[0], self._hold_point[1], np.nan]),
                          velocity=np.array([0.0, 0.0, 5.0]))
        if beh == P.MISSION:
            return self._mission_target()
        if beh == P.RTL:
            if v.landed:
                return None
            l = ap.limits(self.params)
            alt = self.home_ned[2] - max(l["rtl_alt"], self.home_ned[2] - v.position[2])
            if self._rtl_phase == 0:
                self._rtl_alt_z = alt
                self._rtl_phase = 1 if v.position[2] <= alt + 0.5 else 0
                if self._rtl_phase == 0:
                    return Target(position=np.array([v.position[0], v.position[1], alt]))
            if self._rtl_phase == 1:
                goal = np.array([self.home_ned[0], self.home_ned[1], self._rtl_alt_z])
                if np.linalg.norm(goal[:2] - v.position[:2]) < 0.5:
                    self._rtl_phase = 2
                else:
                    return Target(position=goal)
            return Target(position=np.array([self.home_ned[0], self.home_ned[1], np.nan]),
                          velocity=np.array([0.0, 0.0, 5.0]))
        return None

    # ------------------------------------------------------------------ AUTO mission
    def _start_mission(self) -> AutoMission | None:
        items = [it for it in self.mission.items if it.mission_type == 0]
        ap = self.personality
        start = self.mission.current_seq
        if ap.home_is_item0:
            start = max(1, start)              # ArduPilot: item 0 is home, AUTO starts at 1
        if start >= len(items):
            return None
        v = self.vehicle
        cfg = AutoConfig.from_params(ap.name, self.params)
        return AutoMission(items, self.origin, tuple(self.home_ned), cfg, start_index=start,
                           vehicle_pos=tuple(v.est_position), vehicle_vel=tuple(v.est_velocity), vehicle_yaw=v.yaw)

    def _mission_target(self) -> Target | None:
        v = self.vehicle
        a = self.auto
        if a is None:
            return self._hold()
        if v.landed and (a.landing or a.finished):
            return None
        pos, vel, acc = a.step(self._step_dt, tuple(v.est_position), tuple(v.est_velocity), v.landed)
        for act in a.actions:
            self._mission_action(act)
        a.actions.clear()
        if self.auto is not a:                # an action changed the mode
            return self._mode_target(self.personality.behaviour(self.mode))
        return Target(position=np.array(pos), velocity=np.array(vel), acceleration=np.array(acc),
                      yaw=a.yaw_sp, yaw_rate=a.yaw_rate_sp)

    def _mission_action(self, act: tuple) -> None:
        kind = act[0]
        if kind == "command":
            _, cmd, p, seq = act
            self.vehicle_commands.append((self.now, cmd, list(p), seq))
            self.camera.command(self.now, cmd, list(p), tuple(self.vehicle.position))
        elif kind == "reached":
            seq = act[1]
            self.mission_reached.append((self.now, seq, self.vehicle.position.copy()))
            self.broadcast(self.msg("mission_item_reached", seq))
            self.mission.current_seq = min(seq + 1, max(0, self.mission.count - 1))
            self.broadcast(self.make_message(P.MISSION_CURRENT))
        elif kind == "rtl":
            self.statustext("Mission finished, RTL" if self.personality.name == "px4" else "Reached command #RTL")
            self.vehicle_commands.append((self.now, 20, [0.0] * 7, self.auto.index if self.auto else -1))
            self._set_mode("AUTO.RTL" if self.personality.name == "px4" else "RTL", source="mission")
        elif kind == "done":
            self.statustext("Mission finished, loitering" if self.personality.name == "px4" else "Mission complete")

    def _on_photo(self, now: float, pos, index: int) -> None:
        lat, lon, alt = self._global(np.asarray(pos, float))
        rel = float(self.home_ned[2] - pos[2])
        if self.personality.name == "px4":
            self.broadcast(self.msg("camera_trigger", int(now * 1e6), index))
            self.broadcast(self.msg("camera_image_captured", int(now * 1000) & 0xFFFFFFFF, 0, 0,
                                    int(round(lat * 1e7)), int(round(lon * 1e7)), int(alt * 1000), int(rel * 1000),
                                    [1.0, 0.0, 0.0, 0.0], index, 1, b""))
        else:
            self.broadcast(feedback_message(self.dialect, time_usec=int(now * 1e6), lat=int(round(lat * 1e7)),
                                            lng=int(round(lon * 1e7)), alt_msl=float(alt), alt_rel=rel, roll=0.0,
                                            pitch=0.0, yaw=float(math.degrees(self.vehicle.yaw)), foc_len=0.0,
                                            img_idx=index, target_system=0, cam_idx=0, flags=0))
