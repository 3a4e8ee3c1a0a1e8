"""Closed loop in one process, in virtual time: world + LineDetector + controller, no MCU, no loop process.

For tuning and fast tests. What the real parts do is approximated here:
- the vehicle loop (`firmware/loop.py`): one tick per delivered camera frame, a fixed processing
  delay before the setpoint goes out, the line-lost rule (`[loop] line_lost_timeout_s`,
  `line_lost_speed_factor`, `reacquire_frames`) and the camera timeout (`[camera] frame_timeout_ms`);
- the MCU (`mcu/motor_ctrl.c`, `mcu/control.c`): the setpoint's wire quantisation, the speed ramp
  (accel/decel), the differential mixer (wheel targets capped at max_speed and each ramped at
  accel/decel) with a per-wheel speed PI on a 20 ms encoder window and the dead-band, or the Ackermann servo/ESC pulses, and the command watchdog with failsafe deceleration;
- the link: setpoints lost per `--faults` (link cut, byte loss/corruption: a frame with any hit byte is
  dropped, as the CRC would).
The full HIL run (`rig.py`) replaces these with the real loop process and the real MCU host build.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware.config import Config, replace
from firmware.protocol import setpoint_units
from tests.hil_sim.course import Course
from tests.hil_sim.faults import Faults
from tests.hil_sim.world import World

SETPOINT_WIRE_BYTES = 12        # docs/protocol.md: a SETPOINT is 12 bytes on the wire
PROCESSING_US = 6000            # frame arrival -> setpoint written (vision + controller on a Pi 4)
TICK_S = 0.001
SPEED_WINDOW = 20               # mcu/control.h CTL_SPEED_WINDOW
IR_SENSE_US = 5000              # the IR array is read at 200 Hz
IR_SETPOINT_US = 20000          # ...and sends a setpoint at 50 Hz

CONTROLLERS = ("ains", "paper", "regions", "donkey", "ir")

# MCU states (docs/protocol.md)
DISARMED, ARMED, STOPPING, FAULT = 0, 1, 2, 3
FAULT_COMMAND_TIMEOUT = 0x0001


class McuModel:
    """A Python stand-in for the MCU program's ARMED behaviour (same units and rules as motor_ctrl.c)."""

    def __init__(self, cfg: Config) -> None:
        d = cfg.drive
        self.d = d
        self.state = ARMED
        self.faults = 0
        self.target_v = 0.0           # mm/s
        self.target_k = 0.0           # 1/mm
        self.v_cmd = 0.0
        self.now_ms = 0
        self.last_feed_ms = 0
        self.integ = [0.0, 0.0]
        self.wheel_tgt = [0.0, 0.0]   # differential: rate-limited wheel speed targets, mm/s
        self.hist = [[0] * SPEED_WINDOW, [0] * SPEED_WINDOW]
        self.hidx = 0
        self.fill = 0
        self.out = (0, 0)
        self.watchdog_trips = 0

    def setpoint(self, speed_m_s: float, curvature_1pm: float) -> None:
        """A fresh, valid SETPOINT arrived (quantised as on the wire: mm/s and 1/km, int16)."""
        if self.state != ARMED:
            return
        sp, k = setpoint_units(speed_m_s, curvature_1pm)
        self.target_v = max(-self.d.max_speed_m_s * 1000.0, min(self.d.max_speed_m_s * 1000.0, float(sp)))
        self.target_k = k * 1e-6
        self.last_feed_ms = self.now_ms

    def _ramp(self, cur: float, tgt: float, acc: float, dec: float) -> float:
        up, down = acc * TICK_S, dec * TICK_S
        if cur > 0 and tgt < cur:
            return max(max(tgt, 0.0), cur - down)
        if cur < 0 and tgt > cur:
            return min(min(tgt, 0.0), cur + down)
        if tgt > cur:
            return min(tgt, cur + up)
        if tgt < cur:
            return max(tgt, cur - up)
        return cur

    def _pi(self, i: int, target: float, meas: float, limit: float) -> float:
        kp, ki = self.d.wheel_kp, self.d.wheel_ki
        err = target - meas
        p = kp * err
        integ = self.integ[i] + ki * err * TICK_S
        u = p + integ
        if (u > limit and err > 0) or (u < -limit and err < 0):
            integ = self.integ[i]
            u = p + integ
        self.integ[i] = max(-limit, min(limit, integ))
        return max(-limit, min(limit, u))

    def tick(self, enc_a: int, enc_b: int) -> tuple[int, int]:
        """One 1 ms control tick; returns (out_a, out_b) as PLANT_OUT carries them."""
        d = self.d
        self.now_ms += 1
        tpm = d.ticks_per_m
        meas = []
        span = min(self.fill, SPEED_WINDOW)
        for w, count in ((0, enc_a), (1, enc_b)):
            oldest = self.hist[w][self.hidx] if self.fill >= SPEED_WINDOW else (self.hist[w][0] if self.fill else count)
            self.hist[w][self.hidx] = count
            meas.append(0.0 if span == 0 else (count - oldest) * 1000.0 / (tpm * span * TICK_S))
        self.hidx = (self.hidx + 1) % SPEED_WINDOW
        self.fill = min(self.fill + 1, SPEED_WINDOW)
        if d.type == "ackermann":
            meas[1] = meas[0]
        if self.state == ARMED and self.now_ms - self.last_feed_ms >= d.command_timeout_ms:
            self.watchdog_trips += 1
            self.faults |= FAULT_COMMAND_TIMEOUT
            self.state = STOPPING
        if self.state == ARMED:
            self.v_cmd = self._ramp(self.v_cmd, self.target_v, d.accel_m_s2 * 1000, d.decel_m_s2 * 1000)
        elif self.state == STOPPING:
            dec = d.failsafe_decel_m_s2 * 1000
            self.v_cmd = self._ramp(self.v_cmd, 0.0, dec, dec)
            if self.v_cmd == 0.0:
                self.state = FAULT
        if self.state not in (ARMED, STOPPING):
            self.wheel_tgt = [0.0, 0.0]
            self.out = (0, 0)
            return self.out
        db = d.deadband * 1000.0
        if d.type == "ackermann":
            wb = d.wheel_base_m * 1000.0
            steer = max(-d.max_steer_deg, min(d.max_steer_deg, math.degrees(math.atan(self.target_k * wb))))
            centre = 0.5 * (d.servo_min_us + d.servo_max_us) + d.servo_trim_us
            us = centre - steer / d.max_steer_deg * 0.5 * (d.servo_max_us - d.servo_min_us)
            servo = int(round(max(d.servo_min_us, min(d.servo_max_us, us))))
            frac = max(-1.0, min(1.0, self.v_cmd / (d.max_speed_m_s * 1000.0)))
            e = 500.0 * frac
            e = e + db * 0.5 if e >= 0.5 else (e - db * 0.5 if e <= -0.5 else 0.0)
            self.out = (servo, int(round(1500 + max(-500.0, min(500.0, e)))))
            return self.out
        k = self.target_k * d.track_m * 1000.0 * 0.5
        tl, tr = self.v_cmd * (1 - k), self.v_cmd * (1 + k)
        # As motor_ctrl.c: neither wheel beyond max_speed (the curvature kept), then each wheel
        # target through the accel/decel limits (decel: failsafe_decel while stopping on a fault).
        vmax = d.max_speed_m_s * 1000.0
        big = max(abs(tl), abs(tr))
        if big > vmax:
            tl, tr = tl * vmax / big, tr * vmax / big
        dec = (d.failsafe_decel_m_s2 if self.state == STOPPING else d.decel_m_s2) * 1000.0
        self.wheel_tgt[0] = self._ramp(self.wheel_tgt[0], tl, d.accel_m_s2 * 1000.0, dec)
        self.wheel_tgt[1] = self._ramp(self.wheel_tgt[1], tr, d.accel_m_s2 * 1000.0, dec)
        tl, tr = self.wheel_tgt
        if self.v_cmd == 0.0:
            self.integ = [0.0, 0.0]
            self.wheel_tgt = [0.0, 0.0]
            self.out = (0, 0)
            return self.out
        limit = 1000.0 - db
        outs = []
        for i, tgt in ((0, tl), (1, tr)):
            u = self._pi(i, tgt, meas[i], limit)
            u = u + db if u >= 0.5 else (u - db if u <= -0.5 else 0.0)
            outs.append(int(round(max(-1000.0, min(1000.0, u)))))
        self.out = (outs[0], outs[1])
        return self.out


