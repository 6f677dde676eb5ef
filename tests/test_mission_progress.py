"""The mission's progress (companion.mission.progress), the route from an item on (set-current),
the STATUSTEXT splitting and rate limit, and the unanswered-action sentence."""
import numpy as np
import pytest

from companion.mavlink.dialect import mavlink
from companion.mavlink.statustext import CHUNK, StatusTexts, split_text
from companion.mission.model import Mission, MissionItem
from companion.mission.progress import OWN_GRACE_S, MissionProgress
from companion.mission.route import RouteError, build_route

ORIGIN = (47.397742, 8.545594, 488.0)
DEG_N = 1 / 111195.0


def wp(seq, n, e=0.0, alt=10.0):
    return MissionItem(seq, 3, 16, param2=2.0, x=ORIGIN[0] + n * DEG_N, y=ORIGIN[1] + e * 1.5e-5, z=alt)


def mission(*ns, photo_after=None):
    items = [MissionItem(0, 3, 22, x=ORIGIN[0], y=ORIGIN[1], z=10.0)] + [wp(0, n) for n in ns]
    if photo_after is not None:
        items.insert(photo_after + 1, MissionItem(0, 2, 203, x=1.0))
    return Mission([it.with_seq(i) for i, it in enumerate(items)])


# --- progress -------------------------------------------------------------------------------

def test_passes_move_the_target_on_in_flying_order():
    pr = MissionProgress()
    plan = object()
    pr.set_schedule(plan, [(2.0, 0), (5.0, 1), (9.0, 2)])
    assert pr.target == 0
    assert pr.advance(plan, 1.0) is None
    assert pr.advance(plan, 5.5) == 2 and pr.passed == [0, 1]
    assert pr.advance(object(), 100.0) is None          # another plan's clock is not ours
    assert pr.advance(plan, 9.5) is None and pr.target == 2 and pr.passed == [0, 1, 2]


def test_own_set_current_is_told_from_anybody_elses():
    pr = MissionProgress(target=3)
    pr.ask(3, now=10.0)
    assert pr.is_own(3, now=10.1)
    pr.report_current(3)
    pr.target = 4                                       # the plan passed item 3
    pr.ask(4, now=20.0)
    assert pr.is_own(3, now=20.2)                       # a late MISSION_CURRENT from before our request
    assert pr.is_own(4, now=20.2)
    pr.report_current(4)
    assert not pr.is_own(3, now=20.2 + OWN_GRACE_S + 0.1)
    assert not pr.is_own(6, now=20.3)                   # somebody's "go to 6"
    assert not pr.needs_setting()
    pr.target = 5
    assert pr.needs_setting()


def test_items_asked_for_on_a_lossy_link_stay_ours_until_a_later_one_is_shown():
    pr = MissionProgress(target=3)
    pr.ask(3, now=0.0)
    pr.report_current(3)
    pr.target = 4
    pr.ask(4, now=10.0)            # lost
    pr.target = 5
    pr.ask(5, now=11.0)            # the plan passed 4 quickly
    assert pr.is_own(4, now=20.0)  # 4 confirmed long after: still our request, not a "go to 4"
    pr.report_current(4)
    assert pr.is_own(5, now=21.0)
    pr.report_current(5)
    assert not pr.is_own(4, now=30.0) and not pr.is_own(3, now=30.0)   # a "go back" by the pilot


def test_an_upload_continues_only_when_everything_up_to_the_target_is_unchanged():
    old = mission(10, 20, 30, 40)
    pr = MissionProgress(mission=old, target=3)
    moved_last = mission(10, 20, 30, 50)
    assert pr.upload_verdict(moved_last) == ("continue", 3)
    moved_target = mission(10, 20, 35, 40)
    assert pr.upload_verdict(moved_target) == ("restart", None)
    moved_passed = mission(12, 20, 30, 40)
    assert pr.upload_verdict(moved_passed) == ("restart", None)
    assert pr.upload_verdict(mission(10, 20)) == ("restart", None)   # shorter than the target
    assert MissionProgress().upload_verdict(old) == ("restart", None)


def test_going_to_an_item_skips_the_actions_before_it_and_allows_those_after_again():
    m = mission(10, 20, 30, photo_after=1)              # items: 0 takeoff, 1 wp, 2 photo, 3 wp, 4 wp
    route = build_route(m, origin=ORIGIN, home=ORIGIN)
    (photo,) = route.actions
    pr = MissionProgress(mission=m)
    skipped = pr.skip_before(4, route.actions, "go to item 4")
    assert [s.key for s in skipped] == [photo.key] and photo.key in pr.done
    assert pr.skip_before(4, route.actions, "again") == []          # listed once
    pr2 = MissionProgress(mission=m, done={photo.key})
    assert pr2.skip_before(1, route.actions, "back to 1") == [] and photo.key not in pr2.done


def test_restart_forgets_and_keep_remembers():
    pr = MissionProgress(mission=mission(10), passed=[0, 1], done={(2, 0)})
    pr.keep(mission(10, 20))
    assert pr.passed == [0, 1] and pr.done == {(2, 0)}
    done = pr.done
    pr.restart(mission(5))
    assert pr.passed == [] and not pr.done and pr.done is done   # the action runner shares the set


