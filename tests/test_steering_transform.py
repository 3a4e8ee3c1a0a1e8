"""The paper's transform range y = (x − a)(d − c)/(b − a) + c, clamped to [c, d]."""
from __future__ import annotations

import math

import pytest

from firmware.steering_map import transform_range


def test_endpoints_and_midpoint_map_linearly() -> None:
    assert transform_range(-90, -90, 90, -30, 30) == -30
    assert transform_range(90, -90, 90, -30, 30) == 30
    assert transform_range(0, -90, 90, -30, 30) == 0
    assert transform_range(45, -90, 90, -30, 30) == pytest.approx(15)
    assert transform_range(5, 0, 10, 100, 200) == pytest.approx(150)


def test_values_outside_the_input_range_are_clamped() -> None:
    assert transform_range(120, -90, 90, -30, 30) == 30
    assert transform_range(-1e9, -90, 90, -30, 30) == -30
    assert transform_range(11, 0, 10, 100, 200) == 200


def test_reversed_ranges() -> None:
    # c > d: a servo mounted the other way round; the clamp uses [min, max].
    assert transform_range(-90, -90, 90, 30, -30) == 30
    assert transform_range(45, -90, 90, 30, -30) == pytest.approx(-15)
    assert transform_range(200, -90, 90, 30, -30) == -30
    # a > b: the same mapping read from the other end.
    assert transform_range(45, 90, -90, -30, 30) == pytest.approx(-15)
    assert transform_range(-200, 90, -90, -30, 30) == 30


def test_empty_input_range_is_an_error() -> None:
    with pytest.raises(ValueError, match="a == b"):
        transform_range(1.0, 5.0, 5.0, -30, 30)


def test_nan_stays_nan() -> None:
    assert math.isnan(transform_range(math.nan, -90, 90, -30, 30))
