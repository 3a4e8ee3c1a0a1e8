"""ELF32 loader: the PT_LOAD segments with file bytes, at their physical (load) addresses.

Physical, not virtual: a Cortex-M image's .data is linked to run in RAM (VMA) but stored in flash
(LMA), and the flash copy is what the chip needs. Parsed with `struct` from the ELF spec.
"""
from __future__ import annotations

import struct

from tools.stm32boot.errors import ImageError

PT_LOAD = 1
_IDENT = struct.Struct("<4sBBB")


def parse(raw: bytes, path: str) -> list[tuple[int, bytes]]:
    if len(raw) < 52 or raw[:4] != b"\x7fELF":
        raise ImageError("%s: not an ELF file (bad magic or too short)" % path)
    _, ei_class, ei_data, _ = _IDENT.unpack_from(raw, 0)
    if ei_class != 1:
        raise ImageError("%s: 64-bit ELF; an STM32 image is ELF32" % path)
    endian = {1: "<", 2: ">"}.get(ei_data)
    if endian is None:
        raise ImageError("%s: ELF with unknown byte order %d" % (path, ei_data))
    # e_type, e_machine, e_version, e_entry, e_phoff, e_shoff, e_flags, e_ehsize, e_phentsize, e_phnum
    (_, _, _, _, phoff, _, _, _, phentsize, phnum) = struct.unpack_from(endian + "HHIIIIIHHH", raw, 16)
    if phnum == 0:
        raise ImageError("%s: ELF has no program headers (an object file, not a linked image?)" % path)
    if phentsize < 32 or phoff + phnum * phentsize > len(raw):
        raise ImageError("%s: ELF program header table is truncated" % path)
    pieces = []
    for i in range(phnum):
        p_type, p_offset, _, p_paddr, p_filesz, _, _, _ = struct.unpack_from(
            endian + "8I", raw, phoff + i * phentsize)
        if p_type != PT_LOAD or p_filesz == 0:
            continue  # .bss and friends take no flash
        if p_offset + p_filesz > len(raw):
            raise ImageError("%s: ELF segment %d runs past the end of the file (truncated?)" % (path, i))
        pieces.append((p_paddr, raw[p_offset:p_offset + p_filesz]))
    if not pieces:
        raise ImageError("%s: ELF has no loadable segment with data" % path)
    return pieces
