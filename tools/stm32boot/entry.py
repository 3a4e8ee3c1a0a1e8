"""Getting the chip into its ROM bootloader, three ways:

via-app  ask our running application (MCU protocol ENTER_BOOTLOADER, docs/protocol.md) to jump
         to the ROM; works with no extra wiring.
dtr-rts  drive BOOT0 and NRST from the adapter's RTS and DTR lines (default wiring RTS->BOOT0,
         DTR->NRST; `--reset-map` swaps or inverts them).
manual   the user holds BOOT0 high and presses reset.

Each leaves `session` synchronised (0x7F answered) or raises SyncError.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Callable, TextIO

from tools.stm32boot.errors import FlashError, SyncError, UsageError
from tools.stm32boot.port import Port
from tools.stm32boot.session import Session

ENTRIES = ("via-app", "dtr-rts", "manual")


# -- via-app ---------------------------------------------------------------------------------
def app_frames() -> bytes:
    """DISARM then ENTER_BOOTLOADER (the app refuses the jump unless disarmed), each led by a
    0x00 so whatever partial frame the app holds is flushed first."""
    from firmware import protocol as p  # only this entry method speaks our protocol

    return (b"\x00" + p.frame_bytes(p.DISARM, 0) +
            b"\x00" + p.frame_bytes(p.ENTER_BOOTLOADER, 1, p.bootloader_payload()))


def enter_via_app(port: Port, session: Session, window: float) -> str:
    port.open()
    # The ROM may already be running (a previous session); an awake ROM takes the first 0x7F as a
    # command byte and answers only the second. An application shows itself by its chatter.
    for _ in range(2):
        state = session.probe()
        if state == "rom":
            return "bootloader already active"
        if state == "chatter":
            break
    deadline = time.monotonic() + window
    while True:
        port.write(app_frames())
        time.sleep(0.1)  # the app stops its outputs and jumps; the ROM starts
        port.flush_input()
        if session.try_sync(min(1.0, max(0.1, deadline - time.monotonic()))):
            return "application jumped to the bootloader"
        if time.monotonic() >= deadline:
            raise SyncError(
                "no answer from the bootloader on %s after asking the application to enter it for "
                "%.0f s: is our firmware running and DISARMED? otherwise use --enter dtr-rts or "
                "--enter manual" % (port.name, window))


# -- dtr-rts ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResetMap:
    """Which adapter line drives BOOT0 and NRST. Adapters' RTS#/DTR# pins are low while the line
    is asserted; `invert` means an inverter sits between line and pin (pin high when asserted)."""
    boot0: str = "rts"
    boot0_invert: bool = False
    nrst: str = "dtr"
    nrst_invert: bool = False

    def lines(self, boot0_high: bool, in_reset: bool) -> dict[str, bool]:
        """Line states (True = asserted) giving these pin levels; NRST is low in reset."""
        def asserted(pin_high: bool, invert: bool) -> bool:
            return pin_high if invert else not pin_high
        return {self.boot0: asserted(boot0_high, self.boot0_invert),
                self.nrst: asserted(not in_reset, self.nrst_invert)}

    def describe(self) -> str:
        return "BOOT0<-%s%s, NRST<-%s%s" % ("!" if self.boot0_invert else "", self.boot0.upper(),
                                            "!" if self.nrst_invert else "", self.nrst.upper())


def parse_reset_map(spec: str | None) -> ResetMap:
    """`swap`, `invert-boot0`, `invert-nrst`, or explicit `boot0=[!]rts|dtr,nrst=[!]rts|dtr`,
    comma-separated."""
    m = {"boot0": "rts", "boot0_invert": False, "nrst": "dtr", "nrst_invert": False}
    for token in (spec or "").split(","):
        token = token.strip().lower()
        if not token:
            continue
        if token == "swap":
            m["boot0"], m["nrst"] = m["nrst"], m["boot0"]
        elif token in ("invert-boot0", "invert-nrst"):
            key = token.split("-")[1] + "_invert"
            m[key] = not m[key]
        elif "=" in token:
            signal, line = (t.strip() for t in token.split("=", 1))
            invert = line.startswith("!")
            line = line.lstrip("!")
            if signal not in ("boot0", "nrst") or line not in ("rts", "dtr"):
                raise UsageError("--reset-map: %r is not boot0=[!]rts|dtr or nrst=[!]rts|dtr" % token)
            m[signal], m[signal + "_invert"] = line, invert
        else:
            raise UsageError("--reset-map: unknown item %r (use swap, invert-boot0, invert-nrst, "
                             "boot0=[!]LINE, nrst=[!]LINE)" % token)
    if m["boot0"] == m["nrst"]:
        raise UsageError("--reset-map: BOOT0 and NRST cannot share the %s line" % m["boot0"].upper())
    return ResetMap(**m)


def reset_sequence(rmap: ResetMap) -> list[tuple[dict[str, bool], float]]:
    """(line states, then wait seconds): hold reset with BOOT0 high, release, let the ROM start."""
    return [(rmap.lines(boot0_high=True, in_reset=True), 0.05),
            (rmap.lines(boot0_high=True, in_reset=False), 0.1)]


def run_lines(port: Port, rmap: ResetMap, steps: list[tuple[dict[str, bool], float]],
              sleep: Callable[[float], None] = time.sleep) -> None:
    for states, wait in steps:
        port.set_lines(rts=states.get("rts"), dtr=states.get("dtr"))
        sleep(wait)


def enter_dtr_rts(port: Port, session: Session, rmap: ResetMap, window: float) -> str:
    first = reset_sequence(rmap)[0][0]
    port.open(rts=first.get("rts"), dtr=first.get("dtr"))  # already in reset as the port opens
    run_lines(port, rmap, reset_sequence(rmap))
    session.sync(window)
    return "reset into the bootloader (%s)" % rmap.describe()


def leave_dtr_rts(port: Port, rmap: ResetMap) -> None:
    """BOOT0 back low, reset released: the next reset boots the application."""
    states = rmap.lines(boot0_high=False, in_reset=False)
    port.set_lines(rts=states.get("rts"), dtr=states.get("dtr"))


# -- manual ----------------------------------------------------------------------------------
def enter_manual(port: Port, session: Session, window: float, interactive: bool,
                 out: TextIO = sys.stdout) -> str:
    port.open()
    if not interactive:
        print("hold BOOT0 high and press RESET on the board; trying to reach the bootloader for "
              "%.0f s" % window, file=out, flush=True)
        session.sync(window)
        return "bootloader reached"
    while True:
        try:
            input("Hold BOOT0 high, press and release RESET, then press Enter (Ctrl-C aborts): ")
        except (EOFError, KeyboardInterrupt):
            raise FlashError("aborted at the bootloader prompt") from None
        if session.try_sync(min(window, 3.0)):
            return "bootloader reached"
        print("no answer yet: check the wiring and that BOOT0 is high while RESET is released",
              file=out, flush=True)
