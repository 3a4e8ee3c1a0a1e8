"""Fixtures shared by the test suites: the MCU host build and the flasher's tiny test ELF.

Built once per pytest session; a broken build fails the tests that need it (RuntimeError), never skips.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def host_binary() -> Path:
    """The MCU program built for the host (`make -C mcu host`): the simulator's default MCU tier."""
    from tests.hil_sim.mcu_runner import build
    return build("host")


@pytest.fixture(scope="session")
def tiny_elf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny Cortex-M4 ELF (vector table, code, .data stored at its LMA) for the image loader and flasher."""
    if shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("arm-none-eabi-gcc not installed (Debian gcc-arm-none-eabi; make deps)")
    from tests.hil_sim.boot_harness import build_test_elf
    return build_test_elf(tmp_path_factory.mktemp("elf"))
