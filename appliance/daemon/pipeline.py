# The assembly pipeline: an item scan -> a plan with the product's template -> pick-and-place jobs queued.
"""Assembly of one scanned substrate.

plan(template, scan) gives a placement per taught stage in the scan's own frame (system frame = scan frame
translated by belt_x0_mm along the belt). A placement whose mismatch (residual_frac) is over the product's
[tolerances] max_residual_fraction is refused, not placed (logged, counted). The rest become PickPlaceJobs in
belt coordinates (X = belt_x0_mm + x, y_s = y) at the encoder count of now, with the deadline at which their
point leaves the robot's reach, and go to the motion queue in stage order (put() waits while the arm is far
enough ahead: back-pressure).

Planning runs in a worker thread (the matcher takes tens of ms); the loop keeps serving the devices.

Several component kinds: each taught stage names the kind it added (a template of one kind: "component"),
and its job is picked from the cell's dispenser of that kind (CellProfile.station_index) and placed with that
kind's grasp. A kind no dispenser holds fails every job of the item with the reason (logged
``assembly.jobs_failed``, counted ``PipelineStats.no_dispenser``): nothing is picked for it, and no other
kind is picked in its place.

Pick ahead: the first stage's component comes from its dispenser whatever the plan says, so as soon as a scan
arrives (before planning starts) its Pick is queued (MotionQueue.put_pick, with a deadline estimated from
the item's leading edge at the sides of what stands on the belt), and planning runs meanwhile; the item's
first job then goes to that pick (PickAhead.place) and the others are put() as before. If the plan fails,
every placement is refused or no job can be made, the pick ahead is cancelled and the motion queue carries a
part it already picked to the reject bin and counts it (MotionStats.discarded). Every job is put() with the
reject bin as well: a place that fails without releasing its part (OUT_OF_REACH, ...) sends it there too.

The reject bin: the cell profile's [robot] reject_x_mm, reject_y_mm (robot frame) when configured, else
worked out beside the belt, off the edge nearer the robot (motion.jobs.reject_point_mm); at [robot]
z_travel_mm either way, logged ``assembly.reject_bin`` with its source. A configured point must lie as far
inside the arm's reach as a computed one (motion.jobs.reject_point_problem); one that does not is refused
(logged, no fallback to a computed point, which may not be where the cell's bin is). A product without
stages, or a cell with no usable reject point, gets no pick ahead, and a part a failed place leaves on the
gripper stays there (the motion queue logs it).

Latency (a benchmark figure): from the item's last profile (when the belt carried its last scan row past
the laser, from the encoder history) to its first motion command being queued in the motion queue: the
pick ahead (ProductRecord.t_pick_queued_s), or its first job when there is no pick ahead. The time until its
first job is queued (the plan is in: ProductRecord.t_first_queued_s, place_latency_s) is kept as well.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import structlog

from appliance.config.profiles import DEFAULT_KIND, CellProfile, ProductProfile
from appliance.daemon.device_tasks import BeltTracker
from appliance.errors import ApplianceError
from appliance.frames import Frames
from appliance.motion.jobs import PickPlaceJob, job_for, reject_point_mm, reject_point_problem
from appliance.motion.queue import MotionQueue, MotionQueueClosed, PickAhead
from appliance.scanfile import Scan
from appliance.teaching.planner import Placement, Plan, product_planner
from appliance.teaching.template import LearnedComponent, Template
from firmware_io.robot.base import RobotPose
from firmware_io.runtime import clock

log = structlog.get_logger(__name__)

REACH_MARGIN_MM = 20.0  # jobs are due before their point comes this close to the edge of reach
MIN_SPEED_MM_S = 1.0  # below this the belt counts as stopped for deadlines (nominal speed is used)
LATENCIES_KEPT = 10_000
RECORDS_KEPT = 1_000  # the most recent ProductRecords (a plant runs for days: older ones are dropped)
ITEM_MIN_HEIGHT_MM = 3.0  # above the belt: part of the item, for the pick ahead's deadline estimate


def scan_faults(scan: Scan) -> list[str]:
    """What the acquisition flagged about an item's scan (its production record's faults)."""
    out = []
    if scan.meta.get("truncated"):
        out.append(f"scan truncated: {scan.meta.get('truncated_reason') or 'not wholly imaged'}")
    missing = int(scan.meta.get("rows_missing", 0) or 0)
    if missing:
        out.append(f"scan: {missing} rows missing")
    return out


def learned_component(template: Template, kind: str) -> LearnedComponent:
    """The template's learned component of ``kind`` (its only one when it was taught with one kind)."""
    components = template.components
    assert components is not None
    if kind in components:
        return components[kind]
    if len(components) == 1:
        return template.component
    raise ApplianceError(f"template {template.product!r} has no component of kind {kind!r} (it has "
                         f"{', '.join(components)})")


