"""The AN3155 conversation with an STM32 ROM bootloader.

Each command is strictly request/ACK (AN3155 allows no pipelining), so speed comes from few
syscalls per phase: one write per phase, a read that returns the moment the ACK is in, and no
flushes or port reconfiguration on the way.

A lost or corrupted byte leaves the ROM waiting for bytes we think we sent (it has no timeout).
`resync` feeds it 0xFF bytes until it is waiting for a fresh command again (see there).
Transient failures are retried a bounded number of times; a NACK that persists is reported.
"""
from __future__ import annotations

import time
from typing import Callable, TypeVar

from tools.stm32boot.errors import BootTimeout, LinkError, NackError, SyncError
from tools.stm32boot.port import Port

ACK, NACK, BUSY = 0x79, 0x1F, 0x76
SYNC = 0x7F

GET, GET_VERSION, GET_ID = 0x00, 0x01, 0x02
READ_MEMORY, GO, WRITE_MEMORY = 0x11, 0x21, 0x31
ERASE, EXTENDED_ERASE = 0x43, 0x44

NAMES = {GET: "GET", GET_VERSION: "GET_VERSION", GET_ID: "GET_ID", READ_MEMORY: "READ_MEMORY",
         GO: "GO", WRITE_MEMORY: "WRITE_MEMORY", ERASE: "ERASE", EXTENDED_ERASE: "EXTENDED_ERASE"}

BLOCK = 256
# Timeouts of a widely used flasher (stm32flash): one block 1 s, a sector erase 5 s, mass erase 35 s.
CMD_TIMEOUT_S = 1.0
SECTOR_ERASE_S = 5.0
MASS_ERASE_S = 35.0
RETRIES = 5
RESYNC_BURST = 260         # > the longest command tail (a 256-byte WRITE: 258 bytes)
RESYNC_WAIT_S = 0.1

T = TypeVar("T")


def _xor(data: bytes) -> int:
    x = 0
    for b in data:
        x ^= b
    return x


def _address(addr: int) -> bytes:
    raw = addr.to_bytes(4, "big")
    return raw + bytes([_xor(raw)])


