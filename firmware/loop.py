"""The vehicle's fixed-rate main loop: the task table, the control tick and its statistics.

Camera → vision → controller → state machine → SETPOINT to the MCU is the control task of a task
table (firmware/scheduler.py), with the link task (MCU session, retunes, the arm button), the log
task (events → lines) and the status task as slower rows. At the end of every control tick the loop
publishes a `VehicleSnapshot` (firmware/snapshot.py) that every other thread reads; they act only
through `firmware/commands.py`. The parts are built by the composition root (firmware/__main__.py)
and passed in; the loop does not know which backends it drives or whether a simulator paces it.

After warm-up the control tick allocates nothing: the frame, the detector's buffers and the link's
frame buffers are preallocated, records use __slots__, events go into a ring that the log task
formats, the cyclic GC is frozen and off (collected at the status task's safe point if it must be).
bench/alloc_probe.py proves it with tracemalloc. See docs/loop.md and docs/architecture.md.
"""
from __future__ import annotations

import gc
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware import events as E
from firmware import vehicle_state as VS
from firmware.commands import Commands
from firmware.config import Config
from firmware.protocol import setpoint_units
from firmware.scheduler import Histogram, Scheduler, Task
from firmware.snapshot import SnapshotBuffer, fill
from firmware.status import status_line, steady_stats
from firmware.vision.decode import to_bgr

log = logging.getLogger("ains")
_mono = time.monotonic_ns

# ---- the task table: rates and budgets ------------------------------------------------------------
# The control task runs every tick with a budget of its share of the period; the others are small,
# run after it when due, and never faster than the control task.
LINK_HZ = 50.0          # telemetry drain + reconnect: the MCU sends telemetry at 50 Hz
LOG_HZ = 10.0           # events formatted at most 100 ms after they happened
CONTROL_BUDGET_FRACTION = 0.6
LINK_BUDGET_US = 1000
LOG_BUDGET_US = 2000
STATUS_BUDGET_US = 5000
GC_SAFE_POINT_COUNT = 5000      # gen-0 container balance that makes the status task collect


@dataclass
class Parts:
    """What the loop drives, built by the composition root (firmware/__main__.py)."""
    clock: Any                  # firmware.hal.clock.Clock
    camera: Any                 # firmware.hal.camera.Camera, opened
    link: Any                   # firmware.hal.link.Link, opened
    session: Any                # firmware.mcu_session.McuSession
    detector: Any               # firmware.vision.LineDetector
    controller: Any             # firmware.controllers.Controller
    sm: VS.VehicleStateMachine
    events: E.EventRing
    pacer: Any                  # firmware.hal.pacer.Pacer (a no-op on the vehicle)
    notifier: Any               # firmware.hal.sdnotify.Notifier
    mission: Any = None         # firmware.mission.MissionRunner when [mission] file
    button: Any = None          # firmware.hal.gpio.GpioButton when [loop] arm_gpio
    frame_tap: Any = None       # firmware.taps.FrameTap when a reader wants every frame
    snapshot_tap: Any = None    # firmware.taps.SnapshotTap when a reader wants every tick
    realtime_applied: list = field(default_factory=list)


