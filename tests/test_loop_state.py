"""The vehicle state machine, tick by tick: every transition and what it commands."""
from __future__ import annotations

import threading

import pytest

from firmware import protocol as P
from firmware import vehicle_state as VS
from firmware.config import load_config, replace

MS = 1_000_000


def machine(**loop):
    cfg = load_config()
    cfg = replace(cfg, "loop", **{"auto_arm": False, "line_lost_timeout_s": 0.5,
                                  "line_lost_speed_factor": 0.5, "reacquire_frames": 3, **loop})
    seen = []
    sm = VS.VehicleStateMachine(cfg.loop, on_transition=lambda o, n, w, c, t: seen.append(
        (VS.STATE_NAMES[o], VS.STATE_NAMES[n], VS.WHY_NAMES[w])))
    return sm, seen


class World:
    """This tick's facts; `tick()` advances 10 ms and steps the machine."""

    def __init__(self, sm) -> None:
        self.sm = sm
        self.t = 0
        self.found = True
        self.new_frame = True
        self.camera_ok = True
        self.link_ok = True
        self.booted = True
        self.version_ok = True
        self.mcu_state = P.STATE_DISARMED
        self.mcu_faults = 0

    def tick(self, n: int = 1) -> int:
        acts = 0
        for _ in range(n):
            self.t += 10 * MS
            act = self.sm.step(VS.StepInput(self.t, self.new_frame, self.found, self.camera_ok,
                                            self.link_ok, self.booted, self.version_ok,
                                            self.mcu_state, self.mcu_faults))
            if act & VS.ACT_ARM:
                self.mcu_state = P.STATE_ARMED         # the MCU accepts
            if act & VS.ACT_DISARM and self.mcu_state == P.STATE_ARMED:
                self.mcu_state = P.STATE_DISARMED
            acts |= act
        return acts


def armed_world(**loop):
    sm, seen = machine(**loop)
    w = World(sm)
    w.tick()
    assert sm.state == VS.READY
    sm.request_arm()
    assert w.tick() & VS.ACT_ARM
    w.tick()
    assert sm.state == VS.FOLLOWING
    return sm, seen, w


def test_boot_waits_for_the_mcu_then_ready_and_never_arms_by_itself():
    sm, seen = machine()
    w = World(sm)
    w.booted = False
    w.tick(5)
    assert sm.state == VS.BOOT and sm.speed_factor == 0.0
    w.booted = True
    acts = w.tick(100)
    assert sm.state == VS.READY
    assert not acts & VS.ACT_ARM                       # auto_arm off: a request is needed
    assert seen == [("BOOT", "READY", "booted")]


def test_auto_arm_arms_once_ready():
    sm, seen = machine(auto_arm=True)
    w = World(sm)
    w.tick(200)
    assert sm.state == VS.FOLLOWING
    assert [s[1] for s in seen] == ["READY", "ARMING", "FOLLOWING"]


def test_arm_without_the_line_waits_stopped_then_follows_after_reacquire_frames():
    sm, seen = machine()
    w = World(sm)
    w.found = False
    w.tick()
    sm.request_arm()
    w.tick(2)
    assert sm.state == VS.STOPPED and sm.speed_factor == 0.0
    w.found = True
    w.tick(2)
    assert sm.state == VS.STOPPED                      # 2 < reacquire_frames
    w.tick()
    assert sm.state == VS.FOLLOWING and sm.speed_factor == 1.0


def test_line_lost_holds_curvature_at_reduced_speed_then_stops_then_recovers():
    sm, seen, w = armed_world()
    w.found = False
    w.tick()
    assert sm.state == VS.LINE_LOST
    assert sm.speed_factor == 0.5 and sm.hold_curvature
    w.tick(40)                                         # 0.41 s < 0.5 s
    assert sm.state == VS.LINE_LOST
    w.tick(10)
    assert sm.state == VS.STOPPED and sm.speed_factor == 0.0
    w.found = True
    w.tick(2)
    assert sm.state == VS.STOPPED
    w.tick()
    assert sm.state == VS.FOLLOWING
    names = [s[2] for s in seen]
    assert names[-3:] == ["line lost", "line lost too long", "line seen"]


def test_line_lost_recovers_directly_when_seen_again_in_time():
    sm, seen, w = armed_world()
    w.found = False
    w.tick(5)
    w.found = True
    w.tick(3)
    assert sm.state == VS.FOLLOWING
    assert seen[-1] == ("LINE_LOST", "FOLLOWING", "line seen")


