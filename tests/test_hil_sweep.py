"""`python -m tests.hil_sim sweep`: a small matrix runs in two worker processes and writes its table,
JSON and plot; bad arguments are one line and exit 2 before anything starts."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.hil_sim import sweep

REPO = Path(__file__).resolve().parents[1]


def test_a_small_matrix_writes_one_row_per_run(tmp_path):
    out = tmp_path / "sweep"
    proc = subprocess.run([sys.executable, "-m", "tests.hil_sim", "sweep", "--courses", "small",
                           "--speeds", "1.5", "--controllers", "ains,donkey", "--seeds", "1-2",
                           "--vehicle", "direct", "--jobs", "2", "--out", str(out), "--quiet"],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.with_suffix(".json").read_text())
    rows = data["rows"]
    assert data["jobs"] == 2
    assert [(r["controller"], r["seed"]) for r in rows] == [("ains", 1), ("ains", 2),
                                                            ("donkey", 1), ("donkey", 2)]
    for r in rows:
        assert r["course"] == "small" and r["speed"] == 1.5 and r["mode"] == "direct"
        assert r["completed"] and r["time_s"] > r["floor_s"] > 0
        assert r["time_over_floor"] == pytest.approx(r["time_s"] / r["floor_s"], rel=1e-3)
        for key in ("rms_cte_m", "max_cte_m", "line_lost_events", "slide_s"):
            assert r[key] is not None
    # seeds change the noise, so the two seeds of one controller are two different runs
    assert rows[0]["rms_cte_m"] != rows[1]["rms_cte_m"]
    table = out.with_suffix(".md").read_text().splitlines()
    body = [ln for ln in table if ln.startswith("| small |")]
    assert len(body) == 4 and body[0].startswith("| small | ains | 1.5 | 1 | yes |")
    assert out.with_suffix(".png").stat().st_size > 1000


@pytest.mark.parametrize("args,msg", [
    (["--seeds", "3-1"], "--seeds: '3-1' runs backwards"),
    (["--seeds", "x"], "--seeds: 'x' is not a seed or a range like 1-3"),
    (["--speeds", "fast"], "--speeds: 'fast' is not a comma-separated list of m/s"),
    (["--speeds", "9"], "--speeds: 9 m/s is outside 0.05..2.5 ([drive] max_speed_m_s)"),
    (["--controllers", "ains,pid"], "--controllers: unknown controller 'pid'"),
    (["--jobs", "0"], "--jobs: 0 (need at least 1)"),
    (["--jobs", "two"], "argument --jobs: invalid int value: 'two'"),
    (["--courses", "nosuch"], "nosuch.json: no such course file"),
])
def test_bad_arguments_are_one_line_and_exit_2(capsys, args, msg):
    assert sweep.main(["--vehicle", "direct", *args]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("hil_sim sweep: ") and msg in err, err


def test_seed_lists_and_ranges():
    assert sweep.parse_seeds("1-3") == [1, 2, 3]
    assert sweep.parse_seeds("1,4,7") == [1, 4, 7]
    assert sweep.parse_seeds("1-2,2,9") == [1, 2, 9]
