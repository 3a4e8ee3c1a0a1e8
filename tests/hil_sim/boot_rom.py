"""The STM32F405 ROM UART bootloader's protocol (ST AN3155), as a blocking state machine.

Modelled the way the real ROM behaves: it waits for 0x7F before anything else, then reads a
command byte and its complement; every phase is ACKed (0x79) or NACKed (0x1F), and a NACK sends it
back to waiting for a command. There is no inter-byte timeout, so a lost byte leaves it waiting
for more; a host resynchronises by sending bytes until it gets an answer.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

from tests.hil_sim.boot_link import BootLink
from tests.hil_sim.flash_model import ChipMemory

ACK, NACK = 0x79, 0x1F
SYNC = 0x7F

GET, GET_VERSION, GET_ID = 0x00, 0x01, 0x02
READ_MEMORY, GO, WRITE_MEMORY = 0x11, 0x21, 0x31
ERASE, EXTENDED_ERASE = 0x43, 0x44
WRITE_PROTECT, WRITE_UNPROTECT, READOUT_PROTECT, READOUT_UNPROTECT = 0x63, 0x73, 0x82, 0x92

BOOTLOADER_VERSION = 0x31  # the F405's ROM reports protocol version 3.1


@dataclass
class RomOptions:
    pid: int = 0x0413
    legacy_erase: bool = False          # advertise/implement ERASE 0x43 instead of 0x44
    nack_write_block: int | None = None  # 0-based index among WRITE_MEMORY commands
    nack_write_repeat: int = 1          # how many consecutive WRITE commands from there are NACKed
    ignore_erase: bool = False          # erase commands ACK but erase nothing (a failing chip)
    readout_protected: bool = False     # RDP level 1: READ, WRITE, GO and erase are refused
    log: bool = True


@dataclass
class GoRequest:
    """Returned by `serve` when the host sent GO: the chip leaves the bootloader."""
    address: int


@dataclass
class Stats:
    writes: int = 0
    reads: int = 0
    erases: int = 0
    nacks: int = 0
    commands: dict[int, int] = field(default_factory=dict)


def _xor(data: bytes) -> int:
    x = 0
    for b in data:
        x ^= b
    return x


class RomBootloader:
    def __init__(self, link: BootLink, memory: ChipMemory, options: RomOptions) -> None:
        self.link = link
        self.mem = memory
        self.opt = options
        self.stats = Stats()
        erase = ERASE if options.legacy_erase else EXTENDED_ERASE
        self.commands = bytes([GET, GET_VERSION, GET_ID, READ_MEMORY, GO, WRITE_MEMORY, erase,
                               WRITE_PROTECT, WRITE_UNPROTECT, READOUT_PROTECT, READOUT_UNPROTECT])
        self._handlers = {
            GET: self._get, GET_VERSION: self._get_version, GET_ID: self._get_id,
            READ_MEMORY: self._read_memory, GO: self._go, WRITE_MEMORY: self._write_memory,
            erase: self._erase if options.legacy_erase else self._extended_erase,
        }

    def _log(self, text: str) -> None:
        if self.opt.log:
            print("bootloader: " + text, file=sys.stderr, flush=True)

    def _ack(self) -> None:
        self.link.write(b"\x79")

    def _nack(self) -> None:
        self.stats.nacks += 1
        self.link.write(b"\x1f")

    def serve(self) -> GoRequest:
        """Run from reset (waiting for 0x7F) until a GO; returns where to jump."""
        while self.link.read_byte() != SYNC:
            pass  # the autobaud detector only locks onto 0x7F
        self._ack()
        self._log("synchronised")
        while True:
            cmd, check = self.link.read(2)
            if cmd ^ check != 0xFF:
                self._nack()
                continue
            handler = self._handlers.get(cmd)
            if self.opt.readout_protected and cmd in (READ_MEMORY, WRITE_MEMORY, GO, ERASE,
                                                      EXTENDED_ERASE):
                handler = None  # AN3155: with readout protection active these commands NACK
            if handler is None:
                self._nack()  # includes the protection commands: refused, flash unchanged
                continue
            self.stats.commands[cmd] = self.stats.commands.get(cmd, 0) + 1
            self._ack()
            result = handler()
            if isinstance(result, GoRequest):
                return result

    def _read_address(self) -> int | None:
        raw = self.link.read(5)
        if _xor(raw[:4]) != raw[4]:
            self._nack()
            return None
        return int.from_bytes(raw[:4], "big")

    # -- commands (called after the command itself was ACKed) -------------------------------
    def _get(self) -> None:
        self.link.write(bytes([len(self.commands), BOOTLOADER_VERSION]) + self.commands + b"\x79")

    def _get_version(self) -> None:
        self.link.write(bytes([BOOTLOADER_VERSION, 0, 0, ACK]))

    def _get_id(self) -> None:
        self.link.write(bytes([1]) + self.opt.pid.to_bytes(2, "big") + b"\x79")

    def _read_memory(self) -> None:
        addr = self._read_address()
        if addr is None:
            return
        if self.mem.region(addr, 1) is None:
            self._nack()
            return
        self._ack()
        n, check = self.link.read(2)
        data = self.mem.read(addr, n + 1)
        if n ^ check != 0xFF or data is None:
            self._nack()
            return
        self.stats.reads += 1
        self.link.write(b"\x79" + data)

    def _go(self) -> GoRequest | None:
        addr = self._read_address()
        if addr is None:
            return None
        if not self.mem.can_execute(addr):
            self._nack()
            return None
        self._ack()
        self._log("GO 0x%08X" % addr)
        return GoRequest(addr)

    def _write_memory(self) -> None:
        index = self.stats.writes
        self.stats.writes += 1
        addr = self._read_address()
        if addr is None:
            return
        if self.mem.region(addr, 1) is None:
            self._nack()
            return
        self._ack()
        n = self.link.read_byte() + 1
        data = self.link.read(n)
        check = self.link.read_byte()
        injected = (self.opt.nack_write_block is not None
                    and self.opt.nack_write_block <= index
                    < self.opt.nack_write_block + self.opt.nack_write_repeat)
        if injected:
            self._log("injected NACK on write #%d at 0x%08X" % (index, addr))
        if check != _xor(bytes([n - 1]) + data) or injected or not self.mem.write(addr, data):
            self._nack()
            return
        self._ack()

    def _erase_list(self, sectors: list[int]) -> bool:
        if any(not 0 <= s < 12 for s in sectors):
            return False
        if not self.opt.ignore_erase:
            for s in sectors:
                self.mem.erase_sector(s)
        self.stats.erases += len(sectors)
        self._log("erased sectors %s%s" % (sectors, " (ignored)" if self.opt.ignore_erase else ""))
        return True

    def _mass_erase(self) -> None:
        if not self.opt.ignore_erase:
            self.mem.mass_erase()
        self.stats.erases += 12
        self._log("mass erase")

    def _extended_erase(self) -> None:
        head = self.link.read(2)
        count = int.from_bytes(head, "big")
        if count >= 0xFFF0:  # special erases: 0xFFFF mass, 0xFFFE/0xFFFD bank 1/2
            check = self.link.read_byte()
            if check != _xor(head) or count != 0xFFFF:
                self._nack()  # the F405 has a single bank: bank erases are refused
                return
            self._mass_erase()
            self._ack()
            return
        body = self.link.read(2 * (count + 1))
        check = self.link.read_byte()
        sectors = [int.from_bytes(body[i:i + 2], "big") for i in range(0, len(body), 2)]
        if check != _xor(head + body) or not self._erase_list(sectors):
            self._nack()
            return
        self._ack()

    def _erase(self) -> None:
        n = self.link.read_byte()
        if n == 0xFF:  # global erase
            if self.link.read_byte() != 0x00:
                self._nack()
                return
            self._mass_erase()
            self._ack()
            return
        body = self.link.read(n + 1)
        check = self.link.read_byte()
        if check != _xor(bytes([n]) + body) or not self._erase_list(list(body)):
            self._nack()
            return
        self._ack()