def test_line_lost_counts_frames_not_ticks():
    sm, seen, w = armed_world(reacquire_frames=2)
    w.found = False
    w.tick()
    w.found = True
    w.tick()                                           # one frame with the line
    w.new_frame = False
    w.tick(10)                                         # ticks without a new frame do not count
    assert sm.state == VS.LINE_LOST
    w.new_frame = True
    w.tick()
    assert sm.state == VS.FOLLOWING


@pytest.mark.parametrize("cause,fact", [("camera", "camera_ok"), ("link", "link_ok")])
def test_camera_or_link_loss_faults_with_zero_speed_and_disarm(cause, fact):
    sm, seen, w = armed_world()
    setattr(w, fact, False)
    acts = w.tick()
    assert sm.state == VS.FAULT and sm.speed_factor == 0.0
    assert acts & VS.ACT_DISARM
    assert sm.causes == (VS.CAUSE_CAMERA if cause == "camera" else VS.CAUSE_LINK)
    w.tick(50)
    assert sm.state == VS.FAULT
    setattr(w, fact, True)
    if cause == "link":
        w.booted = False                               # the loop re-boots after a reconnect
        w.tick()
        assert sm.state == VS.BOOT
        w.booted = True
    w.tick()
    assert sm.state == VS.READY                        # never straight back to driving
    assert not w.tick(200) & VS.ACT_ARM


def test_mcu_fault_waits_for_a_clear_request():
    sm, seen, w = armed_world()
    w.mcu_state, w.mcu_faults = P.STATE_FAULT, P.FAULT_COMMAND_TIMEOUT
    w.tick()
    assert sm.state == VS.FAULT and sm.causes == VS.CAUSE_MCU
    assert not w.tick(300) & VS.ACT_CLEAR              # no auto clear without auto_arm
    sm.request_clear()
    assert w.tick() & VS.ACT_CLEAR
    w.mcu_state, w.mcu_faults = P.STATE_DISARMED, 0
    w.tick()
    assert sm.state == VS.READY


def test_auto_arm_clears_mcu_faults_but_never_an_estop():
    sm, seen, w = armed_world(auto_arm=True)
    w.mcu_state, w.mcu_faults = P.STATE_FAULT, P.FAULT_COMMAND_TIMEOUT
    assert any(w.tick() & VS.ACT_CLEAR for _ in range(200))
    w.mcu_state, w.mcu_faults = P.STATE_ESTOP, P.FAULT_ESTOP
    assert not any(w.tick() & VS.ACT_CLEAR for _ in range(300))
    assert sm.state == VS.FAULT


@pytest.mark.parametrize("auto_arm", [False, True])
def test_boot_with_an_mcu_fault_latched_faults_and_a_clear_ends_it(auto_arm):
    """Regression (tests/test_loop_crash.py): after SIGKILL of the program the MCU's watchdog latched
    COMMAND_TIMEOUT; the restarted program stayed in BOOT for good instead of FAULT -> clear -> READY."""
    sm, seen = machine(auto_arm=auto_arm)
    w = World(sm)
    w.mcu_state, w.mcu_faults = P.STATE_FAULT, P.FAULT_COMMAND_TIMEOUT
    acts = w.tick()
    assert sm.state == VS.FAULT and sm.causes == VS.CAUSE_MCU and not acts & VS.ACT_ARM
    if not auto_arm:
        assert not w.tick(300) & VS.ACT_CLEAR          # an operator's clear, as for any MCU fault
        sm.request_clear()
    assert any(w.tick() & VS.ACT_CLEAR for _ in range(300))
    w.mcu_state, w.mcu_faults = P.STATE_DISARMED, 0
    w.tick()
    assert seen[:2] == [("BOOT", "FAULT", "fault"), ("FAULT", "READY", "faults cleared")]


def test_version_mismatch_in_boot_faults_and_never_arms():
    sm, seen = machine(auto_arm=True)
    w = World(sm)
    w.booted, w.version_ok = False, False
    acts = w.tick(300)
    assert sm.state == VS.FAULT and sm.causes & VS.CAUSE_VERSION
    assert not acts & VS.ACT_ARM


def test_disarm_request_and_mcu_disarm_go_ready():
    sm, seen, w = armed_world()
    sm.request_disarm()
    assert w.tick() & VS.ACT_DISARM
    assert sm.state == VS.READY
    sm.request_arm()
    w.tick(2)
    assert sm.state == VS.FOLLOWING
    w.mcu_state = P.STATE_DISARMED                     # someone else disarmed the MCU
    w.tick()
    assert sm.state == VS.READY and seen[-1][2] == "MCU not armed"


