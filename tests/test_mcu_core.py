"""The MCU program's portable core (mcu/motor_ctrl.c, control.c, params.c, protocol.c) through ctypes.

The core is compiled with the test board (mcu/board/testlib.c) into a shared library: a virtual
clock, fake encoders and battery, captured UART output. Frames are built and read with the Python
codec (firmware/protocol/), so both implementations meet here too.
"""
from __future__ import annotations

import ctypes
import math
import os

import pytest

from firmware import protocol as P
from tests.hil_sim.mcu_runner import build, build_id

ST_DISARMED, ST_ARMED, ST_STOPPING, ST_FAULT, ST_ESTOP = range(5)
# "lib-asan" runs the same tests on the ASan/UBSan build (tests/test_mcu_core_asan.py sets it)
LIB_TARGET = os.environ.get("AINS_MCU_CORE_LIB", "lib")


class Core:
    """The C core with its fake hardware; one instance per test (the library's state is global)."""

    def __init__(self) -> None:
        lib = ctypes.CDLL(str(build(LIB_TARGET)))
        lib.mc_speed_cmd.restype = ctypes.c_float
        lib.mc_wheel_target.restype = ctypes.c_float
        lib.mc_wheel_target.argtypes = [ctypes.c_uint8]
        lib.mc_faults.restype = ctypes.c_uint16
        lib.mc_state.restype = ctypes.c_uint8
        lib.tb_out.restype = ctypes.c_int16
        lib.tb_set_time_us.argtypes = [ctypes.c_uint64]
        lib.tb_time_us.restype = ctypes.c_uint64
        lib.tb_tx_take.restype = ctypes.c_size_t
        lib.tb_rx_push.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
        lib.tb_set_iwdg_boot.argtypes = [ctypes.c_bool]
        lib.tb_set_battery.argtypes = [ctypes.c_uint16]
        lib.tb_set_encoders.argtypes = [ctypes.c_int32, ctypes.c_int32]
        for name, args in (("ctl_ramp", [ctypes.c_float] * 5),
                           ("ctl_steer_deg", [ctypes.c_float] * 3),
                           ("ctl_servo_us", [ctypes.c_float] * 5),
                           ("ctl_esc_us", [ctypes.c_float] * 3),
                           ("ctl_deadband", [ctypes.c_float] * 2)):
            getattr(lib, name).argtypes = args
        lib.ctl_ramp.restype = ctypes.c_float
        lib.ctl_steer_deg.restype = ctypes.c_float
        lib.ctl_servo_us.restype = ctypes.c_int16
        lib.ctl_esc_us.restype = ctypes.c_int16
        lib.ctl_deadband.restype = ctypes.c_int16
        lib.ctl_mix_diff.argtypes = [ctypes.c_float] * 3 + [ctypes.POINTER(ctypes.c_float)] * 2
        lib.ctl_pi_step.argtypes = [ctypes.c_void_p] + [ctypes.c_float] * 6
        lib.ctl_pi_step.restype = ctypes.c_float
        self.lib = lib
        self.seq = 0
        self.dec = P.Decoder()

    def boot(self, drive: int = 0, iwdg: bool = False) -> list:
        self.lib.tb_reset()
        self.lib.tb_set_iwdg_boot(iwdg)
        self.lib.mc_init(0, drive)
        self.seq = 0
        self.dec = P.Decoder()
        return self.frames()

    def send(self, msg_type: int, payload: bytes = b"", seq: int | None = None) -> None:
        if seq is None:
            self.seq = (self.seq + 1) & 0xFFFF
            seq = self.seq
        data = P.frame_bytes(msg_type, seq, payload)
        self.lib.tb_rx_push(data, len(data))

    def setpoint(self, speed: int, curvature: int = 0, seq: int | None = None) -> None:
        self.send(P.SETPOINT, P.setpoint_payload(speed, curvature), seq)

    def hold(self, speed: int, ms: int, curvature: int = 0) -> None:
        """Send a fresh setpoint every 10 ms for `ms` milliseconds."""
        for t in range(0, ms, 10):
            self.setpoint(speed, curvature)
            self.run(min(10, ms - t))

    def push_raw(self, data: bytes) -> None:
        self.lib.tb_rx_push(data, len(data))

    def run(self, ms: int) -> None:
        self.lib.tb_run_ms(ms)

    def frames(self) -> list[tuple[int, int, bytes]]:
        buf = ctypes.create_string_buffer(65536)
        out = []
        while True:
            n = self.lib.tb_tx_take(buf, len(buf))
            if n == 0:
                return out
            out += [(f.type, f.seq, bytes(f.payload)) for f in self.dec.feed(buf.raw[:n])]

    def telemetry(self) -> P.Telemetry:
        """Run one telemetry period and return the newest TELEMETRY."""
        self.run(20)
        tel = [f for f in self.frames() if f[0] == P.TELEMETRY]
        assert tel, "no telemetry within 20 ms"
        return P.Telemetry().decode(tel[-1][2])

    def param(self, pid: int, value: float | None = None) -> P.ParamAck:
        if value is None:
            self.send(P.PARAM_GET, P.param_get_payload(pid))
        else:
            self.send(P.PARAM_SET, P.param_set_payload(pid, value))
        sent = self.seq
        self.run(1)
        acks = [f for f in self.frames() if f[0] == P.PARAM_ACK]
        assert len(acks) == 1
        ack = P.ParamAck().decode(acks[0][2], acks[0][1])
        assert ack.seq == sent, "PARAM_ACK must echo the request's seq"
        return ack

    @property
    def state(self) -> int:
        return self.lib.mc_state()

    @property
    def faults(self) -> int:
        return self.lib.mc_faults()

    @property
    def v_cmd(self) -> float:
        return self.lib.mc_speed_cmd()

    def outputs(self) -> tuple[int, int]:
        return self.lib.tb_out(0), self.lib.tb_out(1)

    def arm(self) -> None:
        self.send(P.ARM)
        self.run(1)
        assert self.state == ST_ARMED


