"""A minimal ground station for tests and the demo: uploads a mission the way QGroundControl
does and switches modes like a pilot at the GCS.

Upload (QGC PlanManager): MISSION_COUNT (re-sent until the first request arrives), then every
MISSION_REQUEST_INT *or* legacy MISSION_REQUEST is answered with MISSION_ITEM_INT (QGC always
sends the INT form, ArduPilot accepts it), until MISSION_ACK. Item coordinates go out as
MissionItem.wire_xy() gives them: degrees * 1e7 for global frames.
"""
from __future__ import annotations

from dataclasses import dataclass

from companion import clock
from companion.mavlink.dialect import connect
from companion.mission.model import MissionItem


class GcsError(RuntimeError):
    pass


@dataclass
class UploadResult:
    result: int             # MAV_MISSION_RESULT from the vehicle's MISSION_ACK (0 accepted)
    opaque_id: int          # PX4: the new mission id (CRC32); 0 elsewhere
    requests: int           # item requests answered (> len(items) when the link lost some)
    legacy_requests: int    # of which were the legacy MISSION_REQUEST

    @property
    def accepted(self) -> bool:
        return self.result == 0


class Gcs:
    def __init__(self, url: str, *, sysid: int = 255, compid: int = 190, target_system: int = 1,
                 target_component: int = 1) -> None:
        self.conn = connect(url, source_system=sysid, source_component=compid)
        self.ts, self.tc = target_system, target_component

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "Gcs":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)   # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID

    def wait_heartbeat(self, timeout: float = 5.0):
        end = clock.monotonic() + timeout
        while clock.monotonic() < end:
            self.heartbeat()
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.3)
            if m is not None and m.get_srcSystem() == self.ts:
                return m
        raise GcsError(f"no heartbeat from system {self.ts} within {timeout:.0f} s")

    def upload(self, items: list[MissionItem], *, timeout: float = 20.0, retry: float = 1.0,
               mission_type: int = 0) -> UploadResult:
        """Upload items (seq is renumbered 0..n-1). Returns the vehicle's verdict; raises GcsError
        if the vehicle never finishes the transfer."""
        items = [it.with_seq(i) for i, it in enumerate(items)]
        self.heartbeat()
        end = clock.monotonic() + timeout
        send_count_at = 0.0
        requests = legacy = 0
        started = False
        last_seq, last_heard = -1, clock.monotonic()
        while clock.monotonic() < end:
            now = clock.monotonic()
            if not started and now >= send_count_at:
                self.conn.mav.mission_count_send(self.ts, self.tc, len(items), mission_type)
                send_count_at = now + retry
            elif started and last_seq >= 0 and now - last_heard > retry:
                # silence after an item: it or the vehicle's answer was lost; send it again (as QGC does)
                self._send_item(items[last_seq], mission_type)
                last_heard = now
            m = self.conn.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                                     blocking=True, timeout=0.1)
            if m is None or m.get_srcSystem() != self.ts:
                continue
            last_heard = clock.monotonic()
            if m.get_type() == "MISSION_ACK":
                if int(getattr(m, "mission_type", 0) or 0) != mission_type:
                    continue
                if not started and len(items) and m.type == 0:
                    continue             # a stale ACK from an earlier transfer
                return UploadResult(int(m.type), int(getattr(m, "opaque_id", 0) or 0), requests, legacy)
            started = True
            seq = int(m.seq)
            if not 0 <= seq < len(items):
                continue
            requests += 1
            legacy += m.get_type() == "MISSION_REQUEST"
            self._send_item(items[seq], mission_type)
            last_seq = seq
        raise GcsError(f"mission upload of {len(items)} items did not finish within {timeout:.0f} s")

    def _send_item(self, it: MissionItem, mission_type: int) -> None:
        x, y = it.wire_xy()
        self.conn.mav.mission_item_int_send(self.ts, self.tc, it.seq, it.frame, it.command, it.current,
                                            it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                            x, y, it.z, mission_type)

    def set_mode(self, custom_main: int, custom_sub: int = 0, *, timeout: float = 3.0) -> int:
        """MAV_CMD_DO_SET_MODE with the custom-mode flag; returns the COMMAND_ACK result."""
        return self.command(176, 1, custom_main, custom_sub, timeout=timeout)

    def command(self, cmd: int, *params: float, timeout: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        end = clock.monotonic() + timeout
        while clock.monotonic() < end:
            self.conn.mav.command_long_send(self.ts, self.tc, cmd, 0, *p)
            stop = min(end, clock.monotonic() + 0.5)
            while clock.monotonic() < stop:
                m = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
                if m is not None and int(m.command) == cmd:
                    return int(m.result)
        raise GcsError(f"no COMMAND_ACK for command {cmd} within {timeout:.0f} s")

    def wait_message(self, mtype, timeout: float = 3.0, pred=None):
        """Next message of type(s) mtype from the target (and satisfying pred), or None."""
        end = clock.monotonic() + timeout
        while clock.monotonic() < end:
            m = self.conn.recv_match(type=mtype, blocking=True, timeout=min(0.2, max(0.01, end - clock.monotonic())))
            if m is None or m.get_srcSystem() != self.ts:
                continue
            if pred is None or pred(m):
                return m
        return None

    def drain(self, seconds: float) -> dict[str, int]:
        """Read for `seconds`, return a count per message type."""
        seen: dict[str, int] = {}
        end = clock.monotonic() + seconds
        while clock.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is not None:
                seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
        return seen
