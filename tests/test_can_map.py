"""The CAN mapping (docs/protocol.md, "CAN mapping"): mcu/can_map.c and firmware/can_map.py against each
other through ctypes, the C core (mcu/motor_ctrl.c on the test board) over CAN, and the computer's
CAN link (firmware/hal/can_link.py) on python-can's `virtual` interface, both against a scripted
MCU and against the C core bridged onto the same virtual bus.
"""
from __future__ import annotations

import ctypes
import random
import struct
import time
import uuid

import can
import pytest

from firmware import can_map as M
from firmware import protocol as P
from firmware.config import load_config, replace
from firmware.hal.link import LinkError, open_link
from tests.hil_sim.mcu_runner import build
from tests.support import wait_until

pytestmark = pytest.mark.timeout(60)

CFG = load_config()
NODE = 1
ST_DISARMED, ST_ARMED, ST_STOPPING, ST_FAULT = 0, 1, 2, 3


class FrameT(ctypes.Structure):
    _fields_ = [("type", ctypes.c_uint8), ("seq", ctypes.c_uint16), ("len", ctypes.c_uint8),
                ("payload", ctypes.c_uint8 * 64)]


class CanFrameT(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint32), ("len", ctypes.c_uint8), ("data", ctypes.c_uint8 * 8)]


@pytest.fixture(scope="module")
def lib():
    lib = ctypes.CDLL(str(build("lib")))
    lib.can_map_encode.restype = ctypes.c_size_t
    lib.can_map_encode.argtypes = [ctypes.c_uint8, ctypes.c_uint8, ctypes.c_uint16, ctypes.c_char_p,
                                   ctypes.c_size_t, ctypes.POINTER(CanFrameT)]
    lib.can_map_decode.argtypes = [ctypes.c_uint8, ctypes.c_uint32, ctypes.c_char_p, ctypes.c_uint8,
                                   ctypes.POINTER(FrameT)]
    lib.can_map_encode_cmd.restype = ctypes.c_bool
    lib.can_map_encode_cmd.argtypes = [ctypes.c_uint8, ctypes.c_uint8, ctypes.c_uint16, ctypes.c_char_p,
                                       ctypes.c_size_t, ctypes.POINTER(CanFrameT)]
    lib.tb_can_push.argtypes = [ctypes.c_uint32, ctypes.c_char_p, ctypes.c_uint8]
    lib.tb_can_push.restype = ctypes.c_bool
    lib.tb_can_take.argtypes = [ctypes.POINTER(ctypes.c_uint32), ctypes.c_char_p]
    lib.tb_set_can_counters.argtypes = [ctypes.c_uint8, ctypes.c_uint8, ctypes.c_uint16]
    lib.tb_set_can_bus_off.argtypes = [ctypes.c_bool]
    lib.mc_faults.restype = ctypes.c_uint16
    lib.mc_state.restype = ctypes.c_uint8
    lib.tb_out.restype = ctypes.c_int16
    return lib


# ---- the two implementations of the mapping agree --------------------------------------------------

def c_encode(lib, node, msg_type, seq, payload) -> list[tuple[int, bytes]]:
    out = (CanFrameT * 6)()
    n = lib.can_map_encode(node, msg_type, seq, payload, len(payload), out)
    return [(out[i].id, bytes(out[i].data[:out[i].len])) for i in range(n)]


@pytest.mark.parametrize("msg_type", [P.HELLO, P.TELEMETRY, P.PARAM_ACK, P.FAULT])
def test_mcu_messages_map_the_same_in_c_and_python(lib, msg_type):
    rnd = random.Random(msg_type)
    for _ in range(50):
        node = rnd.randint(1, 15)
        seq = rnd.randint(0, 0xFFFF)
        payload = bytes(rnd.randrange(256) for _ in range(P.SIZE_BY_TYPE[msg_type]))
        frames = c_encode(lib, node, msg_type, seq, payload)
        assert frames == M.encode_mcu(node, msg_type, seq, payload)
        assert all(len(d) == M.RX_DLC[i & 0x1F] and i >> 5 == node for i, d in frames)
    assert c_encode(lib, 1, msg_type, 0, bytes(P.SIZE_BY_TYPE[msg_type] + 1)) == []   # bad length


