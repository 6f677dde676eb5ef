"""Noticing that someone uploaded a new mission while we run.

- PX4 streams MISSION_CURRENT.mission_id (CRC32 of the plan) at 1 Hz, the same value as the
  opaque_id of MISSION_COUNT on download and of MISSION_ACK when a GCS finishes an upload:
  an id different from the one we downloaded means a new plan (noticed within ~1 s, or at
  once when we see the upload's MISSION_ACK on a shared link).
- ArduPilot sends no ids: MISSION_CURRENT.total (items without home) changing means a new
  plan; a same-length edit is caught by re-downloading every `poll_s` seconds and comparing
  items (the caller does the compare: `changed(old, new)`).
- PX4 with ids off (mission_id 0) is treated like ArduPilot.

The detector only says *when to download*; it never blocks.

The current item: the companion keeps the autopilot's current item (MISSION_CURRENT.seq) on
the item it flies to (companion.mission.progress). `foreign_current()` watches every
MISSION_CURRENT and reports an item somebody else made current (QGC's set-current, MAVProxy
`wp set`, MAVSDK set_current_mission_item): one that is neither our target nor an item we
asked for within the last OWN_GRACE_S (a reply to our own set-current may arrive late or out
of order), once the autopilot has shown our target at least once since the plan started (a
stale item from before our first set-current is not somebody's request). A MISSION_CURRENT
carrying another mission id belongs to a new upload (handled by `reason_to_download`), and
our own set-current never triggers a download. ArduPilot sends no ids: an upload there resets
the current item too, so the caller checks by downloading before treating it as a set-current.
"""
from __future__ import annotations


from companion import clock
from companion.mission.model import Mission

NO_MISSION = 0xFFFF  # MISSION_CURRENT.total when the vehicle has no mission


class ChangeDetector:
    def __init__(self, link, autopilot: str, *, poll_s: float = 1.0, progress=None):
        self.link = link
        self.autopilot = autopilot
        self.poll_s = poll_s
        self.progress = progress            # companion.mission.progress.MissionProgress (None: not watched)
        self.synced = False                 # the autopilot has shown our target since the plan started
        self._current = link.subscribe("MISSION_CURRENT")
        self.known: Mission | None = None
        self._last_download = 0.0
        self._acked_id: int | None = None
        self._sub = link.subscribe("MISSION_ACK", lambda m: int(getattr(m, "opaque_id", 0) or 0) != 0
                                   and getattr(m, "mission_type", 0) == 0)

    def close(self) -> None:
        self._sub.close()
        self._current.close()

    def resync(self) -> None:
        """A new plan (or a resume): wait until the autopilot shows our new target again."""
        self.synced = False

    def foreign_current(self, now: float | None = None) -> int | None:
        """The latest item somebody else made current since the last call, or None."""
        pr = self.progress
        found = None
        while True:
            m = self._current.get(0)
            if m is None:
                break
            if pr is None or pr.target is None or pr.paused:
                continue
            known_id = self.known.mission_id if self.known is not None else None
            mid = int(getattr(m, "mission_id", 0) or 0)
            if mid and known_id and mid != known_id:
                continue                     # a new upload: reason_to_download says so
            seq = int(m.seq)
            if pr.is_own(seq, now):
                pr.report_current(seq)
                if seq == pr.target:
                    self.synced = True
                continue
            pr.report_current(seq)
            if self.synced:
                found = seq
        return found

    def downloaded(self, mission: Mission | None) -> None:
        """Tell the detector what we now have (after every download attempt that succeeded)."""
        self.known = mission
        self._last_download = clock.monotonic()

    def expected_total(self, mission: Mission) -> int:
        n = len(mission.items)
        return max(0, n - 1) if self.autopilot == "ardupilot" and n else n

    def uses_ids(self) -> bool:
        st = self.link.state
        return self.autopilot == "px4" and bool(st.mission_id or (self.known and self.known.mission_id))

    def reason_to_download(self, now: float | None = None) -> str | None:
        """Why a download is due now, or None."""
        now = clock.monotonic() if now is None else now
        st = self.link.state
        if self.known is None:
            return "no mission downloaded yet"
        while True:  # an upload completed on a link we share with the GCS
            ack = self._sub.get(0)
            if ack is None:
                break
            self._acked_id = int(ack.opaque_id)
        known_id = self.known.mission_id
        if self._acked_id and known_id and self._acked_id != known_id:
            self._acked_id = None
            return "a new mission upload was acknowledged"
        if st.mission_id and known_id and st.mission_id != known_id:
            return f"the mission id changed ({known_id:#010x} -> {st.mission_id:#010x})"
        total = st.mission_total
        if total not in (None, 0):
            expect = self.expected_total(self.known)
            if (total == NO_MISSION and expect != 0) or (total != NO_MISSION and total != expect):
                return f"the vehicle now has {0 if total == NO_MISSION else total} items instead of {expect}"
        if not self.uses_ids() and now - self._last_download >= self.poll_s:
            return "periodic check (this autopilot sends no mission ids)"
        return None


def changed(old: Mission | None, new: Mission) -> bool:
    if old is None:
        return True
    if old.mission_id and new.mission_id:
        return old.mission_id != new.mission_id
    return not old.same_items(new)


class FenceWatch:
    """Noticing a new geofence (MISSION_TYPE_FENCE), as ChangeDetector does for the mission.

    PX4 streams MISSION_CURRENT.fence_id (a CRC of the fence) on current firmware: a change of
    it, or a fence upload's MISSION_ACK seen on a shared link, means a new fence at once;
    otherwise (ArduPilot, older PX4) the fence is re-downloaded every `poll_s` seconds and the
    caller compares items (`fence_changed`). A vehicle that never answers a fence download is
    asked again only every `give_up_s`.
    """

    def __init__(self, link, *, poll_s: float = 1.0, give_up_s: float = 30.0):
        self.link = link
        self.poll_s, self.give_up_s = poll_s, give_up_s
        self.known: list | None = None
        self.known_id: int | None = None
        self._last = -float("inf")
        self.failed = False
        self._acked = False
        self._sub = link.subscribe("MISSION_ACK", lambda m: getattr(m, "mission_type", 0) == 1)

    def close(self) -> None:
        self._sub.close()

    def downloaded(self, items: list | None) -> None:
        """After a download attempt: its items, or None when it failed."""
        self._last = clock.monotonic()
        self.failed = items is None
        if items is not None:
            self.known = list(items)
            self.known_id = self.link.state.fence_id

    def reason_to_download(self, now: float | None = None) -> str | None:
        now = clock.monotonic() if now is None else now
        while self._sub.get(0) is not None:
            self._acked = True
        if self.failed:
            return "retrying the fence download" if now - self._last >= self.give_up_s else None
        if self.known is None:
            return "no fence downloaded yet"
        if self._acked:
            self._acked = False
            return "a fence upload was acknowledged"
        fid = self.link.state.fence_id
        if fid and self.known_id and fid != self.known_id:
            return f"the fence id changed ({self.known_id:#010x} -> {fid:#010x})"
        if not fid and now - self._last >= self.poll_s:
            return "periodic fence check"
        return None


def fence_changed(old: list | None, new: list) -> bool:
    if old is None:
        return True
    return len(old) != len(new) or not all(a.same_as(b) for a, b in zip(old, new))
