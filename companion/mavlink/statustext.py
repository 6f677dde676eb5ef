"""STATUSTEXT from the companion's own component, so that the pilot's ground station shows it.

QGroundControl shows STATUSTEXT from every component of the vehicle's system; the companion
speaks as component 191 of the vehicle's system id (link.py). A text longer than the 50
characters one message holds is split the way MAVLink 2 allows: every chunk carries the same
non-zero `id` and its `chunk_seq` (0, 1, ...); all but the last fill the 50 characters, the
last is shorter (its NUL ends the text); cuts fall on spaces where they can. Rate limit: at most `burst` messages
at once and `rate_hz` on average (a token bucket); the same text again within `repeat_s` is
dropped, so a condition reported on every loop does not flood a radio link.
"""
from __future__ import annotations

import threading

from companion import clock

CHUNK = 50


def split_text(text: str, width: int = CHUNK) -> list[str]:
    """The chunks of one STATUSTEXT: all but the last exactly `width` characters (a full chunk has
    no NUL, so the receiver waits for more), the last shorter than `width` (its NUL ends the text;
    an empty last chunk when the text fills the chunks exactly). Cut at `width`, as the autopilots
    split their own texts: QGC and MAVProxy join the chunks of one id, so the text arrives as it
    was written (chunks cut at a space and padded showed as "current    one" in MAVProxy)."""
    data = " ".join(text.split())
    out = [data[i:i + width] for i in range(0, len(data) - len(data) % width, width)]
    out.append(data[len(data) - len(data) % width:])
    return out


class StatusTexts:
    def __init__(self, link, *, rate_hz: float = 2.0, burst: int = 6, repeat_s: float = 5.0):
        self.link = link
        self.rate_hz, self.burst, self.repeat_s = rate_hz, burst, repeat_s
        self._tokens = float(burst)
        self._t = clock.monotonic()
        self._last: dict[str, float] = {}
        self._id = 0
        self._lock = threading.Lock()
        self.sent: list[tuple[int, str]] = []     # (severity, text) of every text sent, for the report
        self.dropped = 0

    def send(self, text: str, severity: int = 6) -> bool:
        """Send `text` (MAV_SEVERITY `severity`); False if the rate limit dropped it."""
        chunks = split_text(text)
        now = clock.monotonic()
        with self._lock:
            self._tokens = min(float(self.burst), self._tokens + (now - self._t) * self.rate_hz)
            self._t = now
            if now - self._last.get(text, -1e9) < self.repeat_s or self._tokens < len(chunks):
                self.dropped += 1
                return False
            self._tokens -= len(chunks)
            self._last[text] = now
            if len(chunks) > 1:
                self._id = self._id % 65535 + 1
            tid = self._id if len(chunks) > 1 else 0
            self.sent.append((severity, text))
        mav = self.link.mav
        for i, c in enumerate(chunks):
            self.link.send(mav.statustext_encode(severity, c.encode("ascii", "replace"), id=tid, chunk_seq=i))
        return True
