"""The run plot: the map (course, branches, markers, stops, injected faults, the driven path coloured
by cross-track error) over the error and the speed along the distance driven.

Everything it draws comes from the course, the recorded series and the report (a mission's route,
stops and stop errors, the `--faults` spec), so a plot can be redrawn from a saved report.
The sweep plot (`write_sweep_plot`): per course, time over the floor and RMS error against speed,
one line per controller (mean over the seeds, bars from the best to the worst seed).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tests.hil_sim.branches import MAIN, Lines, marker_rects, route_course
from tests.hil_sim.course import Course
from tests.hil_sim.faults import FaultSpecError, parse_faults

# the tape colours as matplotlib draws them (yellow as gold, so it shows on white)
TAPE = {"yellow": "gold", "blue": "tab:blue", "red": "tab:red", "green": "tab:green"}
FAULT_COLOUR = "tab:red"
MAP_WIDTH_IN, MAP_MIN_IN, MAP_MAX_IN, ROW_IN = 11.0, 2.0, 7.5, 1.9


def fault_marks(report: dict, series: dict[str, np.ndarray]) -> list[dict]:
    """Each timed fault of the report's spec: kind, start/end time and where the vehicle was then."""
    spec = report.get("faults_spec") or ""
    try:
        faults = parse_faults(spec)
    except FaultSpecError:
        return []
    t, s = series["t"], series["s"]
    marks = []
    for kind in ("link_cut", "freeze", "black", "light"):
        for w in getattr(faults, kind):
            end = w.start_s + w.duration_s
            mark = {"kind": kind, "t0": w.start_s, "t1": end, "value": w.value}
            if len(t):
                mark["s0"] = float(np.interp(w.start_s, t, s))
                mark["s1"] = float(np.interp(min(end, t[-1]), t, s))
                mark["x"] = float(np.interp(w.start_s, t, series["x"]))
                mark["y"] = float(np.interp(w.start_s, t, series["y"]))
            marks.append(mark)
    rates = [f"{k}={getattr(faults, k):g}" for k in ("loss", "corrupt") if getattr(faults, k)]
    if rates:
        marks.append({"kind": ", ".join(rates) + " (the whole run)", "t0": None})
    return marks


def fault_label(m: dict) -> str:
    """'link_cut @ 5.0 s, 8.6 m (for 1.0 s)'."""
    if m["t0"] is None:
        return m["kind"]
    where = f", {m['s0']:.1f} m" if "s0" in m else ""
    span = "" if math.isinf(m["t1"]) else f" (for {m['t1'] - m['t0']:g} s)"
    value = f" ×{m['value']:g}" if m["kind"] == "light" else ""
    return f"{m['kind']}{value} @ {m['t0']:g} s{where}{span}"