def test_documented_example_and_id_range(lib):
    arb, data = M.encode_cmd(1, P.SETPOINT, 5, P.setpoint_payload(200, -100))
    assert (arb, data.hex(" ")) == (0x021, "05 00 c8 00 9c ff")
    ids = [M.can_id(n, m) for n in range(1, 16) for m in range(32)]
    assert min(ids) == 0x020 and max(ids) == 0x1FF          # 0x000 and 0x700.. stay free


@pytest.mark.parametrize("msg_type", sorted(M.CMD_DLC))
def test_commands_decode_in_c_as_python_encodes_them(lib, msg_type):
    rnd = random.Random(msg_type)
    payload = bytes(rnd.randrange(256) for _ in range(P.SIZE_BY_TYPE[msg_type]))
    arb, data = M.encode_cmd(3, msg_type, 0xBEEF, payload)
    f = FrameT()
    assert lib.can_map_decode(3, arb, data, len(data), ctypes.byref(f)) == 0           # OK
    assert (f.type, f.seq, bytes(f.payload[:f.len])) == (msg_type, 0xBEEF, payload)
    fr = CanFrameT()
    assert lib.can_map_encode_cmd(3, msg_type, 0xBEEF, payload, len(payload), ctypes.byref(fr))
    assert (fr.id, bytes(fr.data[:fr.len])) == (arb, data)
    # verdicts: 1 ignored, 2 unknown, 3 length
    assert lib.can_map_decode(4, arb, data, len(data), ctypes.byref(f)) == 1            # other node
    assert lib.can_map_decode(3, arb | 0x80000000, data, len(data), ctypes.byref(f)) == 1  # 29-bit
    assert lib.can_map_decode(3, arb | 0x40000000, data, len(data), ctypes.byref(f)) == 1  # remote
    assert lib.can_map_decode(3, arb, data + b"\0", len(data) + 1, ctypes.byref(f)) == 3
    assert lib.can_map_decode(3, arb, data[:-1], len(data) - 1, ctypes.byref(f)) == 3
    assert lib.can_map_decode(3, M.can_id(3, 0x1F), data, len(data), ctypes.byref(f)) == 2
    assert lib.can_map_decode(3, M.can_id(3, M.TEL_STATE), bytes(8), 8, ctypes.byref(f)) == 2


# ---- the C core over CAN (test board) ---------------------------------------------------------------

class CanCore:
    """The C core with CAN on (node 1): frames in through tb_can_push, out through tb_can_take."""

    def __init__(self, lib) -> None:
        self.lib = lib
        self.seq = 0
        lib.tb_reset()
        lib.mc_can_enable(NODE)
        lib.mc_init(0, 0)
        self.asm = M.Assembler(NODE)
        self.messages: list[tuple[int, int, bytes]] = []
        self.uart = ctypes.create_string_buffer(65536)

    def push(self, arb: int, data: bytes = b"") -> None:
        assert self.lib.tb_can_push(arb, data, len(data))

    def cmd(self, msg_type: int, payload: bytes = b"", seq: int | None = None) -> int:
        if seq is None:
            self.seq = (self.seq + 1) & 0xFFFF
            seq = self.seq
        self.push(*M.encode_cmd(NODE, msg_type, seq, payload))
        return seq

    def arm_and_drive(self, speed: int, setpoints: int) -> None:
        """ARM, then `setpoints` fresh setpoints of `speed`, 10 ms apart."""
        self.cmd(P.ARM)
        self.run(1)
        for _ in range(setpoints):
            self.cmd(P.SETPOINT, P.setpoint_payload(speed, 0))
            self.run(10)

    def run(self, ms: int) -> None:
        self.lib.tb_run_ms(ms)
        while self.lib.tb_tx_take(self.uart, len(self.uart)):
            pass                                          # the UART copy is not looked at here
        arb = ctypes.c_uint32()
        buf = ctypes.create_string_buffer(8)
        while (n := self.lib.tb_can_take(ctypes.byref(arb), buf)) >= 0:
            self.asm.feed(arb.value, False, False, buf.raw[:n],
                          lambda t, s, p: self.messages.append((t, s, bytes(p))))

    def last(self, msg_type: int):
        got = [m for m in self.messages if m[0] == msg_type]
        return got[-1] if got else None

    def telemetry(self) -> P.Telemetry:
        self.run(20)
        return P.Telemetry().decode(self.last(P.TELEMETRY)[2])

    @property
    def state(self) -> int:
        return self.lib.mc_state()


