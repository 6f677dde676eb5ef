"""Mission files in and out: QGroundControl .plan and "QGC WPL 110" text files.

`read_mission(path)` decides the format from the content (not only the extension) and
returns a `companion.mission.model.Mission` whose items are those the file holds, in its own
convention: a WPL file written for ArduPilot keeps its item 0 (home); a .plan never holds
home among its items (QGC keeps it in plannedHomePosition). `Mission.home` is set in both
cases. `for_autopilot(mission, autopilot)` turns either into what a ground station uploads
to PX4 (no home item) or ArduPilot (home as item 0), as QGC and MAVSDK do.

Every file a user can get wrong is refused with `MissionFileError`, one sentence that says
what was wrong and what to do. Logs (.tlog, .ulg) are recognised by `sniff_format` but read
above this module, by companion.logs.reader, which takes "a mission file or a log" alike.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import replace
from pathlib import Path

from companion.mission.fileio import read_head
from companion.mission.model import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    GLOBAL_FRAMES,
    Mission,
    MissionItem,
)

MAV_CMD_NAV_WAYPOINT = 16
WPL_HEADER = "QGC WPL 110"
PLAN_FILE_VERSION = 1      # top-level "version" QGC and MAVSDK accept
PLAN_MISSION_VERSION = 2   # mission "version" QGC >= 3.2 writes and MAVSDK accepts
MAX_FILE_BYTES = 64 * 1024 * 1024  # a mission file is kilobytes; refuse to slurp a disk image
ULOG_MAGIC = b"ULog\x01\x12\x35"

# ComplexItems QGC stores with their expansion (TransectStyleComplexItem.Items)
_TRANSECT_TYPES = {"survey", "corridorscan"}
# ComplexItems QGC re-computes on load and never writes expanded into the file
_UNEXPANDED_TYPES = {"structurescan": "structure scan", "fwlandingpattern": "fixed-wing landing pattern",
                     "vtollandingpattern": "VTOL landing pattern"}


class MissionFileError(ValueError):
    """A mission file that cannot be used; the message says what was wrong and what to do."""


# ---------------------------------------------------------------- dispatch

def sniff_format(path: str | os.PathLike) -> str:
    """'plan', 'wpl', 'tlog' or 'ulog', decided from the first bytes of the file."""
    p = Path(path)
    head = read_head(p, 4096, MissionFileError,
                     "give a mission file (.plan, .txt/.waypoints) or a log (.tlog, .ulg)")
    if not head:
        raise MissionFileError(f"{p} is empty; save the mission again from the ground station.")
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    text = head.lstrip(b"\xef\xbb\xbf").lstrip()
    if text[:1] in (b"{", b"["):  # JSON: the plan reader says precisely what is wrong with it
        return "plan"
    if text.upper().startswith(b"QGC WPL"):
        return "wpl"
    if _looks_like_tlog(head):
        return "tlog"
    ext = p.suffix.lower()
    if ext == ".tlog":
        return "tlog"  # logread gives the precise complaint about a damaged log
    raise MissionFileError(f"{p} is neither a QGroundControl .plan, a 'QGC WPL 110' file, a .tlog nor a "
                           "PX4 .ulg; export the mission from QGroundControl or Mission Planner.")


def _looks_like_tlog(head: bytes) -> bool:
    # an 8-byte big-endian microsecond stamp between 2000 and 2100, then a MAVLink 1/2 start byte
    if len(head) < 9:
        return False
    usec = int.from_bytes(head[:8], "big")
    return 946_684_800_000_000 <= usec <= 4_102_444_800_000_000 and head[8] in (0xFE, 0xFD)


def read_mission(path: str | os.PathLike) -> Mission:
    """The mission in a .plan or WPL 110 file (format taken from the content)."""
    kind = sniff_format(path)
    if kind in ("tlog", "ulog"):
        raise MissionFileError(f"{path} is a flight log ({kind}), not a mission file; its mission is read by "
                               "companion.logs.reader.read_mission ('companion plan' takes either).")
    size = os.path.getsize(path)
    if size > MAX_FILE_BYTES:
        raise MissionFileError(f"{path} is {size / 2**20:.0f} MiB, far too big for a mission file; "
                               "check that it is the right file.")
    raw = Path(path).read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise MissionFileError(f"{path} is not UTF-8 text (bad byte at offset {e.start}); "
                               "save it again from the ground station.") from None
    if kind == "plan":
        return parse_plan(text, source=str(path))
    return parse_wpl(text, source=str(path))


# ---------------------------------------------------------------- QGC .plan

def parse_plan(text: str, *, source: str = "<plan>") -> Mission:
    """A QGroundControl .plan (JSON, fileType 'Plan', mission version 2)."""
    try:
        root = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionFileError(f"{source} is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg}); "
                               "save the plan again from QGroundControl.") from None
    if not isinstance(root, dict):
        raise MissionFileError(f"{source} holds JSON but not a QGroundControl plan object; "
                               "give a .plan saved by QGroundControl.")
    file_type = root.get("fileType")
    if file_type == "Mission":
        raise MissionFileError(f"{source} is an old QGroundControl .mission file; open it in QGroundControl "
                               "and save it as a .plan.")
    if file_type != "Plan":
        raise MissionFileError(f"{source} has fileType {file_type!r}, not 'Plan'; give a .plan saved by "
                               "QGroundControl.")
    version = root.get("version")
    if version != PLAN_FILE_VERSION:
        raise MissionFileError(f"{source} is a .plan of file version {version!r}, this reader supports version "
                               f"{PLAN_FILE_VERSION}; save it again with a current QGroundControl.")
    mission = root.get("mission")
    if mission is None:
        raise MissionFileError(f"{source} holds no mission (only geofence/rally data); add mission items "
                               "in QGroundControl and save the plan again.")
    if not isinstance(mission, dict):
        raise MissionFileError(f"{source}: 'mission' is not an object; save the plan again from QGroundControl.")
    mversion = mission.get("version")
    if mversion != PLAN_MISSION_VERSION:
        raise MissionFileError(f"{source} has mission version {mversion!r}, this reader supports mission version "
                               f"{PLAN_MISSION_VERSION} only; open and save it with a current QGroundControl.")
    entries = mission.get("items")
    if not isinstance(entries, list):
        raise MissionFileError(f"{source}: the mission has no 'items' list; save the plan again from QGroundControl.")

    items: list[MissionItem] = []
    for i, entry in enumerate(entries):
        where = f"{source}: mission item {i + 1}"
        if not isinstance(entry, dict):
            raise MissionFileError(f"{where} is not an object; save the plan again from QGroundControl.")
        kind = entry.get("type")
        if kind == "SimpleItem":
            items.append(_simple_item(entry, where))
        elif kind == "ComplexItem":
            items.extend(_complex_items(entry, where))
        else:
            raise MissionFileError(f"{where} has type {kind!r}, expected 'SimpleItem' or 'ComplexItem'; "
                                   "save the plan again from QGroundControl.")
    items = [replace(it, seq=n, current=1 if n == 0 else 0) for n, it in enumerate(items)]
    return Mission(items=items, home=_planned_home(mission.get("plannedHomePosition"), source), source=source,
                   fence=_geofence(root.get("geoFence"), source), rally=_rally(root.get("rallyPoints"), source))


def _latlon(v, where: str) -> tuple[float, float]:
    if not (isinstance(v, list) and len(v) >= 2 and all(isinstance(c, (int, float)) for c in v[:2])
            and -90 <= v[0] <= 90 and -180 <= v[1] <= 180):
        raise MissionFileError(f"{where} has no valid [latitude, longitude]; fix the geofence in QGroundControl.")
    return float(v[0]), float(v[1])


def _geofence(fence, source: str) -> list[MissionItem]:
    """QGC's geoFence (polygons, circles) as MISSION_TYPE_FENCE items, as QGC uploads them."""
    if fence is None:
        return []
    if not isinstance(fence, dict):
        raise MissionFileError(f"{source}: 'geoFence' is not an object; save the plan again from QGroundControl.")
    items: list[MissionItem] = []
    for k, poly in enumerate(fence.get("polygons") or []):
        where = f"{source}: geofence polygon {k + 1}"
        pts = poly.get("polygon") if isinstance(poly, dict) else None
        if not isinstance(pts, list) or len(pts) < 3:
            raise MissionFileError(f"{where} has fewer than 3 vertices; fix the geofence in QGroundControl.")
        cmd = 5001 if poly.get("inclusion", True) else 5002
        for v in pts:
            lat, lon = _latlon(v, where)
            items.append(MissionItem(len(items), FRAME_GLOBAL, cmd, param1=float(len(pts)), x=lat, y=lon,
                                     mission_type=1))
    for k, circ in enumerate(fence.get("circles") or []):
        where = f"{source}: geofence circle {k + 1}"
        c = circ.get("circle") if isinstance(circ, dict) else None
        r = c.get("radius") if isinstance(c, dict) else None
        if not isinstance(r, (int, float)) or not r > 0:
            raise MissionFileError(f"{where} has no radius > 0; fix the geofence in QGroundControl.")
        lat, lon = _latlon(c.get("center"), where)
        items.append(MissionItem(len(items), FRAME_GLOBAL, 5003 if circ.get("inclusion", True) else 5004,
                                 param1=float(r), x=lat, y=lon, mission_type=1))
    return items


