"""`companion demo`: the whole job on a simulated vehicle, in about half a minute.

Starts the bundled scripted autopilot (PX4 personality, or ArduPilot Copter), uploads the
bundled sample mission over its GCS link the way QGroundControl does, runs the companion on
its onboard link exactly as `companion run --arm` would (download, plan with the time-optimal
planner, take off, fly offboard/guided), then prints a summary and writes the planned vs
flown path (PNG), the flight page (report.html) and a .tlog of the companion's link into --out.
"""
from __future__ import annotations

import math
import threading
from importlib import resources
from pathlib import Path

from companion import clock

HELP = "fly the bundled sample mission on the bundled simulated autopilot (PX4 or ArduPilot)"

SAMPLE = "demo_mission.plan"


def add_arguments(p) -> None:
    from companion.flight.planning import ALLOCATORS, DEFAULT_CORRIDOR
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="simulated autopilot personality (default: px4)")
    p.add_argument("--allocator", default="timeopt", choices=list(ALLOCATORS),
                   help="timeopt (default): the time-optimal corridor planner; learned, learned+refine, optimal, "
                        "bgd, tvp: the fixed-time snap allocation of the seed paper (learned falls back to tvp, "
                        "and says so, if the model is not installed)")
    p.add_argument("--corridor", type=float, default=DEFAULT_CORRIDOR, metavar="M",
                   help="stay within M metres of the drawn lines outside acceptance spheres (default 2)")
    p.add_argument("--mission", default=None,
                   help="a .plan or QGC WPL 110 file to fly instead of the bundled sample")
    p.add_argument("--auto", action="store_true",
                   help="also let the simulator's own AUTO mode fly the same mission (in simulated time) and "
                        "print both first-to-last-waypoint times side by side")
    p.add_argument("--out", default="demo_out", help="directory for the PNG and the .tlog (default: ./demo_out)")
    p.add_argument("--timeout", type=float, default=180.0, help="give up after this many seconds (default: 180)")
    p.add_argument("--quiet", action="store_true", help="only the summary")


