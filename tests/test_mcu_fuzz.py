"""libFuzzer over the MCU frame decoder + command handler (mcu/fuzz/fuzz_frames.c) under
ASan/UBSan: a bounded run from the seed corpus, and a replay of every kept input.

A crash found here is kept: copy the artifact into mcu/fuzz/regressions/ under a name saying
what broke (e.g. `setpoint-after-estop-drives`), fix the code, and this suite replays it forever."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from tests.hil_sim.mcu_runner import MCU_DIR, build

CORPUS = MCU_DIR / "fuzz" / "corpus"
REGRESSIONS = MCU_DIR / "fuzz" / "regressions"
FUZZ_SECONDS = 20

pytestmark = pytest.mark.skipif(shutil.which("clang") is None, reason="clang (libFuzzer) missing")


def kept_inputs() -> list[Path]:
    return sorted(p for d in (REGRESSIONS, CORPUS) for p in d.iterdir()
                  if p.is_file() and not p.name.startswith(".") and p.suffix != ".md")


def test_seed_corpus_is_there():
    assert len([p for p in CORPUS.iterdir() if p.is_file()]) >= 5


def test_replay_regressions_and_corpus():
    fuzzer = build("fuzz")
    inputs = kept_inputs()
    proc = subprocess.run([str(fuzzer), *map(str, inputs)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stderr.count("Executed ") == len(inputs)


def test_bounded_fuzz_run(tmp_path):
    fuzzer = build("fuzz")
    work = tmp_path / "corpus"
    shutil.copytree(CORPUS, work)
    proc = subprocess.run([str(fuzzer), "-max_total_time=%d" % FUZZ_SECONDS, "-timeout=10",
                           "-rss_limit_mb=1024", "-print_final_stats=1",
                           "-artifact_prefix=%s/" % tmp_path, str(work)],
                          capture_output=True, text=True, timeout=FUZZ_SECONDS + 120)
    artifacts = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(("crash-", "leak-", "timeout-", "oom-")))
    assert proc.returncode == 0 and not artifacts, (
        "fuzzer found %s in %s: keep it in mcu/fuzz/regressions/ under a descriptive name\n%s"
        % (artifacts, tmp_path, proc.stderr[-4000:]))
    runs = int(next(l for l in proc.stderr.splitlines() if "number_of_executed_units" in l).split(":")[-1])
    assert runs > 1000
