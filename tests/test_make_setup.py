"""The first `make sim` / `make test` sets up .venv/ and shows that it is working: a line saying what
it does, then pip's own progress (no -q), read from the Makefile's plan (`make -n`, nothing run)."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_venv_setup_shows_pip_progress(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    # run as `make test` runs it too (a sub-make): no "Entering directory" lines, no inherited flags
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")}
    plan = subprocess.run(["make", "--no-print-directory", "-n", "-B", f"VENV={venv}",
                           f"{venv}/.installed"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=30, check=True).stdout.splitlines()
    pips = [ln for ln in plan if " -m pip install " in ln]
    assert len(pips) == 2, plan
    assert all(" -q" not in ln and "--quiet" not in ln for ln in pips), pips
    assert "-e '.[test]'" in pips[-1]
    assert plan[0].startswith(f'echo "setting up {venv}: '), plan
