"""Mission benchmark: the time-optimal planner (planner.plan_leg) against the old path
(planner.allocate 'optimal' at TVP's total time + planner.scale_to_limits, one factor per leg).

    OPENBLAS_NUM_THREADS=1 python bench/missions.py [--out DIR] [--quick] [--start learned|hand-made]
                                                    [--scaling [--ref REV] [--max-iter N]]

Missions: every file in /work/shared/data/missions the companion's readers can turn into a
route (a DO_JUMP loop is flown once: the jump is dropped), the demo mission, and a generated set
(lawn-mower surveys of 50-500 points, corridor scans, random 3-D routes, holds, speed changes).
Limits: PX4 mission settings (MPC_XY_CRUISE 5, MPC_ACC_HOR 3, MPC_JERK_AUTO 4, MPC_Z_V_AUTO_UP 3,
MPC_Z_V_AUTO_DN 1.5, MPC_ACC_UP_MAX 4, MPC_ACC_DOWN_MAX 3), NAV_ACC_RAD 2 m, corridor 2 m.
Both methods are measured the same way: exact peaks on the polynomials (planner.verify), the
corridor deviation outside the acceptance spheres with the Lipschitz-bounded sampling of
planner.verify.corridor_check (each piece against its own drawn segment and the neighbours).
The new method plans from --start (default learned: the companion's default, the model through
planner's start provider; hand-made: plan_leg's own start), with the convergence stop.
--scaling times plan_leg on surveys of 30/100/300/1000 points (p50 of repeated runs): the learned
start, the hand-made one with the same stop, and the hand-made one with today's fixed 100
iterations, interleaved in the same run (--ref REV: also that git revision's planner).
"""
from __future__ import annotations

import argparse
import functools
import glob
import os
import sys
import time
from dataclasses import dataclass, replace

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]  # bench/planner.py shadows planner
sys.path.insert(0, os.path.dirname(_here))
import numpy as np  # noqa: E402

import planner  # noqa: E402
from planner import LegLimits, plan_leg, stop_and_go_time  # noqa: E402
from planner.verify import LIMIT_NAMES, corridor_check, limit_peaks  # noqa: E402

MISSIONS_DIR = "/work/shared/data/missions"
DEMO = os.path.join(os.path.dirname(_here), "companion", "data", "demo_mission.plan")
PX4 = LegLimits(v_horizontal=5.0, v_up=3.0, v_down=1.5, a_horizontal=3.0, a_up=4.0, a_down=3.0, jerk=4.0)
ACC_RAD = 2.0
CORRIDOR = 2.0


@dataclass
class Leg:
    """Rest to rest: waypoints (n, 3) NED, acceptance radii (n,), the leg's limits."""

    w: np.ndarray
    r: np.ndarray
    limits: LegLimits


# ------------------------------------------------------------------ missions from files


def _companion_readers():
    """read_mission, build_route, offline_origin: today's paths, or where they are moving to."""
    try:
        from companion.mission.files import read_mission
    except ImportError:
        from companion.missionfiles import read_mission
    try:
        from companion.mission.route import build_route
    except ImportError:
        from companion.route import build_route
    return read_mission, build_route


def file_missions():
    out, skipped = {}, []
    try:
        read_mission, build_route = _companion_readers()
    except ImportError as e:
        return out, [f"companion readers not importable ({e})"]
    for path in sorted(glob.glob(os.path.join(MISSIONS_DIR, "*"))) + [DEMO]:
        name = os.path.basename(path)
        try:
            m = read_mission(path)
            items = [it for it in m.items if it.command != 177]  # DO_JUMP: fly the loop once
            if len(items) < len(m.items):
                name += " (jump dropped)"
            home = m.home
            if home is None:
                it = next(i for i in m.items if i.is_global and (i.x, i.y) != (0.0, 0.0))
                home = (it.x, it.y, 0.0)
            autopilot = "ardupilot" if path.endswith(".txt") else "px4"
            route = build_route(items, origin=home, home=home, autopilot=autopilot)
        except Exception as e:  # not plannable: say why once
            skipped.append(f"{name}: {str(e)[:110]}")
            continue
        legs = []
        for leg in route.legs:
            lim = replace(PX4, v_horizontal=min(PX4.v_horizontal, leg.v_horizontal or np.inf),
                          v_up=min(PX4.v_up, leg.v_up or np.inf), v_down=min(PX4.v_down, leg.v_down or np.inf))
            w, idx = planner.merge_repeated(leg.waypoints, 0.1)
            r = np.array([t.acceptance_radius or ACC_RAD for t in leg.targets])[idx]
            if len(w) >= 2:
                legs.append(Leg(w, r, lim))
        if legs:
            out[name] = legs
    return out, skipped


