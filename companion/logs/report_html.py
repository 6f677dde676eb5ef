"""report.html: one self-contained page of a flight (companion.logs.flight_view.FlightView).

plotly's JavaScript bundle is inlined once in the page's head, so the page opens from disk with
no network (a field laptop, a browser on the drone's own hotspot). Two figures (top view; time
plots with shared time axis) and plain HTML tables; element ids are stable for the browser test:
#topview, #timeplots, table#waypoints, #actions, #events, #summary, #photos, #missing.
"""
from __future__ import annotations

import html
import math
from pathlib import Path as FilePath

import numpy as np

from companion.logs.flight_view import FlightView

CIRCLE_POINTS = 48
COLOURS = {"plan": "#1f77b4", "setpoints": "#17becf", "estimate": "#222222", "truth": "#ff7f0e",
           "drawn": "#7f7f7f", "corridor": "rgba(44,160,44,0.15)", "circle": "#2ca02c", "photo": "#9467bd",
           "action": "#8c564b", "stop": "#d62728", "warning": "#e6a100", "limit": "#d62728"}


def _circle(n: float, e: float, r: float) -> tuple[list, list]:
    a = np.linspace(0.0, 2 * math.pi, CIRCLE_POINTS)
    return list(e + r * np.sin(a)) + [None], list(n + r * np.cos(a)) + [None]


def _corridor(drawn: np.ndarray, c: float) -> tuple[list, list]:
    """The horizontal band within c of the drawn lines: a rectangle per segment and a disc per vertex."""
    xs, ys = [], []
    for p, q in zip(drawn[:-1], drawn[1:]):
        d = q[:2] - p[:2]
        L = float(np.hypot(*d))
        if L < 1e-9:
            continue
        nrm = np.array([-d[1], d[0]]) / L * c
        quad = [p[:2] + nrm, q[:2] + nrm, q[:2] - nrm, p[:2] - nrm, p[:2] + nrm]
        xs += [float(v[1]) for v in quad] + [None]
        ys += [float(v[0]) for v in quad] + [None]
    for p in drawn:
        x, y = _circle(float(p[0]), float(p[1]), c)
        xs += x
        ys += y
    return xs, ys


def _top_view(view: FlightView):
    import plotly.graph_objects as go
    fig = go.Figure()
    if view.drawn is not None:
        if view.corridor_m:
            xs, ys = _corridor(view.drawn, view.corridor_m)
            fig.add_trace(go.Scatter(x=xs, y=ys, fill="toself", fillcolor=COLOURS["corridor"], mode="none",
                                     name=f"corridor ±{view.corridor_m:g} m", hoverinfo="skip"))
        fig.add_trace(go.Scatter(x=view.drawn[:, 1], y=view.drawn[:, 0], mode="lines", name="drawn legs",
                                 line=dict(color=COLOURS["drawn"], dash="dash", width=1.5)))
    if view.waypoints:
        xs, ys = [], []
        for w in view.waypoints:
            x, y = _circle(w.ned[0], w.ned[1], w.radius)
            xs += x
            ys += y
        fig.add_trace(go.Scatter(x=xs, y=ys, mode="lines", name="acceptance radius",
                                 line=dict(color=COLOURS["circle"], width=1), hoverinfo="skip"))
        fig.add_trace(go.Scatter(
            x=[w.ned[1] for w in view.waypoints], y=[w.ned[0] for w in view.waypoints], mode="markers+text",
            name="waypoints", text=[str(w.seq) for w in view.waypoints], textposition="top center",
            marker=dict(color=COLOURS["circle"], size=8),
            hovertext=[f"item {w.seq}: alt {-w.ned[2]:.1f} m, radius {w.radius:g} m, closest "
                       f"{'-' if w.closest_m is None else f'{w.closest_m:.2f} m'}" for w in view.waypoints],
            hoverinfo="text"))
    for key, path in (("plan", view.plan), ("setpoints", view.setpoints), ("estimate", view.estimate),
                      ("truth", view.truth)):
        if path is None:
            continue
        fig.add_trace(go.Scatter(
            x=path.ned[:, 1], y=path.ned[:, 0], mode="lines", name=path.label,
            line=dict(color=COLOURS[key], width=2 if key in ("plan", "estimate") else 1.5,
                      dash="dot" if key == "setpoints" else None),
            customdata=np.column_stack([path.t, -path.ned[:, 2], path.speed_h]),
            hovertemplate="t %{customdata[0]:.1f} s<br>N %{y:.1f} E %{x:.1f} m<br>alt %{customdata[1]:.1f} m"
                          "<br>%{customdata[2]:.1f} m/s<extra>" + html.escape(path.label) + "</extra>"))
    if view.photos:
        fig.add_trace(go.Scatter(
            x=[p.ned[1] for p in view.photos], y=[p.ned[0] for p in view.photos], mode="markers", name="photos",
            marker=dict(symbol="square", size=7, color=COLOURS["photo"]),
            hovertext=[f"photo {p.index} at {p.t:.1f} s ({p.source}, {p.placed})" for p in view.photos],
            hoverinfo="text"))
    placed = [a for a in view.actions if a.ned is not None]
    if placed:
        fig.add_trace(go.Scatter(
            x=[a.ned[1] for a in placed], y=[a.ned[0] for a in placed], mode="markers", name="actions",
            marker=dict(symbol="diamond", size=10, color=COLOURS["action"]),
            hovertext=[f"item {a.seq} {a.name}: {a.answer}" for a in placed], hoverinfo="text"))
    for kind in ("stop", "warning"):
        ev = [e for e in view.events if e.ned is not None and (e.kind == kind or (kind == "warning" and e.kind == "mode"))]
        if ev:
            fig.add_trace(go.Scatter(
                x=[e.ned[1] for e in ev], y=[e.ned[0] for e in ev], mode="markers",
                name="stop" if kind == "stop" else "warnings, mode changes",
                marker=dict(symbol="x", size=12, color=COLOURS[kind]),
                hovertext=[f"{'-' if e.t is None else f'{e.t:.1f} s'}: {e.text}" for e in ev], hoverinfo="text"))
    fig.update_layout(title="Top view", xaxis_title="east [m]", yaxis_title="north [m]", height=640,
                      yaxis=dict(scaleanchor="x", scaleratio=1), legend=dict(orientation="h", y=-0.12),
                      margin=dict(l=60, r=20, t=50, b=40), hovermode="closest")
    return fig


