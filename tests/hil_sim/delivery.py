"""The mission seen from the simulator: the route a mission should take on a course with branches,
the centreline the run is measured on, and the outcome (stations, stop positions, path taken).

The vehicle program runs the mission (`[mission] file`, firmware/mission.py); the simulator reads
the same file only to know the ground truth: which branches the steps select, where the markers of
the stations are, and, from the recorded poses, where the vehicle actually stopped and drove.
"""
from __future__ import annotations

import math

import numpy as np

from tests.hil_sim.branches import MAIN, Lines, route_course

REST_M_S = 0.01                 # at rest
MIN_REST_S = 0.3                # a stop lasts at least this long to count
LABEL_MIN_SAMPLES = 30          # a line counts on the path taken when nearest for this many samples (0.3 s)


class Delivery:
    """Ground truth of one run: `route`, `route_course`, expected stations; `outcome(recorder)`."""

    def __init__(self, course, cfg) -> None:
        self.course = course
        self.mission = None
        self.route: list[str] = []
        self.stations: list[tuple[str, float]] = []     # (line, at_m) of each expected station
        self.fault_expected = ""
        if cfg.mission.file:
            from firmware.mission import load_mission
            self.mission = load_mission(cfg.mission.file, cfg)
            if course.branches or course.markers:
                self._plan(cfg)
        self.route_course = route_course(course, self.route)

    @property
    def active(self) -> bool:
        return self.mission is not None

    def _plan(self, cfg) -> None:
        from firmware import mission as M
        lines = Lines(self.course)
        line, pos = MAIN, 0.0
        for st in self.mission.steps:
            if st.kind == M.FORK:
                forks = sorted((b for b in self.course.branches if b.parent == line and b.at_m > pos),
                               key=lambda b: b.at_m)
                pick = None
                for b in forks:
                    if b.at_m - pos > st.within_m:
                        break
                    if st.take == M.TAKE_COLOR:
                        if b.color == st.color:
                            pick = b
                        elif lines.lines[line]["color"] == st.color:
                            pick = "stay"
                    elif st.take in (M.TAKE_LEFT, M.TAKE_RIGHT):
                        want = "left" if st.take == M.TAKE_LEFT else "right"
                        pick = b if lines.side(b) == want else "stay"
                    else:
                        pick = "stay"
                    if pick is not None:
                        pos = b.at_m
                        break
                if pick is None:
                    self.fault_expected = "fork"
                    return
                if pick != "stay":
                    self.route.append(pick.name)
                    line, pos = pick.name, 0.0
            elif st.kind == M.STATION:
                ms = sorted((m for m in self.course.markers if m.on == line and m.at_m > pos),
                            key=lambda m: m.at_m)
                if not ms or ms[0].at_m - pos > st.within_m:
                    self.fault_expected = "marker"
                    return
                self.stations.append((line, ms[0].at_m))
                pos = ms[0].at_m

    def stops(self) -> list[tuple[float, float]]:
        """(distance along the route, dwell s) of every station the mission should stop at."""
        from firmware import mission as M
        if self.mission is None:
            return []
        lines = Lines(self.course)
        dwells = [st.dwell_s for st in self.mission.steps if st.kind == M.STATION]
        return [(lines.route_offset(self.route, line, at), dwell)
                for (line, at), dwell in zip(self.stations, dwells)]

    def outcome(self, rec) -> dict:
        """Stations reached, signed stop positions (+ = past the marker, along the path), path taken."""
        t = np.asarray(rec.t)
        s = np.asarray(rec.s)
        v = np.abs(np.asarray(rec.v))
        stops = []                              # (route s at rest, duration)
        i, n = 0, len(t)
        moved = False
        while i < n:
            if v[i] > REST_M_S:
                moved = True
            if moved and v[i] < REST_M_S:
                j = i
                while j < n and v[j] < REST_M_S:
                    j += 1
                if t[j - 1] - t[i] >= MIN_REST_S or j == n:
                    stops.append((float(s[(i + j) // 2]), float(t[j - 1] - t[i])))
                i = j
                continue
            i += 1
        lines = Lines(self.course)
        errors = []
        for line, at in self.stations:
            target = lines.route_offset(self.route, line, at)
            best = None
            for s_stop, _ in stops:
                e = s_stop - target
                if abs(e) < 0.5 and (best is None or abs(e) < abs(best)):
                    best = e
            errors.append(None if best is None else round(best, 4))
        reached = [e for e in errors if e is not None and abs(e) <= 0.05]
        return {
            "mission": self.mission.name,
            "mission_route": list(self.route),
            "mission_fault_expected": self.fault_expected or None,
            "stations_expected": len(self.stations),
            "stations_reached": len(reached),
            "stop_errors_m": errors,
            "stops_m": [round(x, 4) for x, _ in stops],
            "path_taken": self.path_taken(rec, lines),
        }

    def path_taken(self, rec, lines: Lines) -> list[str]:
        """The lines the vehicle drove on, in order (nearest line per sample; short runs dropped)."""
        xy = np.column_stack([rec.x, rec.y]) if rec.x else np.zeros((0, 2))
        names = list(lines.lines)
        if not len(xy):
            return []
        d = np.full((len(xy), len(names)), np.inf)
        for k, name in enumerate(names):
            pts = lines.lines[name]["xy"][::4]
            for a in range(0, len(xy), 512):
                blk = xy[a:a + 512]
                d[a:a + 512, k] = np.sqrt(((blk[:, None, :] - pts[None, :, :]) ** 2).sum(-1)).min(1)
        # where lines overlap (a branch's first centimetres) prefer the line already being driven
        label = []
        cur = 0
        for row in d:
            best = int(row.argmin())
            if row[cur] - row[best] > 0.01:
                cur = best
            label.append(cur)
        out: list[str] = []
        run_k, run_n = -1, 0
        for k in label + [-2]:
            if k == run_k:
                run_n += 1
                continue
            if run_k >= 0 and run_n >= LABEL_MIN_SAMPLES and (not out or out[-1] != names[run_k]):
                out.append(names[run_k])
            run_k, run_n = k, 1
        return out


def stop_error_summary(errors: list) -> dict:
    vals = [abs(e) for e in errors if e is not None]
    return {"mean_abs_m": (sum(vals) / len(vals)) if vals else math.nan, "max_abs_m": max(vals) if vals else math.nan}
