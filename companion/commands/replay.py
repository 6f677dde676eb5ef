"""`companion replay LOG`: mission and flown path from a log, re-planned with each allocator."""
from __future__ import annotations

import logging
import sys

HELP = "replay a logged flight: extract mission and flown path, re-plan with each allocator, write a report"


def add_arguments(parser) -> None:
    from companion.flight.planning import ALLOCATORS
    parser.add_argument("log", help=".tlog (or PX4 .ulg) to replay")
    parser.add_argument("--report", metavar="DIR", default=None,
                        help="write report.html (one self-contained page), report.md and PNGs into DIR "
                             "(default: replay-<log name>)")
    parser.add_argument("--allocator", action="append", choices=list(ALLOCATORS), metavar="NAME",
                        help="allocator to re-plan with; repeat for several (default: all)")
    parser.add_argument("--segment", type=int, default=None,
                        help="for a .tlog holding several recordings: which one (0-based)")
    parser.add_argument("--into-sim", action="store_true",
                        help="upload the logged mission to the simulated autopilot as the GCS did and fly it "
                             "with the companion (the first --allocator, default learned), then compare with the "
                             "original track; runs in real time")
    parser.add_argument("--sim-timeout", type=float, default=600.0, metavar="S",
                        help="stop the sim flight after S seconds (default 600)")


def main(args) -> int:
    logging.getLogger("companion").setLevel(logging.ERROR)
    from pathlib import Path

    from companion.flight.planning import ALLOCATORS
    from companion.logs.offline import (
        OfflinePlanError,
        limits_from_params,
        plan_offline,
    )
    from companion.logs.reader import LogError, read_log
    from companion.logs.replay import write_report
    try:
        log = read_log(args.log, segment=args.segment)
    except LogError as e:
        print(f"companion replay: {e}", file=sys.stderr)
        return 2
    for w in log.warnings:
        print(f"warning: {w}", file=sys.stderr)
    offline = None
    if log.mission is None:
        try:
            log.require_mission()
        except LogError as e:
            print(f"note: {e} The report shows the flown path only.", file=sys.stderr)
    else:
        try:
            offline = plan_offline(log.mission, args.allocator or ALLOCATORS, autopilot=log.autopilot,
                                   limits=limits_from_params(log.autopilot or "px4", log.params),
                                   origin=log.origin or log.home)  # LOCAL_NED's zero when logged
            print(offline.table())
            from companion.logs.replay import actions_lines, compare_actions
            matches, extra = compare_actions(log, offline)
            if matches or extra:
                print("mission actions against the commands in the log:")
                for line in actions_lines(matches, extra, log):
                    print(f"  {line}")
        except OfflinePlanError as e:
            print(f"note: the logged mission cannot be re-planned: {e}", file=sys.stderr)
    out = args.report or f"replay-{Path(args.log).stem}"
    sim = None
    if args.into_sim:
        from companion.logs.replay_sim import fly_in_sim
        allocator = (args.allocator or ["learned"])[0]
        try:
            sim = fly_in_sim(log, out_dir=out, allocator=allocator, timeout_s=args.sim_timeout,
                             status=lambda line: print(f"sim: {line}"))
        except (LogError, RuntimeError) as e:
            print(f"companion replay: {e}", file=sys.stderr)
            return 2
        print(sim.summary())
    from companion.logs.flight_view import view_from_log
    from companion.logs.report_html import write_html
    title = f"Replay of {Path(args.log).name}"
    try:
        report = write_report(out, log=log, offline=offline, title=title, sim=sim)
        page = write_html(view_from_log(log, offline, title=title, sim_log=sim.log if sim is not None else None),
                          Path(out) / "report.html")
    except OSError as e:
        print(f"companion replay: cannot write the report into {out} ({e.strerror}); choose a writable --report "
              "directory.", file=sys.stderr)
        return 2
    print(f"report: {page} (open it in a browser), {report}")
    return 0
