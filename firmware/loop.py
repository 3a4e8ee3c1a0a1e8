"""`python -m firmware [run] [--config F] [--overlay F]`: the vehicle's fixed-rate main loop.

Camera → vision → controller → state machine → SETPOINT to the MCU, as the control task of a task
table (firmware/scheduler.py) with the link drain, the event log and the status line as slower
tasks. After warm-up the control tick allocates nothing: the frame, the detector's buffers and the
link's frame buffers are preallocated, records use __slots__, events go into a ring of integer codes
that the log task formats, the cyclic GC is frozen and off (collected at the status task's safe
point if it must be). `--alloc-check WARMUP` proves it with tracemalloc. See docs/loop.md.

Test options: `--max-ticks N` ends the run after N ticks; `--alloc-check WARMUP` runs WARMUP ticks,
then traces allocations over the rest and prints one JSON line `{"alloc": {...}}` on stdout;
`--stats-json` prints the steady-state figures `{"stats": {...}}` at the end (bench/loop.py).
"""
from __future__ import annotations

import argparse
import fnmatch
import gc
import json
import linecache
import logging
import os
import signal
import sys
import time
import tracemalloc
from collections import deque

import numpy as np

from firmware import protocol as P
from firmware import vehicle_state as VS
from firmware.config import Config, ConfigError, load_config
from firmware.controllers import ControllerError, make_controller
from firmware.hal.camera import Camera, CameraError, camera_class
from firmware.hal.clock import open_clock
from firmware.hal.link import LinkError, open_link
from firmware.hal.sdnotify import Notifier
from firmware.hal.sim_shm import SimBridge, SimBridgeError
from firmware.realtime import apply_realtime
from firmware.scheduler import EventRing, Histogram, Scheduler, Task

log = logging.getLogger("ains")
_mono = time.monotonic_ns

# ---- the task table (built in _build_scheduler): rates and budgets ------------------------------
# The control task runs every tick with a budget of its share of the period; the others are small,
# run after it when due, and never faster than the control task.
LINK_HZ = 50.0          # telemetry drain + reconnect: the MCU sends telemetry at 50 Hz
LOG_HZ = 10.0           # events formatted at most 100 ms after they happened
CONTROL_BUDGET_FRACTION = 0.6
LINK_BUDGET_US = 1000
LOG_BUDGET_US = 2000
STATUS_BUDGET_US = 5000

# ---- event codes (the ring holds these; the log task formats them) -------------------------------
EV_STATE = 1            # arg: old | new << 4 | why << 8 | causes << 16
EV_CAMERA_LOST = 2      # arg: ms without a frame
EV_CAMERA_ERROR = 3     # the backend raised (text in _camera_error)
EV_CAMERA_REOPENED = 4  # arg: opens so far
EV_CAMERA_RETRY = 5     # arg: next delay ms
EV_LINK_LOST = 6
EV_LINK_UP = 7          # arg: reconnects
EV_HELLO = 8            # arg: protocol_version | board << 8 | drive_type << 16
EV_VERSION = 9          # arg: the MCU's protocol version
EV_CONFIGURED = 10
EV_BOOT_FAILED = 11     # text in _boot_error
EV_MCU_FAULT = 12       # arg: fault | faults << 16 | state << 32
EV_MCU_STATE = 13       # arg: old | new << 8
EV_ARM = 14
EV_DISARM = 15
EV_CLEAR = 16
EV_GC = 17              # arg: objects collected at a safe point
EV_LINK_STALE = 18      # arg: ms since telemetry
EV_BUTTON = 19          # arg: the vehicle state when the arm button was pressed
EV_MISSION = 20         # arg: step | what << 8 | value << 16 (firmware/mission.py pushes it)
EV_RETUNE = 21          # a ground station's tuning adopted; arg: MCU parameters sent
EV_PARAM_REFUSED = 22   # a PARAM_ACK that is not OK; arg: id | status << 8 (value in the ack)

_CAMERA_RETRY_MIN_NS = 100_000_000
_CAMERA_RETRY_MAX_NS = 2_000_000_000
_BOOT_RETRY_NS = 1_000_000_000
_GC_SAFE_POINT_COUNT = 5000     # gen-0 container balance that makes the status task collect


class FatalError(Exception):
    """A start-up problem the user must fix; one line, non-zero exit."""