@pytest.fixture
def core() -> Core:
    c = Core()
    c.boot()
    return c


# ---- boot and HELLO --------------------------------------------------------------------------

def test_boots_disarmed_and_says_hello(core):
    frames = core.boot()
    assert core.state == ST_DISARMED and core.faults == 0
    assert core.outputs() == (0, 0)
    hello = [f for f in frames if f[0] == P.HELLO]
    assert len(hello) == 1
    h = P.Hello().decode(hello[0][2])
    assert h.protocol_version == P.PROTOCOL_VERSION
    assert h.build_id == build_id("host") != 0
    assert (h.board, h.drive_type) == (0, 0)
    core.send(P.HELLO_REQUEST)
    core.run(1)
    assert [f[0] for f in core.frames()].count(P.HELLO) == 1


def test_param_ack_echoes_the_request_seq_and_uses_no_mcu_seq(core):
    """docs/protocol.md: HELLO, TELEMETRY and FAULT share one counter; PARAM_ACK does not advance it."""
    core.run(25)
    core.send(P.PARAM_GET, P.param_get_payload(P.P_ACCEL), seq=40000)
    core.send(P.PARAM_SET, P.param_set_payload(P.P_ACCEL, 2500.0), seq=40001)
    core.run(1)
    core.send(P.ESTOP)
    core.run(45)
    frames = [f for f in core.frames() if f[0] in (P.TELEMETRY, P.PARAM_ACK, P.FAULT, P.HELLO)]
    acks = [f[1] for f in frames if f[0] == P.PARAM_ACK]
    own = [f[1] for f in frames if f[0] != P.PARAM_ACK]
    assert acks == [40000, 40001]
    assert len(own) >= 3 and own == list(range(own[0], own[0] + len(own)))


def test_setpoints_while_disarmed_do_nothing(core):
    for i in range(5):
        core.setpoint(800)
        core.run(10)
    tel = core.telemetry()
    assert tel.state == ST_DISARMED and (tel.out_a, tel.out_b) == (0, 0)
    assert tel.stale_seq == 0 and tel.frames_ok == 5
    assert core.v_cmd == 0.0


# ---- state machine ---------------------------------------------------------------------------

def reach(core: Core, state: int) -> None:
    """Drive the core into `state` from boot."""
    core.boot()
    if state == ST_DISARMED:
        return
    if state == ST_ESTOP:
        core.send(P.ESTOP)
        core.run(1)
        return
    core.arm()
    core.hold(1500, 600)               # up to speed (3 mm/s per ms)
    if state == ST_ARMED:
        return
    core.run(300)                      # watchdog trips at 250 ms: STOPPING for 1500/6 = 250 ms
    if state == ST_STOPPING:
        assert core.state == ST_STOPPING
        return
    core.run(300)
    assert core.state == ST_FAULT


@pytest.mark.parametrize("state", [ST_DISARMED, ST_ARMED, ST_STOPPING, ST_FAULT, ST_ESTOP])
def test_estop_from_every_state_latches_with_zero_outputs(core, state):
    reach(core, state)
    assert core.state == state
    core.frames()
    core.send(P.ESTOP)
    core.lib.mc_poll()                 # handled on receipt, before the next tick
    assert core.state == ST_ESTOP
    assert core.outputs() == (0, 0) and core.v_cmd == 0.0
    assert core.faults & P.FAULT_ESTOP
    ev = [P.FaultEvent().decode(f[2]) for f in core.frames() if f[0] == P.FAULT]
    assert ev and ev[-1].fault == P.FAULT_ESTOP and ev[-1].state == ST_ESTOP
    # latched: ARM, DISARM, setpoints do not leave ESTOP
    for t in (P.ARM, P.DISARM):
        core.send(t)
        core.run(5)
        assert core.state == ST_ESTOP
    core.setpoint(500)
    core.run(50)
    assert core.state == ST_ESTOP and core.outputs() == (0, 0)
    core.send(P.CLEAR_FAULTS)
    core.run(1)
    assert core.state == ST_DISARMED and core.faults == 0
    core.arm()


def test_arm_refused_with_latched_fault_until_cleared(core):
    reach(core, ST_FAULT)
    assert core.faults == P.FAULT_COMMAND_TIMEOUT
    refused = core.lib.mc_refused()
    core.send(P.ARM)
    core.run(5)
    assert core.state == ST_FAULT and core.lib.mc_refused() == refused + 1
    core.send(P.CLEAR_FAULTS)
    core.run(1)
    assert core.state == ST_DISARMED and core.faults == 0
    core.arm()


