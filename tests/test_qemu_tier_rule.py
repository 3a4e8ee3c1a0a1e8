"""The QEMU tier's rule for a machine without QEMU or the ARM toolchain: skip with the reason outside
CI, fail in CI (never skipped silently). Checked on the rule itself and on missing_tools() with a
PATH that holds neither tool."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.hil_sim import qemu_runner
from tests.qemu_tier import verdict

ROOT = Path(__file__).resolve().parents[1]


def test_rule():
    assert verdict(None, {"CI": "1"}) is None
    kind, msg = verdict("qemu-system-arm not installed", {"CI": "true"})
    assert kind == "fail" and "must run in CI" in msg and "qemu-system-arm" in msg
    kind, msg = verdict("qemu-system-arm not installed", {})
    assert kind == "skip" and msg == "qemu-system-arm not installed"


def test_missing_tools_names_them(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))              # neither tool on PATH
    why = qemu_runner.missing_tools()
    assert why and "qemu-system-arm" in why and "arm-none-eabi-gcc" in why and "apt-get" in why


def test_ci_run_without_qemu_fails_not_skips(tmp_path):
    env = dict(os.environ, PATH=str(tmp_path), CI="1")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           str(ROOT / "tests" / "test_qemu_flash_boot.py")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0, proc.stdout
    assert "must run in CI" in proc.stdout and "skipped" not in proc.stdout.splitlines()[-1]
    env.pop("CI")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                           str(ROOT / "tests" / "test_qemu_flash_boot.py")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "skipped" in proc.stdout and "qemu-system-arm" in proc.stdout, proc.stdout