# ------------------------------------------------------------------ generated missions


def survey(n_points, length=120.0, spacing=25.0, alt=-30.0, heading=0.3):
    pts = []
    for i in range(n_points // 2):
        xs = (0.0, length) if i % 2 == 0 else (length, 0.0)
        pts += [[xs[0], i * spacing], [xs[1], i * spacing]]
    p = np.array(pts)
    c, s = np.cos(heading), np.sin(heading)
    p = p @ np.array([[c, s], [-s, c]])
    return np.column_stack([p, np.full(len(p), alt)])


def corridor_scan(passes=3, offsets=20.0, alt=-40.0):
    """Parallel passes along a bent road, alternating direction (QGC corridor scan)."""
    road = np.array([[0, 0], [150, 20], [260, 120], [300, 260], [420, 300.0]])
    d = np.diff(road, axis=0)
    nrm = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1)[:, None]
    # vertex normals: average of the adjacent segment normals (a miter offset)
    vn = np.vstack([nrm[:1], (nrm[:-1] + nrm[1:]) / 2, nrm[-1:]])
    vn /= (vn * np.vstack([nrm[:1], nrm])).sum(1)[:, None]
    pts = []
    for k in range(passes):
        off = (k - (passes - 1) / 2) * offsets
        line = road + off * vn
        pts.extend(line if k % 2 == 0 else line[::-1])
    p = np.array(pts)
    return np.column_stack([p, np.full(len(p), alt)])


def random_route(n, seed, step=(10.0, 60.0), dz=8.0):
    rng = np.random.default_rng(seed)
    ang = np.cumsum(rng.uniform(-2.0, 2.0, n - 1))
    L = rng.uniform(*step, n - 1)
    xy = np.vstack([[0, 0], np.cumsum(np.column_stack([L * np.cos(ang), L * np.sin(ang)]), 0)])
    z = np.concatenate([[-20.0], np.clip(-20.0 + np.cumsum(rng.uniform(-dz, dz, n - 1)), -80, -5)])
    return np.column_stack([xy, z])


def generated_missions(quick=False):
    out = {}
    for n in ((50, 100) if quick else (50, 100, 200, 500)):
        w = survey(n)
        out[f"survey {n}"] = [Leg(w, np.full(len(w), ACC_RAD), PX4)]
    w = survey(40, length=60.0, spacing=10.0)
    out["survey 40 tight (10 m lines)"] = [Leg(w, np.full(len(w), ACC_RAD), PX4)]
    w = corridor_scan()
    out["corridor scan 3 passes"] = [Leg(w, np.full(len(w), ACC_RAD), PX4)]
    for n, seed in ((30, 1), (100, 2)) + (() if quick else ((300, 3),)):
        w = random_route(n, seed)
        out[f"random 3D {n}"] = [Leg(w, np.full(len(w), ACC_RAD), PX4)]
    w = random_route(25, 7)
    out["random 25, hold every 6th"] = [Leg(w[i:i + 7], np.full(len(w[i:i + 7]), ACC_RAD), PX4)
                                       for i in range(0, len(w) - 1, 6) if len(w[i:i + 7]) >= 2]
    w = survey(30)
    slow = replace(PX4, v_horizontal=3.0, v_up=2.0)
    out["survey 30, speed 5 -> 3 m/s"] = [Leg(w[:15], np.full(15, ACC_RAD), PX4), Leg(w[14:], np.full(16, ACC_RAD), slow)]
    w = np.array([[0, 0, -10], [357, 0, -10.0]])
    out["single 357 m line"] = [Leg(w, np.full(2, ACC_RAD), PX4)]
    w = np.array([[0, 0, -10], [60, 0, -10], [0, 8, -10], [60, 16, -10], [0, 24, -10.0]])
    out["hairpins (170 deg)"] = [Leg(w, np.full(len(w), ACC_RAD), PX4)]
    return out


