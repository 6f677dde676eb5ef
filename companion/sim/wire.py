"""The autopilot's end of one MAVLink link: a UDP socket plus seeded faults each way.

Like a PX4 SITL MAVLink instance, the autopilot binds a local port and answers whoever sent
to it last (the client connects with `udpout:127.0.0.1:PORT`); it can also be pointed at a
listening peer (`peer=(host, port)`, the client uses `udpin:0.0.0.0:PORT`), the way PX4 SITL
sends its onboard link to 14540 and its GCS link to 14550.
"""
from __future__ import annotations

import math
import socket
import threading
from dataclasses import dataclass

from companion.sim.faults import FaultyPipe, LinkFaults


def load_dialect():
    """The project's generated dialect (carries MISSION_CURRENT.mission_id and the opaque ids);
    pymavlink's bundled common dialect when that is not importable (those fields are then dropped)."""
    try:
        from companion.mavlink.dialect import mavlink as dialect  # type: ignore[attr-defined]
        return dialect
    except Exception:
        pass
    try:
        import companion.mavlink.dialect as pkg
        for name in ("dialect", "common", "module"):
            mod = getattr(pkg, name, None)
            if mod is not None and hasattr(mod, "MAVLink"):
                return mod
        if hasattr(pkg, "MAVLink"):
            return pkg
    except Exception:
        pass
    from pymavlink.dialects.v20 import common
    return common


@dataclass
class LinkStats:
    rx_frames: int = 0
    rx_bad: int = 0
    tx_frames: int = 0


class _Writer:
    """File-like sink that pymavlink's MAVLink.send() writes encoded frames into."""

    def __init__(self, link: "SimLink") -> None:
        self.link = link

    def write(self, data: bytes) -> None:
        self.link._outgoing(bytes(data))


class SimLink:
    """One UDP link of the simulated autopilot. Not thread-safe: only the autopilot thread uses it,
    except the fault/cut hooks, which take `lock`."""

    def __init__(self, name: str, *, port: int = 0, host: str = "127.0.0.1",
                 peer: tuple[str, int] | None = None, sysid: int = 1, compid: int = 1,
                 dialect=None) -> None:
        self.name = name
        self.lock = threading.Lock()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peer = peer
        self.fixed_peer = peer is not None
        self.dialect = dialect or load_dialect()
        self.mav = self.dialect.MAVLink(_Writer(self), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self._parser = self.dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._parser.robust_parsing = True
        self.to_peer = FaultyPipe()     # autopilot -> client
        self.from_peer = FaultyPipe()   # client -> autopilot
        self.stats = LinkStats()
        self.now = 0.0                  # wall-clock seconds since the autopilot started; set each tick
        self.last_rx = -math.inf        # time of the last good frame from the peer

    # --- test hooks -------------------------------------------------------------------
    def set_faults(self, *, to_peer: LinkFaults | None = None, from_peer: LinkFaults | None = None) -> None:
        with self.lock:
            if to_peer is not None:
                self.to_peer.set_faults(to_peer)
            if from_peer is not None:
                self.from_peer.set_faults(from_peer)

    def cut(self, duration: float = math.inf, *, start_in: float = 0.0) -> None:
        """Burst outage both ways from now + start_in for `duration` seconds (inf: until restore())."""
        with self.lock:
            a = self.now + start_in
            self.to_peer.add_outage(a, a + duration)
            self.from_peer.add_outage(a, a + duration)

    def restore(self) -> None:
        with self.lock:
            self.to_peer.clear_outages()
            self.from_peer.clear_outages()

    # --- used by the autopilot thread --------------------------------------------------
    def _outgoing(self, data: bytes) -> None:
        self.stats.tx_frames += 1
        with self.lock:
            self.to_peer.push(data, self.now)

    def send(self, msg) -> None:
        self.mav.send(msg)

    def receive(self) -> list:
        """Read the socket, pass datagrams through the inbound faults, return parsed messages."""
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not self.fixed_peer:
                self.peer = addr
            with self.lock:
                self.from_peer.push(data, self.now)
        with self.lock:
            datagrams = self.from_peer.due(self.now)
        msgs = []
        for data in datagrams:
            try:
                parsed = self._parser.parse_buffer(data) or []
            except Exception:            # pymavlink raises on some malformed input even when robust
                self.stats.rx_bad += 1
                continue
            for m in parsed:
                if m.get_type() == "BAD_DATA" or m.get_type() == "UNKNOWN" or m.get_type().startswith("UNKNOWN"):
                    self.stats.rx_bad += 1
                    continue
                self.stats.rx_frames += 1
                msgs.append(m)
        if msgs:
            self.last_rx = self.now
        return msgs

    def flush(self) -> None:
        with self.lock:
            datagrams = self.to_peer.due(self.now)
        if self.peer is None:
            return
        for data in datagrams:
            try:
                self.sock.sendto(data, self.peer)
            except OSError:
                pass                     # peer not listening yet: UDP, just lose it

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass
