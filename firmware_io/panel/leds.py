# LED patterns of the panel as pure functions of time, so the driver can blink them by absolute deadline.
#
# A display is a mapping colour -> pattern. Every pattern is periodic with an "on" window list inside its
# period; all LEDs share one epoch (the moment the display was last changed), so a new display starts with
# its LEDs lit at once and LEDs blinking at the same rate blink together. Given the epoch, the state at any
# time and the next moment it can change are computed, never accumulated, so scheduling cannot drift.
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum

from firmware_io.panel.dio_frames import LedColour


class LedPattern(Enum):
    OFF = "off"
    SOLID = "solid"
    BLINK_SLOW = "blink_slow"      # 1 Hz, half on
    BLINK_FAST = "blink_fast"      # 4 Hz, half on
    DOUBLE_BLINK = "double_blink"  # two short flashes, then a pause


@dataclass(frozen=True)
class PatternShape:
    """period_s and the [start, end) windows, in seconds from the start of each period, when the LED is on."""

    period_s: float
    on_windows_s: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        last_s = 0.0
        for start_s, end_s in self.on_windows_s:
            if not last_s <= start_s < end_s <= self.period_s:
                raise ValueError(f"bad on window ({start_s}, {end_s}) in a {self.period_s} s period")
            last_s = end_s


BLINK_SLOW_PERIOD_S = 1.0
BLINK_FAST_PERIOD_S = 0.25
DOUBLE_BLINK_PERIOD_S = 1.5
DOUBLE_BLINK_FLASH_S = 0.15

SHAPES: dict[LedPattern, PatternShape] = {
    LedPattern.BLINK_SLOW: PatternShape(BLINK_SLOW_PERIOD_S, ((0.0, BLINK_SLOW_PERIOD_S / 2),)),
    LedPattern.BLINK_FAST: PatternShape(BLINK_FAST_PERIOD_S, ((0.0, BLINK_FAST_PERIOD_S / 2),)),
    LedPattern.DOUBLE_BLINK: PatternShape(
        DOUBLE_BLINK_PERIOD_S,
        ((0.0, DOUBLE_BLINK_FLASH_S), (2 * DOUBLE_BLINK_FLASH_S, 3 * DOUBLE_BLINK_FLASH_S)),
    ),
}

Display = Mapping[LedColour, LedPattern]


def is_on(pattern: LedPattern, phase_s: float) -> bool:
    """Whether an LED with this pattern is lit phase_s seconds after the display's epoch."""
    if pattern is LedPattern.OFF:
        return False
    if pattern is LedPattern.SOLID:
        return True
    shape = SHAPES[pattern]
    t_s = phase_s % shape.period_s
    return any(start_s <= t_s < end_s for start_s, end_s in shape.on_windows_s)


def next_edge_s(pattern: LedPattern, phase_s: float) -> float:
    """The first phase strictly after phase_s at which this LED switches; inf for a steady LED."""
    shape = SHAPES.get(pattern)
    if shape is None:
        return math.inf
    n_period = math.floor(phase_s / shape.period_s)
    # Candidates in this period and the next cover every case (the last window may end at the period's end).
    for k in (n_period, n_period + 1):
        base_s = k * shape.period_s
        for start_s, end_s in shape.on_windows_s:
            for edge_s in (base_s + start_s, base_s + end_s):
                if edge_s > phase_s:
                    return edge_s
    return (n_period + 2) * shape.period_s  # unreachable for a valid shape


def display_bits(display: Display, phase_s: float) -> int:
    """6200h:01 LED bits of a display at phase_s seconds after its epoch."""
    bits = 0
    for colour, pattern in display.items():
        if is_on(pattern, phase_s):
            bits |= 1 << int(colour)
    return bits


def display_next_edge_s(display: Display, phase_s: float) -> float:
    """The first phase after phase_s at which any LED of the display switches; inf if all are steady."""
    return min((next_edge_s(p, phase_s) for p in display.values()), default=math.inf)