# ------------------------------------------------------------------ the two methods


def _groups(legs):
    """Consecutive legs with the same limits become one plan_leg call with stops between them."""
    groups = []
    for leg in legs:
        if groups and groups[-1][0].limits == leg.limits:
            groups[-1].append(leg)
        else:
            groups.append([leg])
    return groups


START = "learned"   # plan_leg's start for the "new" method (--start): the companion's default


def plan_new(legs):
    trajs, info = [], []
    for g in _groups(legs):
        w = np.vstack([g[0].w] + [leg.w[1:] for leg in g[1:]])
        r = np.concatenate([g[0].r] + [leg.r[1:] for leg in g[1:]])
        stops = np.zeros(len(w), bool)
        k = 0
        for leg in g[:-1]:
            k += len(leg.w) - 1
            stops[k] = True
        tr = plan_leg(w, limits=g[0].limits, corridor=CORRIDOR, acceptance=r, stops=stops,
                      start=None if START == "hand-made" else START)
        trajs.append(tr)
        info.append(tr.report)
    return trajs, info


def plan_old(legs):
    trajs = []
    for leg in legs:
        lim = leg.limits
        w = leg.w
        tvp = planner.allocate(w, None, "tvp", vmax=lim.v_horizontal, amax=lim.a_horizontal)
        t = tvp if len(w) == 2 else planner.allocate(w, float(tvp.sum()), "optimal", vmax=lim.v_horizontal,
                                                     amax=lim.a_horizontal)
        vert = planner.AxisLimit(2, v_pos=lim.v_down, v_neg=lim.v_up, a_pos=lim.a_down, a_neg=lim.a_up)
        tr = planner.scale_to_limits(planner.min_snap(w, t), vmax=lim.v_horizontal, amax=lim.a_horizontal,
                                     jmax=lim.jerk, axes=(0, 1), axis_limits=[vert])
        trajs.append(tr)
    return trajs


def measure(legs, trajs):
    """Flight time, worst corridor deviation outside spheres, worst peak/limit per limit."""
    T, dev, ratios = 0.0, 0.0, {k: 0.0 for k in LIMIT_NAMES}
    for leg, tr in _pair(legs, trajs):
        T += tr.total_time
        dev = max(dev, leg_deviation(leg, tr))
        pk = limit_peaks(tr)
        for k in LIMIT_NAMES:
            ratios[k] = max(ratios[k], pk[k] / getattr(leg.limits, k))
    return T, dev, ratios


def _pair(legs, trajs):
    """(leg-like, trajectory) pairs: the new planner returns one trajectory per group of legs."""
    if len(trajs) == len(legs):
        return list(zip(legs, trajs))
    out = []
    for g, tr in zip(_groups(legs), trajs):
        w = np.vstack([g[0].w] + [leg.w[1:] for leg in g[1:]])
        r = np.concatenate([g[0].r] + [leg.r[1:] for leg in g[1:]])
        out.append((Leg(w, r, g[0].limits), tr))
    return out


def leg_deviation(leg, tr):
    """Corridor deviation outside the acceptance spheres, the same rule for both methods: each
    piece against its own drawn segment and the two neighbours, exempt inside the spheres at its
    segment's ends (old: piece i is segment i; new: report.piece_segment)."""
    W, r = leg.w, leg.r
    rep = getattr(tr, "report", None)
    s = rep.piece_segment if rep is not None else np.arange(len(W) - 1)
    n_seg = len(W) - 1
    cand = np.stack([s, np.maximum(s - 1, 0), np.minimum(s + 1, n_seg - 1)], axis=1)
    sets = (W[cand], W[cand + 1], np.stack([W[s], W[s + 1]], 1), np.stack([r[s], r[s + 1]], 1))
    return corridor_check(tr, sets, CORRIDOR)[1]


# ------------------------------------------------------------------ report