def test_arm_only_from_disarmed(core):
    core.arm()
    refused = core.lib.mc_refused()
    core.send(P.ARM)                    # already armed: refused, stays armed
    core.run(1)
    assert core.state == ST_ARMED and core.lib.mc_refused() == refused + 1


def test_iwdg_reset_boot_latches_until_cleared(core):
    frames = core.boot(iwdg=True)
    assert core.state == ST_FAULT and core.faults == P.FAULT_IWDG_RESET
    assert any(f[0] == P.FAULT for f in frames)
    tel = core.telemetry()
    assert tel.flags & P.TELEM_FLAG_IWDG_BOOT
    core.send(P.ARM)
    core.run(1)
    assert core.state == ST_FAULT
    core.send(P.CLEAR_FAULTS)
    core.run(1)
    assert core.state == ST_DISARMED
    assert not core.telemetry().flags & P.TELEM_FLAG_IWDG_BOOT
    core.arm()


def test_clear_faults_keeps_a_fault_whose_cause_remains(core):
    assert core.param(P.P_UNDERVOLTAGE_MV, 11000).status == P.ACK_OK
    core.lib.tb_set_battery(10500)
    core.run(49)
    assert core.state == ST_DISARMED           # debounced: 50 ticks below the limit
    core.run(1)
    assert core.state == ST_FAULT and core.faults == P.FAULT_UNDERVOLTAGE
    core.send(P.CLEAR_FAULTS)
    core.run(1)
    assert core.state == ST_FAULT               # still low
    core.lib.tb_set_battery(12000)
    core.run(1)
    core.send(P.CLEAR_FAULTS)
    core.run(1)
    assert core.state == ST_DISARMED and core.faults == 0


def test_undervoltage_while_armed_ramps_down_then_faults(core):
    core.param(P.P_UNDERVOLTAGE_MV, 11000)
    core.arm()
    for _ in range(30):
        core.setpoint(900)
        core.run(10)
    core.lib.tb_set_battery(10000)
    for _ in range(5):
        core.setpoint(900)
        core.run(10)
    assert core.state == ST_STOPPING and core.faults & P.FAULT_UNDERVOLTAGE
    core.run(200)
    assert core.state == ST_FAULT and core.outputs() == (0, 0)


def test_disarm_ramps_at_decel_to_disarmed_without_fault(core):
    core.arm()
    core.hold(1000, 334)
    assert core.v_cmd == pytest.approx(1000)
    core.send(P.DISARM)
    core.run(1)
    assert core.state == ST_STOPPING and core.v_cmd == pytest.approx(995, abs=0.01)
    core.run(198)
    assert core.state == ST_STOPPING and core.v_cmd == pytest.approx(5, abs=0.05)
    core.run(1)
    assert core.state == ST_DISARMED and core.faults == 0 and core.outputs() == (0, 0)


def test_bootloader_only_when_disarmed_with_magic(core):
    core.send(P.ENTER_BOOTLOADER, P.bootloader_payload(0x12345678))
    core.run(1)
    assert core.lib.tb_bootloader_calls() == 0 and core.lib.mc_refused() == 1
    core.arm()
    core.send(P.ENTER_BOOTLOADER, P.bootloader_payload())
    core.run(1)
    assert core.lib.tb_bootloader_calls() == 0 and core.lib.mc_refused() == 2
    core.boot()
    core.send(P.ENTER_BOOTLOADER, P.bootloader_payload())
    core.run(1)
    assert core.lib.tb_bootloader_calls() == 1


# ---- command watchdog on the virtual clock ---------------------------------------------------

def first_tick_in(core: Core, state: int, limit: int) -> int:
    for i in range(1, limit + 1):
        core.run(1)
        if core.state == state:
            return i
    raise AssertionError("state %d not reached in %d ms" % (state, limit))


@pytest.mark.parametrize("timeout", [50, 250, 1000])
def test_watchdog_trips_exactly_at_timeout(core, timeout):
    assert core.param(P.P_CMD_TIMEOUT_MS, timeout).status == P.ACK_OK
    core.arm()
    core.setpoint(0)
    core.run(1)                                  # the setpoint is taken at this tick (t0)
    trips = first_tick_in(core, ST_FAULT, timeout + 5)
    # speed is 0, so STOPPING ends in the same tick: FAULT at t0 + timeout, within timeout + 1 tick
    assert trips == timeout
    assert core.faults == P.FAULT_COMMAND_TIMEOUT
    tel = core.telemetry()
    assert tel.watchdog_trips == 1


def test_watchdog_fed_only_by_fresh_setpoints(core):
    core.arm()
    core.setpoint(0, seq=100)
    core.run(1)
    stale = 0
    for i in range(24):                          # 240 ms of everything but a fresh setpoint
        core.setpoint(0, seq=100)                # duplicate
        core.setpoint(0, seq=90)                 # older
        core.setpoint(0, seq=100 - 0x8000 + 1)   # far behind (serial arithmetic)
        stale += 3
        core.send(P.PARAM_GET, P.param_get_payload(P.P_ACCEL), seq=100)
        core.send(P.HELLO_REQUEST, seq=100)
        core.send(P.PARAM_SET, P.param_set_payload(P.P_ACCEL, 3000), seq=100)
        core.run(10)
    assert core.state == ST_ARMED
    assert first_tick_in(core, ST_FAULT, 20) == 10   # t0 + 250 exactly
    tel = core.telemetry()
    assert tel.stale_seq == stale and tel.last_seq == 100


