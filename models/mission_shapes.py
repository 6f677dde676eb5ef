"""Generated mission legs (NED, metres) for the time-optimal warm start's data: lawn-mower
surveys, corridor scans and random 3D routes at realistic mission sizes (segments ~5..150 m).

Every generator takes a numpy Generator and the waypoint count n and returns (n, 3) floats with
no repeated consecutive point. Altitude is -z (NED).
"""
from __future__ import annotations

import numpy as np

KINDS = ("survey", "corridor", "route")


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _finish(xy: np.ndarray, z: np.ndarray, rng) -> np.ndarray:
    xy = xy @ _rot(rng.uniform(0, 2 * np.pi)).T
    w = np.c_[xy, z]
    keep = np.r_[True, np.linalg.norm(np.diff(w, axis=0), axis=1) > 0.5]
    return w[keep]


def survey(rng, n: int) -> np.ndarray:
    """Lawn-mower survey: parallel passes (30..150 m) joined by short turns (spacing 5..40 m), at one
    altitude; with probability 0.4 a climbing transit from the take-off point to the first pass."""
    transit = n >= 5 and rng.random() < 0.4
    k = n - (1 if transit else 0)
    length = rng.uniform(30, 150)
    spacing = rng.uniform(5, 40)
    alt = rng.uniform(15, 60)
    pts = []
    for p in range(k // 2 + 1):
        y = p * spacing
        a, b = (0.0, length) if p % 2 == 0 else (length, 0.0)
        pts += [(a, y), (b, y)]
    xy = np.array(pts[:k], float)
    xy += rng.normal(0, 0.3, xy.shape)  # GNSS-rounded, hand-edited corners are never exact
    z = np.full(k, -alt)
    if transit:
        start = xy[0] + rng.uniform(-60, 60, 2)
        xy, z = np.r_[[start], xy], np.r_[0.0 - rng.uniform(0, 3), z]
    return _finish(xy, z, rng)


def corridor(rng, n: int) -> np.ndarray:
    """Corridor scan: a polyline centre line (3..6 vertices, 30..150 m legs, turns up to 70 deg) flown
    out and back at lateral offsets (2 or 3 passes), joined by short cross segments; the first
    pass may climb gently."""
    n_c = int(rng.integers(3, 7))
    head = rng.uniform(0, 2 * np.pi)
    c = [np.zeros(2)]
    for _ in range(n_c - 1):
        head += rng.uniform(-1.2, 1.2)
        c.append(c[-1] + rng.uniform(30, 150) * np.array([np.cos(head), np.sin(head)]))
    c = np.array(c)
    d = np.diff(c, axis=0)
    nrm = np.c_[-d[:, 1], d[:, 0]] / np.linalg.norm(d, axis=1)[:, None]
    vn = np.r_[[nrm[0]], (nrm[:-1] + nrm[1:]) / 2, [nrm[-1]]]   # vertex normals (miter-ish)
    vn /= np.linalg.norm(vn, axis=1)[:, None]
    width = rng.uniform(10, 40)
    passes = int(rng.integers(2, 4))
    pts = []
    for p in range(passes):
        off = (p - (passes - 1) / 2) * width / max(passes - 1, 1)
        line = c + off * vn
        pts.extend(line if p % 2 == 0 else line[::-1])
    pts = np.array(pts)
    while len(pts) < n:   # more waypoints wanted: another round of passes
        pts = np.r_[pts, pts[::-1][1:] + rng.normal(0, 1.0, (len(pts) - 1, 2))]
    xy = pts[:n]
    alt = rng.uniform(20, 60)
    z = -alt + np.cumsum(np.r_[0, rng.normal(0, 1.0, n - 1)])
    return _finish(xy, z, rng)


def route(rng, n: int) -> np.ndarray:
    """Random 3D route: log-uniform segments 5..150 m, heading changes up to +-pi, climbs and
    descents at flight-path angles up to ~35 deg (mostly level)."""
    L = np.exp(rng.uniform(np.log(5), np.log(150), n - 1))
    head = np.cumsum(rng.uniform(-np.pi, np.pi, n - 1) * rng.uniform(0.2, 1.0))
    gamma = np.where(rng.random(n - 1) < 0.5, 0.0, rng.uniform(-0.6, 0.6, n - 1))
    d = np.c_[L * np.cos(gamma) * np.cos(head), L * np.cos(gamma) * np.sin(head), -L * np.sin(gamma)]
    w = np.r_[[np.zeros(3)], np.cumsum(d, axis=0)]
    w[:, 2] -= rng.uniform(10, 50)
    return _finish(w[:, :2], w[:, 2], rng)


def mission(rng, n: int, kind: str | None = None) -> tuple[str, np.ndarray]:
    """(kind, waypoints) of one generated mission leg with (about) n waypoints (exactly n unless a
    corner merged)."""
    kind = kind or KINDS[int(rng.integers(len(KINDS)))]
    return kind, {"survey": survey, "corridor": corridor, "route": route}[kind](rng, n)
