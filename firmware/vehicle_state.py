"""The vehicle state machine: what the loop may command, given camera, link, MCU and line.

    BOOT ──HELLO ok, configured──▶ READY ──arm request──▶ ARMING ──MCU ARMED──▶ FOLLOWING / STOPPED
    FOLLOWING ──line gone──▶ LINE_LOST ──line_lost_timeout_s──▶ STOPPED
    LINE_LOST / STOPPED ──line seen reacquire_frames frames──▶ FOLLOWING
    any armed state ──mode MANUAL──▶ MANUAL (ground-station stick) ──mode FOLLOW/HOLD──▶ FOLLOWING / STOPPED
    (leaving the armed states for READY or FAULT turns MANUAL mode into HOLD)
    any armed state ──disarm request / MCU disarmed──▶ READY
    any state but BOOT ──camera lost / link lost / MCU fault / version mismatch──▶ FAULT (zero, DISARM)
    FAULT ──causes gone──▶ READY (link loss: ──▶ BOOT, the MCU may have rebooted)

Pure logic, no I/O: `step()` takes this tick's facts and returns an action bitmask (ACT_*) the loop
performs; `speed_factor` and `hold_curvature` say how to command. Requests from other threads
(`request_arm/disarm/mode/clear`) are single attribute stores, atomic under the GIL, consumed by the
next tick: a MAVLink thread or a button may call them at any time.
"""
from __future__ import annotations

from firmware import protocol
from firmware.config import LoopConfig

BOOT, READY, ARMING, FOLLOWING, LINE_LOST, STOPPED, FAULT, MANUAL = range(8)
STATE_NAMES = ("BOOT", "READY", "ARMING", "FOLLOWING", "LINE_LOST", "STOPPED", "FAULT", "MANUAL")
ARMED_STATES = (FOLLOWING, LINE_LOST, STOPPED, MANUAL)

CAUSE_CAMERA = 1
CAUSE_LINK = 2
CAUSE_MCU = 4
CAUSE_VERSION = 8
CAUSE_NAMES = {CAUSE_CAMERA: "camera", CAUSE_LINK: "link", CAUSE_MCU: "mcu fault",
               CAUSE_VERSION: "protocol version"}

ACT_ARM = 1
ACT_DISARM = 2
ACT_CLEAR = 4

MODE_FOLLOW = 0
MODE_HOLD = 1
MODE_MANUAL = 2         # speed and curvature from the ground station's stick (the loop scales them)
MODES = {"follow": MODE_FOLLOW, "hold": MODE_HOLD, "manual": MODE_MANUAL}

# why a transition happened (packed into the event's arg)
WHY_NONE, WHY_BOOTED, WHY_ARM_REQ, WHY_MCU_ARMED, WHY_ARM_TIMEOUT, WHY_LINE_LOST, WHY_LINE_SEEN, \
    WHY_LOST_TIMEOUT, WHY_DISARM_REQ, WHY_MCU_DISARMED, WHY_FAULT, WHY_FAULT_CLEAR, WHY_HOLD, \
    WHY_RELINK, WHY_STATION, WHY_MISSION_FAULT, WHY_MANUAL, WHY_MANUAL_END = range(18)
WHY_NAMES = ("", "booted", "arm requested", "MCU armed", "MCU did not arm", "line lost",
             "line seen", "line lost too long", "disarm requested", "MCU not armed", "fault",
             "faults cleared", "hold", "link back: boot again", "mission: at a station",
             "mission fault", "manual mode", "manual mode left")

_ARM_TIMEOUT_NS = 1_000_000_000     # ARM sent, MCU not ARMED after this: back to READY
_RETRY_NS = 1_000_000_000           # auto arm / auto clear retry period
_SETTLE_NS = 500_000_000            # READY with the MCU still ARMED this long: DISARM it again


