"""Vehicle dynamics: MCU motor outputs in, pose and encoder counts out.

Differential drive (two DC motors: duty in per mille) or Ackermann (steering servo + ESC, pulse
widths in microseconds, decoded exactly as `mcu/control.c` encodes them). Each motor is a first-order
lag to a speed proportional to the duty beyond a static dead-band; the ground speed of each wheel
carries a little slip noise; encoders count wheel rotation in whole ticks. Above the tyres' lateral
grip (default 4 m/s^2) the vehicle slides: it yaws only as fast as the grip allows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware.config import DriveConfig

ESC_NEUTRAL_US = 1500.0     # mcu/control.h CTL_ESC_NEUTRAL_US
ESC_SPAN_US = 500.0         # mcu/control.h CTL_ESC_SPAN_US


@dataclass(frozen=True)
class PlantParams:
    """What `[drive]` does not say about the physical vehicle (the simulator's own choices)."""
    free_speed_m_s: float = 3.2     # wheel speed at full duty (above the 2.5 m/s MCU clamp)
    motor_tau_s: float = 0.04       # motor + wheel first-order time constant
    static_deadband: float = 0.05   # duty fraction the motor needs before it turns at all
    slip_noise: float = 0.01        # wheel ground-speed noise, fraction of speed (1 sigma)
    grip_m_s2: float = 4.0          # lateral acceleration the tyres hold before sliding
    servo_rate_deg_s: float = 600.0 # Ackermann steering servo slew rate
    battery_mv: int = 12000


class Vehicle:
    """Planar rigid-body vehicle at its reference point (axle centre): x, y, heading (rad, CCW)."""

    def __init__(self, drive: DriveConfig, pose: tuple[float, float, float],
                 plant: PlantParams = PlantParams(), seed: int = 1) -> None:
        self.drive, self.plant = drive, plant
        self.ackermann = drive.type == "ackermann"
        # The MCU drives an ESC open loop (pulse = speed / max_speed): an ESC calibrated to the
        # vehicle's top speed. Differential drive closes the loop on the encoders instead.
        self._free = drive.max_speed_m_s if self.ackermann else plant.free_speed_m_s
        self.x, self.y, self.heading = pose
        # Plain floats, not numpy: step() runs every simulated millisecond, and numpy scalar access
        # costs more than the arithmetic (same IEEE doubles, so the same results).
        self.wheel = [0.0, 0.0]         # wheel rim speeds, m/s (Ackermann: both = drive wheel)
        self.travel = [0.0, 0.0]        # wheel rotation as distance, m (what the encoders see)
        self.steer_deg = 0.0            # Ackermann: actual wheel angle, positive = left
        self.speed = 0.0                # ground speed of the reference point, m/s
        self.yaw_rate = 0.0
        self.path_m = 0.0               # distance driven by the reference point
        self.sliding = False
        self.slide_s = 0.0
        self.max_lat_acc = 0.0
        self.rng = np.random.default_rng(seed)
        self._wl = self._wr = 0.0
        self._na = self._nb = 0.0
        self._draws: list[list[float]] = []
        self._ni = 0

    # ---- decoding the MCU outputs ------------------------------------------------------------------

    def _motor_target(self, duty: float) -> float:
        """Steady wheel speed for a duty fraction (-1..1), with the motor's static dead-band."""
        p = self.plant
        mag = abs(duty) - p.static_deadband
        if mag <= 0.0:
            return 0.0
        return math.copysign(mag / (1.0 - p.static_deadband) * self._free, duty)

    def _servo_target_deg(self, us: float) -> float:
        d = self.drive
        centre = 0.5 * (d.servo_min_us + d.servo_max_us) + d.servo_trim_us
        half = 0.5 * (d.servo_max_us - d.servo_min_us)
        return max(-d.max_steer_deg, min(d.max_steer_deg, (centre - us) / half * d.max_steer_deg))

    # ---- integration ---------------------------------------------------------------------------------

    def step(self, out_a: int, out_b: int, dt: float) -> None:
        """Advance by dt seconds under the MCU outputs (`PLANT_OUT.out_a/out_b`)."""
        p, d = self.plant, self.drive
        if self.ackermann:
            duty = (out_b - ESC_NEUTRAL_US) / ESC_SPAN_US if out_b else 0.0
            targets = (self._motor_target(duty),) * 2
            want = self._servo_target_deg(out_a) if out_a else self.steer_deg
            step = p.servo_rate_deg_s * dt
            self.steer_deg += max(-step, min(step, want - self.steer_deg))
        else:
            targets = (self._motor_target(out_a / 1000.0), self._motor_target(out_b / 1000.0))
        alpha = dt / (p.motor_tau_s + dt)
        wl = self._wl + alpha * (targets[0] - self._wl)
        wr = self._wr + alpha * (targets[1] - self._wr)
        self._wl, self._wr = wl, wr
        self.wheel[0], self.wheel[1] = wl, wr
        self.travel[0] += wl * dt
        self.travel[1] += wr * dt
        # Slip noise: a slowly varying fraction of the wheel speed (first-order filtered white noise).
        if self._ni >= len(self._draws):
            self._draws = (self.rng.standard_normal((4096, 2)) * (p.slip_noise * 3.0)).tolist()
            self._ni = 0
        na, nb = self._draws[self._ni]
        self._ni += 1
        k = dt / 0.1
        self._na += k * (na - self._na)
        self._nb += k * (nb - self._nb)
        gl, gr = wl * (1.0 + self._na), wr * (1.0 + self._nb)
        if self.ackermann:
            v = gl
            w = v * math.tan(math.radians(self.steer_deg)) / d.wheel_base_m
        else:
            v = 0.5 * (gl + gr)
            w = (gr - gl) / d.track_m
        lat = abs(v * w)
        self.max_lat_acc = max(self.max_lat_acc, min(lat, p.grip_m_s2))
        self.sliding = lat > p.grip_m_s2
        if self.sliding:
            w = math.copysign(p.grip_m_s2 / max(abs(v), 1e-6), w)
            self.slide_s += dt
        # Exact arc integration over the step (no drift on long straights or constant arcs).
        h0 = self.heading
        dh = w * dt
        if abs(dh) < 1e-9:
            self.x += v * dt * math.cos(h0)
            self.y += v * dt * math.sin(h0)
        else:
            r = v / w
            self.x += r * (math.sin(h0 + dh) - math.sin(h0))
            self.y -= r * (math.cos(h0 + dh) - math.cos(h0))
        self.heading = math.remainder(h0 + dh, math.tau)
        self.speed, self.yaw_rate = v, w
        self.path_m += abs(v) * dt

    def encoders(self) -> tuple[int, int]:
        """Cumulative encoder counts (PLANT_IN enc_a, enc_b): whole ticks of wheel rotation."""
        tpm = self.drive.ticks_per_m
        return int(math.floor(self.travel[0] * tpm)), int(math.floor(self.travel[1] * tpm))
