"""A firmware image: the bytes to put at each address, whatever file format it came from."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tools.stm32boot.errors import ImageError


@dataclass(frozen=True)
class Segment:
    address: int
    data: bytes

    @property
    def end(self) -> int:
        return self.address + len(self.data)


@dataclass(frozen=True)
class Image:
    path: str
    kind: str                      # "bin", "elf" or "hex"
    segments: tuple[Segment, ...]  # sorted, non-overlapping, adjacent ones merged

    @property
    def base(self) -> int:
        """Lowest address: where the vector table is, so where GO jumps."""
        return self.segments[0].address

    @property
    def end(self) -> int:
        return self.segments[-1].end

    @property
    def size(self) -> int:
        return sum(len(s.data) for s in self.segments)

    def ranges(self) -> list[tuple[int, int]]:
        return [(s.address, s.end) for s in self.segments]


def make_image(path: str, kind: str, pieces: list[tuple[int, bytes]]) -> Image:
    """Sort and merge (address, data) pieces; overlapping pieces are an error in the file."""
    pieces = sorted((a, bytes(d)) for a, d in pieces if d)
    if not pieces:
        raise ImageError("%s: no data to flash (empty image)" % path)
    merged: list[list] = []
    for addr, data in pieces:
        if merged and addr < merged[-1][0] + len(merged[-1][1]):
            raise ImageError("%s: data overlaps at 0x%08X" % (path, addr))
        if merged and addr == merged[-1][0] + len(merged[-1][1]):
            merged[-1][1] += data
        else:
            merged.append([addr, bytearray(data)])
    return Image(path, kind, tuple(Segment(a, bytes(d)) for a, d in merged))


def word_aligned(image: Image) -> Image:
    """Pad every segment to 4-byte boundaries with 0xFF: flash is programmed in words, and 0xFF
    leaves erased flash as it is, so the padding changes nothing on the chip."""
    out: list[tuple[int, bytearray]] = []
    for s in image.segments:
        start, end = s.address & ~3, (s.end + 3) & ~3
        buf = bytearray(b"\xff" * (end - start))
        buf[s.address - start:s.address - start + len(s.data)] = s.data
        if out and start <= out[-1][0] + len(out[-1][1]):
            # Touches or shares a word with the previous segment: merge. Where they overlap one
            # side is padding (0xFF), so AND keeps the real byte.
            prev_start, prev = out[-1]
            shared = len(prev) - (start - prev_start)
            for i in range(shared):
                prev[start - prev_start + i] &= buf[i]
            prev += buf[shared:]
        else:
            out.append((start, buf))
    return Image(image.path, image.kind, tuple(Segment(a, bytes(d)) for a, d in out))


def load_image(path: str, base: int | None = None) -> Image:
    """Load .bin (at `base`, default 0x08000000), .elf or .hex; the format comes from the
    extension, or from the ELF magic for a file without one."""
    from tools.stm32boot import elf, ihex  # local: keeps this module the model only

    p = Path(path)
    try:
        raw = p.read_bytes()
    except IsADirectoryError:
        raise ImageError("%s: is a directory, not a firmware file" % path) from None
    except OSError as exc:
        raise ImageError("cannot read %s: %s" % (path, exc.strerror or exc)) from exc
    ext = p.suffix.lower()
    if ext in (".hex", ".ihex", ".ihx"):
        kind = "hex"
    elif ext == ".elf" or (ext in ("", ".axf", ".out") and raw[:4] == b"\x7fELF"):
        kind = "elf"
    elif ext == ".bin":
        kind = "bin"
    else:
        raise ImageError("%s: unknown firmware type %r (expected .bin, .elf or .hex)"
                         % (path, ext or "no extension"))
    if kind != "bin" and base is not None:
        raise ImageError("%s: --base applies to .bin images only (a %s file holds its addresses)"
                         % (path, kind))
    if kind == "hex":
        return make_image(path, kind, ihex.parse(raw, path))
    if kind == "elf":
        return make_image(path, kind, elf.parse(raw, path))
    return make_image(path, kind, [(0x0800_0000 if base is None else base, raw)])
