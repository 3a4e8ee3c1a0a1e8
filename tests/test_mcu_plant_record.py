"""The plant record layout is declared once in C (mcu/board/plant.h, used by the host and QEMU
boards); the simulator's struct formats (tests/hil_sim) must put every field at the same offset."""
from __future__ import annotations

import re
import struct
from pathlib import Path

from tests.hil_sim.mcu_runner import (PLANT_IN, PLANT_OUT, PLANT_OUT_UART_TX, PLANT_OUT_UART_TX_AT,
                                      PLANT_OUTPUTS, PLANT_STEP, HostMcu)
from tests.hil_sim.plant_port import PLANT_IN_QEMU

HEADER = Path(__file__).resolve().parents[1] / "mcu" / "board" / "plant.h"


def macros() -> dict[str, int]:
    return {m[0]: int(m[1]) for m in re.findall(r"#define (PLANT_\w+)\s+(\d+)u", HEADER.read_text())}


def field_at(rec: bytes, offset: int, fmt: str):
    return struct.unpack_from("<" + fmt, rec, offset)[0]


def test_sizes_and_kinds():
    m = macros()
    assert (m["PLANT_IN_LEN"], m["PLANT_OUT_LEN"]) == (PLANT_IN.size, PLANT_OUT.size)
    assert PLANT_IN_QEMU.size == PLANT_IN.size
    assert (m["PLANT_KIND_STEP"], m["PLANT_KIND_OUTPUTS"]) == (PLANT_STEP, PLANT_OUTPUTS)


def test_plant_in_offsets():
    m = macros()
    rec = PLANT_IN_QEMU.pack(PLANT_STEP, -123456, 654321, 11800, 0x0102030405060708, 4242, 77)
    assert field_at(rec, m["PLANT_IN_KIND"], "B") == PLANT_STEP
    assert field_at(rec, m["PLANT_IN_ENC_A"], "i") == -123456
    assert field_at(rec, m["PLANT_IN_ENC_B"], "i") == 654321
    assert field_at(rec, m["PLANT_IN_BATTERY"], "H") == 11800
    assert field_at(rec, m["PLANT_IN_TIME_US"], "Q") == 0x0102030405060708
    assert field_at(rec, m["PLANT_IN_LINK_RX"], "I") == 4242
    assert field_at(rec, m["PLANT_IN_HOLD_MS"], "I") == 77
    assert PLANT_IN.pack(PLANT_STEP, -123456, 654321, 11800, 0x0102030405060708, 4242) \
        == rec[:28] + bytes(4)                   # the host build's form: hold_ms reserved (0)


def test_plant_out_offsets():
    m = macros()
    rec = PLANT_OUT.pack(PLANT_OUTPUTS, 3, 0x0021, -700, 1500, 0, 0x1122334455667788)
    assert field_at(rec, m["PLANT_OUT_KIND"], "B") == PLANT_OUTPUTS
    assert field_at(rec, m["PLANT_OUT_STATE"], "B") == 3
    assert field_at(rec, m["PLANT_OUT_FAULTS"], "H") == 0x0021
    assert field_at(rec, m["PLANT_OUT_A"], "h") == -700
    assert field_at(rec, m["PLANT_OUT_B"], "h") == 1500
    assert field_at(rec, m["PLANT_OUT_TIME_US"], "Q") == 0x1122334455667788


def test_plant_out_uart_tx_total_sits_in_the_reserved_bytes():
    m = macros()
    assert m["PLANT_OUT_UART_TX"] == PLANT_OUT_UART_TX_AT
    rec = bytearray(PLANT_OUT.pack(PLANT_OUTPUTS, 1, 0, 10, 20, 0, 5000))
    assert rec[9:16] == bytes(7)                 # what PLANT_OUT skips: dir_flags' reserved tail
    PLANT_OUT_UART_TX.pack_into(rec, PLANT_OUT_UART_TX_AT, 123456)
    out = HostMcu._parse(bytes(rec))
    assert (out.state, out.out_a, out.out_b, out.time_us, out.uart_tx_total) == (1, 10, 20, 5000, 123456)
