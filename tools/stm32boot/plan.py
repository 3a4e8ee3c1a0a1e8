"""What a run will do to the chip, decided before the port is touched (and printed by --dry-run)."""
from __future__ import annotations

from dataclasses import dataclass

from tools.stm32boot.chip import Chip, Sector
from tools.stm32boot.errors import ImageError
from tools.stm32boot.image import Image, word_aligned
from tools.stm32boot.session import BLOCK

ERASE_MODES = ("app", "all", "none")


@dataclass(frozen=True)
class Plan:
    image: Image                       # word-aligned: what is actually written and verified
    chip: Chip
    erase: str                         # "app" (covered sectors), "all" (mass erase), "none"
    sectors: tuple[Sector, ...]        # erased when erase == "app"
    blocks: tuple[tuple[int, bytes], ...]  # (address, data) of each WRITE, in order
    skipped: int                       # blocks of all 0xFF not written (erased flash holds them)
    verify: bool
    go: int | None                     # GO address, only reached after a good verify

    def lines(self) -> list[str]:
        img, out = self.image, []
        out.append("image: %s (%s), %d bytes in %d segment%s, 0x%08X-0x%08X"
                   % (img.path, img.kind, img.size, len(img.segments),
                      "" if len(img.segments) == 1 else "s", img.base, img.end - 1))
        if self.erase == "all":
            out.append("erase: whole flash (mass erase, %d KiB)" % (self.chip.flash_size // 1024))
        elif self.erase == "none":
            out.append("erase: none (--erase none: flash must already be erased)")
        else:
            out.append("erase: sector%s %s (%d KiB, 0x%08X-0x%08X)" % (
                "" if len(self.sectors) == 1 else "s",
                ",".join(str(s.index) for s in self.sectors),
                sum(s.size for s in self.sectors) // 1024,
                self.sectors[0].start, self.sectors[-1].end - 1))
        out.append("write: %d bytes in %d blocks of up to %d bytes%s" % (
            sum(len(d) for _, d in self.blocks), len(self.blocks), BLOCK,
            ", %d all-0xFF blocks skipped" % self.skipped if self.skipped else ""))
        out.append("verify: %s" % ("read back %d bytes" % img.size if self.verify else "no"))
        out.append("go: %s" % ("0x%08X (after a good verify)" % self.go if self.go is not None else "no"))
        return out


def make_plan(image: Image, chip: Chip, erase: str, verify: bool, go: bool) -> Plan:
    if image.size > chip.flash_size:
        raise ImageError("%s: image is %d bytes, larger than the %s's %d KiB flash"
                         % (image.path, image.size, chip.name, chip.flash_size // 1024))
    for seg in image.segments:
        if seg.address < chip.flash_base or seg.end > chip.flash_end:
            raise ImageError("%s: data at 0x%08X-0x%08X lies outside the %s's flash (0x%08X-0x%08X)"
                             % (image.path, seg.address, seg.end - 1, chip.name,
                                chip.flash_base, chip.flash_end - 1))
    aligned = word_aligned(image)
    # A block of 0xFF is skipped: programming 0xFF clears no bit, so it cannot change flash
    # (erased or not); verify still reads it back.
    all_blocks = [(seg.address + off, seg.data[off:off + BLOCK])
                  for seg in aligned.segments for off in range(0, len(seg.data), BLOCK)]
    blocks = tuple(b for b in all_blocks if b[1].count(0xFF) != len(b[1]))
    sectors = tuple(chip.sectors_for(aligned.ranges())) if erase == "app" else ()
    return Plan(aligned, chip, erase, sectors, blocks, len(all_blocks) - len(blocks),
                verify or go, aligned.base if go else None)
