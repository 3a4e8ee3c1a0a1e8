#!/usr/bin/env python3
"""Flash an STM32F405 through its ROM UART bootloader (ST AN3155).

    python tools/flash.py --port PORT [--baud 115200] [--verify] [--go] FIRMWARE
    python tools/flash.py --dry-run [--go] FIRMWARE          (the plan only; no port)

FIRMWARE is .bin (placed at --base, default 0x08000000), .elf or Intel .hex. Only the sectors the
image covers are erased. See docs/flash.md.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tools.stm32boot.entry import ENTRIES  # noqa: E402
from tools.stm32boot.errors import FlashError  # noqa: E402
from tools.stm32boot.plan import ERASE_MODES  # noqa: E402
from tools.stm32boot.port import PARITIES  # noqa: E402
from tools.stm32boot.progress import Progress  # noqa: E402
from tools.stm32boot.run import Options, run  # noqa: E402


def _address(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError("not an address: %r (e.g. 0x08000000)" % text) from None
    if not 0 <= value <= 0xFFFFFFFF:
        raise argparse.ArgumentTypeError("address out of 32-bit range: %r" % text)
    return value


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, like every other error of this tool
        self.exit(2, "flash.py: error: %s (see --help)\n" % message)


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="flash.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("firmware", nargs="?", metavar="FIRMWARE", help=".bin, .elf or .hex image")
    ap.add_argument("--port", help="serial port or pyserial URL (e.g. /dev/ttyUSB0); "
                                   "required unless --dry-run")
    ap.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    ap.add_argument("--parity", choices=PARITIES, default="auto",
                    help="even = the ROM's 8E1; none = 8N1; auto (default) = even, but none on a "
                         "pseudo-terminal such as the bootloader simulator (a pty carries no parity)")
    ap.add_argument("--enter", choices=ENTRIES, default="via-app",
                    help="how to reach the bootloader (default via-app: ask our firmware to jump)")
    ap.add_argument("--reset-map", metavar="SPEC",
                    help="dtr-rts wiring: swap, invert-boot0, invert-nrst, or "
                         "boot0=[!]rts|dtr,nrst=[!]rts|dtr (default boot0=rts,nrst=dtr)")
    ap.add_argument("--verify", action="store_true", help="read the image back and compare")
    ap.add_argument("--go", action="store_true",
                    help="start the image at its base after a good verify (implies --verify)")
    ap.add_argument("--erase", choices=ERASE_MODES, default="app",
                    help="app = only the sectors the image covers (default); all = mass erase; "
                         "none = write into flash as it is")
    ap.add_argument("--dry-run", action="store_true", help="print the plan; touch no port")
    ap.add_argument("--quiet", action="store_true", help="print errors only")
    ap.add_argument("--base", type=_address, help="load address of a .bin (default 0x08000000)")
    ap.add_argument("--sync-timeout", type=float, metavar="S",
                    help="seconds to keep trying to reach the bootloader (default 5; manual without "
                         "a terminal 30)")
    ap.add_argument("--read-back", metavar="F.bin",
                    help="instead of flashing, read --length bytes from --base into F.bin")
    ap.add_argument("--length", type=_address, metavar="N", help="bytes for --read-back")
    return ap


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.baud <= 0:
        parser.error("--baud must be a positive number")
    opts = Options(port=args.port, firmware=args.firmware, baud=args.baud, parity=args.parity,
                   enter=args.enter, reset_map=args.reset_map, verify=args.verify, go=args.go,
                   erase=args.erase, dry_run=args.dry_run, base=args.base,
                   sync_timeout=args.sync_timeout, read_back=args.read_back, length=args.length)
    progress = Progress("quiet" if args.quiet else "auto")
    try:
        return run(opts, progress)
    except FlashError as exc:
        print("flash.py: error: %s" % exc, file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("flash.py: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
