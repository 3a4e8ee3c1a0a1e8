"""docs/ains.dbc, the CAN mapping for cantools, SavvyCAN and `candump | cantools decode`: it is the
generator's output (tools/can_dbc.py), it has every message of firmware/can_map.py with its id and
length, and cantools reads the same values from our frames as our own encoder and decoder, both
from made-up payloads and from the live traffic of the host MCU's slcan adapter."""
from __future__ import annotations

import random
from pathlib import Path

import pytest

from firmware import can_map as M
from firmware import protocol as P
from tests.support import wait_until
from tools.can_dbc import dbc_text

cantools = pytest.importorskip("cantools")

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "docs" / "ains.dbc"
NODE = 1


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC))


def decode(db, arb_id: int, data: bytes) -> dict:
    return db.decode_message(arb_id, bytes(data), decode_choices=False)


def test_the_shipped_dbc_is_the_generators_output():
    assert DBC.read_text() == dbc_text(NODE), "docs/ains.dbc is stale: python tools/can_dbc.py -o docs/ains.dbc"


def test_every_message_of_the_can_map_with_its_id_and_length(db):
    want = {M.can_id(NODE, msg): dlc for msg, dlc in {**M.CMD_DLC, **M.RX_DLC}.items()}
    assert {m.frame_id: m.length for m in db.messages} == want
    assert {m.frame_id for m in db.messages if m.senders == ["COMPUTER"]} == {
        M.can_id(NODE, msg) for msg in M.CMD_DLC}
    assert dbc_text(3).count("BO_ 98 ARM: 2 COMPUTER") == 1          # node 3: 3 << 5 | 0x02


def test_commands_encode_as_our_encoder(db):
    cases = [
        (P.SETPOINT, "SETPOINT", P.setpoint_payload(-1234, 2500), {"speed_mm_s": -1234, "curvature_per_km": 2500}),
        (P.PARAM_SET, "PARAM_SET", P.param_set_payload(2, 2750.5), {"param_id": 2, "value": 2750.5}),
        (P.PARAM_GET, "PARAM_GET", P.param_get_payload(16), {"param_id": 16}),
        (P.ENTER_BOOTLOADER, "ENTER_BOOTLOADER", P.bootloader_payload(), {"magic": P.BOOTLOADER_MAGIC}),
        (P.ARM, "ARM", b"", {}),
    ]
    for i, (msg, name, payload, signals) in enumerate(cases):
        arb_id, data = M.encode_cmd(NODE, msg, 40000 + i, payload)
        assert db.get_message_by_name(name).frame_id == arb_id
        assert db.encode_message(name, {"seq": 40000 + i, **signals}) == data, name
        assert decode(db, arb_id, data) == {"seq": 40000 + i, **signals}


class Heard:
    """Our decoder over a frame stream: the messages the Assembler rebuilds, decoded by protocol."""

    def __init__(self) -> None:
        self.assembler = M.Assembler(NODE)
        self.messages: list[tuple[int, int, bytes]] = []

    def feed(self, arb_id: int, data: bytes) -> int:
        return self.assembler.feed(arb_id, False, False, data,
                                   lambda t, seq, pl: self.messages.append((t, seq, bytes(pl))))


def _random_telemetry(rng: random.Random) -> P.Telemetry:
    t = P.Telemetry()
    t.state, t.flags, t.faults, t.last_seq = 3, 1, 0x0021, rng.randrange(65536)
    t.wheel_left_mm_s, t.wheel_right_mm_s, t.out_a, t.out_b = (rng.randrange(-32768, 32768) for _ in range(4))
    t.battery_mv, t.uptime_ms = rng.randrange(65536), rng.randrange(1 << 32)
    (t.frames_ok, t.crc_errors, t.length_errors, t.unknown_types, t.stale_seq,
     t.watchdog_trips) = (rng.randrange(1 << 32) for _ in range(6))
    return t


def _merged(db, frames) -> dict:
    out: dict = {}
    for arb_id, data in frames:
        out.update(decode(db, arb_id, data))
    return out


def test_mcu_messages_decode_as_our_decoder(db):
    rng = random.Random(19)
    tel = _random_telemetry(rng)
    frames = M.encode_mcu(NODE, P.TELEMETRY, 777, tel.encode())
    assert _merged(db, frames) == {"seq": 777, **tel.as_dict()}
    hello = P.Hello()
    hello.protocol_version, hello.fw_major, hello.fw_minor, hello.fw_patch = 1, 2, 3, 4
    hello.build_id, hello.board, hello.drive_type = 0xD6310038, 1, 1
    got = _merged(db, M.encode_mcu(NODE, P.HELLO, 5, hello.encode()))
    assert got == {"seq": 5, **{k: getattr(hello, k) for k in P.Hello.__slots__}}
    ack = P.ParamAck()
    ack.id, ack.status, ack.value = 2, 0, 2750.5
    [(arb_id, data)] = M.encode_mcu(NODE, P.PARAM_ACK, 9, ack.encode())
    assert decode(db, arb_id, data) == {"seq": 9, "param_id": 2, "status": 0, "value": 2750.5}
    hb = M.heartbeat_data(state=3, faults=0x0010, tec=12, rec=3, bus_offs=2)
    assert decode(db, M.can_id(NODE, M.HEARTBEAT), hb) == {
        "protocol_version": P.PROTOCOL_VERSION, "state": 3, "faults": 0x0010, "tec": 12, "rec": 3,
        "bus_off_count": 2}


