"""PX4's mission id: a CRC32 over the uploaded items, sent as MISSION_CURRENT.mission_id and
MISSION_COUNT/MISSION_ACK.opaque_id.

What PX4 does (src/modules/mavlink/mavlink_mission.cpp, crc32_for_mission_item, read via the
search tool): for every item as it arrives, in seq order, it fills a packed struct
{uint8 frame; uint16 command; uint8 autocontinue; float params[7]} from the received message
and continues `crc32part(bytes, len, crc)` starting from 0. `crc32part` is the NuttX/PX4
table CRC-32 (reflected polynomial 0xEDB88320) with no initial or final inversion, so it is
not zlib.crc32. With MISSION_ITEM_INT the struct's params[4], params[5] receive the int32 x, y
through a float view of the same memory: their bytes are the raw int32 bytes, which is what
we pack. This is the same ordering of fields as the MAVLink MISSION_CHECKSUM definition.
"""
from __future__ import annotations

import struct

_TABLE = []
for _n in range(256):
    _c = _n
    for _ in range(8):
        _c = (_c >> 1) ^ 0xEDB88320 if _c & 1 else _c >> 1
    _TABLE.append(_c)


def crc32part(data: bytes, crc: int = 0) -> int:
    """PX4/NuttX crc32part: table CRC-32 without pre/post inversion."""
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc & 0xFFFFFFFF


def item_bytes(msg, *, is_int: bool) -> bytes:
    """The 32 bytes PX4 feeds to the CRC for one received MISSION_ITEM(_INT) message."""
    head = struct.pack("<BHB4f", int(msg.frame), int(msg.command), int(msg.autocontinue),
                       msg.param1, msg.param2, msg.param3, msg.param4)
    xy = struct.pack("<ii", int(msg.x), int(msg.y)) if is_int else struct.pack("<ff", msg.x, msg.y)
    return head + xy + struct.pack("<f", msg.z)


def mission_crc(received: list[tuple[object, bool]]) -> int:
    """CRC over (message, is_int) pairs in seq order."""
    crc = 0
    for msg, is_int in received:
        crc = crc32part(item_bytes(msg, is_int=is_int), crc)
    return crc
