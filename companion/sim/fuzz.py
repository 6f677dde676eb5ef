"""Garbage for fuzzing a MAVLink client: random bytes, and well-formed messages (valid CRC)
whose fields hold absurd values (NaN, infinities, 1e30, extreme integers, random text)."""
from __future__ import annotations

import math
import random

# messages a companion parses: the ones worth filling with nonsense
TARGETS = ["HEARTBEAT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "MISSION_CURRENT", "MISSION_COUNT",
           "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_REQUEST_INT", "COMMAND_ACK", "PARAM_VALUE", "STATUSTEXT",
           "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "EXTENDED_SYS_STATE", "ATTITUDE", "SYS_STATUS",
           "POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"]

_INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
               "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
               "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}
_FLOATS = [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, -0.0, 3.4e38]


def random_bytes(rng: random.Random) -> bytes:
    """A datagram of noise; half the time it starts like a MAVLink 1 or 2 frame to reach deeper into parsers."""
    n = rng.randint(1, 280)
    data = bytearray(rng.getrandbits(8) for _ in range(n))
    if rng.random() < 0.5 and n > 10:
        data[0] = rng.choice((0xFD, 0xFE))
        data[1] = min(255, n - 10)
    return bytes(data)


def _value(rng: random.Random, ftype: str, length: int):
    if ftype == "char":
        return bytes(rng.randrange(256) for _ in range(length))
    if length:
        return [_value(rng, ftype, 0) for _ in range(length)]
    if ftype in ("float", "double"):
        return rng.choice(_FLOATS) if rng.random() < 0.7 else rng.uniform(-1e7, 1e7)
    lo, hi = _INT_RANGES.get(ftype, (0, 255))
    return rng.choice((lo, hi, 0, rng.randint(lo, hi)))


def absurd_message(rng: random.Random, mav, names: list[str] | None = None):
    """A message of a type from `names` (default TARGETS) built with mav's dialect, fields absurd."""
    dialect = __import__(type(mav).__module__, fromlist=["x"])
    name = rng.choice(names or TARGETS)
    cls = getattr(dialect, f"MAVLink_{name.lower()}_message")
    # array_lengths follows the wire order (ordered_fieldnames), fieldtypes the declared order
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = [_value(rng, ftype, lengths[name]) for name, ftype in zip(cls.fieldnames, cls.fieldtypes)]
    return cls(*args)
