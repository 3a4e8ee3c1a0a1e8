"""`python -m tests.hil_sim bootloader --pty-link PATH ...`: a simulated STM32F405 ROM bootloader
(AN3155) on a pseudo-terminal, for flashers (ours and stm32flash) to talk to.

The pty's slave is put in raw mode and symlinked at PATH; the slave's path is printed on stdout once
ready. `--image-out` gets the whole 1 MiB of flash (offset 0 = 0x08000000) on exit (SIGTERM/SIGINT)
and after every GO. After a GO the chip runs "the application" (see boot_app.py), which goes back to
the ROM on ENTER_BOOTLOADER. See docs/flash.md.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import tty
from pathlib import Path

from tests.hil_sim.boot_link import BootLink
from tests.hil_sim.boot_rom import RomBootloader, RomOptions
from tests.hil_sim.flash_model import ChipMemory


def _int(text: str) -> int:
    return int(text, 0)


def _parser(command: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tests.hil_sim " + command,
                                 description="Simulated STM32F405 ROM bootloader (AN3155) on a pty.")
    ap.add_argument("--pty-link", required=True, metavar="PATH",
                    help="symlink to create pointing at the pty slave")
    ap.add_argument("--baud", type=int, default=115200, help="baud rate for --timing (default 115200)")
    ap.add_argument("--parity", choices=("none", "even"), default="none",
                    help="line format for --timing: none = 8N1 (10 bits/byte), even = 8E1 (11)")
    ap.add_argument("--timing", action="store_true",
                    help="deliver bytes no faster than the baud rate would (realistic transfer times)")
    ap.add_argument("--image-out", metavar="F.bin",
                    help="write the whole 1 MiB flash here on exit and after each GO")
    ap.add_argument("--image-in", metavar="F.bin",
                    help="preload flash with this content at 0x08000000 (a previously flashed chip)")
    ap.add_argument("--app-mode", action="store_true",
                    help="start as our application; ENTER_BOOTLOADER switches to the ROM")
    ap.add_argument("--app-armed", action="store_true",
                    help="with --app-mode: the application starts ARMED (needs DISARM and a ramp)")
    ap.add_argument("--pid", type=_int, default=0x0413, help="product id GET_ID answers (default 0x0413)")
    ap.add_argument("--legacy-erase", action="store_true",
                    help="offer ERASE 0x43 instead of EXTENDED_ERASE 0x44 (older STM32 ROMs)")
    ap.add_argument("--nack-write-block", type=int, metavar="N",
                    help="NACK the N-th WRITE_MEMORY command (0-based, counting every attempt)")
    ap.add_argument("--nack-repeat", type=int, default=1, metavar="K",
                    help="with --nack-write-block: NACK K consecutive writes from there (default 1)")
    ap.add_argument("--drop-byte-at", type=int, action="append", default=[], metavar="N",
                    help="lose the N-th byte received from the host (0-based; repeatable)")
    ap.add_argument("--stall-after", type=int, metavar="N",
                    help="go silent for good after N bytes received from the host")
    ap.add_argument("--ignore-erase", action="store_true",
                    help="ACK erase commands without erasing (a worn-out chip; with --image-in)")
    ap.add_argument("--readout-protected", action="store_true",
                    help="RDP level 1: READ/WRITE/GO/erase are NACKed (GET and GET_ID still work)")
    ap.add_argument("--quiet", action="store_true", help="no log lines on stderr")
    return ap


class _Stop(Exception):
    pass


def _on_signal(signum: int, frame: object) -> None:
    raise _Stop()


def _dump(memory: ChipMemory, path: str | None) -> None:
    if not path:
        return
    tmp = path + ".tmp"
    Path(tmp).write_bytes(memory.flash)
    os.replace(tmp, path)  # readers never see a half-written dump


def _make_pty(link_path: str) -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    if os.path.islink(link_path):
        os.unlink(link_path)
    elif os.path.exists(link_path):
        raise SystemExit("bootloader: error: %s exists and is not a symlink" % link_path)
    os.symlink(name, link_path)
    return master, slave, name


def main(argv: list[str], command: str = "bootloader") -> int:
    args = _parser(command).parse_args(argv)
    memory = ChipMemory()
    if args.image_in:
        try:
            memory.load_flash(Path(args.image_in).read_bytes())
        except OSError as exc:
            print("bootloader: error: --image-in %s: %s" % (args.image_in, exc.strerror or exc),
                  file=sys.stderr)
            return 2
        except ValueError as exc:
            print("bootloader: error: --image-in %s: %s" % (args.image_in, exc), file=sys.stderr)
            return 2
    if args.baud <= 0:
        print("bootloader: error: --baud must be positive", file=sys.stderr)
        return 2
    try:
        master, slave, name = _make_pty(args.pty_link)
    except OSError as exc:
        print("bootloader: error: cannot create %s: %s" % (args.pty_link, exc.strerror), file=sys.stderr)
        return 2
    bits = 11 if args.parity == "even" else 10
    link = BootLink(master, byte_time=bits / args.baud if args.timing else 0.0,
                    drop_at=set(args.drop_byte_at), stall_after=args.stall_after)
    rom = RomBootloader(link, memory, RomOptions(
        pid=args.pid, legacy_erase=args.legacy_erase, nack_write_block=args.nack_write_block,
        nack_write_repeat=args.nack_repeat, ignore_erase=args.ignore_erase,
        readout_protected=args.readout_protected, log=not args.quiet))
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    print(name, flush=True)
    in_app = args.app_mode
    try:
        while True:
            if in_app:
                from tests.hil_sim.boot_app import run_app  # needs firmware.protocol only here
                run_app(link, log=not args.quiet, armed=args.app_armed)
                args.app_armed = False  # after a GO the new application boots DISARMED
            rom.serve()  # returns on GO
            _dump(memory, args.image_out)
            in_app = True  # the jump: the application runs until it is asked to go back
    except _Stop:
        pass
    finally:
        _dump(memory, args.image_out)
        if not args.quiet:
            names = {0x00: "GET", 0x01: "GET_VERSION", 0x02: "GET_ID", 0x11: "READ", 0x21: "GO",
                     0x31: "WRITE", 0x43: "ERASE", 0x44: "EXTENDED_ERASE"}
            print("bootloader: %d bytes received, %d sent, %d NACKs; commands: %s" % (
                link.rx_count, link.tx_count, rom.stats.nacks,
                ", ".join("%s %d" % (names.get(c, hex(c)), n) for c, n in sorted(rom.stats.commands.items()))),
                file=sys.stderr, flush=True)
        if os.path.islink(args.pty_link) and os.readlink(args.pty_link) == name:
            os.unlink(args.pty_link)
        os.close(master)
        os.close(slave)
    return 0

