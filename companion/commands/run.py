"""`companion run`: the companion on a real (or simulated) vehicle; also what the systemd service runs
(`companion run --config /etc/companion/companion.toml`, deploy/companion.service).

Settings come from the flags, then the TOML file (--config), then the built-in defaults. With a
log directory every session gets a new folder (companion.logs.flight_dirs) holding flight.tlog,
report.html and summary.txt; the oldest folders go past the size limit. SIGTERM (systemctl stop)
does what Ctrl-C does: stops the stream and requests hold, then writes the tlog, report and summary.

Exit status: 0 the mission was completed, 1 the flight ended otherwise (stopped, refused, no
mission: an orderly end, which the service does not restart), 2 a usage or config error, 70 an
internal error (the service restarts on it).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from companion import clock

HELP = ("download the vehicle's mission, plan it (minimum snap, learned time allocation) and fly it in "
        "offboard (PX4) / guided (ArduPilot) mode")

EXIT_INTERNAL = 70    # sysexits EX_SOFTWARE
DEFAULT_LOG_MAX_MB = 2000.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    from companion.flight.planning import ALLOCATORS, DEFAULT_CORRIDOR
    p.add_argument("--config", metavar="FILE",
                   help="TOML settings (see deploy/companion.toml); a flag given here wins over the file")
    p.add_argument("--connect", metavar="URL",
                   help="udpin:0.0.0.0:14540, udpout:HOST:PORT, tcp:HOST:PORT or /dev/ttyACM0,921600")
    p.add_argument("--allocator", default=None, choices=list(ALLOCATORS),
                   help="timeopt (default): the time-optimal corridor planner; learned, learned+refine, optimal, "
                        "bgd, tvp: the fixed-time snap allocation of the seed paper, one time factor per leg "
                        "(learned falls back to tvp if the model is missing)")
    p.add_argument("--corridor", type=float, default=None, metavar="M",
                   help=f"stay within M metres of the drawn lines outside acceptance spheres (default {DEFAULT_CORRIDOR:g})")
    p.add_argument("--arm", action="store_true", default=None,
                   help="arm and take off (off: wait for the pilot to arm)")
    p.add_argument("--rate", type=float, default=None, help="setpoint rate in Hz (default 50)")
    p.add_argument("--log", metavar="FILE", help="write a .tlog of both directions")
    p.add_argument("--log-dir", metavar="DIR",
                   help="a new folder in DIR for this flight: flight.tlog, report.html, summary.txt")
    p.add_argument("--log-max-mb", type=float, default=None, metavar="MB",
                   help=f"remove the oldest flight folders of --log-dir past MB in all (default {DEFAULT_LOG_MAX_MB:g})")
    p.add_argument("--report", metavar="DIR",
                   help="write report.html (the flight page) and summary.txt into DIR (and the tlog, unless --log)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes or 64 hex characters)")
    p.add_argument("--vmax", type=float, help="horizontal speed limit m/s (capped by the autopilot's own)")
    p.add_argument("--amax", type=float, help="horizontal acceleration limit m/s^2")
    p.add_argument("--jmax", type=float, help="jerk limit m/s^3")
    p.add_argument("--target-system", type=int, help="system id of the vehicle (default: the first heard)")
    p.add_argument("--mission-wait", type=float, metavar="S",
                   help="give up if no flyable mission arrives within S seconds (default: wait)")
    p.add_argument("--stray", type=float, default=None, metavar="M",
                   help="stop and hold when the vehicle is this far from its setpoint (default 8 m)")


def settings(args) -> dict:
    """Flags over the config file over the defaults; raises ConfigError (one sentence)."""
    from companion.commands.config import ConfigError, load_config, merged
    from companion.flight.planning import DEFAULT_CORRIDOR, TIMEOPT
    file = load_config(args.config) if args.config else {}
    defaults = {"connect": None, "allocator": TIMEOPT, "corridor": DEFAULT_CORRIDOR, "arm": False, "rate": 50.0,
                "stray": 8.0, "signing_key": None, "target_system": None, "mission_wait": None, "vmax": None,
                "amax": None, "jmax": None, "v_up": None, "v_down": None, "log_dir": None,
                "log_max_mb": DEFAULT_LOG_MAX_MB}
    s = merged(args, file, defaults)
    if not s["connect"]:
        raise ConfigError("no connection: pass --connect URL (e.g. udpin:0.0.0.0:14540) or set connect in the "
                          "--config file.")
    for name, lo, hi in (("rate", 2.0, 200.0), ("stray", 0.5, 1000.0), ("corridor", 0.1, 1000.0),
                         ("log_max_mb", 1.0, 1e7)):
        if not lo <= s[name] <= hi:
            raise ConfigError(f"--{name.replace('_', '-')} {s[name]:g} is out of range; use {lo:g}..{hi:g}.")
    for name in ("vmax", "amax", "jmax"):
        if s[name] is not None and not s[name] > 0:
            raise ConfigError(f"--{name} must be a positive number.")
    return s


class _Terminated(Exception):
    """SIGTERM arrived (systemctl stop): handled like Ctrl-C."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def main(args) -> int:
    from companion.commands.config import ConfigError
    try:
        s = settings(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        return _run(args, s)
    except (KeyboardInterrupt, _Terminated):
        raise
    except Exception as exc:   # a bug: say it in one line, keep the traceback for the journal
        import traceback
        traceback.print_exc()
        print(f"error: internal error ({type(exc).__name__}: {exc}); the service restarts on this exit status "
              f"({EXIT_INTERNAL}).", file=sys.stderr)
        return EXIT_INTERNAL


def _run(args, s: dict) -> int:
    from companion.flight.app import Companion, CompanionConfig

    out_dir = None
    if s["log_dir"]:
        from companion.logs.flight_dirs import new_flight_dir, prune
        try:
            out_dir = new_flight_dir(s["log_dir"])
        except OSError as e:
            print(f"error: cannot create a flight folder in {s['log_dir']} ({getattr(e, 'strerror', e)}); "
                  "choose a writable log directory.", file=sys.stderr)
            return 2
        for gone in prune(s["log_dir"], int(s["log_max_mb"] * 1e6), keep=out_dir):
            print(f"removed the oldest flight folder {gone} (log directory over {s['log_max_mb']:g} MB)", flush=True)
    elif args.report:
        out_dir = Path(args.report)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            print(f"error: cannot create the report directory {out_dir} ({e.strerror}); pass a writable --report DIR.",
                  file=sys.stderr)
            return 2
    log_path = args.log or (str(out_dir / "flight.tlog") if out_dir is not None else None)
    cfg = CompanionConfig(connect=s["connect"], allocator=s["allocator"], corridor=s["corridor"], arm=bool(s["arm"]),
                          rate_hz=s["rate"], log_path=log_path, signing_key_file=s["signing_key"], vmax=s["vmax"],
                          amax=s["amax"], jmax=s["jmax"], v_up=s["v_up"], v_down=s["v_down"],
                          target_system=s["target_system"], mission_wait_s=s["mission_wait"], stray_m=s["stray"])
    t0 = clock.monotonic()

    def status(line: str) -> None:
        print(f"[{clock.monotonic() - t0:6.1f}s] {line}", flush=True)

    if out_dir is not None:
        status(f"this flight's folder: {out_dir}")
    app = Companion(cfg, status=status)
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("report", app.run()), name="companion", daemon=True)
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if threading.current_thread() is threading.main_thread() else None
    try:
        try:
            worker.start()
            while worker.is_alive():
                worker.join(0.2)
        except (KeyboardInterrupt, _Terminated) as stop:
            what = "SIGTERM" if isinstance(stop, _Terminated) else "Ctrl-C"
            if previous is not None:
                signal.signal(signal.SIGTERM, signal.SIG_IGN)   # a second one must not cut the hold request short
            status(f"{what}: stopping the stream and requesting hold")
            app.stop(f"interrupted ({what}): streaming stopped, hold requested.")
            signal.signal(signal.SIGINT, signal.SIG_DFL)  # a second Ctrl-C exits at once
            worker.join(10.0)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)   # the report is being written: finish it
    report = result.get("report", app.report)
    lines = []
    if report.planning_time_s is not None:  # otherwise the error line already said it all
        lines.append(report.summary())
    for w in report.waypoints:
        lines.append(f"  item {w.seq}: closest {w.closest_m:.2f} m (radius {w.acceptance_radius:g} m) "
                     f"{'reached' if w.reached else 'MISSED'}")
    for line in lines:
        print(line, flush=True)
    if out_dir is not None:
        _write_outputs(out_dir, app, report, lines, log_path, s["corridor"], status)
    if s["log_dir"]:   # again now that this flight's size is known (it stays, whatever its size)
        from companion.logs.flight_dirs import prune
        for gone in prune(s["log_dir"], int(s["log_max_mb"] * 1e6), keep=out_dir):
            status(f"removed the oldest flight folder {gone} (log directory over {s['log_max_mb']:g} MB)")
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)
    return 0 if report.completed else 1


