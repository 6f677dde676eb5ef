"""Where the mission stands: the one record the flight loop and the change detection share.

- `target`: the mission item the plan is flying to now. It is what the autopilot's current
  item (MISSION_CURRENT.seq) should say: QGroundControl highlights it, and the autopilot's own
  mission mode resumes there. The flight loop moves it on as the plan passes each target (the
  pass times come from the plan's timeline, `set_schedule`), and asks the autopilot to make it
  current; `asked` remembers what we asked for and when, so the change detection can tell our
  own set-current from anybody else's (`is_own`).
- `done` / `skipped`: the mission actions (by Action.key: item seq, DO_JUMP lap) already sent,
  and those a "go to waypoint k" jumped over; a re-plan never sends a done action again.
- `paused_since`: the pilot's HOLD/LOITER keeps all of the above; the companion flies on from
  `target` once the pilot gives it control again.
- `upload_verdict(new)`: whether a new upload leaves everything up to and including the
  target as it was (continue there) or changes an earlier item (restart where the autopilot's
  current item is after the upload).

No I/O here: the flight code sends and receives; this holds the state under one lock.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

from companion import clock
from companion.mission.model import Mission

OWN_GRACE_S = 1.5   # a MISSION_CURRENT with an item we asked for this recently is ours (late or reordered)


@dataclass
class Skipped:
    key: tuple[int, int]
    what: str          # Action.describe()
    why: str           # e.g. "go to item 5"


@dataclass
class MissionProgress:
    mission: Mission | None = None
    target: int | None = None                    # the item flown to now (None: not flying a plan)
    passed: list[int] = field(default_factory=list)   # items passed, in order (repeats on a DO_JUMP lap)
    done: set = field(default_factory=set)        # action keys sent or given up on
    skipped: list[Skipped] = field(default_factory=list)
    paused_since: float | None = None
    confirmed: int | None = None                  # the autopilot's current item as last reported
    asked: dict = field(default_factory=dict)     # item -> monotonic time we last asked for it
    confirmed_ask: float = -1e18                  # when we asked for the item the autopilot showed last
    _schedule: list = field(default_factory=list)  # [(plan time of the pass, item)] of the plan flown
    _plan: object = None
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    # --- the plan being flown -------------------------------------------------------------
    def set_schedule(self, plan, passes: list[tuple[float, int]]) -> None:
        """`plan`'s targets as (plan time they are passed, mission item), in flying order."""
        with self._lock:
            self._plan = plan
            self._schedule = sorted(passes)
            if passes:
                self.target = passes[0][1]

    def advance(self, plan, tau: float) -> int | None:
        """The plan (flown by the stream) is at plan time `tau`: record passes; the new target
        if it changed, else None."""
        with self._lock:
            if plan is not self._plan or not self._schedule:
                return None
            before = self.target
            while self._schedule and self._schedule[0][0] <= tau:
                _, seq = self._schedule.pop(0)
                self.passed.append(seq)
                if self._schedule:
                    self.target = self._schedule[0][1]
            return self.target if self.target != before else None

    def last_passed(self) -> int | None:
        with self._lock:
            return self.passed[-1] if self.passed else None

    # --- the autopilot's current item --------------------------------------------------------
    def ask(self, seq: int, now: float | None = None) -> None:
        """We asked the autopilot to make `seq` current."""
        with self._lock:
            self.asked[seq] = clock.monotonic() if now is None else now

    def is_own(self, seq: int, now: float | None = None) -> bool:
        """A MISSION_CURRENT.seq we caused (or expect): the target; the item shown before our new
        target (the set-current is under way); an item we asked for after the one shown last (a
        lossy link confirms them late, after the plan moved on); or one asked for lately (a late
        or reordered message)."""
        now = clock.monotonic() if now is None else now
        with self._lock:
            if seq == self.target:
                return True
            if seq == self.confirmed and self.confirmed != self.target:
                return True
            t = self.asked.get(seq)
            return t is not None and (t >= self.confirmed_ask or now - t <= OWN_GRACE_S)

    def report_current(self, seq: int) -> None:
        """The autopilot shows `seq` as its current item."""
        with self._lock:
            if seq != self.confirmed and seq in self.asked:
                self.confirmed_ask = max(self.confirmed_ask, self.asked[seq])
            self.confirmed = seq

    def needs_setting(self) -> bool:
        """The autopilot does not yet show our target as its current item."""
        with self._lock:
            return self.target is not None and self.confirmed != self.target

    # --- actions -------------------------------------------------------------------------------
    def skip_before(self, seq: int, actions, why: str) -> list[Skipped]:
        """Mark every action of `actions` (Action objects) before item `seq` that was not sent as
        skipped; actions from `seq` on that were sent may be sent again (AUTO repeats them when
        sent back). Returns the newly skipped ones."""
        out = []
        with self._lock:
            for a in actions:
                if a.item.seq < seq and a.key not in self.done:
                    self.done.add(a.key)
                    s = Skipped(a.key, a.describe(), why)
                    self.skipped.append(s)
                    out.append(s)
                elif a.item.seq >= seq:
                    self.done.discard(a.key)
        return out

    # --- a new upload ----------------------------------------------------------------------
    def upload_verdict(self, new: Mission) -> tuple[str, int | None]:
        """("continue", target) when every item up to and including the target is unchanged,
        ("restart", None) when an earlier one changed (or there is no target yet)."""
        with self._lock:
            old, k = self.mission, self.target
        if old is None or k is None:
            return "restart", None
        a, b, k0 = old.items, new.items, new.drawn_from(old)   # (ArduPilot's home, item 0, is no edit)
        if len(b) <= k or len(a) <= k or not all(x.same_as(y) for x, y in zip(a[k0:k + 1], b[k0:k + 1])):
            return "restart", None
        return "continue", k

    def restart(self, mission: Mission) -> None:
        """A new mission flown from scratch (first plan, or an upload that changed earlier items)."""
        with self._lock:
            self.mission = mission
            self.passed.clear()
            self.done.clear()
            self.skipped.clear()
            self._schedule, self._plan = [], None

    def keep(self, mission: Mission) -> None:
        """A new upload that continues: the mission changes, progress and done actions stay."""
        with self._lock:
            self.mission = mission

    # --- pause -----------------------------------------------------------------------------
    def pause(self, now: float | None = None) -> None:
        with self._lock:
            self.paused_since = clock.monotonic() if now is None else now
            self._schedule, self._plan = [], None

    def resume(self) -> None:
        with self._lock:
            self.paused_since = None

    @property
    def paused(self) -> bool:
        return self.paused_since is not None

    def describe(self) -> str:
        with self._lock:
            parts = [f"target item {self.target}" if self.target is not None else "no target",
                     f"{len(self.passed)} passed", f"{len(self.done)} action(s) done"]
            if self.skipped:
                parts.append(f"{len(self.skipped)} skipped")
            if self.paused:
                parts.append("paused")
        return ", ".join(parts)