def _rally(rally, source: str) -> list[MissionItem]:
    if not isinstance(rally, dict):
        return []
    out = []
    for k, v in enumerate(rally.get("points") or []):
        lat, lon = _latlon(v, f"{source}: rally point {k + 1}")
        alt = float(v[2]) if len(v) > 2 and isinstance(v[2], (int, float)) else 0.0
        out.append(MissionItem(len(out), 3, 5100, x=lat, y=lon, z=alt, mission_type=2))
    return out


def _simple_item(entry: dict, where: str) -> MissionItem:
    missing = [k for k in ("command", "frame", "params") if k not in entry]
    if missing:
        raise MissionFileError(f"{where} lacks {', '.join(missing)}; save the plan again from QGroundControl.")
    command, frame, params = entry["command"], entry["frame"], entry["params"]
    if not _is_int(command) or not 0 <= command <= 65535:
        raise MissionFileError(f"{where} has command {command!r}, not a MAV_CMD number; fix the item in QGroundControl.")
    if not _is_int(frame) or not 0 <= frame <= 255:
        raise MissionFileError(f"{where} has frame {frame!r}, not a MAV_FRAME number; fix the item in QGroundControl.")
    if not isinstance(params, list) or len(params) != 7:
        raise MissionFileError(f"{where} has params {params!r}, expected a list of 7 numbers (null for unused); "
                               "save the plan again from QGroundControl.")
    values = []
    for k, v in enumerate(params):
        if v is None:
            values.append(math.nan)  # QGC writes NaN ("use the default") as null
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            values.append(float(v))
        else:
            raise MissionFileError(f"{where}: param{k + 1} is {v!r}, not a number; fix the item in QGroundControl.")
    auto = entry.get("autoContinue", True)
    item = MissionItem(seq=0, frame=int(frame), command=int(command), param1=values[0], param2=values[1],
                       param3=values[2], param4=values[3], x=values[4], y=values[5], z=values[6],
                       autocontinue=1 if auto else 0)
    _check_coordinates(item, where)
    return item


