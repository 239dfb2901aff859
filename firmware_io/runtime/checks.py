# Argument checks every layer shares: the one finite-positive check, the one counters check.
"""check_positive: a number that must be finite and > 0 (a timeout, a scale, a rate), refused with a
ValueError naming it otherwise. A bool is not a number here, nor is NaN or infinity; ints and floats (numpy's
included, through numbers.Real) are. check_counters: every field of a statistics dataclass an int >= 0."""

from __future__ import annotations

import math
from dataclasses import fields
from numbers import Real
from typing import Any

__all__ = ["check_counters", "check_positive", "is_positive"]


def is_positive(value: object) -> bool:
    """Whether `value` is a finite real number > 0 (not a bool)."""
    return (isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
            and value > 0)


def check_positive(name: str, value: object) -> float:
    """`value` as a float if it is a finite real number > 0; otherwise ValueError("<name> must be a finite
    number > 0, got <value>")."""
    if not is_positive(value):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)  # type: ignore[arg-type]


def check_counters(what: str, stats: Any) -> None:
    """Every field of the dataclass `stats` an int >= 0 (not a bool); otherwise ValueError("<what>: <field>
    must be an integer >= 0, got <value>")."""
    for f in fields(stats):
        value = getattr(stats, f.name)
        if type(value) is not int or value < 0:
            raise ValueError(f"{what}: {f.name} must be an integer >= 0, got {value!r}")
