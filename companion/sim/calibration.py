"""Replaying real PX4 logs through the simulated vehicle, for calibration tests and the bench.

`load_px4_ulog` reads the few topics needed from a PX4 ULog (pyulog, imported only here);
`replay_setpoints` feeds a logged trajectory_setpoint stream into Multicopter + PX4 position
controller in simulated time and returns the simulated track at the logged estimate's times;
`fit_airframe` grid-fits the airframe lag and drag so that the replay matches the log.
trajectory_setpoint is logged at ~5 Hz while PX4 ran its controller on every setpoint the
companion sent: between two logged samples the setpoint is propagated with its own velocity
and acceleration (p + v t + a t^2/2), which is how a smooth planned trajectory continues.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from companion.mission.model import MissionItem
from companion.sim.dynamics import Airframe, G, Multicopter
from companion.sim.estimator import Estimator
from companion.sim.geo import latlon_to_ned
from companion.sim.px4_control import PX4PositionControl

NAV_STATE_OFFBOARD, NAV_STATE_MISSION = 14, 3


@dataclass
class PX4Log:
    params: dict
    sp_t: np.ndarray            # trajectory_setpoint
    sp_pos: np.ndarray
    sp_vel: np.ndarray
    sp_acc: np.ndarray
    t: np.ndarray               # vehicle_local_position
    pos: np.ndarray
    vel: np.ndarray
    status_t: np.ndarray
    nav_state: np.ndarray
    commands: list              # (t, command, [param1..7])
    ref: tuple[float, float, float]   # local frame origin lat, lon, alt
    hover_thrust: float         # median of PX4's in-flight hover_thrust_estimate
    reached: list               # (t, seq) from mission_result as seq_reached changes
    truth_t: np.ndarray | None = None     # vehicle_local_position_groundtruth (SIH), when logged
    truth_pos: np.ndarray | None = None
    rate_t: np.ndarray | None = None      # vehicle_angular_velocity: body yaw rate (rad/s)
    yaw_rate: np.ndarray | None = None
    att_t: np.ndarray | None = None       # vehicle_attitude: heading (rad)
    yaw: np.ndarray | None = None
    rsp_t: np.ndarray | None = None       # vehicle_rates_setpoint: the attitude loop's yaw rate setpoint
    rsp_yaw: np.ndarray | None = None
    sp_yaw: np.ndarray | None = None      # trajectory_setpoint yaw / yawspeed (at sp_t)
    sp_yawspeed: np.ndarray | None = None

    def window_yaw_rates(self, t0: float, t1: float) -> np.ndarray:
        """The logged body yaw rates (rad/s) between t0 and t1."""
        m = (self.rate_t >= t0) & (self.rate_t <= t1)
        return self.yaw_rate[m]

    def estimate_error_rms(self, t0: float, t1: float) -> float:
        """RMS of the log's own estimate minus SIH ground truth over [t0, t1], less its constant
        part (a frame/baro offset the replay shares, starting from the logged estimate): the
        wander of the logged track that no replay can reproduce."""
        if self.truth_t is None:
            return 0.0
        m = (self.truth_t >= t0) & (self.truth_t <= t1)
        est = np.c_[[np.interp(self.truth_t[m], self.t, self.pos[:, i]) for i in range(3)]].T
        d = est - self.truth_pos[m]
        d -= d.mean(axis=0)
        return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))

    def airframe(self, **over) -> Airframe:
        """The SIH airframe from the log: SIH_MASS and SIH_KDV from the parameters; the full
        thrust from PX4's own hover-thrust estimate (m g / hover), which comes out ~3 % below
        4 x SIH_T_MAX: what the controller really had to work with."""
        p = self.params
        m = p.get("SIH_MASS", 1.0)
        a = Airframe(mass=m, thrust_max=m * G / self.hover_thrust, drag_lin=p.get("SIH_KDV", 1.0))
        return replace(a, **over)

    def nav_intervals(self, nav_state: int) -> list[tuple[float, float]]:
        out, start = [], None
        for t, s in zip(self.status_t, self.nav_state):
            if s == nav_state and start is None:
                start = t
            elif s != nav_state and start is not None:
                out.append((start, t))
                start = None
        if start is not None:
            out.append((start, float(self.t[-1])))
        return out


def load_px4_ulog(path) -> PX4Log:
    from pyulog import ULog
    u = ULog(str(path), ["trajectory_setpoint", "vehicle_local_position", "vehicle_status", "vehicle_command",
                         "hover_thrust_estimate", "mission_result",
                         "vehicle_local_position_groundtruth", "vehicle_angular_velocity", "vehicle_attitude",
                         "vehicle_rates_setpoint"])
    d = {x.name: x.data for x in u.data_list if x.multi_id == 0}
    ts, lp, st = d["trajectory_setpoint"], d["vehicle_local_position"], d["vehicle_status"]
    vec = lambda g, k: np.c_[g[f"{k}[0]"], g[f"{k}[1]"], g[f"{k}[2]"]].astype(float)
    vc = d.get("vehicle_command")
    cmds = []
    if vc is not None:
        for i in range(len(vc["timestamp"])):
            cmds.append((vc["timestamp"][i] / 1e6, int(vc["command"][i]),
                         [float(vc[f"param{k}"][i]) for k in range(1, 8)]))
    return PX4Log(
        params=dict(u.initial_parameters),
        sp_t=ts["timestamp"] / 1e6, sp_pos=vec(ts, "position"), sp_vel=vec(ts, "velocity"), sp_acc=vec(ts, "acceleration"),
        t=lp["timestamp"] / 1e6, pos=np.c_[lp["x"], lp["y"], lp["z"]].astype(float),
        vel=np.c_[lp["vx"], lp["vy"], lp["vz"]].astype(float),
        status_t=st["timestamp"] / 1e6, nav_state=st["nav_state"].astype(int), commands=cmds,
        ref=(float(lp["ref_lat"][-1]), float(lp["ref_lon"][-1]), float(lp["ref_alt"][-1])),
        hover_thrust=_hover_estimate(d.get("hover_thrust_estimate")),
        reached=_reached(d.get("mission_result")),
        truth_t=d["vehicle_local_position_groundtruth"]["timestamp"] / 1e6 if "vehicle_local_position_groundtruth" in d else None,
        truth_pos=(np.c_[[d["vehicle_local_position_groundtruth"][k] for k in "xyz"]].T.astype(float)
                   if "vehicle_local_position_groundtruth" in d else None),
        **_yaw_topics(d),
    )


def _yaw_topics(d: dict) -> dict:
    out = {}
    if "vehicle_angular_velocity" in d:
        av = d["vehicle_angular_velocity"]
        out.update(rate_t=av["timestamp"] / 1e6, yaw_rate=av["xyz[2]"].astype(float))
    if "vehicle_attitude" in d:
        q = d["vehicle_attitude"]
        w, x, y, z = (q[f"q[{i}]"].astype(float) for i in range(4))
        out.update(att_t=q["timestamp"] / 1e6, yaw=np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    if "vehicle_rates_setpoint" in d:
        r = d["vehicle_rates_setpoint"]
        out.update(rsp_t=r["timestamp"] / 1e6, rsp_yaw=r["yaw"].astype(float))
    ts = d["trajectory_setpoint"]
    if "yaw" in ts:
        out.update(sp_yaw=ts["yaw"].astype(float), sp_yawspeed=ts["yawspeed"].astype(float))
    return out


def yaw_rate_stats(rates) -> tuple[float, float]:
    """(p99 of |yaw rate|, RMS), deg/s."""
    r = np.degrees(np.abs(np.asarray(rates, float)))
    r = r[np.isfinite(r)]
    return (float(np.percentile(r, 99)), float(np.sqrt(np.mean(r * r)))) if len(r) else (math.nan, math.nan)


def fit_yaw_rate_loop(logs, taus=(0.2, 0.25, 0.3, 0.35, 0.4, 0.5), accs_deg=(120, 180, 210, 240, 270, 300, 360)):
    """Grid fit of the airframe's yaw-rate lag and acceleration limit: the logged attitude-loop yaw
    rate setpoint (vehicle_rates_setpoint) replayed into dw/dt = clamp((w_sp - w) / tau, +-acc)
    against the logged body rate, RMS summed over the logs. Returns (best (tau, acc rad/s^2), rows)."""
    rows = []
    for tau in taus:
        for acc_d in accs_deg:
            acc = math.radians(acc_d)
            err = 0.0
            for log in logs:
                dt = 0.004
                tt = np.arange(log.rate_t[0], log.rate_t[-1], dt)
                sp = np.interp(tt, log.rsp_t, log.rsp_yaw)
                w, out = float(log.yaw_rate[0]), np.empty(len(tt))
                k = dt / tau
                for i in range(len(tt)):     # plain loop: ~25k steps a log
                    w += max(-acc * dt, min(acc * dt, k * (sp[i] - w)))
                    out[i] = w
                sim = np.interp(log.rate_t, tt, out)
                err += float(np.sqrt(np.mean((sim - log.yaw_rate) ** 2)))
            rows.append((tau, acc_d, math.degrees(err)))
    best = min(rows, key=lambda r: r[2])
    return (best[0], math.radians(best[1])), rows


def _reached(mr) -> list:
    if mr is None:
        return []
    out, last = [], None
    for t, s in zip(mr["timestamp"] / 1e6, mr["seq_reached"]):
        if s != last and s >= 0:
            out.append((float(t), int(s)))
        last = s
    return out


def entry_times(t, pos, points, radius: float) -> list:
    """For each NED point, the first time the track comes within `radius` horizontally
    (searching forward from the previous point's time, as a mission visits them in order)."""
    out, k0 = [], 0
    for p in points:
        d = np.hypot(pos[k0:, 0] - p[0], pos[k0:, 1] - p[1])
        inside = np.nonzero(d < radius)[0]
        if not len(inside):
            out.append(None)
            continue
        k0 += int(inside[0])
        out.append(float(t[k0]))
    return out


def closest_approach(pos, points) -> list:
    return [float(np.min(np.hypot(pos[:, 0] - p[0], pos[:, 1] - p[1]))) for p in points]


def _hover_estimate(h) -> float:
    if h is None:
        return 0.5
    # the estimate starts at MPC_THR_HOVER and converges in flight: the last quarter of the log
    v = h["hover_thrust"][h["valid"].astype(bool)] if "valid" in h else h["hover_thrust"]
    return float(np.median(v[3 * len(v) // 4:])) if len(v) else 0.5


def _setpoint_at(log: PX4Log, i: int, t: float):
    """Logged setpoint i propagated to time t with its own velocity and acceleration."""
    tau = t - log.sp_t[i]
    p, v, a = log.sp_pos[i], log.sp_vel[i], log.sp_acc[i]
    a0 = np.where(np.isfinite(a), a, 0.0)
    v0 = np.where(np.isfinite(v), v, 0.0)
    pos = p + v0 * tau + 0.5 * a0 * tau * tau
    vel = v + a0 * tau
    return tuple(pos), tuple(vel), tuple(a)


def replay_setpoints(log: PX4Log, t0: float, t1: float, frame: Airframe, *, dt: float = 0.004,
                     params: dict | None = None, estimator: Estimator | None = None) -> dict:
    """Fly the logged setpoints from t0 to t1 starting from the logged state at t0."""
    prm = dict(log.params)
    prm.update(params or {})
    k0 = int(np.searchsorted(log.t, t0))
    veh = Multicopter(frame)
    veh.set_state(log.pos[k0], log.vel[k0])
    ctl = PX4PositionControl(prm)
    ctl.hover_thrust = frame.hover_thrust          # hover-thrust estimator converged
    est = estimator or Estimator()
    est.reset(veh.position, veh.velocity)
    lim = (prm["MPC_XY_VEL_MAX"], prm["MPC_Z_VEL_MAX_UP"], prm["MPC_Z_VEL_MAX_DN"])
    out_t = log.t[(log.t >= log.t[k0]) & (log.t <= t1)]
    out = np.zeros((len(out_t), 6))
    j, t = 0, float(log.t[k0])
    i = max(0, int(np.searchsorted(log.sp_t, t, side="right")) - 1)
    while j < len(out_t):
        while i + 1 < len(log.sp_t) and log.sp_t[i + 1] <= t:
            i += 1
        sp = _setpoint_at(log, i, t)
        thr = ctl.update(dt, est.pos, est.vel, est.vel_dot, sp[0], sp[1], sp[2], *lim)
        veh.step(dt, thr)
        est.update(dt, veh.position, veh.velocity)
        t += dt
        while j < len(out_t) and out_t[j] <= t:
            out[j] = (*veh.position, *veh.velocity)
            j += 1
    return dict(t=out_t, pos=out[:, :3], vel=out[:, 3:], log_pos=log.pos[k0:k0 + len(out_t)],
                log_vel=log.vel[k0:k0 + len(out_t)])


def track_metrics(r: dict, log: PX4Log, t0: float, t1: float) -> dict:
    """Position RMS difference, top horizontal speeds, and the lag at the speed limit: the mean
    horizontal distance behind the (propagated) setpoint while the logged speed is above 90 %
    of its peak, i.e. where the vehicle is saturated and slowest to follow."""
    d = np.linalg.norm(r["pos"] - r["log_pos"], axis=1)
    vs = np.hypot(r["vel"][:, 0], r["vel"][:, 1])
    vl = np.hypot(r["log_vel"][:, 0], r["log_vel"][:, 1])
    fast = np.nonzero(vl >= 0.9 * vl.max())[0]
    lag_s, lag_l = [], []
    for k in fast:
        tk = r["t"][k]
        i = max(0, int(np.searchsorted(log.sp_t, tk, side="right")) - 1)
        sp = np.array(_setpoint_at(log, i, tk)[0])
        lag_l.append(np.hypot(*(sp - r["log_pos"][k])[:2]))
        lag_s.append(np.hypot(*(sp - r["pos"][k])[:2]))
    # tracking error as the companion sees it: distance from the latest setpoint, sim and log alike
    sp_idx = np.maximum(0, np.searchsorted(log.sp_t, r["t"], side="right") - 1)
    sp_pos = log.sp_pos[sp_idx]
    ok = np.isfinite(sp_pos).all(axis=1)
    trk_s = np.linalg.norm(r["pos"][ok] - sp_pos[ok], axis=1)
    trk_l = np.linalg.norm(r["log_pos"][ok] - sp_pos[ok], axis=1)
    return dict(pos_rms=float(np.sqrt(np.mean(d * d))), pos_max=float(d.max()),
                track_rms_sim=float(np.sqrt(np.mean(trk_s ** 2))), track_rms_log=float(np.sqrt(np.mean(trk_l ** 2))),
                vmax_sim=float(vs.max()), vmax_log=float(vl.max()), lag_sim=float(np.mean(lag_s)),
                lag_log=float(np.mean(lag_l)), t_fast=(float(r["t"][fast[0]]), float(r["t"][fast[-1]])))


def offboard_window(log: PX4Log, min_alt: float = 2.0) -> tuple[float, float]:
    """The airborne part of the first offboard interval (PX4's takeoff ramp is not replayed)."""
    a, b = log.nav_intervals(NAV_STATE_OFFBOARD)[0]
    up = np.nonzero((log.t >= a) & (log.t <= b) & (-log.pos[:, 2] > min_alt))[0]
    return float(log.t[up[0]]), float(b)


# the saturated horizontal speed the README reports for this SIH vehicle at MPC_TILTMAX_AIR 45
# (measured on another mission, not in these logs): the fit must keep it within 5 %
README_SATURATION_SPEED = 10.2


def fit_airframe(log: PX4Log, t0: float, t1: float, taus=(0.03, 0.05, 0.08, 0.12, 0.18, 0.25),
                 drag_scales=(0.95, 1.0, 1.05, 1.1), drag_quads=(0.0, 0.005, 0.01),
                 v_sat=README_SATURATION_SPEED, sat_tol=0.05) -> tuple[Airframe, list]:
    """Grid search of the thrust lag, a scale on the log's linear drag and a quadratic drag,
    minimising the replay's position RMS among the airframes whose saturation speed stays
    within sat_tol of v_sat. Returns the best airframe and every row (tau, scale, quad, rms, v_sat)."""
    base = log.airframe()
    rows, best = [], (math.inf, base)
    for tau in taus:
        for s in drag_scales:
            for q in drag_quads:
                f = replace(base, tau=tau, drag_lin=base.drag_lin * s, drag_quad=q)
                vs = saturation_speed(f, log.params, dt=0.008)
                r = replay_setpoints(log, t0, t1, f, dt=0.008)
                rms = track_metrics(r, log, t0, t1)["pos_rms"]
                rows.append((tau, s, q, rms, vs))
                if abs(vs - v_sat) <= sat_tol * v_sat and rms < best[0]:
                    best = (rms, f)
    return best[1], rows


def saturation_speed(frame: Airframe, params: dict, *, speed_sp: float = 10.8, duration: float = 25.0,
                     dt: float = 0.004) -> float:
    """Top horizontal speed on a long straight leg whose setpoint runs at speed_sp (as the
    companion planning at 0.9 x MPC_XY_VEL_MAX did)."""
    veh = Multicopter(frame, position=(0.0, 0.0, -50.0))
    veh.set_state((0.0, 0.0, -50.0), (0.0, 0.0, 0.0))
    ctl = PX4PositionControl(params)
    ctl.hover_thrust = frame.hover_thrust
    lim = (params["MPC_XY_VEL_MAX"], params["MPC_Z_VEL_MAX_UP"], params["MPC_Z_VEL_MAX_DN"])
    acc = params.get("MPC_ACC_HOR_MAX", 5.0) * 0.9
    t, top = 0.0, 0.0
    while t < duration:
        # setpoint: accelerate at 0.9 x MPC_ACC_HOR_MAX to speed_sp, then cruise
        ta = speed_sp / acc
        if t < ta:
            x, v, a = 0.5 * acc * t * t, acc * t, acc
        else:
            x, v, a = 0.5 * acc * ta * ta + speed_sp * (t - ta), speed_sp, 0.0
        thr = ctl.update(dt, veh.position, veh.velocity, (veh.ax, veh.ay, veh.az), (x, 0.0, -50.0),
                         (v, 0.0, 0.0), (a, 0.0, 0.0), *lim)
        veh.step(dt, thr)
        top = max(top, math.hypot(veh.vx, veh.vy))
        t += dt
    return top


def read_qgc_wpl(path) -> list[MissionItem]:
    """A QGroundControl WPL 110 text mission (seq current frame command p1-p4 x y z autocontinue)."""
    lines = [l for l in open(path).read().splitlines() if l.strip()]
    if not lines or not lines[0].startswith("QGC WPL"):
        raise ValueError(f"{path}: not a QGC WPL file")
    items = []
    for line in lines[1:]:
        f = line.split("\t")
        items.append(MissionItem(int(f[0]), int(f[2]), int(f[3]), *map(float, f[4:8]), float(f[8]), float(f[9]),
                                 float(f[10]), autocontinue=int(f[11])))
    return items


def waypoints_ned(items, origin) -> list[tuple[int, tuple[float, float]]]:
    """(seq, (north, east)) of every NAV_WAYPOINT in a mission, about origin (lat, lon)."""
    return [(it.seq, latlon_to_ned(it.x, it.y, origin[0], origin[1])) for it in items if it.command == 16]


def fly_mission(autopilot: str, items, origin, *, home=None, timeout: float = 200.0, dt: float = 0.005,
                params: dict | None = None, sample: float = 0.05, with_yaw: bool = False):
    """Fly `items` in AUTO in simulated time with a SimAutopilot (no sockets used, no sleeping):
    arm, AUTO, run until the mission hands over to RTL, ends, lands and disarms, or timeout. Returns the sim and
    its track (t, true NED position); with_yaw also (N, 2) of (heading, body yaw rate) at those times."""
    from companion.sim.autopilot import SimAutopilot
    home_ne = (0.0, 0.0) if home is None else latlon_to_ned(home[0], home[1], origin[0], origin[1])
    sim = SimAutopilot(autopilot, origin=origin, start_ned=home_ne, params=params)
    try:
        if sim.personality.name == "ardupilot":
            sim.ekf_ready = True
            sim._set_mode("GUIDED", source="test")
        sim.set_mission(items)
        assert sim._arm(True, False) == 0, "arming refused"
        sim._set_mode("AUTO.MISSION" if sim.personality.name == "px4" else "AUTO", source="test")
        auto_mode = sim.mode
        t, track, yaw = [], [], []
        while sim.now < timeout and sim.mode == auto_mode and not (sim.auto and sim.auto.finished) \
                and (sim.armed or sim.now < 1.0):
            sim.step_sim(sample, dt)
            t.append(sim.now)
            track.append(sim.vehicle.position.copy())
            yaw.append((sim.vehicle.yaw, sim.vehicle.yaw_rate))
    finally:
        for l in sim.links.values():
            l.close()
    if with_yaw:
        return sim, np.array(t), np.array(track), np.array(yaw)
    return sim, np.array(t), np.array(track)


def fly_plan(plan, autopilot: str = "px4", *, params: dict | None = None, rate_hz: float = 50.0,
             dt: float = 0.004, settle_s: float = 3.0, airframe: Airframe | None = None, seed: int = 0,
             drag_ff: float = 0.0):
    """Fly a companion plan (anything with .state(t) -> position, velocity, acceleration, yaw,
    yaw_rate and .total_time) through the calibrated vehicle in simulated time, the setpoint
    held between ticks at `rate_hz` as the streamer sends it: the offboard flight without the
    sockets. Returns (t, true position (n, 3), (n, 2) heading and body yaw rate) at every tick."""
    from companion.sim.personality import personality
    from companion.sim.vehicle import Limits as VLimits, Target, VehicleModel
    prm = {k: v for k, (v, _) in personality(autopilot).params.items()}
    prm.update(params or {})
    s0 = plan.state(0.0)
    v = VehicleModel(position=tuple(s0.position), autopilot=autopilot, params=prm, airframe=airframe, seed=seed)
    v.yaw = s0.yaw if getattr(s0, "yaw", None) is not None else 0.0
    pl = personality(autopilot).limits(prm)       # what the autopilot clamps an offboard setpoint to
    lim = VLimits(**{k: pl[k] for k in ("xy_vel", "z_up", "z_dn", "acc_xy", "acc_up", "acc_dn")})
    period = 1.0 / rate_hz
    t, T = 0.0, plan.total_time + settle_s
    out_t, out_p, out_y = [], [], []
    next_tick, tgt = 0.0, None
    while t < T:
        if t >= next_tick - 1e-9:
            s = plan.state(t)
            tgt = Target(position=np.asarray(s.position, float), velocity=np.asarray(s.velocity, float),
                         acceleration=np.asarray(s.acceleration, float) + drag_ff * np.asarray(s.velocity, float),
                         yaw=getattr(s, "yaw", None),
                         yaw_rate=getattr(s, "yaw_rate", None))
            next_tick += period
            out_t.append(t)
            out_p.append(v.position.copy())
            out_y.append((v.yaw, v.yaw_rate))
        v.step(dt, tgt, lim, armed=True)
        t += dt
    return np.array(out_t), np.array(out_p), np.array(out_y)


def jerk_rms(t, pos, window_s: float = 1.0) -> float:
    """RMS of the horizontal+vertical jerk of a track: third derivative by a Savitzky-Golay filter
    (cubic, `window_s` long) on the track resampled at 50 Hz; the same filter for every track
    compared, so the estimate's noise counts alike."""
    from scipy.signal import savgol_filter
    t = np.asarray(t, float)
    if len(t) < 10:
        return math.nan
    tt = np.arange(t[0], t[-1], 0.02)
    p = np.c_[[np.interp(tt, t, np.asarray(pos)[:, i]) for i in range(3)]].T
    n = max(5, int(round(window_s / 0.02)) | 1)
    if len(tt) <= n:
        return math.nan
    j = savgol_filter(p, n, 3, deriv=3, delta=0.02, axis=0)
    return float(np.sqrt(np.mean(np.sum(j * j, axis=1))))


@dataclass
class FlightFigures:
    """What a pilot compares, between the first and the last waypoint of a flight."""

    first_to_last_s: float
    corridor_max_m: float          # farthest from the drawn lines, outside the acceptance spheres
    yaw_rate_p99: float            # deg/s
    yaw_rate_rms: float
    jerk_rms: float                # m/s^3
    headings: list                 # heading (deg) at each waypoint's closest approach
    leg_headings: list = None      # heading (deg) at the closest approach to each leg's middle


def flight_figures(t, pos, yaw_t, yaw, yaw_rate, waypoints, radius: float) -> FlightFigures:
    """Figures of a track (t, NED positions) and its attitude (yaw_t, heading rad, yaw rate rad/s)
    against the drawn waypoints (n, 3) with acceptance `radius`: the window runs from entering the
    first waypoint's radius to entering the last's (entry_times, horizontally); a track that never
    reached the last is measured to its end against the waypoints it reached (time: NaN)."""
    from companion.mission.route import polyline_distance
    t, pos = np.asarray(t, float), np.asarray(pos, float)
    w = np.asarray(waypoints, float)
    ins = entry_times(t, pos, w, radius)
    if ins[0] is None:
        return FlightFigures(math.nan, math.nan, math.nan, math.nan, math.nan, [], [])
    # a flight that stopped short: its figures up to the end of its track, no first-to-last time
    t0, t1 = ins[0], ins[-1] if ins[-1] is not None else float(t[-1])
    w_all, w = w, w[: next((i for i, x in enumerate(ins) if x is None), len(w))]
    m = (t >= t0) & (t <= t1)
    dev = polyline_distance(pos[m], w, np.full(len(w), radius))
    ym = (np.asarray(yaw_t) >= t0) & (np.asarray(yaw_t) <= t1)
    p99, rms = yaw_rate_stats(np.asarray(yaw_rate)[ym])
    heads, legs, k = [], [], int(np.searchsorted(t, t0))
    for i, p in enumerate(w):
        h, k = _heading_near(t, pos, yaw_t, yaw, p, radius, k)
        heads.append(h)
        if i + 1 < len(w):
            h, _ = _heading_near(t, pos, yaw_t, yaw, 0.5 * (p + w[i + 1]), radius, k)
            legs.append(h)
    return FlightFigures(t1 - t0 if len(w) == len(w_all) else math.nan, float(dev.max()) if dev.size else 0.0,
                         p99, rms, jerk_rms(t[m], pos[m]), heads, legs)


def _heading_near(t, pos, yaw_t, yaw, point, radius: float, k0: int = 0) -> tuple[float, int]:
    """(heading deg in [0, 360), sample index) at the track's closest approach to `point` on its
    first visit within `radius` from sample k0 on (the nearest sample after k0 where it never came
    that close): points are visited in order, as a mission flies them."""
    d = np.linalg.norm(pos[k0:, :2] - np.asarray(point)[:2], axis=1)
    inside = d < max(radius, 1e-6)
    runs = np.flatnonzero(np.diff(np.r_[0, inside.astype(int), 0]))
    if len(runs):
        a, b = runs[0], runs[1]
        k = k0 + a + int(np.argmin(d[a:b]))
    else:
        k = k0 + int(np.argmin(d))
    return float(np.degrees(np.interp(t[k], yaw_t, np.unwrap(yaw)))) % 360.0, k


def setpoint_lag(log: PX4Log, t0: float, t1: float, dt: float = 0.02) -> dict:
    """How the vehicle (SIH ground truth, else the estimate) lags its logged trajectory setpoint
    (propagated between samples), split along and across the setpoint's velocity: arrays of
    setpoint speed, along-track error (negative: behind), cross-track error, the setpoint's
    lateral acceleration and its turn rate (lateral acceleration / speed), where it moves > 1 m/s."""
    tt = np.arange(t0, t1, dt)
    i = np.maximum(0, np.searchsorted(log.sp_t, tt, side="right") - 1)
    tau = (tt - log.sp_t[i])[:, None]
    v, a = np.nan_to_num(log.sp_vel[i]), np.nan_to_num(log.sp_acc[i])
    sp = log.sp_pos[i] + v * tau + 0.5 * a * tau * tau
    vv = v + a * tau
    src_t, src_p = (log.truth_t, log.truth_pos) if log.truth_t is not None else (log.t, log.pos)
    veh = np.c_[[np.interp(tt, src_t, src_p[:, k]) for k in range(3)]].T
    speed = np.hypot(vv[:, 0], vv[:, 1])
    ok = (speed > 1.0) & np.isfinite(sp).all(axis=1)
    u = vv[ok, :2] / speed[ok, None]
    n = np.c_[-u[:, 1], u[:, 0]]
    e = (veh - sp)[ok, :2]
    a_lat = (a[ok, :2] * n).sum(axis=1)
    return dict(speed=speed[ok], along=(e * u).sum(axis=1), cross=(e * n).sum(axis=1), a_lat=a_lat,
                turn_rate=a_lat / speed[ok])
