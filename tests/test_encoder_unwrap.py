# Unit tests of the position unwrapping: wraps both ways, the half-range rule, gaps and re-basing.
from __future__ import annotations

import pytest

from firmware_io.encoder.unwrap import Unwrapper

RANGE = 1000


def feed_all(u: Unwrapper, truth: list[int], dt_s: float = 0.002) -> list[int]:
    return [u.feed(i * dt_s, c % RANGE) for i, c in enumerate(truth)]


def test_forward_and_backward_wraps_give_the_true_count() -> None:
    truth = list(range(900, 3500, 37)) + list(range(3500, -2600, -41))
    u = Unwrapper(RANGE)
    counts = feed_all(u, truth)
    assert [c - counts[0] for c in counts] == [t - truth[0] for t in truth]
    assert u.wraps_forward == 3  # 900 -> 3500 crosses 1000, 2000, 3000
    assert u.wraps_backward == 3 + 3  # back over 3000, 2000, 1000, then 0, -1000, -2000


def test_half_range_rule() -> None:
    u = Unwrapper(RANGE)
    u.feed(0.0, 0)
    assert u.feed(10.0, 500) == 500  # exactly half: taken forward (no speed known over a 10 s gap)
    u = Unwrapper(RANGE)
    u.feed(0.0, 0)
    assert u.feed(10.0, 501) == -499  # more than half forward is a backward wrap


def test_gap_is_bridged_by_the_speed_prediction() -> None:
    # 5 ticks per 2 ms = 2500 ticks/s; a 0.5 s gap moves 1250 ticks, more than a whole range.
    u = Unwrapper(RANGE)
    truth = list(range(0, 200, 5))
    feed_all(u, truth)
    t_gap_end = (len(truth) - 1) * 0.002 + 0.5
    true_after = truth[-1] + round(2500 * 0.5)
    assert u.feed(t_gap_end, true_after % RANGE) == true_after


def test_rebase_continues_the_count_at_the_last_speed() -> None:
    u = Unwrapper(RANGE)
    truth = list(range(0, 200, 5))  # 2500 ticks/s
    feed_all(u, truth)
    u.rebase()
    t_last = (len(truth) - 1) * 0.002
    # After a reset the raw value restarted at 17; the count continues from the extrapolation.
    count = u.feed(t_last + 0.1, 17)
    assert count == truth[-1] + 250
    assert u.feed(t_last + 0.102, 22) == count + 5  # and then follows the raw steps
    assert u.rebases == 1


def test_rebase_keeps_the_exact_count_when_the_position_value_continued() -> None:
    """A reconnect after a host stall re-bases, but the node never reset: its position value is still the
    belt's, so the count must follow it, not the extrapolation (which a belt that ran 20 % faster over the
    1.5 s gap puts 750 ticks, 19 mm at 40 ticks/mm, behind: every later placement would be off by that)."""
    u = Unwrapper(2**24)
    truth = list(range(240_000, 240_200, 5))  # 2500 ticks/s
    counts = [u.feed(i * 0.002, c) for i, c in enumerate(truth)]
    origin = counts[0] - truth[0]
    u.rebase()
    t_last = (len(truth) - 1) * 0.002
    true_after = truth[-1] + round(3000 * 1.5)  # faster than the last speed over the gap
    assert u.feed(t_last + 1.5, true_after) - origin == true_after
    assert u.feed(t_last + 1.502, true_after + 6) - origin == true_after + 6
    assert (u.rebases, u.rebases_continued) == (0, 1)
    assert u.last_rebase_gap_s == pytest.approx(1.5)
    # A stopped belt (the prediction was the whole travel) continues too.
    u.rebase()
    assert u.feed(t_last + 3.0, true_after + 6) - origin == true_after + 6
    assert (u.rebases, u.rebases_continued) == (0, 2)


def test_rebase_extrapolates_when_the_position_value_restarted() -> None:
    u = Unwrapper(2**24)
    truth = list(range(240_000, 240_200, 5))
    counts = [u.feed(i * 0.002, c) for i, c in enumerate(truth)]
    u.rebase()
    t_last = (len(truth) - 1) * 0.002
    # The node reset during the gap: its position restarted at 0 and is where the travel since took it.
    assert u.feed(t_last + 0.1, 120) == counts[-1] + 250
    assert (u.rebases, u.rebases_continued) == (1, 0)
    # Near 0 a restart and a continuation cannot be told apart: the restart is assumed.
    u = Unwrapper(2**24)
    counts = [u.feed(i * 0.002, c) for i, c in enumerate(range(0, 200, 5))]
    u.rebase()
    assert u.feed(t_last + 0.1, 195 + 250) == counts[-1] + 250
    assert (u.rebases, u.rebases_continued) == (1, 0)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="measuring range"):
        Unwrapper(1)
    u = Unwrapper(RANGE)
    with pytest.raises(ValueError, match="outside the measuring range"):
        u.feed(0.0, RANGE)
    assert u.count is None