class VehicleStateMachine:
    __slots__ = ("state", "causes", "mode", "speed_factor", "hold_curvature", "found_run",
                 "lost_since_ns", "arm_deadline_ns", "next_auto_ns", "auto_arm", "_req_arm",
                 "_req_disarm", "_req_clear", "_req_mode", "_reacquire", "_lost_timeout_ns",
                 "_lost_factor", "on_transition", "transitions", "entered_ns", "hold_why")

    def __init__(self, cfg: LoopConfig, on_transition=None) -> None:
        self.state = BOOT
        self.causes = 0
        self.mode = MODE_FOLLOW
        self.speed_factor = 0.0
        self.hold_curvature = False
        self.found_run = 0              # consecutive new frames with the line found
        self.lost_since_ns = 0
        self.arm_deadline_ns = 0
        self.next_auto_ns = 0
        self.auto_arm = cfg.auto_arm
        self._req_arm = False
        self._req_disarm = False
        self._req_clear = False
        self._req_mode = -1
        self.configure(cfg)
        self.on_transition = on_transition   # fn(old, new, why, causes, t_ns), allocation-free
        self.transitions = 0
        self.entered_ns = 0
        self.hold_why = WHY_HOLD             # why the next hold happens (the mission sets its own)

    def configure(self, cfg: LoopConfig) -> None:
        """Take the line-lost behaviour of `cfg` (at start, and when a ground station retunes it)."""
        self._reacquire = cfg.reacquire_frames
        self._lost_timeout_ns = int(cfg.line_lost_timeout_s * 1e9)
        self._lost_factor = cfg.line_lost_speed_factor

    # ---- requests (any thread) ---------------------------------------------------------------

    def request_arm(self) -> None:
        self._req_arm = True

    def request_disarm(self) -> None:
        self._req_disarm = True

    def request_clear(self) -> None:
        """Clear latched MCU faults (CLEAR_FAULTS) once their cause is gone."""
        self._req_clear = True

    def request_mode(self, mode: str) -> None:
        """`follow` (drive when the line is seen), `hold` (armed, zero speed) or `manual`."""
        try:
            self._req_mode = MODES[mode]
        except KeyError:
            raise ValueError(f"unknown mode {mode!r} (have {', '.join(MODES)})") from None

    # ---- the tick ----------------------------------------------------------------------------

    def _go(self, new: int, why: int, now: int) -> None:
        old = self.state
        self.state = new
        if new <= READY or new == FAULT:
            if self.mode == MODE_MANUAL:         # disarmed or faulted: the next arm must not
                self.mode = MODE_HOLD            # drive by hand without a new MANUAL request
        self.transitions += 1
        self.entered_ns = now
        if self.on_transition is not None:
            self.on_transition(old, new, why, self.causes, now)

    def step(self, now: int, new_frame: bool, found: bool, camera_ok: bool, link_ok: bool,
             booted: bool, version_ok: bool, mcu_state: int, mcu_faults: int) -> int:
        """Advance one tick; returns ACT_* bits for the loop to send."""
        act = 0
        if new_frame:
            self.found_run = self.found_run + 1 if found else 0
        if self._req_mode >= 0:
            self.mode = self._req_mode
            self._req_mode = -1
        causes = 0
        if not camera_ok:
            causes |= CAUSE_CAMERA
        if not link_ok:
            causes |= CAUSE_LINK
        if not version_ok:
            causes |= CAUSE_VERSION
        elif booted and link_ok and (mcu_faults or mcu_state == protocol.STATE_FAULT
                                     or mcu_state == protocol.STATE_ESTOP):
            causes |= CAUSE_MCU
        self.causes = causes
        state = self.state

        if self._req_clear:
            self._req_clear = False
            act |= ACT_CLEAR
        if state == BOOT:
            if causes & (CAUSE_CAMERA | CAUSE_VERSION):
                self._go(FAULT, WHY_FAULT, now)
                act |= ACT_DISARM
            elif booted and causes == 0:
                self._go(READY, WHY_BOOTED, now)
        elif causes:
            if state != FAULT:
                self._go(FAULT, WHY_FAULT, now)
                self.next_auto_ns = now + _RETRY_NS
                act |= ACT_DISARM
            elif causes == CAUSE_MCU and self.auto_arm and now >= self.next_auto_ns \
                    and not mcu_faults & protocol.FAULT_ESTOP:
                act |= ACT_CLEAR                 # bench / simulator: clear what is not an e-stop
                self.next_auto_ns = now + _RETRY_NS
        elif state == FAULT:
            if not booted:
                self._go(BOOT, WHY_RELINK, now)
            else:
                self._go(READY, WHY_FAULT_CLEAR, now)
                self.next_auto_ns = now + _RETRY_NS
        elif state == READY:
            if self._req_disarm:
                self._req_disarm = False
                self._req_arm = False
            if mcu_state == protocol.STATE_ARMED and now - self.entered_ns > _SETTLE_NS:
                act |= ACT_DISARM                # nobody armed it through us: not ours to drive
                self.entered_ns = now            # (telemetry lags a DISARM we just sent: wait)
            elif self._req_arm or (self.auto_arm and now >= self.next_auto_ns):
                self._req_arm = False
                act |= ACT_ARM
                self.arm_deadline_ns = now + _ARM_TIMEOUT_NS
                self._go(ARMING, WHY_ARM_REQ, now)
        elif state == ARMING:
            if self._req_disarm:
                self._req_disarm = False
                act |= ACT_DISARM
                self._go(READY, WHY_DISARM_REQ, now)
            elif mcu_state == protocol.STATE_ARMED:
                if self.mode == MODE_MANUAL:
                    self._go(MANUAL, WHY_MANUAL, now)
                elif self.found_run >= self._reacquire and self.mode == MODE_FOLLOW:
                    self._go(FOLLOWING, WHY_MCU_ARMED, now)
                else:
                    self._go(STOPPED, WHY_MCU_ARMED, now)
            elif now >= self.arm_deadline_ns:
                self.next_auto_ns = now + _RETRY_NS
                self._go(READY, WHY_ARM_TIMEOUT, now)
        else:                                    # FOLLOWING, LINE_LOST, STOPPED: armed
            if self._req_disarm:
                self._req_disarm = False
                act |= ACT_DISARM
                self._go(READY, WHY_DISARM_REQ, now)
            elif mcu_state != protocol.STATE_ARMED:
                self.next_auto_ns = now + _RETRY_NS
                self._go(READY, WHY_MCU_DISARMED, now)
            elif self.mode == MODE_MANUAL:
                if state != MANUAL:
                    self._go(MANUAL, WHY_MANUAL, now)
            elif self.mode == MODE_HOLD:
                if state != STOPPED:
                    self._go(STOPPED, self.hold_why, now)
            elif state == MANUAL:                # back to following: drive only once the line is seen
                self._go(FOLLOWING if self.found_run >= self._reacquire else STOPPED,
                         WHY_MANUAL_END, now)
            elif state == FOLLOWING:
                if new_frame and not found:
                    self.lost_since_ns = now
                    self._go(LINE_LOST, WHY_LINE_LOST, now)
            elif self.found_run >= self._reacquire:
                self._go(FOLLOWING, WHY_LINE_SEEN, now)
            elif state == LINE_LOST and now - self.lost_since_ns >= self._lost_timeout_ns:
                self._go(STOPPED, WHY_LOST_TIMEOUT, now)
        self._req_arm = self._req_arm and self.state <= READY   # an arm request waits in BOOT/READY only

        state = self.state
        if state == FOLLOWING:
            self.speed_factor = 1.0
            self.hold_curvature = False
        elif state == LINE_LOST:
            self.speed_factor = self._lost_factor
            self.hold_curvature = True
        else:
            self.speed_factor = 0.0
            self.hold_curvature = False
        return act
