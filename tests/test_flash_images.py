"""Image loaders (.bin/.elf/.hex), word alignment and the erase/write plan, without a chip."""
from __future__ import annotations

import struct
from pathlib import Path

import pytest

from tests.hil_sim.boot_harness import objcopy
from tools.stm32boot.chip import STM32F405
from tools.stm32boot.errors import ImageError
from tools.stm32boot.image import Segment, Image, load_image, word_aligned
from tools.stm32boot.plan import make_plan


def _rec(rtype: int, offset: int, data: bytes) -> str:
    body = bytes([len(data)]) + offset.to_bytes(2, "big") + bytes([rtype]) + data
    return ":" + (body + bytes([(-sum(body)) & 0xFF])).hex().upper()


def test_elf_uses_physical_addresses_like_objcopy(tiny_elf: Path, tmp_path: Path) -> None:
    image = load_image(str(tiny_elf))
    reference = objcopy(tiny_elf, "binary", tmp_path / "ref.bin").read_bytes()
    # .data runs at 0x20000000 but is stored after .text: one contiguous flash segment.
    assert [(s.address, len(s.data)) for s in image.segments] == [(0x0800_0000, len(reference))]
    assert image.segments[0].data == reference
    assert image.kind == "elf"


def test_objcopy_hex_matches_elf(tiny_elf: Path, tmp_path: Path) -> None:
    hex_image = load_image(str(objcopy(tiny_elf, "ihex", tmp_path / "ref.hex")))
    assert hex_image.segments == load_image(str(tiny_elf)).segments


def test_hex_segment_and_linear_addresses_and_gaps(tmp_path: Path) -> None:
    lines = [
        _rec(0x02, 0, b"\xf0\x00"),                           # segment base 0xF0000 (<< 4)
        _rec(0x00, 0x0010, b"\x01\x02\x03\x04"),
        _rec(0x04, 0, b"\x08\x01"),                           # linear base 0x08010000
        _rec(0x00, 0x0000, b"\xaa" * 16),
        _rec(0x00, 0x0010, b"\xbb" * 3),                      # adjacent: merged
        _rec(0x05, 0, b"\x08\x00\x00\x09"),                   # start address: ignored
        _rec(0x01, 0, b""),
    ]
    path = tmp_path / "gaps.hex"
    path.write_text("\r\n".join(lines) + "\r\n")
    image = load_image(str(path))
    assert image.segments == (Segment(0x000F_0010, b"\x01\x02\x03\x04"),
                              Segment(0x0801_0000, b"\xaa" * 16 + b"\xbb" * 3))


@pytest.mark.parametrize("mutate, message", [
    (lambda ls: ls[:1] + [ls[1][:-2] + "00"] + ls[2:], "line 2: checksum mismatch"),
    (lambda ls: ls[:-1], "no end-of-file record"),
    (lambda ls: ls[:1] + ["0400000000"] + ls[1:], "line 2: record does not start with ':'"),
    (lambda ls: ls[:1] + [":04000000ZZ"] + ls[1:], "line 2: not hexadecimal"),
    (lambda ls: ls[:1] + [":0500000001020304F6"] + ls[1:], "line 2: record length does not match"),
    (lambda ls: ls + [_rec(0, 0, b"\x00")], "data after the end-of-file record"),
])
def test_hex_errors_name_file_and_line(tmp_path: Path, mutate, message: str) -> None:
    good = [_rec(0x04, 0, b"\x08\x00"), _rec(0x00, 0, b"\x01\x02\x03\x04"), _rec(0x01, 0, b"")]
    path = tmp_path / "bad.hex"
    path.write_text("\n".join(mutate(good)) + "\n")
    with pytest.raises(ImageError) as err:
        load_image(str(path))
    assert str(path) in str(err.value) and message in str(err.value)


def test_hex_overlapping_records_are_rejected(tmp_path: Path) -> None:
    path = tmp_path / "overlap.hex"
    path.write_text("\n".join([_rec(0, 0, b"\x01\x02"), _rec(0, 1, b"\x03"), _rec(1, 0, b"")]))
    with pytest.raises(ImageError, match="overlaps at 0x00000001"):
        load_image(str(path))


def _elf_bytes(segments: list[tuple[int, int, int, bytes]]) -> bytes:
    """A minimal ELF32 LE: (p_type, p_paddr, p_memsz, data) program headers, no sections."""
    phoff, n = 52, len(segments)
    data_off = phoff + 32 * n
    head = b"\x7fELF" + bytes([1, 1, 1]) + bytes(9)
    head += struct.pack("<HHIIIIIHHHHHH", 2, 40, 1, 0x0800_0009, phoff, 0, 0, 52, 32, n, 40, 0, 0)
    phdrs, blobs = b"", b""
    for p_type, paddr, memsz, blob in segments:
        phdrs += struct.pack("<8I", p_type, data_off + len(blobs), 0x2000_0000, paddr, len(blob),
                             memsz, 6, 4)
        blobs += blob
    return head + phdrs + blobs


