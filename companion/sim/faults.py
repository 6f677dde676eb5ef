"""Seeded faults for one direction of a simulated link.

A `FaultyPipe` sits between a socket and a MAVLink parser. Every datagram (one MAVLink frame
each: the simulator and pymavlink send one frame per datagram) is pushed with the current time
and comes out of `due()` later, or never. All randomness comes from one `random.Random(seed)`,
so a test with a fixed seed sees the same losses on every run for the same traffic.
"""
from __future__ import annotations

import heapq
import itertools
import random
from dataclasses import dataclass, field


@dataclass
class LinkFaults:
    """What goes wrong on one direction of a link. Probabilities are per datagram."""

    drop: float = 0.0         # lost
    duplicate: float = 0.0    # delivered twice
    reorder: float = 0.0      # held back by `reorder_delay` so later datagrams overtake it
    reorder_delay: float = 0.05
    delay: float = 0.0        # fixed latency in seconds
    jitter: float = 0.0       # extra uniform latency in [0, jitter]
    corrupt: float = 0.0      # 1..3 random bytes overwritten (the frame's CRC then fails)
    seed: int = 0

    @property
    def clean(self) -> bool:
        return not (self.drop or self.duplicate or self.reorder or self.delay or self.jitter or self.corrupt)


@dataclass
class FaultyPipe:
    """One direction: push(data, now) in, due(now) out. Outages drop everything inside a window."""

    faults: LinkFaults = field(default_factory=LinkFaults)
    _queue: list = field(default_factory=list)
    _outages: list = field(default_factory=list)   # (start, end) windows, end may be inf
    _count: itertools.count = field(default_factory=itertools.count)
    delivered: int = 0
    dropped: int = 0

    def __post_init__(self) -> None:
        self._rng = random.Random(self.faults.seed)

    def set_faults(self, faults: LinkFaults) -> None:
        self.faults = faults
        self._rng = random.Random(faults.seed)

    def add_outage(self, start: float, end: float) -> None:
        self._outages.append((start, end))

    def clear_outages(self) -> None:
        self._outages.clear()

    def in_outage(self, now: float) -> bool:
        return any(a <= now < b for a, b in self._outages)

    def push(self, data: bytes, now: float) -> None:
        f, rng = self.faults, self._rng
        if self.in_outage(now):
            self.dropped += 1
            return
        if f.clean:
            self._put(now, data)
            return
        if f.drop and rng.random() < f.drop:
            self.dropped += 1
            return
        if f.corrupt and rng.random() < f.corrupt and data:
            buf = bytearray(data)
            for _ in range(rng.randint(1, 3)):
                buf[rng.randrange(len(buf))] = rng.randrange(256)
            data = bytes(buf)
        t = now + f.delay + (rng.uniform(0.0, f.jitter) if f.jitter else 0.0)
        if f.reorder and rng.random() < f.reorder:
            t += f.reorder_delay
        self._put(t, data)
        if f.duplicate and rng.random() < f.duplicate:
            self._put(t + 0.001, data)

    def _put(self, t: float, data: bytes) -> None:
        heapq.heappush(self._queue, (t, next(self._count), data))

    def due(self, now: float) -> list[bytes]:
        out = []
        while self._queue and self._queue[0][0] <= now:
            _, _, data = heapq.heappop(self._queue)
            if self.in_outage(now):      # an outage also swallows what was already in flight
                self.dropped += 1
                continue
            out.append(data)
        self.delivered += len(out)
        return out