def main(args) -> int:
    from companion.flight.app import Companion, CompanionConfig
    from companion.logs.reader import LogError, read_mission
    from companion.mission.files import MissionFileError, for_autopilot
    from companion.sim import SimAutopilot
    from companion.sim.gcs import Gcs, GcsError

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"error: cannot create the output directory {out} ({exc.strerror}); pass a writable --out DIR.")
        return 2
    try:
        if args.mission:
            mission = read_mission(args.mission)
        else:
            with resources.as_file(resources.files("companion.data") / SAMPLE) as path:
                mission = read_mission(path)
        upload = for_autopilot(mission, args.autopilot)
    except (MissionFileError, LogError, OSError) as exc:
        print(f"error: {exc}")
        return 2
    if mission.home is None:
        print("error: the mission file has no home position, so the simulator does not know where to start; "
              "save it with a planned home position.")
        return 2

    t0 = clock.monotonic()

    def say(line: str) -> None:
        if not args.quiet:
            print(f"[{clock.monotonic() - t0:5.1f} s] {line}", flush=True)

    lat, lon, alt = mission.home
    # The simulated vehicle starts at the mission's home. ArduPilot's EKF settles in ~40 s on
    # its SITL; the demo shortens that to 3 s (the companion still has to wait for it).
    params = {"RTL_RETURN_ALT": 15.0} if args.autopilot == "px4" else {"RTL_ALT": 1500.0}
    sim = SimAutopilot(args.autopilot, origin=(lat, lon, alt), params=params,
                       ekf_settle_s=3.0 if args.autopilot == "ardupilot" else 0.0)
    tlog = out / "demo.tlog"
    with sim:
        say(f"simulated {'PX4' if args.autopilot == 'px4' else 'ArduPilot Copter'} started: onboard link "
            f"udp port {sim.port('onboard')}, GCS link udp port {sim.port('gcs')}")
        try:
            with Gcs(sim.url("gcs")) as gcs:
                gcs.wait_heartbeat()
                res = gcs.upload(upload.items)
        except GcsError as exc:
            print(f"error: the simulated ground station could not upload the mission ({exc}).")
            return 1
        if not res.accepted:
            print(f"error: the simulated autopilot refused the mission (MISSION_ACK result {res.result}); "
                  f"{sim.statustexts[-1][2] if sim.statustexts else 'see its messages'}.")
            return 1
        say(f"ground station uploaded {len(upload.items)} items from {mission.source or SAMPLE}"
            + (f" (mission id {res.opaque_id:#010x})" if res.opaque_id else ""))

        cfg = CompanionConfig(connect=sim.url("onboard"), allocator=args.allocator, corridor=args.corridor, arm=True, log_path=str(tlog),
                              mission_wait_s=30.0)
        app = Companion(cfg, status=lambda line: say(f"companion: {line}"))
        runner = threading.Thread(target=app.run, name="companion", daemon=True)
        runner.start()
        runner.join(args.timeout)
        if runner.is_alive():
            app.stop("the demo timed out: streaming stopped, hold requested.")
            runner.join(10)
        report = app.report
        flown = sim.flown_path()
        engaged = [s.t for s in list(sim.setpoints) if s.mode in ("OFFBOARD", "GUIDED")]
        t_engaged = engaged[0] if engaged else (flown[0, 0] if len(flown) else 0.0)
        # the setpoints as the vehicle received them, on the simulator's clock like the flown path
        streamed = [(s.t, s.position[2]) for s in list(sim.setpoints) if s.mode in ("OFFBOARD", "GUIDED")]
        truth = _truth(sim, app)
        sim_setpoints = [s.t for s in list(sim.setpoints)]
        end_mode = sim.mode

    png = out / "demo_path.png"
    plot_error = _plot(app, flown, streamed, t_engaged, png, args.autopilot)
    n_ok = sum(w.reached for w in report.waypoints)
    print()
    print(f"summary ({args.autopilot}):")
    print(f"  result            {'completed' if report.completed else 'stopped'}: {report.stop_reason}")
    print(f"  waypoints reached {n_ok}/{len(report.waypoints)}"
          + (f" (closest approach max {max(w.closest_m for w in report.waypoints):.2f} m)" if report.waypoints else ""))
    if report.tracking_rms_m is not None:
        print(f"  tracking error    RMS {report.tracking_rms_m:.2f} m, max {report.tracking_max_m or 0:.2f} m "
              f"(companion's view); {truth} (simulator's ground truth)")
    if report.planning_time_s is not None:
        print(f"  planning time     {report.planning_time_s * 1e3:.1f} ms for {report.planned_duration_s:.1f} s of flight")
        sg = report.stop_and_go_s
        print(f"  flight time       planned {report.planned_duration_s:.1f} s; stop-and-go on the drawn lines "
              + (f"{sg:.1f} s ({report.planned_duration_s / sg:.2f}x)" if sg else "-") + " at the same limits")
    if report.corridor_deviation_m is not None:
        print(f"  corridor          {report.corridor_deviation_m:.2f} m from the drawn lines at most "
              "(outside the acceptance spheres)")
    print(f"  allocator         asked {report.allocator_requested}, flown {report.allocator_flown or '-'}")
    print(f"  time dilation     {report.time_dilation_s:.1f} s (the plan clock slowed for a lagging vehicle; "
          f"slowest {report.clock_rate_min:.2f}x real time)")
    print(f"  vehicle           ends in {end_mode}{', failsafe seen' if report.failsafe_seen else ''}")
    auto_s = ours_s = None
    if args.auto:
        line, auto_s, ours_s = _auto_comparison(args.autopilot, upload.items, (lat, lon, alt), params, flown)
        print(line)
    for n in report.notes:
        print(f"  note              {n}")
    for e in report.errors:
        print(f"  error             {e}")
    page = _page(app, tlog, flown, sim_setpoints, args, auto_s, ours_s)
    print(f"  files             {png if plot_error is None else '(no plot: ' + plot_error + ')'}, {tlog}, {page}")
    return 0 if report.completed and report.all_reached else 1


def _auto_comparison(autopilot: str, items, origin, params, flown) -> str:
    """The same mission flown by the simulator's AUTO mode (simulated time, no sockets): both
    first-to-last-waypoint times, measured the same way on both ground-truth tracks (entry into
    each waypoint's acceptance radius, in mission order)."""

    from companion.sim.calibration import entry_times, fly_mission, waypoints_ned
    wps = [(seq, ne) for seq, ne in waypoints_ned(items, origin) if not (autopilot == "ardupilot" and seq == 0)]
    if len(wps) < 2:
        return "  AUTO comparison  - (the mission has fewer than two waypoints)", None, None
    by_seq = {it.seq: it for it in items}
    radius = min((by_seq[s].param2 if by_seq[s].param2 > 0 else 2.0) for s, _ in wps)
    points = [ne for _, ne in wps]
    _, t, track = fly_mission(autopilot, items, origin, params=params)

    def span(tt, pos):
        e = entry_times(tt, pos, points, radius)
        return None if e[0] is None or e[-1] is None else e[-1] - e[0]

    auto = span(t, track) if len(t) else None
    ours = span(flown[:, 0], flown[:, 1:]) if len(flown) else None
    fmt = lambda v: "-" if v is None else f"{v:.1f} s"  # noqa: E731
    ratio = f" ({ours / auto:.2f}x AUTO)" if auto and ours else ""
    return (f"  vs AUTO           first to last waypoint ({len(points)} waypoints, within {radius:g} m): "
            f"companion {fmt(ours)}, the autopilot's own AUTO {fmt(auto)}{ratio}"), auto, ours


