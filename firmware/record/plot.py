"""The one-page summary of a recording (`python -m firmware.replay LOG.mcap --plot F.png`), for
people who do not use Foxglove: speed set and measured, steering, detection, the state timeline,
loop jitter and link errors against time. Needs matplotlib (a test/PC dependency, not the vehicle's)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware import vehicle_state as VS
from firmware.record.files import RecordError


def _series(snaps: list[dict], key: str) -> np.ndarray:
    return np.array([np.nan if s.get(key) is None else float(s[key]) for s in snaps])


def write_plot(path: str | Path, rec) -> None:
    """Six panels sharing the time axis (seconds since the recording's first tick)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RecordError("--plot needs matplotlib (pip install matplotlib)") from None
    snaps = rec.snapshots
    if not snaps:
        raise RecordError(f"{rec.path}: no snapshots to plot")
    t = (_series(snaps, "t_ns") - snaps[0]["t_ns"]) / 1e9
    g = lambda k: _series(snaps, k)          # noqa: E731 (a local shorthand)
    fig, ax = plt.subplots(6, 1, figsize=(8.27, 11.69), sharex=True)   # A4 portrait
    ax[0].plot(t, g("speed_mm_s") / 1000, label="set")
    ax[0].plot(t, (g("wheel_left_mm_s") + g("wheel_right_mm_s")) / 2000, label="measured (wheels)")
    ax[0].set_ylabel("speed m/s")
    ax[1].plot(t, g("ctl_curvature_1pm"), label="controller curvature 1/m")
    ax[1].plot(t, g("curv_per_km") / 1000, label="sent to the MCU 1/m", alpha=0.7)
    ax[1].set_ylabel("steering")
    ax[2].plot(t, g("found"), drawstyle="steps-post", label="found")
    a2 = ax[2].twinx()
    a2.plot(t, g("area_px"), color="tab:orange", alpha=0.6)
    a2.set_ylabel("area px")
    ax[2].set_ylabel("line found")
    ax[3].plot(t, g("state"), drawstyle="steps-post")
    ax[3].set_yticks(range(len(VS.STATE_NAMES)), VS.STATE_NAMES, fontsize=7)
    ax[3].set_ylabel("state")
    ax[4].plot(t, g("jitter_ns") / 1000, label="tick jitter")
    ax[4].plot(t, g("tick_cpu_ns") / 1000, label="tick CPU", alpha=0.7)
    ax[4].set_ylabel("µs")
    for key in ("rx_errors", "mcu_crc_errors", "reconnects", "io_errors", "missed"):
        ax[5].plot(t, g(key), drawstyle="steps-post", label=key)
    ax[5].set_ylabel("counts")
    ax[5].set_xlabel("time s")
    for a in ax:
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{Path(rec.path).name}: {len(snaps)} ticks, {rec.n_frames} frames", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