@pytest.fixture
def core(lib):
    c = CanCore(lib)
    yield c
    lib.tb_reset()                                        # CAN off again for the other core tests


def test_core_boot_hello_telemetry_and_heartbeat(core, lib):
    lib.tb_set_can_counters(17, 3, 2)
    core.run(1000)
    hello = core.last(P.HELLO)
    assert hello is not None and P.Hello().decode(hello[2]).protocol_version == P.PROTOCOL_VERSION
    assert 45 <= sum(1 for m in core.messages if m[0] == P.TELEMETRY) <= 51     # 50 Hz
    assert 9 <= core.asm.heartbeats <= 10                                        # every 100 ms
    hb = core.asm.heartbeat
    assert (hb.protocol_version, hb.state, hb.tec, hb.rec, hb.bus_off_count) == (1, ST_DISARMED, 17, 3, 2)
    assert core.asm.errors == 0


def test_core_ignores_other_nodes_and_counts_bad_frames(core):
    t0 = core.telemetry()
    core.push(M.can_id(2, P.ARM), b"\x01\x00")                       # another node's ARM
    core.push(M.can_id(NODE, P.ARM) | 0x80000000, b"\x01\x00")        # 29-bit frame
    core.push(M.can_id(NODE, P.ARM), b"\x01")                         # DLC 1: length
    core.push(M.can_id(NODE, P.SETPOINT), b"\x01\x00\x00\x00")        # DLC 4: length
    core.push(M.can_id(NODE, 0x0C), b"\x01\x00")                      # unknown number
    t = core.telemetry()
    assert core.state == ST_DISARMED
    assert t.length_errors == t0.length_errors + 2
    assert t.unknown_types == t0.unknown_types + 1
    assert t.frames_ok == t0.frames_ok


def test_core_stale_seq_over_can(core):
    core.cmd(P.ARM)
    core.run(1)
    assert core.state == ST_ARMED
    s = core.cmd(P.SETPOINT, P.setpoint_payload(300, 0))
    core.run(5)
    core.cmd(P.SETPOINT, P.setpoint_payload(900, 0), seq=s)                 # duplicate
    core.cmd(P.SETPOINT, P.setpoint_payload(900, 0), seq=(s - 100) & 0xFFFF)  # old
    t = core.telemetry()
    assert t.stale_seq == 2 and t.last_seq == s
    core.cmd(P.SETPOINT, P.setpoint_payload(300, 0), seq=(s + 1) & 0xFFFF)
    assert core.telemetry().last_seq == (s + 1) & 0xFFFF


def test_only_fresh_setpoints_feed_the_watchdog_over_can(core, lib):
    core.arm_and_drive(300, 20)
    assert core.state == ST_ARMED
    s = core.seq
    # 600 ms of everything but fresh setpoints: stale and duplicate ones, bad-DLC and other-node
    # setpoints, HELLO_REQUEST and PARAM_GET (the ODrive pitfall: read polls feed its watchdog)
    for i in range(60):
        core.cmd(P.SETPOINT, P.setpoint_payload(300, 0), seq=s)
        core.push(M.can_id(NODE, P.SETPOINT), struct.pack("<Hhh", (s + 1 + i) & 0xFFFF, 300, 0)[:5])
        core.push(M.can_id(2, P.SETPOINT), struct.pack("<Hhh", (s + 1 + i) & 0xFFFF, 300, 0))
        core.cmd(P.HELLO_REQUEST)
        core.cmd(P.PARAM_GET, P.param_get_payload(P.P_CMD_TIMEOUT_MS))
        core.run(10)
    assert core.state == ST_FAULT
    assert lib.mc_faults() & P.FAULT_COMMAND_TIMEOUT
    assert (lib.tb_out(0), lib.tb_out(1)) == (0, 0)
    t = core.telemetry()
    assert t.watchdog_trips == 1 and t.last_seq == s