def test_fresh_setpoints_keep_it_armed_across_seq_wrap(core):
    core.arm()
    seq = 65500
    for _ in range(100):                          # 2 s, wrapping 65535 -> 0
        core.setpoint(200, seq=seq)
        seq = (seq + 1) & 0xFFFF
        core.run(20)
        assert core.state == ST_ARMED
    tel = core.telemetry()
    assert tel.stale_seq == 0 and tel.last_seq == (seq - 1) & 0xFFFF
    assert tel.flags == 0                         # no fresh setpoint in the last period


def test_first_setpoint_after_arm_is_fresh_and_flag_reports_feeding(core):
    core.arm()
    core.setpoint(0, seq=500)
    core.run(1)
    core.send(P.DISARM)
    core.run(1)
    core.send(P.ARM)
    core.run(1)
    core.setpoint(0, seq=10)                      # older than 500, but first after ARM
    core.run(1)
    core.frames()
    core.setpoint(0, seq=11)
    tel = core.telemetry()
    assert tel.stale_seq == 0 and tel.last_seq == 11
    assert tel.flags & P.TELEM_FLAG_WATCHDOG_FED


def test_iwdg_kicked_once_per_tick_only(core):
    kicks = core.lib.tb_iwdg_kicks()
    for _ in range(10):
        core.lib.mc_poll()
    assert core.lib.tb_iwdg_kicks() == kicks
    core.run(37)
    assert core.lib.tb_iwdg_kicks() == kicks + 37


# ---- acceleration limits ---------------------------------------------------------------------

def test_accel_and_decel_limits(core):
    core.arm()
    core.setpoint(1000)
    core.run(1)
    assert core.v_cmd == pytest.approx(3.0)       # 3000 mm/s^2 -> 3 mm/s per tick
    core.hold(1000, 99)
    assert core.v_cmd == pytest.approx(300.0, abs=0.01)
    core.hold(1000, 300)
    assert core.v_cmd == pytest.approx(1000.0)
    core.hold(-1000, 100)                         # reversing: decelerate to 0, then accelerate
    assert core.v_cmd == pytest.approx(500.0, abs=0.01)   # 5 mm/s per tick
    core.hold(-1000, 100)
    assert core.v_cmd == 0.0                      # stops at zero before reversing
    core.hold(-1000, 100)
    assert core.v_cmd == pytest.approx(-300.0, abs=0.1)
    assert core.param(P.P_ACCEL, 1000).status == P.ACK_OK   # may change while armed; 1 tick
    assert core.v_cmd == pytest.approx(-301.0, abs=0.1)
    core.hold(-1000, 10)
    assert core.v_cmd == pytest.approx(-311.0, abs=0.1)


def test_speed_clamped_to_max_speed(core):
    core.param(P.P_MAX_SPEED_MM_S, 400)
    core.arm()
    for _ in range(50):
        core.setpoint(3000)
        core.run(10)
    assert core.v_cmd == pytest.approx(400.0)


def test_failsafe_ramp_after_timeout(core):
    core.arm()
    core.setpoint(1200)
    core.run(1)
    for _ in range(40):
        core.setpoint(1200)
        core.run(10)
    t_last = core.lib.tb_time_us() // 1000
    core.setpoint(1200)
    core.run(1)                                    # last fresh setpoint taken at t_last + 1
    assert core.v_cmd == pytest.approx(1200.0)
    core.run(249)
    assert core.state == ST_ARMED
    core.run(1)
    assert core.state == ST_STOPPING and core.v_cmd == pytest.approx(1194.0, abs=0.01)
    ticks = first_tick_in(core, ST_FAULT, 400)
    assert ticks == math.ceil(1194 / 6)            # 6000 mm/s^2 failsafe decel
    assert core.outputs() == (0, 0) and core.v_cmd == 0.0
    assert core.lib.tb_time_us() // 1000 - t_last == 1 + 250 + ticks


def test_state_table_rows_the_doc_spells_out(core):
    """docs/protocol.md "MCU states": the watchdog runs from ARM without any setpoint; DISARM is
    ignored during the failsafe ramp; undervoltage while DISARMED goes to FAULT."""
    core.arm()
    assert first_tick_in(core, ST_FAULT, 300) == 250   # ARM alone: tripped cmd_timeout_ms later
    assert core.faults == P.FAULT_COMMAND_TIMEOUT
    core.send(P.CLEAR_FAULTS)
    core.arm()
    for _ in range(30):
        core.setpoint(1200)
        core.run(10)
    first_tick_in(core, ST_STOPPING, 300)              # no more setpoints: the failsafe ramp
    core.send(P.DISARM)
    core.run(1)
    assert core.state == ST_STOPPING
    first_tick_in(core, ST_FAULT, 400)                 # it still ends in FAULT, not DISARMED
    core.send(P.CLEAR_FAULTS)
    core.run(1)
    assert core.state == ST_DISARMED
    core.param(P.P_UNDERVOLTAGE_MV, 11000)
    core.lib.tb_set_battery(10000)
    first_tick_in(core, ST_FAULT, 1000)
    assert core.faults == P.FAULT_UNDERVOLTAGE and core.outputs() == (0, 0)


