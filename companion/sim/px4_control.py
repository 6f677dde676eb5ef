"""PX4's multicopter position controller (mc_pos_control, PositionControl.cpp), re-stated.

Order of operations as in PX4 v1.14-1.17:
  1. position P (MPC_XY_P, MPC_Z_P) + velocity feed-forward -> velocity setpoint; the horizontal
     part is limited to the horizontal speed limit giving priority to the position term over
     the feed-forward (ControlMath::constrainXY); vertical limited to the climb/descent limits;
  2. velocity PID (MPC_*_VEL_P/I/D_ACC; D on the estimator's filtered velocity derivative) +
     acceleration feed-forward -> acceleration setpoint;
  3. acceleration -> thrust: body z from the horizontal acceleration and gravity only
     (MPC_ACC_DECOUPLE 1), tilt limited to MPC_TILTMAX_AIR, collective thrust from the vertical
     acceleration and the hover thrust, at least MPC_THR_MIN;
  4. saturation: vertical first, keeping MPC_THR_XY_MARG for the horizontal, which gets what
     is left of MPC_THR_MAX;
  5. anti-windup: vertical integral frozen when the thrust saturates in the direction of the
     error, clamped to +-g; horizontal tracking anti-windup with gain 2 / MPC_XY_VEL_P_ACC.
Thrust is normalised and NED (z negative = up), as PX4's thr_sp.
"""
from __future__ import annotations

import math

from companion.sim.dynamics import G

# PX4 defaults (mc_pos_control_params.c / multicopter_*_params.c); the reference ULogs agree
PX4_CONTROL_DEFAULTS = {
    "MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_Z_VEL_D_ACC": 0.0,
    "MPC_THR_HOVER": 0.5, "MPC_THR_MIN": 0.12, "MPC_THR_MAX": 1.0, "MPC_THR_XY_MARG": 0.3,
    "MPC_TILTMAX_AIR": 45.0, "MPC_USE_HTE": 1,
}


def _nan(x: float) -> bool:
    return x != x


def constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, vmax: float) -> tuple[float, float]:
    """ControlMath::constrainXY: v0 + v1 limited to vmax, v0 (the position term) kept whole
    as long as it fits by itself; otherwise v0 scaled to vmax."""
    sx, sy = v0x + v1x, v0y + v1y
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(v0x, v0y)
    if n0 >= vmax:
        return v0x / n0 * vmax, v0y / n0 * vmax
    n1 = math.hypot(v1x, v1y)
    if n1 < 1e-9:
        return v0x, v0y
    # largest s with |v0 + s v1| = vmax along v1
    ux, uy = v1x / n1, v1y / n1
    b = v0x * ux + v0y * uy
    c = n0 * n0 - vmax * vmax
    s = -b + math.sqrt(max(b * b - c, 0.0))
    return v0x + s * ux, v0y + s * uy


