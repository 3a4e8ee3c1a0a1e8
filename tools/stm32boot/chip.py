"""The target chip: STM32F405/407/415/417 (PID 0x413), flash map from RM0090 table 5."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Sector:
    index: int
    start: int
    size: int

    @property
    def end(self) -> int:
        return self.start + self.size


@dataclass(frozen=True)
class Chip:
    name: str
    pid: int
    flash_base: int
    sectors: tuple[Sector, ...]

    @property
    def flash_size(self) -> int:
        return sum(s.size for s in self.sectors)

    @property
    def flash_end(self) -> int:
        return self.flash_base + self.flash_size

    def sectors_for(self, ranges: list[tuple[int, int]]) -> list[Sector]:
        """Sectors touched by any [start, end) range, in order."""
        return [s for s in self.sectors if any(a < s.end and s.start < b for a, b in ranges)]


def _sectors(base: int, sizes: list[int]) -> tuple[Sector, ...]:
    out, addr = [], base
    for i, size in enumerate(sizes):
        out.append(Sector(i, addr, size))
        addr += size
    return tuple(out)


KIB = 1024
STM32F405 = Chip("STM32F405", 0x0413, 0x0800_0000,
                 _sectors(0x0800_0000, [16 * KIB] * 4 + [64 * KIB] + [128 * KIB] * 7))
