"""`python -m tests.hil_sim run|compare` as a user meets it: bad input is one line and exit 2, before
anything is built or started; the compare progress says which controller of how many is running."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.hil_sim import cli

REPO = Path(__file__).resolve().parents[1]
DELIVERY = str(REPO / "tests" / "hil_sim" / "courses" / "delivery.json")
MISSION = REPO / "tests" / "hil_sim" / "missions" / "delivery.toml"


def _overlay(tmp_path: Path, mission: Path) -> str:
    path = tmp_path / "o.toml"
    path.write_text('[mission]\nfile = "%s"\n' % mission)
    return str(path)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("command", ["run", "compare"])
def test_missing_mission_file_is_one_line_and_a_usage_exit(tmp_path, capsys, command):
    gone = tmp_path / "nope.toml"
    rc = cli.main(["--course", DELIVERY, "--overlay", _overlay(tmp_path, gone), "--quiet"], command)
    assert rc == 2
    assert _one_line(capsys) == "hil_sim %s: [mission] file: %s: no such mission file" % (command, gone)


def test_mission_with_a_typo_colour_is_one_line_and_a_usage_exit(tmp_path, capsys):
    bad = tmp_path / "blu.toml"
    text = MISSION.read_text()
    assert 'take = "blue"' in text
    bad.write_text(text.replace('take = "blue"', 'take = "blu"', 1))
    rc = cli.main(["--course", DELIVERY, "--overlay", _overlay(tmp_path, bad), "--quiet"], "run")
    assert rc == 2
    assert _one_line(capsys) == ("hil_sim run: [mission] file: %s: steps[2].take: no colour profile "
                                 "named 'blu' (have blue, green, red, yellow)" % bad)


def test_compare_progress_says_which_controller_of_how_many(tmp_path, capsys):
    course = tmp_path / "short.json"
    course.write_text('{"name": "short", "line_width_m": 0.05, "line_color": "yellow", '
                      '"segments": [{"straight": 1.0}]}')
    rc = cli.main(["--course", str(course), "--controllers", "ains,paper", "--out", str(tmp_path / "c")],
                  "compare")
    assert rc == 0
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith("ains     1/2 [")
    assert any(line.startswith("paper    2/2 [") for line in err.splitlines()), err


@pytest.mark.parametrize("argv,want", [
    (["--mcu", "/dev/null"], "hil_sim run: --mcu /dev/null: a board needs --plant-port PORT2 too"),
    (["--mcu", "/nonexistent/ttyUSB9", "--plant-port", "/dev/null"],
     "hil_sim run: --mcu /nonexistent/ttyUSB9: no such serial port"),
    (["--mcu", "qemu", "--plant-port", "/dev/null"], "hil_sim run: --plant-port: a board's second port"),
])
def test_board_ports_are_checked_before_anything_starts(capsys, argv, want):
    """--mcu PORT (a real board, docs/hil.md "With your board") needs its plant port, and both exist."""
    assert cli.main(argv + ["--course", "small", "--quiet"], "run") == 2
    assert _one_line(capsys).startswith(want)
