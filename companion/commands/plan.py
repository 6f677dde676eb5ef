"""`companion plan FILE`: plan a mission file (or the mission inside a .tlog) offline."""
from __future__ import annotations

import json
import logging
import sys

HELP = "plan a mission file (.plan, WPL 110, or the mission in a .tlog) offline and compare allocators"


def add_arguments(parser) -> None:
    from companion.flight.planning import ALLOCATORS
    parser.add_argument("file", help="QGroundControl .plan, 'QGC WPL 110' file, .tlog or .ulg")
    parser.add_argument("--allocator", action="append", choices=list(ALLOCATORS), metavar="NAME",
                        help=f"allocator to plan with; repeat for several (default: all of {', '.join(ALLOCATORS)})")
    parser.add_argument("--autopilot", choices=("px4", "ardupilot"),
                        help="whose mission conventions to apply (default: from the log, else ArduPilot when "
                             "item 0 is a home entry, else PX4)")
    parser.add_argument("--segment", type=int, default=None,
                        help="for a .tlog holding several recordings: which one (0-based)")
    parser.add_argument("--corridor", type=float, default=2.0, metavar="M",
                        help="timeopt: stay within M metres of the drawn lines outside acceptance spheres (default 2)")
    parser.add_argument("--json", metavar="OUT", help="also write the results as JSON to OUT")
    parser.add_argument("--plot", metavar="OUT.png", help="also draw the planned trajectories to OUT.png")


def load_mission(path: str, segment: int | None):
    """(mission, log or None) from a mission file or a log."""
    from companion.logs.reader import read_log, read_mission
    from companion.mission.files import sniff_format
    if sniff_format(path) in ("tlog", "ulog"):
        log = read_log(path, segment=segment)
        return log.require_mission(), log
    return read_mission(path), None


def main(args) -> int:
    logging.getLogger("companion").setLevel(logging.ERROR)  # notes are printed below, once
    from companion.flight.planning import ALLOCATORS
    from companion.logs.offline import (
        OfflinePlanError,
        limits_from_params,
        plan_offline,
    )
    from companion.logs.reader import LogError
    from companion.mission.files import MissionFileError
    try:
        mission, log = load_mission(args.file, args.segment)
        autopilot = args.autopilot or (log.autopilot if log is not None else None)
        limits = limits_from_params(autopilot or "px4", log.params if log is not None else None)
        origin = (log.origin or log.home) if log is not None else None  # LOCAL_NED's zero when logged
        if not 0.1 <= args.corridor <= 1000.0:
            raise OfflinePlanError(f"--corridor {args.corridor:g} is out of range; use 0.1..1000 m.")
        if "timeopt" in (args.allocator or ALLOCATORS):
            _warm_up()  # the planning times shown are the plans', not loading the planner and its model
        result = plan_offline(mission, args.allocator or ALLOCATORS, autopilot=autopilot, limits=limits,
                              origin=origin, corridor=args.corridor)
    except (MissionFileError, LogError, OfflinePlanError) as e:
        print(f"companion plan: {e}", file=sys.stderr)
        return 2
    print(f"{mission.source}: {len(mission)} items, {result.autopilot} conventions, "
          f"{len(result.route.legs)} leg(s), ends with {result.route.end_action}")
    print(f"limits: {result.limits.describe()}")
    print(result.table())
    for r in result.results:
        legs = [pl for pl in r.plan.legs if pl.start is not None] if r.ok and r.plan else []
        if legs:
            starts = sorted({pl.start for pl in legs})
            its = [pl.iterations for pl in legs]
            print(f"{r.allocator}: {' / '.join(starts)} start, {sum(its)} iterations over {len(legs)} leg(s) "
                  f"(at most {max(its)}), planning {r.plan.planning_time_s * 1e3:.1f} ms")
    if result.fence:
        print(f"geofence: {result.fence.describe()} (every plan checked with a 2 m margin)")
    acts = result.actions_lines()
    if acts:
        print(f"mission actions ({len(acts)}), when the plan passes the waypoint before each:")
        for line in acts:
            print(f"  {line}")
    for n in result.notes:
        print(f"note: {n}")
    try:
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result.to_json(), f, indent=2)
        if args.plot:
            from companion.logs.replay import plot_map
            plot_map(args.plot, result, None, title=f"planned trajectories: {mission.source}")
    except OSError as e:
        print(f"companion plan: cannot write {e.filename} ({e.strerror}); choose a writable path.", file=sys.stderr)
        return 2
    return 0 if any(r.ok for r in result.results) else 1


def _warm_up() -> None:
    """Load what the first time-optimal plan would otherwise pay for (numba's compiled kernel, the
    learned start's model), as `companion run` does while it waits for the vehicle."""
    import numpy as np

    import planner
    from companion.flight.planning import TIMEOPT_START
    planner.plan_leg(np.array([[0.0, 0.0, -10.0], [20.0, 0.0, -10.0], [20.0, 15.0, -10.0]]), start=TIMEOPT_START,
                     max_iter=2)
