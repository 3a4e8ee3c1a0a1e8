"""tests/support.py: wait_until returns what came true, or fails naming the condition."""
from __future__ import annotations

import pytest

from tests.support import wait_until


def test_wait_until_returns_the_first_true_value() -> None:
    calls = iter([0, None, "", "done", "later"])
    assert wait_until(lambda: next(calls), 5.0, "the iterator", step=0) == "done"


def test_wait_until_fails_naming_the_condition_and_its_state() -> None:
    looks = []
    with pytest.raises(AssertionError) as failed:
        # timeout 0: the first look is already at the deadline, so there is exactly one
        wait_until(lambda: looks.append(1), 0, lambda: "the door open (%d looks)" % len(looks))
    assert str(failed.value) == "not within 0 s: the door open (1 looks)"


def test_wait_until_asks_for_the_message_only_on_failure() -> None:
    def message() -> str:
        raise AssertionError("asked for the message although the condition held")
    assert wait_until(lambda: True, 1.0, message) is True
