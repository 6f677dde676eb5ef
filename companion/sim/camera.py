"""The autopilot's camera trigger (PX4 camera_trigger, ArduPilot AP_Camera), autopilot side.

Commands, from COMMAND_LONG or from mission items in AUTO:
  DO_SET_CAM_TRIGG_DIST (206): p1 distance m (0 stops), p3 = 1 shoot once now;
  DO_SET_CAM_TRIGG_INTERVAL (214): p1 cycle time ms (<= 0 stops);
  DO_DIGICAM_CONTROL (203): p5 = 1 shoots one photo;
  IMAGE_START_CAPTURE (2000): p2 interval s (0: one photo), p3 count (0: unlimited);
  IMAGE_STOP_CAPTURE (2001).
Each photo is recorded (`photos`: time, true NED position, image index) and announced as the
autopilots do: PX4 sends CAMERA_TRIGGER (time_usec, seq) and CAMERA_IMAGE_CAPTURED (position,
image_index); ArduPilot sends CAMERA_FEEDBACK (ardupilotmega; the project's dialect lacks it,
so it is packed here with its CRC extra computed from its field list).
"""
from __future__ import annotations

import math
import struct

CMD_TRIGG_DIST, CMD_TRIGG_INTERVAL, CMD_DIGICAM_CONTROL = 206, 214, 203
CMD_IMAGE_START, CMD_IMAGE_STOP = 2000, 2001
CAMERA_COMMANDS = {CMD_TRIGG_DIST, CMD_TRIGG_INTERVAL, CMD_DIGICAM_CONTROL, CMD_IMAGE_START, CMD_IMAGE_STOP}
RESULT_ACCEPTED, RESULT_DENIED = 0, 2


def _x25(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        t = (b ^ (crc & 0xFF)) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return crc


def crc_extra(name: str, fields: list[tuple[str, str]]) -> int:
    """MAVLink CRC extra from the message name and its (type, name) fields in wire order."""
    c = _x25((name + " ").encode())
    for t, n in fields:
        c = _x25((n + " ").encode(), _x25((t + " ").encode(), c))
    return (c & 0xFF) ^ (c >> 8)


# CAMERA_FEEDBACK (180), wire order (largest types first), no extensions sent
FEEDBACK_FIELDS = [("uint64_t", "time_usec"), ("int32_t", "lat"), ("int32_t", "lng"), ("float", "alt_msl"),
                   ("float", "alt_rel"), ("float", "roll"), ("float", "pitch"), ("float", "yaw"),
                   ("float", "foc_len"), ("uint16_t", "img_idx"), ("uint8_t", "target_system"),
                   ("uint8_t", "cam_idx"), ("uint8_t", "flags")]
FEEDBACK_CRC_EXTRA = crc_extra("CAMERA_FEEDBACK", FEEDBACK_FIELDS)
FEEDBACK_STRUCT = struct.Struct("<QiiffffffHBBB")


def feedback_message(dialect, **f):
    """A CAMERA_FEEDBACK message object the dialect's MAVLink.send() can pack."""
    base = dialect.MAVLink_message

    class CameraFeedback(base):
        id = 180
        msgname = "CAMERA_FEEDBACK"
        fieldnames = [n for _, n in FEEDBACK_FIELDS]

        def __init__(self) -> None:
            base.__init__(self, 180, "CAMERA_FEEDBACK")
            self._fieldnames = CameraFeedback.fieldnames
            for k, v in f.items():
                setattr(self, k, v)

        def pack(self, mav, force_mavlink1: bool = False) -> bytes:
            payload = FEEDBACK_STRUCT.pack(*(getattr(self, n) for n in self.fieldnames))
            return self._pack(mav, FEEDBACK_CRC_EXTRA, payload, force_mavlink1=force_mavlink1)

    return CameraFeedback()


class Camera:
    """Trigger logic; `shoot_cb(now, pos)` is called for every photo (the autopilot sends the
    messages). Distance mode measures the true ground track since the last photo."""

    def __init__(self) -> None:
        self.photos: list[tuple[float, tuple[float, float, float], int]] = []
        self.distance = 0.0
        self.interval = 0.0
        self.remaining = 0              # IMAGE_START_CAPTURE count left (-1: unlimited)
        self._last_pos: tuple | None = None
        self._next_t = math.inf
        self.commands: list[tuple[float, int, list]] = []     # what was asked, like PX4's vehicle_command

    def command(self, now: float, cmd: int, p: list[float], pos) -> int:
        if not all(math.isfinite(v) for v in p[:4]):
            return RESULT_DENIED
        self.commands.append((now, cmd, list(p)))
        if cmd == CMD_TRIGG_DIST:
            if p[0] < 0:
                return RESULT_DENIED
            self.distance = float(p[0])
            self._last_pos = tuple(pos)
            if p[2] == 1:
                self._shoot(now, pos)
        elif cmd == CMD_TRIGG_INTERVAL:
            self.interval = max(0.0, float(p[0]) / 1000.0)
            self.remaining = -1 if self.interval > 0 else 0
            self._next_t = now if self.interval > 0 else math.inf
        elif cmd == CMD_DIGICAM_CONTROL:
            if len(p) > 4 and p[4] == 1:
                self._shoot(now, pos)
        elif cmd == CMD_IMAGE_START:
            if p[1] < 0 or p[2] < 0:
                return RESULT_DENIED
            self.interval = float(p[1])
            n = int(p[2])
            if self.interval <= 0:
                self._shoot(now, pos)
                self.remaining = 0
                self._next_t = math.inf
            else:
                self.remaining = -1 if n == 0 else n
                self._next_t = now
        elif cmd == CMD_IMAGE_STOP:
            self.remaining = 0
            self.interval = 0.0
            self._next_t = math.inf
        return RESULT_ACCEPTED

    def update(self, now: float, pos) -> None:
        if self.distance > 0 and self._last_pos is not None:
            lp = self._last_pos
            if math.hypot(pos[0] - lp[0], pos[1] - lp[1]) >= self.distance:
                self._shoot(now, pos)
        if self.remaining != 0 and now >= self._next_t:
            self._shoot(now, pos)
            if self.remaining > 0:
                self.remaining -= 1
            self._next_t = self._next_t + self.interval if self.remaining != 0 else math.inf

    def _shoot(self, now: float, pos) -> None:
        self._last_pos = tuple(pos)
        self.photos.append((now, tuple(float(c) for c in pos), len(self.photos)))
        self.on_photo(now, pos, len(self.photos) - 1)

    def on_photo(self, now: float, pos, index: int) -> None:
        """Overridden / replaced by the autopilot to send the MAVLink messages."""