def test_ramp_function():
    c = Core()
    r = c.lib.ctl_ramp
    assert r(0, 100, 1000, 2000, 0.001) == pytest.approx(1.0)
    assert r(50, 0, 1000, 2000, 0.001) == pytest.approx(48.0)
    assert r(1, -100, 1000, 2000, 0.001) == 0.0        # crossing zero stops at zero first
    assert r(-50, 0, 1000, 2000, 0.001) == pytest.approx(-48.0)
    assert r(0, -100, 1000, 2000, 0.001) == pytest.approx(-1.0)
    assert r(99.5, 100, 1000, 2000, 0.001) == 100.0


# ---- mixers ----------------------------------------------------------------------------------

def test_differential_mixer():
    c = Core()
    left, right = ctypes.c_float(), ctypes.c_float()
    c.lib.ctl_mix_diff(1000.0, 1e-3, 140.0, ctypes.byref(left), ctypes.byref(right))   # 1/m left turn
    assert (left.value, right.value) == (pytest.approx(930.0), pytest.approx(1070.0))
    c.lib.ctl_mix_diff(500.0, -2e-3, 200.0, ctypes.byref(left), ctypes.byref(right))
    assert (left.value, right.value) == (pytest.approx(600.0), pytest.approx(400.0))


def test_differential_turn_through_the_core(core):
    core.arm()
    for _ in range(40):
        core.setpoint(600, 2000)                  # 2 /m left: left wheel 600(1-0.14), right 600(1+0.14)
        core.run(10)
    a, b = core.outputs()
    assert 0 < a < b                               # encoders stand still: both integrate, right faster


def wheel_targets(core: Core) -> tuple[float, float]:
    return core.lib.mc_wheel_target(0), core.lib.mc_wheel_target(1)


def test_differential_curvature_step_is_rate_limited(core):
    core.arm()
    core.hold(1000, 400)                           # 3 mm/s per ms: at 1000 mm/s after 334 ms
    assert wheel_targets(core) == (pytest.approx(1000.0), pytest.approx(1000.0))
    core.setpoint(1000, 20000)                     # 20 /m: unlimited, left -400, right 2400 mm/s
    core.run(1)
    left, right = wheel_targets(core)
    assert left == pytest.approx(995.0, abs=0.01)  # decel 5000 mm/s^2: 5 mm/s in one tick
    assert right == pytest.approx(1003.0, abs=0.01)    # accel 3000 mm/s^2: 3 mm/s
    prev = (left, right)
    for _ in range(100):
        core.setpoint(1000, 20000)
        core.run(1)
        left, right = wheel_targets(core)
        assert prev[0] - 5.001 <= left <= prev[0] and prev[1] <= right <= prev[1] + 3.001
        prev = (left, right)
    assert left > 0                                # the inner wheel has not reversed yet


def test_differential_wheels_capped_at_max_speed(core):
    assert core.param(P.P_MAX_SPEED_MM_S, 1500).status == P.ACK_OK
    core.arm()
    core.hold(1500, 3000, curvature=5000)          # 5 /m: unscaled left 975, right 2025 mm/s
    left, right = wheel_targets(core)
    assert right == pytest.approx(1500.0, abs=0.01)        # the outer wheel at max_speed
    assert left == pytest.approx(1500.0 * 0.65 / 1.35, abs=0.01)   # same curvature, v scaled
    core.hold(-1500, 3000, curvature=-5000)        # reverse, turning right: left is the outer wheel
    left, right = wheel_targets(core)
    assert left == pytest.approx(-1500.0, abs=0.01)
    assert max(abs(left), abs(right)) <= 1500.0


def test_ackermann_mixer_and_pulses():
    c = Core()
    assert c.lib.ctl_steer_deg(1e-3, 160.0, 30.0) == pytest.approx(math.degrees(math.atan(0.16)), abs=1e-3)
    assert c.lib.ctl_steer_deg(-1.0, 160.0, 30.0) == pytest.approx(-30.0)
    assert c.lib.ctl_servo_us(0.0, 30.0, 1000.0, 2000.0, 0.0) == 1500
    assert c.lib.ctl_servo_us(30.0, 30.0, 1000.0, 2000.0, 0.0) == 1000      # full left = servo_min
    assert c.lib.ctl_servo_us(-15.0, 30.0, 1000.0, 2000.0, 20.0) == 1770
    assert c.lib.ctl_servo_us(-30.0, 30.0, 1000.0, 2000.0, 100.0) == 2000   # clamped to servo_max
    assert c.lib.ctl_esc_us(0.0, 2500.0, 60.0) == 1500
    assert c.lib.ctl_esc_us(1250.0, 2500.0, 60.0) == 1500 + 250 + 30
    assert c.lib.ctl_esc_us(-2500.0, 2500.0, 60.0) == 1000