class GpioButton:
    """An arm/disarm push button on a GPIO line, through the kernel's sysfs GPIO interface.

    `[loop] arm_gpio` is the sysfs GPIO number (Raspberry Pi OS with kernel 6.6+: 512 + the BCM
    number; `cat /sys/kernel/debug/gpio` shows the mapping). The line is exported and set to input
    at start; the link task polls its value at 50 Hz (one pread, no allocation that outlives it).
    A press (two polls in a row at the active level: debounced) arms when READY and disarms when
    armed. `AINS_GPIO_SYSFS` overrides /sys/class/gpio (tests use a scratch directory; the real pin
    cannot exist on a build machine). A libgpiod backend would replace this class only.
    """

    __slots__ = ("number", "active", "fd", "root", "_level_run", "presses")

    def __init__(self, number: int, active_low: bool) -> None:
        self.number = number
        self.active = b"0" if active_low else b"1"
        self.root = os.environ.get("AINS_GPIO_SYSFS", "/sys/class/gpio")
        self.fd = -1
        self._level_run = 0
        self.presses = 0

    def open(self) -> None:
        """Export the line and open its value file; FatalError naming the GPIO when impossible."""
        d = os.path.join(self.root, "gpio%d" % self.number)
        try:
            if not os.path.isdir(d):
                with open(os.path.join(self.root, "export"), "w") as fh:
                    fh.write(str(self.number))
                deadline = time.monotonic() + 1.0
                while not os.path.isdir(d) and time.monotonic() < deadline:
                    time.sleep(0.01)
            try:
                with open(os.path.join(d, "direction"), "w") as fh:
                    fh.write("in")
            except OSError:
                pass                         # already an input, or fixed by the board's overlay
            self.fd = os.open(os.path.join(d, "value"), os.O_RDONLY)
        except OSError as exc:
            raise FatalError(f"[loop] arm_gpio {self.number}: cannot use {d}: "
                             f"{exc.strerror}") from exc

    def pressed(self) -> bool:
        """Poll once; True on the poll that completes a debounced press."""
        if os.pread(self.fd, 1, 0) == self.active:
            self._level_run += 1
            if self._level_run == 2:
                self.presses += 1
                return True
        else:
            self._level_run = 0
        return False

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def _warm_up(detector, controller, blank: np.ndarray) -> None:
    """Run a new detector and controller on a blank frame, so their lazy buffers exist before
    the first tick uses them; the controller then forgets that history."""
    for _ in range(3):
        controller.update(detector.detect(blank), blank, 0)
    controller.reset()


