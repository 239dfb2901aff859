# The motion queue: pick-and-place jobs to the robot, bounded by time ahead of the arm, never late.
"""Motion queue.

Producer side: ``await put(job)`` returns once the job is queued. It waits (back-pressure) while the robot
is more than ``buffer_time_high_s`` ahead, i.e. while the motions already committed to the controller (and
the jobs queued here, at their estimated duration) need more than that to finish (Klipper's
BUFFER_TIME_HIGH): so planning never runs far ahead of the arm and a job is committed late enough for its
deadline check to mean something. It also waits while ``max_jobs`` jobs
are queued and not yet submitted (a count bound on top of the time bound).

Time ahead: the controller reports at ACK its estimate of the time until its queue, that command included,
ends (``MotionHandle.ahead_s``); the queue takes the newest ACKed command's estimate minus the time since
its ACK, plus an estimate for commands submitted but not yet ACKed (held back by the link for lack of
controller credits). A finished command adds nothing.

Runner: for each job in order, check that it can still be done before its item leaves reach (now + time
ahead + the job's estimated duration + DEADLINE_MARGIN_S <= deadline); otherwise it is skipped and counted,
never sent. Then Pick and PlaceTrack are submitted back to back (pipelined: the place is queued on the
controller while the pick runs, so the arm never waits for the host between them), and the runner moves on
to the next job once the place is ACKed (so the next check sees the controller's estimate) while a watcher
task collects the results. A pick without vacuum (NO_VACUUM) is retried
from the dispenser, with the same deadline check, up to MAX_PICK_ATTEMPTS. The place queued behind a failed
pick finishes with NOT_HOLDING; that is expected and not counted as a failure.

Pick ahead: ``await put_pick(item_id, deadline_s=..., reject_pose=...)`` queues the Pick of an item's first
component before that item's plan exists (the component comes from the dispenser whatever the plan says) and
returns a :class:`PickAhead`; the producer later either hands it the item's first job (``place(job)``) or
gives up on it (``cancel(why)``: plan refused or failed). The runner submits the Pick when it reaches the
entry (if the item's ``deadline_s`` estimate still leaves time for a whole job; otherwise it picks nothing
and runs the job normally once it comes), then waits for the plan, holding the part, and submits the
PlaceTrack as soon as the job is there (after the usual deadline check with the job's own deadline). A part
that will not be placed is never left on the gripper: when the pick ahead is cancelled, its job comes too
late for its deadline, no job comes within ``hold_timeout_s``, or the queue is stopped, the arm carries it
to ``reject_pose`` (the reject bin, at travel height) and releases it there (counted ``discarded``, logged
``motion.part_discarded``). A held part is never kept for a later item: it would sit on the gripper for a
whole item period, and one component is cheaper than that uncertainty.

Counts (MotionStats): done, skipped_late, pick_retries, dropped (DROPPED: vacuum lost in transit), failed
(any other error, OUT_OF_REACH included), cancelled (queued but never submitted when stopped); picks_ahead
(Picks submitted before their plan), discarded (parts carried to the reject bin), waited_for_plan (picks
ahead already finished when their job came: the arm held the part still, waiting for the planner).

``drain()`` waits until everything queued is finished; ``stop(finish_current=True)`` (SIGTERM) refuses new
jobs, cancels what was not yet submitted and waits for the motions in hand to finish.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

import structlog

from appliance.errors import ApplianceError
from appliance.frames import ComponentGrasp, Frames, place_pose
from appliance.motion.jobs import PickPlaceJob
from firmware_io import clock as cell_clock
from firmware_io.errors import DeviceError
from firmware_io.robot.base import MotionHandle, Move, Pick, PlaceTrack, Release, Robot, RobotPose
from firmware_io.robot.errors import DroppedError, NotHoldingError, NoVacuumError

log = structlog.get_logger(__name__)

BUFFER_TIME_HIGH_S = 1.0  # s of committed motion ahead of the arm before put() waits
DEFAULT_MAX_JOBS = 16  # jobs queued but not yet submitted
DEFAULT_JOB_TIME_S = 3.0  # s, a pick and a place, until measured (the estimate adapts)
JOB_TIME_EWMA = 0.3  # weight of the newest measured job duration in the estimate
DEADLINE_MARGIN_S = 0.3  # s a job must be estimated to finish before its item leaves reach
MAX_PICK_ATTEMPTS = 3  # picks per job (NO_VACUUM retries from the dispenser)
BACKPRESSURE_POLL_S = 0.05  # s between re-checks of the time ahead while put() waits
HOLD_TIMEOUT_S = 10.0  # s a picked-ahead part waits on the gripper for its job before it is discarded


class MotionQueueClosed(ApplianceError):
    """put() after stop(): the queue takes no more jobs."""


@dataclass
class MotionStats:
    queued: int = 0
    submitted: int = 0  # jobs sent to the robot (first attempts)
    done: int = 0
    skipped_late: int = 0
    pick_retries: int = 0
    dropped: int = 0
    failed: int = 0
    cancelled: int = 0
    backpressure_waits: int = 0  # put() calls that had to wait for the arm
    picks_ahead: int = 0  # Picks submitted before their item's plan was ready
    discarded: int = 0  # picked parts carried to the reject bin instead of placed (see module doc)
    waited_for_plan: int = 0  # picks ahead that had finished before their job came: the arm held still

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class PickAhead:
    """A Pick queued before its item's plan; the producer resolves it once: place(job) or cancel(why)."""

    def __init__(self, item_id: int, deadline_s: float, reject_pose: RobotPose) -> None:
        self.item_id = item_id
        self.deadline_s = deadline_s  # estimate for the item (before its plan), for the pick's own check
        self.reject_pose = reject_pose
        self.job: PickPlaceJob | None = None
        self.reason = ""
        self.picked = False  # the runner submitted the Pick ahead of the plan
        self._resolved = asyncio.Event()

    @property
    def resolved(self) -> bool:
        return self._resolved.is_set()

    def place(self, job: PickPlaceJob) -> bool:
        """The item's first job. False if too late (already cancelled, e.g. by the hold timeout): then the
        job was not taken and the caller queues it with put() like any other."""
        if self.resolved:
            return False
        self.job = job
        self._resolved.set()
        return True

    def cancel(self, reason: str) -> None:
        """No job will come (plan refused or failed): a part picked for it goes to the reject bin."""
        if not self.resolved:
            self.reason = reason
            self._resolved.set()

    async def wait(self) -> None:
        await self._resolved.wait()