class VehicleLoop:
    """Runs the parts at the configured rate; `snapshots` and `commands` are its public faces."""

    def __init__(self, cfg: Config, parts: Parts, build_retune) -> None:
        self.cfg = cfg
        self.p = parts
        cam = parts.camera
        self.frame = cam.frame_buffer()         # what the camera delivers: BGR or its own bytes
        self.encoding = cam.encoding
        self.raw = self.encoding != "BGR3"      # the detector samples the camera's bytes itself
        # the full BGR picture, for a mission or steering law that reads pixels (raw: decoded then)
        self.bgr = np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8) if self.raw \
            else self.frame
        if self.raw and parts.frame_tap is not None:
            parts.frame_tap.carry(self.encoding, self.frame)   # its readers decode, not the tick
        self.snapshots = SnapshotBuffer(cfg.vision.bands)
        self.commands = Commands(parts.sm, build_retune, self.request_stop)
        self.context = E.EventContext(cfg, parts.camera.device, parts.link.port, parts.mission)
        self.f2w = Histogram(2, 10000)          # frame grabbed → setpoint bytes written
        self.step_in = VS.StepInput()
        self.frames = self.found_frames = 0
        self.frame_ns = 0                       # capture time of the newest frame
        self.speed_mm_s = self.curv_per_km = 0
        self.retunes = self.retune_sent = 0
        self.gc_collections = self.gc_safe_points = 0
        self.warm = False                       # steady state reached: stats reset, GC frozen
        self.settled_ns = self.settled_ticks = 0
        self._held_curv = 0.0
        self._mission_hold = False
        self._manual_timeout_ns = int(cfg.gcs.manual_timeout_s * 1e9)
        self._reset_pending = False
        self.jitter_p99_ns = 0               # refreshed by the log task (10 Hz) for the snapshot
        self._status = (0, 0, 0, 0)             # (t, ticks, frames, found) at the last status line
        parts.sm.on_transition = self._on_transition
        parts.camera.events = parts.events
        rate = cfg.control_rate_hz
        self.scheduler = Scheduler(
            parts.clock, Task("control", self._control, rate, int(1e6 / rate * CONTROL_BUDGET_FRACTION)),
            [Task("link", self._link_task, min(LINK_HZ, rate), LINK_BUDGET_US),
             Task("log", self._log_task, min(LOG_HZ, rate), LOG_BUDGET_US),
             Task("status", self._status_task, 1.0 / cfg.loop.status_period_s, STATUS_BUDGET_US)],
            "sim" if parts.pacer.wait_tick is not None else cfg.loop.pacing,
            wait_frame=parts.camera.wait_frame, wait_tick=parts.pacer.wait_tick,
            on_tick_end=parts.pacer.tick_done, idle_timeout_ns=parts.camera.timeout_ns // 2)
        parts.pacer.loop_state(parts.sm.state)
        parts.camera.restart_timeout(parts.clock.now_ns())    # frame_timeout_ms counts from here

    # ---- the control tick: allocation-free ------------------------------------------------------

    def _control(self, now: int) -> None:
        if self._reset_pending:
            self._reset_stats()
        p = self.p
        t0 = _mono()
        tap = p.frame_tap
        # With a frame reader the camera writes straight into the tap's next slot: no copy after.
        frame = tap.slot() if tap is not None else self.frame
        ts = p.camera.read(frame, now)
        found = False
        if ts:
            m = p.mission
            bgr = frame
            if self.raw:
                det = p.detector.detect_encoded(frame, self.encoding)
                bgr = self.bgr
                if m is not None or p.controller.uses_frame:
                    to_bgr(frame, self.encoding, bgr)
            else:
                det = p.detector.detect(frame)
            if m is not None and p.sm.mode != VS.MODE_MANUAL:   # paused while hand-driven
                m.on_frame(det, bgr, ts, now)            # forks, markers: which line to follow
            p.controller.update(det, bgr, ts)
            found = det.found
            self.frame_ns = ts
            self.frames += 1
            if found:
                self.found_frames += 1
        tel = p.link.telemetry
        self._mission_tick(now, tel)
        inp = self.step_in
        inp.now, inp.new_frame, inp.found, inp.camera_ok = now, ts != 0, found, p.camera.is_open
        s = p.session
        inp.link_ok, inp.booted, inp.version_ok = s.link_ok, s.booted, s.version_ok
        inp.mcu_state, inp.mcu_faults = tel.state, tel.faults
        act = p.sm.step(inp)
        self._setpoint()
        f2w = 0
        if p.link.connected:
            p.link.send_setpoint(self.speed_mm_s, self.curv_per_km)
            if ts:
                f2w = _mono() - t0
                self.f2w.add(f2w)
            if act:
                if act & VS.ACT_ARM:
                    p.controller.reset()
                s.act(act, now)
        snap = self.snapshots.back()
        fill(snap, self, now, ts, f2w)          # in place, then one store publishes it
        self.snapshots.publish()
        if p.snapshot_tap is not None:
            p.snapshot_tap.push(snap)
        if ts and tap is not None:              # the frame in its slot is whole: readers may take it
            tap.commit(ts, snap.seq)
        p.notifier.watchdog()

    def _mission_tick(self, now: int, tel) -> None:
        m = self.p.mission
        sm = self.p.sm
        if m is None or sm.mode == VS.MODE_MANUAL:      # a hand-driven vehicle pauses it
            return
        m.tick(now, (tel.wheel_left_mm_s + tel.wheel_right_mm_s) * 0.0005)
        if m.hold != self._mission_hold:         # a station's dwell or a mission fault: hold
            self._mission_hold = m.hold
            sm.hold_why = VS.WHY_MISSION_FAULT if m.fault else VS.WHY_STATION
            sm.request_mode("hold" if m.hold else "follow")

    def _setpoint(self) -> None:
        """This tick's speed and curvature in wire units, from the state and the steering law."""
        sm = self.p.sm
        if sm.state == VS.MANUAL:
            speed, steer, t_ns = self.commands.manual_input
            if _mono() - t_ns > self._manual_timeout_ns:
                speed = steer = 0.0             # the stick went quiet: stop (the GCS link says so too)
            g = self.cfg.gcs                     # stick right = a right turn = negative κ
            self.speed_mm_s, self.curv_per_km = setpoint_units(speed * g.manual_speed_m_s,
                                                               -steer * g.manual_curvature_1pm)
        elif sm.speed_factor > 0.0:
            ctl = self.p.controller
            if not sm.hold_curvature:
                self._held_curv = ctl.curvature_1pm
            v = ctl.speed_m_s * sm.speed_factor
            m = self.p.mission
            if m is not None and m.speed_cap_m_s < v:
                v = m.speed_cap_m_s              # braking to a marker, or stopped by the mission
            self.speed_mm_s, self.curv_per_km = setpoint_units(v, self._held_curv)
        else:
            self.speed_mm_s = 0
            self.curv_per_km = 0

    def _on_transition(self, old: int, new: int, why: int, causes: int, now: int) -> None:
        self.p.events.push(E.EV_STATE, E.pack_state(old, new, why, causes), now,
                           value=self.p.session.mcu_version)
        if new == VS.READY and not self.warm:
            self._settle()
        self.p.pacer.loop_state(new)

    # ---- the link task: the MCU session, retunes, the arm button --------------------------------

    def _link_task(self, now: int) -> None:
        p = self.p
        if self.commands.retunes:
            self._adopt(now)
        if p.session.service(now, p.sm.state == VS.BOOT):
            p.camera.restart_timeout(p.clock.now_ns())   # the wait was ours, not the camera's
        if p.button is not None and p.button.pressed():
            p.events.push(E.EV_BUTTON, p.sm.state, now)
            if p.sm.state in VS.ARMED_STATES or p.sm.state == VS.ARMING:
                self.commands.disarm()
            else:
                self.commands.arm()

    def _adopt(self, now: int) -> None:
        """Swap in what Commands.retune() built (the loop's thread, between control ticks)."""
        cfg, det, ctl = self.commands.retunes.popleft()
        p = self.p
        old = p.controller
        ctl.speed_m_s, ctl.curvature_1pm = old.speed_m_s, old.curvature_1pm   # no lurch
        sent = p.session.send_drive_changes(self.cfg.drive, cfg.drive)
        p.detector, p.controller, self.cfg, p.session.cfg = det, ctl, cfg, cfg
        self._manual_timeout_ns = int(cfg.gcs.manual_timeout_s * 1e9)
        p.sm.configure(cfg.loop)
        self.retunes += 1
        self.retune_sent += sent
        p.events.push(E.EV_RETUNE, sent, now)

    # ---- the log and status tasks (format; outside the control tick) ---------------------------

    def _log_task(self, now: int) -> None:
        E.drain(self.p.events, log, self.context)
        self.jitter_p99_ns = self.scheduler.jitter.percentile_ns(99)

    def status_text(self, now: int) -> str:
        t, ticks, frames, found = self._status
        dt = (now - t) / 1e9 if t else 0.0
        return status_line(self.snapshots.read(), self.scheduler, dt, ticks, frames, found,
                           self.p.mission)

    def _status_task(self, now: int) -> None:
        if self._status[0]:
            text = self.status_text(now)
            log.info("status: %s", text)
            self.p.notifier.status(text)
        self._status = (now, self.scheduler.ticks, self.frames, self.found_frames)
        if self.warm and gc.get_count()[0] > GC_SAFE_POINT_COUNT:
            n = gc.collect(0)                   # a safe point: between ticks, off the hot path
            self.gc_safe_points += 1
            self.p.events.push(E.EV_GC, n, now)

    # ---- steady state and statistics ------------------------------------------------------------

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

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self.gc_collections += 1

    def _reset_stats(self) -> None:
        self._reset_pending = False
        self.scheduler.reset_stats()
        self.f2w.reset()
        self.settled_ns = _mono()
        self.settled_ticks = self.scheduler.ticks

    def stats(self) -> dict:
        """Steady-state figures since the first READY (bench and tests; allocates)."""
        dt = (_mono() - self.settled_ns) / 1e9 if self.warm else 0.0
        return steady_stats(self.scheduler, self.f2w, dt, self.scheduler.ticks - self.settled_ticks,
                            VS.STATE_NAMES[self.p.sm.state], frames=self.frames,
                            found_frames=self.found_frames, gc_collections=self.gc_collections,
                            realtime=self.p.realtime_applied)

    # ---- run and stop ---------------------------------------------------------------------------

    def run(self, max_ticks: int = 0) -> int:
        return self.scheduler.run(max_ticks)

    def request_stop(self) -> None:
        """End the run (signal handlers call this): zero speed and DISARM follow in shutdown()."""
        self.scheduler.stop = True

    def shutdown(self, reason: str = "stop") -> None:
        """Zero speed and DISARM, log what is left, release every part (safe after a failed start)."""
        p = self.p
        p.session.shutdown(reason)
        self._log_task(0)
        log.info("loop: stopped after %d ticks: %s", self.scheduler.ticks,
                 self.status_text(p.clock.now_ns()))
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
        gc.enable()
