"""Course files: load and check the JSON format, then the centreline geometry the world measures against.

A course is a chain of segments (`{"straight": m}` or `{"arc": {"radius": m, "angle_deg": deg}}`,
positive angle = left turn) laid from a start pose. The format is documented in `docs/hil.md`; every
error is a `CourseError` whose one-line message names the file and the field.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

COURSES_DIR = Path(__file__).with_name("courses")
DEFAULT_COURSE = COURSES_DIR / "default.json"

SAMPLE_STEP_M = 0.005        # centreline sampling: fine enough that the nearest sample is < 2.5 mm off

# Tape colours (BGR, as the camera sees them under full light) for the names the vision profiles use.
TAPE_BGR = {
    "yellow": (30, 190, 230),
    "blue": (200, 90, 30),
    "red": (40, 40, 210),
    "green": (60, 170, 40),
}

TOP_KEYS = {"name", "description", "line_width_m", "line_color", "line_bgr", "segments", "start",
            "closed", "floor", "lighting", "gaps", "wear", "distractors", "branches", "markers", "seed"}
FLOOR_KEYS = {"color", "texture", "texture_scale_m", "texture_contrast"}
TEXTURES = ("plain", "noise", "tiles", "wood")
LIGHTING_KEYS = {"brightness", "gradient_per_m", "shadows"}


class CourseError(Exception):
    """A course file is unreadable or breaks the schema; the message names the file and the field."""


@dataclass(frozen=True)
class Shadow:
    x: float
    y: float
    radius_m: float
    depth: float            # fraction of light removed at the centre (0..1)


@dataclass(frozen=True)
class Distractor:
    """A patch of path-coloured clutter on the floor (a box of the same tape, a sticker)."""
    x: float
    y: float
    length_m: float
    width_m: float
    angle_deg: float
    color: str


@dataclass(frozen=True)
class Gap:
    at_m: float             # distance along the centreline where the tape is missing
    length_m: float


@dataclass(frozen=True)
class Course:
    name: str
    path: str
    line_width_m: float
    line_color: str
    line_bgr: tuple[int, int, int]
    segments: tuple[tuple[str, float, float], ...]   # ("straight", length, 0) | ("arc", radius, angle_deg)
    start: tuple[float, float, float]                # x, y, heading (rad)
    closed: bool
    floor_bgr: tuple[int, int, int]
    floor_texture: str
    texture_scale_m: float
    texture_contrast: float
    brightness: float
    gradient_per_m: tuple[float, float]
    shadows: tuple[Shadow, ...]
    gaps: tuple[Gap, ...]
    wear: float
    distractors: tuple[Distractor, ...]
    branches: tuple[Any, ...]     # tests/hil_sim/branches.py Branch: lines leaving a parent line
    markers: tuple[Any, ...]      # tests/hil_sim/branches.py Marker: station crossbars
    seed: int
    # Sampled centreline (filled by __post_init__): points, distance along, heading, curvature.
    xy: np.ndarray = field(repr=False, compare=False, default=None)      # type: ignore[assignment]
    s: np.ndarray = field(repr=False, compare=False, default=None)       # type: ignore[assignment]
    heading: np.ndarray = field(repr=False, compare=False, default=None)  # type: ignore[assignment]
    curvature: np.ndarray = field(repr=False, compare=False, default=None)  # type: ignore[assignment]
    seg_index: np.ndarray = field(repr=False, compare=False, default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        xy, s, hd, k, idx = sample_centreline(self.segments, self.start, SAMPLE_STEP_M)
        for name, value in (("xy", xy), ("s", s), ("heading", hd), ("curvature", k), ("seg_index", idx)):
            object.__setattr__(self, name, value)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def bounds(self, margin_m: float) -> tuple[float, float, float, float]:
        """x0, y0, x1, y1 of the centreline plus a margin (and every distractor and shadow)."""
        xs = [self.xy[:, 0].min(), self.xy[:, 0].max()]
        ys = [self.xy[:, 1].min(), self.xy[:, 1].max()]
        for d in self.distractors:
            xs += [d.x, d.x]
            ys += [d.y, d.y]
        return min(xs) - margin_m, min(ys) - margin_m, max(xs) + margin_m, max(ys) + margin_m

    def tape_mask(self) -> np.ndarray:
        """Per centreline sample: is there tape here (False inside a `gaps` entry)?"""
        on = np.ones(len(self.s), bool)
        for g in self.gaps:
            on &= ~((self.s >= g.at_m) & (self.s <= g.at_m + g.length_m))
        return on

    def pose_at(self, s_m: float) -> tuple[float, float, float]:
        """Centreline point and heading at distance `s_m` along the course."""
        i = int(np.clip(np.searchsorted(self.s, s_m), 0, len(self.s) - 1))
        return float(self.xy[i, 0]), float(self.xy[i, 1]), float(self.heading[i])


# ---- geometry --------------------------------------------------------------------------------------

def sample_centreline(segments, start, step: float):
    """Points every ~`step` metres along the chain of segments (exact at every segment end)."""
    x, y, h = start
    pts, ss, hs, ks, idx = [[x, y]], [0.0], [h], [0.0], [0]
    s_total = 0.0
    for n, (kind, a, b) in enumerate(segments):
        if kind == "straight":
            length, kappa = a, 0.0
        else:
            length, kappa = a * math.radians(abs(b)), math.copysign(1.0 / a, b)
        count = max(1, int(math.ceil(length / step)))
        t = np.arange(1, count + 1) * (length / count)
        if kappa == 0.0:
            px = x + t * math.cos(h)
            py = y + t * math.sin(h)
            ph = np.full(count, h)
        else:
            r = 1.0 / kappa
            ph = h + kappa * t
            px = x + r * (np.sin(ph) - math.sin(h))
            py = y - r * (np.cos(ph) - math.cos(h))
        pts.append(np.column_stack([px, py]))
        ss.append(s_total + t)
        hs.append(ph)
        ks.append(np.full(count, kappa))
        idx.append(np.full(count, n))
        x, y, h = float(px[-1]), float(py[-1]), float(ph[-1])
        s_total += length
    xy = np.vstack([np.asarray(pts[0], float).reshape(1, 2)] + pts[1:])
    return (xy, np.concatenate([np.asarray(ss[0:1], float)] + ss[1:]),
            np.concatenate([np.asarray(hs[0:1], float)] + hs[1:]),
            np.concatenate([np.asarray(ks[0:1], float)] + ks[1:]),
            np.concatenate([np.asarray(idx[0:1])] + idx[1:]).astype(np.int32))


class CourseTracker:
    """Where the vehicle is relative to the centreline: distance along and signed cross-track error.

    Searches a window around the last match so a course that passes near itself never makes the
    vehicle jump ahead (or back) to the other part.
    """
    __slots__ = ("course", "i", "window", "s_m", "cte_m", "heading_err")

    def __init__(self, course: Course, window_m: float = 0.6) -> None:
        self.course = course
        self.window = max(4, int(window_m / SAMPLE_STEP_M))
        self.i = 0
        self.s_m = 0.0
        self.cte_m = 0.0
        self.heading_err = 0.0

    def update(self, x: float, y: float, heading: float | None = None) -> None:
        """Match the point (x, y); sets `s_m` (along, metres) and `cte_m` (positive = left of the line)."""
        c = self.course
        lo = max(0, self.i - self.window)
        hi = min(len(c.s), self.i + self.window + 1)
        d = c.xy[lo:hi]
        j = lo + int(np.argmin((d[:, 0] - x) ** 2 + (d[:, 1] - y) ** 2))
        self.i = j
        h = c.heading[j]
        dx, dy = x - c.xy[j, 0], y - c.xy[j, 1]
        along = math.cos(h) * dx + math.sin(h) * dy
        self.cte_m = -math.sin(h) * dx + math.cos(h) * dy
        self.s_m = float(min(max(c.s[j] + along, 0.0), c.s[-1]))
        if heading is not None:
            self.heading_err = math.remainder(heading - h, math.tau)


def find_crossing(course: Course, step: float = 0.02) -> tuple[int, int, float, float] | None:
    """(segment, earlier segment, x, y) where the centreline crosses or touches itself, else None.

    Two samples closer than the tape width but far apart along the course mean the tape overlaps
    itself; a closed course's seam (end meeting start) is allowed. Only samples in neighbouring
    cells of a tape-width grid can be that close, so only those pairs are measured (every run loads
    its course: all pairs of a 100 m course took a second); of several hits, the first sample's wins.
    """
    stride = max(1, int(round(step / SAMPLE_STEP_M)))
    xy, s, seg = course.xy[::stride], course.s[::stride], course.seg_index[::stride]
    w = course.line_width_m
    near_s = max(4 * w, 4 * step)
    total = s[-1]
    i, j = _grid_pairs(xy, w)
    d2 = ((xy[i] - xy[j]) ** 2).sum(-1)
    ds = np.abs(s[i] - s[j])
    if course.closed:
        ds = np.minimum(ds, total - ds)
    hit = np.flatnonzero((d2 < w * w) & (ds > near_s))
    if not len(hit):
        return None
    k = hit[np.lexsort((j[hit], i[hit]))[0]]
    i, j = int(i[k]), int(j[k])
    later, earlier = (i, j) if s[i] > s[j] else (j, i)
    return int(seg[later]), int(seg[earlier]), float(xy[later, 0]), float(xy[later, 1])


def _grid_pairs(xy: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair (i, j) of points in the same or adjacent cells of a `cell`-sized grid."""
    c = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64) + 1
    span = int(c[:, 1].max()) + 2
    key = c[:, 0] * span + c[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    ii, jj = [], []
    for off in (-span - 1, -span, -span + 1, -1, 0, 1, span - 1, span, span + 1):
        lo = np.searchsorted(sorted_key, key + off, "left")
        hi = np.searchsorted(sorted_key, key + off, "right")
        n = hi - lo
        ii.append(np.repeat(np.arange(len(xy)), n))
        starts = np.repeat(lo - np.cumsum(n) + n, n)
        jj.append(order[starts + np.arange(int(n.sum()))])
    return np.concatenate(ii), np.concatenate(jj)


# ---- loading and checking --------------------------------------------------------------------------

def _num(value: Any, where: str, fail, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        fail(where, f"expected a number, got {value!r}")
    v = float(value)
    if lo is not None and (v <= lo if lo_open else v < lo):
        fail(where, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        fail(where, f"must be <= {hi:g}, got {v:g}")
    return v


def _bgr(value: Any, where: str, fail) -> tuple[int, int, int]:
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255 for c in value)):
        fail(where, f"expected [B, G, R] with integers 0..255, got {value!r}")
    return (value[0], value[1], value[2])


def _obj(value: Any, where: str, fail, keys: set[str]) -> dict:
    if not isinstance(value, dict):
        fail(where, f"expected an object, got {value!r}")
    for k in value:
        if k not in keys:
            fail(f"{where}.{k}" if where else k, f"unknown field (expected one of {', '.join(sorted(keys))})")
    return value


def parse_course(data: Any, path: str = "<course>") -> Course:
    """Check a decoded JSON course against the schema and build it."""
    def fail(where: str, msg: str):
        raise CourseError(f"{path}: {where}: {msg}")

    if not isinstance(data, dict):
        fail("(top level)", f"expected a JSON object, got {type(data).__name__}")
    _obj(data, "", fail, TOP_KEYS)
    for key in ("name", "line_width_m", "line_color", "segments"):
        if key not in data:
            fail(key, "missing (required)")
    name = data["name"]
    if not isinstance(name, str) or not name:
        fail("name", f"expected a non-empty string, got {name!r}")
    width = _num(data["line_width_m"], "line_width_m", fail, 0.005, 0.5)
    color = data["line_color"]
    if color not in TAPE_BGR:
        fail("line_color", f"expected one of {', '.join(TAPE_BGR)}, got {color!r}")
    line_bgr = _bgr(data["line_bgr"], "line_bgr", fail) if "line_bgr" in data else TAPE_BGR[color]

    def parse_segments(segs: Any, where_list: str) -> list:
        if not isinstance(segs, list) or not segs:
            fail(where_list, "expected a non-empty list of segments")
        segments = []
        for n, seg in enumerate(segs):
            where = f"{where_list}[{n}]"
            if not isinstance(seg, dict) or len(seg) != 1:
                fail(where, f'expected one of {{"straight": m}} or {{"arc": {{"radius": m, "angle_deg": deg}}}}, '
                            f"got {seg!r}")
            (kind, val), = seg.items()
            if kind == "straight":
                segments.append(("straight", _num(val, where + ".straight", fail, 0.0, 1000.0, lo_open=True), 0.0))
            elif kind == "arc":
                _obj(val, where + ".arc", fail, {"radius", "angle_deg"})
                for k in ("radius", "angle_deg"):
                    if k not in val:
                        fail(f"{where}.arc.{k}", "missing (required)")
                radius = _num(val["radius"], where + ".arc.radius", fail, 0.0, 1000.0, lo_open=True)
                if radius < width:
                    fail(where + ".arc.radius", f"{radius:g} m is tighter than the tape is wide ({width:g} m)")
                angle = _num(val["angle_deg"], where + ".arc.angle_deg", fail, -360.0, 360.0)
                if angle == 0.0:
                    fail(where + ".arc.angle_deg", "must not be 0")
                segments.append(("arc", radius, angle))
            else:
                fail(where, f"unknown segment type {kind!r} (expected straight or arc)")
        return segments

    segments = parse_segments(data["segments"], "segments")

    start = (0.0, 0.0, 0.0)
    if "start" in data:
        st = _obj(data["start"], "start", fail, {"x", "y", "heading_deg"})
        start = (_num(st.get("x", 0.0), "start.x", fail), _num(st.get("y", 0.0), "start.y", fail),
                 math.radians(_num(st.get("heading_deg", 0.0), "start.heading_deg", fail)))
    closed = data.get("closed", False)
    if not isinstance(closed, bool):
        fail("closed", f"expected true or false, got {closed!r}")

    floor = _obj(data.get("floor", {}), "floor", fail, FLOOR_KEYS)
    floor_bgr = _bgr(floor["color"], "floor.color", fail) if "color" in floor else (125, 135, 145)
    texture = floor.get("texture", "noise")
    if texture not in TEXTURES:
        fail("floor.texture", f"expected one of {', '.join(TEXTURES)}, got {texture!r}")
    tex_scale = _num(floor.get("texture_scale_m", 0.3), "floor.texture_scale_m", fail, 0.01, 10.0)
    tex_contrast = _num(floor.get("texture_contrast", 0.08), "floor.texture_contrast", fail, 0.0, 0.5)

    light = _obj(data.get("lighting", {}), "lighting", fail, LIGHTING_KEYS)
    brightness = _num(light.get("brightness", 1.0), "lighting.brightness", fail, 0.05, 2.0)
    grad = light.get("gradient_per_m", [0.0, 0.0])
    if not isinstance(grad, list) or len(grad) != 2:
        fail("lighting.gradient_per_m", f"expected [dx, dy] (brightness change per metre), got {grad!r}")
    gradient = (_num(grad[0], "lighting.gradient_per_m[0]", fail, -1.0, 1.0),
                _num(grad[1], "lighting.gradient_per_m[1]", fail, -1.0, 1.0))
    shadows_raw = light.get("shadows", [])
    if not isinstance(shadows_raw, list):
        fail("lighting.shadows", "expected a list")
    shadows = []
    for n, sh in enumerate(shadows_raw):
        w = f"lighting.shadows[{n}]"
        _obj(sh, w, fail, {"x", "y", "radius_m", "depth"})
        for k in ("x", "y", "radius_m"):
            if k not in sh:
                fail(f"{w}.{k}", "missing (required)")
        shadows.append(Shadow(_num(sh["x"], w + ".x", fail), _num(sh["y"], w + ".y", fail),
                              _num(sh["radius_m"], w + ".radius_m", fail, 0.0, 100.0, lo_open=True),
                              _num(sh.get("depth", 0.5), w + ".depth", fail, 0.0, 0.9)))

    gaps_raw = data.get("gaps", [])
    if not isinstance(gaps_raw, list):
        fail("gaps", "expected a list")
    gaps = []
    for n, g in enumerate(gaps_raw):
        w = f"gaps[{n}]"
        _obj(g, w, fail, {"at_m", "length_m"})
        for k in ("at_m", "length_m"):
            if k not in g:
                fail(f"{w}.{k}", "missing (required)")
        gaps.append(Gap(_num(g["at_m"], w + ".at_m", fail, 0.0),
                        _num(g["length_m"], w + ".length_m", fail, 0.0, 10.0, lo_open=True)))
    wear = _num(data.get("wear", 0.0), "wear", fail, 0.0, 0.5)

    dist_raw = data.get("distractors", [])
    if not isinstance(dist_raw, list):
        fail("distractors", "expected a list")
    distractors = []
    for n, d in enumerate(dist_raw):
        w = f"distractors[{n}]"
        _obj(d, w, fail, {"x", "y", "length_m", "width_m", "angle_deg", "color"})
        for k in ("x", "y", "length_m", "width_m"):
            if k not in d:
                fail(f"{w}.{k}", "missing (required)")
        dc = d.get("color", color)
        if dc not in TAPE_BGR:
            fail(f"{w}.color", f"expected one of {', '.join(TAPE_BGR)}, got {dc!r}")
        distractors.append(Distractor(_num(d["x"], w + ".x", fail), _num(d["y"], w + ".y", fail),
                                      _num(d["length_m"], w + ".length_m", fail, 0.0, 10.0, lo_open=True),
                                      _num(d["width_m"], w + ".width_m", fail, 0.0, 10.0, lo_open=True),
                                      _num(d.get("angle_deg", 0.0), w + ".angle_deg", fail), dc))

    from tests.hil_sim.branches import parse_branches       # docs/hil.md: branches and markers
    branches, markers = parse_branches(data, width, TAPE_BGR, parse_segments, _num, _obj, fail)
    seed = data.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        fail("seed", f"expected a non-negative integer, got {seed!r}")

    course = Course(name=name, path=path, line_width_m=width, line_color=color, line_bgr=line_bgr,
                    segments=tuple(segments), start=start, closed=closed, floor_bgr=floor_bgr,
                    floor_texture=texture, texture_scale_m=tex_scale, texture_contrast=tex_contrast,
                    brightness=brightness, gradient_per_m=gradient, shadows=tuple(shadows),
                    gaps=tuple(gaps), wear=wear, distractors=tuple(distractors),
                    branches=branches, markers=markers, seed=seed)
    for n, g in enumerate(course.gaps):
        if g.at_m > course.length_m:
            fail(f"gaps[{n}].at_m", f"{g.at_m:g} m is beyond the end of the course ({course.length_m:.2f} m)")
    if closed:
        gap = math.hypot(*(course.xy[-1] - course.xy[0]))
        if gap > width:
            fail("closed", f"the course is marked closed but its end is {gap:.3f} m from its start")
    crossing = find_crossing(course)
    if crossing is not None:
        later, earlier, x, y = crossing
        fail(f"segments[{later}]", f"the course crosses itself (over segments[{earlier}]) "
                                   f"near x={x:.2f}, y={y:.2f}")
    return course


def load_course(path: str | Path | None = None) -> Course:
    """Read and check a course file (default: the 100 m default course)."""
    p = Path(path) if path is not None else DEFAULT_COURSE
    if not p.exists() and not p.is_absolute():
        # a bare name ("hairpin.json", or "hairpin") means one of the shipped courses
        names = (p,) if p.suffix else (p, p.with_name(p.name + ".json"))
        p = next((COURSES_DIR / n for n in names if (COURSES_DIR / n).exists()), p)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise CourseError(f"{p}: no such course file") from None
    except OSError as exc:
        raise CourseError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CourseError(f"{p}: not valid JSON: line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    return parse_course(data, str(p))