@dataclass
class _Tail:
    handle: MotionHandle
    t_ack_s: float | None = None


class MotionQueue:
    """Jobs -> robot. ``start()`` the runner, ``put()`` jobs, ``drain()`` or ``stop()``."""

    def __init__(self, robot: Robot, frames: Frames, *, grasp: ComponentGrasp | None = None,
                 buffer_time_high_s: float = BUFFER_TIME_HIGH_S, max_jobs: int = DEFAULT_MAX_JOBS,
                 job_time_s: float = DEFAULT_JOB_TIME_S, deadline_margin_s: float = DEADLINE_MARGIN_S,
                 max_pick_attempts: int = MAX_PICK_ATTEMPTS, hold_timeout_s: float = HOLD_TIMEOUT_S,
                 clock: Callable[[], float] = cell_clock.now_s) -> None:
        if not (buffer_time_high_s > 0 and max_jobs >= 1 and job_time_s > 0 and max_pick_attempts >= 1):
            raise ValueError(f"motion queue: buffer_time_high_s={buffer_time_high_s} and job_time_s="
                             f"{job_time_s} must be > 0, max_jobs={max_jobs} and max_pick_attempts="
                             f"{max_pick_attempts} >= 1")
        self.robot = robot
        self.frames = frames
        self.grasp = grasp or ComponentGrasp((0.0, 0.0), 0.0)
        self.buffer_time_high_s = float(buffer_time_high_s)
        self.max_jobs = int(max_jobs)
        self.job_time_s = float(job_time_s)
        self.deadline_margin_s = float(deadline_margin_s)
        self.max_pick_attempts = int(max_pick_attempts)
        self.hold_timeout_s = float(hold_timeout_s)
        self.clock = clock
        self.stats = MotionStats()
        self._jobs: deque[PickPlaceJob | PickAhead] = deque()
        self._tails: deque[_Tail] = deque()  # submitted commands, oldest first, until finished
        self._changed = asyncio.Event()  # a job arrived, a command was ACKed or finished, or stop()
        self._watchers: set[asyncio.Task[None]] = set()
        self._runner: asyncio.Task[None] | None = None
        self._closed = False
        self._robot_free_at_s = -math.inf  # when the last place finished (to measure job durations)
        self._holding_for: PickAhead | None = None  # the runner waits for this pick ahead's job

    # ---- life cycle -------------------------------------------------------------------------------------

    def start(self) -> None:
        if self._runner is None:
            self._runner = asyncio.get_running_loop().create_task(self._run(), name="motion-queue")

    async def put(self, job: PickPlaceJob) -> None:
        """Queue a job; waits while the arm is more than buffer_time_high_s ahead or max_jobs are queued."""
        await self._enqueue(job)

    async def put_pick(self, item_id: int, *, deadline_s: float, reject_pose: RobotPose) -> PickAhead:
        """Queue the Pick of an item's first component before its plan (see module doc); same waits as put().
        ``deadline_s``: when the item is estimated to leave reach; ``reject_pose``: where an unplaced part
        is released (robot frame, off the belt)."""
        ticket = PickAhead(item_id, deadline_s, reject_pose)
        await self._enqueue(ticket)
        return ticket

    async def _enqueue(self, job: PickPlaceJob | PickAhead) -> None:
        waited = False
        while True:
            if self._closed:
                raise MotionQueueClosed(f"motion queue is stopped; job for item {job.item_id} refused")
            # Jobs queued but not yet submitted are time ahead too (they will be submitted at once).
            ahead = self.ahead_s() + len(self._jobs) * self.job_time_s
            if ahead <= self.buffer_time_high_s and len(self._jobs) < self.max_jobs:
                break
            if not waited:
                waited = True
                self.stats.backpressure_waits += 1
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), BACKPRESSURE_POLL_S)
        self._jobs.append(job)
        self.stats.queued += 1
        self._changed.set()

    async def drain(self) -> None:
        """Wait until every queued job is finished (done, skipped or failed)."""
        while self._jobs or self._watchers or self._holding_for is not None:
            if self._runner is not None and self._runner.done():
                self._runner.result()  # re-raise a runner crash instead of waiting forever
                return
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), BACKPRESSURE_POLL_S)

    async def stop(self, finish_current: bool = True) -> MotionStats:
        """No more jobs; jobs not yet submitted are cancelled. finish_current: wait for the motions already
        submitted (the controller runs them anyway; there is no abort command) so the arm ends at rest."""
        self._closed = True
        self.stats.cancelled += len(self._jobs)
        for entry in self._jobs:
            if isinstance(entry, PickAhead):
                entry.cancel("motion queue stopped")
        self._jobs.clear()
        self._changed.set()
        if self._runner is not None:
            self._runner.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._runner
            self._runner = None
        if finish_current:
            while self._watchers:
                await asyncio.wait(set(self._watchers))
        else:
            for task in list(self._watchers):
                task.cancel()
            await asyncio.gather(*self._watchers, return_exceptions=True)
        return self.stats

    # ---- time ahead -------------------------------------------------------------------------------------

    def ahead_s(self) -> float:
        """Estimated time until the motions already submitted are finished."""
        now = self.clock()
        while self._tails and self._tails[0].handle.done():
            self._tails.popleft()
        total = 0.0
        newest_acked: _Tail | None = None
        for tail in self._tails:
            if tail.handle.done():
                continue
            if tail.t_ack_s is None and tail.handle.ahead_s is not None:
                tail.t_ack_s = now  # ACKed, not yet noted by its watcher: as good as now
            if tail.t_ack_s is not None and tail.handle.ahead_s is not None:
                newest_acked = tail
                total = 0.0  # the controller's estimate covers everything queued before it
            else:
                total += 0.5 * self.job_time_s  # not ACKed yet (no credit): half a pick-and-place each
        if newest_acked is not None:
            total += max(0.0, newest_acked.handle.ahead_s - (now - newest_acked.t_ack_s))
        return total

    def _track(self, handle: MotionHandle) -> _Tail:
        tail = _Tail(handle)
        self._tails.append(tail)

        async def note_ack() -> None:
            with contextlib.suppress(Exception):
                await handle.accepted()
                tail.t_ack_s = self.clock()
            self._changed.set()

        self._spawn(note_ack())
        return tail

    # ---- runner -----------------------------------------------------------------------------------------

    def _fits(self, job: PickPlaceJob) -> bool:
        return self._fits_by(job.deadline_s, self.job_time_s)

    def _fits_by(self, deadline: float, job_time_s: float) -> bool:
        finish_s = self.clock() + self.ahead_s() + job_time_s + self.deadline_margin_s
        return finish_s <= deadline

    async def _run(self) -> None:
        while True:
            while not self._jobs:
                self._changed.clear()
                await self._changed.wait()
            entry = self._jobs.popleft()
            self._changed.set()  # room for a producer waiting on max_jobs
            if isinstance(entry, PickAhead):
                await self._run_pick_ahead(entry)
            else:
                await self._run_job(entry)

    async def _run_job(self, job: PickPlaceJob) -> None:
        if not self._fits(job):
            self._skip(job, attempt=1)
            return
        self.stats.submitted += 1
        place = self._submit(job, attempt=1)
        # The next job's deadline check wants the controller's estimate for this one, which comes with
        # the ACK (and waits for a credit when the controller's queue is full: back-pressure too).
        with contextlib.suppress(Exception):
            await place.accepted()

    async def _run_pick_ahead(self, ticket: PickAhead) -> None:
        pick: MotionHandle | None = None
        t_submit = self.clock()
        if not ticket.resolved and self._fits_by(ticket.deadline_s, self.job_time_s):
            pick = self.robot.submit(Pick())
            self._track(pick)
            ticket.picked = True
            self.stats.picks_ahead += 1
        self._holding_for = ticket
        try:
            await asyncio.wait_for(ticket.wait(), self.hold_timeout_s)
        except TimeoutError:
            ticket.cancel(f"no plan within {self.hold_timeout_s:g} s")
        except asyncio.CancelledError:
            ticket.cancel("motion queue stopped")
            if pick is not None:
                self._discard(ticket, pick)
            raise
        finally:
            self._holding_for = None
            self._changed.set()
        job = ticket.job
        if pick is not None and job is not None and pick.done():
            self.stats.waited_for_plan += 1
        if pick is None:  # nothing picked ahead: an ordinary job, if any
            if job is not None:
                await self._run_job(job)
            return
        if job is None:
            self._discard(ticket, pick)
            return
        # Its pick is submitted (in the time ahead already): what is left is the place, half a job.
        if not self._fits_by(job.deadline_s, 0.5 * self.job_time_s):
            self._skip(job, attempt=1)
            ticket.reason = "its job would finish after its deadline"
            self._discard(ticket, pick)
            return
        self.stats.submitted += 1
        place = self._submit_place(job, attempt=1, pick=pick, t_submit_s=t_submit)
        with contextlib.suppress(Exception):
            await place.accepted()

    def _discard(self, ticket: PickAhead, pick: MotionHandle) -> None:
        """The part picked for ticket will not be placed: carry it to the reject bin and release it."""
        r = ticket.reject_pose
        move = self.robot.submit(Move(r.x_mm, r.y_mm, r.z_mm, r.theta_deg))
        self._track(move)
        release = self.robot.submit(Release())
        self._track(release)

        async def watch() -> None:
            try:
                await pick.result()
            except NoVacuumError:
                held = False  # nothing came off the dispenser: the trip to the bin drops nothing
            except DeviceError as exc:
                held = False
                self.stats.failed += 1
                log.warning("motion.pick_error", item_id=ticket.item_id, error=str(exc))
            else:
                held = True
            try:
                await move.result()
                await release.result()
            except DeviceError as exc:
                self.stats.failed += 1
                log.error("motion.discard_failed", item_id=ticket.item_id, error=str(exc))
                return
            if held:
                self.stats.discarded += 1
                log.warning("motion.part_discarded", item_id=ticket.item_id, reason=ticket.reason,
                            reject_pose=[round(r.x_mm, 1), round(r.y_mm, 1), round(r.z_mm, 1)])

        self._spawn(watch())

    def _skip(self, job: PickPlaceJob, attempt: int) -> None:
        self.stats.skipped_late += 1
        log.info("motion.job_skipped_late", item_id=job.item_id, job_id=job.job_id, attempt=attempt,
                 deadline_in_s=round(job.deadline_s - self.clock(), 3), ahead_s=round(self.ahead_s(), 3))

    def _submit(self, job: PickPlaceJob, attempt: int) -> MotionHandle:
        t_submit = self.clock()
        pick = self.robot.submit(Pick())
        self._track(pick)
        return self._submit_place(job, attempt, pick=pick, t_submit_s=t_submit)

    def _submit_place(self, job: PickPlaceJob, attempt: int, *, pick: MotionHandle, t_submit_s: float,
                      ) -> MotionHandle:
        tool = place_pose(self.frames, self.grasp, (job.x_belt_mm, job.y_s_mm), 0.0, job.theta_deg, job.count)
        place = self.robot.submit(PlaceTrack(tool.x_mm, tool.y_mm, tool.theta_deg, tool.count))
        self._track(place)
        self._spawn(self._watch(job, attempt, pick, place, t_submit_s))
        return place

    async def _watch(self, job: PickPlaceJob, attempt: int, pick: MotionHandle, place: MotionHandle,
                     t_submit_s: float) -> None:
        try:
            await pick.result()
        except NoVacuumError:
            with contextlib.suppress(NotHoldingError, DeviceError):
                await place.result()  # the place behind it ends NOT_HOLDING: nothing was moved there
            if attempt >= self.max_pick_attempts:
                self.stats.failed += 1
                log.warning("motion.pick_failed", item_id=job.item_id, attempts=attempt)
                return
            if self._closed:
                self.stats.cancelled += 1
                return
            self.stats.pick_retries += 1
            if not self._fits(job):
                self._skip(job, attempt=attempt + 1)
                return
            self._submit(job, attempt + 1)
            return
        except DeviceError as exc:
            self.stats.failed += 1
            log.warning("motion.pick_error", item_id=job.item_id, error=str(exc))
            with contextlib.suppress(DeviceError):
                await place.result()
            return
        try:
            await place.result()
        except DroppedError:
            self.stats.dropped += 1
            log.warning("motion.dropped", item_id=job.item_id, job_id=job.job_id)
            return
        except DeviceError as exc:
            self.stats.failed += 1
            log.warning("motion.place_error", item_id=job.item_id, job_id=job.job_id, error=str(exc))
            return
        now = self.clock()
        self.stats.done += 1
        measured = now - max(t_submit_s, self._robot_free_at_s)
        if measured > 0:
            self.job_time_s += JOB_TIME_EWMA * (measured - self.job_time_s)
        self._robot_free_at_s = now

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._watchers.add(task)

        def finished(t: asyncio.Task[None]) -> None:
            self._watchers.discard(t)
            self._changed.set()
            if not t.cancelled() and t.exception() is not None:
                log.error("motion.watcher_crashed", error=repr(t.exception()))

        task.add_done_callback(finished)
