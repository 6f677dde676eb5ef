"""Our MAVLink 2 dialect: common.xml plus the plan-id extension fields PX4 sends.

`companion.mavlink.dialect.mavlink` is the generated module (mavgen, Python3, wire protocol 2.0;
see make_dialect.py for why and for the exact command). It differs from pymavlink's
bundled common dialect only in MISSION_CURRENT.mission_id/fence_id/rally_points_id and
MISSION_COUNT/MISSION_ACK.opaque_id; CRC extras are identical, so either side may use the
stock dialect and still talk to us.

`connect(url, source_system=..., source_component=...)` opens a pymavlink connection
(any string mavutil.mavlink_connection accepts) whose encoder/decoder is this dialect.
"""
from __future__ import annotations

from pymavlink import mavutil

from companion.mavlink.dialect import mavlink_v2 as mavlink

__all__ = ["mavlink", "connect", "attach"]


def attach(conn, *, source_system: int | None = None, source_component: int | None = None):
    """Swap the encoder/decoder of an open mavutil connection for this dialect, MAVLink 2 only.

    mavutil builds its MAVLink object from a process-wide dialect chosen by environment
    variables; we replace it per connection instead so nothing global changes.
    """
    sysid = conn.source_system if source_system is None else source_system
    compid = conn.source_component if source_component is None else source_component
    old = conn.mav
    mav = mavlink.MAVLink(conn, srcSystem=sysid, srcComponent=compid, use_native=False)
    mav.robust_parsing = True
    # keep callbacks someone already registered on the old object
    mav.callback, mav.callback_args, mav.callback_kwargs = old.callback, old.callback_args, old.callback_kwargs
    mav.send_callback, mav.send_callback_args, mav.send_callback_kwargs = (
        old.send_callback, old.send_callback_args, old.send_callback_kwargs)
    conn.mav = mav
    conn.source_system, conn.source_component = sysid, compid
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False  # stop mavutil's auto-switch from rebuilding conn.mav from its global dialect
    return conn


def connect(url: str, *, source_system: int, source_component: int, **kw):
    """mavutil.mavlink_connection(url, ...) speaking this dialect (MAVLink 2).

    Extra keyword arguments go to mavlink_connection (baud, input, autoreconnect, ...).
    Raises whatever mavutil raises for a bad string (ValueError, OSError, serial errors).
    """
    conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=source_component,
                                      use_native=False, **kw)
    return attach(conn, source_system=source_system, source_component=source_component)