@dataclass
class ProductRecord:
    """What happened to one scanned substrate (for progress lines, the log and the demo's summary)."""

    item_index: int
    belt_x0_mm: float
    t_scan_s: float  # when its scan came out of the acquisition
    t_last_profile_s: float | None
    plan: Plan | None = None
    jobs: list[PickPlaceJob] = field(default_factory=list)
    refused: list[tuple[int, str]] = field(default_factory=list)  # (stage, why)
    error: str = ""
    t_first_queued_s: float | None = None  # its first job queued (the plan was in)
    t_pick_queued_s: float | None = None  # its pick ahead queued (before the plan), if any
    scan_faults: list[str] = field(default_factory=list)  # what the acquisition said about its scan
    length_mm: float = 0.0  # along the belt, from belt_x0_mm upstream: its scan's rows

    @property
    def picked_ahead(self) -> bool:
        return self.t_pick_queued_s is not None

    @property
    def latency_s(self) -> float | None:
        """Last profile -> first motion command queued: the pick ahead, else the first job."""
        t = self.t_pick_queued_s if self.t_pick_queued_s is not None else self.t_first_queued_s
        if t is None or self.t_last_profile_s is None:
            return None
        return t - self.t_last_profile_s

    @property
    def place_latency_s(self) -> float | None:
        """Last profile -> first job queued (its place: the plan was in)."""
        if self.t_first_queued_s is None or self.t_last_profile_s is None:
            return None
        return self.t_first_queued_s - self.t_last_profile_s


@dataclass
class PipelineStats:
    scans: int = 0
    planned: int = 0
    plan_failed: int = 0
    refused_placements: int = 0
    jobs_queued: int = 0
    picks_ahead: int = 0
    picks_ahead_cancelled: int = 0  # plan failed or refused after its pick was queued
    rebased_items: int = 0  # refused: the encoder count was re-based by an estimate while scanned or planned
    no_dispenser: int = 0  # items not assembled: a placement's component kind is in no dispenser of the cell
    jobs_failed: int = 0  # items whose jobs could not be made or queued (no_dispenser among them)
    latencies_s: list[float] = field(default_factory=list)  # last profile -> first motion command queued
    place_latencies_s: list[float] = field(default_factory=list)  # last profile -> first place queued


class NoDispenserError(ApplianceError):
    """A placement's component kind is held by no dispenser of the cell."""


