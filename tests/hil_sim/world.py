"""The simulated world in virtual time: course, vehicle, camera (frame rate, capture latency, faults)
and the run's metrics. Both the direct loop (`direct.py`) and the full HIL run (`rig.py`) drive it
with 1 ms physics steps and take camera frames from it when they are due.
"""
from __future__ import annotations

import math
from collections import deque

import cv2
import numpy as np

from firmware.config import Config
from tests.hil_sim.course import Course
from tests.hil_sim.faults import Faults
from tests.hil_sim.metrics import REST_SPEED_M_S, SAMPLE_PERIOD_S, Recorder
from tests.hil_sim.render import Renderer
from tests.hil_sim.vehicle import PlantParams, Vehicle

STEP_US = 1000                  # physics step = the MCU's control tick
LATENCY_FRAMES = 1.5            # exposure -> frame available to the loop (USB/CSI capture + driver)
STALL_S = 2.0                   # stopped for this long after having moved = the run is over
START_TIMEOUT_S = 5.0           # never moved within this = the run is over


class World:
    """One run's world. `step()` advances 1 ms; `take_frame()` returns a frame whose time has come."""

    def __init__(self, course: Course, cfg: Config, faults: Faults, seed: int = 1, camera: bool = True,
                 plant: PlantParams = PlantParams(), latency_frames: float = LATENCY_FRAMES,
                 max_time_s: float | None = None) -> None:
        self.course, self.cfg, self.faults = course, cfg, faults
        # One OpenCV thread: the simulator shares the machine with the vehicle program and the MCU;
        # on 2 busy cores OpenCV's worker threads cost more than they give (measured: 9.9 vs 4.5 ms/frame).
        cv2.setNumThreads(1)
        self.t_us = 0
        self.vehicle = Vehicle(cfg.drive, course.start, plant, seed)
        from tests.hil_sim.delivery import Delivery    # branches + a mission: measure on its route
        self.delivery = Delivery(course, cfg)
        self.recorder = Recorder(self.delivery.route_course)
        self.camera = camera
        self.tape_on = course.tape_mask()
        self.frame_period_us = int(round(1e6 / cfg.camera.fps))
        self.latency_us = int(round(latency_frames * self.frame_period_us))
        self.next_exposure_us = 0
        self.pending: deque[tuple[int, int, int]] = deque()   # (deliver_us, capture_us, buffer index)
        self.frames_rendered = 0
        if camera:
            self.renderer = Renderer(course, cfg.camera, seed=seed)
            n = 2 + int(math.ceil(latency_frames))
            self.buffers = [np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8) for _ in range(n)]
            self._next_buf = 0
        speed = max(0.2, cfg.loop.speed_m_s)
        self.max_time_s = max_time_s or (3.0 * self.recorder.course.length_m / speed + 20.0)
        self._sample_every = int(round(SAMPLE_PERIOD_S * 1e6 / STEP_US))
        self._steps = 0
        self._rest_since_us: int | None = None
        self.armed_us = 0               # the HIL run moves this on while the vehicle computer boots
        # --wait-arm: a ground station drives; standing still (disarmed, HOLD) does not end the run,
        # and the time limit counts from the first arming
        self.interactive = False
        self.abort = False              # set from another thread (a test, a UI): the run ends now
        self.first_fault_s = faults.first_time_s()
        self.rest_after_fault_s: float | None = None

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    def step(self, out_a: int, out_b: int) -> None:
        """Advance 1 ms under the MCU outputs; expose a camera frame when one is due."""
        v = self.vehicle
        v.step(out_a, out_b, STEP_US * 1e-6)
        self.t_us += STEP_US
        self._steps += 1
        if self._steps % self._sample_every == 0:
            self.recorder.sample(self.t_s, v.x, v.y, v.heading, v.speed, v.path_m)
        at_rest = abs(v.speed) < REST_SPEED_M_S
        if at_rest and self._rest_since_us is None:
            self._rest_since_us = self.t_us
        elif not at_rest:
            self._rest_since_us = None
        if (self.first_fault_s is not None and self.rest_after_fault_s is None and at_rest
                and self.t_s >= self.first_fault_s and self.recorder.moving_since is not None):
            self.rest_after_fault_s = self.t_s - self.first_fault_s
        if self.camera and self.t_us >= self.next_exposure_us:
            self._expose()

    def _expose(self) -> None:
        t_cap = self.next_exposure_us
        self.next_exposure_us += self.frame_period_us
        t = t_cap * 1e-6
        if self.faults.frozen_at(t):
            return                       # a frozen camera delivers nothing new
        v = self.vehicle
        img = self.renderer.render(v.x, v.y, v.heading, exposure=self.faults.light_at(t),
                                   black=self.faults.black_at(t))
        if len(self.pending) >= len(self.buffers) - 1:
            self.pending.popleft()       # nobody took it: the capture queue drops the oldest frame
        idx = self._next_buf
        self._next_buf = (idx + 1) % len(self.buffers)
        np.copyto(self.buffers[idx], img)
        self.pending.append((t_cap + self.latency_us, t_cap, idx))
        self.frames_rendered += 1

    def take_frame(self) -> tuple[np.ndarray, int] | None:
        """The oldest frame whose delivery time has come, with its exposure time in ns; else None."""
        if self.pending and self.pending[0][0] <= self.t_us:
            _, t_cap, idx = self.pending.popleft()
            return self.buffers[idx], t_cap * 1000
        return None

    def next_frame_due_us(self) -> int | None:
        return self.pending[0][0] if self.pending else None

    def finished(self) -> str | None:
        """Why the run is over (completed, off_course, stopped, never_started, timeout), or None."""
        r = self.recorder
        if self.abort:
            return "aborted"
        if r.completed:
            return "completed"
        if r.off_course:
            return "off_course"
        if self.interactive:
            return "timeout" if (self.t_us - self.armed_us) * 1e-6 >= self.max_time_s else None
        if r.moving_since is not None and self._rest_since_us is not None \
                and (self.t_us - self._rest_since_us) * 1e-6 >= STALL_S:
            return "stopped"
        if r.moving_since is None and (self.t_us - self.armed_us) * 1e-6 >= START_TIMEOUT_S:
            return "never_started"
        if self.t_s >= self.max_time_s:
            return "timeout"
        return None

    def report(self, extra: dict | None = None) -> dict:
        r = self.recorder
        if not r.end_reason:
            r.end_reason = self.finished() or "aborted"
        v = self.vehicle
        base = {
            "sim_time_s": round(self.t_s, 3),
            "frames": self.frames_rendered,
            "slide_s": round(v.slide_s, 3),
            "max_lat_acc_m_s2": round(v.max_lat_acc, 3),
            "faults_spec": self.faults.spec,
            "rest_after_fault_s": (round(self.rest_after_fault_s, 4)
                                   if self.rest_after_fault_s is not None else None),
        }
        if self.delivery.active:
            base.update(self.delivery.outcome(r))
        if extra:
            base.update(extra)
        return r.report(base)