def test_arm_refused_times_out_back_to_ready():
    sm, seen = machine()
    w = World(sm)
    w.tick()
    sm.request_arm()
    w.sm.step(VS.StepInput(w.t + 1, True, True, True, True, True, True, P.STATE_DISARMED, 0))
    assert sm.state == VS.ARMING
    for i in range(1, 150):                            # the MCU never arms
        sm.step(VS.StepInput(w.t + i * 10 * MS, True, True, True, True, True, True,
                            P.STATE_DISARMED, 0))
    assert sm.state == VS.READY and seen[-1][2] == "MCU did not arm"


def test_hold_mode_stops_while_armed_and_follow_resumes():
    sm, seen, w = armed_world()
    sm.request_mode("hold")
    w.tick()
    assert sm.state == VS.STOPPED and sm.speed_factor == 0.0
    w.tick(50)
    assert sm.state == VS.STOPPED
    sm.request_mode("follow")
    w.tick()
    assert sm.state == VS.FOLLOWING
    with pytest.raises(ValueError, match="unknown mode 'fly'"):
        sm.request_mode("fly")


def test_requests_from_another_thread_are_taken_by_the_next_tick():
    sm, seen = machine()
    w = World(sm)
    w.tick()
    t = threading.Thread(target=sm.request_arm)
    t.start()
    t.join()
    assert w.tick() & VS.ACT_ARM


def test_ready_disarms_an_mcu_armed_behind_its_back_once_telemetry_had_time():
    sm, seen = machine()
    w = World(sm)
    w.tick()
    w.mcu_state = P.STATE_ARMED                        # armed by someone else (or a lagging DISARM)
    acts = [w.sm.step(VS.StepInput(w.t + i * 10 * MS, True, True, True, True, True, True,
                                   P.STATE_ARMED, 0))
            for i in range(1, 120)]
    n = sum(1 for a in acts if a & VS.ACT_DISARM)
    assert 1 <= n <= 3                                 # re-sent every 0.5 s, not every tick
    assert sm.state == VS.READY


def test_manual_mode_from_any_armed_state_and_back_to_following_only_with_the_line():
    sm, seen, w = armed_world()
    sm.request_mode("manual")
    w.tick()
    assert sm.state == VS.MANUAL and sm.speed_factor == 0.0   # the loop scales the stick itself
    w.found = False
    w.tick(100)                                       # no line: MANUAL is not line following
    assert sm.state == VS.MANUAL
    sm.request_mode("follow")
    w.tick()
    assert sm.state == VS.STOPPED                     # line not seen: standing, not driving blind
    w.found = True
    w.tick(3)
    assert sm.state == VS.FOLLOWING
    sm.request_mode("manual")
    w.tick()
    sm.request_mode("hold")
    w.tick()
    assert sm.state == VS.STOPPED
    assert ("FOLLOWING", "MANUAL", "manual mode") in seen
    assert ("MANUAL", "STOPPED", "manual mode left") in seen


def test_manual_mode_set_before_arming_arms_into_manual_and_a_fault_ends_it():
    sm, seen = machine()
    w = World(sm)
    w.tick()
    sm.request_mode("manual")
    sm.request_arm()
    w.tick(2)
    assert sm.state == VS.MANUAL
    w.camera_ok = False
    assert w.tick() & VS.ACT_DISARM
    assert sm.state == VS.FAULT and sm.mode == VS.MODE_HOLD     # the fault ended MANUAL mode
    w.camera_ok = True
    w.tick()
    assert sm.state == VS.READY
    sm.request_arm()
    w.tick(2)
    assert sm.state == VS.STOPPED                     # re-armed into HOLD, not driving by hand


def test_a_disarm_ends_manual_mode():
    sm, seen, w = armed_world()
    sm.request_mode("manual")
    w.tick()
    sm.request_disarm()
    w.tick()
    assert sm.state == VS.READY and sm.mode == VS.MODE_HOLD


def test_configure_changes_the_line_lost_behaviour_live():
    sm, seen, w = armed_world()
    cfg = replace(load_config(), "loop", line_lost_timeout_s=0.05, line_lost_speed_factor=0.25,
                  reacquire_frames=1)
    sm.configure(cfg.loop)
    w.found = False
    w.tick()
    assert sm.state == VS.LINE_LOST and sm.speed_factor == 0.25
    w.tick(6)
    assert sm.state == VS.STOPPED
    w.found = True
    w.tick()
    assert sm.state == VS.FOLLOWING