def _complex_items(entry: dict, where: str) -> list[MissionItem]:
    ctype = str(entry.get("complexItemType", ""))
    key = ctype.lower()
    if key in _TRANSECT_TYPES:
        transect = entry.get("TransectStyleComplexItem")
        sub = transect.get("Items") if isinstance(transect, dict) else None
        if not isinstance(sub, list) or not sub:
            raise MissionFileError(f"{where} is a {ctype} without its expanded waypoints "
                                   "(TransectStyleComplexItem.Items); open the plan in a current QGroundControl "
                                   "and save it again.")
        out = []
        for j, s in enumerate(sub):
            if not isinstance(s, dict) or s.get("type", "SimpleItem") != "SimpleItem":
                raise MissionFileError(f"{where} ({ctype}), sub-item {j + 1} is not a SimpleItem; "
                                       "save the plan again from QGroundControl.")
            out.append(_simple_item(s, f"{where} ({ctype}) sub-item {j + 1}"))
        return out
    if key in _UNEXPANDED_TYPES:
        raise MissionFileError(f"{where} is a {_UNEXPANDED_TYPES[key]}, whose waypoints QGroundControl computes "
                               "and does not store in the .plan; upload the plan with QGroundControl and read the "
                               "mission back from the vehicle (or from its .tlog).")
    raise MissionFileError(f"{where} is a ComplexItem of type {ctype!r}, which this reader does not know; "
                           "replace it by simple waypoints in QGroundControl.")