class LoopModel:
    """The vehicle loop's following rules around a controller (a stand-in for firmware/loop.py)."""

    def __init__(self, cfg: Config, controller) -> None:
        self.cfg, self.ctl = cfg, controller
        self.lost_since_ns: int | None = None
        self.seen_run = 0
        self.following = True
        self.speed, self.kappa = 0.0, 0.0
        self.lost_frames = 0
        self.lost_events = 0

    def tick(self, found: bool, t_ns: int) -> tuple[float, float]:
        lp = self.cfg.loop
        if found:
            self.seen_run += 1
            if self.following or self.seen_run >= lp.reacquire_frames:
                if not self.following:
                    self.following = True
                self.lost_since_ns = None
                self.speed, self.kappa = self.ctl.speed_m_s, self.ctl.curvature_1pm
                return self.speed, self.kappa
        else:
            self.seen_run = 0
            self.lost_frames += 1
        if self.following and not found:
            self.following = False
            self.lost_events += 1
        if self.lost_since_ns is None:
            self.lost_since_ns = t_ns
        if (t_ns - self.lost_since_ns) * 1e-9 < lp.line_lost_timeout_s:
            return self.speed * lp.line_lost_speed_factor, self.kappa
        return 0.0, 0.0


@dataclass
class LinkModel:
    """Setpoint delivery under the link faults (seeded, so a run is repeatable)."""
    faults: Faults
    rng: np.random.Generator
    sent: int = 0
    dropped: int = 0

    def delivered(self, t_s: float) -> bool:
        self.sent += 1
        if self.faults.link_cut_at(t_s):
            self.dropped += 1
            return False
        p_ok = (1.0 - self.faults.loss) ** SETPOINT_WIRE_BYTES * (1.0 - self.faults.corrupt) ** SETPOINT_WIRE_BYTES
        if p_ok < 1.0 and self.rng.random() > p_ok:
            self.dropped += 1
            return False
        return True


