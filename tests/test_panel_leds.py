# LED patterns as functions of time: shapes, edges and the no-drift property of absolute scheduling.
from __future__ import annotations

import math

import pytest

from firmware_io.panel.dio_frames import LedColour
from firmware_io.panel.leds import (
    BLINK_FAST_PERIOD_S,
    BLINK_SLOW_PERIOD_S,
    DOUBLE_BLINK_FLASH_S,
    DOUBLE_BLINK_PERIOD_S,
    LedPattern,
    PatternShape,
    display_bits,
    display_next_edge_s,
    is_on,
    next_edge_s,
)


def _walk(pattern: LedPattern, until_s: float) -> list[tuple[float, bool]]:
    """Follow a pattern edge by edge, as the driver's output loop does."""
    out = [(0.0, is_on(pattern, 1e-9))]
    phase_s = 0.0
    while True:
        phase_s = next_edge_s(pattern, phase_s)
        if phase_s > until_s:
            return out
        out.append((phase_s, is_on(pattern, phase_s + 1e-9)))


def test_steady_patterns_have_no_edges() -> None:
    for pattern, lit in ((LedPattern.OFF, False), (LedPattern.SOLID, True)):
        assert is_on(pattern, 0.0) is lit and is_on(pattern, 123.4) is lit
        assert next_edge_s(pattern, 5.0) == math.inf


def test_blink_slow_and_fast() -> None:
    for pattern, period_s in ((LedPattern.BLINK_SLOW, BLINK_SLOW_PERIOD_S),
                              (LedPattern.BLINK_FAST, BLINK_FAST_PERIOD_S)):
        walk = _walk(pattern, 3 * period_s - 1e-9)
        assert [lit for _, lit in walk] == [True, False] * 3
        assert [t for t, _ in walk] == pytest.approx([k * period_s / 2 for k in range(6)])
    assert BLINK_SLOW_PERIOD_S > BLINK_FAST_PERIOD_S * 2   # tell-apart by eye


def test_double_blink_shape() -> None:
    walk = _walk(LedPattern.DOUBLE_BLINK, 2 * DOUBLE_BLINK_PERIOD_S - 1e-9)
    flash_s = DOUBLE_BLINK_FLASH_S
    expected = [0.0, flash_s, 2 * flash_s, 3 * flash_s]
    expected += [DOUBLE_BLINK_PERIOD_S + t for t in expected]
    assert [t for t, _ in walk] == pytest.approx(expected)
    assert [lit for _, lit in walk] == [True, False, True, False] * 2


def test_edges_are_computed_not_accumulated() -> None:
    # After ten thousand periods the edge is still exactly on the grid (no summed rounding).
    phase_s = 10_000 * BLINK_FAST_PERIOD_S + 0.01
    assert next_edge_s(LedPattern.BLINK_FAST, phase_s) == pytest.approx(10_000 * BLINK_FAST_PERIOD_S + 0.125)
    # A late wake-up skips the missed edges and lands on the next future one.
    assert next_edge_s(LedPattern.BLINK_SLOW, 7.73) == pytest.approx(8.0)


def test_display_combines_colours() -> None:
    display = {LedColour.GREEN: LedPattern.SOLID, LedColour.RED: LedPattern.BLINK_FAST,
               LedColour.AMBER: LedPattern.OFF}
    assert display_bits(display, 0.01) == 0b101
    assert display_bits(display, 0.2) == 0b001
    assert display_next_edge_s(display, 0.01) == pytest.approx(0.125)
    assert display_next_edge_s({LedColour.GREEN: LedPattern.SOLID}, 0.0) == math.inf
    assert display_bits({}, 1.0) == 0


def test_bad_shape_refused() -> None:
    with pytest.raises(ValueError, match="bad on window"):
        PatternShape(1.0, ((0.5, 0.2),))
    with pytest.raises(ValueError, match="bad on window"):
        PatternShape(1.0, ((0.0, 0.6), (0.5, 0.8)))
