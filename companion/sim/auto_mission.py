"""AUTO mission mode: the autopilot flies the uploaded mission itself.

Two parts, both plain classes stepped in simulated time:

* `AutoTrajectory` - PX4's FlightTaskAuto setpoint generator, re-stated: the vehicle's
  trajectory setpoint (position, velocity, acceleration) heads for the current waypoint at a
  desired speed that is the largest one from which it can still slow, with jerk limit
  MPC_JERK_AUTO and acceleration limit MPC_ACC_HOR, to the speed allowed at the waypoint
  (math::trajectory::computeXYSpeedFromWaypoints); the speed allowed in a corner of angle
  alpha through acceptance radius R is sqrt(MPC_XY_TRAJ_P * MPC_ACC_HOR * R * tan(alpha/2)),
  zero where the mission stops or climbs. The desired velocity is tracked with limited jerk
  and acceleration (VelocitySmoothing); horizontal and vertical limits separate.
* `AutoMission` - the navigator: walks the items, switches to the next waypoint when the
  vehicle (its estimate, not the setpoint) is within the acceptance radius (NAV_ACC_RAD or the
  item's param2) and NAV_MC_ALT_RAD, waits out param1 holds, runs DO items as it passes them
  (camera commands are issued as vehicle commands, as PX4's navigator does), and hands RTL /
  mission end back to the autopilot through `actions`.

ArduPilot AUTO uses the same generator with WPNAV_SPEED, WPNAV_ACCEL, WPNAV_JERK and
WPNAV_RADIUS (its S-curves are not re-stated; the corner speed uses the same formula).

Heading (FlightTaskAuto::_set_heading_from_mode + HeadingSmoothing): the goal is the item's
param4 where PX4 honours it (finite), else by MPC_YAW_MODE: 0/4 the bearing from the vehicle to
the current waypoint, locked once the vehicle is inside the acceptance radius (no spinning on
top of the point), 1 towards home, 2 away from home, 3 along the trajectory's velocity.
ArduPilot: WP_YAW_BEHAVIOR (0 keep, 1/2 the next waypoint, 3 along the course), param4 not used.
The yaw setpoint turns to the goal with its rate limited to MPC_YAWRAUTO_MAX and its
acceleration to MPC_YAWRAUTO_ACC (ArduPilot ATC_SLEW_YAW, ATC_ACCEL_Y_MAX), braking in time;
it goes with its rate (yawspeed) to the vehicle's attitude loop.
The setpoints feed the same position controller and vehicle as offboard setpoints.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from companion.sim.geo import latlon_to_ned

# MAV_CMD
NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RTL, NAV_LAND, NAV_TAKEOFF = 16, 17, 19, 20, 21, 22
DO_CHANGE_SPEED = 178
CAMERA_CMDS = {203, 206, 214, 2000, 2001}       # DIGICAM_CONTROL, SET_CAM_TRIGG_DIST, TRIGG_INTERVAL, IMAGE_START/STOP
POSITION_CMDS = {NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF}
GLOBAL_AMSL_FRAMES, GLOBAL_REL_FRAMES = {0, 5}, {3, 6}
PX4_YAW_MODES = {0: "next_waypoint", 1: "home", 2: "away_from_home", 3: "along_track", 4: "next_waypoint"}
AP_YAW_BEHAVIORS = {0: "hold", 1: "next_waypoint", 2: "next_waypoint", 3: "along_track"}


@dataclass
class AutoConfig:
    cruise: float = 5.0          # MPC_XY_CRUISE (m/s)
    acc_xy: float = 3.0          # MPC_ACC_HOR
    jerk: float = 4.0            # MPC_JERK_AUTO
    traj_p: float = 0.5          # MPC_XY_TRAJ_P: share of acc_xy spent turning
    accept_rad: float = 2.0      # NAV_ACC_RAD
    alt_rad: float = 0.8         # NAV_MC_ALT_RAD
    z_up: float = 3.0            # MPC_Z_V_AUTO_UP
    z_dn: float = 1.5            # MPC_Z_V_AUTO_DN
    acc_up: float = 4.0          # MPC_ACC_UP_MAX
    acc_dn: float = 3.0          # MPC_ACC_DOWN_MAX
    land_speed: float = 0.7      # MPC_LAND_SPEED
    err_max: float = 2.0         # MPC_XY_ERR_MAX: the trajectory waits for a vehicle this far behind
    tko_speed: float = 1.5       # MPC_TKO_SPEED: takeoff climb rate near the ground...
    tko_alt: float = 10.0        # ...up to MPC_LAND_ALT1 above home (as the reference log climbs)
    land_alt2: float = 5.0       # MPC_LAND_ALT2: below it a landing descends at MPC_LAND_SPEED
    yaw_mode: str = "next_waypoint"   # MPC_YAW_MODE / WP_YAW_BEHAVIOR (see the module docstring)
    yaw_param4: bool = True      # PX4 honours a finite param4; ArduCopter does not
    yaw_rate: float = math.radians(60.0)   # MPC_YAWRAUTO_MAX (ATC_SLEW_YAW)
    yaw_acc: float = math.radians(20.0)    # MPC_YAWRAUTO_ACC (ATC_ACCEL_Y_MAX)

    @classmethod
    def from_params(cls, autopilot: str, p: dict) -> "AutoConfig":
        g = p.get
        if autopilot == "px4":
            return cls(cruise=g("MPC_XY_CRUISE", 5.0), acc_xy=g("MPC_ACC_HOR", 3.0), jerk=g("MPC_JERK_AUTO", 4.0),
                       traj_p=g("MPC_XY_TRAJ_P", 0.5), accept_rad=g("NAV_ACC_RAD", 2.0), alt_rad=g("NAV_MC_ALT_RAD", 0.8),
                       z_up=g("MPC_Z_V_AUTO_UP", 3.0), z_dn=g("MPC_Z_V_AUTO_DN", 1.5), acc_up=g("MPC_ACC_UP_MAX", 4.0),
                       acc_dn=g("MPC_ACC_DOWN_MAX", 3.0), land_speed=g("MPC_LAND_SPEED", 0.7),
                       err_max=g("MPC_XY_ERR_MAX", 2.0), tko_speed=g("MPC_TKO_SPEED", 1.5),
                       tko_alt=g("MPC_LAND_ALT1", 10.0), land_alt2=g("MPC_LAND_ALT2", 5.0),
                       yaw_mode=PX4_YAW_MODES.get(int(g("MPC_YAW_MODE", 0)), "next_waypoint"), yaw_param4=True,
                       yaw_rate=math.radians(g("MPC_YAWRAUTO_MAX", 60.0)),
                       yaw_acc=math.radians(g("MPC_YAWRAUTO_ACC", 20.0)))
        cm = 0.01
        return cls(cruise=g("WPNAV_SPEED", 1000.0) * cm, acc_xy=g("WPNAV_ACCEL", 250.0) * cm, jerk=g("WPNAV_JERK", 1.0),
                   traj_p=1.0, accept_rad=g("WPNAV_RADIUS", 200.0) * cm, alt_rad=1.0,
                   z_up=g("WPNAV_SPEED_UP", 250.0) * cm, z_dn=g("WPNAV_SPEED_DN", 150.0) * cm,
                   acc_up=g("WPNAV_ACCEL_Z", 100.0) * cm, acc_dn=g("WPNAV_ACCEL_Z", 100.0) * cm,
                   land_speed=g("LAND_SPEED", 50.0) * cm, tko_speed=g("WPNAV_SPEED_UP", 250.0) * cm, tko_alt=0.0,
                   land_alt2=10.0, yaw_mode=AP_YAW_BEHAVIORS.get(int(g("WP_YAW_BEHAVIOR", 2)), "next_waypoint"),
                   yaw_param4=False, yaw_rate=math.radians(g("ATC_SLEW_YAW", 6000.0) * cm),
                   yaw_acc=math.radians((g("ATC_ACCEL_Y_MAX", 27000.0) or 27000.0) * cm))


def max_speed_from_distance(jerk: float, accel: float, dist: float, final_speed: float) -> float:
    """Largest speed from which a jerk- and acceleration-limited stop to final_speed fits in dist
    (math::trajectory::computeMaxSpeedFromDistance)."""
    b = 4.0 * accel * accel / jerk
    c = -2.0 * accel * max(dist, 0.0) - final_speed * final_speed
    return max(0.5 * (-b + math.sqrt(b * b - 4.0 * c)), 0.0)


def corner_speed(start, end, nxt, cfg: AutoConfig, exit_speed: float) -> float:
    """Speed allowed when passing `end` on the way from `start` to `nxt` (None: stop there)."""
    if nxt is None:
        return 0.0
    dnx, dny = nxt[0] - end[0], nxt[1] - end[1]
    d_next = math.hypot(dnx, dny)
    if d_next < max(cfg.accept_rad, 1e-3) or abs(end[2] - start[2]) >= cfg.alt_rad or abs(nxt[2] - end[2]) >= cfg.alt_rad:
        return 0.0
    ix, iy = end[0] - start[0], end[1] - start[1]
    n_in = math.hypot(ix, iy)
    if n_in < 1e-6:
        return 0.0
    # alpha: angle at `end` between the legs (PX4: between end-start and end-next): pi = straight on
    cos_a = (ix * -dnx + iy * -dny) / (n_in * d_next)   # (end-start).(end-next)
    alpha = math.acos(max(-1.0, min(1.0, cos_a)))
    alpha = min(alpha, math.pi - 1e-6)
    turn = math.sqrt(cfg.traj_p * cfg.acc_xy * cfg.accept_rad * math.tan(alpha / 2.0))
    return min(turn, exit_speed, cfg.cruise)


class AutoTrajectory:
    """Jerk-limited trajectory setpoint toward a target (PX4 FlightTaskAuto + VelocitySmoothing)."""

    def __init__(self, pos, vel=(0.0, 0.0, 0.0)) -> None:
        self.p = list(map(float, pos))
        self.v = list(map(float, vel))
        self.a = [0.0, 0.0, 0.0]

    def reset(self, pos, vel) -> None:
        self.p = list(map(float, pos))
        self.v = list(map(float, vel))
        self.a = [0.0, 0.0, 0.0]

    def desired_velocity(self, target, nxt, cfg: AutoConfig) -> tuple[float, float, float]:
        """Velocity wanted now toward `target`, with `nxt` the following waypoint (None: stop at
        target). As PX4, three points [trajectory position, target, next] and a stop assumed at
        next: speed at next 0 -> speed allowed through target's corner -> speed allowed now."""
        p = self.p
        if nxt is not None and math.hypot(target[0] - p[0], target[1] - p[1]) < cfg.accept_rad \
                and abs(target[2] - p[2]) < cfg.alt_rad:
            # the setpoint is through the waypoint ahead of the vehicle (which the navigator
            # waits for): it turns onto the next leg rather than stopping on the point
            target, nxt = nxt, None
        if nxt is None:
            at_target = 0.0
        else:
            d_next = math.hypot(nxt[0] - target[0], nxt[1] - target[1])
            exit_speed = max_speed_from_distance(cfg.jerk, cfg.acc_xy, d_next, 0.0)
            at_target = corner_speed(p, target, nxt, cfg, exit_speed)
        d = math.hypot(target[0] - p[0], target[1] - p[1])
        xy_speed = min(cfg.cruise, max_speed_from_distance(cfg.jerk, cfg.acc_xy, d, at_target))
        dz = target[2] - p[2]
        z_lim = cfg.z_dn if dz > 0 else cfg.z_up
        z_acc = cfg.acc_dn if dz > 0 else cfg.acc_up
        z_speed = min(z_lim, max_speed_from_distance(cfg.jerk, z_acc, abs(dz), 0.0))
        ex, ey = target[0] - p[0], target[1] - p[1]
        d3 = math.sqrt(ex * ex + ey * ey + dz * dz)
        if d3 < 1e-6:
            return 0.0, 0.0, 0.0
        s = math.hypot(xy_speed, z_speed)
        vx, vy, vz = ex / d3 * s, ey / d3 * s, dz / d3 * s
        h = math.hypot(vx, vy)
        if h > xy_speed:                       # clampToXYNorm / clampToZNorm
            vx, vy = vx / h * xy_speed, vy / h * xy_speed
        vz = max(-z_speed, min(z_speed, vz))
        return vx, vy, vz

    def step(self, dt: float, vel_sp, cfg: AutoConfig, vehicle_pos=None) -> None:
        """Track vel_sp with |jerk| <= MPC_JERK_AUTO and the acceleration limits. As PX4, the
        trajectory's clock slows by 1 - e / MPC_XY_ERR_MAX while the vehicle is e metres behind."""
        if vehicle_pos is not None and cfg.err_max > 0:
            ex, ey = self.p[0] - vehicle_pos[0], self.p[1] - vehicle_pos[1]
            if ex * self.v[0] + ey * self.v[1] >= 0.0:          # not when the vehicle is ahead
                dt *= 1.0 - min(1.0, math.hypot(ex, ey) / cfg.err_max)
            if dt <= 0.0:
                return
        j = cfg.jerk
        a, v = self.a, self.v
        # horizontal as one vector: a straight leg stays straight
        dvx, dvy = vel_sp[0] - v[0], vel_sp[1] - v[1]
        dv = math.hypot(dvx, dvy)
        amag = min(cfg.acc_xy, math.sqrt(2.0 * j * dv)) if dv > 1e-9 else 0.0
        # acceleration wanted now: enough to close dv while leaving room to ramp a back to zero
        adx, ady = (dvx / dv * amag, dvy / dv * amag) if dv > 1e-9 else (0.0, 0.0)
        jx, jy = (adx - a[0]) / dt, (ady - a[1]) / dt
        jn = math.hypot(jx, jy)
        if jn > j:
            jx, jy = jx / jn * j, jy / jn * j
        a[0] += jx * dt
        a[1] += jy * dt
        an = math.hypot(a[0], a[1])
        if an > cfg.acc_xy:
            a[0], a[1] = a[0] / an * cfg.acc_xy, a[1] / an * cfg.acc_xy
        dvz = vel_sp[2] - v[2]
        az_lim = cfg.acc_dn if dvz > 0 else cfg.acc_up
        azd = math.copysign(min(az_lim, math.sqrt(2.0 * j * abs(dvz))), dvz)
        a[2] += max(-j * dt, min(j * dt, azd - a[2]))
        for i in range(3):
            v[i] += a[i] * dt
            self.p[i] += v[i] * dt

    @property
    def setpoint(self):
        return tuple(self.p), tuple(self.v), tuple(self.a)


