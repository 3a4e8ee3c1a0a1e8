"""Delivery missions: the mission file (TOML or JSON) and the step executor the loop runs.

    mission = load_mission(path, cfg)            # MissionError naming the file and the step
    runner = MissionRunner(cfg, mission, events) # built once; the tick allocates nothing
    runner.on_frame(det, frame, capture_ns, now) # every new frame, before the steering law
    runner.tick(now, measured_speed_m_s)         # every tick: odometry, braking, dwell, faults
    runner.speed_cap_m_s, runner.hold            # what the loop commands

Steps (docs/missions.md): `follow` a colour; `fork` (take left | right | straight | a colour) at
the next fork within `within_m`; `station`: stop with the reference point on the next marker within
`within_m`, wait `dwell_s`, count it; `finish`. A fork or marker not found within its distance is a
mission fault: zero speed, held (armed, STOPPED), reported.
"""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from firmware.config import Config
from firmware.events import EV_MISSION, pack_mission
from firmware.vision.forks import SIDE_LEFT, SIDE_NEAREST, SIDE_RIGHT, RouteSensor

FOLLOW, FORK, STATION, FINISH = range(4)
KIND_NAMES = ("follow", "fork", "station", "finish")
TAKE_STRAIGHT, TAKE_LEFT, TAKE_RIGHT, TAKE_COLOR = range(4)
TAKES = {"straight": TAKE_STRAIGHT, "left": TAKE_LEFT, "right": TAKE_RIGHT}

# mission phases / results (event codes' `what`)
M_STEP, M_FORK_TAKEN, M_MARKER_SEEN, M_STATION, M_DEPART, M_FINISHED, M_FAULT_FORK, \
    M_FAULT_MARKER = range(8)
WHAT_NAMES = ("step", "fork taken", "marker seen", "station reached", "departing", "finished",
              "FAULT: no fork", "FAULT: marker missed")

_SEEK, _PASS, _BRAKE, _HALT, _DWELL, _CLEAR = range(6)
REST_M_S = 0.02                 # measured speed below this = at rest (dwell starts)
NO_CAP = 1e9


class MissionError(ValueError):
    """A mission file is unreadable or holds a bad step; the message names the file and the step."""


@dataclass(frozen=True)
class Step:
    kind: int
    color: str = ""             # follow: the colour; fork: the colour to take (TAKE_COLOR)
    take: int = TAKE_STRAIGHT
    within_m: float = 0.0       # fork / station: must be found within this distance
    dwell_s: float = 0.0        # station

    def describe(self) -> str:
        if self.kind == FOLLOW:
            return "follow " + self.color
        if self.kind == FORK:
            what = self.color if self.take == TAKE_COLOR else ("straight", "left", "right")[self.take]
            return "fork: take %s (within %.1f m)" % (what, self.within_m)
        if self.kind == STATION:
            return "station: stop %.1f s (within %.1f m)" % (self.dwell_s, self.within_m)
        return "finish"


@dataclass(frozen=True)
class Mission:
    name: str
    path: str
    steps: tuple[Step, ...]

    @property
    def colors(self) -> tuple[str, ...]:
        """The line colours the mission may follow (in order of appearance)."""
        out = []
        for s in self.steps:
            if s.color and s.color not in out:
                out.append(s.color)
        return tuple(out)

    @property
    def stations(self) -> int:
        return sum(1 for s in self.steps if s.kind == STATION)


