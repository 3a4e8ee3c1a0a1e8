"""The simulator's run plot and progress line: mission routes, stops, faults, MCU fault names."""
from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest

from tests.hil_sim import summary
from tests.hil_sim.branches import route_course
from tests.hil_sim.course import load_course
from tests.hil_sim.plot import build_figure, fault_marks, write_plot

COURSES = "tests/hil_sim/courses/"


def _series(course, speed: float = 1.0, t_end: float = 5.0) -> dict[str, np.ndarray]:
    t = np.linspace(0.0, t_end, 501)
    s = np.minimum(t * speed, course.length_m)
    xy = np.array([course.pose_at(v)[:2] for v in s])
    cte = 0.003 * np.sin(3 * s)
    return {"t": t, "s": s, "x": xy[:, 0], "y": xy[:, 1], "cte": cte, "v": np.full_like(t, speed)}


def _report(course, **extra) -> dict:
    rep = {"course": course.name, "controller": "ains", "speed_m_s": 1.0, "completed": True,
           "end_reason": "completed", "rms_cte_m": 0.002, "max_cte_m": 0.003, "time_s": 5.0,
           "faults_spec": "", "mcu_faults": 0, "mcu_faults_seen": 0}
    rep.update(extra)
    return rep


def _texts(fig) -> list[str]:
    out = []
    for ax in fig.axes:
        out += [t.get_text() for t in ax.texts]
        leg = ax.get_legend()
        if leg:
            out += [t.get_text() for t in leg.get_texts()]
        out += [ax.get_title(loc=loc) for loc in ("left", "center")]
    return out


def test_progress_uses_the_route_length_and_never_overflows() -> None:
    # delivery.json's main line is 5.5 m; the mission's route main > east > north is longer
    course = load_course(COURSES + "delivery.json")
    route = route_course(course, ["east", "north"])
    err = io.StringIO()
    prog = summary.Progress("ains", True)
    prog.tty = False
    world = SimpleNamespace(course=course, t_s=7.0, vehicle=SimpleNamespace(speed=1.0),
                            recorder=SimpleNamespace(course=route, s=[6.4], cte=[0.001]))
    real, summary.sys.stderr = summary.sys.stderr, err
    try:
        prog(world)
        world.recorder.s = [route.length_m + 0.3]      # past the end: the bar is full, not longer
        prog(world)
    finally:
        summary.sys.stderr = real
    first, last = err.getvalue().splitlines()
    assert f"6.4/{route.length_m:.1f} m" in first and route.length_m > 6.4
    assert "/5.5 m" not in first
    bar = last[last.index("[") + 1:last.index("]")]
    assert bar == "#" * 30


def test_mcu_faults_are_printed_by_name() -> None:
    assert summary.mcu_fault_text(0x0001) == "0x0001 COMMAND_TIMEOUT"
    assert summary.mcu_fault_text(0, 0x0001) == "0x0000 (seen during the run: 0x0001 COMMAND_TIMEOUT)"
    assert summary.mcu_fault_text(0) == "0x0000"


def test_each_injected_fault_is_marked_with_time_distance_and_kind() -> None:
    course = load_course(COURSES + "straight.json")
    series = _series(course)
    rep = _report(course, faults_spec="link_cut@2+0.5,freeze@3.0,corrupt=1e-3", mcu_faults_seen=1)
    marks = fault_marks(rep, series)
    kinds = [m["kind"] for m in marks]
    assert kinds == ["link_cut", "freeze", "corrupt=0.001 (the whole run)"]
    assert marks[0]["s0"] == pytest.approx(2.0, abs=0.02) and marks[0]["s1"] == pytest.approx(2.5, abs=0.02)
    fig = build_figure(course, series, rep)
    texts = _texts(fig)
    assert any("link_cut @ 2 s, 2.0 m (for 0.5 s)" in t for t in texts), texts
    assert any("freeze @ 3 s, 3.0 m" in t for t in texts)
    assert any("corrupt=0.001" in t for t in texts)
    assert any("COMMAND_TIMEOUT" in t for t in texts), "the MCU fault bits by name in the title"
    # marked on the map and on both distance plots (a shaded window per timed fault)
    m, err, speed = fig.axes[:3]
    assert sum("link_cut" in t.get_text() for t in m.texts) == 1
    assert len([p for p in speed.patches]) >= 2
    assert speed.get_ylabel() == "speed (m/s)" and speed.get_xlabel().startswith("distance")


def test_mission_plot_draws_branches_markers_stops_and_the_driven_route() -> None:
    course = load_course(COURSES + "delivery.json")
    route = ["east", "north"]
    rc = route_course(course, route)
    series = _series(rc, t_end=rc.length_m)
    rep = _report(course, mission="delivery", mission_route=route, path_taken=["main", "east", "north"],
                  stations_expected=3, stations_reached=3, stops_m=[1.2, 3.5, 5.9],
                  stop_errors_m=[-0.009, -0.002, 0.0004])
    fig = build_figure(course, series, rep)
    ax = fig.axes[0]
    texts = _texts(fig)
    assert "route main > east > north, driven main > east > north" in ax.get_title()
    assert "station markers" in texts and "stops" in texts
    assert any("stop error at the stations (mm): -9, -2, +0" in t for t in texts)
    assert {"east", "north"} <= {t.get_text() for t in ax.texts}, "branches are named on the map"
    # every line of the course is drawn: main and both branches, each in its tape colour
    tape_lines = [ln for ln in ax.lines if len(ln.get_xdata()) > 50]
    assert len(tape_lines) == 3
    assert len(ax.patches) == len(course.markers)
    stops = [ln for ln in ax.lines if ln.get_marker() == "X"]
    assert len(stops) == 3
    x, y, _ = rc.pose_at(3.5)
    assert min(abs(ln.get_xdata()[0] - x) + abs(ln.get_ydata()[0] - y) for ln in stops) < 1e-6


def test_plot_is_sized_to_the_map(tmp_path) -> None:
    # a long thin course gets a short figure (no map floating in white space)
    course = load_course(COURSES + "straight.json")
    path = tmp_path / "p.png"
    write_plot(path, course, _series(course), _report(course))
    import matplotlib.image as mpimg
    h, w = mpimg.imread(path).shape[:2]
    assert h < 0.75 * w, (w, h)