def test_ackermann_through_the_core(core):
    core.boot(drive=P.DRIVE_ACKERMANN)
    assert core.outputs() == (0, 0)                # disarmed: no pulses at all
    core.arm()
    assert core.lib.tb_out_config() == 1
    for _ in range(50):
        core.setpoint(1250, 1000)
        core.run(10)
    servo, esc = core.outputs()
    assert servo == round(1500 - math.degrees(math.atan(0.16)) / 30 * 500)
    assert esc == 1500 + 250 + 30
    tel = core.telemetry()
    assert (tel.out_a, tel.out_b) == (servo, esc)
    core.send(P.ESTOP)
    core.run(1)
    assert core.outputs() == (0, 0)


def test_encoder_counts_wrapping_past_int32_read_the_right_speed(core):
    # left counts up through INT32_MAX -> INT32_MIN, right counts down through INT32_MIN -> INT32_MAX,
    # both at 4 ticks per ms = 1000 mm/s at 4000 ticks/m; the wrap lies inside the 20 ms window
    def wrap(x: int) -> int:
        return (x + 2**31) % 2**32 - 2**31

    a0, b0 = 2**31 - 1 - 4 * 50, -2**31 + 4 * 50
    core.lib.tb_set_encoders(a0, b0)
    core.boot()
    core.lib.tb_set_encoders(a0, b0)
    core.run(25)                                   # standing: speed window full of a0/b0
    core.frames()
    speeds = []
    for k in range(1, 101):
        core.lib.tb_set_encoders(wrap(a0 + 4 * k), wrap(b0 - 4 * k))
        core.run(1)
        speeds += [(k, P.Telemetry().decode(f[2])) for f in core.frames() if f[0] == P.TELEMETRY]
    crossed = [(k, t) for k, t in speeds if 50 < k <= 70]       # windows that span the wrap
    assert crossed
    for k, t in speeds:
        if k >= 20:                                # the window holds moving samples only
            assert (t.wheel_left_mm_s, t.wheel_right_mm_s) == (1000, -1000), (k, t)


# ---- wheel-speed PI, dead-band ---------------------------------------------------------------

class Wheel:
    """DC motor + wheel: first-order speed response to duty beyond a static dead-band."""

    def __init__(self, max_mm_s=3000.0, deadband=50.0, tau_s=0.05, ticks_per_mm=4.0):
        self.v = 0.0
        self.pos_mm = 0.0
        self.max, self.db, self.tau, self.tpm = max_mm_s, deadband, tau_s, ticks_per_mm

    def step(self, duty: float, dt: float = 0.001) -> int:
        eff = math.copysign(max(0.0, abs(duty) - self.db), duty) / (1000.0 - self.db)
        self.v += (eff * self.max - self.v) * dt / self.tau
        self.pos_mm += self.v * dt
        return int(self.pos_mm * self.tpm)


def drive(core: Core, wheels, speed: int, curvature: int, ms: int, log=None) -> None:
    for t in range(ms):
        if t % 10 == 0:
            core.setpoint(speed, curvature)
        a, b = core.outputs()
        core.lib.tb_set_encoders(wheels[0].step(a), wheels[1].step(b))
        core.run(1)
        if log is not None:
            log.append((wheels[0].v, wheels[1].v, a, b))


def test_pi_converges_on_a_wheel_model(core):
    core.arm()
    wheels = [Wheel(), Wheel(max_mm_s=2500.0, deadband=80.0)]     # two unequal motors
    drive(core, wheels, 800, 1000, 1500)                          # 1 /m left: targets 744 / 856
    want = (800 * (1 - 0.07), 800 * (1 + 0.07))
    for w, target in zip(wheels, want):
        assert w.v == pytest.approx(target, rel=0.03)
    tel = P.Telemetry().decode([f for f in core.frames() if f[0] == P.TELEMETRY][-1][2])
    assert tel.wheel_left_mm_s == pytest.approx(want[0], rel=0.05)
    assert tel.wheel_right_mm_s == pytest.approx(want[1], rel=0.05)


def test_pi_anti_windup_recovers_quickly(core):
    core.param(P.P_MAX_SPEED_MM_S, 5000)
    core.arm()
    wheels = [Wheel(max_mm_s=1500.0), Wheel(max_mm_s=1500.0)]
    log = []
    drive(core, wheels, 4000, 0, 3000)                            # unreachable: saturated for seconds
    assert core.outputs()[0] == 1000
    drive(core, wheels, 800, 0, 1500, log)                        # decel ramp 5 mm/s per ms
    # the command falls below what the wheel can do after (4000-1500)/5 = 500 ms; without
    # anti-windup the integrator (seconds of 2500 mm/s error) would hold full duty far longer
    first_unsat = next(i for i, r in enumerate(log) if r[2] < 1000)
    assert first_unsat < 560
    assert wheels[0].v == pytest.approx(800, rel=0.03)


def test_pi_step_function_anti_windup():
    c = Core()
    pi = ctypes.c_float(0.0)
    for _ in range(5000):
        u = c.lib.ctl_pi_step(ctypes.byref(pi), 2000.0, 0.0, 0.8, 8.0, 0.001, 940.0)
    assert u == pytest.approx(940.0)
    assert pi.value <= 940.0
    u = c.lib.ctl_pi_step(ctypes.byref(pi), 0.0, 1500.0, 0.8, 8.0, 0.001, 940.0)
    assert u < 0                                   # out of saturation at once on the error's sign change