def _planned_home(value, source: str) -> tuple[float, float, float] | None:
    if value is None:
        return None
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise MissionFileError(f"{source}: plannedHomePosition is {value!r}, expected [lat, lon, alt]; "
                               "set the planned home in QGroundControl and save again.")
    lat, lon, alt = (float(v) for v in value)
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise MissionFileError(f"{source}: plannedHomePosition {lat}, {lon} is not a latitude/longitude; "
                               "set the planned home in QGroundControl and save again.")
    return lat, lon, alt


# ---------------------------------------------------------------- QGC WPL 110

def parse_wpl(text: str, *, source: str = "<wpl>") -> Mission:
    """A 'QGC WPL 110' file: tab-separated INDEX CURRENT FRAME CMD P1..P4 LAT LON ALT AUTOCONTINUE.

    Item 0 is taken for home (ArduPilot / Mission Planner / QGC style) when it is a
    NAV_WAYPOINT in MAV_FRAME_GLOBAL at a real position; it then stays item 0 and also
    becomes `Mission.home`. Otherwise (PX4 style) the first line is the first real item.
    """
    lines = text.splitlines()
    header = lines[0].strip() if lines else ""
    if header != WPL_HEADER:
        if header.upper().startswith("QGC WPL"):
            raise MissionFileError(f"{source} is '{header}', this reader supports '{WPL_HEADER}' only; "
                                   "save the mission again from Mission Planner or QGroundControl.")
        raise MissionFileError(f"{source} does not start with '{WPL_HEADER}'; give a waypoint file saved by "
                               "Mission Planner, MAVProxy or QGroundControl.")
    items: list[MissionItem] = []
    first_index = None
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.strip().split("\t")
        if len(fields) == 1:  # some editors turn tabs into spaces
            fields = line.split()
        if len(fields) != 12:
            raise MissionFileError(f"{source} line {lineno} has {len(fields)} fields, expected 12 (INDEX CURRENT FRAME "
                                   "CMD P1 P2 P3 P4 LAT LON ALT AUTOCONTINUE); fix or remove that line.")
        where = f"{source} line {lineno}"
        index, current, frame, command = (_wpl_int(f, name, where) for f, name in
                                          zip(fields[:4], ("INDEX", "CURRENT", "FRAME", "CMD")))
        p1, p2, p3, p4, x, y, z = (_wpl_float(f, name, where) for f, name in
                                   zip(fields[4:11], ("P1", "P2", "P3", "P4", "LAT", "LON", "ALT")))
        auto = _wpl_int(fields[11], "AUTOCONTINUE", where)
        if first_index is None:
            first_index = index
        expected = first_index + len(items)
        if index != expected:
            raise MissionFileError(f"{where} has index {index} where {expected} was expected; lines are missing or "
                                   "out of order, renumber them or save the mission again.")
        if not 0 <= command <= 65535 or not 0 <= frame <= 255:
            raise MissionFileError(f"{where} has frame {frame} / command {command} outside MAVLink's range; "
                                   "fix that line.")
        item = MissionItem(seq=len(items), frame=frame, command=command, param1=p1, param2=p2, param3=p3,
                           param4=p4, x=x, y=y, z=z, current=1 if current else 0, autocontinue=1 if auto else 0)
        _check_coordinates(item, where)
        items.append(item)
    if not items:
        raise MissionFileError(f"{source} has the header but no mission items; add waypoints and save again.")
    home = None
    if is_home_item(items[0]):
        h = items[0]
        home = (h.x, h.y, h.z)
    return Mission(items=items, home=home, source=source)


def _wpl_int(field: str, name: str, where: str) -> int:
    try:
        return int(field)
    except ValueError:
        try:  # some writers print integers as 3.000000
            v = float(field)
        except ValueError:
            v = math.nan
        if v.is_integer():
            return int(v)
        raise MissionFileError(f"{where}: {name} is {field!r}, not an integer; fix that line.") from None


def _wpl_float(field: str, name: str, where: str) -> float:
    try:
        return float(field)
    except ValueError:
        raise MissionFileError(f"{where}: {name} is {field!r}, not a number; fix that line.") from None


# ---------------------------------------------------------------- shared checks and conversions

def _is_int(v) -> bool:
    return (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, float) and v.is_integer())