class Assembler:
    """Plans scanned substrates and queues their jobs (see module doc)."""

    def __init__(self, cell: CellProfile, product: ProductProfile, template: Template, frames: Frames,
                 tracker: BeltTracker, *, rebase_count: Callable[[], int | None] = lambda: None) -> None:
        self.cell = cell
        # The encoder driver's first count after its last extrapolated re-base (None: none): an item whose
        # scan or planning spans it mixes counts from both sides, off by the estimate's error.
        self.rebase_count = rebase_count
        self.product = product
        self.template = template
        self.frames = frames
        self.tracker = tracker
        self.stats = PipelineStats()
        self.records: deque[ProductRecord] = deque(maxlen=RECORDS_KEPT)  # the most recent, oldest first
        # Once per item, when handle() is done with it (its jobs are all it will have), raised or not: the
        # production log waits for their outcomes. Errors in it are logged, never raised into handle().
        self.on_handled: Callable[[ProductRecord], None] | None = None
        # Built once per template: the taught substrate's preparation is not paid per item.
        self.planner = product_planner(template, product)
        self.reject_pose = self._reject_pose()
        # The pick ahead's dispenser: the first stage's kind's (None: no stage, or no dispenser holds it).
        self.first_dispenser: int | None = None
        for k, stage in enumerate(template.stages, 1):
            try:
                dispenser = self.dispenser_for(stage.component)
            except ApplianceError as exc:
                log.warning("assembly.kind_without_dispenser", product=template.product, stage=k,
                            reason=f"{exc}: every item's jobs will fail")
                continue
            if k == 1:
                self.first_dispenser = dispenser

    def _reject_pose(self) -> RobotPose | None:
        """The reject bin at travel height: configured ([robot] reject_x_mm, reject_y_mm) or computed."""
        cell, robot = self.cell, self.cell.robot
        centre_y_s_mm = -cell.camera.y_col0_mm
        stays = "no pick ahead, and a part a failed place leaves on the gripper stays there"
        xy = robot.reject_xy_robot
        source = "computed" if xy is None else "configured"
        if xy is None:
            xy = reject_point_mm(self.frames, centre_y_s_mm=centre_y_s_mm,
                                 half_width_mm=cell.belt.half_width_mm, reach_min_mm=robot.reach_min_mm,
                                 reach_max_mm=robot.reach_max_mm)
            if xy is None:
                log.warning("assembly.no_reject_point", source=source,
                            reason=f"no point beside the belt within reach: {stays}")
                return None
        else:
            why = reject_point_problem(xy, reach_min_mm=robot.reach_min_mm, reach_max_mm=robot.reach_max_mm)
            if why is not None:
                log.warning("assembly.no_reject_point", source=source,
                            reason=f"{cell.source or 'cell profile'} [robot] reject_x_mm, reject_y_mm = "
                                   f"({xy[0]:g}, {xy[1]:g}): {why}; {stays}")
                return None
            _, v_mm = self.frames.robot_to_conveyor(*xy)
            if abs(v_mm - centre_y_s_mm) <= cell.belt.half_width_mm:
                log.warning("assembly.reject_bin_over_belt", xy_robot=[round(xy[0], 1), round(xy[1], 1)],
                            reason=f"the configured reject bin is within the belt's width (y_s {v_mm:.0f} "
                                   f"mm, belt {centre_y_s_mm:g} +- {cell.belt.half_width_mm:g} mm): unless "
                                   f"it is past the belt's end, parts released there land on the belt")
        pose = RobotPose(xy[0], xy[1], robot.z_travel_mm, cell.stations[0].theta_robot_deg)
        log.info("assembly.reject_bin", source=source, xy_robot=[round(pose.x_mm, 1), round(pose.y_mm, 1)],
                 z_mm=pose.z_mm)
        return pose

    def last_profile_time_s(self, scan: Scan) -> float | None:
        x_last_mm = float(scan.meta["belt_x0_mm"]) + (scan.shape[0] - 1) * scan.x_pitch_mm
        return self.tracker.time_at_mm(x_last_mm)

    def _accept(self, p: Placement) -> str | None:
        limit = self.product.tolerances.max_residual_fraction
        if p.residual_frac > limit:
            return f"residual {p.residual_frac:.3f} of the hole over the limit {limit:g}"
        return None

    def jobs_for(self, record: ProductRecord, placements: tuple[Placement, ...]) -> list[PickPlaceJob]:
        latest = self.tracker.latest
        if latest is None:
            raise ApplianceError("no encoder position yet: cannot date the jobs")
        t_count_s, count = latest
        self._check_no_rebase_since_scan(record, count)
        speed = self.tracker.speed_mm_s()
        if speed < MIN_SPEED_MM_S:
            speed = self.cell.belt.speed_mm_s
        jobs = []
        for p in sorted(placements, key=lambda q: q.stage):
            why = self._accept(p)
            if why is not None:
                record.refused.append((p.stage, why))
                self.stats.refused_placements += 1
                log.warning("assembly.placement_refused", item=record.item_index, stage=p.stage, reason=why)
                continue
            dispenser = self.dispenser_for(p.component)
            jobs.append(job_for(self.frames, item_id=record.item_index, x_belt_mm=record.belt_x0_mm + p.x_mm,
                                y_s_mm=p.y_mm, theta_deg=p.theta_deg, count=count, t_count_s=t_count_s,
                                speed_mm_s=speed, reach_max_mm=self.cell.robot.reach_max_mm,
                                reach_margin_mm=REACH_MARGIN_MM, stage=p.stage,
                                kind=self.cell.stations[dispenser].kind, dispenser=dispenser))
        return jobs

    def dispenser_for(self, kind: str) -> int:
        """The PICK index of the dispenser holding ``kind``; a NoDispenserError naming the kind if none. A
        template of one kind ("component") takes a cell's only dispenser, whatever kind it names."""
        if len(self.cell.stations) == 1 and kind == DEFAULT_KIND:
            return 0
        try:
            return self.cell.station_index(kind)
        except ApplianceError as exc:
            raise NoDispenserError(str(exc)) from exc

    def _check_no_rebase_since_scan(self, record: ProductRecord, count_now: int) -> None:
        """ApplianceError if the encoder count was re-based by extrapolation between this item's first
        scanned row and now: its scan's belt positions and the count its jobs are dated with would then not
        share a base (an unknown error, the belt's travel over the gap that the estimate missed)."""
        rebased = self.rebase_count()
        if rebased is None:
            return
        first_row_count = record.belt_x0_mm * self.tracker.ticks_per_mm
        if first_row_count <= rebased <= count_now:
            self.stats.rebased_items += 1
            raise ApplianceError(f"item {record.item_index}: the encoder count was re-based by an estimate "
                                 f"(count {rebased}) while it was scanned or planned: its belt position is "
                                 f"uncertain, it is not assembled")

    def _pick_ahead_deadline_s(self, record: ProductRecord, scan: Scan) -> float | None:
        """When the item is estimated to start leaving reach, before any placement is known (the pick ahead's
        own check): the earliest deadline of its leading edge (most downstream scan row) at either side of
        what stands above the belt in the scan (columns with a height over ITEM_MIN_HEIGHT_MM; the whole
        scan width if none). Earlier than any placement's deadline, so a part is seldom picked for a job
        that then comes too late."""
        latest = self.tracker.latest
        if latest is None:
            return None
        speed = self.tracker.speed_mm_s()
        if speed < MIN_SPEED_MM_S:
            speed = self.cell.belt.speed_mm_s
        with np.errstate(invalid="ignore"):
            cols = np.flatnonzero(np.any(scan.range_mm > ITEM_MIN_HEIGHT_MM, axis=0))
        j0, j1 = (int(cols[0]), int(cols[-1])) if cols.size else (0, scan.shape[1] - 1)
        return min(job_for(self.frames, item_id=record.item_index, x_belt_mm=record.belt_x0_mm,
                           y_s_mm=j * scan.y_pitch_mm, theta_deg=0.0, count=latest[1], t_count_s=latest[0],
                           speed_mm_s=speed, reach_max_mm=self.cell.robot.reach_max_mm,
                           reach_margin_mm=REACH_MARGIN_MM).deadline_s for j in (j0, j1))

    def _keep_latency(self, record: ProductRecord) -> None:
        if record.latency_s is not None and len(self.stats.latencies_s) < LATENCIES_KEPT:
            self.stats.latencies_s.append(record.latency_s)

    async def handle(self, scan: Scan, queue: MotionQueue | None) -> ProductRecord:
        """Plan one scan and queue its jobs; errors of planning are recorded and logged, never raised."""
        t_scan = clock.now_s()
        self.stats.scans += 1
        record = ProductRecord(int(scan.meta.get("item_index", self.stats.scans)),
                               float(scan.meta["belt_x0_mm"]), t_scan, self.last_profile_time_s(scan),
                               scan_faults=scan_faults(scan), length_mm=scan.shape[0] * scan.x_pitch_mm)
        self.records.append(record)
        planning = asyncio.ensure_future(asyncio.to_thread(self.planner.plan, scan,
                                                           what=f"item {record.item_index}"))
        ticket: PickAhead | None = None
        try:
            deadline = self._pick_ahead_deadline_s(record, scan)
            if (queue is not None and self.reject_pose is not None and self.first_dispenser is not None
                    and deadline is not None):
                try:
                    ticket = await queue.put_pick(record.item_index, deadline_s=deadline,
                                                  reject_pose=self.reject_pose,
                                                  dispenser=self.first_dispenser)
                except MotionQueueClosed:
                    queue = None  # the robot's run ended (restart): this item is not assembled, and says so
                else:
                    record.t_pick_queued_s = clock.now_s()
                    self.stats.picks_ahead += 1
                    self._keep_latency(record)
            await self._plan_and_queue(record, planning, queue, ticket)
        except BaseException:
            planning.cancel()  # the thread finishes on its own; nobody waits for its result
            raise
        finally:
            if ticket is not None and not ticket.resolved:
                why = record.error or ("every placement refused" if record.plan is not None
                                       else "no placement for it")
                ticket.cancel(why)
                self.stats.picks_ahead_cancelled += 1
                log.warning("assembly.pick_ahead_cancelled", item=record.item_index, reason=why)
            self._handled(record)
        return record

    def _handled(self, record: ProductRecord) -> None:
        if self.on_handled is None:
            return
        try:
            self.on_handled(record)
        except Exception as exc:  # bookkeeping must not stop assembly
            log.error("assembly.on_handled_failed", item=record.item_index, error=repr(exc))

    def _jobs_failed(self, record: ProductRecord, exc: ApplianceError) -> None:
        record.error = str(exc)
        self.stats.jobs_failed += 1
        if isinstance(exc, NoDispenserError):
            self.stats.no_dispenser += 1
        log.warning("assembly.jobs_failed", item=record.item_index, error=str(exc))

    async def _plan_and_queue(self, record: ProductRecord, planning: asyncio.Future[Plan],
                              queue: MotionQueue | None, ticket: PickAhead | None) -> None:
        try:
            record.plan = await planning
        except ApplianceError as exc:
            self.stats.plan_failed += 1
            record.error = str(exc)
            log.warning("assembly.plan_failed", item=record.item_index, error=str(exc))
            return
        self.stats.planned += 1
        if queue is None:
            record.error = "the robot is not ready (no motion queue)"
            log.warning("assembly.no_motion", item=record.item_index, reason=record.error)
            return
        try:
            record.jobs = self.jobs_for(record, record.plan.placements)
        except ApplianceError as exc:
            self._jobs_failed(record, exc)
            return
        for k, job in enumerate(record.jobs):
            if k == 0 and ticket is not None and not ticket.resolved and job.dispenser != ticket.dispenser:
                # Its first stage was refused: the part picked ahead is of a kind no job of this item takes.
                why = f"its first job is a {job.kind} (dispenser {job.dispenser}), not the part picked ahead"
                ticket.cancel(why)
                self.stats.picks_ahead_cancelled += 1
                log.warning("assembly.pick_ahead_cancelled", item=record.item_index, reason=why)
            # The first job goes to the part picked ahead, unless that was given up (hold timeout).
            if not (k == 0 and ticket is not None and ticket.place(job)):
                try:
                    await queue.put(job, reject_pose=self.reject_pose)
                except MotionQueueClosed as exc:
                    # The queue was stopped under this item (the robot's run ended: link lost, controller
                    # restarted; or the daemon stops): what it has gets its outcomes, the rest never runs.
                    record.jobs = record.jobs[:k]
                    record.error = f"not assembled: {exc}"
                    log.warning("assembly.no_motion", item=record.item_index, queued=k,
                                reason=f"the motion queue stopped: {exc}")
                    return
                except asyncio.CancelledError:
                    record.jobs = record.jobs[:k]  # what the queue has; the rest was never queued
                    record.error = "not assembled: the assembly was stopped"
                    raise
                except ApplianceError as exc:  # a kind the motion queue has no grasp for
                    record.jobs = record.jobs[:k]
                    self._jobs_failed(record, exc)
                    return
            self.stats.jobs_queued += 1
            if k == 0:
                record.t_first_queued_s = clock.now_s()
                if not record.picked_ahead:
                    self._keep_latency(record)
                if record.place_latency_s is not None and len(self.stats.place_latencies_s) < LATENCIES_KEPT:
                    self.stats.place_latencies_s.append(record.place_latency_s)
        log.info("assembly.planned", item=record.item_index, belt_x0_mm=round(record.belt_x0_mm, 1),
                 jobs=len(record.jobs), refused=len(record.refused), picked_ahead=record.picked_ahead,
                 latency_ms=None if record.latency_s is None else round(1000 * record.latency_s, 1),
                 place_latency_ms=None if record.place_latency_s is None
                 else round(1000 * record.place_latency_s, 1),
                 placements=[q.to_json() for q in record.plan.placements])
