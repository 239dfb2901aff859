# The shared finite-positive check: what it accepts, what it refuses and how it names the value.
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_io.runtime.checks import check_positive, is_positive


@pytest.mark.parametrize("value", [1, 0.5, 1e-300, 2**70, np.float32(0.25), np.int64(3)])
def test_finite_positive_numbers_pass_as_floats(value: object) -> None:
    assert is_positive(value)
    out = check_positive("timeout_s", value)
    assert type(out) is float and out == float(value)  # type: ignore[arg-type]


@pytest.mark.parametrize("value", [0, 0.0, -1, -0.0, math.inf, -math.inf, math.nan, True, False, "1", None,
                                   1 + 0j, np.float64("nan")])
def test_anything_else_is_refused_naming_the_value(value: object) -> None:
    assert not is_positive(value)
    with pytest.raises(ValueError, match=r"^rate_hz must be a finite number > 0, got "):
        check_positive("rate_hz", value)


def test_check_counters_names_the_field_that_is_not_a_count():
    from dataclasses import dataclass

    from firmware_io.runtime.checks import check_counters

    @dataclass
    class Stats:
        frames: int = 0
        drops: object = 0

    check_counters("thing stats", Stats(3, 0))
    for bad in (-1, 1.0, True, None):
        with pytest.raises(ValueError, match=rf"thing stats: drops must be an integer >= 0, got {bad!r}"):
            check_counters("thing stats", Stats(3, bad))