def test_deadband_function():
    c = Core()
    db = c.lib.ctl_deadband
    assert db(0.0, 60.0) == 0
    assert db(0.3, 60.0) == 0 and db(-0.4, 60.0) == 0
    assert db(1.0, 60.0) == 61 and db(-1.0, 60.0) == -61
    assert db(500.0, 60.0) == 560
    assert db(990.0, 60.0) == 1000 and db(-2000.0, 60.0) == -1000
    assert db(100.0, 0.0) == 100


def test_deadband_param_reaches_the_outputs(core):
    core.param(P.P_DEADBAND_PERMILLE, 200)
    core.param(P.P_WHEEL_KI, 0)
    core.arm()
    core.setpoint(10)
    core.run(4)                                    # v_cmd 3 then 6 then 9 then 10 mm/s
    a, b = core.outputs()
    assert a == b == 200 + round(0.8 * 10)         # kp * 10 mm/s + dead-band, encoders still
    core.setpoint(0)
    core.run(3)
    assert core.outputs() == (0, 0)                # standing still on purpose: no dead-band creep


# ---- parameters ------------------------------------------------------------------------------

def test_param_defaults_match_the_table(core):
    for pid, default in ((P.P_CMD_TIMEOUT_MS, 250), (P.P_ACCEL, 3000), (P.P_WHEEL_KP, 0.8),
                         (P.P_TICKS_PER_M, 4000), (P.P_TELEMETRY_HZ, 50), (P.P_UNDERVOLTAGE_MV, 0)):
        ack = core.param(pid)
        assert ack.status == P.ACK_OK and ack.value == pytest.approx(default)


@pytest.mark.parametrize("pid", [0, 19, 200, 255])
def test_param_unknown_id(core, pid):
    assert core.param(pid, 1.0).status == P.ACK_UNKNOWN_ID
    assert core.param(pid).status == P.ACK_UNKNOWN_ID


@pytest.mark.parametrize("pid,bad,good", [
    (P.P_CMD_TIMEOUT_MS, 49.0, 1000.0), (P.P_CMD_TIMEOUT_MS, 1001.0, 50.0),
    (P.P_ACCEL, 99.0, 20000.0), (P.P_WHEEL_KP, -0.1, 100.0), (P.P_WHEEL_KI, 1000.5, 0.0),
    (P.P_TICKS_PER_M, 1e7, 10.0), (P.P_DEADBAND_PERMILLE, 501.0, 0.0),
    (P.P_SERVO_TRIM_US, -501.0, -500.0), (P.P_DRIVE_TYPE, 2.0, 1.0), (P.P_TELEMETRY_HZ, 0.0, 200.0),
    (P.P_MAX_STEER_DEG, 61.0, 1.0), (P.P_UNDERVOLTAGE_MV, 60001.0, 60000.0),
])
def test_param_out_of_range_leaves_value(core, pid, bad, good):
    before = core.param(pid).value
    ack = core.param(pid, bad)
    assert ack.status == P.ACK_OUT_OF_RANGE and ack.value == before
    ack = core.param(pid, good)
    assert ack.status == P.ACK_OK and ack.value == pytest.approx(good)


def test_param_integer_rounding_before_range_check(core):
    ack = core.param(P.P_CMD_TIMEOUT_MS, 49.6)
    assert ack.status == P.ACK_OK and ack.value == 50.0
    ack = core.param(P.P_TELEMETRY_HZ, 99.4)
    assert ack.status == P.ACK_OK and ack.value == 99.0
    ack = core.param(P.P_TRACK_MM, 140.25)         # a float parameter keeps its fraction
    assert ack.value == pytest.approx(140.25)


def test_servo_end_stops_cannot_cross(core):
    assert core.param(P.P_SERVO_MIN_US, 2000).status == P.ACK_OUT_OF_RANGE
    assert core.param(P.P_SERVO_MAX_US, 900).status == P.ACK_OUT_OF_RANGE
    assert core.param(P.P_SERVO_MAX_US, 2400).status == P.ACK_OK
    assert core.param(P.P_SERVO_MIN_US, 2000).status == P.ACK_OK


def test_param_table_matches_python():
    # firmware/protocol/params.py PARAMS is a mirror of mcu/params.c: every row, every column
    c = Core()
    lib = c.lib
    f, b = ctypes.c_float, ctypes.c_bool
    lib.params_info.argtypes = [ctypes.c_uint8] + [ctypes.POINTER(f)] * 3 + [ctypes.POINTER(b)] * 2
    lib.params_info.restype = ctypes.c_bool
    d, lo, hi, integer, armed = f(), f(), f(), b(), b()
    args = [ctypes.byref(x) for x in (d, lo, hi, integer, armed)]
    assert not lib.params_info(0, *args) and not lib.params_info(19, *args)
    for pid in range(1, 19):
        assert lib.params_info(pid, *args), pid
        p = P.PARAMS[pid]
        assert d.value == pytest.approx(p.default, rel=1e-7), p.name
        assert (lo.value, hi.value) == (p.lo, p.hi), p.name
        assert (integer.value, armed.value) == (p.integer, p.while_armed), p.name


