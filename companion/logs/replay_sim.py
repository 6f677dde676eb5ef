"""`companion replay LOG --into-sim`: fly a logged mission again in the simulated autopilot.

The logged mission is uploaded to companion.sim.SimAutopilot through its GCS port the way a
ground station does it (MISSION_COUNT, item requests, ACK), with the sim's EKF origin put
where the logged vehicle's was (GPS_GLOBAL_ORIGIN, else home), so both flights share one
local frame. The companion app (companion.flight.app.Companion) then does what it does on a real
vehicle: downloads, plans, arms, flies, and records its own .tlog. That .tlog is read back
with companion.logs.tlog_reader, like the original, and the two tracks are compared point by point.

It runs in real time (the companion streams on the wall clock), so a long mission takes as
long as it is planned to take; `timeout_s` bounds it.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.logs.flightlog import FlightLog, LogError
from companion.logs.offline import guess_autopilot
from companion.logs.reader import read_log
from companion.mission.files import for_autopilot

DEFAULT_TIMEOUT_S = 600.0


@dataclass
class SimReplay:
    tlog: Path
    log: FlightLog                      # the sim flight as the companion recorded it
    report: object                      # companion.flight.app.FlightReport
    autopilot: str
    origin: tuple[float, float, float]
    comparison: dict = field(default_factory=dict)

    def summary(self) -> str:
        c = self.comparison
        if not c:
            return f"sim flight: {self.report.summary()} (no original track to compare with)"
        return (f"sim flight: {self.report.summary()}\n"
                f"original vs sim track: median {c['median_m']:.1f} m, 95% {c['p95_m']:.1f} m, "
                f"max {c['max_m']:.1f} m apart; durations {c['original_s']:.0f} s vs {c['sim_s']:.0f} s")


def compare_tracks(a: np.ndarray, b: np.ndarray) -> dict:
    """Distances from each point of track a (K, 3) to the nearest point of track b (M, 3)."""
    if len(a) == 0 or len(b) == 0:
        return {}
    d = np.empty(len(a))
    for i in range(0, len(a), 256):  # chunks keep the distance matrix small for long logs
        chunk = a[i:i + 256]
        d[i:i + 256] = np.min(np.linalg.norm(chunk[:, None, :] - b[None, :, :], axis=2), axis=1)
    return {"median_m": float(np.median(d)), "p95_m": float(np.percentile(d, 95)), "max_m": float(d.max())}


def fly_in_sim(log: FlightLog, *, out_dir: str | Path = ".", allocator: str = "learned",
               timeout_s: float = DEFAULT_TIMEOUT_S, status=None) -> SimReplay:
    """Upload the log's mission to a fresh simulated autopilot, fly it with the companion, compare."""
    from companion.flight.app import Companion, CompanionConfig
    from companion.mission.geodesy import LocalProjection
    from companion.sim import SimAutopilot
    from companion.sim.gcs import Gcs, GcsError

    mission = log.require_mission()
    autopilot = log.autopilot or guess_autopilot(mission)
    origin = log.origin or log.home
    if origin is None:
        raise LogError(f"{log.path} gives neither the EKF origin nor home, so the sim cannot be put where the "
                       "vehicle was; use a log that includes GPS_GLOBAL_ORIGIN, HOME_POSITION or the mission's home.")
    items = for_autopilot(mission, autopilot).items
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tlog = out / "sim-flight.tlog"
    with SimAutopilot(autopilot, origin=tuple(origin)) as sim:
        try:
            with Gcs(sim.url("gcs")) as gcs:
                gcs.wait_heartbeat()
                up = gcs.upload(items)
        except GcsError as e:
            raise RuntimeError(f"the simulated autopilot did not take the logged mission ({e}); "
                               "check the log's mission with 'companion plan'.") from None
        if not up.accepted:
            raise RuntimeError(f"the simulated {autopilot} refused the logged mission (MAV_MISSION_RESULT "
                               f"{up.result}), as the real one would; check it with 'companion plan'.")
        cfg = CompanionConfig(connect=sim.url("onboard"), allocator=allocator, arm=True, log_path=str(tlog),
                              mission_wait_s=10.0, once=True)
        app = Companion(cfg, status=status)
        done = {}
        worker = threading.Thread(target=lambda: done.setdefault("report", app.run()), daemon=True)
        worker.start()
        worker.join(timeout_s)
        if worker.is_alive():
            app.stop(f"the replay in the sim ran past {timeout_s:.0f} s: streaming stopped, hold requested.")
            worker.join(10.0)
    report = done.get("report")
    if report is None:
        raise RuntimeError("the companion did not finish in the sim; see its status lines above.")
    sim_log = read_log(tlog)
    result = SimReplay(tlog=tlog, log=sim_log, report=report, autopilot=autopilot, origin=tuple(origin))
    proj = LocalProjection(*(log.home or origin))
    note = None
    try:
        _, original, _ = log.flown_path(proj)
        _, flown, _ = sim_log.flown_path(proj)
    except LogError:
        try:  # local positions only: the sim's origin was put at the log's home, take the frames as one
            _, original, _ = log.flown_path(None)
            _, flown, _ = sim_log.flown_path(None)
        except LogError:
            return result
        note = "the log has no global reference for its local positions: both tracks compared in their EKF frames"
    result.comparison = compare_tracks(original, flown)
    if note and result.comparison:
        result.comparison["note"] = note
    if result.comparison:
        result.comparison["original_s"] = log.duration
        result.comparison["sim_s"] = sim_log.duration
    return result
