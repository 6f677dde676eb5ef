"""One entry point for every file a user names: a flight log or a mission file, told apart by
content. It sits above both log readers and the mission-file reader, so none of them imports
another (the .tlog and ULog readers share only companion.logs.flightlog)."""
from __future__ import annotations

import os
from pathlib import Path

from companion.logs.flightlog import FlightLog, LogError
from companion.logs.tlog_reader import read_tlog
from companion.mission import files
from companion.mission.fileio import read_head
from companion.mission.model import Mission


def read_log(path: str | os.PathLike, *, segment: int | None = None) -> FlightLog:
    """Read a .tlog or PX4 .ulg (decided by content). Raises LogError when nothing usable is in it."""
    p = Path(path)
    head = read_head(p, 16, LogError, "give a .tlog or .ulg file")
    if not head:
        raise LogError(f"{p} is empty; the recording stopped before anything was written, use another log.")
    if head.lstrip(b"\xef\xbb\xbf \t\r\n")[:1] in (b"{", b"[") or head.upper().startswith(b"QGC WPL"):
        raise LogError(f"{p} is a mission file, not a flight log; plan it with 'companion plan {p.name}'.")
    if head.startswith(files.ULOG_MAGIC):
        from companion.logs.ulog_reader import read_ulog  # needs pyulog, only for .ulg
        return read_ulog(p)
    return read_tlog(p, segment=segment)


def read_mission(path: str | os.PathLike) -> Mission:
    """The mission in a .plan, WPL 110 file, .tlog or .ulg (format taken from the content)."""
    if files.sniff_format(path) in ("tlog", "ulog"):
        return read_log(path).require_mission()
    return files.read_mission(path)


__all__ = ["read_log", "read_mission", "LogError", "FlightLog"]
