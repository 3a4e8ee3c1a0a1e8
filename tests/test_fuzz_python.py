"""The Python fuzz targets (tests/fuzz_targets.py) with a bounded number of examples, and the named
regressions of what they found. `make fuzz` runs the same targets with many more examples."""
from __future__ import annotations

import pytest

from firmware.config import load_config
from firmware.mission import MissionError, parse_mission
from tests import fuzz_targets

pytestmark = pytest.mark.timeout(120)
EXAMPLES = 40                   # per target: a few seconds each on a loaded machine


@pytest.fixture(scope="module", autouse=True)
def _close_rigs():
    yield
    fuzz_targets.close_rigs()


@pytest.mark.parametrize("name", sorted(fuzz_targets.TARGETS))
def test_fuzz_target(name):
    n, finding = fuzz_targets.run(name, EXAMPLES)
    assert finding is None, finding
    assert n >= EXAMPLES // 2          # hypothesis ran the target, not a filtered-away strategy


@pytest.mark.parametrize("step", [{"do": []}, {"do": {"x": 1}}, {"do": "follow", "color": []},
                                  {"do": "follow", "color": {"a": 1}}, {"do": "fork", "take": []},
                                  {"do": "fork", "take": {"left": True}}],
                         ids=["do-list", "do-table", "color-list", "color-table", "take-list", "take-table"])
def test_mission_step_with_a_list_or_table_for_a_name_is_one_line(step):
    """Found by the mission target: `color = []` raised TypeError (unhashable) instead of MissionError."""
    with pytest.raises(MissionError) as exc:
        parse_mission({"steps": [step, {"do": "finish"}]}, load_config(), "m.toml")
    text = str(exc.value)
    assert text.startswith("m.toml: steps[0].") and "\n" not in text


def test_the_targets_would_report_a_crash():
    """A target that raises anything but the loader's own error is a finding, not a pass."""
    from hypothesis import strategies as st
    fuzz_targets.TARGETS["_broken"] = (lambda: st.just(""), lambda text: 1 / 0)
    try:
        n, finding = fuzz_targets.run("_broken", 5)
    finally:
        del fuzz_targets.TARGETS["_broken"]
    assert finding is not None and "ZeroDivisionError" in finding and n >= 1