def _time_plots(view: FlightView):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots
    fig = make_subplots(rows=4, cols=1, shared_xaxes=True, vertical_spacing=0.04,
                        subplot_titles=("altitude above home [m]", "horizontal speed [m/s]", "yaw rate [deg/s]",
                                        "distance from the drawn lines [m]"))
    paths = [(k, p) for k, p in (("plan", view.plan), ("setpoints", view.setpoints), ("estimate", view.estimate),
                                 ("truth", view.truth)) if p is not None]
    # the plan's own clock starts at its start; the setpoints sent are on the flight's clock
    for k, p in paths:
        style = dict(color=COLOURS[k], width=1.5, dash="dot" if k == "setpoints" else None)
        legend = dict(name=p.label, legendgroup=k)
        fig.add_trace(go.Scatter(x=p.t, y=-p.ned[:, 2], mode="lines", line=style, **legend), row=1, col=1)
        fig.add_trace(go.Scatter(x=p.t, y=p.speed_h, mode="lines", line=style, showlegend=False, **legend), row=2, col=1)
        d = view.distance_from_lines(p)
        if d is not None and k != "plan":
            fig.add_trace(go.Scatter(x=p.t, y=d, mode="lines", line=style, showlegend=False, **legend), row=4, col=1)
    if view.yaw_rate is not None:
        t, r = view.yaw_rate
        fig.add_trace(go.Scatter(x=t, y=r, mode="lines", name="yaw rate (ATTITUDE)", line=dict(color="#555", width=1)),
                      row=3, col=1)
    span = [p.t for _, p in paths] + ([view.yaw_rate[0]] if view.yaw_rate is not None else [])
    if span:
        lo, hi = min(float(np.min(s)) for s in span), max(float(np.max(s)) for s in span)
        lim = dict(color=COLOURS["limit"], dash="dash", width=1)

        def hline(y, row, name):
            fig.add_trace(go.Scatter(x=[lo, hi], y=[y, y], mode="lines", line=lim, name=name, legendgroup="limits",
                                     showlegend=row == 2 and y > 0, hoverinfo="name"), row=row, col=1)
        hline(0.0, 1, "home altitude")
        if "v_horizontal" in view.limits:
            hline(view.limits["v_horizontal"], 2,
                  f"speed limit {view.limits['v_horizontal']:g} m/s ({view.limit_sources.get('v_horizontal', '')})")
        if "yaw_rate" in view.limits:
            hline(view.limits["yaw_rate"], 3, "yaw-rate limit")
            hline(-view.limits["yaw_rate"], 3, "yaw-rate limit")
        if view.corridor_m:
            hline(view.corridor_m, 4, f"corridor {view.corridor_m:g} m")
        for w in view.waypoints:
            if w.t_reached is not None:
                fig.add_trace(go.Scatter(x=[w.t_reached], y=[-w.ned[2]], mode="markers", showlegend=False,
                                         marker=dict(color=COLOURS["circle"], size=7),
                                         hovertext=f"item {w.seq} reached", hoverinfo="text"), row=1, col=1)
    fig.update_xaxes(title_text="time [s]", row=4, col=1)
    fig.update_layout(height=900, margin=dict(l=60, r=20, t=40, b=40), legend=dict(orientation="h", y=-0.06),
                      hovermode="x unified")
    return fig