def test_bus_off_stops_the_motors_and_latches(core, lib):
    core.arm_and_drive(500, 30)
    assert lib.tb_out(0) != 0
    lib.tb_set_can_bus_off(True)                 # nothing passes while bus-off
    core.run(300)
    assert core.state == ST_FAULT and lib.mc_faults() & P.FAULT_CAN_BUS_OFF
    assert (lib.tb_out(0), lib.tb_out(1)) == (0, 0)
    core.push(*M.encode_cmd(NODE, P.CLEAR_FAULTS, 77, b""))
    core.run(5)
    assert lib.mc_faults() & P.FAULT_CAN_BUS_OFF  # still bus-off: stays latched
    lib.tb_set_can_bus_off(False)                # recovered (ABOM)
    core.cmd(P.CLEAR_FAULTS)
    core.run(5)
    assert core.state == ST_DISARMED and lib.mc_faults() == 0


# ---- the computer's CAN link on the virtual interface -------------------------------------------------

@pytest.fixture
def channel():
    return "ains-test-" + uuid.uuid4().hex[:8]


def virtual_cfg(channel: str, **changes):
    return replace(CFG, "link", kind="can", interface="virtual", channel=channel, node_id=NODE,
                   reconnect_min_s=0.01, reconnect_max_s=0.05, **changes).link


@pytest.fixture
def pair(channel):
    """(link, mcu_bus): the CAN link and a scripted MCU on the same virtual bus."""
    mcu_bus = can.Bus(interface="virtual", channel=channel)
    link = open_link(virtual_cfg(channel))
    yield link, mcu_bus
    link.close()
    mcu_bus.shutdown()


def mcu_send(bus, frames) -> None:
    for arb, data in frames:
        bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))


def drain(bus) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        out.append(m)
    return out


def telemetry_payload(**fields) -> bytes:
    t = dict(state=1, flags=1, faults=0, last_seq=7, wl=100, wr=-100, oa=300, ob=-300, bat=11900,
             up=123456, ok=10, crc=0, length=1, unknown=2, stale=3, wd=0)
    t.update(fields)
    return struct.pack("<BBHHhhhhHIIIIIII", *t.values())


def test_link_frames_carry_seq_and_payload(pair):
    link, bus = pair
    opened = drain(bus)
    assert [(m.arbitration_id, m.dlc) for m in opened] == [(0x028, 2)]      # HELLO_REQUEST at open
    seqs = [link.send_setpoint(200, -100), link.arm(), link.param_set(P.P_ACCEL, 2500.0),
            link.send_setpoint(-5, 7)]
    got = drain(bus)
    assert [m.arbitration_id for m in got] == [0x021, 0x022, 0x026, 0x021]
    assert [struct.unpack_from("<H", m.data)[0] for m in got] == seqs
    assert seqs == list(range(seqs[0], seqs[0] + 4))                         # one seq per message
    assert bytes(got[0].data[2:]) == P.setpoint_payload(200, -100)
    assert bytes(got[2].data[2:]) == P.param_set_payload(P.P_ACCEL, 2500.0)
    assert link.counters.tx_frames == 5 and link.counters.tx_bytes == 5 * 16


def test_link_reassembles_hello_and_telemetry(pair):
    link, bus = pair
    hello = struct.pack("<BBBBIBB", 1, 0, 1, 0, 0xCAFEF00D, 0, 0)
    mcu_send(bus, M.encode_mcu(NODE, P.HELLO, 3, hello))
    mcu_send(bus, M.encode_mcu(NODE, P.TELEMETRY, 4, telemetry_payload()))
    mcu_send(bus, M.encode_mcu(NODE, P.PARAM_ACK, 9, struct.pack("<BBf", 2, 0, 2500.0)))
    mcu_send(bus, [(M.can_id(NODE, M.HEARTBEAT), M.heartbeat_data(1, 0, tec=5, rec=1, bus_offs=2))])
    assert link.poll() == 3
    assert link.hello.build_id == 0xCAFEF00D and link.hello.protocol_version == 1
    t = link.telemetry
    assert (t.state, t.last_seq, t.wheel_left_mm_s, t.out_b, t.battery_mv, t.uptime_ms, t.stale_seq) == \
        (1, 7, 100, -300, 11900, 123456, 3)
    assert link.param_ack.seq == 9 and link.param_ack.value == 2500.0
    assert (link.heartbeat.tec, link.heartbeat.bus_off_count, link.heartbeat_count) == (5, 2, 1)
    assert link.counters.rx_errors == 0


