"""What a run prints: the progress bar on stderr, the summary lines, and the compare table."""
from __future__ import annotations

import sys
import time

from firmware.protocol import fault_names
from tests.hil_sim.floor import floor_text


class Progress:
    """A one-line progress bar on stderr: distance along the course, virtual time, speed, error."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label, self.enabled = label, enabled and sys.stderr is not None
        self.t0 = time.monotonic()
        self.tty = self.enabled and sys.stderr.isatty()
        self._last_pct = -10

    def __call__(self, world) -> None:
        if not self.enabled:
            return
        r = world.recorder
        L = r.course.length_m   # the route measured on (a mission's branches included), not the main line
        s = r.s[-1] if r.s else 0.0
        pct = int(100 * s / L)
        if not self.tty and pct < self._last_pct + 10:
            return              # a log file gets a line every 10 %, a terminal a live bar
        self._last_pct = pct
        filled = min(30, max(0, int(30 * s / L)))
        cte = abs(r.cte[-1]) * 1000 if r.cte else 0.0
        line = (f"{self.label} [{'#' * filled}{'.' * (30 - filled)}] {s:6.1f}/{L:.1f} m  "
                f"t={world.t_s:6.1f} s  v={world.vehicle.speed:4.2f} m/s  cte={cte:5.1f} mm  "
                f"wall={time.monotonic() - self.t0:5.1f} s")
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def mcu_fault_text(now: int, seen: int | None = None) -> str:
    """'0x0004 COMMAND_TIMEOUT' (names from firmware.protocol), and the bits seen during the run."""
    text = f"0x{now:04x} {fault_names(now)}" if now else "0x0000"
    if seen and seen != now:
        text += f" (seen during the run: 0x{seen:04x} {fault_names(seen)})"
    return text


def summary(rep: dict) -> str:
    ok = "COMPLETED" if rep["completed"] else f"NOT COMPLETED ({rep['end_reason']})"
    lines = [
        f"{rep['course']} ({rep['course_length_m']:.1f} m), controller {rep['controller']} at "
        f"{rep['speed_m_s']:g} m/s, vehicle {rep['mode']}, MCU {rep['mcu']}: {ok}",
        f"  distance {rep['distance_m']:.2f} m in {rep['time_s']:.2f} s (mean {rep['mean_speed_m_s']:.2f} m/s, "
        f"top {rep['top_speed_m_s']:.2f} m/s)",
        *([floor_text(rep)] if "floor_s" in rep else []),
        f"  cross-track error: RMS {rep['rms_cte_m'] * 1000:.1f} mm, max {rep['max_cte_m'] * 1000:.1f} mm, "
        f"mean |e| {rep['mean_abs_cte_m'] * 1000:.1f} mm, off the tape {rep['off_line_pct']:.1f} % of the time",
        f"  line-lost events {rep['line_lost_events']}, path excess "
        + (f"{rep['path_excess_pct']:+.2f} %" if rep.get("path_excess_pct") is not None else "n/a")
        + f", MCU faults {mcu_fault_text(rep['mcu_faults'], rep.get('mcu_faults_seen'))}, "
        f"slide {rep['slide_s']:.2f} s",
    ]
    if rep.get("mission"):                   # docs/missions.md
        errs = ", ".join("n/a" if e is None else f"{e * 1000:+.1f}" for e in rep["stop_errors_m"])
        lines.append(f"  mission {rep['mission']!r}: route {' > '.join(['main'] + rep['mission_route'])}, "
                     f"driven {' > '.join(rep['path_taken'])}, stations {rep['stations_reached']}/"
                     f"{rep['stations_expected']} (stop error mm: {errs or 'none'})"
                     + (f", expected fault: {rep['mission_fault_expected']}" if rep["mission_fault_expected"] else ""))
    if rep.get("faults_spec"):
        rest = rep.get("rest_after_fault_s")
        lines.append(f"  faults {rep['faults_spec']!r}: at rest "
                     + (f"{rest:.3f} s after the first fault" if rest is not None else "never after the fault"))
    if rep.get("wall_s"):
        lines.append(f"  {rep['sim_time_s']:.1f} s of virtual time in {rep['wall_s']:.1f} s wall "
                     f"(x{rep['sim_time_s'] / max(rep['wall_s'], 1e-9):.2f})")
    return "\n".join(lines)


COMPARE_KEYS = ("completed", "distance_m", "off_line_pct", "time_s", "rms_cte_m", "max_cte_m",
                "mean_abs_cte_m", "line_lost_events", "path_excess_pct", "mean_speed_m_s", "top_speed_m_s",
                "end_reason", "mode", "mcu", "floor_s", "time_over_floor")


def compare_row(controller: str, rep: dict) -> dict:
    """A run's row in the compare table (and the sweep's): the controller and COMPARE_KEYS."""
    return {"controller": controller, **{k: rep.get(k) for k in COMPARE_KEYS}}


def compare_table(rows: list[dict], course: str, speed: float) -> str:
    """The paper's table (distance, error %, time) plus our error figures, one row per controller."""
    floor = rows[0].get("floor_s") if rows else None
    out = [f"# Controllers compared on `{course}` at {speed:g} m/s", "",
           "Error % = share of the run with the reference point off the tape (|cross-track error| > half "
           "the tape width); time / floor = time over the course's physical floor"
           + (f" ({floor:.2f} s)" if floor is not None else "") + "; see docs/hil.md.", "",
           "| controller | completed | distance (m) | error % | time (m:ss.s) | time / floor | RMS CTE (mm) "
           "| max CTE (mm) | line-lost events | mean speed (m/s) | vehicle |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m, s = divmod(r["time_s"], 60.0)
        ratio = r.get("time_over_floor")
        out.append(f"| {r['controller']} | {'yes' if r['completed'] else 'no (' + r['end_reason'] + ')'} | "
                   f"{r['distance_m']:.1f} | {r['off_line_pct']:.1f} | {int(m)}:{s:04.1f} | "
                   f"{'n/a' if ratio is None else format(ratio, '.3f')} | "
                   f"{r['rms_cte_m'] * 1000:.1f} | {r['max_cte_m'] * 1000:.1f} | {r['line_lost_events']} | "
                   f"{r['mean_speed_m_s']:.2f} | {r['mode']} |")
    return "\n".join(out) + "\n"


def compare_label(name: str, i: int, n: int) -> str:
    """The progress bar's label: which controller of how many is running."""
    return f"{name:8s} {i}/{n}"