def _table(table_id: str, header: list[str], rows: list[list[str]], empty: str) -> str:
    if not rows:
        return f'<p class="empty" id="{table_id}-empty">{html.escape(empty)}</p>'
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table id="{table_id}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _f(v, fmt: str = ".1f", unit: str = "") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:{fmt}}{unit}"


def _ned(n) -> str:
    return "-" if n is None else f"N {n[0]:.1f} E {n[1]:.1f} alt {-n[2]:.1f}"


STYLE = """body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1400px}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}
th{background:#f0f0f0;text-align:left}tr:nth-child(even){background:#fafafa}.empty{color:#777}
#missing li{color:#8a5a00}.src{color:#555;font-size:13px}"""


def render_html(view: FlightView) -> str:
    """The whole page as one string (plotly's bundle inlined)."""
    import plotly.io as pio
    from plotly.offline import get_plotlyjs
    conf = {"displaylogo": False, "scrollZoom": True}
    figs = (pio.to_html(_top_view(view), full_html=False, include_plotlyjs=False, div_id="topview", config=conf)
            + pio.to_html(_time_plots(view), full_html=False, include_plotlyjs=False, div_id="timeplots", config=conf))
    wp = [[w.seq, _ned(w.ned), f"{w.radius:g} m", _f(w.closest_m, ".2f", " m"), _f(w.planned_t, ".1f", " s"),
           _f(w.t_reached, ".1f", " s"),
           "yes" if w.closest_m is not None and w.closest_m <= w.radius else "no" if w.closest_m is not None else "-"]
          for w in view.waypoints]
    ac = [[a.seq if a.seq >= 0 else "-", a.name, _f(a.planned_t, ".1f", " s"), _f(a.sent_t, ".1f", " s"), a.answer,
           _ned(a.ned)] for a in view.actions]
    ev = [[e.kind, _f(e.t, ".1f", " s"), e.text, _ned(e.ned)] for e in view.events]
    ph = [[p.index, _f(p.t, ".1f", " s"), _ned(p.ned), p.source, p.placed] for p in view.photos]
    lim = [[k, f"{v:g}" + (" deg/s" if k == "yaw_rate" else " m/s"), view.limit_sources.get(k, "")]
           for k, v in view.limits.items()]
    missing = "".join(f"<li>{html.escape(m)}</li>" for m in view.missing)
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(view.title)}</title><style>{STYLE}</style>",
        f"<script type='text/javascript'>{get_plotlyjs()}</script></head><body>",
        f"<h1>{html.escape(view.title)}</h1>",
        f"<p class='src'>{html.escape(view.source)}. Frame: {html.escape(view.frame)}.</p>",
        "<h2>Summary</h2>", _table("summary", ["figure", "value"], [list(r) for r in view.summary], "no figures"),
        "<h2>What this log does not have</h2>" if view.missing else "",
        f"<ul id='missing'>{missing}</ul>" if view.missing else "",
        figs,
        "<h2>Waypoints</h2>", _table("waypoints", ["item", "position [m]", "radius", "closest approach",
                                                   "planned at", "reached at", "within radius"], wp,
                                     "No waypoints (no mission)."),
        "<h2>Mission actions</h2>", _table("actions", ["item", "action", "planned", "sent", "answer", "where [m]"], ac,
                                           "No mission actions."),
        "<h2>Stops and warnings</h2>", _table("events", ["kind", "time", "what", "where [m]"], ev,
                                              "No stops or warnings."),
        "<h2>Photos</h2>", _table("photos", ["index", "time", "where [m]", "from", "position"], ph, "No photos."),
        "<h2>Limits</h2>", _table("limits", ["limit", "value", "from"], lim, "No limits known."),
        "</body></html>",
    ]
    return "\n".join(parts)


def write_html(view: FlightView, path: str | FilePath) -> FilePath:
    p = FilePath(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(render_html(view), encoding="utf-8")
    return p


__all__ = ["render_html", "write_html"]
