# The robot controller's encoder count against the host's: the offset between them, and a Robot that converts.
"""Count sync: the host's encoder count (the CAN encoder, unwrapped) and the robot controller's tracking
counter count the same belt, but from different origins: the controller's counter starts wherever it stood
when the controller came up, the host's wherever the CAN node's position value stood. A PLACE_TRACK names
the controller's count, so the host must convert its own count, which it plans in, into the controller's.

The offset (controller minus host, ticks) is measured from every PONG that carries ``cnt``: the controller
read its counter somewhere between the PING leaving the host (t_send) and the PONG arriving (t_rx), so

    offset = cnt - host_count((t_send + t_rx) / 2)   within   +- |belt speed| * (t_rx - t_send) / 2

(plus a tick, and a margin for the host count's interpolation). With the belt stopped the reading is exact,
whatever the round trip; at speed the round trip bounds it (over a pty at real time well under 0.1 mm). The
sync keeps the tightest reading since its last reset and narrows it as better ones come. A reading that
disagrees with the kept one by more than both bounds and CHANGE_TOLERANCE_MM says the offset itself moved:
it is taken, counted and logged (robot.count_offset_changed).

Reset (every reading dropped, a new offset from the next PONG, within half a second) when:
- the host's count was re-based by extrapolation (the encoder's position value restarted: the host's count
  is then off by however far the belt's travel over the gap differed from the estimate, and the new offset
  takes that out for everything counted from then on). Until the next reading the old offset stands in
  (provisional: off by no more than that estimate, usually a fraction of a millimetre). Counts from before
  the re-base (below the driver's first extrapolated count: a job planned earlier, still in the queue) keep
  the old offset, which was right for them (the belt runs forward while assembling; a procedure that
  carries the belt back below that count after a re-base would get the old offset, off by the estimate);
- a new encoder driver counts (the host's count starts from the position value afresh) or the controller
  restarted (its boot id changed: a new counter). The old offset means nothing then: a conversion is refused
  (CountSyncError) until the next reading.

A place converts its count with the offset of the moment it was submitted, and its result's count back with
the same one, so a reset while it runs does not touch it.

A controller whose PONG has no ``cnt`` is assumed to share the host's origin (offset 0, logged once).
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import structlog

from firmware_io.errors import DeviceOperationError
from firmware_io.robot.base import (
    CountReading,
    MotionHandle,
    MotionResult,
    PlaceResult,
    PlaceTrack,
    Robot,
    RobotCommand,
    RobotStatus,
)

log = structlog.get_logger(__name__)

CHANGE_TOLERANCE_MM = 1.0  # a reading this far outside the kept one's bounds is a moved offset
INTERPOLATION_MARGIN_MM = 0.05  # the host count between two encoder samples (a belt at steady speed)
MAX_EXTRAPOLATION_S = 0.25  # a reading this far past the newest encoder sample is not used


class CountSyncError(DeviceOperationError):
    """No offset between the host's and the controller's counts is known (just after a reset)."""


@dataclass(frozen=True, slots=True)
class CountOffset:
    offset_ticks: int  # controller count minus host count
    bound_ticks: float  # the reading's half-width


class CountSync:
    """The offset between the controller's count and the host's, from PONG readings.

    ``host_count_at(t_s)``: the host's count at host time t_s and its speed (ticks/s), or None when the
    encoder history does not cover t_s. ``host_rebases()``: how often the encoder driver re-based its count
    by extrapolation (stats["rebases"]); ``host_epoch()``: changes when a new encoder driver counts (the
    acquisition run); ``host_rebase_count()``: the driver's first count after its last extrapolated re-base.
    A change of either resets the sync (see the module doc).
    """

    def __init__(self, host_count_at: Callable[[float], tuple[float, float] | None], *, ticks_per_mm: float,
                 host_rebases: Callable[[], int] = lambda: 0, host_epoch: Callable[[], object] = lambda: 0,
                 host_rebase_count: Callable[[], int | None] = lambda: None) -> None:
        self.host_count_at = host_count_at
        self.ticks_per_mm = float(ticks_per_mm)
        self.host_rebases = host_rebases
        self.host_epoch = host_epoch
        self.host_rebase_count = host_rebase_count
        # (first host count after the last extrapolated re-base, the offset for counts below it)
        self._before_rebase: tuple[int, int] | None = None
        self._rebases_seen = host_rebases()
        self._epoch_seen = host_epoch()
        self._kept: CountOffset | None = None
        self._provisional: CountOffset | None = None  # after a soft reset, until the next reading
        self._boot_id: str | None = None
        self._shared_origin = False  # the controller gives no cnt: offset 0 assumed
        self.stats = {"readings": 0, "used": 0, "uncovered": 0, "changes": 0, "resets": 0, "no_cnt": 0,
                      "provisional": 0, "before_rebase": 0, "refused": 0}
        self.last_change_mm = 0.0
        self.reset_reason = "no reading yet"

    # ---- readings ----------------------------------------------------------------------------------------

    def observe(self, reading: CountReading) -> None:
        """A PONG's cnt (a RobotLink count listener)."""
        self._check_rebase()
        self.stats["readings"] += 1
        if self._boot_id is not None and reading.boot_id != self._boot_id:
            self._reset(f"the controller restarted (boot {self._boot_id} -> {reading.boot_id})", soft=False)
        self._boot_id = reading.boot_id
        t_mid = 0.5 * (reading.t_send_s + reading.t_rx_s)
        host = self.host_count_at(t_mid)
        if host is None:
            self.stats["uncovered"] += 1
            return
        count, speed_ticks_s = host
        bound = (abs(speed_ticks_s) * 0.5 * max(0.0, reading.t_rx_s - reading.t_send_s) + 1.0
                 + INTERPOLATION_MARGIN_MM * self.ticks_per_mm)
        new = CountOffset(round(reading.count - count), bound)
        self.stats["used"] += 1
        kept = self._kept
        if kept is None:
            self._kept, self._provisional = new, None
            log.info("robot.count_offset", offset_ticks=new.offset_ticks,
                     bound_mm=round(bound / self.ticks_per_mm, 3), boot_id=reading.boot_id)
            return
        apart = abs(new.offset_ticks - kept.offset_ticks)
        if apart > new.bound_ticks + kept.bound_ticks + CHANGE_TOLERANCE_MM * self.ticks_per_mm:
            self.stats["changes"] += 1
            self.last_change_mm = (new.offset_ticks - kept.offset_ticks) / self.ticks_per_mm
            log.warning("robot.count_offset_changed", was_ticks=kept.offset_ticks, now_ticks=new.offset_ticks,
                        change_mm=round(self.last_change_mm, 2), bound_mm=round(bound / self.ticks_per_mm, 3),
                        note="the controller's counter and the host's no longer count together: the new "
                             "offset is used from here on")
            self._kept = new
        elif new.bound_ticks < kept.bound_ticks:
            self._kept = new

    def observe_missing_cnt(self) -> None:
        """A PONG without cnt: this controller does not report its count."""
        self.stats["no_cnt"] += 1
        if not self._shared_origin:
            log.warning("robot.count_sync_unavailable",
                        note="the controller's PONG has no cnt: its count is assumed to be the host's")
        self._shared_origin = True

    # ---- conversion --------------------------------------------------------------------------------------

    @property
    def offset(self) -> CountOffset | None:
        """The offset measured since the last reset (None: none yet)."""
        self._check_rebase()
        return self._kept

    def offset_ticks(self, host_count: int | None = None) -> int:
        """What converting ``host_count`` uses: the old offset for a count from before the last extrapolated
        re-base; else the measured offset, else the provisional one after a soft reset, else 0 for a
        controller without cnt; CountSyncError when none of them applies."""
        kept = self.offset
        before = self._before_rebase
        if before is not None and host_count is not None and host_count < before[0]:
            self.stats["before_rebase"] += 1
            return before[1]
        if kept is not None:
            return kept.offset_ticks
        if self._provisional is not None:
            self.stats["provisional"] += 1
            return self._provisional.offset_ticks
        if self._shared_origin:
            return 0
        self.stats["refused"] += 1
        raise CountSyncError(f"the robot controller's encoder count is not synchronised with the host's "
                             f"({self.reset_reason}); the next PONG synchronises it")

    def to_robot(self, host_count: int) -> int:
        """The controller's count for host count ``host_count`` (CountSyncError if no offset applies)."""
        return int(host_count) + self.offset_ticks(int(host_count))

    def to_host(self, robot_count: int) -> int:
        return int(robot_count) - self.offset_ticks()

    def summary(self) -> dict[str, object]:
        kept = self._kept
        return {**self.stats, "offset_ticks": None if kept is None else kept.offset_ticks,
                "bound_mm": None if kept is None else round(kept.bound_ticks / self.ticks_per_mm, 4),
                "last_change_mm": round(self.last_change_mm, 3)}

    def _check_rebase(self) -> None:
        epoch = self.host_epoch()
        if epoch != self._epoch_seen:
            self._epoch_seen, self._rebases_seen = epoch, self.host_rebases()
            self._reset("a new encoder driver counts from the position value afresh", soft=False)
            return
        n = self.host_rebases()
        if n != self._rebases_seen:
            self._rebases_seen = n
            old = self._kept or self._provisional
            first = self.host_rebase_count()
            self._reset("the host's encoder count was re-based by extrapolation", soft=True)
            if old is not None and first is not None:
                self._before_rebase = (int(first), old.offset_ticks)

    def _reset(self, reason: str, *, soft: bool) -> None:
        if self._kept is not None:
            self.stats["resets"] += 1
            log.warning("robot.count_sync_reset", reason=reason, was_ticks=self._kept.offset_ticks,
                        provisional=soft)
        self._provisional = (self._kept or self._provisional) if soft else None
        if not soft:
            self._before_rebase = None
        self._kept = None
        self.reset_reason = reason


