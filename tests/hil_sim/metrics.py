"""Run metrics: cross-track error, progress, line-lost events and the report JSON (defined in docs/hil.md)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tests.hil_sim.course import Course, CourseTracker

SAMPLE_PERIOD_S = 0.01       # metrics are sampled at 100 Hz of virtual time
LOST_CTE_M = 0.10            # |cross-track error| above this = the line is lost (IR array span is +-4 cm)
LOST_REARM_M = 0.05          # ...and a new event needs it back below this first (hysteresis)
OFF_COURSE_M = 0.5           # the run is aborted when the vehicle is this far from the centreline
END_TOLERANCE_M = 0.01       # completed = the reference point within this of the course end
REST_SPEED_M_S = 0.01        # "at rest"


@dataclass
class Recorder:
    """Samples the vehicle against the course; `report()` turns the samples into the run's figures."""
    course: Course
    tracker: CourseTracker = field(init=False)
    t: list[float] = field(default_factory=list)
    s: list[float] = field(default_factory=list)
    cte: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    lost_events: int = 0
    lost: bool = False
    completed: bool = False
    end_reason: str = ""
    time_s: float = math.nan
    path_at_end: float = math.nan
    moving_since: float | None = None

    def __post_init__(self) -> None:
        self.tracker = CourseTracker(self.course)

    def sample(self, t_s: float, x: float, y: float, heading: float, speed: float, path_m: float) -> None:
        tr = self.tracker
        tr.update(x, y, heading)
        self.t.append(t_s)
        self.s.append(tr.s_m)
        self.cte.append(tr.cte_m)
        self.x.append(x)
        self.y.append(y)
        self.v.append(speed)
        a = abs(tr.cte_m)
        if not self.lost and a > LOST_CTE_M:
            self.lost = True
            self.lost_events += 1
        elif self.lost and a < LOST_REARM_M:
            self.lost = False
        if self.moving_since is None and abs(speed) > REST_SPEED_M_S:
            self.moving_since = t_s
        if not self.completed and tr.s_m >= self.course.length_m - END_TOLERANCE_M and a < LOST_CTE_M:
            self.completed = True
            self.end_reason = "completed"
            self.time_s = t_s
            self.path_at_end = path_m

    @property
    def off_course(self) -> bool:
        return bool(self.cte) and abs(self.cte[-1]) > OFF_COURSE_M

    def report(self, extra: dict | None = None) -> dict:
        """The report: the contract keys (docs/hil.md) plus speeds and context."""
        c = self.course
        cte = np.abs(np.asarray(self.cte)) if self.cte else np.zeros(1)
        s = np.asarray(self.s) if self.s else np.zeros(1)
        v = np.asarray(self.v) if self.v else np.zeros(1)
        # Error statistics over the part of the course covered (up to completion or the end of the run).
        n_end = len(self.t)
        if self.completed:
            n_end = int(np.searchsorted(np.asarray(self.t), self.time_s, side="right"))
        cte_run = cte[:max(1, n_end)]
        v_run = v[:max(1, n_end)]
        distance = float(s[:max(1, n_end)].max())
        t_end = self.time_s if self.completed else (self.t[-1] if self.t else 0.0)
        t0 = self.moving_since or 0.0
        driving = v_run[v_run > REST_SPEED_M_S]
        path = self.path_at_end
        rep = {
            "course": c.name,
            "course_length_m": round(c.length_m, 4),
            "completed": bool(self.completed),
            "end_reason": self.end_reason or "unknown",
            "distance_m": round(distance, 4),
            "time_s": round(float(t_end - t0), 4),
            "rms_cte_m": float(np.sqrt(np.mean(cte_run ** 2))),
            "max_cte_m": float(cte_run.max()),
            "mean_abs_cte_m": float(cte_run.mean()),
            "off_line_pct": float(100.0 * np.mean(cte_run > c.line_width_m / 2.0)),
            "line_lost_events": int(self.lost_events),
            "path_excess_pct": (float(100.0 * (path - c.length_m) / c.length_m)
                                if self.completed and math.isfinite(path) else None),
            "mean_speed_m_s": float(distance / (t_end - t0)) if t_end > t0 else 0.0,
            "top_speed_m_s": float(v_run.max()),
            "mean_driving_speed_m_s": float(driving.mean()) if driving.size else 0.0,
        }
        if extra:
            rep.update(extra)
        return rep

    def series(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in ("t", "s", "cte", "x", "y", "v")}
