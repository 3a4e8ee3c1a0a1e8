"""The vehicle state machine: what the loop may command, given camera, link, MCU and line.

    BOOT ──HELLO ok, configured──▶ READY ──arm request──▶ ARMING ──MCU ARMED──▶ FOLLOWING / STOPPED
    FOLLOWING ──line gone──▶ LINE_LOST ──line_lost_timeout_s──▶ STOPPED
    LINE_LOST / STOPPED ──line seen reacquire_frames frames──▶ FOLLOWING
    any armed state ──mode MANUAL──▶ MANUAL (ground-station stick) ──mode FOLLOW/HOLD──▶ FOLLOWING / STOPPED
    (leaving the armed states for READY or FAULT turns MANUAL mode into HOLD)
    any armed state ──disarm request / MCU disarmed──▶ READY
    any state but BOOT ──camera lost / link lost / MCU fault / version mismatch──▶ FAULT (zero, DISARM)
    BOOT ──camera lost / version mismatch / booted with an MCU fault latched──▶ FAULT
    FAULT ──causes gone──▶ READY (link loss: ──▶ BOOT, the MCU may have rebooted)

Pure logic, no I/O: `step(StepInput)` takes this tick's facts and returns an action bitmask (ACT_*) the loop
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
ARM_ACCEPTED = (READY, ARMING) + ARMED_STATES    # where an arm request is accepted (a no-op once arming)

CAUSE_CAMERA = 1
CAUSE_LINK = 2
CAUSE_MCU = 4
CAUSE_VERSION = 8
CAUSE_NAMES = {CAUSE_CAMERA: "camera", CAUSE_LINK: "link", CAUSE_MCU: "mcu fault",
               CAUSE_VERSION: "protocol version"}


def cause_names(causes: int) -> tuple[str, ...]:
    """The fault causes set in `causes`, by name (allocates: for readers and the log task)."""
    return tuple(name for bit, name in CAUSE_NAMES.items() if causes & bit)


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

    def step(self, inp: "StepInput") -> int:
        """Advance one tick on this tick's facts; returns ACT_* bits for the loop to send."""
        if inp.new_frame:
            self.found_run = self.found_run + 1 if inp.found else 0
        if self._req_mode >= 0:
            self.mode = self._req_mode
            self._req_mode = -1
        self.causes = _causes(inp)
        act = 0
        if self._req_clear:
            self._req_clear = False
            act |= ACT_CLEAR
        if self.state == BOOT:
            act |= self._in_boot(inp)
        elif self.causes:
            act |= self._faulted(inp)
        else:
            act |= _HANDLERS[self.state](self, inp)
        self._req_arm = self._req_arm and self.state <= READY   # an arm request waits in BOOT/READY only

        self._outputs()
        return act

    def _outputs(self) -> None:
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

    # ---- the transitions: one handler per state (the table _HANDLERS below) ------------------

    def _in_boot(self, inp: "StepInput") -> int:
        # an MCU booted with a latched fault (its watchdog tripped when the previous program was
        # killed) is a FAULT like any other, ended by a clear: waiting in BOOT would never end
        if self.causes & (CAUSE_CAMERA | CAUSE_VERSION) or (inp.booted and self.causes & CAUSE_MCU):
            self._go(FAULT, WHY_FAULT, inp.now)
            self.next_auto_ns = inp.now + _RETRY_NS
            return ACT_DISARM
        if inp.booted and self.causes == 0:
            self._go(READY, WHY_BOOTED, inp.now)
        return 0

    def _faulted(self, inp: "StepInput") -> int:
        """Any state but BOOT with a cause: FAULT (zero, DISARM); in FAULT the bench's auto clear."""
        now = inp.now
        if self.state != FAULT:
            self._go(FAULT, WHY_FAULT, now)
            self.next_auto_ns = now + _RETRY_NS
            return ACT_DISARM
        if self.causes == CAUSE_MCU and self.auto_arm and now >= self.next_auto_ns \
                and not inp.mcu_faults & protocol.FAULT_ESTOP:
            self.next_auto_ns = now + _RETRY_NS
            return ACT_CLEAR                     # bench / simulator: clear what is not an e-stop
        return 0

    def _fault_gone(self, inp: "StepInput") -> int:
        if not inp.booted:
            self._go(BOOT, WHY_RELINK, inp.now)
        else:
            self._go(READY, WHY_FAULT_CLEAR, inp.now)
            self.next_auto_ns = inp.now + _RETRY_NS
        return 0

    def _ready(self, inp: "StepInput") -> int:
        now = inp.now
        if self._req_disarm:
            self._req_disarm = False
            self._req_arm = False
        if inp.mcu_state == protocol.STATE_ARMED and now - self.entered_ns > _SETTLE_NS:
            self.entered_ns = now                # (telemetry lags a DISARM we just sent: wait)
            return ACT_DISARM                    # nobody armed it through us: not ours to drive
        if self._req_arm or (self.auto_arm and now >= self.next_auto_ns):
            self._req_arm = False
            self.arm_deadline_ns = now + _ARM_TIMEOUT_NS
            self._go(ARMING, WHY_ARM_REQ, now)
            return ACT_ARM
        return 0

    def _arming(self, inp: "StepInput") -> int:
        now = inp.now
        if self._req_disarm:
            self._req_disarm = False
            self._go(READY, WHY_DISARM_REQ, now)
            return ACT_DISARM
        if inp.mcu_state == protocol.STATE_ARMED:
            if self.mode == MODE_MANUAL:
                self._go(MANUAL, WHY_MANUAL, now)
            elif self.found_run >= self._reacquire and self.mode == MODE_FOLLOW:
                self._go(FOLLOWING, WHY_MCU_ARMED, now)
            else:
                self._go(STOPPED, WHY_MCU_ARMED, now)
        elif now >= self.arm_deadline_ns:
            self.next_auto_ns = now + _RETRY_NS
            self._go(READY, WHY_ARM_TIMEOUT, now)
        return 0

    def _armed(self, inp: "StepInput") -> int:
        """FOLLOWING, LINE_LOST, STOPPED, MANUAL: disarm, MCU gone, the mode, the line."""
        now = inp.now
        state = self.state
        if self._req_disarm:
            self._req_disarm = False
            self._go(READY, WHY_DISARM_REQ, now)
            return ACT_DISARM
        if inp.mcu_state != protocol.STATE_ARMED:
            self.next_auto_ns = now + _RETRY_NS
            self._go(READY, WHY_MCU_DISARMED, now)
        elif self.mode == MODE_MANUAL:
            if state != MANUAL:
                self._go(MANUAL, WHY_MANUAL, now)
        elif self.mode == MODE_HOLD:
            if state != STOPPED:
                self._go(STOPPED, self.hold_why, now)
        elif state == MANUAL:                    # back to following: drive only once the line is seen
            self._go(FOLLOWING if self.found_run >= self._reacquire else STOPPED,
                     WHY_MANUAL_END, now)
        elif state == FOLLOWING:
            if inp.new_frame and not inp.found:
                self.lost_since_ns = now
                self._go(LINE_LOST, WHY_LINE_LOST, now)
        elif self.found_run >= self._reacquire:
            self._go(FOLLOWING, WHY_LINE_SEEN, now)
        elif state == LINE_LOST and now - self.lost_since_ns >= self._lost_timeout_ns:
            self._go(STOPPED, WHY_LOST_TIMEOUT, now)
        return 0


