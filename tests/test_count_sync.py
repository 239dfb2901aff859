# appliance/motion/count_sync.py: the offset between the controller's count and the host's, and conversion.
from __future__ import annotations

import asyncio

import pytest

from appliance.motion.count_sync import CountSync, CountSyncedRobot, CountSyncError, interpolate_count
from firmware_io.robot.base import (
    CountReading,
    Home,
    MotionHandle,
    MotionResult,
    PlaceResult,
    PlaceTrack,
    Robot,
    RobotCommand,
    RobotPose,
    RobotStatus,
)

TPM = 40.0
OFFSET = 123_456_789  # the controller's counter minus the host's


class Belt:
    """The host's count: 4000 ticks/s (100 mm/s) from t = 0, or stopped."""

    def __init__(self, speed_ticks_s: float = 4000.0) -> None:
        self.speed = speed_ticks_s
        self.rebases = 0  # the encoder driver's extrapolated re-bases
        self.first_after_rebase: int | None = None  # the driver's first count after the last one
        self.driver = 1  # which encoder driver counts (the acquisition run)

    def host(self, t_s: float) -> float:
        return 1000.0 + self.speed * t_s

    def count_at(self, t_s: float) -> tuple[float, float] | None:
        return (self.host(t_s), self.speed) if t_s >= 0 else None

    def reading(self, t_send_s: float, rtt_s: float, *, at: float = 0.5, offset: int = OFFSET,
                boot: str = "b1") -> CountReading:
        """A PONG whose count the controller read a share ``at`` into the round trip."""
        t_read = t_send_s + at * rtt_s
        return CountReading(round(self.host(t_read)) + offset, t_send_s, t_send_s + rtt_s, boot)


def _sync(belt: Belt) -> CountSync:
    return CountSync(belt.count_at, ticks_per_mm=TPM, host_rebases=lambda: belt.rebases,
                     host_epoch=lambda: belt.driver, host_rebase_count=lambda: belt.first_after_rebase)


def test_a_standstill_reading_is_exact_whatever_the_round_trip() -> None:
    belt = Belt(0.0)
    sync = _sync(belt)
    with pytest.raises(CountSyncError, match="not synchronised"):
        sync.to_robot(5000)
    sync.observe(belt.reading(1.0, 0.2, at=0.9))
    assert sync.to_robot(5000) == 5000 + OFFSET
    assert sync.to_host(5000 + OFFSET) == 5000


def test_at_speed_the_tightest_reading_wins_and_stays_within_its_bound() -> None:
    belt = Belt()
    sync = _sync(belt)
    # A slow round trip read late, then a fast one: the fast one is kept, its error within 1 mm / 10.
    sync.observe(belt.reading(1.0, 0.050, at=0.9))  # 20 ms late: 80 ticks (2 mm) off
    first = sync.offset
    assert first is not None and abs(first.offset_ticks - OFFSET) <= first.bound_ticks
    for k in range(5):
        sync.observe(belt.reading(2.0 + k, 0.002, at=0.8))
    kept = sync.offset
    assert kept is not None and kept.bound_ticks < first.bound_ticks
    assert abs(kept.offset_ticks - OFFSET) <= 0.1 * TPM
    assert sync.stats["changes"] == 0


def test_a_moved_offset_is_taken_and_counted() -> None:
    belt = Belt()
    sync = _sync(belt)
    sync.observe(belt.reading(1.0, 0.002))
    sync.observe(belt.reading(1.5, 0.002, offset=OFFSET + 400))  # 10 mm: the counters slipped
    assert sync.stats["changes"] == 1 and sync.last_change_mm == pytest.approx(10.0, abs=0.1)
    assert abs(sync.to_robot(0) - (OFFSET + 400)) <= 4


def test_a_host_rebase_resets_the_sync_and_the_old_offset_stands_in_until_the_next_reading() -> None:
    belt = Belt(0.0)
    sync = _sync(belt)
    sync.observe(belt.reading(1.0, 0.01))
    belt.rebases += 1  # the host's count was extrapolated across a gap: off by the estimate's error
    assert sync.offset is None and sync.to_robot(0) == OFFSET and sync.stats["provisional"] == 1
    sync.observe(belt.reading(2.0, 0.01, offset=OFFSET - 77))  # the extrapolation was 77 ticks short
    assert sync.to_robot(0) == OFFSET - 77 and sync.stats["resets"] == 1 and sync.stats["changes"] == 0


def test_counts_from_before_an_extrapolated_rebase_keep_the_offset_that_was_right_for_them() -> None:
    belt = Belt(0.0)
    sync = _sync(belt)
    sync.observe(belt.reading(1.0, 0.01))
    belt.rebases, belt.first_after_rebase = 1, 50_000  # the driver re-based at count 50000
    sync.observe(belt.reading(2.0, 0.01, offset=OFFSET - 77))
    assert sync.to_robot(49_000) == 49_000 + OFFSET  # a job planned before the re-base, still queued
    assert sync.to_robot(50_000) == 50_000 + OFFSET - 77  # counted since: the new offset
    assert sync.stats["before_rebase"] == 1
    belt.driver += 1  # a new driver: nothing from before carries over
    sync.observe(belt.reading(3.0, 0.01, offset=OFFSET + 5))
    assert sync.to_robot(49_000) == 49_000 + OFFSET + 5