class AutoMission:
    """Flies `items` (companion.mission.model.MissionItem) from `start_index`.

    frame: (lat0, lon0, ground_alt_amsl) of the local NED frame; home_ned: where the vehicle
    armed (relative altitudes count from it). `actions` collects what the autopilot must do:
    ("command", cmd, [p1..p7], seq) for DO items executed, ("reached", seq), ("rtl",), ("done",)."""

    def __init__(self, items, frame, home_ned, cfg: AutoConfig, *, start_index: int = 0,
                 vehicle_pos=(0.0, 0.0, 0.0), vehicle_vel=(0.0, 0.0, 0.0), vehicle_yaw: float = 0.0) -> None:
        self.items = list(items)
        self.frame = frame
        self.home = tuple(home_ned)
        self.cfg = cfg
        self.index = start_index
        self.traj = AutoTrajectory(vehicle_pos, vehicle_vel)
        self.actions: list = []
        self.reached: list[tuple[float, int, tuple]] = []     # (t, seq, vehicle position) for tests
        self.hold_until: float | None = None
        self.finished = False
        self.landing = False
        self.t = 0.0
        self._target = None
        self.yaw_sp, self.yaw_rate_sp = float(vehicle_yaw), 0.0     # the heading setpoint and its rate
        self._yaw_goal: float | None = None
        self._advance(start=True)

    # --- geometry ---------------------------------------------------------------------------
    def item_ned(self, it) -> tuple[float, float, float] | None:
        """NED position of a position item; NaN lat/lon (or 0,0 for takeoff) = where the vehicle is."""
        if it.command not in POSITION_CMDS:
            return None
        lat, lon, alt = it.x, it.y, it.z
        if it.frame in GLOBAL_AMSL_FRAMES:
            z = -(alt - self.frame[2])
        elif it.frame in GLOBAL_REL_FRAMES:
            z = self.home[2] - alt
        else:
            z = alt                                       # local NED frame: z as given
        if it.frame in GLOBAL_AMSL_FRAMES | GLOBAL_REL_FRAMES:
            if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0.0 and lon == 0.0) or it.command == NAV_TAKEOFF:
                return None, None, z                      # "here": filled in from the vehicle
            n, e = latlon_to_ned(lat, lon, self.frame[0], self.frame[1])
            return n, e, z
        return lat, lon, z

    def _next_position(self, k: int):
        """The next position target after item k (navigator's triplet.next), None where the
        vehicle must stop first: a hold, takeoff, loiter, RTL or the end of the mission."""
        it = self.items[k]
        if it.command in (NAV_TAKEOFF, NAV_LOITER_UNLIM, NAV_LAND) or \
                (it.command in (NAV_WAYPOINT, NAV_LOITER_TIME) and it.param1 > 0):
            return None
        for j in range(k + 1, len(self.items)):
            c = self.items[j].command
            if c == NAV_RTL:
                return None
            if c in POSITION_CMDS:
                p = self.item_ned(self.items[j])
                return None if p[0] is None else p
        return None

    # --- navigator --------------------------------------------------------------------------
    def _advance(self, start: bool = False) -> None:
        """Move to the next position item, executing DO items on the way."""
        if not start:
            self.index += 1
        while self.index < len(self.items):
            it = self.items[self.index]
            c = it.command
            if c == DO_CHANGE_SPEED:
                if it.param2 > 0:
                    self.cfg.cruise = float(it.param2)
            elif c in CAMERA_CMDS:
                self.actions.append(("command", c, [it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z],
                                     it.seq))
            elif c == NAV_RTL:
                self.actions.append(("rtl",))
                self.finished = True
                return
            elif c in POSITION_CMDS:
                p = self.item_ned(it)
                tp = self.traj.p
                # NAV_LAND: first over the spot at the present altitude, then straight down
                z = tp[2] if c == NAV_LAND else p[2]
                self._target = (tp[0] if p[0] is None else p[0], tp[1] if p[1] is None else p[1], z)
                self.hold_until = None
                self._yaw_goal = None if self.cfg.yaw_mode == "next_waypoint" else self._yaw_goal
                return
            self.index += 1
        self.finished = True
        self.actions.append(("done",))

    def _heading_goal(self, est_pos) -> float:
        """The heading AUTO wants now (see the module docstring)."""
        cfg, it = self.cfg, self.current_item()
        if it is not None and cfg.yaw_param4 and it.command in POSITION_CMDS and math.isfinite(it.param4):
            return math.radians(it.param4)
        mode, tgt = cfg.yaw_mode, self._target
        if mode == "next_waypoint" and tgt is not None and not self.finished:
            dx, dy = tgt[0] - est_pos[0], tgt[1] - est_pos[1]
            rad = it.param2 if (it is not None and it.command == NAV_WAYPOINT and it.param2 > 0) else cfg.accept_rad
            if math.hypot(dx, dy) > rad:
                self._yaw_goal = math.atan2(dy, dx)
            elif self._yaw_goal is None:
                self._yaw_goal = self.yaw_sp          # inside the radius: locked where it is
        elif mode in ("home", "away_from_home"):
            dx, dy = self.home[0] - est_pos[0], self.home[1] - est_pos[1]
            if math.hypot(dx, dy) > cfg.accept_rad:
                self._yaw_goal = math.atan2(dy, dx) + (0.0 if mode == "home" else math.pi)
        elif mode == "along_track":
            v = self.traj.v
            if math.hypot(v[0], v[1]) > 0.5:
                self._yaw_goal = math.atan2(v[1], v[0])
        return self.yaw_sp if self._yaw_goal is None else self._yaw_goal

    def _step_heading(self, dt: float, est_pos) -> None:
        """Turn the heading setpoint to the goal within the yaw rate and acceleration limits."""
        cfg = self.cfg
        err = (self._heading_goal(est_pos) - self.yaw_sp + math.pi) % (2.0 * math.pi) - math.pi
        want = math.copysign(min(cfg.yaw_rate, math.sqrt(2.0 * cfg.yaw_acc * abs(err))), err)
        step = cfg.yaw_acc * dt
        self.yaw_rate_sp += max(-step, min(step, want - self.yaw_rate_sp))
        self.yaw_sp = (self.yaw_sp + self.yaw_rate_sp * dt + math.pi) % (2.0 * math.pi) - math.pi

    def current_item(self):
        return self.items[self.index] if self.index < len(self.items) else None

    def step(self, dt: float, est_pos, est_vel, landed: bool = False):
        """One step; returns the trajectory setpoint (pos, vel, acc) for the position controller."""
        self.t += dt
        cfg = self.cfg
        self._step_heading(dt, est_pos)
        if self.finished or self._target is None:
            self.traj.step(dt, (0.0, 0.0, 0.0), cfg)             # brake to a stop and hold
            return self.traj.setpoint
        it = self.items[self.index]
        tgt = self._target
        if self.landing:
            # NAV_LAND: over the spot, descend (MPC_Z_V_AUTO_DN, MPC_LAND_SPEED below MPC_LAND_ALT2)
            # until the ground stops us
            vz = cfg.land_speed if self.home[2] - est_pos[2] < cfg.land_alt2 else max(cfg.z_dn, cfg.land_speed)
            self.traj.reset((tgt[0], tgt[1], est_pos[2]), (0.0, 0.0, vz))
            return (tgt[0], tgt[1], float("nan")), (0.0, 0.0, vz), (0.0, 0.0, 0.0)
        if it.command == NAV_TAKEOFF and self.home[2] - est_pos[2] < cfg.tko_alt:
            cfg = replace(cfg, z_up=min(cfg.z_up, cfg.tko_speed))
        vel_sp = self.traj.desired_velocity(tgt, self._next_position(self.index), cfg)
        self.traj.step(dt, vel_sp, cfg, est_pos)
        # acceptance: the vehicle, not the setpoint, must get there
        rad = it.param2 if (it.command == NAV_WAYPOINT and it.param2 > 0) else cfg.accept_rad
        dxy = math.hypot(est_pos[0] - tgt[0], est_pos[1] - tgt[1])
        dz = abs(est_pos[2] - tgt[2])
        if it.command == NAV_TAKEOFF:
            arrived = dz < cfg.alt_rad
        else:
            arrived = dxy < rad and dz < cfg.alt_rad
        if it.command == NAV_LAND:
            arrived = dxy < rad
        if arrived and self.hold_until is None:
            if it.command == NAV_LAND:
                self.landing = True
                return self.traj.setpoint
            if it.command == NAV_LOITER_UNLIM:
                return self.traj.setpoint
            self.reached.append((self.t, it.seq, tuple(est_pos)))
            self.actions.append(("reached", it.seq))
            hold = it.param1 if it.command in (NAV_WAYPOINT, NAV_LOITER_TIME) else 0.0
            self.hold_until = self.t + max(0.0, hold)
        if self.hold_until is not None and self.t >= self.hold_until:
            self._advance()
        return self.traj.setpoint
