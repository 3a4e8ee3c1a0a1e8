"""GPIO push button: arm/disarm from a button on the vehicle, through the kernel's sysfs GPIO interface.

`[loop] arm_gpio` is the sysfs GPIO number (Raspberry Pi OS with kernel 6.6+: 512 + the BCM number;
`cat /sys/kernel/debug/gpio` shows the mapping). The line is exported and set to input at start;
the loop's link task polls it at 50 Hz (one pread, no allocation that outlives it). A press is two
polls in a row at the active level (debounced). `AINS_GPIO_SYSFS` overrides /sys/class/gpio (tests
use a scratch directory: the real pin cannot exist on a build machine). A libgpiod backend would
replace this class only.
"""
from __future__ import annotations

import os
import time


class GpioError(Exception):
    """The GPIO line cannot be used; the message names the `[loop] arm_gpio` number and the path."""


class GpioButton:
    """One input line, polled."""

    __slots__ = ("number", "active", "fd", "root", "_level_run", "presses")

    def __init__(self, number: int, active_low: bool) -> None:
        self.number = number
        self.active = b"0" if active_low else b"1"
        self.root = os.environ.get("AINS_GPIO_SYSFS", "/sys/class/gpio")
        self.fd = -1
        self._level_run = 0
        self.presses = 0

    def open(self) -> None:
        """Export the line and open its value file; GpioError naming the GPIO when impossible."""
        d = os.path.join(self.root, "gpio%d" % self.number)
        try:
            if not os.path.isdir(d):
                with open(os.path.join(self.root, "export"), "w") as fh:
                    fh.write(str(self.number))
                deadline = time.monotonic() + 1.0
                while not os.path.isdir(d) and time.monotonic() < deadline:
                    time.sleep(0.01)         # the kernel creates the directory asynchronously
            try:
                with open(os.path.join(d, "direction"), "w") as fh:
                    fh.write("in")
            except OSError:
                pass                         # already an input, or fixed by the board's overlay
            self.fd = os.open(os.path.join(d, "value"), os.O_RDONLY)
        except OSError as exc:
            raise GpioError(f"[loop] arm_gpio {self.number}: cannot use {d}: "
                            f"{exc.strerror}") from exc

    def pressed(self) -> bool:
        """Poll once; True on the poll that completes a debounced press."""
        if os.pread(self.fd, 1, 0) == self.active:
            self._level_run += 1
            if self._level_run == 2:
                self.presses += 1
                return True
        else:
            self._level_run = 0
        return False

    def close(self) -> None:
        """Release the line; safe twice."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
