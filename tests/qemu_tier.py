"""Shared rule of the QEMU test tier: missing qemu-system-arm or the ARM toolchain skips (with the reason)
outside CI and fails inside CI (`CI` set in the environment), so the tier is never skipped silently."""
from __future__ import annotations

import os

import pytest

from tests.hil_sim.qemu_runner import missing_tools


@pytest.fixture(scope="module", autouse=True)
def qemu_tools() -> None:
    why = missing_tools()
    if why is None:
        return
    if os.environ.get("CI"):
        pytest.fail("the QEMU tier must run in CI: " + why, pytrace=False)
    pytest.skip(why)
