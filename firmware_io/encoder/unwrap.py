# Turns the encoder's wrapping raw position into a continuous count, across wraps, gaps and node resets.
"""Position unwrapping for a CiA 406 encoder whose position value wraps at the total measuring range (6002h).

Between consecutive frames the belt moves far less than half the range, so the step from one raw value to
the next is taken modulo the range and folded into (-range/2, +range/2]: a jump of more than half the range
is a wrap. Across a gap (lost frames, stale encoder) the fold is centred on the step predicted from the
recent speed instead of on zero, so a long gap at speed still unwraps to the right turn as long as the speed
was roughly steady.

After a node reset (or anything else that makes the raw position untrustworthy, e.g. a bus reconnect during
which a reset may have been missed) the raw value may restart anywhere. `rebase()` then makes the next raw
value decide: if it still continues the count (its step differs from the one predicted at the last speed
by at most REBASE_TOLERANCE times that step, so a belt that stopped or ran up to twice as fast over the gap
qualifies, and it is not where a position restarted at 0 could be by then: an absolute encoder, or a node
that never reset while the host was deaf, e.g. through a host stall), it is unwrapped as usual and the count
stays exact (`rebases_continued`). Otherwise the count continues from the extrapolation at the
last measured speed over the gap, so it never jumps (`rebases`); that count is an estimate, off by however
much the belt's real travel over the gap differed from the extrapolation (`last_rebase_gap_s`), and the
driver logs it. Extrapolating when the raw value was exact would shift every later position by that error
(at 100 mm/s and +-10 % speed variation a 2.5 s gap is up to 25 mm), relative to anything that counts the
same encoder (the robot's tracking input).
"""

from __future__ import annotations

from collections import deque

VELOCITY_WINDOW_S = 0.05  # s of history used for the speed estimate that predicts steps across gaps
REBASE_TOLERANCE = 1.0  # after rebase(): a raw step within this share of the predicted step of it continues
REBASE_MIN_TOLERANCE_TICKS = 64  # ... or within this many ticks (a belt that stood still before the gap)


class Unwrapper:
    def __init__(self, measuring_range: int) -> None:
        if not isinstance(measuring_range, int) or measuring_range < 2:
            raise ValueError(f"total measuring range must be an integer >= 2 ticks, got {measuring_range!r}")
        self.measuring_range = measuring_range
        self._last_raw: int | None = None
        self._count = 0
        self._rebase_pending = False
        self._history: deque[tuple[float, int]] = deque()
        self.wraps_forward = 0
        self.wraps_backward = 0
        self.rebases = 0  # re-based by extrapolation: the count is an estimate since
        self.rebases_continued = 0  # rebase() requests the raw value answered by continuing the count
        self.last_rebase_gap_s = 0.0  # the gap the last rebase() request bridged
        self.last_extrapolated_count: int | None = None  # the first count after the last extrapolated re-base

    @property
    def count(self) -> int | None:
        return None if self._last_raw is None else self._count

    def velocity_ticks_s(self) -> float:
        """Speed over the last VELOCITY_WINDOW_S, 0 without enough history."""
        if len(self._history) < 2:
            return 0.0
        (t0, c0), (t1, c1) = self._history[0], self._history[-1]
        return (c1 - c0) / (t1 - t0) if t1 > t0 else 0.0

    def rebase(self) -> None:
        """Make the next raw value continue the count instead of being unwrapped against the last one."""
        if self._last_raw is not None:
            self._rebase_pending = True

    def feed(self, t_s: float, raw: int) -> int:
        """Continuous count for raw position `raw` received at t_s."""
        if not 0 <= raw < self.measuring_range:
            raise ValueError(f"raw position {raw} outside the measuring range 0..{self.measuring_range - 1}")
        if self._last_raw is None:
            self._count = raw
        else:
            dt_s = t_s - self._history[-1][0]
            predicted = round(self.velocity_ticks_s() * dt_s) if dt_s > 0 else 0
            if self._rebase_pending:
                self._rebase_pending = False
                self.last_rebase_gap_s = dt_s
                if self._continues(raw, predicted):
                    self._count += self._step(raw - self._last_raw, predicted)
                    self.rebases_continued += 1
                else:
                    self._count += predicted
                    self._history.clear()
                    self.rebases += 1
                    self.last_extrapolated_count = self._count
            else:
                self._count += self._step(raw - self._last_raw, predicted)
        self._last_raw = raw
        self._remember(t_s)
        return self._count

    @property
    def rebase_pending(self) -> bool:
        return self._rebase_pending

    def _fold(self, ticks: int) -> int:
        """ticks modulo the range, into (-range/2, range/2]."""
        rng = self.measuring_range
        ticks %= rng
        return ticks - rng if ticks > rng // 2 else ticks

    def _continues(self, raw: int, predicted: int) -> bool:
        """Whether raw, the first value after rebase(), continues the count rather than restarting it."""
        tol = max(REBASE_TOLERANCE * abs(predicted), REBASE_MIN_TOLERANCE_TICKS)
        if abs(self._fold(raw - self._last_raw - predicted)) > tol:
            return False  # the raw value jumped: the node restarted its position
        # A position restarted at 0 during the gap would be within the gap's travel of 0 now: where the
        # raw value is, both are possible (a small measuring range, a count near 0), the restart is assumed.
        return abs(self._fold(raw)) > abs(predicted) + tol

    def _step(self, raw_delta: int, predicted: int) -> int:
        rng = self.measuring_range
        # Fold the residual against the prediction into (-rng/2, rng/2]: more than half a range is a wrap.
        residual = (raw_delta - predicted) % rng
        if residual > rng // 2:
            residual -= rng
        step = predicted + residual
        if raw_delta - step > 0:
            self.wraps_backward += (raw_delta - step) // rng
        elif step - raw_delta > 0:
            self.wraps_forward += (step - raw_delta) // rng
        return step

    def _remember(self, t_s: float) -> None:
        history = self._history
        if history and t_s < history[-1][0]:
            # Timestamps out of order (clock step): restart the speed estimate rather than use a negative dt.
            history.clear()
        history.append((t_s, self._count))
        while len(history) > 2 and t_s - history[0][0] > VELOCITY_WINDOW_S:
            history.popleft()