def sg_time(legs):
    return sum(stop_and_go_time(leg.w, leg.limits) for leg in legs)


def ideal_time(legs):
    """Every corner at full speed: each segment at its line speed, plus one S-curve start and stop
    per rest-to-rest leg (the start/stop overhead t_acc - d_acc / v). Not a strict bound (a cut
    corner is a little shorter) but what no planner can beat by more than that."""
    from planner.stopandgo import _accel_phase, line_limits, scurve_time
    total = 0.0
    for leg in legs:
        d = np.diff(leg.w, axis=0)
        v, a, j = line_limits(d, leg.limits)
        L = np.linalg.norm(d, axis=1)
        ta0, da0 = _accel_phase(v[0], a[0], j[0])
        ta1, da1 = _accel_phase(v[-1], a[-1], j[-1])
        if da0 + da1 <= L.sum():
            total += float((L / v).sum() + (ta0 - da0 / v[0]) + (ta1 - da1 / v[-1]))
        else:  # too short to reach cruise: one S-curve over the whole length at the slower line limits
            total += float(scurve_time(L.sum(), v.min(), a.min(), j.min()))
    return total


def run(missions, out_dir):
    rows, plots = [], []
    # the first plan loads the planner (numba's cache) and the learned start's model: not a mission's time
    plan_leg(survey(30, length=60.0), limits=PX4, start=None if START == "hand-made" else START, max_iter=2)
    header = (f"{'mission':34s} {'N':>4s} {'method':7s} {'T s':>7s} {'S&G s':>7s} {'ideal':>7s} {'ratio':>5s} {'dev m':>5s} "
              + " ".join(f"{k[:5]:>5s}" for k in LIMIT_NAMES) + f" {'ms':>7s} {'iters':>6s}")
    print("ratio = T / stop-and-go; ideal = every corner at full speed (see ideal_time); peaks are peak/limit "
          "(v_h, v_up, v_down, a_h, a_up, a_down, jerk) on the exact polynomials; dev = max corridor deviation "
          f"outside acceptance spheres (corridor {CORRIDOR} m), Lipschitz-bounded")
    print(header)
    print("-" * len(header))
    for name, legs in missions.items():
        n = sum(len(leg.w) for leg in legs) - (len(legs) - 1)
        sg = sg_time(legs)
        ideal = ideal_time(legs)
        res = {}
        for method, fn in (("new", plan_new), ("old", plan_old)):
            t0 = time.perf_counter()
            out = fn(legs)
            ms = (time.perf_counter() - t0) * 1e3
            trajs = out[0] if method == "new" else out
            T, dev, ratios = measure(legs, trajs)
            res[method] = (trajs, T, dev)
            rows.append(dict(mission=name, method=method, T=T, sg=sg, ratio=T / sg, dev=dev, ratios=ratios, ms=ms, n=n,
                             ideal=ideal))
            print(f"{name[:34]:34s} {n:4d} {method:7s} {T:7.1f} {sg:7.1f} {ideal:7.1f} {T / sg:5.2f} {dev:5.2f} "
                  + " ".join(f"{ratios[k]:5.2f}" for k in LIMIT_NAMES) + f" {ms:7.0f} "
                  + (f"{sum(r.iterations for r in out[1]):6d}" if method == "new" else f"{'-':>6s}"), flush=True)
        plots.append((name, legs, res))
    new = [r for r in rows if r["method"] == "new"]
    old = [r for r in rows if r["method"] == "old"]
    print("-" * len(header))
    print(f"new = plan_leg from the {START} start")
    for label, rs in (("new", new), ("old", old)):
        worst = max(max(r["ratios"].values()) for r in rs)
        print(f"{label}: mean ratio {np.mean([r['ratio'] for r in rs]):.3f}, max ratio {max(r['ratio'] for r in rs):.3f}, "
              f"mean T / ideal {np.mean([r['T'] / r['ideal'] for r in rs]):.3f} (ideal / stop-and-go "
              f"{np.mean([r['ideal'] / r['sg'] for r in rs]):.3f}), "
              f"max dev {max(r['dev'] for r in rs):.2f} m (corridor {CORRIDOR}), worst peak/limit {worst:.6f}, "
              f"missions within corridor {sum(r['dev'] <= CORRIDOR for r in rs)}/{len(rs)}")
    if out_dir:
        plot_worst(plots, rows, out_dir)