def test_link_ignores_other_nodes(pair):
    link, bus = pair
    mcu_send(bus, M.encode_mcu(2, P.TELEMETRY, 4, telemetry_payload(state=3)))
    mcu_send(bus, M.encode_mcu(15, P.HELLO, 1, bytes(10)))
    mcu_send(bus, [(M.can_id(NODE, P.SETPOINT), b"\x01\x00\x00\x00\x00\x00")])   # another tool's command
    bus.send(can.Message(arbitration_id=M.can_id(NODE, M.TEL_STATE), data=bytes(8), is_extended_id=True))
    assert link.poll() == 0
    assert link.telemetry_count == 0 and link.hello is None
    assert link.counters.rx_errors == 0 and link.assembler.ignored == 6 + 2 + 1 + 1
    mcu_send(bus, M.encode_mcu(NODE, P.TELEMETRY, 5, telemetry_payload()))      # ours still work
    assert link.poll() == 1


def test_link_counts_wrong_dlc_and_lost_parts(pair):
    link, bus = pair
    good = M.encode_mcu(NODE, P.TELEMETRY, 4, telemetry_payload())
    mcu_send(bus, good[3:])                              # joined mid-group: not an error
    assert link.poll() == 0 and link.counters.rx_errors == 0
    mcu_send(bus, [(M.can_id(NODE, M.PARAM_ACK), bytes(7))])          # DLC 7 for 8
    mcu_send(bus, good[:2] + [(good[2][0], good[2][1][:5])] + good[3:])  # TEL_POWER with DLC 5
    assert link.poll() == 0
    assert link.counters.rx_errors == 2 and link.telemetry_count == 0  # the group dropped, once
    mcu_send(bus, good[:2] + good[3:])                   # TEL_POWER missing
    mcu_send(bus, good[:3])                              # a group cut short ...
    mcu_send(bus, good)                                  # ... noticed when the next one starts
    mcu_send(bus, [(M.can_id(NODE, 0x1E), b"")])        # unknown number
    assert link.poll() == 1
    assert link.counters.rx_errors == 2 + 1 + 1 + 1 and link.telemetry_count == 1
    assert link.counters.rx_frames == 1


def test_bus_off_error_frame_disconnects_and_reconnects(pair):
    link, bus = pair
    bus.send(can.Message(is_error_frame=True, arbitration_id=M.CAN_ERR_BUSOFF, dlc=8, data=bytes(8)))
    link.poll()
    assert not link.connected and link.counters.io_errors == 1 and "bus-off" in link.last_error
    assert link.send_setpoint(0, 0) == -1
    wait_until(lambda: link.service(time.monotonic_ns()) or link.connected, 5.0,
               lambda: "no reconnect after bus-off: %r" % link.last_error)
    assert link.counters.reconnects == 1
    assert [m.arbitration_id for m in drain(bus)][-1] == 0x028       # HELLO_REQUEST again


def test_config_errors_name_the_key(channel, tmp_path):
    with pytest.raises(LinkError, match=r"^\[link\] interface: .*'no-such-bus'"):
        open_link(replace(CFG, "link", kind="can", interface="no-such-bus", channel="x").link)
    pty = str(tmp_path / "no_adapter")
    with pytest.raises(LinkError) as err:
        open_link(replace(CFG, "link", kind="can", interface="slcan", channel=pty).link)
    assert str(err.value).startswith(pty + ": ") and "\n" not in str(err.value)
    with pytest.raises(LinkError, match=r"^\[link\] node_id: 16"):
        open_link(replace(CFG, "link", kind="can", interface="virtual", channel=channel, node_id=16).link)
    import os
    master, slave = os.openpty()                          # an "adapter" that exists
    try:
        with pytest.raises(LinkError, match=r"^\[link\] bitrate: .*33333|^\[link\] bitrate: Invalid"):
            open_link(replace(CFG, "link", kind="can", interface="slcan", channel=os.ttyname(slave),
                              bitrate=33333).link)
    finally:
        os.close(master)
        os.close(slave)


# ---- the link against the C core on one virtual bus ----------------------------------------------------

