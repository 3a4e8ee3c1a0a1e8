"""Progress for the user: a bar (bytes, percentage, throughput) on a terminal, plain lines when
the output is a file or pipe (one per quarter, so a long transfer in a log shows it is alive, and a
summary), nothing but errors with --quiet."""
from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 30
REDRAW_S = 0.1


class Progress:
    def __init__(self, mode: str = "auto", out: TextIO = sys.stdout) -> None:
        if mode == "auto":
            mode = "bar" if out.isatty() else "lines"
        self.mode = mode  # "bar", "lines" or "quiet"
        self.out = out
        self._label = ""
        self._total = 0
        self._done = 0
        self._t0 = 0.0
        self._drawn = 0.0
        self._quarter = 0

    def info(self, text: str) -> None:
        if self.mode != "quiet":
            print(text, file=self.out, flush=True)

    def start(self, label: str, total: int) -> None:
        self._label, self._total, self._done = label, total, 0
        self._t0 = self._drawn = time.monotonic()
        self._quarter = 0
        if self.mode == "bar":
            self._draw()

    def update(self, done: int) -> None:
        self._done = done
        if self.mode == "bar" and time.monotonic() - self._drawn >= REDRAW_S:
            self._draw()
        elif self.mode == "lines" and self._total and done < self._total:
            quarter = 4 * done // self._total
            if quarter > self._quarter:
                self._quarter = quarter
                self.info("%s: %d%% (%d of %d bytes)" % (self._label, 100 * done // self._total,
                                                          done, self._total))

    def finish(self) -> float:
        """End the phase; returns its duration in seconds."""
        elapsed = time.monotonic() - self._t0
        if self.mode == "bar":
            self._draw()
            self.out.write("\n")
            self.out.flush()
        elif self.mode == "lines":
            self.info("%s: %d bytes in %.1f s (%.1f KiB/s)"
                      % (self._label, self._done, elapsed, self._rate(elapsed) / 1024))
        return elapsed

    def _rate(self, elapsed: float) -> float:
        return self._done / elapsed if elapsed > 0 else 0.0

    def _draw(self) -> None:
        now = time.monotonic()
        self._drawn = now
        frac = self._done / self._total if self._total else 1.0
        fill = int(frac * BAR_WIDTH)
        self.out.write("\r%-7s [%s%s] %3d%%  %7.1f/%.1f KiB  %6.1f KiB/s " % (
            self._label, "#" * fill, "-" * (BAR_WIDTH - fill), int(frac * 100),
            self._done / 1024, self._total / 1024, self._rate(now - self._t0) / 1024))
        self.out.flush()
