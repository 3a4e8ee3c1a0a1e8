"""Course `branches` and `markers` (docs/hil.md, docs/missions.md): parsing, geometry and routes.

A branch is a chain of segments of its own colour that leaves a parent line (the main line or an
earlier branch) at `at_m` along it, starting at the parent's pose there. A marker is a crossbar of a
marker colour across a line at `at_m` along it. A route is the list of branch names a vehicle takes
(each leaving the previous line); `route_course` turns it into one centreline the run is measured on.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

MAIN = "main"
BRANCH_KEYS = {"name", "from", "at_m", "color", "segments"}
MARKER_KEYS = {"on", "at_m", "color", "length_m", "width_m"}
MARKER_LENGTH_M = 0.05          # along the line (docs/missions.md)
MARKER_WIDTH_LINES = 3.0        # across the line, in line widths


@dataclass(frozen=True)
class Branch:
    name: str
    parent: str
    at_m: float
    color: str
    segments: tuple[tuple[str, float, float], ...]


@dataclass(frozen=True)
class Marker:
    on: str
    at_m: float
    color: str
    length_m: float
    width_m: float


def parse_branches(data: dict, line_width: float, colors, parse_segments, num, obj, fail):
    """(branches, markers) from the course JSON; `parse_segments(list, where)` checks a segment list."""
    raw = data.get("branches", [])
    if not isinstance(raw, list):
        fail("branches", "expected a list of branches")
    branches: list[Branch] = []
    names = {MAIN}
    for n, b in enumerate(raw):
        w = f"branches[{n}]"
        obj(b, w, fail, BRANCH_KEYS)
        for k in ("name", "at_m", "color", "segments"):
            if k not in b:
                fail(f"{w}.{k}", "missing (required)")
        name = b["name"]
        if not isinstance(name, str) or not name or name in names:
            fail(f"{w}.name", f"expected a new non-empty name, got {name!r}")
        parent = b.get("from", MAIN)
        if parent not in names:
            fail(f"{w}.from", f"no earlier line named {parent!r} (have {', '.join(sorted(names))})")
        if b["color"] not in colors:
            fail(f"{w}.color", f"expected one of {', '.join(colors)}, got {b['color']!r}")
        branches.append(Branch(name, parent, num(b["at_m"], w + ".at_m", fail, 0.0), b["color"],
                               tuple(parse_segments(b["segments"], w + ".segments"))))
        names.add(name)
    raw = data.get("markers", [])
    if not isinstance(raw, list):
        fail("markers", "expected a list of markers")
    markers = []
    for n, m in enumerate(raw):
        w = f"markers[{n}]"
        obj(m, w, fail, MARKER_KEYS)
        for k in ("at_m", "color"):
            if k not in m:
                fail(f"{w}.{k}", "missing (required)")
        on = m.get("on", MAIN)
        if on not in names:
            fail(f"{w}.on", f"no line named {on!r}")
        if m["color"] not in colors:
            fail(f"{w}.color", f"expected one of {', '.join(colors)}, got {m['color']!r}")
        markers.append(Marker(on, num(m["at_m"], w + ".at_m", fail, 0.0), m["color"],
                              num(m.get("length_m", MARKER_LENGTH_M), w + ".length_m", fail, 0.0, 1.0, lo_open=True),
                              num(m.get("width_m", MARKER_WIDTH_LINES * line_width), w + ".width_m", fail,
                                  0.0, 2.0, lo_open=True)))
    return tuple(branches), tuple(markers)


# ---- geometry ----------------------------------------------------------------------------------------

def truncate(segments, length: float) -> list[tuple[str, float, float]]:
    """The first `length` metres of a segment chain (the last segment cut short)."""
    out, left = [], length
    for kind, a, b in segments:
        seg_len = a if kind == "straight" else a * math.radians(abs(b))
        if left <= 1e-9:
            break
        if seg_len <= left:
            out.append((kind, a, b))
            left -= seg_len
        else:
            if kind == "straight":
                out.append((kind, left, 0.0))
            else:
                out.append((kind, a, math.copysign(math.degrees(left / a), b)))
            left = 0.0
    return out


class Lines:
    """Every line of a course: name -> (colour, start pose, segments, sampled xy, s, heading)."""

    def __init__(self, course) -> None:
        from tests.hil_sim.course import SAMPLE_STEP_M, sample_centreline
        self.course = course
        self.lines: dict[str, dict[str, Any]] = {}
        self._add(MAIN, course.line_color, course.start, course.segments, None, 0.0)
        for b in course.branches:
            parent = self.lines[b.parent]
            i = int(np.clip(np.searchsorted(parent["s"], b.at_m), 0, len(parent["s"]) - 1))
            start = (float(parent["xy"][i, 0]), float(parent["xy"][i, 1]), float(parent["heading"][i]))
            self._add(b.name, b.color, start, b.segments, b.parent, b.at_m)
        self._sample = sample_centreline
        self._step = SAMPLE_STEP_M

    def _add(self, name, color, start, segments, parent, at_m) -> None:
        from tests.hil_sim.course import SAMPLE_STEP_M, sample_centreline
        xy, s, hd, _, _ = sample_centreline(segments, start, SAMPLE_STEP_M)
        self.lines[name] = {"color": color, "start": start, "segments": tuple(segments), "parent": parent,
                            "at_m": at_m, "xy": xy, "s": s, "heading": hd}

    def side(self, branch: Branch) -> str:
        """Which side of its parent a branch leaves to: 'left' or 'right' (by its first 0.3 m)."""
        line = self.lines[branch.name]
        parent = self.lines[branch.parent]
        i = int(np.clip(np.searchsorted(line["s"], 0.3), 0, len(line["s"]) - 1))
        j = int(np.clip(np.searchsorted(parent["s"], branch.at_m + 0.3), 0, len(parent["s"]) - 1))
        h = parent["heading"][int(np.clip(np.searchsorted(parent["s"], branch.at_m), 0, len(parent["s"]) - 1))]
        dx, dy = line["xy"][i] - parent["xy"][j]
        return "left" if -math.sin(h) * dx + math.cos(h) * dy > 0 else "right"

    def route_segments(self, route: list[str]):
        """(start pose, segment chain) of the centreline main -> route[0] -> route[1] ..."""
        chain = [MAIN] + list(route)
        segs: list = []
        for k, name in enumerate(chain):
            line = self.lines[name]
            if k + 1 < len(chain):
                nxt = self.lines[chain[k + 1]]
                if nxt["parent"] != name:
                    raise ValueError(f"branch {chain[k + 1]!r} does not leave {name!r}")
                segs += truncate(line["segments"], nxt["at_m"])
            else:
                segs += list(line["segments"])
        return self.course.start, segs

    def route_offset(self, route: list[str], line: str, at_m: float) -> float | None:
        """Distance along the route's centreline of the point `at_m` along `line` (None: off route)."""
        chain = [MAIN] + list(route)
        if line not in chain:
            return None
        base = 0.0
        for name in chain:
            if name == line:
                return base + at_m
            nxt = chain[chain.index(name) + 1]
            base += self.lines[nxt]["at_m"]
        return None


def route_course(course, route: list[str]):
    """A Course whose centreline is the route (same floor, tape and markers); the course if no route."""
    if not route:
        return course
    start, segs = Lines(course).route_segments(route)
    return dataclasses.replace(course, segments=tuple(segs), start=start, gaps=())


def marker_rects(course):
    """Markers as floor rectangles (x, y, length along the line, width across, angle, colour)."""
    lines = Lines(course)
    out = []
    for m in course.markers:
        line = lines.lines[m.on]
        i = int(np.clip(np.searchsorted(line["s"], m.at_m), 0, len(line["s"]) - 1))
        out.append((float(line["xy"][i, 0]), float(line["xy"][i, 1]), m.length_m, m.width_m,
                    math.degrees(float(line["heading"][i])), m.color))
    return out