class VehicleLoop:
    """Owns the devices, the detector, the controller, the state machine and the task table."""

    def __init__(self, cfg: Config, notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier()
        self.events = EventRing(256)
        self.sm = VS.VehicleStateMachine(cfg.loop, on_transition=self._on_transition)
        self.f2w = Histogram(2, 10000)          # frame grabbed → setpoint bytes written
        self.bridge: SimBridge | None = None
        self.button: GpioButton | None = None
        self.camera: Camera | None = None
        self.link = None
        self.detector = None
        self.controller = None
        self.mission = None                     # firmware.mission.MissionRunner when [mission] file
        self._mission_hold = False
        self.scheduler: Scheduler | None = None
        self.frame = np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8)
        self.frame_timeout_ns = cfg.camera.frame_timeout_ms * 1_000_000
        self._manual_timeout_ns = int(cfg.gcs.manual_timeout_s * 1e9)
        self.last_frame_ns = 0
        self.frames = 0
        self.found_frames = 0
        self.speed_mm_s = 0
        self.curv_per_km = 0
        self._held_curv = 0.0
        self._cam_ok = False
        self._cam_retry_ns = 0
        self._cam_delay_ns = _CAMERA_RETRY_MIN_NS
        self._camera_error = ""
        self._link_ok = False
        self._link_connected = False
        self._booted = False
        self._version_ok = True
        self._mcu_version = 0
        self._boot_retry_ns = 0
        self._boot_error = ""
        self._ready_sent = False
        self._mcu_state = -1
        self._fault_events = 0
        self._status_t = 0
        self._status_ticks = 0
        self._status_frames = 0
        self._status_found = 0
        self.realtime_applied: list[str] = []
        self.gc_collections = 0
        self.gc_safe_points = 0
        self.warm = False                       # steady state reached: stats reset, GC frozen
        self.settled_ns = 0
        self.settled_ticks = 0
        self._reset_pending = False
        # MANUAL mode: the ground station's stick (speed, steer in −1..1, monotonic ns received),
        # one tuple stored by the GCS thread, read whole by the tick
        self.manual = (0.0, 0.0, 0)
        self._retune = deque(maxlen=1)          # (cfg, detector, controller) from retune(): the
        #                                         newest wins; append/popleft are atomic
        self.retunes = 0
        self.retune_sent = 0                    # [drive] values sent to the MCU by retunes
        self._param_acks = 0

    # ---- start-up (allocates freely) ---------------------------------------------------------

    def start(self) -> None:
        """Open everything; FatalError / CameraError / LinkError with one line on failure."""
        cfg = self.cfg
        lp = cfg.loop
        if lp.clock == "sim" and cfg.camera.backend != "sim":
            raise FatalError(f"[loop] clock = \"sim\" needs [camera] backend = \"sim\" "
                             f"(got {cfg.camera.backend!r})")
        self.realtime_applied = apply_realtime(cfg.realtime, log)
        if lp.arm_gpio >= 0:
            self.button = GpioButton(lp.arm_gpio, lp.arm_gpio_active_low)
            self.button.open()
        from firmware.vision import LineDetector       # imported here: its import is the slow one
        self.detector = LineDetector(cfg)
        self.controller = make_controller(cfg)
        if cfg.mission.file:
            from firmware.mission import MissionError, MissionRunner, load_mission
            try:
                self.mission = MissionRunner(cfg, load_mission(cfg.mission.file, cfg), self.events)
            except MissionError as exc:
                raise FatalError(f"[mission] file: {exc}") from exc
        if lp.clock == "sim":
            try:
                self.bridge = SimBridge.attach(cfg.camera.device, cfg.camera.open_timeout_s)
            except SimBridgeError as exc:
                raise FatalError(str(exc)) from exc
        self.clock = open_clock(lp.clock, self.bridge, lp.spin_us)
        now_ns = self.clock.now_ns
        kwargs = {"bridge": self.bridge} if self.bridge is not None else {}
        self.camera = camera_class(cfg.camera.backend)(cfg.camera, now_ns, **kwargs)
        self.camera.open()
        self._cam_ok = True
        self.link = open_link(cfg.link, now_ns)
        self.link.on_wait = self.notifier.watchdog   # the boot's HELLO and PARAM_SET waits
        self._link_connected = True
        _warm_up(self.detector, self.controller, self.frame)   # the frame buffer is still blank
        self._build_scheduler()
        self._set_bridge_state()
        self.last_frame_ns = self.clock.now_ns()    # frame_timeout_ms counts from here
        log.info("loop: started: camera %s %s %dx%d, link %s %s, controller %s, %s pacing at %g Hz, "
                 "clock %s", cfg.camera.backend, self.camera.device, cfg.camera.width,
                 cfg.camera.height, cfg.link.kind, self.link.port, lp.controller,
                 self.scheduler.pacing, cfg.control_rate_hz, lp.clock)

    def _build_scheduler(self) -> None:
        cfg = self.cfg
        rate = cfg.control_rate_hz
        control = Task("control", self._control, rate,
                       int(1e6 / rate * CONTROL_BUDGET_FRACTION))
        tasks = [Task("link", self._link_task, min(LINK_HZ, rate), LINK_BUDGET_US),
                 Task("log", self._log_task, min(LOG_HZ, rate), LOG_BUDGET_US),
                 Task("status", self._status_task, 1.0 / cfg.loop.status_period_s,
                      STATUS_BUDGET_US)]
        pacing = "sim" if cfg.loop.clock == "sim" else cfg.loop.pacing
        self.scheduler = Scheduler(
            self.clock, control, tasks, pacing,
            wait_frame=self.camera.wait_frame,
            wait_tick=self.bridge.wait_tick if self.bridge is not None else None,
            on_tick_end=self._tick_end if self.bridge is not None else None,
            idle_timeout_ns=self.frame_timeout_ns // 2)

    def _settle(self) -> None:
        """Steady state begins: freeze what start-up made, GC off; the statistics are reset at
        the start of the next tick, so this collection's time is not charged to the steady state."""
        gc.collect()
        gc.freeze()
        gc.disable()
        if self._on_gc not in gc.callbacks:
            gc.callbacks.append(self._on_gc)
        self.warm = True
        self._reset_pending = True

    def _reset_stats(self) -> None:
        self._reset_pending = False
        self.scheduler.reset_stats()
        self.f2w.reset()
        self.settled_ns = _mono()
        self.settled_ticks = self.scheduler.ticks

    def stats(self) -> dict:
        """Steady-state figures since the first READY (bench and tests; allocates)."""
        s = self.scheduler
        dt = (_mono() - self.settled_ns) / 1e9 if self.warm else 0.0
        ticks = s.ticks - self.settled_ticks

        def us(h: Histogram, q: float) -> float:
            return h.percentile_ns(q) / 1000.0

        return {"state": VS.STATE_NAMES[self.sm.state], "pacing": s.pacing, "ticks": ticks,
                "seconds": dt, "loop_hz": ticks / dt if dt > 0 else 0.0,
                "jitter_p50_us": us(s.jitter, 50), "jitter_p99_us": us(s.jitter, 99),
                "jitter_max_us": s.jitter.max_ns / 1000.0,
                "tick_cpu_p50_us": us(s.tick_cpu, 50), "tick_wall_p99_us": us(s.tick_wall, 99),
                "frame_to_wire_p50_us": us(self.f2w, 50), "frame_to_wire_p99_us": us(self.f2w, 99),
                "frame_to_wire_max_us": self.f2w.max_ns / 1000.0, "missed": s.missed,
                "overruns": {t.name: t.overruns for t in (s.control,) + s.tasks},
                "frames": self.frames, "found_frames": self.found_frames,
                "gc_collections": self.gc_collections, "realtime": self.realtime_applied}

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self.gc_collections += 1

    # ---- requests from other threads (a MAVLink module, a button) -----------------------------

    def request_arm(self) -> None:
        self.sm.request_arm()

    def request_disarm(self) -> None:
        self.sm.request_disarm()

    def request_mode(self, mode: str) -> None:
        self.sm.request_mode(mode)

    def request_clear(self) -> None:
        self.sm.request_clear()

    def set_manual(self, speed: float, steer: float, t_ns: int) -> None:
        """The ground station's stick, used in MANUAL mode (any thread; one attribute store)."""
        self.manual = (speed, steer, t_ns)

    def retune(self, cfg: Config) -> None:
        """Adopt a validated new configuration between ticks (a ground station's PARAM_SET).

        Called from another thread: the new detector and controller are built and warmed up here,
        off the tick, and handed over through a one-slot deque; the link task swaps them in, sends
        the MCU the [drive] values that changed and retunes the state machine's line-lost
        behaviour. The controller keeps its last outputs, so the vehicle does not lurch.
        """
        from firmware.vision import LineDetector
        det = LineDetector(cfg)
        ctl = make_controller(cfg)
        _warm_up(det, ctl, np.zeros_like(self.frame))
        self._retune.append((cfg, det, ctl))

    def request_stop(self) -> None:
        """End the run (signal handlers call this): zero speed and DISARM follow in shutdown()."""
        if self.scheduler is not None:
            self.scheduler.stop = True

    # ---- the control tick: allocation-free ------------------------------------------------------

    def _control(self, now: int) -> None:
        if self._reset_pending:
            self._reset_stats()
        new = False
        found = False
        t0 = 0
        if self._cam_ok:
            t0 = _mono()
            try:
                ts = self.camera.grab_into(self.frame)
            except CameraError as exc:
                self._camera_failed(now, exc)
                ts = 0
            if ts:
                det = self.detector.detect(self.frame)
                m = self.mission
                if m is not None and self.sm.mode != VS.MODE_MANUAL:   # paused while hand-driven
                    m.on_frame(det, self.frame, ts, now)     # forks, markers: which line to follow
                self.controller.update(det, self.frame, ts)
                self.last_frame_ns = now
                new = True
                found = det.found
                self.frames += 1
                if found:
                    self.found_frames += 1
            elif now - self.last_frame_ns > self.frame_timeout_ns and self._cam_ok:
                self.events.push(EV_CAMERA_LOST, (now - self.last_frame_ns) // 1_000_000, now)
                self._camera_down(now)
        elif now >= self._cam_retry_ns:
            self._camera_reopen(now)

        sm = self.sm
        tel = self.link.telemetry
        m = self.mission
        if m is not None and sm.mode != VS.MODE_MANUAL:    # a hand-driven vehicle pauses it
            m.tick(now, (tel.wheel_left_mm_s + tel.wheel_right_mm_s) * 0.0005)
            if m.hold != self._mission_hold:     # a station's dwell or a mission fault: hold
                self._mission_hold = m.hold
                sm.hold_why = VS.WHY_MISSION_FAULT if m.fault else VS.WHY_STATION
                sm.request_mode("hold" if m.hold else "follow")
        act = sm.step(now, new, found, self._cam_ok, self._link_ok, self._booted, self._version_ok,
                      tel.state, tel.faults)
        ctl = self.controller
        if sm.state == VS.MANUAL:
            speed, steer, t_ns = self.manual
            if _mono() - t_ns > self._manual_timeout_ns:
                speed = steer = 0.0             # the stick went quiet: stop (the GCS link says so too)
            g = self.cfg.gcs                     # stick right = a right turn = negative κ
            self.speed_mm_s, self.curv_per_km = P.setpoint_units(speed * g.manual_speed_m_s,
                                                                 -steer * g.manual_curvature_1pm)
        elif sm.speed_factor > 0.0:
            if not sm.hold_curvature:
                self._held_curv = ctl.curvature_1pm
            v = ctl.speed_m_s * sm.speed_factor
            if m is not None and m.speed_cap_m_s < v:
                v = m.speed_cap_m_s              # braking to a marker, or stopped by the mission
            self.speed_mm_s, self.curv_per_km = P.setpoint_units(v, self._held_curv)
        else:
            self.speed_mm_s = 0
            self.curv_per_km = 0
        link = self.link
        if link.connected:
            link.send_setpoint(self.speed_mm_s, self.curv_per_km)
            if new:
                self.f2w.add(_mono() - t0)
            if act:
                self._act(act, now)
        self.notifier.watchdog()

    def _act(self, act: int, now: int) -> None:
        link = self.link
        if act & VS.ACT_DISARM:
            link.disarm()
            self.events.push(EV_DISARM, 0, now)
        if act & VS.ACT_CLEAR:
            link.clear_faults()
            self.events.push(EV_CLEAR, 0, now)
        if act & VS.ACT_ARM:
            self.controller.reset()
            link.arm()
            self.events.push(EV_ARM, 0, now)

    def _on_transition(self, old: int, new: int, why: int, causes: int, now: int) -> None:
        self.events.push(EV_STATE, old | new << 4 | why << 8 | causes << 16, now)
        if new == VS.READY and not self.warm:
            self._settle()
        if self.bridge is not None:
            self.bridge.set_loop_state(new)

    def _tick_end(self, seq: int) -> None:
        """Lockstep: the setpoint of this tick is written; let the simulator step the MCU."""
        self.bridge.post_tick_done(seq, self.link.counters.tx_bytes)

    # ---- camera faults (not the steady state: may allocate) ----------------------------------

    def _camera_failed(self, now: int, exc: CameraError) -> None:
        self._camera_error = str(exc)
        self.events.push(EV_CAMERA_ERROR, 0, now)
        self._camera_down(now)

    def _camera_down(self, now: int) -> None:
        self._cam_ok = False
        self.camera.close()
        self._cam_delay_ns = _CAMERA_RETRY_MIN_NS
        self._cam_retry_ns = now + self._cam_delay_ns

    def _camera_reopen(self, now: int) -> None:
        try:
            self.camera.open()
        except CameraError as exc:
            self._camera_error = str(exc)
            self._cam_delay_ns = min(self._cam_delay_ns * 2, _CAMERA_RETRY_MAX_NS)
            self._cam_retry_ns = now + self._cam_delay_ns
            self.events.push(EV_CAMERA_RETRY, self._cam_delay_ns // 1_000_000, now)
            return
        self._cam_ok = True
        self.last_frame_ns = self.clock.now_ns()
        self.events.push(EV_CAMERA_REOPENED, self.camera.opens, now)

    # ---- the link task: drain telemetry, reconnect, boot ---------------------------------------

    def _link_task(self, now: int) -> None:
        link = self.link
        if self._retune:
            self._adopt(now)
        if not link.connected:
            link.service(now)
            if link.connected:
                self.events.push(EV_LINK_UP, link.counters.reconnects, now)
        link.poll()
        connected = link.connected
        if self._link_connected and not connected:
            self.events.push(EV_LINK_LOST, 0, now)
        if not connected:
            self._booted = False                 # whoever answers next must be booted again
            self._version_ok = True
        self._link_connected = connected
        ok = connected and not link.link_lost(now)
        if self._link_ok and connected and not ok:
            self.events.push(EV_LINK_STALE, (now - link.telemetry_ns) // 1_000_000, now)
        self._link_ok = ok
        if connected and not self._booted and self._version_ok and self.sm.state == VS.BOOT \
                and now >= self._boot_retry_ns:
            self._boot(now)
        state = link.telemetry.state
        if state != self._mcu_state and link.telemetry_count:
            self.events.push(EV_MCU_STATE, (self._mcu_state & 0xFF) | state << 8, now)
            self._mcu_state = state
        if self.button is not None and self.button.pressed():
            self.events.push(EV_BUTTON, self.sm.state, now)
            if self.sm.state in VS.ARMED_STATES or self.sm.state == VS.ARMING:
                self.sm.request_disarm()
            else:
                self.sm.request_arm()
        if link.param_acks != self._param_acks:     # the boot's own exchanges check theirs
            self._param_acks = link.param_acks
            ack = link.param_ack                    # (the newest, when several came in one poll)
            if ack.status != P.ACK_OK and self._booted:
                self.events.push(EV_PARAM_REFUSED, ack.id | ack.status << 8, now)
        if link.fault_events != self._fault_events:
            self._fault_events = link.fault_events
            f = link.last_fault
            self.events.push(EV_MCU_FAULT, f.fault | f.faults << 16 | f.state << 32, now)

    def _adopt(self, now: int) -> None:
        """Swap in what retune() built (the loop's thread, between control ticks)."""
        cfg, det, ctl = self._retune.popleft()
        old = self.controller
        ctl.speed_m_s, ctl.curvature_1pm = old.speed_m_s, old.curvature_1pm
        sent = 0
        if self.link.connected:              # else the boot after the reconnect sends all of [drive]
            before = dict(P.params_from_drive(self.cfg.drive))
            for pid, value in P.params_from_drive(cfg.drive):
                if before[pid] != value:
                    self.link.param_set(pid, value)   # its PARAM_ACK is checked in _link_task
                    sent += 1
        self.detector, self.controller, self.cfg = det, ctl, cfg
        self._manual_timeout_ns = int(cfg.gcs.manual_timeout_s * 1e9)
        self.sm.configure(cfg.loop)
        self.retunes += 1
        self.retune_sent += sent
        self.events.push(EV_RETUNE, sent, now)

    def _boot(self, now: int) -> None:
        """HELLO, version check, PARAM_SET of [drive]: blocking, only in BOOT (vehicle disarmed)."""
        link = self.link
        cfg = self.cfg
        self._set_blocked(True)
        try:
            hello = link.wait_hello(cfg.link.hello_timeout_s)
            self.events.push(EV_HELLO, hello.protocol_version | hello.board << 8
                             | hello.drive_type << 16, now)
            link.configure(cfg.drive, cfg.link.hello_timeout_s)
        except LinkError as exc:
            hello = link.hello
            if hello is not None and hello.protocol_version != P.PROTOCOL_VERSION:
                self._version_ok = False
                self._mcu_version = hello.protocol_version
                self.events.push(EV_VERSION, hello.protocol_version, now)
            else:
                self._boot_error = str(exc)
                self.events.push(EV_BOOT_FAILED, 0, now)
                self._boot_retry_ns = now + _BOOT_RETRY_NS
            return
        finally:
            self._set_blocked(False)
            self.last_frame_ns = self.clock.now_ns()   # the wait was ours, not the camera's
        self._booted = True
        self._link_ok = not link.link_lost(self.clock.now_ns())
        self.events.push(EV_CONFIGURED, 0, now)
        if not self._ready_sent:
            self._ready_sent = True
            self.notifier.ready()

    def _set_blocked(self, blocked: bool) -> None:
        if self.bridge is not None:
            self.bridge.set_blocked(blocked, self.link.counters.tx_bytes)

    def _set_bridge_state(self) -> None:
        if self.bridge is not None:
            self.bridge.set_loop_state(self.sm.state)

    # ---- the log and status tasks (format; outside the control tick) ---------------------------

    def _log_task(self, now: int) -> None:
        ev = self.events
        if not ev.pending():
            return
        if ev.dropped:
            log.warning("loop: %d events dropped (ring full)", ev.dropped)
            ev.dropped = 0
        while ev.pending():
            code, arg, t = ev.pop()
            self._log_event(code, arg, t)

    def _log_event(self, code: int, arg: int, t: int) -> None:
        if code == EV_STATE:
            old, new, why, causes = arg & 0xF, arg >> 4 & 0xF, arg >> 8 & 0xFF, arg >> 16
            text = "state %s -> %s (%s)" % (VS.STATE_NAMES[old], VS.STATE_NAMES[new],
                                           VS.WHY_NAMES[why])
            if new == VS.FAULT:
                text += ": " + ", ".join(n for b, n in VS.CAUSE_NAMES.items() if causes & b)
                if causes & VS.CAUSE_VERSION:
                    text += " (the MCU speaks protocol version %d, this program speaks %d: " \
                            "refusing to arm)" % (self._mcu_version, P.PROTOCOL_VERSION)
                log.warning(text)
            else:
                log.info(text)
        elif code == EV_CAMERA_LOST:
            log.error("camera: %s %s: no frame for %d ms (frame_timeout_ms %d): zero speed",
                      self.cfg.camera.backend, self.camera.device, arg,
                      self.cfg.camera.frame_timeout_ms)
        elif code == EV_CAMERA_ERROR:
            log.error("camera: %s", self._camera_error)
        elif code == EV_CAMERA_REOPENED:
            log.info("camera: %s %s reopened", self.cfg.camera.backend, self.camera.device)
        elif code == EV_CAMERA_RETRY:
            log.warning("camera: reopen failed (%s); next try in %d ms", self._camera_error, arg)
        elif code == EV_LINK_LOST:
            log.error("link: lost (%s); reconnecting with backoff, the MCU watchdog stops the "
                      "motors meanwhile", self.link.last_error or self.link.port)
        elif code == EV_LINK_UP:
            log.info("link: %s reconnected (%d reconnects)", self.link.port, arg)
        elif code == EV_LINK_STALE:
            log.error("link: %s: no telemetry for %d ms (link_timeout_ms %d)", self.link.port,
                      arg, self.cfg.link.link_timeout_ms)
        elif code == EV_HELLO:
            h = self.link.hello
            log.info("link: HELLO from the MCU: protocol %d, board %s, drive %s%s", arg & 0xFF,
                     P.BOARD_NAMES.get(arg >> 8 & 0xFF, arg >> 8 & 0xFF),
                     "ackermann" if arg >> 16 & 0xFF else "differential",
                     "" if h is None else ", firmware %d.%d.%d build %08x" % (
                         h.fw_major, h.fw_minor, h.fw_patch, h.build_id))
        elif code == EV_VERSION:
            log.error("link: %s: the MCU speaks protocol version %d, this program speaks %d: "
                      "refusing to arm (flash matching firmware)", self.link.port, arg,
                      P.PROTOCOL_VERSION)
        elif code == EV_CONFIGURED:
            log.info("link: [drive] sent to the MCU (%s)", self.cfg.drive.type)
        elif code == EV_BOOT_FAILED:
            log.warning("link: boot: %s; retrying", self._boot_error)
        elif code == EV_MCU_FAULT:
            fault, faults, state = arg & 0xFFFF, arg >> 16 & 0xFFFF, arg >> 32 & 0xFF
            log.error("mcu: fault %s raised (latched: %s), MCU state %s",
                      P.FAULT_NAMES.get(fault, hex(fault)), _fault_names(faults),
                      P.STATE_NAMES.get(state, state))
        elif code == EV_MCU_STATE:
            old, new = arg & 0xFF, arg >> 8 & 0xFF
            log.info("mcu: state %s -> %s", P.STATE_NAMES.get(old, "?") if old != 0xFF else "?",
                     P.STATE_NAMES.get(new, new))
        elif code == EV_ARM:
            log.info("mcu: ARM sent")
        elif code == EV_DISARM:
            log.info("mcu: DISARM sent")
        elif code == EV_CLEAR:
            log.info("mcu: CLEAR_FAULTS sent")
        elif code == EV_BUTTON:
            log.info("button: GPIO %d pressed in %s: %s", self.cfg.loop.arm_gpio,
                     VS.STATE_NAMES[arg], "disarm" if arg in VS.ARMED_STATES or arg == VS.ARMING
                     else "arm")
        elif code == EV_MISSION:
            self._log_mission(arg)
        elif code == EV_RETUNE:
            log.info("loop: new tuning adopted (%d [drive] values sent to the MCU)", arg)
        elif code == EV_PARAM_REFUSED:
            ack = self.link.param_ack
            log.error("mcu: refused %s: %s (value stays %g)", P.param_name(arg & 0xFF),
                      P.ACK_NAMES.get(arg >> 8, arg >> 8), ack.value)
        elif code == EV_GC:
            log.info("loop: garbage collected at a safe point (%d objects)", arg)

    def _log_mission(self, arg: int) -> None:
        from firmware import mission as M
        idx, what, value = arg & 0xFF, arg >> 8 & 0xFF, arg >> 16 & 0xFFFF
        r = self.mission
        step = r.steps[idx].describe() if idx < r.n_steps else "end"
        if what == M.M_STEP:
            log.info("mission: step %d/%d: %s", idx + 1, r.n_steps, step)
        elif what == M.M_FORK_TAKEN:
            log.info("mission: step %d/%d: fork seen, taking the %s line", idx + 1, r.n_steps,
                     r.sensor.names[value & 0xFF])
        elif what == M.M_MARKER_SEEN:
            log.info("mission: step %d/%d: marker seen %d mm ahead: braking", idx + 1, r.n_steps, value)
        elif what == M.M_STATION:
            log.info("mission: station %d/%d reached (step %d)", value, r.mission.stations, idx + 1)
        elif what == M.M_DEPART:
            log.info("mission: leaving station %d", value)
        elif what == M.M_FINISHED:
            log.info("mission: finished: %d/%d stations", value, r.mission.stations)
        else:
            log.error("mission: step %d/%d (%s): %s after %.2f m: zero speed, holding", idx + 1,
                      r.n_steps, step, M.WHAT_NAMES[what], value / 100.0)

    def status_text(self, now: int) -> str:
        s = self.scheduler
        dt = (now - self._status_t) / 1e9 if self._status_t else 0.0
        rate = (s.ticks - self._status_ticks) / dt if dt > 0 else 0.0
        frames = self.frames - self._status_frames
        found = self.found_frames - self._status_found
        c = self.link.counters
        tel = self.link.telemetry
        over = ",".join("%s:%d" % (t.name, t.overruns) for t in (s.control,) + s.tasks)
        return ("state=%s rate=%.1fHz jitter_p50=%dus p99=%dus max=%dus tick_cpu_p50=%dus "
                "line=%.0f%% frames=%d missed=%d overruns=%s mcu=%s faults=%s out=%d/%d "
                "link tx=%d rx=%d err=%d reconnects=%d io_errors=%d"
                % (VS.STATE_NAMES[self.sm.state], rate, s.jitter.percentile_ns(50) // 1000,
                   s.jitter.percentile_ns(99) // 1000, s.jitter.max_ns // 1000,
                   s.tick_cpu.percentile_ns(50) // 1000, 100.0 * found / frames if frames else 0.0,
                   frames, s.missed, over, P.STATE_NAMES.get(tel.state, tel.state),
                   _fault_names(tel.faults), tel.out_a, tel.out_b, c.tx_frames, c.rx_frames,
                   c.rx_errors, c.reconnects, c.io_errors)
                + ("" if self.mission is None else " " + self.mission.status()))

    def _status_task(self, now: int) -> None:
        if self._status_t:
            text = self.status_text(now)
            log.info("status: %s", text)
            self.notifier.status(text)
        self._status_t = now
        self._status_ticks = self.scheduler.ticks
        self._status_frames = self.frames
        self._status_found = self.found_frames
        if self.warm and gc.get_count()[0] > _GC_SAFE_POINT_COUNT:
            n = gc.collect(0)                   # a safe point: between ticks, off the hot path
            self.gc_safe_points += 1
            self.events.push(EV_GC, n, now)

    # ---- run and shutdown ----------------------------------------------------------------------

    def run(self, max_ticks: int = 0) -> int:
        return self.scheduler.run(max_ticks)

    def shutdown(self, reason: str = "stop") -> None:
        """Zero speed and DISARM, wait briefly for the MCU to confirm, release everything."""
        link = self.link
        if link is not None and link.connected:
            self._set_blocked(True)
            for _ in range(3):
                link.send_setpoint(0, 0)
            link.disarm()
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                link.poll()
                t = link.telemetry
                if link.telemetry_ns and t.state != P.STATE_ARMED and t.state != P.STATE_STOPPING:
                    break
                time.sleep(0.005)
            self._set_blocked(False)
            log.info("loop: %s: zero speed and DISARM sent (MCU %s)", reason,
                     P.STATE_NAMES.get(link.telemetry.state, link.telemetry.state))
        if self.scheduler is not None:
            self._log_task(0)
            log.info("loop: stopped after %d ticks: %s", self.scheduler.ticks,
                     self.status_text(self.clock.now_ns()))
        self.notifier.stopping()
        if link is not None:
            link.close()
        if self.camera is not None:
            self.camera.close()
        if self.button is not None:
            self.button.close()
        if self.bridge is not None:
            self.bridge.close()
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
        gc.enable()


def _fault_names(faults: int) -> str:
    if not faults:
        return "none"
    return "+".join(n for b, n in sorted(P.FAULT_NAMES.items()) if faults & b) or hex(faults)


class _Formatter(logging.Formatter):
    """One line per event; under journald a `<N>` priority prefix (SyslogLevelPrefix) instead of
    a level word, since journald stamps the time and unit itself."""

    PRIO = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
            logging.CRITICAL: 2}

    def __init__(self, journal: bool) -> None:
        super().__init__()
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage().replace("\n", " ")
        if self.journal:
            return "<%d>%s" % (self.PRIO.get(record.levelno, 6), msg)
        return "%s %s" % (record.levelname.lower(), msg)


def setup_logging(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(bool(os.environ.get("JOURNAL_STREAM"))))
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m firmware", description="Run the vehicle loop.")
    ap.add_argument("--config", help="configuration file laid over firmware/config.toml")
    ap.add_argument("--overlay", help="a second file laid over that (only the keys it changes)")
    ap.add_argument("--max-ticks", type=int, default=0, metavar="N",
                    help="test option: stop after N control ticks (0 = run until a signal)")
    ap.add_argument("--alloc-check", type=int, default=-1, metavar="WARMUP",
                    help="test option: after WARMUP ticks trace allocations (tracemalloc) over the "
                         "rest of the run; print one JSON line {\"alloc\": ...} on stdout")
    ap.add_argument("--stats-json", action="store_true",
                    help="test option: at the end print one JSON line {\"stats\": ...} on stdout "
                         "(steady-state rate, jitter, tick CPU, frame-to-wire)")
    ap.add_argument("--quiet", action="store_true", help="log warnings and errors only")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None, command: str = "run") -> int:
    args = _parse(list(sys.argv[1:] if argv is None else argv))
    setup_logging(logging.WARNING if args.quiet else logging.INFO)
    try:
        cfg = load_config(args.config, args.overlay)
    except ConfigError as exc:
        log.error("config: %s", exc)
        return 2
    loop = VehicleLoop(cfg)
    gcs = None
    if cfg.gcs.enabled:                      # the ground-station link thread (docs/gcs.md)
        from firmware.gcs import GcsError, GcsLink
        from firmware.gcs.loop_port import LoopPort
        try:                                 # settings checked before any device is opened
            gcs = GcsLink(cfg, LoopPort(loop), overlay=args.overlay)
        except GcsError as exc:
            log.error("config: %s", exc)
            return 2
    try:
        loop.start()
    except (FatalError, CameraError, LinkError, ControllerError, ValueError, OSError) as exc:
        log.error("start: %s", exc)
        loop.shutdown("start failed")
        return 1

    if gcs is not None:
        try:
            gcs.start()
        except GcsError as exc:
            log.error("start: %s", exc)
            loop.shutdown("start failed")
            return 1

    def on_signal(signum, frame) -> None:
        loop.request_stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    rc = 0
    reason = "signal"
    try:
        if args.alloc_check >= 0:
            report = alloc_check(loop, args.alloc_check, args.max_ticks)
            print(json.dumps({"alloc": report}), flush=True)
            reason = "max ticks"
        else:
            ran = loop.run(args.max_ticks)
            if args.max_ticks and ran >= args.max_ticks:
                reason = "max ticks"
            if args.stats_json:
                print(json.dumps({"stats": loop.stats()}), flush=True)
    except SimBridgeError as exc:
        log.error("sim: %s", exc)
        reason, rc = "simulator gone", 1
    finally:
        if gcs is not None:
            gcs.stop()
        loop.shutdown(reason)
    return rc


def alloc_check(loop: VehicleLoop, warmup: int, max_ticks: int) -> dict:
    """Run `warmup` ticks, then the rest of `max_ticks` under tracemalloc; what stayed allocated.

    Values the tick keeps (ints and floats in records: timestamps, counters, centroids) are replaced
    every tick; those made before tracing began are untraced, so the first traced ticks look like
    growth. A traced warm-up of up to 2000 ticks (a third of the rest at most) runs first.
    `net_bytes` is the change of live memory (snapshot difference, tracemalloc's own objects
    excluded) over the measured ticks;
    `growth_bytes` the change over their second half only, where the values held at either
    snapshot are the same kinds at the same lines: per-tick allocation shows there, phase noise
    (which value object happens to be alive) mostly cancels. `pool_bytes` is the part that went
    into the link decoder's lazily grown Frame pool (bounded by Decoder.POOL, grows when a poll
    meets a bigger burst than ever before, e.g. after a stall).
    """
    loop.run(warmup)
    rest = max(max_ticks - warmup, 3)
    traced_warmup = min(2000, rest // 3)
    measured = rest - traced_warmup                  # so the whole run is max_ticks
    half = measured // 2
    gc_before = loop.gc_collections
    frame_bytes = loop.frame.nbytes
    fnmatch.fnmatch(tracemalloc.__file__, tracemalloc.__file__)   # compile the filter's regex
    tracemalloc.start(4)                                         # before tracing: not ours
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__)]
    tracemalloc.take_snapshot().filter_traces(ignore)            # warms isinstance caches: not ours
    loop.run(traced_warmup)
    events0 = loop.events.head
    ticks0 = loop.scheduler.ticks
    snap0 = tracemalloc.take_snapshot().filter_traces(ignore)
    base, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    loop.run(half)
    _, peak1 = tracemalloc.get_traced_memory()         # before a snapshot adds its own memory
    snap_mid = tracemalloc.take_snapshot().filter_traces(ignore)
    ticks_mid = loop.scheduler.ticks
    base_mid, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    loop.run(measured - half)
    _, peak2 = tracemalloc.get_traced_memory()
    snap1 = tracemalloc.take_snapshot().filter_traces(ignore)
    tracemalloc.stop()
    ran = loop.scheduler.ticks - ticks0
    second = loop.scheduler.ticks - ticks_mid
    events = loop.events.head - events0
    diff = snap1.compare_to(snap0, "lineno")
    net = sum(st.size_diff for st in diff)
    pool = sum(st.size_diff for st in diff if _in_decoder_pool(st.traceback))
    diff2 = snap1.compare_to(snap_mid, "lineno")
    growth = sum(st.size_diff for st in diff2 if not _in_decoder_pool(st.traceback))
    top = ["%+d B %+d blocks at %s:%d" % (st.size_diff, st.count_diff,
                                          st.traceback[-1].filename.rsplit("/", 2)[-1],
                                          st.traceback[-1].lineno)
           for st in diff[:6] if st.size_diff]
    return {"ticks": ran, "warm": loop.warm, "state": VS.STATE_NAMES[loop.sm.state],
            "net_bytes": net, "pool_bytes": pool, "peak_bytes": max(peak1 - base, peak2 - base_mid),
            "growth_bytes": growth, "growth_ticks": second,
            "frame_bytes": frame_bytes, "bytes_per_tick": growth / second if second else 0.0,
            "gc_collections": loop.gc_collections - gc_before, "gc_enabled": gc.isenabled(),
            "frames": loop.frames, "events": events, "top": top}


def _in_decoder_pool(traceback) -> bool:
    """An allocation made growing the link decoder's Frame pool (Frame() and the pool's append)."""
    import inspect
    lines, first = inspect.getsourcelines(P.Frame.__init__)
    src = inspect.getsourcefile(P.Frame)
    for f in traceback:
        if f.filename == src and (first <= f.lineno < first + len(lines)
                                  or "Frame()" in linecache.getline(src, f.lineno)):
            return True
    return False
