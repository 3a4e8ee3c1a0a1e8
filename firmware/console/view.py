"""The live view: the newest camera frame with the detection drawn on it, as JPEG, off the loop.

A thread of its own takes the newest frame from the loop's FrameTap at `[console] frame_hz`, draws
the tracked colour's mask (or the picture with the mask tinted), the ROI, the reference vector,
the centroid, the band centroids and the steering arrow from the newest snapshot, and encodes a
JPEG. Only the newest JPEG of each kind is kept: a slow client gets the newest one when it asks
again, never a queue (the known Donkeycar lag bug). It encodes only kinds that a client wants.
"""
from __future__ import annotations

import math
import os
import threading
import time

import cv2
import numpy as np

from firmware.snapshot import VehicleSnapshot
from firmware.vision.colors import hsv_ranges
from firmware.vision.roi import roi_for

PICTURE, MASK = 0, 1
NICE = 10       # the console's threads yield the CPU to the loop's (Linux: nice is per thread)
YELLOW, BLUE, RED, MAGENTA, ORANGE, GREEN, WHITE = ((0, 230, 255), (255, 120, 0), (0, 0, 255),
                                                   (255, 0, 255), (0, 140, 255), (0, 200, 0),
                                                   (255, 255, 255))


class LiveView:
    """Encoder thread; `latest(kind)` = (seq, capture_ns, jpeg bytes) or None; `want(kind, +1/-1)`."""

    def __init__(self, cfg_source, snapshots, frame_tap, height: int, width: int) -> None:
        self._cfg_source = cfg_source           # () -> the live Config (the tuner's)
        self._snapshots = snapshots
        self._tap = frame_tap
        self._frame = np.zeros((height, width, 3), np.uint8)
        self._snap = VehicleSnapshot(len(snapshots.back().bands))
        self._latest: list = [None, None]
        self._wanted = [0, 0]
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.on_frame = None                    # called (from this thread) after each new JPEG
        self.frames_encoded = 0
        self.cpu_ns = 0                         # this thread's CPU time so far

    def want(self, kind: int, delta: int) -> None:
        with self._lock:
            self._wanted[kind] = max(0, self._wanted[kind] + delta)
            if not self._wanted[kind]:
                self._latest[kind] = None       # not kept fresh from now on: never send it later

    def latest(self, kind: int):
        return self._latest[kind]

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="console-view", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def newest_frame(self, dst: np.ndarray) -> int:
        """Copy the newest tapped frame into dst; its capture ns, or 0 when there is none."""
        tap = self._tap
        for _ in range(3):
            i = tap.head - 1
            if i < 0:
                return 0
            if tap.read(i, dst):
                return tap.time_of(i)
        return 0

    def _run(self) -> None:
        lower_priority()
        last = -1
        seq = 0
        while not self._stop.is_set():
            cfg = self._cfg_source()
            period = 1.0 / cfg.console.frame_hz
            t0 = time.monotonic()
            wanted = tuple(self._wanted)
            i = self._tap.head - 1
            if any(wanted) and i > last and self._tap.read(i, self._frame):
                last = i
                seq += 1
                cap = self._tap.time_of(i)
                self._snapshots.read_into(self._snap)
                for kind in (PICTURE, MASK):
                    if wanted[kind]:
                        img = render(self._frame, self._snap, cfg, kind)
                        ok, buf = cv2.imencode(".jpg", img, (cv2.IMWRITE_JPEG_QUALITY,
                                                             cfg.console.jpeg_quality))
                        if ok:
                            self._latest[kind] = (seq, cap, buf.tobytes())
                self.frames_encoded += 1
                if self.on_frame is not None:
                    self.on_frame()
            self.cpu_ns = time.thread_time_ns()
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))


def lower_priority() -> None:
    """Make the calling thread nicer (NICE); allowed for any user, ignored where unsupported."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), NICE)
    except (OSError, AttributeError):
        pass


def track_mask(small: np.ndarray, cfg, profile: str | None = None) -> np.ndarray:
    """The colour profile's HSV mask of a (scaled) BGR frame, as the detector thresholds it."""
    v = cfg.vision
    k = v.blur_ksize
    blur = cv2.GaussianBlur(small, (k, k), v.blur_sigma) if k > 1 else small
    hsv = cv2.cvtColor(blur, cv2.COLOR_BGR2HSV)
    mask = None
    for lo, hi in hsv_ranges(v.colors[profile or v.track]):
        m = cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
        mask = m if mask is None else cv2.bitwise_or(mask, m)
    return mask


def render(frame: np.ndarray, s: VehicleSnapshot, cfg, kind: int) -> np.ndarray:
    """The frame scaled to `[console] view_width` with the detection drawn on it (allocates: the
    console's thread, never the tick's)."""
    h0, w0 = frame.shape[:2]
    w = min(cfg.console.view_width, w0)
    h = max(1, round(h0 * w / w0))
    k = w / w0
    small = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
    mask = track_mask(small, cfg)
    if kind == MASK:
        img = cv2.cvtColor(mask, cv2.COLOR_GRAY2BGR)
    else:
        img = small
        tint = np.zeros_like(img)
        tint[:] = GREEN
        blend = cv2.addWeighted(img, 0.6, tint, 0.4, 0.0)
        np.copyto(img, blend, where=(mask > 0)[:, :, None])
    x, y, rw, rh = roi_for(cfg, w0, h0)
    cv2.rectangle(img, (round(x * k), round(y * k)), (round((x + rw) * k) - 1, round((y + rh) * k) - 1),
                  YELLOW, 1)
    ox, oy = w // 2, h - 1
    cv2.arrowedLine(img, (ox, oy), (ox, oy - h // 3), BLUE, 2, tipLength=0.08)     # reference vector
    for bx, by in s.bands:
        if bx == bx and by == by:
            cv2.circle(img, (round(bx * k), round(by * k)), 3, MAGENTA, -1)
    if s.found and s.cx == s.cx:
        c = (round(s.cx * k), round(s.cy * k))
        cv2.line(img, (ox, oy), c, BLUE, 1)
        cv2.drawMarker(img, c, RED, cv2.MARKER_CROSS, 16, 2)
    st = s.ctl_steering_deg
    if st == st:
        a = math.radians(st)
        L = h / 4
        tip = (round(ox + L * math.sin(a)), round(oy - L * math.cos(a)))
        cv2.arrowedLine(img, (ox, oy), tip, ORANGE, 3, tipLength=0.25)          # steering arrow
    return img