class Session:
    def __init__(self, port: Port, retries: int = RETRIES) -> None:
        self.port = port
        self.retries = retries
        self.version = 0
        self.commands: bytes = b""
        self.retried = 0  # transient failures recovered from (reported by the CLI)

    # -- wake-up ---------------------------------------------------------------------------
    def probe(self) -> str:
        """One 0x7F: "rom" (ACK, or NACK when already awake: it took 0x7F 0x7F as a bad command),
        "chatter" (bytes that are not the ROM's single-byte answer: an application talking), or
        "silent" (nothing within 0.1 s)."""
        self.port.flush_input()
        self.port.write(bytes([SYNC]))
        answer = self.port.read(1, 0.1)
        if not answer:
            return "silent"
        # The ROM answers 0x7F with exactly one byte; more bytes behind it are an application's
        # chatter, even when the first happens to be 0x79 or 0x1F.
        extra = self.port.read(64, 0.0)
        return "rom" if answer[0] in (ACK, NACK) and not extra else "chatter"

    def try_sync(self, window: float) -> bool:
        """Probe until the ROM answers; False if it did not within `window` seconds."""
        deadline = time.monotonic() + window
        while True:
            if self.probe() == "rom":
                return True
            if time.monotonic() >= deadline:
                return False

    def sync(self, window: float) -> None:
        if not self.try_sync(window):
            raise SyncError(
                "no answer from the bootloader on %s after %.0f s: check TX/RX are crossed, GND is "
                "shared, BOOT0 is high during reset, and the baud/parity (--baud, --parity)"
                % (self.port.name, window))

    # -- low level -------------------------------------------------------------------------
    def _expect_ack(self, phase: str, timeout: float = CMD_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout
        while True:
            answer = self.port.read(1, max(0.0, deadline - time.monotonic()))
            if not answer:
                raise BootTimeout("no answer to the %s within %.1f s" % (phase, timeout))
            if answer[0] == ACK:
                return
            if answer[0] == NACK:
                raise NackError("NACK on the %s" % phase)
            if answer[0] == BUSY:
                continue  # still erasing/programming: keep waiting until the deadline
            raise LinkError("unexpected byte 0x%02X in answer to the %s" % (answer[0], phase))

    def _command(self, code: int) -> None:
        self.port.write(bytes([code, code ^ 0xFF]))
        self._expect_ack("command byte")

    def _read_exact(self, n: int, phase: str, timeout: float = CMD_TIMEOUT_S) -> bytes:
        data = self.port.read(n, timeout)
        if len(data) < n:
            raise BootTimeout("got %d of %d bytes of the %s before the timeout" % (len(data), n, phase))
        return data

    def resync(self) -> bool:
        """Bring the ROM back to waiting for a command; False if it answers nothing at all.

        A burst of 0xFF longer than any command tail completes whatever it was waiting for (NACK:
        no valid command or checksum can be made of 0xFF bytes, and a WRITE of 0xFF changes no
        flash); the rest of the burst is taken as bad commands, two bytes per NACK. The ROM then
        holds at most one odd byte, which single fillers flush out with one more NACK."""
        bt = self.port.byte_time
        self.port.write(b"\xff" * RESYNC_BURST)
        if not self.port.read(1, RESYNC_WAIT_S + 2 * RESYNC_BURST * bt):
            return False
        self._drain()
        for _ in range(3):
            self.port.write(b"\xff")
            answer = self.port.read(1, RESYNC_WAIT_S + 2 * bt)
            if answer and answer[0] == NACK:
                self._drain()
                return True
        return False

    def _drain(self) -> None:
        """Read until the line has been quiet for a moment (stray NACKs from a resync)."""
        while self.port.read(256, 0.02):
            pass

    def retrying(self, action: Callable[[], T], what: str) -> T:
        """Run `action`, resynchronising and retrying after a transient failure."""
        attempt = 0
        while True:
            try:
                return action()
            except LinkError as exc:
                attempt += 1
                if attempt > self.retries:
                    hint = ""
                    if isinstance(exc, NackError) and "command byte" in str(exc):
                        hint = ("; the chip refuses the command itself, as it does with readout "
                                "protection (RDP) active (removing RDP mass-erases the chip)")
                    raise type(exc)("%s: %s (%d attempts)%s" % (what, exc, attempt, hint)) from exc
                if not self.resync():
                    raise BootTimeout("%s: %s, and the bootloader no longer answers" % (what, exc)) from exc
                self.retried += 1

    # -- commands --------------------------------------------------------------------------
    def get(self) -> tuple[int, bytes]:
        """GET: bootloader version and the commands it supports."""
        def run() -> tuple[int, bytes]:
            self._command(GET)
            n = self._read_exact(1, "reply")[0]
            body = self._read_exact(n + 1, "reply")
            self._expect_ack("reply")
            return body[0], bytes(body[1:])
        self.version, self.commands = self.retrying(run, "GET")
        return self.version, self.commands

    def get_id(self) -> int:
        def run() -> int:
            self._command(GET_ID)
            n = self._read_exact(1, "reply")[0]
            pid = int.from_bytes(self._read_exact(n + 1, "reply"), "big")
            self._expect_ack("reply")
            return pid
        return self.retrying(run, "GET_ID")

    def read_memory(self, addr: int, n: int) -> bytes:
        assert 0 < n <= BLOCK
        what = "READ_MEMORY at 0x%08X" % addr

        def run() -> bytes:
            self._command(READ_MEMORY)
            self.port.write(_address(addr))
            self._expect_ack("address")
            self.port.write(bytes([n - 1, (n - 1) ^ 0xFF]))
            self._expect_ack("length")
            return self._read_exact(n, "data")
        return self.retrying(run, what)

    def write_memory(self, addr: int, data: bytes) -> None:
        assert 0 < len(data) <= BLOCK and len(data) % 4 == 0 and addr % 4 == 0
        what = "WRITE_MEMORY of %d bytes at 0x%08X" % (len(data), addr)
        frame = bytes([len(data) - 1]) + data
        frame += bytes([_xor(frame)])

        def run() -> None:
            self._command(WRITE_MEMORY)
            self.port.write(_address(addr))
            self._expect_ack("address")
            self.port.write(frame)
            self._expect_ack("data")
        self.retrying(run, what)

    @property
    def extended_erase(self) -> bool:
        if EXTENDED_ERASE in self.commands:
            return True
        if ERASE in self.commands:
            return False
        raise LinkError("the bootloader offers neither ERASE (0x43) nor EXTENDED_ERASE (0x44)")

    def erase_sectors(self, sectors: list[int]) -> None:
        """Erase the given sectors in one command (ERASE or EXTENDED_ERASE, as GET said)."""
        if self.extended_erase:
            body = (len(sectors) - 1).to_bytes(2, "big") + b"".join(s.to_bytes(2, "big") for s in sectors)
            code = EXTENDED_ERASE
        else:
            body = bytes([len(sectors) - 1] + sectors)
            code = ERASE
        body += bytes([_xor(body)])
        what = "%s of sectors %s" % (NAMES[code], ",".join(map(str, sectors)))

        def run() -> None:
            self._command(code)
            self.port.write(body)
            self._expect_ack("sector list", SECTOR_ERASE_S * len(sectors) + CMD_TIMEOUT_S)
        self.retrying(run, what)

    def mass_erase(self) -> None:
        code = EXTENDED_ERASE if self.extended_erase else ERASE
        body = b"\xff\xff\x00" if code == EXTENDED_ERASE else b"\xff\x00"
        what = "%s (mass erase)" % NAMES[code]

        def run() -> None:
            self._command(code)
            self.port.write(body)
            self._expect_ack("mass erase code", MASS_ERASE_S)
        self.retrying(run, what)

    def go(self, addr: int) -> None:
        what = "GO to 0x%08X" % addr

        def run() -> None:
            self._command(GO)
            self.port.write(_address(addr))
            self._expect_ack("address")
        self.retrying(run, what)
