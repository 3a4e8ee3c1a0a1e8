"""Course files: the schema check names the file and the field; the geometry is what the segments say."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from tests.hil_sim.course import COURSES_DIR, CourseError, CourseTracker, load_course, parse_course

BASE = {"name": "t", "line_width_m": 0.05, "line_color": "yellow", "segments": [{"straight": 1.0}]}


def bad(**changes):
    data = dict(BASE)
    data.update(changes)
    return data


@pytest.mark.parametrize("data, field, words", [
    (bad(segments=[{"straight": 1.0}, {"curve": 3}]), "segments[1]", "unknown segment type 'curve'"),
    (bad(segments=[{"arc": {"radius": -1.0, "angle_deg": 90}}]), "segments[0].arc.radius", "must be > 0"),
    (bad(segments=[{"arc": {"radius": 1.0}}]), "segments[0].arc.angle_deg", "missing"),
    (bad(segments=[{"straight": "far"}]), "segments[0].straight", "expected a number"),
    (bad(segments=[]), "segments", "non-empty"),
    (bad(line_color="purple"), "line_color", "expected one of"),
    (bad(line_width_m=0), "line_width_m", "must be >="),
    (bad(floor={"texture": "marble"}), "floor.texture", "expected one of"),
    (bad(lighting={"shadows": [{"x": 0, "y": 0}]}), "lighting.shadows[0].radius_m", "missing"),
    (bad(gaps=[{"at_m": 5.0, "length_m": 0.1}]), "gaps[0].at_m", "beyond the end"),
    (bad(colour="red"), "colour", "unknown field"),
    ({"name": "t", "line_width_m": 0.05, "line_color": "yellow"}, "segments", "missing"),
    # a square of four 90-degree left turns whose last side runs back over the first
    (bad(segments=[{"straight": 2.0}, {"arc": {"radius": 0.5, "angle_deg": 90}}, {"straight": 1.0},
                   {"arc": {"radius": 0.5, "angle_deg": 90}}, {"straight": 1.0},
                   {"arc": {"radius": 0.5, "angle_deg": 90}}, {"straight": 2.0}]),
     "segments[6]", "crosses itself"),
])
def test_bad_course_names_the_field(data, field, words):
    with pytest.raises(CourseError) as exc:
        parse_course(data, "my.json")
    msg = str(exc.value)
    assert msg.startswith(f"my.json: {field}: "), msg
    assert words in msg, msg
    assert "\n" not in msg


def test_closed_course_seam_is_not_a_crossing():
    loop = bad(closed=True, segments=[{"straight": 1.0}, {"arc": {"radius": 0.5, "angle_deg": 180}},
                                      {"straight": 1.0}, {"arc": {"radius": 0.5, "angle_deg": 180}}])
    c = parse_course(loop, "loop.json")
    assert c.closed and math.hypot(*(c.xy[-1] - c.xy[0])) < 1e-9


def test_bad_json_and_missing_file(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text('{"name": "x",')
    with pytest.raises(CourseError, match=r"broken.json: not valid JSON: line 1"):
        load_course(p)
    with pytest.raises(CourseError, match=r"nope.json: no such course file"):
        load_course(tmp_path / "nope.json")


def test_cli_rejects_bad_course_in_one_line(tmp_path):
    p = tmp_path / "neg.json"
    p.write_text(json.dumps(bad(segments=[{"arc": {"radius": -2, "angle_deg": 45}}])))
    r = subprocess.run([sys.executable, "-m", "tests.hil_sim", "run", "--course", str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "neg.json: segments[0].arc.radius" in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_arc_geometry_and_length():
    c = parse_course(bad(segments=[{"straight": 1.0}, {"arc": {"radius": 2.0, "angle_deg": 90}}]))
    assert c.length_m == pytest.approx(1.0 + math.pi, abs=1e-9)
    # a left quarter circle of radius 2 from (1, 0) heading east ends at (3, 2) heading north
    np.testing.assert_allclose(c.xy[-1], [3.0, 2.0], atol=1e-9)
    assert c.heading[-1] == pytest.approx(math.pi / 2)


def test_tracker_signed_cross_track_error_and_progress():
    c = parse_course(bad(segments=[{"straight": 2.0}, {"arc": {"radius": 1.0, "angle_deg": -90}}]))
    tr = CourseTracker(c)
    for x in np.linspace(0, 1.5, 20):       # walk along, 3 cm left of the line
        tr.update(x, 0.03)
    assert tr.cte_m == pytest.approx(0.03, abs=1e-9)
    assert tr.s_m == pytest.approx(1.5, abs=1e-6)
    # on the right arc (centre (2, -1)), 2 cm outside it = to the left of the direction of travel
    for s in np.linspace(1.5, 2.0 + math.pi / 4, 40):
        x, y, _ = c.pose_at(s)
        tr.update(x, y)
    a = math.pi / 4
    tr.update(2.0 + 1.02 * math.sin(a), -1.0 + 1.02 * math.cos(a))
    assert tr.cte_m == pytest.approx(0.02, abs=1e-3)
    assert tr.s_m == pytest.approx(2.0 + a, abs=0.01)


def test_shipped_courses_load():
    names = sorted(p.name for p in COURSES_DIR.glob("*.json"))
    assert "default.json" in names and len(names) >= 3
    for n in names:
        load_course(COURSES_DIR / n)
    d = load_course()
    assert d.length_m == pytest.approx(100.0, abs=0.01)
    radii = [a for kind, a, _ in d.segments if kind == "arc"]
    assert min(radii) == 0.5 and max(radii) == 3.0
    assert any(kind == "arc" and abs(b) == 180 for kind, a, b in d.segments)   # a hairpin