def load_mission(path: str | Path, cfg: Config) -> Mission:
    """Read and check a mission file (.toml or .json, by its suffix)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise MissionError(f"{p}: no such mission file") from None
    except OSError as exc:
        raise MissionError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
        data = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except UnicodeDecodeError:
        raise MissionError(f"{p}: not UTF-8 text") from None
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise MissionError(f"{p}: not valid {'JSON' if p.suffix.lower() == '.json' else 'TOML'}: {exc}") from None
    return parse_mission(data, cfg, str(p))


def parse_mission(data, cfg: Config, path: str = "<mission>") -> Mission:
    m = cfg.mission
    colors = cfg.vision.colors

    def fail(where: str, msg: str):
        raise MissionError(f"{path}: {where}: {msg}")

    if not isinstance(data, dict):
        fail("(top level)", "expected a table / object")
    for k in data:
        if k not in ("name", "steps"):
            fail(k, "unknown key (expected name, steps)")
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str):
        fail("name", f"expected a string, got {name!r}")
    raw = data.get("steps")
    if not isinstance(raw, list) or not raw:
        fail("steps", "expected a non-empty list of steps")

    def number(st: dict, key: str, where: str, default: float, lo: float, hi: float) -> float:
        v = st.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            fail(f"{where}.{key}", f"expected a number, got {v!r}")
        if not lo <= v <= hi:
            fail(f"{where}.{key}", f"{v!r} is out of range {lo:g}..{hi:g}")
        return float(v)

    def color(st: dict, key: str, where: str) -> str:
        c = st.get(key)
        if not isinstance(c, str) or c not in colors:      # (a list or table is no name either)
            fail(f"{where}.{key}", f"no colour profile named {c!r} (have {', '.join(sorted(colors))})")
        if c == m.marker_color:
            fail(f"{where}.{key}", f"{c!r} is the marker colour ([mission] marker_color)")
        return c

    allowed = {"follow": {"do", "color"}, "fork": {"do", "take", "within_m"},
               "station": {"do", "dwell_s", "within_m"}, "finish": {"do"}}
    steps = []
    for n, st in enumerate(raw):
        where = f"steps[{n}]"
        if not isinstance(st, dict):
            fail(where, f"expected a table / object, got {st!r}")
        do = st.get("do")
        if not isinstance(do, str) or do not in allowed:
            fail(f"{where}.do", f"expected one of {', '.join(allowed)}, got {do!r}")
        for k in st:
            if k not in allowed[do]:
                fail(f"{where}.{k}", f"unknown key for a {do} step (expected {', '.join(sorted(allowed[do]))})")
        if do == "follow":
            steps.append(Step(FOLLOW, color=color(st, "color", where)))
        elif do == "fork":
            take = st.get("take")
            within = number(st, "within_m", where, m.fork_within_m, 0.1, 1000.0)
            if isinstance(take, str) and take in TAKES:
                steps.append(Step(FORK, take=TAKES[take], within_m=within))
            elif isinstance(take, str):
                steps.append(Step(FORK, color=color(st, "take", where), take=TAKE_COLOR, within_m=within))
            else:
                fail(f"{where}.take", f"expected left, right, straight or a colour, got {take!r}")
        elif do == "station":
            steps.append(Step(STATION, dwell_s=number(st, "dwell_s", where, m.dwell_s, 0.0, 3600.0),
                              within_m=number(st, "within_m", where, m.marker_within_m, 0.1, 1000.0)))
        else:
            steps.append(Step(FINISH))
            if n != len(raw) - 1:
                fail(where, "finish must be the last step")
    return Mission(name=name, path=path, steps=tuple(steps))


class MissionRunner:
    """Executes a Mission inside the loop's tick. Allocation-free after construction."""

    __slots__ = ("mission", "steps", "n_steps", "sensor", "events", "index", "phase", "odo_m",
                 "step_odo", "pass_until", "current", "prefer", "side", "speed_cap_m_s", "hold",
                 "fault", "done", "stations", "marker_rem_m", "_last_ns", "_v", "_brake", "_lag",
                 "_creep", "_tol", "_pass_m", "_clear_m", "_dwell_until", "_color_index",
                 "stop_errors_m", "_marker_cold", "marker_at_m", "_odo_lag")

    def __init__(self, cfg: Config, mission: Mission, events=None) -> None:
        m = cfg.mission
        self.mission = mission
        self.steps = mission.steps
        self.n_steps = len(mission.steps)
        colors = tuple(dict.fromkeys((cfg.vision.track,) + mission.colors))
        self.sensor = RouteSensor(cfg, colors, m.marker_color, m.marker_min_across_m,
                                  m.marker_max_length_m)
        self._color_index = {c: i for i, c in enumerate(colors)}
        self.events = events            # firmware.events.EventRing, or None
        self.current = 0
        self.prefer = -1
        self.side = SIDE_NEAREST
        self._brake, self._lag, self._creep = m.brake_m_s2, m.stop_lag_s, m.creep_m_s
        self._tol, self._pass_m, self._clear_m = m.stop_tolerance_m, m.fork_pass_m, 0.15
        self._odo_lag = m.odometry_lag_s
        self.stop_errors_m = [0.0] * max(1, mission.stations)   # the vehicle's own estimate at rest
        self.reset()

    def reset(self) -> None:
        self.index = -1
        self.phase = _SEEK
        self.odo_m = 0.0
        self.step_odo = 0.0
        self.pass_until = 0.0
        self.current = 0
        self.prefer = -1
        self.side = SIDE_NEAREST
        self.speed_cap_m_s = NO_CAP
        self.hold = False
        self.fault = 0
        self.done = False
        self.stations = 0
        self.marker_rem_m = math.nan
        self.marker_at_m = math.nan
        self._marker_cold = 0.0
        self._last_ns = -1
        self._v = 0.0
        self._dwell_until = 0
        self._next(0)

    # ---- step sequencing ---------------------------------------------------------------------

    def _push(self, what: int, arg: int, now: int) -> None:
        if self.events is not None:
            self.events.push(EV_MISSION, pack_mission(self.index, what, arg), now)

    def _next(self, now: int) -> None:
        """Advance to the next step that waits for something (follow steps act at once)."""
        while True:
            self.index += 1
            self.phase = _SEEK
            self.step_odo = self.odo_m
            if self.index >= self.n_steps:
                self.done = True
                self._push(M_FINISHED, self.stations, now)
                return
            st = self.steps[self.index]
            self._push(M_STEP, st.kind, now)
            if st.kind == FOLLOW:
                self.current = self._color_index[st.color]
                self.prefer = -1
                continue
            if st.kind == FINISH:
                self.index += 1
                self.done = True
                self._push(M_FINISHED, self.stations, now)
                return
            return

    def _fail(self, what: int, now: int) -> None:
        self.fault = what
        self.hold = True
        self.speed_cap_m_s = 0.0
        self._push(what, int((self.odo_m - self.step_odo) * 100), now)   # cm driven in the step

    @property
    def step(self) -> Step | None:
        return self.steps[self.index] if 0 <= self.index < self.n_steps else None

    def status(self) -> str:
        """One phrase for the status line (allocates: the status task only)."""
        if self.fault:
            return "mission=FAULT(%s) step=%d/%d stations=%d" % (
                WHAT_NAMES[self.fault], self.index + 1, self.n_steps, self.stations)
        if self.done:
            return "mission=done stations=%d" % self.stations
        return "mission=%d/%d:%s stations=%d odo=%.2fm" % (
            self.index + 1, self.n_steps, KIND_NAMES[self.steps[self.index].kind], self.stations, self.odo_m)

    # ---- per frame ---------------------------------------------------------------------------

    def on_frame(self, det, frame, capture_ns: int, now: int) -> None:
        """Sense forks and markers, decide at forks, and point `det` at the line to follow."""
        sen = self.sensor
        sen.update(frame)
        st = self.step
        if self.fault == 0 and not self.done and st is not None:
            if st.kind == FORK and self.phase == _SEEK and sen.fork_bands >= 1:
                target = -1
                side = SIDE_NEAREST
                if st.take == TAKE_COLOR:
                    k = self._color_index[st.color]
                    if sen.has_color(k):
                        target = k
                        if k != self.current:
                            side = sen.side_of(k, self.current)
                elif st.take == TAKE_LEFT or st.take == TAKE_RIGHT:
                    side = SIDE_LEFT if st.take == TAKE_LEFT else SIDE_RIGHT
                    target = self._extreme_color(side)
                else:
                    target = self.current
                if target >= 0:             # this fork offers what the step asks for: commit
                    self.prefer = target if target != self.current else -1
                    self.side = side
                    self.phase = _PASS
                    self.pass_until = self.odo_m + self._pass_m
                    self._push(M_FORK_TAKEN, target | (side & 0xFF) << 8, now)
            elif st.kind == STATION and (self.phase == _SEEK or self.phase == _BRAKE) \
                    and sen.marker_seen and sen.marker_complete and self.odo_m >= self._marker_cold:
                # marker distance now = at capture minus what was driven since
                dt = (now - capture_ns) * 1e-9 if capture_ns and now > capture_ns else 0.0
                # position = odometer + v * lag: the wheel speed telemetry lags the wheels, so a
                # plain odometer runs behind while accelerating and over-counts while braking
                self.marker_at_m = self.odo_m + self._v * self._odo_lag + sen.marker_x_m - self._v * dt
                self.marker_rem_m = sen.marker_x_m - self._v * dt
                if self.phase == _SEEK:
                    self.phase = _BRAKE
                    self._push(M_MARKER_SEEN, int(self.marker_rem_m * 1000), now)
        sen.select(det, self.current, self.prefer, self.side)

    def _extreme_color(self, side: int) -> int:
        """Colour of the leftmost (rightmost) line segment in the fork bands."""
        sen = self.sensor
        best = -1
        best_v = math.inf
        for b in range(1, sen.bands):
            if sen.run_n[b] < 2:
                continue
            for i in range(int(sen.run_n[b])):
                v = -side * sen.run_cx[b, i]
                if v < best_v:
                    best_v, best = v, int(sen.run_col[b, i])
            break
        return best

    # ---- per tick ----------------------------------------------------------------------------

    def tick(self, now: int, speed_m_s: float) -> None:
        """Odometry from the measured speed; braking to the marker; dwell; distance windows."""
        dt = (now - self._last_ns) * 1e-9 if self._last_ns >= 0 else 0.0
        self._last_ns = now
        self._v = speed_m_s
        d = speed_m_s * dt
        self.odo_m += d
        if self.fault or self.done:
            self.speed_cap_m_s = 0.0 if self.fault else NO_CAP
            return
        st = self.steps[self.index]
        self.speed_cap_m_s = NO_CAP
        if st.kind == FORK:
            if self.phase == _SEEK and self.odo_m - self.step_odo > st.within_m:
                self._fail(M_FAULT_FORK, now)
            elif self.phase == _PASS and self.odo_m >= self.pass_until:
                if self.prefer >= 0:
                    self.current = self.prefer
                self.prefer = -1
                self.side = SIDE_NEAREST
                self._next(now)
        elif st.kind == STATION:
            ph = self.phase
            if ph == _SEEK:
                if self.odo_m - self.step_odo > st.within_m:
                    self._fail(M_FAULT_MARKER, now)
            elif ph == _BRAKE:
                rem = self.marker_at_m - (self.odo_m + speed_m_s * self._odo_lag)
                self.marker_rem_m = rem
                if rem <= self._tol:
                    self.speed_cap_m_s = 0.0
                    self.phase = _HALT           # zero from here on, until at rest
                else:
                    eff = rem - speed_m_s * self._lag
                    cap = math.sqrt(2.0 * self._brake * eff) if eff > 0.0 else 0.0
                    self.speed_cap_m_s = cap if cap > self._creep else self._creep
            elif ph == _HALT:
                self.speed_cap_m_s = 0.0
                if abs(speed_m_s) < REST_M_S:
                    self.phase = _DWELL
                    self.hold = True
                    self._dwell_until = now + int(st.dwell_s * 1e9)
                    rem = self.marker_at_m - self.odo_m
                    if self.stations < len(self.stop_errors_m):
                        self.stop_errors_m[self.stations] = -rem      # its own estimate, + = past
                    self.stations += 1
                    self._push(M_STATION, self.stations, now)
            elif ph == _DWELL:
                self.speed_cap_m_s = 0.0
                if now >= self._dwell_until:
                    self.hold = False
                    self.phase = _CLEAR
                    self._marker_cold = self.odo_m + self._clear_m
                    self._push(M_DEPART, self.stations, now)
            elif ph == _CLEAR:
                self._next(now)