def plot_worst(plots, rows, out_dir, k=3):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon
    os.makedirs(out_dir, exist_ok=True)
    by = {(r["mission"], r["method"]): r for r in rows}
    # the worst: largest old deviation, and largest new ratio
    worst = sorted(plots, key=lambda p: -by[(p[0], "old")]["dev"])[:k]
    worst += [p for p in sorted(plots, key=lambda p: -by[(p[0], "new")]["ratio"])[:k] if p not in worst]
    for name, legs, res in worst:
        fig, ax = plt.subplots(figsize=(9, 8))
        for leg in legs:
            W = leg.w
            for a, b in zip(W[:-1], W[1:]):  # corridor: capsules around the drawn segments (top view)
                d = b[:2] - a[:2]
                nn = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9) * CORRIDOR
                ax.add_patch(Polygon([a[:2] + nn, b[:2] + nn, b[:2] - nn, a[:2] - nn], color="0.88", lw=0))
            for p, r in zip(W, leg.r):
                ax.add_patch(Circle(p[:2], CORRIDOR, color="0.88", lw=0))
                ax.add_patch(Circle(p[:2], r, fill=False, ls=":", color="0.4", lw=0.6))
            ax.plot(W[:, 0], W[:, 1], "k-", lw=0.6)
        for method, color in (("old", "tab:red"), ("new", "tab:blue")):
            trajs, T, dev = res[method]
            for i, tr in enumerate(trajs):
                p = tr(np.linspace(0, tr.total_time, max(200, int(tr.total_time * 10))))
                ax.plot(p[:, 0], p[:, 1], color=color, lw=1.0,
                        label=f"{method}: {T:.0f} s, dev {dev:.1f} m" if i == 0 else None)
        ax.set_aspect("equal")
        ax.set_xlabel("north (m)")
        ax.set_ylabel("east (m)")
        ax.set_title(f"{name}: stop-and-go {by[(name, 'new')]['sg']:.0f} s; corridor {CORRIDOR} m (grey)")
        ax.legend(loc="best")
        fn = os.path.join(out_dir, "".join(c if c.isalnum() else "_" for c in name) + ".png")
        fig.savefig(fn, dpi=110, bbox_inches="tight")
        plt.close(fig)
        print(f"plot: {fn}")


REF_REV = "c2b84f1"  # the planner before the issue-13 speed work (timings are compared in the same run)