# --- the route from item k on ---------------------------------------------------------------

def test_route_from_an_item_drops_earlier_targets_and_actions():
    m = mission(10, 20, 30, 40, photo_after=2)          # 0 takeoff, 1 wp10, 2 wp20, 3 photo, 4 wp30, 5 wp40
    route = build_route(m, origin=ORIGIN, home=ORIGIN)
    r = route.from_item(4)
    seqs = [t.seq for t in r.targets]
    assert seqs == [4, 5]
    assert [t.position[0] for t in r.targets] == pytest.approx([30.0, 40.0], abs=0.01)
    assert r.actions == []
    r2 = route.from_item(3)                              # the photo item itself: kept, due at the start
    assert [a.item.seq for a in r2.actions] == [3] and r2.actions[0].anchor_id == -1
    assert [t.seq for t in r2.targets] == [4, 5]
    with pytest.raises(RouteError, match="no navigation item at or after item 9"):
        route.from_item(9)


# --- STATUSTEXT -------------------------------------------------------------------------------

def test_long_texts_are_split_into_full_chunks_and_a_terminated_last_one():
    text = "mission refused: the leg from item 2 to item 5 comes too close to the geofence exclusion circle"
    chunks = split_text(text)
    assert all(len(c) == CHUNK for c in chunks[:-1]) and len(chunks[-1]) < CHUNK
    assert "".join(chunks) == text                       # joined, as QGC and MAVProxy do: the text itself
    assert split_text("x" * 50) == ["x" * 50, ""]       # exactly full: an empty chunk ends it
    assert split_text("short") == ["short"]


class _Link:
    def __init__(self):
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self.out = []

    def send(self, m):
        self.out.append(m)


def test_statustext_chunks_share_an_id_and_the_rate_limit_drops_floods():
    link = _Link()
    st = StatusTexts(link, rate_hz=1.0, burst=4, repeat_s=5.0)
    assert st.send("a " * 40, mavlink.MAV_SEVERITY_WARNING)
    ids = {m.id for m in link.out}
    assert len(link.out) == 2 and len(ids) == 1 and ids != {0} and [m.chunk_seq for m in link.out] == [0, 1]
    assert not st.send("a " * 40)                         # the same text again at once
    assert st.send("one") and st.send("two")
    assert not st.send("three")                           # the burst is spent
    assert link.out[-1].id == 0 and all(m.severity in (4, 6) for m in link.out)
    # and pymavlink (a GCS) reads the chunks back as the text
    buf = b"".join(m.pack(link.mav) for m in link.out[:2])
    parsed = mavlink.MAVLink(None).parse_buffer(buf)
    assert "".join(p.text for p in parsed).split() == ("a " * 40).split()


# --- an action nobody acknowledged ----------------------------------------------------------

def test_an_unanswered_camera_command_is_reported_as_sent_n_times_not_as_not_carried_out():
    from companion.flight.actions import unanswered_note
    from companion.flight.report import ActionResult
    route = build_route(mission(10, 20, photo_after=1), origin=ORIGIN, home=ORIGIN)
    (photo,) = route.actions
    res = ActionResult(2, photo.name, 0, 1.0, 1.0, (0, 0, -10), 1, "no answer", 4)
    note = unanswered_note(photo, res)
    assert "sent 4 times, not acknowledged" in note and "TRIG_MODE" in note and "not carried out" not in note
    assert "refused (DENIED)" in unanswered_note(photo, ActionResult(2, photo.name, 0, 1, 1, (0, 0, 0), 1, "DENIED", 1))
    assert unanswered_note(photo, ActionResult(2, photo.name, 0, 1, 1, (0, 0, 0), 1, "ACCEPTED", 1)) is None


def _with_home(m: Mission, alt: float) -> Mission:
    """m as ArduPilot hands it over: item 0 its home (lat, lon, alt AMSL)."""
    home = MissionItem(0, 0, 16, x=ORIGIN[0], y=ORIGIN[1], z=alt)
    return Mission([home] + [it.with_seq(i + 1) for i, it in enumerate(m.items)], home_item=True)


def test_an_autopilots_new_home_item_is_no_edit():
    from companion.mavlink.change_detect import changed
    a, b = _with_home(mission(10, 20, 30), 488.0), _with_home(mission(10, 20, 30), 488.01)   # re-armed: 1 cm up
    assert a.same_items(b) and not changed(a, b)
    pr = MissionProgress(mission=a, target=3)                     # flying to the second waypoint
    assert pr.upload_verdict(b) == ("continue", 3)
    moved = _with_home(mission(10, 25, 30), 488.01)                # that waypoint moved: an edit
    assert changed(a, moved) and pr.upload_verdict(moved) == ("restart", None)
    # without the home flag (PX4: no home item), item 0 counts like the others
    plain_a, plain_b = Mission(list(a.items)), Mission(list(b.items))
    assert changed(plain_a, plain_b)
