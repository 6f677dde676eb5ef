"""ArduCopter's position controller (AC_PosControl), simplified but with its structure and names.

Horizontal: position error -> sqrt_controller (PSC_POSXY_P, braking at the horizontal
acceleration limit) + velocity feed-forward, limited to the speed limit -> velocity PID
(PSC_VELXY_P/I/D, integrator limited to PSC_VELXY_IMAX cm/s^2) + acceleration feed-forward ->
limited to the lean angle ANGLE_MAX (centidegrees): |a_xy| <= g tan(ANGLE_MAX).
Vertical: sqrt_controller (PSC_POSZ_P) -> climb/descent limits -> PSC_VELZ_P -> acceleration
target -> an integrator on the acceleration error (PSC_ACCZ_I, the learned-throttle role of the
ACCZ PID) -> throttle about MOT_THST_HOVER (hover learning assumed converged).
Output: normalised NED thrust vector, as the PX4 controller's, for the same airframe model.
"""
from __future__ import annotations

import math

from companion.sim.dynamics import G

AP_CONTROL_DEFAULTS = {
    "PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_VELXY_I": 1.0, "PSC_VELXY_D": 0.5, "PSC_VELXY_IMAX": 1000.0,
    "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0, "PSC_ACCZ_P": 0.5, "PSC_ACCZ_I": 1.0,
    "ANGLE_MAX": 3000.0, "MOT_THST_HOVER": 0.35, "WPNAV_ACCEL": 250.0, "WPNAV_ACCEL_Z": 100.0,
}


def sqrt_controller(err: float, kp: float, accel: float) -> float:
    """AP_Math sqrt_controller: P near the target, sqrt(2 a |e|) beyond, equal slope where they meet."""
    if accel <= 0.0:
        return kp * err
    lin = accel / (kp * kp)
    e = abs(err)
    v = kp * e if e <= lin else math.sqrt(2.0 * accel * (e - lin / 2.0))
    return math.copysign(v, err)


class ArduPilotPositionControl:
    def __init__(self, params: dict[str, float]) -> None:
        self.params = params
        self.hover_thrust = float(params.get("MOT_THST_HOVER", 0.35))
        self.reset()

    def reset(self) -> None:
        self.ix = self.iy = self.iz = 0.0
        self.thr = (0.0, 0.0, -self.hover_thrust)
        self.vel_sp = (0.0, 0.0, 0.0)

    def _p(self, name: str) -> float:
        v = self.params.get(name)
        return AP_CONTROL_DEFAULTS[name] if v is None else v

    def update(self, dt: float, pos, vel, vel_dot, sp_pos, sp_vel, sp_acc,
               xy_vel_max: float, z_up_max: float, z_dn_max: float) -> tuple[float, float, float]:
        p = self._p
        acc_xy = p("WPNAV_ACCEL") * 0.01
        acc_z = p("WPNAV_ACCEL_Z") * 0.01
        nan = lambda x: x != x
        # --- position -> velocity (sqrt controller along the error vector)
        vx = vy = vz = 0.0
        if sp_pos is not None and not nan(sp_pos[0]) and not nan(sp_pos[1]):
            ex, ey = sp_pos[0] - pos[0], sp_pos[1] - pos[1]
            e = math.hypot(ex, ey)
            if e > 1e-9:
                s = sqrt_controller(e, p("PSC_POSXY_P"), acc_xy)
                vx, vy = ex / e * s, ey / e * s
        if sp_pos is not None and not nan(sp_pos[2]):
            vz = sqrt_controller(sp_pos[2] - pos[2], p("PSC_POSZ_P"), acc_z)
        if sp_vel is not None:
            vx += 0.0 if nan(sp_vel[0]) else sp_vel[0]
            vy += 0.0 if nan(sp_vel[1]) else sp_vel[1]
            vz += 0.0 if nan(sp_vel[2]) else sp_vel[2]
        h = math.hypot(vx, vy)
        if h > xy_vel_max:
            vx, vy = vx / h * xy_vel_max, vy / h * xy_vel_max
        vz = min(max(vz, -z_up_max), z_dn_max)
        self.vel_sp = (vx, vy, vz)
        # --- velocity PID -> acceleration, lean-angle limited
        kp, ki, kd = p("PSC_VELXY_P"), p("PSC_VELXY_I"), p("PSC_VELXY_D")
        imax = p("PSC_VELXY_IMAX") * 0.01
        ex, ey = vx - vel[0], vy - vel[1]
        ax = kp * ex + self.ix - kd * vel_dot[0]
        ay = kp * ey + self.iy - kd * vel_dot[1]
        if sp_acc is not None:
            ax += 0.0 if nan(sp_acc[0]) else sp_acc[0]
            ay += 0.0 if nan(sp_acc[1]) else sp_acc[1]
        a_lim = G * math.tan(math.radians(min(p("ANGLE_MAX") * 0.01, 80.0)))
        an = math.hypot(ax, ay)
        if an > a_lim:
            ax, ay = ax / an * a_lim, ay / an * a_lim
        else:                                   # integrate only while not at the lean limit
            self.ix = max(-imax, min(imax, self.ix + ki * ex * dt))
            self.iy = max(-imax, min(imax, self.iy + ki * ey * dt))
        # --- vertical: velocity P -> acceleration target -> throttle
        az = p("PSC_VELZ_P") * (vz - vel[2])
        if sp_acc is not None and not nan(sp_acc[2]):
            az += sp_acc[2]
        az = max(-acc_z * 2.0, min(acc_z * 2.0, az))
        self.iz = max(-G, min(G, self.iz + p("PSC_ACCZ_I") * (az - vel_dot[2]) * dt))
        up = G - (az + self.iz)                       # specific force needed upward, m/s^2
        hover = self.hover_thrust
        tz = -max(0.05, min(1.0, hover * up / G))
        # horizontal thrust for the horizontal acceleration (the lean angle follows from both)
        tx, ty = ax * hover / G, ay * hover / G
        txy = math.hypot(tx, ty)
        rest = 1.0 - tz * tz                          # full throttle: vertical first
        if txy > 0.0 and txy * txy > rest:
            k = math.sqrt(max(rest, 0.0)) / txy
            tx, ty = tx * k, ty * k
        self.thr = (tx, ty, tz)
        return self.thr
