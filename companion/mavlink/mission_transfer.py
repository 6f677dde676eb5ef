"""Mission download (the client side of the MAVLink mission protocol).

MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT(i) -> MISSION_ITEM_INT(i) ...
-> MISSION_ACK(ACCEPTED), mission_type 0 (or 1 fence, 2 rally: `mission_type=`). Items are requested one at a time, in order:

- a request that gets no answer within its timeout is sent again (list: 1.5 s, the spec's
  default; item: 0.25 s, as PX4 retries), at most `retries` times in a row (5, the spec's
  default) without progress;
- an answer with the wrong seq (a duplicate, a late reply to an earlier request, one out
  of order) is dropped; the wait for the wanted one goes on;
- a legacy MISSION_ITEM (float lat/lon) answer is accepted like MISSION_ITEM_INT;
- if an item never arrives, the whole transfer starts again from MISSION_REQUEST_LIST, keeping
  the items already received when the count and plan id are unchanged, up to `attempts`
  times (3) - then DownloadError says which item and after how long, and a
  MISSION_ACK(ERROR) is sent so the autopilot ends its side too.

With 40% loss each way one request succeeds with p = 0.36; raise `retries` on such links.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

from companion import clock
from companion.mavlink.dialect import mavlink
from companion.mission.model import Mission, MissionItem

log = logging.getLogger(__name__)

MAX_ITEMS = 10_000  # a count above this is a corrupt or hostile MISSION_COUNT, not a mission


class DownloadError(RuntimeError):
    """The download gave up; the message says where and why."""


@dataclass(frozen=True)
class DownloadConfig:
    list_timeout: float = 1.5
    item_timeout: float = 0.25
    retries: int = 5
    attempts: int = 3
    mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION
    max_items: int = MAX_ITEMS


def _for_us(link, msg) -> bool:
    ts = getattr(msg, "target_system", 0)
    tc = getattr(msg, "target_component", 0)
    return ts in (0, link.sysid) and tc in (0, link.source_component)


def download_mission(link, config: DownloadConfig | None = None, *, progress=None, timing: dict | None = None,
                     mission_type: int | None = None) -> Mission:
    """Download the vehicle's mission. `progress(received, total)` is called as items arrive;
    `timing["last_item"]` gets the clock.monotonic() at which the last item was taken.
    mission_type: MAV_MISSION_TYPE_FENCE (1) / _RALLY (2) download those items instead (same
    protocol; the config's mission_type otherwise)."""
    cfg = config or DownloadConfig()
    if mission_type is not None and mission_type != cfg.mission_type:
        cfg = replace(cfg, mission_type=mission_type)
    st = link.state
    ts, tc = st.sysid or 1, st.compid or 1
    t0 = clock.monotonic()
    cache: dict[int, MissionItem] = {}
    cache_key = None
    last_reason = ""
    types = ["MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"]
    with link.subscribe(types, lambda m: _for_us(link, m)) as sub:
        for attempt in range(cfg.attempts):
            count, opaque = _request_count(link, sub, cfg, ts, tc)
            if count is None:
                last_reason = (f"the autopilot did not answer MISSION_REQUEST_LIST ({cfg.retries + 1} tries, "
                               f"{cfg.list_timeout:g} s apart)")
                continue
            if count > cfg.max_items:
                link.send(link.mav.mission_ack_encode(ts, tc, mavlink.MAV_MISSION_NO_SPACE, cfg.mission_type))
                raise DownloadError(f"the autopilot reports {count} mission items, more than the {cfg.max_items} "
                                    "this app accepts; upload a shorter mission.")
            if (count, opaque) != cache_key:
                cache, cache_key = {}, (count, opaque)
            ok, reason = _request_items(link, sub, cfg, ts, tc, count, cache, progress)
            if ok:
                link.send(link.mav.mission_ack_encode(ts, tc, mavlink.MAV_MISSION_ACCEPTED, cfg.mission_type))
                items = [cache[i] for i in range(count)]
                if timing is not None:
                    timing["last_item"] = clock.monotonic()
                log.info("downloaded %d mission items in %.2f s", count, clock.monotonic() - t0)
                return Mission(items=items, home=st.home, source=f"download from {link.url}",
                               mission_id=opaque or None,
                               home_item=st.autopilot == "ardupilot" and cfg.mission_type == 0)
            last_reason = reason
            log.info("mission download attempt %d failed: %s", attempt + 1, reason)
    link.send(link.mav.mission_ack_encode(ts, tc, mavlink.MAV_MISSION_ERROR, cfg.mission_type))
    raise DownloadError(f"mission download gave up after {clock.monotonic() - t0:.1f} s and {cfg.attempts} attempts: "
                        f"{last_reason}; check the link quality or raise the retries.")


def _request_count(link, sub, cfg, ts, tc):
    for _ in range(cfg.retries + 1):
        link.send(link.mav.mission_request_list_encode(ts, tc, cfg.mission_type))
        deadline = clock.monotonic() + cfg.list_timeout
        while True:
            msg = sub.get(deadline - clock.monotonic())
            if msg is None:
                break
            if msg.get_type() == "MISSION_COUNT" and getattr(msg, "mission_type", 0) == cfg.mission_type:
                return int(msg.count), int(getattr(msg, "opaque_id", 0) or 0)
    return None, 0


def _request_items(link, sub, cfg, ts, tc, count, cache, progress):
    for seq in range(count):
        if seq in cache:
            continue
        misses = 0
        while seq not in cache:
            link.send(link.mav.mission_request_int_encode(ts, tc, seq, cfg.mission_type))
            deadline = clock.monotonic() + cfg.item_timeout
            while True:
                msg = sub.get(deadline - clock.monotonic())
                if msg is None:
                    break
                mtype = msg.get_type()
                if mtype == "MISSION_ACK":
                    if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                        return False, f"the autopilot ended the transfer at item {seq} with {_result_name(msg.type)}"
                    continue
                if mtype not in ("MISSION_ITEM_INT", "MISSION_ITEM"):
                    continue
                if getattr(msg, "mission_type", 0) != cfg.mission_type:
                    continue
                if msg.seq != seq:
                    # a duplicate, late or out-of-order answer: keep one we still need, wait for ours
                    if 0 <= msg.seq < count and msg.seq not in cache:
                        cache[msg.seq] = MissionItem.from_wire(msg, is_int=(mtype == "MISSION_ITEM_INT"))
                    continue
                cache[seq] = MissionItem.from_wire(msg, is_int=(mtype == "MISSION_ITEM_INT"))
                if progress is not None:
                    progress(len(cache), count)
                break
            if seq in cache:
                break
            misses += 1
            if misses > cfg.retries:
                return False, f"item {seq} of {count} never arrived ({misses} requests, {cfg.item_timeout:g} s apart)"
    return True, ""


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"