def interpolate_count(samples: Sequence[tuple[float, int]], t_s: float, *,
                      max_extrapolation_s: float = MAX_EXTRAPOLATION_S) -> tuple[float, float] | None:
    """(count, ticks/s) at t_s from (t_s, count) samples in time order: interpolated between the two around
    t_s, extrapolated at the last speed for up to max_extrapolation_s past the newest. None if not covered."""
    if len(samples) < 2:
        return None
    t_first, t_last = samples[0][0], samples[-1][0]
    if t_s < t_first or t_s > t_last + max_extrapolation_s:
        return None
    if t_s >= t_last:
        (t0, c0), (t1, c1) = samples[-2], samples[-1]
    else:
        hi = bisect.bisect_right(samples, t_s, key=lambda sample: sample[0])  # samples[hi - 1].t <= t_s
        (t0, c0), (t1, c1) = samples[hi - 1], samples[hi]
    if t1 <= t0:
        return float(c1), 0.0
    speed = (c1 - c0) / (t1 - t0)
    return c0 + speed * (t_s - t0), speed


class _ConvertedHandle(MotionHandle):
    """A PLACE_TRACK's handle whose result carries the host's count (converted with the submit's offset)."""

    def __init__(self, inner: MotionHandle, offset_ticks: int, command: RobotCommand) -> None:
        self._inner = inner
        self._offset_ticks = offset_ticks
        self.command = command  # as the host asked for it (host count)

    @property
    def seq(self) -> int | None:  # type: ignore[override]
        return self._inner.seq

    async def accepted(self) -> None:
        await self._inner.accepted()

    async def result(self) -> MotionResult:
        res = await self._inner.result()
        if isinstance(res, PlaceResult):
            return PlaceResult(res.seq, res.pose, res.count - self._offset_ticks)
        return res

    def done(self) -> bool:
        return self._inner.done()

    @property
    def ahead_s(self) -> float | None:
        return self._inner.ahead_s