def _write_outputs(out_dir: Path, app, report, lines: list[str], log_path: str | None, corridor: float, status) -> None:
    """summary.txt and report.html of the flight; a broken tlog or page never loses the summary."""
    summary = out_dir / "summary.txt"
    text = "\n".join([*lines, f"stop reason: {report.stop_reason}", *(f"note: {n}" for n in report.notes),
                      *(f"error: {e}" for e in report.errors), *(f"action: {a.describe()}" for a in report.actions)])
    summary.write_text(text + "\n", encoding="utf-8")
    from companion.logs.flight_view import view_from_flight
    from companion.logs.report_html import write_html
    tlog = None
    if log_path and Path(log_path).is_file() and Path(log_path).stat().st_size:
        from companion.logs.flightlog import LogError
        from companion.logs.tlog_reader import read_tlog
        try:
            tlog = read_tlog(log_path)
        except LogError as e:
            status(f"the tlog cannot be read back for the report: {e}")
    try:
        page = write_html(view_from_flight(report, app.plan, tlog, title=f"Flight {out_dir.name}",
                                           corridor=corridor if report.allocator_requested == "timeopt" else None),
                          out_dir / "report.html")
    except Exception as exc:  # the page is a convenience: the summary and tlog are already on disk
        status(f"report.html could not be written ({type(exc).__name__}: {exc})")
        return
    status(f"report: {page}, summary: {summary}" + (f", tlog: {log_path}" if log_path else ""))
