# Calibration and target practice on the cell: the robot lays targets, the belt carries them back, we scan.
"""The procedures the daemon runs with the devices.

Calibration (:func:`calibrate`)
    With the belt stopped, the robot picks calibration targets (rigid discs) from the dispenser and places
    each at a commanded robot point (PlaceTrack at the current count, so no belt tracking is involved: the
    tracking parameters are what we are calibrating). Those points are downstream of the laser, where the
    arm reaches, and the scanner images on forward travel only, so the belt runs backwards until every
    target is upstream of the laser, then forwards at the scanning speed past them. Each target's footprint
    centroid in the scans gives its belt coordinates, hence its conveyor point (u, v) at the count it was
    placed at; a least-squares fit (appliance.calibration.fit) gives the transform. A target point may carry
    a third value, the tool yaw to place it at (else 0): with about half the targets at 180 deg
    (:func:`target_tool_yaws` chooses which) the fit also measures the target's offset on the suction cup,
    which would otherwise stay in the frames (see appliance.calibration.fit).

    Acquisition emits each belt position once (a reversal does not rescan what already passed), so the
    caller passes ``rearm_scanner``, awaited while the belt stands upstream, which makes the acquisition
    forget its high-water mark (the daemon restarts its acquisition task). Measurements are matched to the
    commanded targets through ``guess`` (the nominal transform from the cell profile's robot mount,
    Frames.from_mount): nearest measured blob within MATCH_RADIUS_MM of where the guess puts a target.

Component learning (:func:`learn_component_grasp`)
    The same carry-back scan for ``samples`` components placed from the dispenser at known tool poses (the
    first at the given pose, the others LEARN_SPACING_MM apart towards the laser, same yaw): the first one's
    scan is the component scan (the learned component); every other one is found in its scan with the
    matcher, as target practice finds its shots. Each gives a grasp sample (appliance.frames.grasp_sample);
    the grasp is their mean, and their spread (the dispenser's repeatability) is logged and kept with it.

Target practice (:func:`target_practice`, paper 3.2)
    The whole chain robot -> scanner -> system frame -> robot with a learned component: place a component
    with its reference point commanded at a robot point and turn, scan it, find it with the matcher (the
    footprint as the hole), map the result back into the robot frame at the placing count, and report the
    placement error. The daemon refuses assembly while ``report.acceptable(limit_mm)`` is false.

Refining the grasp with target practice (:func:`refine_grasp`)
    Each shot is one more pick with a known tool pose and a measured result, i.e. one more grasp sample, as
    good as a learning sample: :func:`refine_grasp` folds them into the running mean (a shot whose sample
    lies FOLD_OUTLIER_MM or more from the grasp is a mismatch and left out; so is one with another
    footprint within MIN_CLEARANCE_MM, which is not measured cleanly, and component learning leaves out
    such samples too). The shots that were folded in no longer test the grasp, so the daemon verifies the
    refined grasp with a new round of target practice.

A clear belt (:func:`clear_belt`)
    Every procedure leaves what it placed on the belt (targets, learning samples, practice shots), and the
    carry-back brings everything near its window back under the scanner. Before placing, each procedure
    therefore runs the belt forward until whatever lay downstream of the laser is clear of the points it
    will place at and of its carry-back (``clear_belt_first``, default on; about 1 m of travel). Without
    it a target-practice shot can land beside or on a component-learning sample (the daemon starts practice
    a few seconds after learning, so the belt has moved only a few hundred mm, how far depending on the
    host's load): a shot beside a sample is measured 1-7 mm off and folded into the grasp as a good sample
    (seen: the grasp moved 1.3 mm, every later placement 1 mm off); one on top of it is matched to the
    merged footprint (tens of mm off) or not found at all ("nothing found within 40 mm").

On a belt this station does not drive (``conveyor`` None: a station downstream on a line whose belt another
station runs forward at line speed) nothing can be carried back: what the robot places must pass under the
laser on the belt's own forward travel, so every point to place must lie upstream of the laser by
FORWARD_ONLY_UPSTREAM_MM (:func:`check_forward_only`, before anything is picked: an arm whose reach ends
downstream of its laser is refused with the reason). Scans are then collected from the first place on, each
part is placed on the moving belt with the controller tracking it (the procedure sets the controller's BELT
from the frames it knows, so the tool's point at release is known exactly: :func:`tracked_tool_xy`), a part
that reached the laser before it was released is an error, and scanning waits for the belt's own travel
(:func:`ride_to`). The belt need not be cleared first: what lies downstream of the laser never comes back
under it. What lies upstream is the line's: the procedures run while nothing is fed down the line.

``next_scan`` is an async callable returning the next item Scan from acquisition; ``latest_sample`` returns
the encoder's newest EncoderSample (e.g. ``lambda: encoder.latest``); counts are only taken from fresh
samples. Host and controller read the same encoder, so its counts go into PlaceTrack as they are.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import structlog

from appliance.calibration.fit import OFFSET_GAIN_MAX, Calibration, CalibrationError, fit, offset_gain
from appliance.errors import ApplianceError
from appliance.frames import (
    ComponentGrasp,
    Frames,
    FramesError,
    GraspSample,
    ToolPose,
    average_grasp,
    fold_samples,
    grasp_sample,
    place_pose,
    wrap_deg,
)
from appliance.imaging.repair import DEFAULT_SYSTEM_PITCH_MM, repair_scan
from appliance.matching.api import angle_error_deg, match
from appliance.motion.count_sync import CountSyncError
from appliance.scanfile import Scan
from appliance.teaching.component import MIN_COMPONENT_AREA_MM2, learn_component
from appliance.teaching.difference import MIN_RISE_MM
from appliance.teaching.geometry import disc_kernel, fill_holes
from appliance.teaching.registration import CLOSE_RADIUS_MM
from appliance.teaching.template import LearnedComponent
from firmware_io.conveyor.base import ConveyorDrive
from firmware_io.encoder.base import EncoderSample
from firmware_io.errors import DeviceError
from firmware_io.robot.base import Robot
from firmware_io.robot.errors import DroppedError, NoVacuumError
from firmware_io.robot.link import PickFrom
from firmware_io.runtime import clock

log = structlog.get_logger(__name__)

NextScan = Callable[[], Awaitable[Scan]]
LatestSample = Callable[[], EncoderSample | None]  # the encoder's newest sample (CanEncoder.latest)

REVERSE_SPEED_MM_S = 300.0  # belt speed carrying targets back upstream
SCAN_SPEED_MM_S = 200.0  # belt speed scanning them (well under pitch x camera rate)
UPSTREAM_CLEARANCE_MM = 70.0  # the belt stops this far past the furthest target (radius + segment margin)
FORWARD_PAST_MM = 90.0  # forward travel past the last target before the scans are complete
TARGET_RADIUS_MM = 50.0  # largest target/component radius the windows allow for (food up to 100 mm long)
MATCH_RADIUS_MM = 40.0  # a measured blob this close to a target's guessed position is that target
MIN_BLOB_AREA_MM2 = 150.0  # smaller blobs are debris or noise, not a 35 mm disc
MAX_BLOB_AREA_MM2 = 5000.0
STANDSTILL_S = 0.15  # count unchanged this long = the belt stands
STOP_TIMEOUT_S = 5.0  # s for the belt to come to a standstill
TRAVEL_TIMEOUT_FACTOR = 3.0  # a travel may take this times its nominal duration (+ TRAVEL_SLACK_S)
TRAVEL_SLACK_S = 3.0
SCAN_SETTLE_S = 0.5  # s after the forward travel for the last scans to come out of acquisition
FORWARD_SCAN_WAIT_S = 3.0  # no drive: s more for a scan reaching the last part, if none has yet
POLL_S = 0.005  # s between encoder polls while the belt travels
ENCODER_FRESH_S = 0.1  # a sample older than this does not say where the belt is now
ENCODER_WAIT_S = 2.0  # s to wait for a fresh sample before giving up
TURNED_YAW_DEG = 180.0  # tool yaw of the turned half of the calibration targets
MIN_OFFSET_TARGETS = 5  # fewer: no offset fit (an affine fit with the offset has 8 parameters)
MAX_YAW_SEARCH_TARGETS = 14  # up to this many targets every balanced choice is tried (3432 for 14)
COUNT_SYNC_WAIT_S = 3.0  # a place refused for want of a count sync waits this long for the next PONG
COUNT_SYNC_POLL_S = 0.1
MAX_PICK_ATTEMPTS = 3  # per target (NO_VACUUM / DROPPED retried from the dispenser)
LEARN_SPACING_MM = 110.0  # learning samples this far apart along the belt: one item scan each, even for
#                           components 90 mm long lying along it (a chicken strip is 80 mm)
MAX_GRASP_SAMPLES = 20
FOLD_OUTLIER_MM = 8.0  # a practice sample this far from the grasp (> 5 sigma of 1.5 mm) is a mismatch
CLEAR_GAP_MM = 20.0  # bare belt between what lies on the belt and the carry-back of the next procedure
MIN_CLEARANCE_MM = 5.0  # a placed component with another footprint in its scan closer than this is not
#                          measured cleanly (shadows, the closing joins them): not taken as a grasp sample. A
#                          neighbour outside the scan still distorts it (seen: a shot 0.2 mm from a learning
#                          sample that lay just past the laser, stretched 6 mm along the belt by the occlusion
#                          repair, measured 1-2 mm off, matcher's residual 0.08): clear_belt prevents that
FORWARD_ONLY_UPSTREAM_MM = TARGET_RADIUS_MM + UPSTREAM_CLEARANCE_MM  # no drive: place at least this far
#                          upstream of the laser, so a part lies wholly upstream of it with a segment margin
FORWARD_SEPARATION_MM = 2 * TARGET_RADIUS_MM  # no drive: parts this far apart on the belt, at least
RIDE_MIN_SPEED_MM_S = 10.0  # no drive: a belt slower than this on average is not being run by its owner
MERGED_AREA_RATIO = 1.6  # a footprint this many times the learned component's is two parts merged (closer
#                          than the closing bridges, ~4 mm): clearance 0. Natural chicken strips differ by up
#                          to 1.48 times in area, two merged are at least 1.68 times the larger


class ProcedureError(ApplianceError):
    """A calibration-time procedure failed (the belt did not move, a target was not seen, ...)."""


# ---- belt moves -------------------------------------------------------------------------------------------

async def _count(latest: LatestSample) -> int:
    """The current count from a fresh sample (a stale one would misplace everything by the travel since)."""
    t_end = clock.monotonic_s() + ENCODER_WAIT_S
    while True:
        s = latest()
        if s is not None and clock.now_s() - s.t_s <= clock.watchdog_s(ENCODER_FRESH_S):
            return int(s.count)
        if clock.monotonic_s() > t_end:
            age = "none yet" if s is None else f"newest {clock.now_s() - s.t_s:.2f} s old"
            raise ProcedureError(f"no fresh encoder sample within {ENCODER_WAIT_S:g} s ({age}): "
                                 "is the encoder running?")
        await asyncio.sleep(POLL_S)


async def wait_standstill(latest: LatestSample, *, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """The count once it has not changed for STANDSTILL_S (fresh samples only)."""
    deadline = clock.monotonic_s() + timeout_s
    last, since = await _count(latest), clock.monotonic_s()
    while True:
        await asyncio.sleep(POLL_S * 4)
        c = await _count(latest)
        now = clock.monotonic_s()
        if c != last:
            last, since = c, now
        elif now - since >= STANDSTILL_S:
            return c
        if now > deadline:
            raise ProcedureError(f"the belt did not stop within {timeout_s:g} s (count still changing)")


async def ride_to(latest_sample: LatestSample, target_count: int, ticks_per_mm: float, what: str) -> int:
    """Wait until a belt this station does not drive has carried the encoder past target_count (forward);
    returns the count then. ProcedureError when it would have to go backwards, or does not get there at
    RIDE_MIN_SPEED_MM_S (+ TRAVEL_SLACK_S)."""
    start = await _count(latest_sample)
    if target_count < start:
        raise ProcedureError(f"{what}: needs the belt {(start - target_count) / ticks_per_mm:.0f} mm "
                             "backwards, and this station has no conveyor drive to reverse it")
    dist_mm = (target_count - start) / ticks_per_mm
    timeout_s = dist_mm / RIDE_MIN_SPEED_MM_S + TRAVEL_SLACK_S
    t_end = clock.monotonic_s() + timeout_s
    while (c := await _count(latest_sample)) < target_count:
        if clock.monotonic_s() > t_end:
            raise ProcedureError(f"{what}: the belt did not carry {dist_mm:.0f} mm within {timeout_s:.1f} s "
                                 f"(count {c}, wanted {target_count}); this station has no drive of its own "
                                 "and the belt runs only while the station driving it runs it")
        await asyncio.sleep(POLL_S)
    return c


def check_forward_only(u_mm: Sequence[float], what: str) -> None:
    """No drive: every point to place (u, mm downstream of the laser; negative upstream) must lie at least
    FORWARD_ONLY_UPSTREAM_MM upstream of the laser, for the belt's forward travel to carry it under the
    laser (ProcedureError naming the first that does not)."""
    for k, u in enumerate(u_mm, 1):
        if not u <= -FORWARD_ONLY_UPSTREAM_MM:
            where = f"{u:.0f} mm downstream of" if u >= 0 else f"only {-u:.0f} mm upstream of"
            raise ProcedureError(
                f"{what} on a belt this station does not drive: what the robot places must pass under the "
                f"laser on the belt's forward travel, so it must go at least {FORWARD_ONLY_UPSTREAM_MM:g} mm "
                f"upstream of it, and point {k} lies {where} it (carrying it back needs the belt reversed, "
                "which only a station with a conveyor drive can do)")


def tracked_tool_xy(x_mm: float, y_mm: float, count: int, count_release: int,
                    belt_args: tuple[float, float]) -> tuple[float, float]:
    """Where the tool of a PlaceTrack commanded at (x_mm, y_mm) at `count` was when it released at
    count_release: the controller follows the belt along its BELT direction by its ticks per mm
    (belt_args, as Frames.set_belt_args gives them)."""
    dir_deg, tpm = belt_args
    d_mm = (count_release - count) / tpm
    a = math.radians(dir_deg)
    return x_mm + d_mm * math.cos(a), y_mm + d_mm * math.sin(a)


async def count_clear_of(placed_belt_mm: Sequence[tuple[float, float]], x_mm: float, y_mm: float,
                         frames: Frames, latest_sample: LatestSample, what: str) -> int:
    """No drive: a fresh count at which robot point (x_mm, y_mm) lies on belt that is at least
    FORWARD_SEPARATION_MM from every part placed so far (belt points). Points fixed in the robot frame land
    wherever the belt has got to, so two can land on one another; the belt's own travel moves the point
    on past them (bounded: ProcedureError if it does not within the travel of two separations)."""
    start = await _count(latest_sample)
    limit = start + math.ceil(2 * (FORWARD_SEPARATION_MM + TARGET_RADIUS_MM) * frames.ticks_per_mm)
    t_end = clock.monotonic_s() + 2 * FORWARD_SEPARATION_MM / RIDE_MIN_SPEED_MM_S + TRAVEL_SLACK_S
    while True:
        c = await _count(latest_sample)
        x_b, y_s = frames.robot_to_belt(x_mm, y_mm, c)
        if all(math.hypot(x_b - px, y_s - py) >= FORWARD_SEPARATION_MM for px, py in placed_belt_mm):
            return c
        if c > limit or clock.monotonic_s() > t_end:
            raise ProcedureError(f"{what}: no belt free for it within {FORWARD_SEPARATION_MM:g} mm of the "
                                 "parts placed before it (does the belt move?)")
        await asyncio.sleep(POLL_S)


def check_released_upstream(x_belt_mm: float, count_release: int, ticks_per_mm: float, what: str) -> None:
    """No drive: the part released at belt point x_belt_mm must still lie wholly upstream of the laser."""
    ahead_mm = x_belt_mm - count_release / ticks_per_mm
    if ahead_mm < TARGET_RADIUS_MM:
        raise ProcedureError(f"{what}: released only {ahead_mm:.0f} mm upstream of the laser (under "
                             f"{TARGET_RADIUS_MM:g} mm): the belt carried it to the laser while it was "
                             "placed; place further upstream or run the line slower")


async def travel_to(conveyor: ConveyorDrive | None, latest_sample: LatestSample, target_count: int,
                    speed_mm_s: float,
                    ticks_per_mm: float, what: str) -> int:
    """Run the belt (forward if target_count is ahead, else backwards) until the encoder passes
    target_count, then stop; returns the count at standstill. No drive (None): ride_to."""
    if conveyor is None:
        return await ride_to(latest_sample, target_count, ticks_per_mm, what)
    start = await _count(latest_sample)
    forward = target_count > start
    dist_mm = abs(target_count - start) / ticks_per_mm
    timeout_s = TRAVEL_TIMEOUT_FACTOR * dist_mm / speed_mm_s + TRAVEL_SLACK_S
    await conveyor.set_speed(speed_mm_s if forward else -speed_mm_s)
    t_end = clock.monotonic_s() + timeout_s
    try:
        while True:
            c = await _count(latest_sample)
            if (c >= target_count) if forward else (c <= target_count):
                break
            if clock.monotonic_s() > t_end:
                raise ProcedureError(f"{what}: the belt did not travel {dist_mm:.0f} mm within "
                                     f"{timeout_s:.1f} s "
                                     f"(count {c}, wanted {target_count})")
            await asyncio.sleep(POLL_S)
    finally:
        await conveyor.stop()
    return await wait_standstill(latest_sample)


def clear_travel_mm(u_max_mm: float) -> float:
    """Belt travel after which an item that lay downstream of the laser is clear of components placed up to
    u_max_mm past the laser: their radius and its, bare belt between, and the carry-back's upstream
    clearance (the carry-back must leave the old item downstream of the laser, or it is rescanned)."""
    return max(0.0, u_max_mm) + 2 * TARGET_RADIUS_MM + UPSTREAM_CLEARANCE_MM + CLEAR_GAP_MM


async def clear_belt(conveyor: ConveyorDrive | None, latest_sample: LatestSample, ticks_per_mm: float, *,
                     u_max_mm: float, what: str, speed_mm_s: float = SCAN_SPEED_MM_S) -> int:
    """Run the belt forward until whatever is downstream of the laser now (what an earlier procedure left:
    targets, learning samples, practice shots) is clear of components placed at most u_max_mm past the
    laser and of their carry-back (see module doc); returns the count at standstill (no drive: when the
    belt's own travel got there)."""
    start = await _count(latest_sample)
    target = start + math.ceil(clear_travel_mm(u_max_mm) * ticks_per_mm)
    log.info("calibration.clearing_belt", what=what, travel_mm=round(clear_travel_mm(u_max_mm), 1))
    return await travel_to(conveyor, latest_sample, target, speed_mm_s, ticks_per_mm,
                           f"{what}: clearing the belt")


# ---- measuring ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Blob:
    x_belt_mm: float  # footprint centroid, belt coordinate
    y_s_mm: float
    area_mm2: float


def measure_blobs(scan: Scan, *, pitch_mm: float = DEFAULT_SYSTEM_PITCH_MM,
                  threshold_mm: float = MIN_RISE_MM) -> list[Blob]:
    """Footprints (connected, above threshold_mm) of a scan with their centroids in belt coordinates."""
    system = repair_scan(scan, system_pitch_mm=pitch_mm).range_mm
    above = (np.isfinite(system) & (system > threshold_mm)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(above, connectivity=8)
    x0 = float(scan.meta["belt_x0_mm"])
    out = []
    for k in range(1, n):
        area = float(stats[k, cv2.CC_STAT_AREA]) * pitch_mm**2
        if not MIN_BLOB_AREA_MM2 <= area <= MAX_BLOB_AREA_MM2:
            continue
        ii, jj = np.nonzero(labels == k)
        out.append(Blob(x0 + float(ii.mean()) * pitch_mm, float(jj.mean()) * pitch_mm, area))
    return out


async def _collect_scans(next_scan: NextScan, sink: list[Scan]) -> None:
    while True:
        sink.append(await next_scan())


def _overlapping(scans: Sequence[Scan], x_lo: float, x_hi: float) -> list[Scan]:
    keep = []
    for s in scans:
        x0 = float(s.meta.get("belt_x0_mm", math.nan))
        x1 = x0 + s.shape[0] * s.x_pitch_mm
        if x1 >= x_lo - TARGET_RADIUS_MM and x0 <= x_hi + TARGET_RADIUS_MM:
            keep.append(s)
    log.info("calibration.scanned", scans=len(scans), kept=len(keep), x_lo_mm=round(x_lo, 1),
             x_hi_mm=round(x_hi, 1))
    return keep


class ForwardScans:
    """No drive: the item scans from the first place on (the belt carries each part under the laser while
    the next is placed). ``start()`` before placing, ``await finish(span)`` after."""

    def __init__(self, next_scan: NextScan, latest_sample: LatestSample, ticks_per_mm: float) -> None:
        self.next_scan, self.latest_sample, self.ticks_per_mm = next_scan, latest_sample, ticks_per_mm
        self.scans: list[Scan] = []
        self._task: asyncio.Task[None] | None = None

    def start(self) -> ForwardScans:
        self._task = asyncio.create_task(_collect_scans(self.next_scan, self.scans), name="calibration.scans")
        return self

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def _reached(self, x_mm: float) -> bool:
        return any(float(s.meta.get("belt_x0_mm", math.nan)) + s.shape[0] * s.x_pitch_mm >= x_mm
                   for s in self.scans)

    async def finish(self, x_belt_range_mm: tuple[float, float], what: str) -> list[Scan]:
        """Wait for the belt to carry the span past the laser; the item scans overlapping it."""
        x_lo, x_hi = x_belt_range_mm
        try:
            await ride_to(self.latest_sample, math.ceil((x_hi + FORWARD_PAST_MM) * self.ticks_per_mm),
                          self.ticks_per_mm, f"{what}: scanning")
            await asyncio.sleep(SCAN_SETTLE_S)
            # A loaded host's acquisition may still hold the scan of the last part: wait for it, bounded.
            t_end = clock.monotonic_s() + clock.watchdog_s(FORWARD_SCAN_WAIT_S)
            while not self._reached(x_hi - TARGET_RADIUS_MM) and clock.monotonic_s() < t_end:
                await asyncio.sleep(POLL_S * 10)
        finally:
            await self.close()
        return _overlapping(self.scans, x_lo, x_hi)


async def carry_back_and_scan(conveyor: ConveyorDrive, next_scan: NextScan, latest_sample: LatestSample, *,
                              x_belt_range_mm: tuple[float, float], ticks_per_mm: float,
                              rearm_scanner: Callable[[], Awaitable[None]] | None = None,
                              reverse_speed_mm_s: float = REVERSE_SPEED_MM_S,
                              scan_speed_mm_s: float = SCAN_SPEED_MM_S) -> list[Scan]:
    """Carry the belt span x_belt_range_mm (belt coordinates, already downstream of the laser) back
    upstream, then scan it on forward travel; returns the item scans overlapping the span."""
    x_lo, x_hi = x_belt_range_mm
    back_to = math.floor((x_lo - UPSTREAM_CLEARANCE_MM) * ticks_per_mm)
    await travel_to(conveyor, latest_sample, back_to, reverse_speed_mm_s, ticks_per_mm, "carrying back")
    if rearm_scanner is not None:
        await rearm_scanner()
    scans: list[Scan] = []
    collector = asyncio.create_task(_collect_scans(next_scan, scans), name="calibration.scans")
    try:
        await travel_to(conveyor, latest_sample, math.ceil((x_hi + FORWARD_PAST_MM) * ticks_per_mm),
                        scan_speed_mm_s, ticks_per_mm, "scanning")
        await asyncio.sleep(SCAN_SETTLE_S)
    finally:
        collector.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await collector
    return _overlapping(scans, x_lo, x_hi)


async def scan_released(forward: ForwardScans | None, conveyor: ConveyorDrive | None, next_scan: NextScan,
                        latest_sample: LatestSample, window: tuple[float, float], what: str, *,
                        ticks_per_mm: float, rearm_scanner: Callable[[], Awaitable[None]] | None,
                        reverse_speed_mm_s: float, scan_speed_mm_s: float) -> list[Scan]:
    """The item scans over the belt span `window` of what a procedure just released: read as the belt carries
    it on (`forward`: a belt another station drives), else carried back under the laser by `conveyor`."""
    if forward is not None:
        return await forward.finish(window, what)
    assert conveyor is not None
    return await carry_back_and_scan(conveyor, next_scan, latest_sample, x_belt_range_mm=window,
                                     ticks_per_mm=ticks_per_mm, rearm_scanner=rearm_scanner,
                                     reverse_speed_mm_s=reverse_speed_mm_s, scan_speed_mm_s=scan_speed_mm_s)


async def _belt_for_releases(robot: Robot, conveyor: ConveyorDrive | None, frames: Frames,
                             latest_sample: LatestSample, next_scan: NextScan, u_release_mm: list[float],
                             what: str, *, clear_belt_first: bool,
                             scan_speed_mm_s: float) -> tuple[Any, ForwardScans | None]:
    """Ready the belt for a procedure that releases parts at conveyor positions `u_release_mm`: with the
    cell's own drive, cleared (when asked) and stopped; without one (a belt another station drives), the
    releases checked to lie upstream of the laser, the robot told the belt, and the forward scans started.
    Returns the belt arguments the robot tracks with and the forward scans (None with a drive)."""
    belt_args = frames.set_belt_args()
    if conveyor is None:
        check_forward_only(u_release_mm, what)
        await robot.set_belt(*belt_args)
        return belt_args, ForwardScans(next_scan, latest_sample, frames.ticks_per_mm).start()
    if clear_belt_first:
        await clear_belt(conveyor, latest_sample, frames.ticks_per_mm, u_max_mm=max(u_release_mm), what=what,
                         speed_mm_s=scan_speed_mm_s)
    await conveyor.stop()
    await wait_standstill(latest_sample)
    return belt_args, None


async def _pick(robot: Robot, what: str, dispenser: int = 0) -> None:
    for attempt in range(1, MAX_PICK_ATTEMPTS + 1):
        try:
            if dispenser == 0:
                await robot.pick()
            else:
                await robot.submit(PickFrom(dispenser)).result()
            return
        except NoVacuumError:
            log.warning("calibration.pick_no_vacuum", what=what, attempt=attempt)
    raise ProcedureError(f"{what}: no vacuum after {MAX_PICK_ATTEMPTS} picks: is the dispenser loaded?")


async def _pick_and_place(robot: Robot, x_mm: float, y_mm: float, theta_deg: float, count: int,
                          what: str, dispenser: int = 0,
                          recount: Callable[[], Awaitable[int]] | None = None) -> int:
    """_place_counts' count at release (the belt stopped: the count it was commanded at is the same)."""
    return (await _place_counts(robot, x_mm, y_mm, theta_deg, count, what, dispenser, recount))[1]


async def _place_counts(robot: Robot, x_mm: float, y_mm: float, theta_deg: float, count: int,
                        what: str, dispenser: int = 0,
                        recount: Callable[[], Awaitable[int]] | None = None) -> tuple[int, int]:
    """Pick from dispenser ``dispenser`` and place at (x, y, theta) robot frame at `count`; the count the
    place was commanded at and the count at release. A drop in transit is retried with a new component. A
    place refused because the controller's count is not synchronised with the host's (a new encoder
    driver, a controller restart: the next PONG synchronises it) is retried, the part still held, with a
    fresh count from ``recount``, for up to COUNT_SYNC_WAIT_S."""
    for attempt in range(1, MAX_PICK_ATTEMPTS + 1):
        await _pick(robot, what, dispenser)
        t_give_up = clock.monotonic_s() + clock.watchdog_s(COUNT_SYNC_WAIT_S)
        while True:
            try:
                res = await robot.place(x_mm, y_mm, theta_deg, count)
                return count, int(res.count)
            except CountSyncError as exc:
                if recount is None or clock.monotonic_s() >= t_give_up:
                    raise ProcedureError(f"{what}: placing at ({x_mm:.1f}, {y_mm:.1f}) mm failed: {exc}") \
                        from exc
                log.warning("calibration.place_waits_for_count_sync", what=what, reason=str(exc))
                await asyncio.sleep(COUNT_SYNC_POLL_S)
                count = await recount()
            except DroppedError:
                log.warning("calibration.dropped", what=what, attempt=attempt)
                break
            except DeviceError as exc:
                raise ProcedureError(f"{what}: placing at ({x_mm:.1f}, {y_mm:.1f}) mm failed: {exc}") from exc
    raise ProcedureError(f"{what}: dropped {MAX_PICK_ATTEMPTS} times in transit")


# ---- calibration ----------------------------------------------------------------------------------------

def match_targets(predicted: np.ndarray, blobs: Sequence[Blob],
                  radius_mm: float = MATCH_RADIUS_MM) -> list[int]:
    """Index into blobs for each predicted (X, y_s), nearest first; each blob used once."""
    if not blobs:
        raise ProcedureError("no target was seen in the scans (if the acquisition does not rescan belt that "
                             "already passed the laser, pass rearm_scanner)")
    meas = np.array([[b.x_belt_mm, b.y_s_mm] for b in blobs])
    d = np.linalg.norm(predicted[:, None, :] - meas[None, :, :], axis=2)
    chosen: list[int] = [-1] * len(predicted)
    used: set[int] = set()
    for flat in np.argsort(d, axis=None):
        i, j = np.unravel_index(int(flat), d.shape)
        if chosen[i] >= 0 or j in used or d[i, j] > radius_mm:
            continue
        chosen[i] = int(j)
        used.add(int(j))
    missing = [i + 1 for i, j in enumerate(chosen) if j < 0]
    if missing:
        raise ProcedureError(f"target(s) {missing} not seen within {radius_mm:g} mm of where the nominal "
                             f"mount puts them ({len(blobs)} blobs measured)")
    return chosen


def target_tool_yaws(targets_robot_xy: Sequence[tuple[float, float]]) -> list[float]:
    """Tool yaws for calibration targets at these robot points: half of them (the larger half at 0)
    TURNED_YAW_DEG, the rest 0, chosen so the fit determines the target's offset on the tool best (the
    turned ones spread over the pattern, not along one side). Fewer than MIN_OFFSET_TARGETS targets: all at
    0 (the offset is not fitted; with the 8 parameters of an affine fit and its offset nothing would be left
    to judge the fit by). Raises CalibrationError if no choice determines it."""
    xy = np.asarray(targets_robot_xy, dtype=float)
    n = len(xy)
    if xy.ndim != 2 or xy.shape[1] != 2 or n < 3:
        raise CalibrationError(f"calibration: target_tool_yaws needs at least 3 (x, y) points, got shape "
                               f"{xy.shape}")
    if n < MIN_OFFSET_TARGETS:
        log.warning("calibration.offset_not_fitted", targets=n, need=MIN_OFFSET_TARGETS,
                    reason="too few targets: every target at tool yaw 0, the frames keep the target's offset")
        return [0.0] * n
    if n <= MAX_YAW_SEARCH_TARGETS:
        choices: Any = itertools.combinations(range(1, n), n // 2)  # target 1 stays at 0: halves the search
    else:
        choices = [tuple(k for k in range(n) if k % 4 in (1, 2))]  # 0, 180, 180, 0, ...: off any gradient
    best: tuple[float, list[float]] | None = None
    for turned in choices:
        yaws = [TURNED_YAW_DEG if k in turned else 0.0 for k in range(n)]
        g = offset_gain(xy, yaws)
        if best is None or g < best[0] - 1e-9:
            best = (g, yaws)
    if best is None or not best[0] <= OFFSET_GAIN_MAX:
        raise CalibrationError(f"calibration: no choice of tool yaws for the {n} targets determines the "
                               "target's offset on the tool; spread the targets wider")
    return best[1]


async def calibrate(robot: Robot, conveyor: ConveyorDrive | None, next_scan: NextScan, *,
                    targets_robot_xy: Sequence[tuple[float, float]], latest_sample: LatestSample,
                    ticks_per_mm: float,
                    guess: Frames, rearm_scanner: Callable[[], Awaitable[None]] | None = None,
                    max_residual_mm: float | None = None, model: str | None = None,
                    reverse_speed_mm_s: float = REVERSE_SPEED_MM_S,
                    scan_speed_mm_s: float = SCAN_SPEED_MM_S, clear_belt_first: bool = True) -> Calibration:
    """Lay targets at targets_robot_xy (robot frame), scan them, fit (see module doc). Raises
    CalibrationError for a degenerate target set or a fit over max_residual_mm, ProcedureError when the
    cell does not do what it should. clear_belt_first: run the belt clear of what lies downstream first.
    conveyor None: a belt this station does not drive (module doc)."""
    points = np.asarray(targets_robot_xy, dtype=float)
    if points.ndim != 2 or points.shape[1] not in (2, 3) or len(points) < 3:
        raise CalibrationError(f"calibration: targets_robot_xy must be at least 3 (x, y) or (x, y, tool yaw "
                               f"deg) points, got shape {points.shape}")
    targets = points[:, :2]
    yaws = points[:, 2] if points.shape[1] == 3 else np.zeros(len(points))
    u_targets = np.atleast_1d(guess.robot_to_conveyor(targets[:, 0], targets[:, 1])[0])
    belt_args = guess.set_belt_args()
    if conveyor is None:
        check_forward_only([float(u) for u in u_targets], "calibration")
        await robot.set_belt(*belt_args)  # the tool's point at release then follows from the counts
    if clear_belt_first and conveyor is not None:  # no drive: what lies downstream never comes back
        await clear_belt(conveyor, latest_sample, ticks_per_mm, u_max_mm=float(np.max(u_targets)),
                         what="calibration", speed_mm_s=scan_speed_mm_s)
    if conveyor is not None:
        await conveyor.stop()
        count0 = await wait_standstill(latest_sample)
    else:
        count0 = await _count(latest_sample)
    forward = None if conveyor is not None else ForwardScans(next_scan, latest_sample, ticks_per_mm).start()
    try:
        counts: list[int] = []
        released: list[tuple[float, float]] = []  # the tool at release (robot frame)
        for k, ((x, y), yaw) in enumerate(zip(targets, yaws, strict=True), 1):
            what = f"calibration target {k}"
            if forward is None:
                count = await _count(latest_sample)
            else:
                laid = [tuple(guess.robot_to_belt(*xy, c)) for xy, c in zip(released, counts, strict=True)]
                count = await count_clear_of(laid, float(x), float(y), guess, latest_sample, what)
            c_cmd, c_rel = await _place_counts(robot, float(x), float(y), float(yaw), count, what,
                                               recount=lambda: _count(latest_sample))
            counts.append(c_rel)
            xy = (float(x), float(y))
            if forward is not None:
                xy = tracked_tool_xy(*xy, c_cmd, c_rel, belt_args)
                check_released_upstream(float(guess.robot_to_belt(*xy, c_rel)[0]), c_rel, ticks_per_mm, what)
            released.append(xy)
        targets = np.array(released)
        predicted = np.array([guess.robot_to_belt(x, y, c)
                              for (x, y), c in zip(targets, counts, strict=True)])
        window = (float(predicted[:, 0].min()) - TARGET_RADIUS_MM,
                  float(predicted[:, 0].max()) + TARGET_RADIUS_MM)
        scans = await scan_released(forward, conveyor, next_scan, latest_sample, window, "calibration",
                                    ticks_per_mm=ticks_per_mm, rearm_scanner=rearm_scanner,
                                    reverse_speed_mm_s=reverse_speed_mm_s, scan_speed_mm_s=scan_speed_mm_s)
    finally:
        if forward is not None:
            await forward.close()
    blobs = [b for s in scans for b in measure_blobs(s)]
    chosen = match_targets(predicted, blobs)
    meas = np.array([[blobs[j].x_belt_mm, blobs[j].y_s_mm] for j in chosen])
    uv = np.column_stack([np.asarray(counts, float) / ticks_per_mm - meas[:, 0], meas[:, 1]])
    cal = fit(uv, targets, ticks_per_mm=ticks_per_mm, model=model,
              tool_yaw_deg=yaws if points.shape[1] == 3 else None,
              source={"procedure": "targets" if conveyor is not None else "targets_forward_only",
                      "count_start": count0, "counts": counts,
                      "blobs_mm2": [round(blobs[j].area_mm2, 1) for j in chosen], "scans": len(scans)})
    try:
        cal.frames.check_plausible()
    except FramesError as exc:
        raise CalibrationError(f"calibration: {exc}") from exc
    log.info("calibration.fitted", **cal.summary())
    if max_residual_mm is not None:
        cal.check(max_residual_mm)
    return cal


# ---- component learning and target practice ------------------------------------------------------------

async def learn_component_grasp(robot: Robot, conveyor: ConveyorDrive | None, next_scan: NextScan,
                                frames: Frames, *,
                                tool_xy_robot: tuple[float, float], tool_theta_deg: float,
                                latest_sample: LatestSample,
                                rearm_scanner: Callable[[], Awaitable[None]] | None = None,
                                symmetry: int | None = None, pitch_mm: float = DEFAULT_SYSTEM_PITCH_MM,
                                samples: int = 1, spacing_mm: float = LEARN_SPACING_MM,
                                reverse_speed_mm_s: float = REVERSE_SPEED_MM_S,
                                scan_speed_mm_s: float = SCAN_SPEED_MM_S, clear_belt_first: bool = True,
                                dispenser: int = 0, kind: str = "component",
                                ) -> tuple[Scan, LearnedComponent, ComponentGrasp]:
    """Component learning with the robot: place `samples` components from dispenser ``dispenser`` (the PICK
    index of the station holding ``kind``, named in messages) at known tool poses (belt stopped; see module
    doc), scan them, learn the component from the first and the grasp from all. Returns (component scan,
    component, grasp). clear_belt_first: run the belt clear of what lies downstream first. conveyor None: a
    belt this station does not drive (module doc)."""
    if not 1 <= samples <= MAX_GRASP_SAMPLES:
        raise ProcedureError(f"component learning: samples must be 1..{MAX_GRASP_SAMPLES}, got {samples}")
    if samples > 1 and not spacing_mm >= 2 * TARGET_RADIUS_MM:
        raise ProcedureError(f"component learning: spacing_mm must be at least {2 * TARGET_RADIUS_MM:g} "
                             f"(two component radii), got {spacing_mm}")
    u0, v0 = frames.robot_to_conveyor(*tool_xy_robot)
    u_releases = [float(u0) - k * spacing_mm for k in range(samples)]
    belt_args, forward = await _belt_for_releases(
        robot, conveyor, frames, latest_sample, next_scan, u_releases, "component learning",
        clear_belt_first=clear_belt_first, scan_speed_mm_s=scan_speed_mm_s)
    try:
        releases: list[tuple[ToolPose, float, float]] = []  # tool at release, belt point under the tool
        for k in range(samples):
            x, y = tool_xy_robot if k == 0 else frames.conveyor_to_robot(u0 - k * spacing_mm, v0)
            what = f"component learning{'' if kind == 'component' else f' ({kind})'}" + (
                f" (sample {k + 1} of {samples})" if samples > 1 else "")
            if forward is None:
                count = await _count(latest_sample)
            else:
                count = await count_clear_of([(r[1], r[2]) for r in releases], float(x), float(y), frames,
                                             latest_sample, what)
            c_cmd, count = await _place_counts(robot, float(x), float(y), tool_theta_deg, count, what,
                                               dispenser, recount=lambda: _count(latest_sample))
            if forward is not None:
                x, y = tracked_tool_xy(float(x), float(y), c_cmd, count, belt_args)
            x_belt, y_s = frames.robot_to_belt(x, y, count)
            if forward is not None:
                check_released_upstream(float(x_belt), count, frames.ticks_per_mm, what)
            releases.append((ToolPose(float(x), float(y), tool_theta_deg, count), float(x_belt), float(y_s)))
        xs = [r[1] for r in releases]
        window = (min(xs) - TARGET_RADIUS_MM, max(xs) + TARGET_RADIUS_MM)
        scans = await scan_released(forward, conveyor, next_scan, latest_sample, window, "component learning",
                                    ticks_per_mm=frames.ticks_per_mm, rearm_scanner=rearm_scanner,
                                    reverse_speed_mm_s=reverse_speed_mm_s, scan_speed_mm_s=scan_speed_mm_s)
    finally:
        if forward is not None:
            await forward.close()
    tool0, x_belt0, y_s0 = releases[0]
    scan = _nearest_scan(scans, x_belt0, "component learning")
    comp = learn_component(repair_scan(scan, system_pitch_mm=pitch_mm).range_mm, pitch_mm, symmetry=symmetry,
                           what="component learning scan")
    x0 = float(scan.meta["belt_x0_mm"])
    miss_mm = math.hypot(x0 + comp.ref_xy_mm[0] - x_belt0, comp.ref_xy_mm[1] - y_s0)
    if miss_mm > MATCH_RADIUS_MM:
        raise ProcedureError(f"component learning: the component scanned is {miss_mm:.0f} mm from where the "
                             f"tool released it (more than {MATCH_RADIUS_MM:g} mm): not the one placed")
    ref0 = frames.scan_to_robot(comp.ref_xy_mm[0], comp.ref_xy_mm[1], x0, tool0.count)
    taken = [grasp_sample(frames, tool0, ref0)]
    model = comp.model() if samples > 1 else None
    for k, (tool, x_belt, y_s) in enumerate(releases[1:], 2):
        what = f"component learning sample {k}"
        ref_r, turn, clearance_mm = _find_placed(scans, model, pitch_mm, frames, x_belt, y_s, tool.count, 0.0,
                                                 what)
        if clearance_mm < MIN_CLEARANCE_MM:
            log.warning("component.sample_crowded", sample=k, clearance_mm=round(clearance_mm, 1),
                        reason=f"another footprint within {MIN_CLEARANCE_MM:g} mm: left out of the grasp")
            continue
        taken.append(grasp_sample(frames, tool, ref_r, turn))
    grasp = average_grasp(taken, symmetry=comp.symmetry)
    log.info("component.grasp_learned", ref_tool_mm=[round(v, 3) for v in grasp.ref_tool_mm],
             tool_yaw_deg=round(grasp.tool_yaw_deg, 3), **grasp.spread_summary(),
             sample_ref_tool_mm=[[round(v, 2) for v in t.ref_tool_mm] for t in taken],
             sample_yaw_deg=[round(t.tool_yaw_deg, 2) for t in taken])
    return scan, comp, grasp


def _find_placed(scans: Sequence[Scan], model: Any, pitch_mm: float, frames: Frames, x_belt_mm: float,
                 y_s_mm: float, count: int, theta0_deg: float,
                 what: str) -> tuple[tuple[float, float], float, float]:
    """A placed component found with the matcher near belt point (x_belt_mm, y_s_mm): its reference point
    in the robot frame at `count`, its turn (scan frame) relative to the component scan and the bare belt
    between its footprint and the nearest other one in the scan (mm, inf if none)."""
    scan = _nearest_scan(scans, x_belt_mm, what)
    system = repair_scan(scan, system_pitch_mm=pitch_mm).range_mm
    x0 = float(scan.meta["belt_x0_mm"])
    hole, clearance_mm = _footprint_near(system, pitch_mm, x_belt_mm - x0, y_s_mm, what, _area_mm2(model))
    try:
        found = match(model, hole, theta0_deg=theta0_deg, hole_pitch_mm=pitch_mm)
    except ApplianceError as exc:
        raise ProcedureError(f"{what}: the component was not found: {exc}") from exc
    mx, my = frames.belt_to_robot(x0 + found.x_mm, found.y_mm, count)
    turn = 0.0 if model.symmetry == 0 else _near_turn(found.theta_deg, theta0_deg, model.symmetry)
    return (float(mx), float(my)), turn, clearance_mm


def _area_mm2(model: Any) -> float:
    """A component model's footprint area."""
    return float(np.count_nonzero(model.mask)) * float(model.pitch_mm) ** 2


def _near_turn(theta_deg: float, near_deg: float, symmetry: int) -> float:
    """theta_deg's representative (modulo the symmetry period) nearest near_deg."""
    period = 360.0 / symmetry
    return near_deg + ((theta_deg - near_deg + 0.5 * period) % period - 0.5 * period)


def _nearest_scan(scans: Sequence[Scan], x_belt_mm: float, what: str) -> Scan:
    if not scans:
        raise ProcedureError(f"{what}: the component was not seen by the scanner")

    def miss(s: Scan) -> float:
        x0 = float(s.meta["belt_x0_mm"])
        return abs(x0 + 0.5 * s.shape[0] * s.x_pitch_mm - x_belt_mm)

    return min(scans, key=miss)


@dataclass(frozen=True)
class PracticeShot:
    commanded_xy_robot: tuple[float, float]  # where the reference point was to go (robot frame, at `count`)
    commanded_theta_deg: float  # turn relative to the component scan (scan frame)
    measured_xy_robot: tuple[float, float]  # where the chain says it went, mapped back at `count`
    measured_theta_deg: float
    count: int
    error_mm: float
    error_deg: float  # NaN for a circular component
    residual_frac: float  # matcher's mismatch of the found component
    tool: ToolPose | None = None  # the PlaceTrack pose that released it (for refine_grasp)
    clearance_mm: float = math.inf  # bare belt to the nearest other footprint in its scan


@dataclass(frozen=True)
class TargetPracticeReport:
    shots: tuple[PracticeShot, ...]
    symmetry: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def max_error_mm(self) -> float:
        return max(s.error_mm for s in self.shots)

    @property
    def mean_error_mm(self) -> float:
        return float(np.mean([s.error_mm for s in self.shots]))

    @property
    def max_error_deg(self) -> float:
        errs = [s.error_deg for s in self.shots if math.isfinite(s.error_deg)]
        return max(errs) if errs else math.nan

    def acceptable(self, limit_mm: float, limit_deg: float | None = None, *, statistic: str = "max") -> bool:
        """Whether the chain is good enough to assemble. statistic "max": every shot within limit_mm;
        "mean": the mean within limit_mm (the systematic error, when the dispenser's presentation scatter
        dominates single shots). limit_deg, if given, bounds the worst angle error (non-circular parts)."""
        if statistic not in ("max", "mean"):
            raise ValueError(f"target practice: statistic must be 'max' or 'mean', got {statistic!r}")
        if not self.shots:
            return False
        if (self.max_error_mm if statistic == "max" else self.mean_error_mm) > limit_mm:
            return False
        return limit_deg is None or not math.isfinite(self.max_error_deg) or self.max_error_deg <= limit_deg

    def summary(self) -> dict[str, Any]:
        return {"shots": len(self.shots), "mean_error_mm": round(self.mean_error_mm, 3),
                "max_error_mm": round(self.max_error_mm, 3),
                "max_error_deg": None if math.isnan(self.max_error_deg) else round(self.max_error_deg, 2),
                "errors_mm": [round(s.error_mm, 3) for s in self.shots], "symmetry": self.symmetry}


async def target_practice(robot: Robot, conveyor: ConveyorDrive | None, next_scan: NextScan,
                          calibration: Calibration, component_model: LearnedComponent,
                          grasp: ComponentGrasp, *, latest_sample: LatestSample,
                          shots: Sequence[tuple[float, float, float]],
                          rearm_scanner: Callable[[], Awaitable[None]] | None = None,
                          pitch_mm: float | None = None, reverse_speed_mm_s: float = REVERSE_SPEED_MM_S,
                          scan_speed_mm_s: float = SCAN_SPEED_MM_S,
                          clear_belt_first: bool = True) -> TargetPracticeReport:
    """Place a component per shot (reference point to robot (x, y) with the belt stopped, turned theta_deg
    relative to the component scan), scan, find and map back; report the errors (see module doc).
    clear_belt_first: run the belt clear of what lies downstream (the learning samples) first. conveyor None:
    a belt this station does not drive (module doc); each shot's commanded point is then the belt point
    it was commanded at, mapped into the robot frame at release as its measurement is."""
    if not shots:
        raise ProcedureError("target practice needs at least one shot")
    frames = calibration.frames
    pitch = pitch_mm or component_model.pitch_mm
    model = component_model.model()
    u_shots = [float(frames.robot_to_conveyor(x_r, y_r)[0]) for x_r, y_r, _ in shots]
    belt_args, forward = await _belt_for_releases(
        robot, conveyor, frames, latest_sample, next_scan, u_shots, "target practice",
        clear_belt_first=clear_belt_first, scan_speed_mm_s=scan_speed_mm_s)
    try:
        placed: list[tuple[float, float, float, int, float, ToolPose]] = []  # x_r, y_r, theta, count, X, tool
        for k, (x_r, y_r, theta) in enumerate(shots, 1):
            what = f"target practice shot {k}"
            if forward is None:
                count = await _count(latest_sample)
            else:
                laid = [(p[4], float(frames.robot_to_belt(p[0], p[1], p[3])[1])) for p in placed]
                count = await count_clear_of(laid, x_r, y_r, frames, latest_sample, what)
            x_belt, y_s = frames.robot_to_belt(x_r, y_r, count)
            tool = place_pose(frames, grasp, (x_belt, y_s), 0.0, theta, count)
            c_cmd, count = await _place_counts(robot, tool.x_mm, tool.y_mm, tool.theta_deg, count, what,
                                               recount=lambda: _count(latest_sample))
            if forward is not None:
                # The belt point the reference was commanded to (at c_cmd), and where it and the tool were in
                # the robot frame at release: what the measurement, mapped at release, is compared with.
                x_belt, y_s = frames.robot_to_belt(x_r, y_r, c_cmd)
                check_released_upstream(float(x_belt), count, frames.ticks_per_mm, what)
                x_r, y_r = (float(v) for v in frames.belt_to_robot(x_belt, y_s, count))
                tool = ToolPose(*tracked_tool_xy(tool.x_mm, tool.y_mm, c_cmd, count, belt_args),
                                tool.theta_deg, count)
            placed.append((x_r, y_r, theta, count, x_belt, tool))
        xs = [p[4] for p in placed]
        window = (min(xs) - TARGET_RADIUS_MM, max(xs) + TARGET_RADIUS_MM)
        scans = await scan_released(forward, conveyor, next_scan, latest_sample, window, "target practice",
                                    ticks_per_mm=frames.ticks_per_mm, rearm_scanner=rearm_scanner,
                                    reverse_speed_mm_s=reverse_speed_mm_s, scan_speed_mm_s=scan_speed_mm_s)
    finally:
        if forward is not None:
            await forward.close()
    results = []
    for k, (x_r, y_r, theta, count, x_belt, tool) in enumerate(placed, 1):
        what = f"target practice shot {k}"
        scan = _nearest_scan(scans, x_belt, what)
        system = repair_scan(scan, system_pitch_mm=pitch).range_mm
        x0 = float(scan.meta["belt_x0_mm"])
        hole, clearance_mm = _footprint_near(system, pitch, x_belt - x0,
                                             frames.robot_to_belt(x_r, y_r, count)[1], what, _area_mm2(model))
        try:
            found = match(model, hole, theta0_deg=theta, hole_pitch_mm=pitch)
        except ApplianceError as exc:
            raise ProcedureError(f"{what}: the component was not found: {exc}") from exc
        mx, my = frames.belt_to_robot(x0 + found.x_mm, found.y_mm, count)
        err_deg = math.nan if model.symmetry == 0 else angle_error_deg(found.theta_deg, theta, model.symmetry)
        results.append(PracticeShot((x_r, y_r), theta, (float(mx), float(my)), wrap_deg(found.theta_deg),
                                    count, math.hypot(mx - x_r, my - y_r), err_deg,
                                    float(found.residual_frac), tool, clearance_mm))
        if clearance_mm < MIN_CLEARANCE_MM:
            log.warning("target_practice.shot_crowded", shot=k, clearance_mm=round(clearance_mm, 1),
                        reason=f"another footprint within {MIN_CLEARANCE_MM:g} mm: its measurement is not "
                               "a clean grasp sample")
    report = TargetPracticeReport(tuple(results), int(model.symmetry))
    log.info("target_practice.report", **report.summary())
    return report


def _footprint_near(system: np.ndarray, pitch_mm: float, x_mm: float, y_mm: float, what: str,
                    model_area_mm2: float | None = None) -> tuple[np.ndarray, float]:
    """The placed component nearest scan point (x_mm, y_mm), as a hole: cut like component learning cuts
    its footprint (above MIN_RISE_MM, closed over CLOSE_RADIUS_MM, holes filled), so model and hole agree;
    the nearest blob rather than the largest, since neighbouring shots may share a scan. Also the bare belt
    (mm) between it and the nearest other footprint of at least MIN_BLOB_AREA_MM2 (inf if none); 0 when
    another part touches it: the footprint is MERGED_AREA_RATIO times model_area_mm2 or more, or it reaches
    the scan's edge (an item scan has bare belt around its parts: one cut there is joined to something the
    scan left out)."""
    above = np.isfinite(system) & (system > MIN_RISE_MM)
    r = max(1, round(CLOSE_RADIUS_MM / pitch_mm))
    above = cv2.morphologyEx(above.astype(np.uint8), cv2.MORPH_CLOSE, disc_kernel(r)).astype(bool)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(fill_holes(above).astype(np.uint8),
                                                                   connectivity=8)
    best, best_d = 0, math.inf
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] * pitch_mm**2 < MIN_COMPONENT_AREA_MM2:
            continue
        col, row = centroids[k]  # OpenCV gives (column, row)
        d = math.hypot(row * pitch_mm - x_mm, col * pitch_mm - y_mm)
        if d < best_d:
            best, best_d = k, d
    if best == 0 or best_d > MATCH_RADIUS_MM:
        nearest = ("no footprint in its scan" if best == 0
                   else f"the nearest footprint's centre is {best_d:.0f} mm away")
        raise ProcedureError(f"{what}: nothing found within {MATCH_RADIUS_MM:g} mm of the commanded point "
                             f"({nearest}; merged with another item on the belt?)")
    hole = labels == best
    if model_area_mm2 is not None and stats[best, cv2.CC_STAT_AREA] * pitch_mm**2 >= (
            MERGED_AREA_RATIO * model_area_mm2):
        return hole, 0.0
    if hole[0].any() or hole[-1].any() or hole[:, 0].any() or hole[:, -1].any():
        return hole, 0.0
    others = [k for k in range(1, n)
              if k != best and stats[k, cv2.CC_STAT_AREA] * pitch_mm**2 >= MIN_BLOB_AREA_MM2]
    if not others:
        return hole, math.inf
    # distance of every pixel to the nearest pixel of another footprint, read on the hole
    free = (~np.isin(labels, others)).astype(np.uint8)
    dist_px = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return hole, float(dist_px[hole].min()) * pitch_mm


# ---- refining the grasp ---------------------------------------------------------------------------------

async def clear_of_shots(conveyor: ConveyorDrive | None, latest_sample: LatestSample, frames: Frames,
                         report: TargetPracticeReport, *, speed_mm_s: float = SCAN_SPEED_MM_S) -> int:
    """Run the belt forward until another round of the same shots, carried back and scanned, stays clear of
    this round's components (they are left on the belt): they must stay downstream of the laser even while
    the next round's carry-back runs the belt back. Returns the count at standstill."""
    if not report.shots:
        return await _count(latest_sample)
    x_old = max(float(frames.robot_to_belt(*s.commanded_xy_robot, s.count)[0]) for s in report.shots)
    u_max = max(float(frames.robot_to_conveyor(*s.commanded_xy_robot)[0]) for s in report.shots)
    target = math.ceil((x_old + clear_travel_mm(u_max)) * frames.ticks_per_mm)
    now = await _count(latest_sample)
    if now >= target:
        return now
    return await travel_to(conveyor, latest_sample, target, speed_mm_s, frames.ticks_per_mm,
                           "clearing the practice shots")


def practice_samples(frames: Frames, grasp: ComponentGrasp,
                     report: TargetPracticeReport) -> tuple[list[GraspSample], list[int]]:
    """The grasp samples of a target practice's shots (see module doc) and the numbers (1, 2, ...) of the
    shots left out: no tool pose recorded, another footprint within MIN_CLEARANCE_MM (not measured cleanly),
    or a sample FOLD_OUTLIER_MM or more from the grasp."""
    out: list[GraspSample] = []
    left_out: list[int] = []
    for k, shot in enumerate(report.shots, 1):
        if shot.tool is None or shot.clearance_mm < MIN_CLEARANCE_MM:
            left_out.append(k)
            continue
        if report.symmetry == 0:
            turn = shot.commanded_theta_deg  # a disc's turn is not measured; its yaw carries no information
        else:
            turn = _near_turn(shot.measured_theta_deg, shot.commanded_theta_deg, report.symmetry)
        sample = grasp_sample(frames, shot.tool, shot.measured_xy_robot, turn, "practice")
        if math.dist(sample.ref_tool_mm, grasp.ref_tool_mm) >= FOLD_OUTLIER_MM:
            left_out.append(k)
            continue
        out.append(sample)
    return out, left_out


def refine_grasp(frames: Frames, grasp: ComponentGrasp,
                 report: TargetPracticeReport) -> tuple[ComponentGrasp, dict[str, Any]]:
    """The grasp with the practice shots folded into its running mean, and what changed (for the log)."""
    more, left_out = practice_samples(frames, grasp, report)
    refined = fold_samples(grasp, more) if more else grasp
    moved = np.array(refined.ref_tool_mm) - np.array(grasp.ref_tool_mm)
    info = {"folded": len(more), "left_out_shots": left_out, "samples": refined.n_samples,
            "ref_tool_mm_before": [round(v, 3) for v in grasp.ref_tool_mm],
            "ref_tool_mm_after": [round(v, 3) for v in refined.ref_tool_mm],
            "moved_mm": round(float(np.hypot(*moved)), 3),
            "yaw_moved_deg": round(wrap_deg(refined.tool_yaw_deg - grasp.tool_yaw_deg), 3),
            **{f"after_{k}": v for k, v in refined.spread_summary().items() if k != "samples"}}
    return refined, info