class Bridge:
    """Moves frames between a virtual bus and the C core (test board), one millisecond per step."""

    def __init__(self, lib, channel: str) -> None:
        self.lib = lib
        self.bus = can.Bus(interface="virtual", channel=channel)
        lib.tb_reset()
        lib.mc_can_enable(NODE)
        lib.mc_init(0, 0)
        self.arb = ctypes.c_uint32()
        self.buf = ctypes.create_string_buffer(8)
        self.uart = ctypes.create_string_buffer(65536)

    def step(self, ms: int = 1) -> None:
        for _ in range(ms):
            for m in drain(self.bus):
                self.lib.tb_can_push(m.arbitration_id | (0x80000000 if m.is_extended_id else 0),
                                     bytes(m.data), m.dlc)
            self.lib.tb_run_ms(1)
            while self.lib.tb_tx_take(self.uart, len(self.uart)):
                pass
            while (n := self.lib.tb_can_take(ctypes.byref(self.arb), self.buf)) >= 0:
                self.bus.send(can.Message(arbitration_id=self.arb.value, data=self.buf.raw[:n],
                                          is_extended_id=False))

    def close(self) -> None:
        self.bus.shutdown()
        self.lib.tb_reset()


def test_link_drives_the_c_core_over_virtual_can(lib, channel):
    br = Bridge(lib, channel)
    link = open_link(virtual_cfg(channel))
    try:
        br.step(2)
        link.poll()
        assert link.hello is not None and link.hello.board == P.BOARD_HOST
        link.arm()
        for _ in range(30):
            link.send_setpoint(400, 0)
            br.step(10)
            link.poll()
        t = link.telemetry
        assert t.state == ST_ARMED and t.out_a > 0 and t.last_seq == link._seq - 1
        last = link._seq - 1
        link._send(P.SETPOINT, (last - 3) & 0xFFFF, memoryview(P.setpoint_payload(900, 0)))
        br.step(20)
        link.poll()
        assert link.telemetry.stale_seq == 1 and link.telemetry.last_seq == last
        for _ in range(40):                              # polls only: the watchdog trips
            link.hello_request()
            br.step(10)
            link.poll()
        assert link.telemetry.state == ST_FAULT and link.telemetry.faults & P.FAULT_COMMAND_TIMEOUT
        assert (link.telemetry.out_a, link.telemetry.out_b) == (0, 0)
        assert link.fault_events >= 1 and link.counters.rx_errors == 0
        assert link.heartbeat_count >= 5 and link.heartbeat.state == ST_FAULT
    finally:
        link.close()
        br.close()


def test_random_frames_each_counted_once_and_outputs_safe(core, lib):
    """20 000 random frames for node 1 and its neighbours: every frame addressed to node 1 lands in
    exactly one of frames_ok / length_errors / unknown_types, the others in none; outputs are zero
    whenever the MCU is not driving."""
    rnd = random.Random(4)
    t0 = core.telemetry()
    ours = 0
    for i in range(20_000):
        node = rnd.choice([1, 1, 1, 2, 0, 15])
        msg = rnd.choice(list(M.CMD_DLC) * 3 + list(range(32)))
        dlc = M.CMD_DLC.get(msg, 2) if rnd.random() < 0.7 else rnd.randrange(9)
        if msg == P.ENTER_BOOTLOADER and dlc == 6:
            dlc = 5                                   # (a valid one would end the test board's run)
        data = bytes(rnd.randrange(256) for _ in range(dlc))
        ext = rnd.random() < 0.05
        core.push(M.can_id(node, msg) | (0x80000000 if ext else 0), data)
        ours += node == NODE and not ext
        if i % 50 == 49:
            core.run(1)
            if core.state not in (ST_ARMED, ST_STOPPING):
                assert (lib.tb_out(0), lib.tb_out(1)) == (0, 0), i
    core.cmd(P.PARAM_SET, P.param_set_payload(P.P_TELEMETRY_HZ, 200))   # random PARAM_SETs may
    ours += 1                                                            # have slowed telemetry
    core.run(1)
    core.messages.clear()
    t = core.telemetry()
    counted = ((t.frames_ok - t0.frames_ok) + (t.length_errors - t0.length_errors)
               + (t.unknown_types - t0.unknown_types))
    assert counted == ours
