"""Helpers shared by the test suites and the benches: waiting on a condition (with the link
predicates the suites wait on), measuring allocation.

Not a test module (pytest collects nothing here), so bench/ may import it as well as tests/.
"""
from __future__ import annotations

import time
import tracemalloc
from pathlib import Path
from typing import Callable, TypeVar

import cv2
import numpy as np

from firmware.vision import LineDetector

REPO = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def wait_until(predicate: Callable[[], T], timeout: float, what: str | Callable[[], str],
               step: float = 0.005) -> T:
    """Call predicate() until it returns something true and return that; fail after `timeout` s.

    `what` names the condition in the failure message (a callable is asked only on failure, so it
    may report the state at that moment). The predicate may do the polling itself (link.poll(),
    link.service(...)): it is called once more after the deadline, so a slow host gets a last look.
    """
    deadline = time.monotonic() + timeout
    while True:
        late = time.monotonic() >= deadline
        value = predicate()
        if value:
            return value
        if late:
            raise AssertionError("not within %g s: %s" % (timeout, what() if callable(what) else what))
        time.sleep(step)          # the poll interval, not a wait for anything in particular


def alloc_per_call(detector: LineDetector, frame: np.ndarray, calls: int = 50) -> int:
    """Largest tracemalloc peak growth over one detector.detect(frame) call, in bytes, after warm-up."""
    for _ in range(5):
        detector.detect(frame)
    tracemalloc.start()
    worst = 0
    try:
        for _ in range(calls):
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            detector.detect(frame)
            worst = max(worst, tracemalloc.get_traced_memory()[1] - base)
    finally:
        tracemalloc.stop()
    return worst


def polling(link, cond: Callable[[], T]) -> Callable[[], T]:
    """A predicate for wait_until on a link's state: poll the link (non-blocking), then ask cond()."""
    def predicate() -> T:
        link.poll()
        return cond()
    return predicate


def link_dropped(link) -> bool:
    """One step of waiting for a link to notice its MCU is gone: poll, send, True once disconnected."""
    link.poll()
    link.send_setpoint(0, 0)
    return not link.connected


def link_back(link, clock_ns: Callable[[], int] = time.monotonic_ns) -> bool:
    """One step of waiting for a link to come back: run its reconnect backoff, poll, True once it is
    connected again and has the MCU's HELLO."""
    link.service(clock_ns())
    link.poll()
    return link.connected and link.hello is not None


def write_config(path: Path, frames: Path | str, port: str, camera: dict | None = None,
                 loop: dict | None = None, link: dict | None = None,
                 record: dict | None = None) -> Path:
    """A vehicle config for a replay camera on `frames` and a link on `port` (tests and benches)."""
    sections = {
        "camera": {"backend": "replay", "replay_path": str(frames), "fps": 30, **(camera or {})},
        "link": {"port": port, "hello_timeout_s": 2.0, "link_timeout_ms": 1000, **(link or {})},
        "loop": {"controller": "paper", "auto_arm": True, "rate_hz": 100.0,
                 "status_period_s": 0.5, "line_lost_timeout_s": 0.3, **(loop or {})},
        "record": {"directory": str(path.parent / "recordings"), **(record or {})},  # on, as by default
    }
    lines = []
    for name, table in sections.items():
        lines.append(f"[{name}]")
        for k, v in table.items():
            if isinstance(v, bool):
                v = "true" if v else "false"
            elif isinstance(v, str):
                v = '"%s"' % v
            lines.append(f"{k} = {v}")
    path.write_text("\n".join(lines) + "\n")
    return path


class PacedCapture:
    """A video file through a real OpenCV capture, paced like a 100 fps camera driver (a file
    decodes at once): the stand-in for a V4L2 device in the v4l2 backend's tests. `raw`: OpenCV hands
    over each frame's own bytes (`CAP_PROP_FORMAT = -1`), as V4L2 does with CAP_PROP_CONVERT_RGB 0."""

    def __init__(self, path, raw: bool = False) -> None:
        self.cap = cv2.VideoCapture(str(path))
        if raw:
            assert self.cap.set(cv2.CAP_PROP_FORMAT, -1)

    def read(self, image=None):
        time.sleep(0.01)
        return self.cap.read(image)

    def get(self, prop):
        return self.cap.get(prop)

    def release(self):
        self.cap.release()
