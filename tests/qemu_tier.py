"""Shared rule of the QEMU test tier: missing qemu-system-arm or the ARM toolchain skips (with the reason)
outside CI and fails inside CI (`CI` set in the environment), so the tier is never skipped silently."""
from __future__ import annotations

import os

import pytest

from tests.hil_sim.qemu_runner import missing_tools


def verdict(why: str | None, env=os.environ) -> tuple[str, str] | None:
    """None when the tier can run; else ("fail" | "skip", message)."""
    if why is None:
        return None
    if env.get("CI"):
        return "fail", "the QEMU tier must run in CI: " + why
    return "skip", why


@pytest.fixture(scope="module", autouse=True)
def qemu_tools() -> None:
    v = verdict(missing_tools())
    if v is None:
        return
    if v[0] == "fail":
        pytest.fail(v[1], pytrace=False)
    pytest.skip(v[1])