class StepInput:
    """This tick's facts for `VehicleStateMachine.step` (the loop fills one record every tick)."""

    __slots__ = ("now", "new_frame", "found", "camera_ok", "link_ok", "booted", "version_ok",
                 "mcu_state", "mcu_faults")

    def __init__(self, now: int = 0, new_frame: bool = False, found: bool = False,
                 camera_ok: bool = True, link_ok: bool = True, booted: bool = True,
                 version_ok: bool = True, mcu_state: int = 0, mcu_faults: int = 0) -> None:
        self.now = now
        self.new_frame = new_frame
        self.found = found
        self.camera_ok = camera_ok
        self.link_ok = link_ok
        self.booted = booted
        self.version_ok = version_ok
        self.mcu_state = mcu_state
        self.mcu_faults = mcu_faults


def _causes(inp: StepInput) -> int:
    """The fault causes this tick (an MCU fault counts only on a booted, live link)."""
    causes = 0
    if not inp.camera_ok:
        causes |= CAUSE_CAMERA
    if not inp.link_ok:
        causes |= CAUSE_LINK
    if not inp.version_ok:
        causes |= CAUSE_VERSION
    elif inp.booted and inp.link_ok and (inp.mcu_faults or inp.mcu_state == protocol.STATE_FAULT
                                         or inp.mcu_state == protocol.STATE_ESTOP):
        causes |= CAUSE_MCU
    return causes


# state -> its handler when no fault cause is present (BOOT and faults are handled before)
_HANDLERS = {
    READY: VehicleStateMachine._ready,
    ARMING: VehicleStateMachine._arming,
    FAULT: VehicleStateMachine._fault_gone,
    FOLLOWING: VehicleStateMachine._armed,
    LINE_LOST: VehicleStateMachine._armed,
    STOPPED: VehicleStateMachine._armed,
    MANUAL: VehicleStateMachine._armed,
}
