"""`companion run`: the companion on a real (or simulated) vehicle."""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

HELP = ("download the vehicle's mission, plan it (minimum snap, learned time allocation) and fly it in "
        "offboard (PX4) / guided (ArduPilot) mode")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from companion.flight.planning import ALLOCATORS, DEFAULT_CORRIDOR
    p.add_argument("--connect", required=True, metavar="URL",
                   help="udpin:0.0.0.0:14540, udpout:HOST:PORT, tcp:HOST:PORT or /dev/ttyACM0,921600")
    p.add_argument("--allocator", default="timeopt", choices=list(ALLOCATORS),
                   help="timeopt (default): the time-optimal corridor planner; learned, learned+refine, optimal, "
                        "bgd, tvp: the fixed-time snap allocation of the seed paper, one time factor per leg "
                        "(learned falls back to tvp if the model is missing)")
    p.add_argument("--corridor", type=float, default=DEFAULT_CORRIDOR, metavar="M",
                   help="stay within M metres of the drawn lines outside acceptance spheres (default 2)")
    p.add_argument("--arm", action="store_true", help="arm and take off (off: wait for the pilot to arm)")
    p.add_argument("--rate", type=float, default=50.0, help="setpoint rate in Hz (default 50)")
    p.add_argument("--log", metavar="FILE", help="write a .tlog of both directions")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes or 64 hex characters)")
    p.add_argument("--vmax", type=float, help="horizontal speed limit m/s (capped by the autopilot's own)")
    p.add_argument("--amax", type=float, help="horizontal acceleration limit m/s^2")
    p.add_argument("--jmax", type=float, help="jerk limit m/s^3")
    p.add_argument("--target-system", type=int, help="system id of the vehicle (default: the first heard)")
    p.add_argument("--mission-wait", type=float, metavar="S",
                   help="give up if no flyable mission arrives within S seconds (default: wait)")
    p.add_argument("--stray", type=float, default=8.0, metavar="M",
                   help="stop and hold when the vehicle is this far from its setpoint (default 8 m)")


def main(args) -> int:
    from companion.flight.app import Companion, CompanionConfig

    for name, v, lo, hi in (("--rate", args.rate, 2.0, 200.0), ("--stray", args.stray, 0.5, 1000.0),
                            ("--corridor", args.corridor, 0.1, 1000.0)):
        if not lo <= v <= hi:
            print(f"error: {name} {v:g} is out of range; use {lo:g}..{hi:g}.", file=sys.stderr)
            return 2
    for name in ("vmax", "amax", "jmax"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            print(f"error: --{name} must be a positive number.", file=sys.stderr)
            return 2
    cfg = CompanionConfig(connect=args.connect, allocator=args.allocator, corridor=args.corridor, arm=args.arm, rate_hz=args.rate,
                          log_path=args.log, signing_key_file=args.signing_key, vmax=args.vmax, amax=args.amax,
                          jmax=args.jmax, target_system=args.target_system, mission_wait_s=args.mission_wait,
                          stray_m=args.stray)
    t0 = time.monotonic()

    def status(line: str) -> None:
        print(f"[{time.monotonic() - t0:6.1f}s] {line}", flush=True)

    app = Companion(cfg, status=status)
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("report", app.run()), name="companion", daemon=True)
    worker.start()
    try:
        while worker.is_alive():
            worker.join(0.2)
    except KeyboardInterrupt:
        status("Ctrl-C: stopping the stream and requesting hold")
        app.stop("interrupted (Ctrl-C): streaming stopped, hold requested.")
        signal.signal(signal.SIGINT, signal.SIG_DFL)  # a second Ctrl-C exits at once
        worker.join(10.0)
    report = result.get("report", app.report)
    if report.planning_time_s is not None:  # otherwise the error line already said it all
        print(report.summary(), flush=True)
    for w in report.waypoints:
        print(f"  item {w.seq}: closest {w.closest_m:.2f} m (radius {w.acceptance_radius:g} m) "
              f"{'reached' if w.reached else 'MISSED'}")
    return 0 if report.completed else 1
