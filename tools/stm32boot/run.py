"""One run of tools/flash.py: image -> plan -> enter the bootloader -> erase, write, verify, GO."""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from tools.stm32boot import entry
from tools.stm32boot.chip import STM32F405, Chip
from tools.stm32boot.errors import (ChipError, FlashError, ImageError, LinkError, PortError,
                                    UsageError, VerifyError)
from tools.stm32boot.image import load_image
from tools.stm32boot.plan import Plan, make_plan
from tools.stm32boot.port import Port, resolve_parity
from tools.stm32boot.progress import Progress
from tools.stm32boot.session import BLOCK, Session


@dataclass(frozen=True)
class Options:
    port: str
    firmware: str | None
    baud: int = 115200
    parity: str = "auto"
    enter: str = "via-app"
    reset_map: str | None = None
    verify: bool = False
    go: bool = False
    erase: str = "app"
    dry_run: bool = False
    base: int | None = None
    sync_timeout: float | None = None
    read_back: str | None = None
    length: int | None = None


def _sync_window(opts: Options, interactive: bool) -> float:
    if opts.sync_timeout is not None:
        return opts.sync_timeout
    return 30.0 if opts.enter == "manual" and not interactive else 5.0


def _connect(opts: Options, port: Port, session: Session, progress: Progress, chip: Chip,
             rmap: entry.ResetMap) -> None:
    """Enter the bootloader, learn its commands, and check it is the chip we expect."""
    interactive = sys.stdin.isatty() and sys.stdout.isatty()
    window = _sync_window(opts, interactive)
    if opts.enter == "dtr-rts":
        how = entry.enter_dtr_rts(port, session, rmap, window)
    elif opts.enter == "manual":
        how = entry.enter_manual(port, session, window, interactive)
    else:
        how = entry.enter_via_app(port, session, window)
    version, _ = session.get()
    pid = session.get_id()
    if pid != chip.pid:
        raise ChipError("chip id 0x%04X is not the expected %s (0x%04X): wrong board or wrong image?"
                        % (pid, chip.name, chip.pid))
    progress.info("bootloader: %s; version %d.%d, chip id 0x%04X (%s), %s"
                  % (how, version >> 4, version & 15, pid, chip.name,
                     "extended erase" if session.extended_erase else "legacy erase"))


def _erase(plan: Plan, session: Session, progress: Progress) -> None:
    if plan.erase == "none":
        return
    progress.info(plan.lines()[1])
    if plan.erase == "all":
        session.mass_erase()
    else:
        session.erase_sectors([s.index for s in plan.sectors])


def _write(plan: Plan, session: Session, progress: Progress) -> None:
    total = sum(len(d) for _, d in plan.blocks)
    done = 0
    progress.start("write", total)
    for addr, data in plan.blocks:
        try:
            session.write_memory(addr, data)
        except (LinkError, PortError) as exc:
            progress.finish()
            raise type(exc)("write stopped at 0x%08X after %d of %d bytes: %s"
                            % (addr, done, total, exc)) from exc
        done += len(data)
        progress.update(done)
    progress.finish()


def _verify(plan: Plan, session: Session, progress: Progress) -> None:
    progress.start("verify", plan.image.size)
    done = 0
    for seg in plan.image.segments:
        for off in range(0, len(seg.data), BLOCK):
            want = seg.data[off:off + BLOCK]
            got = session.read_memory(seg.address + off, len(want))
            if got != want:
                progress.finish()
                i = next(k for k in range(len(want)) if got[k] != want[k])
                raise VerifyError("verify failed: first difference at 0x%08X (flash 0x%02X, image "
                                  "0x%02X)%s" % (seg.address + off + i, got[i], want[i],
                                                 "; not starting it (no GO)" if plan.go is not None else ""))
            done += len(want)
            progress.update(done)
    progress.finish()


def _read_back(opts: Options, session: Session, progress: Progress, chip: Chip) -> None:
    base = chip.flash_base if opts.base is None else opts.base
    length = opts.length
    if length is None or length <= 0:
        raise FlashError("--read-back needs --length N (bytes to read from --base)")
    if base < chip.flash_base or base + length > chip.flash_end:
        raise ImageError("--read-back 0x%08X-0x%08X lies outside the %s's flash (0x%08X-0x%08X)"
                         % (base, base + length - 1, chip.name, chip.flash_base, chip.flash_end - 1))
    out = bytearray()
    progress.start("read", length)
    while len(out) < length:
        out += session.read_memory(base + len(out), min(BLOCK, length - len(out)))
        progress.update(len(out))
    progress.finish()
    try:
        Path(opts.read_back).write_bytes(out)
    except OSError as exc:
        raise FlashError("cannot write %s: %s" % (opts.read_back, exc.strerror or exc)) from exc
    progress.info("read-back: %d bytes from 0x%08X written to %s" % (length, base, opts.read_back))


def run(opts: Options, progress: Progress, chip: Chip = STM32F405) -> int:
    rmap = entry.parse_reset_map(opts.reset_map)  # a bad --reset-map is reported before anything
    if not opts.port and not opts.dry_run:
        raise UsageError("--port PORT is required (only --dry-run opens no port)")
    plan = None
    if opts.read_back is None:
        if not opts.firmware:
            raise FlashError("no FIRMWARE file given (or use --read-back F --length N)")
        image = load_image(opts.firmware, opts.base)
        plan = make_plan(image, chip, opts.erase, opts.verify, opts.go)
        if opts.dry_run:
            for line in plan.lines():
                print(line, flush=True)  # the plan is the output of a dry run, even with --quiet
            return 0
    elif opts.dry_run:
        progress.info("dry run: would read %s bytes to %s" % (opts.length, opts.read_back))
        return 0
    parity = resolve_parity(opts.parity, opts.port)
    if opts.parity == "auto" and parity == "none":
        progress.info("port: %s is a pseudo-terminal, which carries no parity: talking 8N1"
                      % opts.port)
    port = Port(opts.port, opts.baud, parity)
    session = Session(port)
    with port:
        _connect(opts, port, session, progress, chip, rmap)
        if plan is None:
            _read_back(opts, session, progress, chip)
            return 0
        progress.info(plan.lines()[0])
        _erase(plan, session, progress)
        _write(plan, session, progress)
        if plan.verify:
            _verify(plan, session, progress)
        if session.retried:
            progress.info("recovered from %d transient line error%s"
                          % (session.retried, "" if session.retried == 1 else "s"))
        if plan.go is not None:
            session.go(plan.go)
            progress.info("go: started the application at 0x%08X" % plan.go)
        if opts.enter == "dtr-rts":
            entry.leave_dtr_rts(port, rmap)  # BOOT0 low: a later reset boots the application
    return 0
