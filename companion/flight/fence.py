"""Every plan is checked against the vehicle's geofence before it is flown.

The whole trajectory (companion.flight.timeline samples, every 0.02 s of plan time) must keep
to the fence with the corridor as margin (companion.mission.geofence); a violation is one
sentence naming the leg (by its mission items), the fence zone and the deepest incursion. A fence changed while
flying is checked against what is left of the plan (`t_from`).
"""
from __future__ import annotations

from companion.flight.timeline import sample_plan
from companion.mission.geofence import Fence, first_violation

DEFAULT_MARGIN_M = 2.0


def leg_name(plan, i: int) -> str:
    seqs = [t.seq for t in plan.legs[i].leg.targets if t.seq >= 0]
    if plan.legs[i].leg.kind == "brake":
        return "the hand-over brake"
    if not seqs:
        return f"leg {i}"
    return f"the leg to item {seqs[-1]}" if len(set(seqs)) == 1 else f"the leg from item {seqs[0]} to item {seqs[-1]}"


def fence_violation(plan, fence: Fence | None, *, margin: float = DEFAULT_MARGIN_M, autopilot: str = "px4",
                    t_from: float = 0.0) -> str | None:
    """None if the plan (from plan time t_from on) keeps to the fence, else the sentence saying where not."""
    if not fence:
        return None
    s = sample_plan(plan, t_from=t_from)
    v = first_violation(fence, s.position, margin, autopilot=autopilot, deepest=True)
    if v is None:
        return None
    i = int(s.leg[v.index])
    n, e = s.position[v.index, :2]
    where = "leaves" if v.zone.inclusion else "comes too close to"
    return (f"{leg_name(plan, i)} {where} the geofence {v.zone.name}, at its deepest {v.depth_m:.1f} m past the "
            f"{margin:g} m margin at N {n:.1f} E {e:.1f} m ({s.t[v.index]:.1f} s into the plan): move the waypoints or "
            "change the fence.")
