"""Mission files (firmware/mission.py): the TOML and JSON forms, and errors that name file and step."""
import json

import pytest

from firmware import mission as M
from firmware.config import ConfigError, load_config
from firmware.mission import MissionError, load_mission, parse_mission

CFG = load_config()


def test_toml_delivery_mission_parses():
    m = load_mission("tests/hil_sim/missions/delivery.toml", CFG)
    assert m.name == "delivery"
    kinds = [s.kind for s in m.steps]
    assert kinds == [M.FOLLOW, M.STATION, M.FORK, M.STATION, M.FORK, M.STATION, M.FINISH]
    assert m.steps[2].take == M.TAKE_COLOR and m.steps[2].color == "blue"
    assert m.steps[4].take == M.TAKE_LEFT
    assert m.steps[1].dwell_s == 1.0 and m.steps[1].within_m == 2.0
    assert m.steps[3].within_m == CFG.mission.marker_within_m       # the [mission] default
    assert m.stations == 3 and m.colors == ("yellow", "blue")


def test_json_mission_parses(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"steps": [{"do": "fork", "take": "right"}, {"do": "finish"}]}))
    m = load_mission(p, CFG)
    assert m.name == "m" and m.steps[0].take == M.TAKE_RIGHT
    assert m.steps[0].within_m == CFG.mission.fork_within_m


@pytest.mark.parametrize("steps, where, what", [
    ([{"do": "jump"}], "steps[0].do", "expected one of"),
    ([{"do": "follow", "color": "purple"}], "steps[0].color", "no colour profile"),
    ([{"do": "follow", "color": "red"}], "steps[0].color", "marker colour"),
    ([{"do": "fork", "take": 3}], "steps[0].take", "expected left, right"),
    ([{"do": "station", "dwell_s": -1}], "steps[0].dwell_s", "out of range"),
    ([{"do": "station", "speed": 1}], "steps[0].speed", "unknown key"),
    ([{"do": "finish"}, {"do": "follow", "color": "blue"}], "steps[0]", "last step"),
])
def test_bad_steps_name_the_step(steps, where, what):
    with pytest.raises(MissionError) as e:
        parse_mission({"steps": steps}, CFG, "x.json")
    assert str(e.value).startswith("x.json: " + where) and what in str(e.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(MissionError, match="no such mission file"):
        load_mission(tmp_path / "none.toml", CFG)
    bad = tmp_path / "bad.toml"
    bad.write_text("steps = [")
    with pytest.raises(MissionError, match="not valid TOML"):
        load_mission(bad, CFG)


def test_config_mission_section(tmp_path):
    assert CFG.mission.file == "" and CFG.mission.marker_color == "red"
    over = tmp_path / "o.toml"
    over.write_text('[mission]\nmarker_color = "pink"\n')
    with pytest.raises(ConfigError, match=r"\[mission\] marker_color"):
        load_config(over)