def _page(app, tlog: Path, flown, sim_setpoints, args, auto_s, ours_s) -> str:
    """report.html of the demo flight, with the simulator's ground truth on the tlog's clock (the
    first setpoint the simulator received is the first one the tlog recorded us sending)."""
    from companion.logs.flight_view import view_from_flight
    from companion.logs.flightlog import LogError
    from companion.logs.report_html import write_html
    from companion.logs.tlog_reader import read_tlog
    try:
        log = read_tlog(tlog)
    except (LogError, OSError) as exc:
        return f"(no report.html: the tlog cannot be read back: {exc})"
    truth = None
    if len(flown) and sim_setpoints and log.setpoints is not None and len(log.setpoints):
        offset = float(log.setpoints.t[0]) - sim_setpoints[0]
        truth = (flown[:, 0] + offset, flown[:, 1:4])
    view = view_from_flight(app.report, app.plan, log, title=f"companion demo ({args.autopilot})",
                            corridor=args.corridor if args.allocator == "timeopt" else None, truth=truth,
                            auto_s=auto_s, ours_s=ours_s)
    try:
        return str(write_html(view, Path(args.out) / "report.html"))
    except OSError as exc:
        return f"(no report.html: {exc.strerror})"


def _truth(sim, app) -> str:
    import numpy as np
    path = sim.flown_path()
    sps = [s for s in list(sim.setpoints) if s.mode in ("OFFBOARD", "GUIDED") and np.all(np.isfinite(s.position))]
    if len(path) < 2 or not sps:
        return "no flight"
    t = np.array([s.t for s in sps])
    sp = np.array([s.position for s in sps])
    fl = np.column_stack([np.interp(t, path[:, 0], path[:, k]) for k in (1, 2, 3)])
    err = np.linalg.norm(fl - sp, axis=1)
    return f"RMS {math.sqrt(float(np.mean(err ** 2))):.2f} m, max {float(err.max()):.2f} m"


def _plot(app, flown, streamed, t_engaged: float, png: Path, autopilot: str) -> str | None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception as exc:  # matplotlib is a dependency; still, never fail the flight over a plot
        return f"matplotlib unavailable: {exc}"
    fig, (ax, az) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.3]})
    plan = app.plan
    if plan is not None and plan.legs:
        t, pos, _, _ = plan.sample(20.0)
        ax.plot(pos[:, 1], pos[:, 0], "-", color="tab:blue", lw=2, label="planned (min-snap)")
        wp = [tg.position for tg in plan.targets]
        if wp:
            import numpy as np
            wp = np.array(wp)
            ax.plot(wp[:, 1], wp[:, 0], "o", color="k", ms=6, label="waypoints")
    if streamed:
        import numpy as np
        ts = np.array(streamed)
        az.plot(ts[:, 0] - t_engaged, -ts[:, 1], "-", color="tab:blue", lw=2, label="planned altitude (setpoints as received)")
    if len(flown):
        ax.plot(flown[:, 2], flown[:, 1], "--", color="tab:orange", lw=1.5, label="flown (simulator)")
        az.plot(flown[:, 0] - t_engaged, -flown[:, 3], "--", color="tab:orange", lw=1.5, label="flown altitude")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(f"companion demo ({autopilot}): top view, local NED about the EKF origin")
    az.set_xlabel("time since offboard/guided engaged [s]")
    az.set_ylabel("altitude above origin [m]")
    az.grid(True, alpha=0.3)
    az.legend(loc="best")
    fig.tight_layout()
    try:
        fig.savefig(png, dpi=110)
    except OSError as exc:
        return f"cannot write {png}: {exc.strerror}"
    finally:
        plt.close(fig)
    return None