@pytest.mark.parametrize("pid", range(1, 19))
def test_check_param_predicts_the_mcu(core, pid):
    # check_param and param_value give the MCU's status and stored value for the same request
    p = P.PARAMS[pid]
    span = p.hi - p.lo
    values = {p.lo - 1, p.lo - 0.5, p.lo - 0.4, p.lo, p.lo + 0.49999997, p.lo + 0.5, p.lo + 0.25 * span + 0.5,
              p.hi - 0.5, p.hi, p.hi + 0.4, p.hi + 0.5, p.default, p.default + 0.5, math.nan}
    if pid in (P.P_SERVO_MIN_US, P.P_SERVO_MAX_US):
        values |= {1999.6, 2000.0, 1000.0, 1000.4, 999.5}
    for v in sorted(values, key=lambda x: (math.isnan(x), x)):
        core.boot()
        want = P.check_param(pid, v)
        ack = core.param(pid, v)
        assert ack.status == want, (p.name, v)
        if want == P.ACK_OK:
            assert ack.value == P.param_value(pid, v), (p.name, v)
    core.boot()
    core.arm()
    cur = {pid: core.param(pid).value}
    for v in (p.default, p.default + 1.0):
        assert core.param(pid, v).status == P.check_param(pid, v, cur, armed=True), (p.name, v)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_param_bad_value(core, value):
    ack = core.param(P.P_ACCEL, value)
    assert ack.status == P.ACK_BAD_VALUE and ack.value == 3000.0


@pytest.mark.parametrize("pid", [P.P_WHEEL_BASE_MM, P.P_TRACK_MM, P.P_TICKS_PER_M, P.P_SERVO_MIN_US,
                                 P.P_SERVO_MAX_US, P.P_DRIVE_TYPE, P.P_MAX_STEER_DEG])
def test_param_refused_while_armed(core, pid):
    before = core.param(pid).value
    core.arm()
    ack = core.param(pid, before + 1)
    assert ack.status == P.ACK_ARMED and ack.value == before
    assert core.param(P.P_ACCEL, 2500).status == P.ACK_OK       # allowed while armed


@pytest.mark.parametrize("state", [ST_FAULT, ST_ESTOP])
def test_param_not_while_armed_settable_in_fault_and_estop(core, state):
    # outputs are zero there and ARM needs DISARMED without faults: a faulted MCU can be
    # re-configured before CLEAR_FAULTS (otherwise the vehicle never recovers)
    reach(core, state)
    assert core.param(P.P_TRACK_MM, 150).status == P.ACK_OK
    assert core.param(P.P_SERVO_MAX_US, 2100).status == P.ACK_OK
    assert core.param(P.P_DRIVE_TYPE, 1).status == P.ACK_OK
    assert core.param(P.P_TRACK_MM).value == 150.0
    assert core.state == state and core.outputs() == (0, 0)


@pytest.mark.parametrize("state", [ST_ARMED, ST_STOPPING])
def test_param_unchanged_value_accepted_while_driving(core, state):
    reach(core, state)
    ack = core.param(P.P_TRACK_MM, 140.0)           # the value it already has
    assert ack.status == P.ACK_OK and ack.value == 140.0
    ack = core.param(P.P_SERVO_MIN_US, 1000.3)      # rounds to the current value
    assert ack.status == P.ACK_OK and ack.value == 1000.0
    ack = core.param(P.P_TRACK_MM, 141.0)
    assert ack.status == P.ACK_ARMED and ack.value == 140.0


def test_telemetry_rate_follows_param(core):
    core.run(1000)
    assert sum(1 for f in core.frames() if f[0] == P.TELEMETRY) == 50
    core.param(P.P_TELEMETRY_HZ, 200)
    core.run(1000)
    assert sum(1 for f in core.frames() if f[0] == P.TELEMETRY) == 200


def test_drive_type_param_changes_hello_and_mixer(core):
    assert core.param(P.P_DRIVE_TYPE, 1).status == P.ACK_OK
    core.send(P.HELLO_REQUEST)
    core.run(1)
    hello = [P.Hello().decode(f[2]) for f in core.frames() if f[0] == P.HELLO]
    assert hello[-1].drive_type == 1
    core.arm()
    core.setpoint(0)
    core.run(2)
    assert core.outputs() == (1500, 1500)          # servo centred, ESC neutral


# ---- framing counters through the core -------------------------------------------------------

def test_bad_frames_are_counted_never_silent(core):
    good = P.frame_bytes(P.HELLO_REQUEST, 7)
    bad_crc = bytearray(P.frame_bytes(P.SETPOINT, 8, P.setpoint_payload(1, 2)))
    bad_crc[3] ^= 0x10
    core.push_raw(bytes(bad_crc))
    core.push_raw(b"\x05\x01\x02\x00")                          # COBS error
    core.push_raw(b"\x55" * 100 + b"\x00")                      # too long
    core.push_raw(P.frame_bytes(P.SETPOINT, 9, b"\x01\x02\x03"))   # wrong size for the type
    core.push_raw(P.frame_bytes(0x7F, 10, b"\x01"))             # unknown type
    core.push_raw(P.frame_bytes(P.TELEMETRY, 11, bytes(44)))    # the other direction's type
    core.push_raw(b"\x00\x00" + good)                           # empty frames: ignored
    tel = core.telemetry()
    assert tel.crc_errors == 1
    assert tel.length_errors == 3
    assert tel.unknown_types == 2
    assert tel.frames_ok == 1