def _draw_course(ax, course: Course, report: dict) -> None:
    """Every line of the course in its tape colour (the mission's route bold), markers, start."""
    lines = Lines(course)
    route = [MAIN] + list(report.get("mission_route") or [])
    for name, line in lines.lines.items():
        on_route = name in route
        ax.plot(line["xy"][:, 0], line["xy"][:, 1], color=TAPE.get(line["color"], "0.6"),
                lw=5 if on_route else 3, alpha=0.55 if on_route else 0.3, zorder=1,
                solid_capstyle="butt")
        if name != MAIN:
            end = line["xy"][-1]
            ax.annotate(name, end, fontsize=7, color="0.3", xytext=(3, 3), textcoords="offset points")
    for x, y, length, width, angle, colour in marker_rects(course):
        a = math.radians(angle)
        u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
        corners = [np.array([x, y]) + su * length / 2 * u + sv * width / 2 * v
                   for su, sv in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        ax.fill(*np.array(corners).T, color=TAPE.get(colour, colour), zorder=3, lw=0.5, ec="k")
    if course.markers:
        ax.plot([], [], "s", color=TAPE["red"], mec="k", label="station markers")
    ax.plot(*course.xy[0], "go", ms=7, zorder=5, label="start")


def _draw_run(fig, ax, course: Course, series: dict[str, np.ndarray], report: dict,
              faults: list[dict]) -> None:
    """The driven path by |error|, the stops (with their errors) and where each fault began."""
    from matplotlib.collections import LineCollection

    x, y, cte_mm = series["x"], series["y"], np.abs(series["cte"]) * 1000.0
    if len(x) > 1:
        seg = np.stack([np.column_stack([x[:-1], y[:-1]]), np.column_stack([x[1:], y[1:]])], axis=1)
        vmax = max(10.0, float(np.percentile(cte_mm, 99)))
        import matplotlib.pyplot as plt
        lc = LineCollection(seg, cmap="viridis", norm=plt.Normalize(0, vmax), lw=1.6, zorder=4)
        lc.set_array(cte_mm[:-1])
        ax.add_collection(lc)
        cax = ax.inset_axes([1.01, 0.1, 0.015, 0.8])
        fig.colorbar(lc, cax=cax, label="|cross-track error| (mm)")
        ax.plot(x[-1], y[-1], "rs", ms=6, zorder=5, label="end of the run")
    stops = report.get("stops_m") or []
    if stops:
        rc = route_course(course, list(report.get("mission_route") or []))
        errs = report.get("stop_errors_m") or []
        for i, s_stop in enumerate(stops):
            px, py, _ = rc.pose_at(s_stop)
            ax.plot(px, py, "kX", ms=8, zorder=6, label="stops" if i == 0 else None)
        text = ", ".join("n/a" if e is None else f"{e * 1000:+.0f}" for e in errs)
        ax.plot([], [], " ", label=f"stop error at the stations (mm): {text or 'none'}")
    for i, m in enumerate(m for m in faults if m["t0"] is not None and "x" in m):
        ax.plot(m["x"], m["y"], marker="*", color=FAULT_COLOUR, ms=13, mec="k", zorder=7)
        ax.annotate(fault_label(m), (m["x"], m["y"]), fontsize=7, color=FAULT_COLOUR,
                    xytext=(6, -12 - 10 * (i % 3)), textcoords="offset points", zorder=7)
    if any(m["t0"] is not None and "x" in m for m in faults):
        ax.plot([], [], "*", color=FAULT_COLOUR, mec="k", ms=10, label="fault injected here")


def _title(report: dict) -> str:
    done = ("completed" if report.get("completed")
            else "NOT completed: " + str(report.get("end_reason")))
    text = (f"{report.get('course')} / {report.get('controller', '?')} @ "
            f"{report.get('speed_m_s', '?')} m/s — {done}, RMS {report.get('rms_cte_m', 0) * 1000:.1f} mm, "
            f"max {report.get('max_cte_m', 0) * 1000:.1f} mm, {report.get('time_s', 0):.1f} s")
    if report.get("mission"):
        text += (f"\nmission {report['mission']!r}: route {' > '.join(['main'] + report['mission_route'])}, "
                 f"driven {' > '.join(report.get('path_taken') or [])}, stations "
                 f"{report.get('stations_reached')}/{report.get('stations_expected')}")
    bits = report.get("mcu_faults_seen", report.get("mcu_faults", 0)) or 0
    if bits:
        from firmware.protocol import fault_names
        text += f"\nMCU faults seen: 0x{bits:04x} {fault_names(bits)}"
    return text


def _distance_axes(bx, cx, series: dict[str, np.ndarray], report: dict, faults: list[dict]) -> None:
    """Error and speed over the distance driven, with the fault windows and the stops."""
    s = series["s"]
    bx.plot(s, series["cte"] * 1000.0, lw=0.8)
    bx.axhline(0, color="0.5", lw=0.5)
    bx.set_ylabel("cross-track\nerror (mm, + = left)")
    cx.plot(s, series["v"], lw=0.9, color="tab:green")
    if report.get("speed_m_s") not in (None, "?"):
        cx.axhline(float(report["speed_m_s"]), color="0.5", lw=0.6, ls="--", label="cruise speed")
        cx.legend(loc="lower right", fontsize=7)
    cx.set_ylabel("speed (m/s)")
    cx.set_xlabel("distance along the course (m)")
    for ax in (bx, cx):
        ax.grid(alpha=0.3)
        for m in faults:
            if m["t0"] is None or "s0" not in m:
                continue
            ax.axvspan(m["s0"], max(m["s1"], m["s0"] + 0.02), color=FAULT_COLOUR, alpha=0.15)
            ax.axvline(m["s0"], color=FAULT_COLOUR, lw=0.8)
        for st in report.get("stops_m") or []:
            ax.axvline(st, color="k", lw=0.8, ls=":")
    timed = [m for m in faults if m["t0"] is not None and "s0" in m]
    for i, m in enumerate(timed):   # labels stepped down in turn, so faults close together stay legible
        bx.annotate(fault_label(m), (m["s0"], 1.0), xycoords=("data", "axes fraction"),
                    fontsize=7, color=FAULT_COLOUR, xytext=(3, -10 - 10 * (i % 3)),
                    textcoords="offset points")
    rates = [m["kind"] for m in faults if m["t0"] is None]
    if rates:
        bx.set_title("faults: " + "; ".join(rates), fontsize=8, loc="left", color=FAULT_COLOUR)


def write_plot(path: str | Path, course: Course, series: dict[str, np.ndarray], report: dict) -> None:
    """Write a PNG of the run (matplotlib, headless)."""
    import matplotlib.pyplot as plt

    fig = build_figure(course, series, report)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def build_figure(course: Course, series: dict[str, np.ndarray], report: dict):
    """The run's figure, sized to the map so nothing floats: map, error, speed (shared distance)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = Lines(course)
    pts = np.vstack([line["xy"] for line in lines.lines.values()]
                    + ([np.column_stack([series["x"], series["y"]])] if len(series["x"]) else []))
    (x0, y0), (x1, y1) = pts.min(axis=0) - 0.3, pts.max(axis=0) + 0.3
    map_h = min(MAP_MAX_IN, max(MAP_MIN_IN, MAP_WIDTH_IN * 0.82 * (y1 - y0) / max(x1 - x0, 1e-6)))
    fig = plt.figure(figsize=(MAP_WIDTH_IN, map_h + 2 * ROW_IN + 0.9), layout="constrained")
    ax, bx, cx = fig.subplots(3, 1, height_ratios=[map_h, ROW_IN, ROW_IN])
    cx.sharex(bx)
    faults = fault_marks(report, series)
    _draw_course(ax, course, report)
    _draw_run(fig, ax, course, series, report, faults)
    ax.margins(0.03)
    ax.set_aspect("equal", adjustable="datalim")   # the map fills its box; the limits give way
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=7, framealpha=0.8)
    ax.set_title(_title(report), fontsize=9)
    _distance_axes(bx, cx, series, report, faults)
    return fig


def write_sweep_plot(path: str | Path, rows: list[dict]) -> None:
    """A PNG of a sweep's rows (tests/hil_sim/sweep.py): a column per course; runs that did not
    complete are drawn as crosses at their own values, failed runs not at all."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if "error" not in r]
    courses = list(dict.fromkeys(r["course"] for r in ok)) or ["(no runs)"]
    fig = plt.figure(figsize=(4.2 * len(courses) + 1.0, 6.0), layout="constrained")
    axes = np.array(fig.subplots(2, len(courses), squeeze=False))
    panels = (("time_over_floor", 1.0, "time / floor"), ("rms_cte_m", 1000.0, "RMS CTE (mm)"))
    for j, course in enumerate(courses):
        here = [r for r in ok if r["course"] == course]
        for i, (key, scale, label) in enumerate(panels):
            ax = axes[i, j]
            for name in dict.fromkeys(r["controller"] for r in here):
                _sweep_line(ax, [r for r in here if r["controller"] == name], key, scale, name)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(course, fontsize=9)
                ax.legend(fontsize=7)
            else:
                ax.set_xlabel("cruise speed (m/s)")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _sweep_line(ax, rows: list[dict], key: str, scale: float, name: str) -> None:
    speeds = sorted({r["speed"] for r in rows})
    mean, lo, hi = [], [], []
    for v in speeds:
        vals = [r[key] * scale for r in rows if r["speed"] == v and r.get(key) is not None]
        mean.append(float(np.mean(vals)) if vals else np.nan)
        lo.append(mean[-1] - min(vals) if vals else 0.0)
        hi.append(max(vals) - mean[-1] if vals else 0.0)
    line = ax.errorbar(speeds, mean, yerr=[lo, hi], marker="o", ms=4, capsize=3, label=name)
    bad = [(r["speed"], r[key] * scale) for r in rows if not r["completed"] and r.get(key) is not None]
    if bad:
        ax.plot(*zip(*bad), "x", color=line[0].get_color(), ms=7)
