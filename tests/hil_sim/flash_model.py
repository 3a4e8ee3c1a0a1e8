"""Memory of a simulated STM32F405 as its ROM bootloader sees it: flash with sector erase, RAM, ROM.

Flash behaves like NOR flash: erased bytes read 0xFF and programming can only clear bits
(`new = old & data`), so writing over unerased flash reads back wrong, as on the chip. That is
what lets a flasher's verify step be tested for real.
"""
from __future__ import annotations

from dataclasses import dataclass

FLASH_BASE = 0x0800_0000
FLASH_SIZE = 1024 * 1024
# STM32F405 (RM0090 table 5): 4 x 16 KiB, 1 x 64 KiB, 7 x 128 KiB.
SECTOR_SIZES = (16 * 1024,) * 4 + (64 * 1024,) + (128 * 1024,) * 7

SYSTEM_BASE, SYSTEM_SIZE = 0x1FFF_0000, 30 * 1024      # the ROM bootloader itself
OTP_BASE, OTP_SIZE = 0x1FFF_7800, 528
OPTION_BASE, OPTION_SIZE = 0x1FFF_C000, 16
RAM_BASE, RAM_SIZE = 0x2000_0000, 128 * 1024           # SRAM1 + SRAM2
RAM_BOOTLOADER_USE = 0x3000                            # AN2606: the ROM keeps the first 12 KiB


def sector_starts() -> list[int]:
    """Absolute start address of every flash sector, in order."""
    starts, addr = [], FLASH_BASE
    for size in SECTOR_SIZES:
        starts.append(addr)
        addr += size
    return starts


@dataclass
class Region:
    name: str
    base: int
    data: bytearray
    writable_from: int | None  # first address WRITE_MEMORY may touch; None = read-only
    is_flash: bool = False

    def contains(self, addr: int, length: int) -> bool:
        return self.base <= addr and addr + length <= self.base + len(self.data)


class ChipMemory:
    """The address space READ/WRITE/GO/ERASE act on."""

    def __init__(self) -> None:
        self.flash = bytearray(b"\xff" * FLASH_SIZE)
        option = bytearray(b"\xff" * OPTION_SIZE)
        option[0:2] = b"\xec\xaa"       # USER options, RDP level 0 (0xAA)
        option[8:10] = b"\xff\x0f"      # nWRP: no sector write-protected
        self.regions = [
            Region("flash", FLASH_BASE, self.flash, FLASH_BASE, is_flash=True),
            Region("system memory", SYSTEM_BASE, bytearray(SYSTEM_SIZE), None),
            Region("OTP", OTP_BASE, bytearray(b"\xff" * OTP_SIZE), None),
            Region("option bytes", OPTION_BASE, option, None),
            Region("RAM", RAM_BASE, bytearray(RAM_SIZE), RAM_BASE + RAM_BOOTLOADER_USE),
        ]

    def region(self, addr: int, length: int) -> Region | None:
        """The one region holding [addr, addr+length), or None (the ROM NACKs such an address)."""
        for r in self.regions:
            if r.contains(addr, length):
                return r
        return None

    def read(self, addr: int, length: int) -> bytes | None:
        r = self.region(addr, length)
        if r is None:
            return None
        off = addr - r.base
        return bytes(r.data[off:off + length])

    def write(self, addr: int, data: bytes) -> bool:
        """Program flash (bits can only be cleared) or store into RAM; False = the ROM NACKs."""
        r = self.region(addr, len(data))
        if r is None or r.writable_from is None or addr < r.writable_from:
            return False
        off = addr - r.base
        if r.is_flash:
            # Flash is programmed a word at a time; the ROM refuses ragged writes.
            if addr % 4 or len(data) % 4:
                return False
            for i, b in enumerate(data):
                r.data[off + i] &= b
        else:
            r.data[off:off + len(data)] = data
        return True

    def can_execute(self, addr: int) -> bool:
        r = self.region(addr, 8)  # GO reads the stack pointer and reset vector there
        return r is not None and (r.is_flash or r.name == "RAM")

    def erase_sector(self, index: int) -> bool:
        if not 0 <= index < len(SECTOR_SIZES):
            return False
        start = sector_starts()[index] - FLASH_BASE
        self.flash[start:start + SECTOR_SIZES[index]] = b"\xff" * SECTOR_SIZES[index]
        return True

    def mass_erase(self) -> None:
        self.flash[:] = b"\xff" * FLASH_SIZE

    def load_flash(self, image: bytes, offset: int = 0) -> None:
        """Preload flash content (e.g. a previous firmware), as if programmed before this session."""
        if offset + len(image) > FLASH_SIZE:
            raise ValueError("preload image of %d bytes does not fit in flash" % len(image))
        self.flash[offset:offset + len(image)] = image
