"""The ctypes core tests (tests/test_mcu_core.py) once more, on the core built with ASan/UBSan
(mcu/build/lib-asan), in a child interpreter that preloads gcc's ASan runtime."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.hil_sim.mcu_runner import REPO, build


def test_core_suite_under_asan_ubsan():
    lib = build("lib-asan")
    assert "libasan" in subprocess.run(["ldd", str(lib)], capture_output=True, text=True).stdout
    libasan = subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True, text=True,
                             check=True).stdout.strip()
    assert Path(libasan).exists()
    env = dict(os.environ, LD_PRELOAD=libasan, AINS_MCU_CORE_LIB="lib-asan",
               ASAN_OPTIONS="detect_leaks=0:abort_on_error=1", UBSAN_OPTIONS="halt_on_error=1")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           str(REPO / "tests" / "test_mcu_core.py")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert "AddressSanitizer" not in out and "runtime error" not in out
    assert " passed" in out and "failed" not in out