def test_a_new_encoder_driver_or_a_controller_restart_leaves_no_offset_until_the_next_reading() -> None:
    belt = Belt(0.0)
    sync = _sync(belt)
    sync.observe(belt.reading(1.0, 0.01))
    belt.driver += 1  # a new driver counts from the position value, which may have restarted
    with pytest.raises(CountSyncError, match="new encoder driver"):
        sync.to_robot(0)
    assert sync.stats["refused"] == 1
    sync.observe(belt.reading(2.0, 0.01, offset=OFFSET + 9_000_000))
    assert sync.to_robot(0) == OFFSET + 9_000_000 and sync.stats["resets"] == 1
    sync.observe(belt.reading(3.0, 0.01, offset=5, boot="b2"))  # a new controller counts from elsewhere
    assert sync.to_robot(0) == 5 and sync.stats["resets"] == 2 and sync.stats["changes"] == 0
    sync.observe(belt.reading(4.0, 0.01, offset=5, boot="b3"))
    belt.rebases += 1  # a soft reset right after a hard one: nothing to stand in but the newest offset
    assert sync.to_robot(0) == 5


def test_a_reading_the_encoder_history_does_not_cover_is_not_used() -> None:
    belt = Belt(0.0)
    sync = _sync(belt)
    sync.observe(belt.reading(-1.0, 0.01))
    assert sync.offset is None and sync.stats["uncovered"] == 1


def test_a_controller_without_cnt_is_taken_to_share_the_hosts_origin() -> None:
    sync = _sync(Belt())
    sync.observe_missing_cnt()
    assert sync.to_robot(4321) == 4321 and sync.to_host(4321) == 4321


def test_interpolate_count() -> None:
    samples = [(0.0, 0), (0.01, 40), (0.02, 80), (0.03, 120)]
    assert interpolate_count(samples, 0.015) == pytest.approx((60.0, 4000.0))
    assert interpolate_count(samples, 0.0) == pytest.approx((0.0, 4000.0))
    assert interpolate_count(samples, 0.1) == pytest.approx((400.0, 4000.0))  # extrapolated 70 ms
    assert interpolate_count(samples, 0.5) is None  # too far past the newest sample
    assert interpolate_count(samples, -0.01) is None
    assert interpolate_count(samples[:1], 0.0) is None


# ---- the converting Robot -------------------------------------------------------------------------------

class _Handle(MotionHandle):
    def __init__(self, command: RobotCommand, result: MotionResult) -> None:
        self.command, self.seq, self._res = command, 7, result

    async def accepted(self) -> None:
        return None

    async def result(self) -> MotionResult:
        return self._res

    def done(self) -> bool:
        return True

    @property
    def ahead_s(self) -> float | None:
        return 1.5


class _Link(Robot):
    def __init__(self) -> None:
        self.count_listeners: list = []
        self.sent: list[RobotCommand] = []

    def submit(self, command: RobotCommand) -> MotionHandle:
        self.sent.append(command)
        pose = RobotPose(0.0, 0.0, 0.0, 0.0)
        if isinstance(command, PlaceTrack):
            return _Handle(command, PlaceResult(7, pose, command.count + 200))  # released 5 mm later
        return _Handle(command, MotionResult(7, pose))

    async def status(self) -> RobotStatus:
        return RobotStatus(RobotPose(0, 0, 0, 0), False, False, True, 4, 4, "b1", 0.0, 99)

    async def close(self) -> None:
        return None


def test_the_synced_robot_converts_place_track_both_ways() -> None:
    belt = Belt(0.0)
    sync = _sync(belt)
    link = _Link()
    robot = CountSyncedRobot(link, sync)
    assert link.count_listeners == [sync.observe]
    link.count_listeners[0](belt.reading(1.0, 0.01))  # a PONG arrives
    handle = robot.submit(PlaceTrack(1.0, 2.0, 3.0, 5000))
    assert link.sent[-1] == PlaceTrack(1.0, 2.0, 3.0, 5000 + OFFSET)
    assert handle.command == PlaceTrack(1.0, 2.0, 3.0, 5000) and handle.seq == 7 and handle.ahead_s == 1.5
    result = asyncio.run(handle.result())
    assert isinstance(result, PlaceResult) and result.count == 5200  # in the host's count again
    # A reset while a place runs does not touch it: its result goes back with the offset it went out with.
    late = robot.submit(PlaceTrack(1.0, 2.0, 3.0, 6000))
    belt.driver += 1
    result = asyncio.run(late.result())
    assert isinstance(result, PlaceResult) and result.count == 6200
    other = robot.submit(Home())  # everything else passes through untouched
    assert link.sent[-1] is other.command
    asyncio.run(robot.close())
    assert link.count_listeners == []