class CountSyncedRobot(Robot):
    """A Robot in the host's counts: PLACE_TRACK's count is converted to the controller's on the way out, a
    PlaceResult's back on the way in; everything else passes through. ``link`` is the RobotLink underneath."""

    def __init__(self, link: Robot, sync: CountSync) -> None:
        self.link = link
        self.sync = sync
        listeners = getattr(link, "count_listeners", None)
        if listeners is not None:
            listeners.append(sync.observe)

    def submit(self, command: RobotCommand) -> MotionHandle:
        if isinstance(command, PlaceTrack):
            offset = self.sync.offset_ticks(int(command.count))
            robot_cmd = PlaceTrack(command.x_mm, command.y_mm, command.theta_deg, int(command.count) + offset)
            return _ConvertedHandle(self.link.submit(robot_cmd), offset, command)
        return self.link.submit(command)

    async def status(self) -> RobotStatus:
        status = await self.link.status()
        if status.count is None:
            self.sync.observe_missing_cnt()
        return status

    async def close(self) -> None:
        listeners = getattr(self.link, "count_listeners", None)
        if listeners is not None and self.sync.observe in listeners:
            listeners.remove(self.sync.observe)
        await self.link.close()

    @property
    def connected(self) -> bool:
        return bool(getattr(self.link, "connected", True))

    @property
    def boot_id(self) -> str | None:
        return getattr(self.link, "boot_id", None)