def test_elf_skips_bss_and_non_load_segments(tmp_path: Path) -> None:
    path = tmp_path / "hand.elf"
    path.write_bytes(_elf_bytes([(1, 0x0800_0000, 8, b"\x11" * 8), (1, 0x2000_0000, 64, b""),
                                 (4, 0x0800_1000, 4, b"NOTE"), (1, 0x0800_4000, 4, b"\x22" * 4)]))
    assert load_image(str(path)).segments == (Segment(0x0800_0000, b"\x11" * 8),
                                              Segment(0x0800_4000, b"\x22" * 4))


@pytest.mark.parametrize("content, name, message", [
    (b"\x7fELF\x01\x01\x01" + bytes(20), "short.elf", "not an ELF file"),
    (b"\x7fELF\x02\x01\x01" + bytes(60), "wide.elf", "64-bit ELF"),
    (b"hello", "text.elf", "not an ELF file"),
    (b"", "empty.bin", "empty image"),
    (b"\x00" * 4, "fw.txt", "unknown firmware type"),
    (_elf_bytes([(1, 0x0800_0000, 8, b"\x11" * 8)])[:-4], "cut.elf", "truncated"),
])
def test_malformed_files(tmp_path: Path, content: bytes, name: str, message: str) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ImageError, match=message) as err:
        load_image(str(path))
    assert str(path) in str(err.value)


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ImageError, match="cannot read .*missing.bin"):
        load_image(str(tmp_path / "missing.bin"))


def test_bin_base_and_base_refused_for_elf(tmp_path: Path, tiny_elf: Path) -> None:
    path = tmp_path / "a.bin"
    path.write_bytes(b"\x01" * 10)
    assert load_image(str(path), 0x0802_0000).segments == (Segment(0x0802_0000, b"\x01" * 10),)
    with pytest.raises(ImageError, match="--base applies to .bin"):
        load_image(str(tiny_elf), 0x0802_0000)


def test_word_alignment_pads_with_ff_and_merges_shared_words() -> None:
    image = Image("x", "hex", (Segment(0x0800_0001, b"\x01\x02"), Segment(0x0800_0005, b"\x03")))
    assert word_aligned(image).segments == (Segment(0x0800_0000, b"\xff\x01\x02\xff\xff\x03\xff\xff"),)


def test_plan_erases_only_covered_sectors() -> None:
    # 16 KiB + 1 byte from the start covers sectors 0 and 1; a piece in the 64 KiB sector 4.
    image = Image("x", "hex", (Segment(0x0800_0000, b"\x00" * (16 * 1024 + 1)),
                               Segment(0x0801_0000, b"\x00" * 4)))
    plan = make_plan(image, STM32F405, "app", verify=False, go=False)
    assert [s.index for s in plan.sectors] == [0, 1, 4]
    assert [(a, len(d)) for a, d in plan.blocks[-2:]] == [(0x0800_4000, 4), (0x0801_0000, 4)]
    assert len(plan.blocks) == 64 + 1 + 1
    assert plan.go is None and not plan.verify
    go_plan = make_plan(image, STM32F405, "app", verify=False, go=True)
    assert go_plan.verify and go_plan.go == 0x0800_0000  # --go implies verify


def test_plan_last_sector_boundary() -> None:
    image = Image("x", "bin", (Segment(0x080E_0000 - 4, b"\x00" * 8),))
    assert [s.index for s in make_plan(image, STM32F405, "app", False, False).sectors] == [10, 11]


@pytest.mark.parametrize("segment, message", [
    (Segment(0x0810_0000 - 4, b"\x00" * 8), "outside the STM32F405's flash"),
    (Segment(0x2000_0000, b"\x00" * 8), "outside the STM32F405's flash"),
    (Segment(0x0800_0000, b"\x00" * (1024 * 1024 + 4)), "larger than the STM32F405's 1024 KiB flash"),
])
def test_plan_rejects_images_not_in_flash(segment: Segment, message: str) -> None:
    with pytest.raises(ImageError, match=message):
        make_plan(Image("fw.bin", "bin", (segment,)), STM32F405, "app", False, False)


def test_plan_skips_blocks_of_erased_value_but_verifies_them() -> None:
    data = b"\x01" * 256 + b"\xff" * 512 + b"\x02" * 10
    plan = make_plan(Image("x", "bin", (Segment(0x0800_0000, data),)), STM32F405, "app", True, False)
    assert [(a, len(d)) for a, d in plan.blocks] == [(0x0800_0000, 256), (0x0800_0300, 12)]
    assert plan.skipped == 2 and plan.image.size == 780  # verify covers the whole padded image
    assert "2 all-0xFF blocks skipped" in plan.lines()[2]