def test_live_slcan_traffic_decodes_as_our_decoder(db, tmp_path, host_binary):
    """The host MCU's slcan adapter through python-can's stock slcan backend, as a user would listen:
    HEARTBEAT and TELEMETRY as it sends them, HELLO, PARAM_ACK and FAULT asked for."""
    can = pytest.importorskip("can")
    from tests.hil_sim.mcu_runner import HostMcu
    with HostMcu(tmp_path, clock="realtime", plant=False, can=True, binary=host_binary) as mcu:
        bus = can.Bus(interface="slcan", channel=mcu.can_path, bitrate=500_000, sleep_after_open=0)
        try:
            for seq, (msg, payload) in enumerate([(P.HELLO_REQUEST, b""), (P.PARAM_GET, P.param_get_payload(2)),
                                                  (P.ESTOP, b"")], start=1):
                arb_id, data = M.encode_cmd(NODE, msg, seq, payload)
                bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
            heard, frames = Heard(), []

            def enough() -> bool:
                m = bus.recv(0.05)
                if m is not None and not m.is_extended_id and not m.is_remote_frame and not m.is_error_frame:
                    frames.append((m.arbitration_id, bytes(m.data)))
                    heard.feed(m.arbitration_id, bytes(m.data))
                kinds = [t for t, _, _ in heard.messages]
                return (heard.assembler.heartbeats >= 1 and P.HELLO in kinds and P.PARAM_ACK in kinds
                        and P.FAULT in kinds and kinds.count(P.TELEMETRY) >= 2)

            wait_until(enough, 10.0, lambda: "not every message heard: %r" % [t for t, _, _ in heard.messages])
        finally:
            bus.shutdown()
    names = {m.frame_id: m.name for m in db.messages}
    assert {names[i] for i, _ in frames} >= {"HEARTBEAT", "HELLO", "HELLO_BUILD", "PARAM_ACK", "FAULT",
                                             "TEL_STATE", "TEL_SAFETY"}
    # each message our decoder rebuilt, against cantools on the frames it came from
    by_seq: dict[tuple[str, int], dict] = {}
    group: dict = {}
    for arb_id, data in frames:
        name, values = names[arb_id], decode(db, arb_id, data)
        if name == "TEL_STATE":
            group = dict(values)
        elif name.startswith("TEL_"):
            group.update(values)
            if name == "TEL_SAFETY" and "seq" in group:
                by_seq[("TELEMETRY", group["seq"])] = group
        elif name == "HELLO_BUILD":
            by_seq[("HELLO", values["seq"])].update(values)
        elif name != "HEARTBEAT":
            by_seq[(name, values["seq"])] = dict(values)
    checked = 0
    for msg_type, seq, payload in heard.messages:
        if msg_type == P.TELEMETRY:
            ours = {"seq": seq, **P.Telemetry().decode(payload).as_dict()}
        elif msg_type == P.HELLO:
            h = P.Hello().decode(payload)
            ours = {"seq": seq, **{k: getattr(h, k) for k in P.Hello.__slots__}}
        elif msg_type == P.PARAM_ACK:
            a = P.ParamAck().decode(payload, seq)
            ours = {"seq": seq, "param_id": a.id, "status": a.status, "value": a.value}
        else:
            f = P.FaultEvent().decode(payload)
            ours = {"seq": seq, "fault": f.fault, "faults": f.faults, "state": f.state}
        assert by_seq[(P.MSG_NAMES[msg_type], seq)] == ours, P.MSG_NAMES[msg_type]
        checked += 1
    assert checked >= 5
    assert by_seq[("PARAM_ACK", 2)]["value"] == 3000.0                  # accel, mm/s^2
    assert [v["fault"] for (name, _), v in by_seq.items() if name == "FAULT"] == [P.FAULT_ESTOP]
    hb = heard.assembler.heartbeat
    last_hb = [d for i, d in frames if names[i] == "HEARTBEAT"][-1]
    assert decode(db, M.can_id(NODE, M.HEARTBEAT), last_hb) == {
        "protocol_version": hb.protocol_version, "state": hb.state, "faults": hb.faults, "tec": hb.tec,
        "rec": hb.rec, "bus_off_count": hb.bus_off_count}
