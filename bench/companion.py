"""Companion benchmark: latency from download to setpoints, setpoint timing, CPU while streaming.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/companion.py [--allocator learned] [--replans 3]

The simulated PX4 (companion.sim) runs in a child process, so this process's CPU time is
the companion's alone (receive thread, heartbeat, streamer, planner, change detection).
Times are the companion's own time.monotonic() stamps:

- last item -> first setpoint: from taking the last MISSION_ITEM_INT of a download to sending
  the first setpoint of the plan made from it. Initially that is the first (priming) setpoint;
  mid-flight it is the first setpoint of the re-plan (30 waypoints each).
- setpoint interval p50/p99/max at 50 Hz over a window in which re-plans run;
- CPU % of one core over a steady streaming window (process time / wall time).

Targets (issue 4): first setpoint <= 50 ms after download; p99 interval within +-2 ms of
20 ms; CPU <= 15 %.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]  # this file shadows the package
import numpy as np  # noqa: E402


def mission_items(origin, n: int, seed: int, alt_base: float = 12.0):
    from companion.mission.model import MissionItem
    rng = np.random.default_rng(seed)
    lat0, lon0, _ = origin
    dlat, dlon = 1 / 111195.0, 1 / (111195.0 * np.cos(np.radians(lat0)))
    pts = np.cumsum(rng.uniform(-25, 25, size=(n, 2)), axis=0)
    items = [MissionItem(0, 3, 22, x=lat0, y=lon0, z=alt_base)]
    for k, (north, east) in enumerate(pts):
        items.append(MissionItem(0, 3, 16, x=lat0 + north * dlat, y=lon0 + east * dlon,
                                 z=alt_base + float(rng.uniform(0, 6))))
    items.append(MissionItem(0, 2, 20))
    return items


def sim_process(conn) -> None:
    from companion.sim import SimAutopilot
    from companion.sim.gcs import Gcs
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        conn.send((sim.url("onboard"), sim.origin))
        while True:
            cmd, arg = conn.recv()
            if cmd == "upload":
                with Gcs(sim.url("gcs")) as g:
                    g.wait_heartbeat()
                    conn.send(g.upload(arg).accepted)
            elif cmd == "mode":
                conn.send(sim.mode)
            else:
                conn.send(None)
                return


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--allocator", default="learned")
    ap.add_argument("--waypoints", type=int, default=30)
    ap.add_argument("--replans", type=int, default=3)
    ap.add_argument("--rate", type=float, default=50.0)
    args = ap.parse_args()

    from companion.flight.app import Companion, CompanionConfig

    parent, child = mp.Pipe()
    proc = mp.get_context("spawn").Process(target=sim_process, args=(child,), daemon=True)
    proc.start()
    url, origin = parent.recv()

    def call(cmd, arg=None):
        parent.send((cmd, arg))
        return parent.recv()

    lines: list[str] = []
    cfg = CompanionConfig(connect=url, allocator=args.allocator, arm=True, rate_hz=args.rate, mission_wait_s=30)
    app = Companion(cfg, status=lambda s: lines.append(f"{time.monotonic():.3f} {s}"))
    th = threading.Thread(target=app.run, daemon=True)
    th.start()
    # as in the field: the companion is up and waiting (allocator loaded) when the pilot uploads
    t_wait = time.monotonic() + 20
    while time.monotonic() < t_wait and not any("waiting for an upload" in s for s in lines):
        time.sleep(0.05)
    time.sleep(2.0)
    assert call("upload", mission_items(origin, args.waypoints, seed=0))
    t_end = time.monotonic() + 40
    while time.monotonic() < t_end and not (app.streamer and app.streamer.guard_since):
        time.sleep(0.05)
    if not (app.streamer and app.streamer.guard_since):
        print("the companion did not engage:\n" + "\n".join(lines[-10:]))
        return 1
    initial = (app.streamer.first_send_time - app.timing["last_item"]) * 1e3
    initial_plan_ms = app.report.planning_time_s * 1e3
    allocator_flown = app.report.allocator_flown

    time.sleep(2.0)  # steady streaming: CPU window
    w0, c0 = time.monotonic(), time.process_time()
    time.sleep(5.0)
    cpu = (time.process_time() - c0) / (time.monotonic() - w0) * 100

    n0 = app.streamer.stats.interval_count
    replans = []
    for k in range(args.replans):
        before = app.report.replans
        assert call("upload", mission_items(origin, args.waypoints, seed=k + 1))
        t_wait = time.monotonic() + 5
        while app.report.replans == before and time.monotonic() < t_wait:
            time.sleep(0.01)
        t_wait = time.monotonic() + 2
        while app.streamer.plan_started_at(app.plan) is None and time.monotonic() < t_wait:
            time.sleep(0.005)
        started = app.streamer.plan_started_at(app.plan)
        if app.report.replans > before and started is not None:
            replans.append(((started - app.timing["last_item"]) * 1e3, app.report.planning_time_s * 1e3))
        if os.environ.get("BENCH_VERBOSE"):
            print([(pl.leg.kind, len(pl.leg.targets), round(pl.trajectory.total_time, 1)) for pl in app.plan.legs],
                  app.plan.notes[-3:])
        time.sleep(1.0)
    iv = np.array(app.streamer.stats.intervals_since(n0)) * 1e3
    app.stop("benchmark finished")
    th.join(10)
    call("stop")
    proc.join(5)

    period = 1e3 / args.rate
    rows = [
        ("allocator asked / flown", f"{args.allocator} / {allocator_flown}", ""),
        (f"initial: last item -> first setpoint ({args.waypoints} wp)", f"{initial:.1f} ms", "<= 50 ms"),
        ("initial planning time", f"{initial_plan_ms:.1f} ms", ""),
    ]
    for i, (lat, pt) in enumerate(replans):
        rows.append((f"re-plan {i + 1}: last item -> first new setpoint", f"{lat:.1f} ms (planning {pt:.1f} ms)",
                     "<= 50 ms"))
    if len(replans) < args.replans:
        rows.append(("re-plans detected", f"{len(replans)} of {args.replans}", ""))
    rows += [
        (f"setpoint interval p50 during re-plans ({len(iv)} samples)", f"{pct(iv, 50):.2f} ms", f"{period:.0f} ms"),
        ("setpoint interval p99", f"{pct(iv, 99):.2f} ms", f"{period - 2:.0f}..{period + 2:.0f} ms"),
        ("setpoint interval max", f"{iv.max() if len(iv) else float('nan'):.2f} ms", ""),
        ("CPU while streaming (one core)", f"{cpu:.1f} %", "<= 15 %"),
    ]
    w = max(len(r[0]) for r in rows)
    v = max(len(r[1]) for r in rows)
    if os.environ.get("BENCH_VERBOSE"):
        print("\n".join(lines))
    print(f"{'measure':<{w}}  {'value':<{v}}  target")
    print("-" * (w + v + 12))
    for a, b, c in rows:
        print(f"{a:<{w}}  {b:<{v}}  {c}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