def _check_coordinates(item: MissionItem, where: str) -> None:
    if item.frame not in GLOBAL_FRAMES:
        return
    lat, lon = item.x, item.y
    # NaN lat/lon means "current position" for some commands; only real numbers are checked
    if (not math.isnan(lat) and not -90 <= lat <= 90) or (not math.isnan(lon) and not -180 <= lon <= 180):
        raise MissionFileError(f"{where} has latitude {lat}, longitude {lon}, which is not a position on Earth; "
                               "fix the item's coordinates.")
    if math.isinf(item.z):
        raise MissionFileError(f"{where} has an infinite altitude; fix the item's altitude.")


def is_home_item(item: MissionItem) -> bool:
    """True for an ArduPilot-style home entry: item 0, NAV_WAYPOINT, absolute-altitude global frame, real position."""
    return (item.seq == 0 and item.command == MAV_CMD_NAV_WAYPOINT and item.frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT)
            and not (math.isnan(item.x) or math.isnan(item.y)) and (item.x, item.y) != (0.0, 0.0))


def for_autopilot(mission: Mission, autopilot: str) -> Mission:
    """The items a ground station uploads: PX4 without a home item, ArduPilot with home as item 0.

    ArduPilot overwrites item 0 with its own home, but still expects it to be sent; when the
    file has no home item, it is made from `mission.home` (MAVSDK does the same).
    """
    ap = autopilot.lower()
    items = list(mission.items)
    has_home = bool(items) and is_home_item(items[0])
    if ap == "px4":
        if has_home:
            items = items[1:]
    elif ap == "ardupilot":
        if not has_home:
            if mission.home is None:
                raise MissionFileError(f"{mission.source or 'the mission'} has no home position, which ArduPilot "
                                       "needs as item 0; set a planned home in the ground station and save again.")
            lat, lon, alt = mission.home
            items = [MissionItem(seq=0, frame=FRAME_GLOBAL, command=MAV_CMD_NAV_WAYPOINT, x=lat, y=lon, z=alt)] + items
    else:
        raise ValueError(f"autopilot must be 'px4' or 'ardupilot', not {autopilot!r}")
    items = [replace(it, seq=n, current=1 if n == 0 else 0) for n, it in enumerate(items)]
    return Mission(items=items, home=mission.home, source=mission.source, mission_id=mission.mission_id)


# ---------------------------------------------------------------- writers

def write_wpl(mission: Mission, path: str | os.PathLike) -> None:
    """Write the items as a 'QGC WPL 110' file (what Mission Planner and MAVProxy `wp load` read)."""
    rows = [WPL_HEADER]
    for n, it in enumerate(mission.items):
        rows.append("\t".join([str(n), str(it.current), str(it.frame), str(it.command)]
                              + [_fmt(v) for v in (it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)]
                              + [str(it.autocontinue)]))
    Path(path).write_text("\n".join(rows) + "\n")


def write_plan(mission: Mission, path: str | os.PathLike, *, firmware: str = "px4") -> None:
    """Write a QGroundControl .plan (SimpleItems only). A home item 0 goes to plannedHomePosition."""
    items = list(mission.items)
    home = mission.home
    if items and is_home_item(items[0]):
        home = home or (items[0].x, items[0].y, items[0].z)
        items = items[1:]
    entries = []
    for n, it in enumerate(items, start=1):
        params = [it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z]
        entries.append({"autoContinue": bool(it.autocontinue), "command": it.command, "doJumpId": n,
                        "frame": it.frame, "params": [None if math.isnan(v) else v for v in params],
                        "type": "SimpleItem"})
    doc = {"fileType": "Plan", "groundStation": "companion", "version": PLAN_FILE_VERSION,
           "geoFence": {"circles": [], "polygons": [], "version": 2},
           "rallyPoints": {"points": [], "version": 2},
           "mission": {"version": PLAN_MISSION_VERSION, "items": entries,
                       "firmwareType": 3 if firmware.lower() == "ardupilot" else 12, "vehicleType": 2,
                       "cruiseSpeed": 15, "hoverSpeed": 5}}
    if home:
        doc["mission"]["plannedHomePosition"] = list(home)
    Path(path).write_text(json.dumps(doc, indent=4))


def _fmt(v: float) -> str:
    if math.isnan(v):
        return "nan"
    return repr(float(v)) if not float(v).is_integer() else f"{v:.6f}"


__all__ = ["MissionFileError", "read_mission", "parse_plan", "parse_wpl", "sniff_format", "for_autopilot",
           "is_home_item", "write_wpl", "write_plan"]