def reference_planner(rev):
    """The planner package at git revision `rev`, imported beside the current one (as package
    planner_ref from a temporary folder), or None when git cannot provide it."""
    import importlib
    import subprocess
    import tempfile
    root = os.path.dirname(_here)
    tmp = tempfile.mkdtemp(prefix="planner_ref_")
    try:
        tar = subprocess.run(["git", "-C", root, "archive", rev, "planner"], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=tar, check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as e:
        print(f"reference {rev}: not available ({e})")
        return None
    os.rename(os.path.join(tmp, "planner"), os.path.join(tmp, "planner_ref"))
    sys.path.insert(0, tmp)
    try:
        return importlib.import_module("planner_ref")
    finally:
        sys.path.remove(tmp)


def reference_plan_leg(rev=REF_REV, start=None):
    """plan_leg (called with PX4 limits) of the planner at git revision `rev` (reference_planner),
    from `start` (None: its default), or None when git cannot provide it."""
    ref = reference_planner(rev)
    if ref is None:
        return None
    from dataclasses import asdict
    lim = ref.LegLimits(**asdict(PX4))  # its own LegLimits class (plan_leg checks the type)

    def plan(w, limits):
        return ref.plan_leg(w, limits=lim, start=start) if start else ref.plan_leg(w, limits=lim)
    return plan


def scaling(sizes=(30, 100, 300, 1000), ref="", max_iter=None, rho=None):
    """p50 of plan_leg on 60 m survey lines, the starts interleaved (one call each, alternately)
    on the same machine load: learned (the companion's default: the learned start, convergence
    stop), cold (the hand-made start, the same stop) and cold it=100 (the hand-made start, 100
    iterations, no stop: the planner before issue 16); with max_iter, also the learned start
    capped there; with `ref`, that git revision's plan_leg too. rho: the weight of time against
    snap (default plan_leg's 1000; the companion flies at companion.flight.planning.TIMEOPT_RHO)."""
    plan_leg = functools.partial(planner.plan_leg, rho=rho) if rho is not None else planner.plan_leg
    ref_fn = reference_plan_leg(ref) if ref else None
    ref_learned = reference_plan_leg(ref, "learned") if ref else None
    methods = [("learned", lambda w, limits: plan_leg(w, limits=limits, start="learned")),
               ("cold", plan_leg),
               ("cold it=100", lambda w, limits: plan_leg(w, limits=limits, conv_tol=0.0))]
    if max_iter:
        methods.append((f"learned it={max_iter}", lambda w, limits: plan_leg(w, limits=limits, start="learned",
                                                                           max_iter=max_iter)))
    methods += [(f"ref {ref}", ref_fn)] if ref_fn is not None else []
    # that revision's planner from the learned start (the models package is this tree's: its
    # provider is found through the same entry point)
    methods += [(f"ref {ref} learned", ref_learned)] if ref_learned is not None else []
    plan_leg(survey(30, length=60.0), limits=PX4, start="learned", max_iter=2)   # load the model, compile
    for name, fn in methods:
        fn(survey(30, length=60.0), limits=PX4)                                   # and the reference's
    base = "cold it=100"
    print(f"{'points':>6s} {'method':>22s} {'pieces':>6s} {'p50 ms':>8s} {'us/point':>9s} {'iters':>6s} {'evals':>6s} "
          f"{'ratio':>6s} {'dev m':>6s} {'T vs it=100':>11s} {'speed-up':>8s}  start")
    for n in sizes:
        w = survey(n, length=60.0)
        reps = 7 if n <= 100 else 3
        times = {name: [] for name, _ in methods}
        reps_out = {}
        for _ in range(reps):
            for name, fn in methods:
                t0 = time.perf_counter()
                tr = fn(w, limits=PX4)
                times[name].append(time.perf_counter() - t0)
                reps_out[name] = tr.report
        p50 = {name: float(np.median(t)) * 1e3 for name, t in times.items()}
        for name, _ in methods:
            rep = reps_out[name]
            dT = 100 * (rep.total_time / reps_out[base].total_time - 1)
            print(f"{n:6d} {name:>22s} {rep.pieces:6d} {p50[name]:8.1f} {p50[name] * 1e3 / n:9.0f} {rep.iterations:6d} "
                  f"{rep.evaluations:6d} {rep.ratio:6.3f} {rep.corridor_deviation:6.2f} {dT:+10.2f}% "
                  f"{p50[base] / p50[name]:7.2f}x  {rep.start}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", help="folder for plots of the worst cases (PNG)")
    ap.add_argument("--quick", action="store_true", help="smaller generated set")
    ap.add_argument("--scaling", action="store_true", help="only the plan_leg timing at 30/100/300/1000 points")
    ap.add_argument("--max-iter", type=int, default=None, help="--scaling: also time plan_leg with this max_iter")
    ap.add_argument("--rho", type=float, default=None, help="--scaling: plan_leg's weight of time against snap "
                    "(default 1000; the companion flies at 30)")
    ap.add_argument("--ref", default="", help="git revision whose planner --scaling times alongside "
                    f"(e.g. {REF_REV}, before the issue-13 speed work; default none)")
    ap.add_argument("--start", default="learned", choices=["learned", "hand-made"],
                    help="plan_leg's start for the mission table (default learned, as the companion flies)")
    args = ap.parse_args(argv)
    global START
    START = args.start
    if args.scaling:
        scaling(ref=args.ref, max_iter=args.max_iter, rho=args.rho)
        return
    missions, skipped = file_missions()
    missions.update(generated_missions(args.quick))
    for s in skipped:
        print(f"skipped {s}")
    run(missions, args.out)


if __name__ == "__main__":
    main()
