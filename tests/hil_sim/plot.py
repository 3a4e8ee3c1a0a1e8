"""The run plot: course, driven path coloured by cross-track error, and the error over distance."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.hil_sim.course import Course


def write_plot(path: str | Path, course: Course, series: dict[str, np.ndarray], report: dict) -> None:
    """Write a PNG of the run (matplotlib, headless)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, (ax, bx) = plt.subplots(2, 1, figsize=(11, 9), gridspec_kw={"height_ratios": [3, 1]})
    ax.plot(course.xy[:, 0], course.xy[:, 1], color="0.75", lw=4, label="course centreline", zorder=1)
    x, y, cte_mm = series["x"], series["y"], np.abs(series["cte"]) * 1000.0
    if len(x) > 1:
        seg = np.stack([np.column_stack([x[:-1], y[:-1]]), np.column_stack([x[1:], y[1:]])], axis=1)
        vmax = max(10.0, float(np.percentile(cte_mm, 99)))
        lc = LineCollection(seg, cmap="viridis", norm=plt.Normalize(0, vmax), lw=1.5, zorder=2)
        lc.set_array(cte_mm[:-1])
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="|cross-track error| (mm)")
    ax.plot(*course.xy[0], "go", label="start")
    ax.plot(*course.xy[-1], "rs", label="end")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    title = (f"{report.get('course')} / {report.get('controller', '?')} @ {report.get('speed_m_s', '?')} m/s — "
             f"{'completed' if report.get('completed') else 'NOT completed: ' + str(report.get('end_reason'))}, "
             f"RMS {report.get('rms_cte_m', 0) * 1000:.1f} mm, max {report.get('max_cte_m', 0) * 1000:.1f} mm, "
             f"{report.get('time_s', 0):.1f} s")
    ax.set_title(title, fontsize=10)
    bx.plot(series["s"], series["cte"] * 1000.0, lw=0.8)
    bx.axhline(0, color="0.5", lw=0.5)
    bx.set_xlabel("distance along the course (m)")
    bx.set_ylabel("cross-track error (mm, + = left)")
    bx.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