class PX4PositionControl:
    """One instance per vehicle; `params` is the autopilot's live parameter dict (PARAM_SET
    takes effect at the next update)."""

    def __init__(self, params: dict[str, float]) -> None:
        self.params = params
        self.hover_thrust = float(params.get("MPC_THR_HOVER", 0.5))
        self.reset()

    def reset(self) -> None:
        self.ix = self.iy = self.iz = 0.0          # velocity integrals, m/s^2
        self.thr = (0.0, 0.0, -self.hover_thrust)
        self.vel_sp = (0.0, 0.0, 0.0)
        self.acc_sp = (0.0, 0.0, 0.0)

    def _p(self, name: str) -> float:
        v = self.params.get(name)
        return PX4_CONTROL_DEFAULTS[name] if v is None else v

    def update(self, dt: float, pos, vel, vel_dot, sp_pos, sp_vel, sp_acc,
               xy_vel_max: float, z_up_max: float, z_dn_max: float) -> tuple[float, float, float]:
        """One controller step; setpoint components may be NaN (not controlled) and sp_* None."""
        p = self._p
        hover = self.hover_thrust if p("MPC_USE_HTE") else p("MPC_THR_HOVER")
        # --- 1. position -> velocity setpoint
        kxy, kz = p("MPC_XY_P"), p("MPC_Z_P")
        ppx = ppy = ppz = 0.0
        if sp_pos is not None:
            if not _nan(sp_pos[0]):
                ppx = (sp_pos[0] - pos[0]) * kxy
            if not _nan(sp_pos[1]):
                ppy = (sp_pos[1] - pos[1]) * kxy
            if not _nan(sp_pos[2]):
                ppz = (sp_pos[2] - pos[2]) * kz
        ffx = ffy = ffz = 0.0
        if sp_vel is not None:
            ffx = 0.0 if _nan(sp_vel[0]) else sp_vel[0]
            ffy = 0.0 if _nan(sp_vel[1]) else sp_vel[1]
            ffz = 0.0 if _nan(sp_vel[2]) else sp_vel[2]
        vsx, vsy = constrain_xy(ppx, ppy, ffx, ffy, xy_vel_max)
        vsz = min(max(ppz + ffz, -z_up_max), z_dn_max)
        self.vel_sp = (vsx, vsy, vsz)
        # --- 2. velocity PID -> acceleration setpoint
        kpx, kix, kdx = p("MPC_XY_VEL_P_ACC"), p("MPC_XY_VEL_I_ACC"), p("MPC_XY_VEL_D_ACC")
        kpz, kiz, kdz = p("MPC_Z_VEL_P_ACC"), p("MPC_Z_VEL_I_ACC"), p("MPC_Z_VEL_D_ACC")
        self.iz = min(max(self.iz, -G), G)
        ex, ey, ez = vsx - vel[0], vsy - vel[1], vsz - vel[2]
        asx = kpx * ex + self.ix - kdx * vel_dot[0]
        asy = kpx * ey + self.iy - kdx * vel_dot[1]
        asz = kpz * ez + self.iz - kdz * vel_dot[2]
        if sp_acc is not None:
            asx += 0.0 if _nan(sp_acc[0]) else sp_acc[0]
            asy += 0.0 if _nan(sp_acc[1]) else sp_acc[1]
            asz += 0.0 if _nan(sp_acc[2]) else sp_acc[2]
        self.acc_sp = (asx, asy, asz)
        # --- 3. acceleration -> thrust (decoupled: horizontal acceleration sets the tilt)
        bx, by, bz = -asx, -asy, G
        n = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / n, by / n, bz / n
        tilt_max = math.radians(p("MPC_TILTMAX_AIR"))
        if math.acos(min(1.0, bz)) > tilt_max:
            h = math.hypot(bx, by)
            bx, by, bz = bx / h * math.sin(tilt_max), by / h * math.sin(tilt_max), math.cos(tilt_max)
        thr_min, thr_max = p("MPC_THR_MIN"), p("MPC_THR_MAX")
        thrust_ned_z = asz * (hover / G) - hover
        collective = min(thrust_ned_z / bz, -thr_min)
        tx, ty, tz = bx * collective, by * collective, bz * collective
        # vertical anti-windup: no integration into a saturated thrust
        if (tz >= -thr_min and ez >= 0.0) or (tz <= -thr_max and ez <= 0.0):
            ez = 0.0
        # --- 4. vertical priority with a horizontal margin
        txy = math.hypot(tx, ty)
        margin = min(txy, p("MPC_THR_XY_MARG"))
        tz = max(tz, -math.sqrt(max(thr_max * thr_max - margin * margin, 0.0)))
        rest = thr_max * thr_max - tz * tz
        txy_max = math.sqrt(rest) if rest > 0.0 else 0.0
        if txy > txy_max:
            tx, ty = tx / txy * txy_max, ty / txy * txy_max
        # --- 5. horizontal tracking anti-windup
        ax_prod, ay_prod = tx * (G / hover), ty * (G / hover)
        if asx * asx + asy * asy > ax_prod * ax_prod + ay_prod * ay_prod:
            arw = 2.0 / kpx
            ex -= arw * (asx - ax_prod)
            ey -= arw * (asy - ay_prod)
        self.ix += ex * kix * dt
        self.iy += ey * kix * dt
        self.iz += ez * kiz * dt
        self.thr = (tx, ty, tz)
        return self.thr