def make_sim_controller(name: str, cfg: Config):
    """The controller under test: firmware's registry for camera controllers, the IR follower for `ir`."""
    if name == "ir":
        from tests.hil_sim.ir_array import IrFollower
        return IrFollower(cfg)
    from firmware.controllers import make_controller
    return make_controller(replace(cfg, "loop", controller=name))


class Computer:
    """The vehicle computer in the simulator's process: detector + controller + the loop's rules
    (LoopModel), or the IR follower. `step(world)` returns the setpoint written at this instant, or None."""

    def __init__(self, cfg: Config, controller: str) -> None:
        self.cfg = cfg
        self.name = controller
        self.is_ir = controller == "ir"
        self.ctl = make_sim_controller(controller, cfg)
        self.ctl.reset()
        self.loop = LoopModel(cfg, self.ctl)
        self.detector = None
        if not self.is_ir:
            from firmware.vision import LineDetector
            self.detector = LineDetector(cfg)
        self.outbox: list[tuple[int, float, float]] = []     # (due_us, speed, curvature)
        self.last_frame_us = 0
        self.camera_fault = False
        self.frame_timeout_us = cfg.camera.frame_timeout_ms * 1000

    def step(self, world: World) -> tuple[float, float] | None:
        t = world.t_us
        if self.is_ir:
            if t % IR_SENSE_US == 0:
                self.ctl.sense(world)         # the IR follower applies its own line-lost rule
            if t % IR_SETPOINT_US == 0:
                self.outbox.append((t, self.ctl.speed_m_s, self.ctl.curvature_1pm))
        else:
            got = world.take_frame()
            if got is not None:
                frame, t_cap_ns = got
                self.last_frame_us = t
                det = self.detector.detect(frame)
                if det.found:
                    self.ctl.update(det, frame, t_cap_ns)
                sp, k = self.loop.tick(det.found, t * 1000)
                if not self.camera_fault:
                    self.outbox.append((t + PROCESSING_US, sp, k))
            elif (not self.camera_fault and t - self.last_frame_us > self.frame_timeout_us
                  and t > self.frame_timeout_us):
                self.camera_fault = True          # the loop's camera timeout: FAULT, zero speed
            if self.camera_fault and t % 20000 == 0:
                self.outbox.append((t, 0.0, 0.0))
        if self.outbox and self.outbox[0][0] <= t:
            _, sp, k = self.outbox.pop(0)
            return sp, k
        return None

    def stats(self) -> dict:
        return {"detector_lost_frames": self.loop.lost_frames, "detector_lost_events": self.loop.lost_events,
                "camera_fault": self.camera_fault}


def run_direct(course: Course, cfg: Config, controller: str, faults: Faults, seed: int = 1,
               progress=None, max_time_s: float | None = None) -> tuple[dict, World]:
    """Drive the course once with the Python MCU model; returns (report, world)."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r} (have {', '.join(CONTROLLERS)})")
    cfg = course_config(cfg, course)
    world = World(course, cfg, faults, seed=seed, camera=controller != "ir", max_time_s=max_time_s)
    computer = Computer(cfg, controller)
    mcu = McuModel(cfg)
    link = LinkModel(faults, np.random.default_rng(seed + 17))
    out_a, out_b = 0, 0
    reason = None
    while reason is None:
        world.step(out_a, out_b)
        sp = computer.step(world)
        if sp is not None and link.delivered(world.t_s):
            mcu.setpoint(*sp)
        enc_a, enc_b = world.vehicle.encoders()
        out_a, out_b = mcu.tick(enc_a, enc_b)
        if progress is not None and world.t_us % 100_000 == 0:
            progress(world)
        reason = world.finished()
    world.recorder.end_reason = reason
    extra = {"mode": "direct", "controller": controller, "speed_m_s": cfg.loop.speed_m_s,
             "mcu": "python-model", "mcu_faults": mcu.faults, "mcu_state": mcu.state,
             "watchdog_trips": mcu.watchdog_trips, "setpoints_sent": link.sent,
             "setpoints_dropped": link.dropped, **computer.stats()}
    return world.report(extra), world


def course_config(cfg: Config, course: Course) -> Config:
    """The vehicle tracks the course's tape colour."""
    if cfg.vision.track != course.line_color and course.line_color in cfg.vision.colors:
        detect = tuple(dict.fromkeys((course.line_color,) + tuple(cfg.vision.detect)))
        cfg = replace(cfg, "vision", track=course.line_color, detect=detect)
    return cfg
