"""Fork and marker sensing (firmware/vision/forks.py) and the mission executor on rendered frames of
the delivery course, with an ideal vehicle (it drives exactly the commanded speed along the line)."""

import numpy as np
import pytest

from firmware.config import load_config
from firmware.mission import MissionRunner, load_mission
from firmware.vision import LineDetector
from firmware.vision.forks import SIDE_LEFT, SIDE_RIGHT, RouteSensor
from tests.hil_sim.branches import Lines, route_course
from tests.hil_sim.course import load_course
from tests.hil_sim.render import Renderer

CFG = load_config()
COURSE = load_course("delivery.json")


@pytest.fixture(scope="module")
def renderer():
    return Renderer(COURSE, CFG.camera, seed=1)


def test_marker_ground_distance_within_5mm(renderer):
    sen = RouteSensor(CFG, ("yellow", "blue"), "red")
    for ahead in (0.58, 0.5, 0.4, 0.3, 0.2):
        sen.update(renderer.render(1.2 - ahead, 0.0, 0.0))
        assert sen.marker_seen and sen.marker_complete, ahead
        assert abs(sen.marker_x_m - ahead) < 0.005, (ahead, sen.marker_x_m)
        assert 0.13 < sen.marker_across_m < 0.18 and 0.03 < sen.marker_len_m < 0.07
    sen.update(renderer.render(1.2 - 0.1, 0.0, 0.0))       # under the camera's near edge
    assert not sen.marker_complete


def test_no_fork_on_plain_line_and_marker_is_not_a_fork(renderer):
    sen = RouteSensor(CFG, ("yellow", "blue"), "red")
    for x in np.arange(0.0, 1.5, 0.1):
        sen.update(renderer.render(float(x), 0.0, 0.0))
        assert sen.fork_bands == 0, x


def test_colour_fork_seen_ahead_and_branch_side(renderer):
    sen = RouteSensor(CFG, ("yellow", "blue"), "red")
    sen.update(renderer.render(1.9, 0.0, 0.0))               # the blue fork 0.3 m ahead
    assert sen.fork_bands >= 2 and sen.has_color(1) and sen.has_color(0)
    assert sen.side_of(1, 0) == SIDE_RIGHT


def test_select_follows_the_chosen_arm(renderer):
    lines = Lines(COURSE)
    east = lines.lines["east"]
    i = int(np.searchsorted(east["s"], 2.2))                   # 0.1 m before the blue split
    x, y, h = float(east["xy"][i, 0]), float(east["xy"][i, 1]), float(east["heading"][i])
    frame = renderer.render(x, y, h)
    det = LineDetector(CFG).detect(frame)
    sen = RouteSensor(CFG, ("yellow", "blue"), "red")
    sen.update(frame)
    assert sen.fork_bands >= 1
    sen.select(det, 1, -1, SIDE_LEFT)
    left = det.bands[-1, 0]
    sen.select(det, 1, -1, SIDE_RIGHT)
    right = det.bands[-1, 0]
    assert left < right - 20, (left, right)                   # two arms, pixels apart at the top


def drive(mission_path, speed, t_max=40.0):
    """An ideal vehicle on the mission's route: speed = min(cruise, the mission's cap), no lag."""
    cfg = load_config()
    mission = load_mission(mission_path, cfg)
    runner = MissionRunner(cfg, mission)
    det = LineDetector(cfg)
    route = route_course(COURSE, ["east", "north"])
    r = Renderer(COURSE, cfg.camera, seed=2)
    s, t, dt = 0.0, 0.0, 1.0 / 30
    stops = []
    v = 0.0
    while t < t_max and s < route.length_m - 0.3:
        x, y, h = route.pose_at(s)
        now = int(t * 1e9)
        frame = r.render(x, y, h)
        runner.on_frame(det.detect(frame), frame, now, now)
        runner.tick(now, v)
        if runner.fault:
            break
        v_new = min(speed, runner.speed_cap_m_s) if not runner.hold else 0.0
        if v > 0 and v_new == 0:
            stops.append(s)
        v = v_new
        s += v * dt
        t += dt
    return runner, stops


def test_ideal_vehicle_stops_on_every_marker():
    runner, stops = drive("tests/hil_sim/missions/delivery.toml", 0.5)
    assert runner.fault == 0 and runner.done and runner.stations == 3
    lines = Lines(COURSE)
    want = [lines.route_offset(["east", "north"], m.on, m.at_m) for m in COURSE.markers]
    assert len(stops) == 3
    for got, exp in zip(stops, want):
        assert abs(got - exp) < 0.03, (stops, want)


def test_mission_work_per_frame_does_not_grow_memory(renderer):
    import tracemalloc
    cfg = load_config()
    runner = MissionRunner(cfg, load_mission("tests/hil_sim/missions/delivery.toml", cfg))
    det = LineDetector(cfg)
    frames = [renderer.render(x, 0.0, 0.0).copy() for x in (0.7, 0.9, 1.7, 1.9)]   # marker, fork
    t = 0

    def work(n):
        nonlocal t
        for i in range(n):
            f = frames[i % len(frames)]
            t += 33_000_000
            runner.on_frame(det.detect(f), f, t, t)
            runner.tick(t, 0.5)
            runner.odo_m = 0.0                       # stay inside the step's window
            runner.step_odo = 0.0

    work(50)
    tracemalloc.start()
    work(50)
    snap0 = tracemalloc.take_snapshot()
    base, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    work(400)
    _, peak = tracemalloc.get_traced_memory()
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    net = sum(s.size_diff for s in snap1.compare_to(snap0, "lineno"))
    print("mission alloc: net %d B over 400 frames, peak %d B" % (net, peak - base))
    assert net < 4096, net                       # no growth per frame (400 frames)
    assert peak - base < 64 * 1024, peak - base  # nothing frame-sized: OpenCV's small stats tables only


def test_marker_not_found_within_the_window_is_a_fault():
    from firmware import mission as M
    runner, stops = drive("tests/hil_sim/missions/marker_missed.toml", 0.5)
    assert runner.fault == M.M_FAULT_MARKER and runner.hold and runner.speed_cap_m_s == 0.0
    assert runner.stations == 0 and 0.5 <= runner.odo_m <= 0.55
