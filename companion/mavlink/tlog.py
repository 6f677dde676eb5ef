"""Telemetry log (.tlog) writer: both directions, as QGroundControl and MAVProxy write them.

Each record is an 8-byte big-endian microseconds-since-epoch stamp followed by one raw
MAVLink frame; pymavlink reads the file back with mavutil.mavlink_connection(path).
pymavlink's own setup_logfile() writes nothing on UDP links and only what it receives, so
the link calls `record()` itself for every frame it sends and every frame it accepts.
"""
from __future__ import annotations

import struct
import threading

from companion import clock


class TlogWriter:
    def __init__(self, path):
        self.path = str(path)
        try:
            self._f = open(self.path, "wb")
        except OSError as exc:
            raise OSError(f"cannot write the telemetry log {self.path!r} ({exc.strerror}); "
                          "choose a writable path for --log.") from exc
        self._lock = threading.Lock()
        self.records = 0

    def record(self, frame: bytes, t: float | None = None) -> None:
        """Append one frame with its wall-clock time (now unless t is given)."""
        if not frame:
            return
        usec = int((clock.time() if t is None else t) * 1e6)
        with self._lock:
            if self._f is None:
                return
            self._f.write(struct.pack(">Q", usec) + bytes(frame))
            self.records += 1

    def flush(self) -> None:
        with self._lock:
            if self._f is not None:
                self._f.flush()

    def close(self) -> None:
        with self._lock:
            if self._f is not None:
                self._f.close()
                self._f = None
