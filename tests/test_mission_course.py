"""Course `branches` and `markers` (tests/hil_sim/branches.py): schema, route geometry, rendering,
and the simulator's ground truth for a mission (route, stations, path taken)."""
import copy
import json

import cv2
import numpy as np
import pytest

from firmware.config import load_config
from tests.hil_sim.branches import Lines, route_course, truncate
from tests.hil_sim.course import CourseError, load_course, parse_course
from tests.hil_sim.delivery import Delivery
from tests.hil_sim.render import Renderer

CFG = load_config()
COURSE = load_course("delivery.json")
RAW = json.loads(open("tests/hil_sim/courses/delivery.json").read())


def test_branches_and_markers_parse():
    assert [b.name for b in COURSE.branches] == ["east", "north"]
    assert COURSE.branches[1].parent == "east" and COURSE.branches[0].color == "blue"
    assert [m.on for m in COURSE.markers] == ["main", "east", "north"]
    assert COURSE.markers[0].length_m == 0.05 and abs(COURSE.markers[0].width_m - 0.15) < 1e-9
    lines = Lines(COURSE)
    assert lines.side(COURSE.branches[0]) == "right" and lines.side(COURSE.branches[1]) == "left"


@pytest.mark.parametrize("edit, where", [
    (lambda d: d["branches"][1].update({"from": "west"}), "branches[1].from"),
    (lambda d: d["branches"][0].update({"color": "pink"}), "branches[0].color"),
    (lambda d: d["branches"][0].pop("at_m"), "branches[0].at_m"),
    (lambda d: d["branches"][0].update({"segments": []}), "branches[0].segments"),
    (lambda d: d["markers"][0].update({"on": "nowhere"}), "markers[0].on"),
    (lambda d: d["markers"][2].update({"size": 1}), "markers[2].size"),
])
def test_schema_errors_name_the_field(edit, where):
    d = copy.deepcopy(RAW)
    edit(d)
    with pytest.raises(CourseError) as e:
        parse_course(d, "c.json")
    assert str(e.value).startswith("c.json: " + where), str(e.value)


def test_truncate_and_route_length():
    assert truncate([("straight", 2.0, 0.0), ("arc", 1.0, -90.0)], 2.5) == [
        ("straight", 2.0, 0.0), ("arc", 1.0, pytest.approx(-np.degrees(0.5)))]
    route = route_course(COURSE, ["east", "north"])
    arc = 0.8 * np.radians(40)
    assert route.length_m == pytest.approx(2.2 + 2.3 + arc + 1.8, abs=0.01)
    assert route_course(COURSE, []) is COURSE


def test_renderer_draws_branches_and_markers():
    r = Renderer(COURSE, CFG.camera, seed=1)
    img = r.render(1.9, 0.0, 0.0)                      # the blue fork ahead
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    blue = cv2.inRange(hsv, (100, 102, 60), (130, 255, 255))
    assert cv2.countNonZero(blue) > 2000
    img = r.render(0.8, 0.0, 0.0)                      # the red marker 0.4 m ahead
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    red = cv2.inRange(hsv, (170, 102, 60), (179, 255, 255)) | cv2.inRange(hsv, (0, 102, 60), (10, 255, 255))
    assert cv2.countNonZero(red) > 1000


def _cfg(tmp_path, mission):
    p = tmp_path / "v.toml"
    p.write_text('[mission]\nfile = "%s"\n' % mission)
    return load_config(p)


def test_delivery_ground_truth(tmp_path):
    d = Delivery(COURSE, _cfg(tmp_path, "tests/hil_sim/missions/delivery.toml"))
    assert d.route == ["east", "north"] and d.stations == [("main", 1.2), ("east", 1.3), ("north", 1.4)]
    assert not d.fault_expected
    d = Delivery(COURSE, _cfg(tmp_path, "tests/hil_sim/missions/no_green.json"))
    assert d.route == [] and d.fault_expected == "fork"
    assert Delivery(COURSE, CFG).route_course is COURSE          # no mission: the main line
