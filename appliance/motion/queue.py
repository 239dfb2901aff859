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

Counts (MotionStats): done, skipped_late, pick_retries, dropped (DROPPED: vacuum lost in transit), failed
(any other error, OUT_OF_REACH included), cancelled (queued but never submitted when stopped).

``drain()`` waits until everything queued is finished; ``stop(finish_current=True)`` (SIGTERM) refuses new
jobs, cancels what was not yet submitted and waits for the motions in hand to finish.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

import structlog

from appliance.errors import ApplianceError
from appliance.frames import ComponentGrasp, Frames, place_pose
from appliance.motion.jobs import PickPlaceJob
from firmware_io.errors import DeviceError
from firmware_io.robot.base import MotionHandle, Pick, PlaceTrack, Robot
from firmware_io.robot.errors import DroppedError, NotHoldingError, NoVacuumError

log = structlog.get_logger(__name__)

BUFFER_TIME_HIGH_S = 1.0  # s of committed motion ahead of the arm before put() waits
DEFAULT_MAX_JOBS = 16  # jobs queued but not yet submitted
DEFAULT_JOB_TIME_S = 3.0  # s, a pick and a place, until measured (the estimate adapts)
JOB_TIME_EWMA = 0.3  # weight of the newest measured job duration in the estimate
DEADLINE_MARGIN_S = 0.3  # s a job must be estimated to finish before its item leaves reach
MAX_PICK_ATTEMPTS = 3  # picks per job (NO_VACUUM retries from the dispenser)
BACKPRESSURE_POLL_S = 0.05  # s between re-checks of the time ahead while put() waits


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

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _Tail:
    handle: MotionHandle
    t_ack_s: float | None = None


class MotionQueue:
    """Jobs -> robot. ``start()`` the runner, ``put()`` jobs, ``drain()`` or ``stop()``."""

    def __init__(self, robot: Robot, frames: Frames, *, grasp: ComponentGrasp | None = None,
                 buffer_time_high_s: float = BUFFER_TIME_HIGH_S, max_jobs: int = DEFAULT_MAX_JOBS,
                 job_time_s: float = DEFAULT_JOB_TIME_S, deadline_margin_s: float = DEADLINE_MARGIN_S,
                 max_pick_attempts: int = MAX_PICK_ATTEMPTS, clock: Callable[[], float] = time.time) -> None:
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
        self.clock = clock
        self.stats = MotionStats()
        self._jobs: deque[PickPlaceJob] = deque()
        self._tails: deque[_Tail] = deque()  # submitted commands, oldest first, until finished
        self._changed = asyncio.Event()  # a job arrived, a command was ACKed or finished, or stop()
        self._watchers: set[asyncio.Task[None]] = set()
        self._runner: asyncio.Task[None] | None = None
        self._closed = False
        self._robot_free_at_s = -math.inf  # when the last place finished (to measure job durations)

    # ---- life cycle -------------------------------------------------------------------------------------

    def start(self) -> None:
        if self._runner is None:
            self._runner = asyncio.get_running_loop().create_task(self._run(), name="motion-queue")

    async def put(self, job: PickPlaceJob) -> None:
        """Queue a job; waits while the arm is more than buffer_time_high_s ahead or max_jobs are queued."""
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
        while self._jobs or self._watchers:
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
        finish_s = self.clock() + self.ahead_s() + self.job_time_s + self.deadline_margin_s
        return finish_s <= job.deadline_s

    async def _run(self) -> None:
        while True:
            while not self._jobs:
                self._changed.clear()
                await self._changed.wait()
            job = self._jobs.popleft()
            self._changed.set()  # room for a producer waiting on max_jobs
            if not self._fits(job):
                self._skip(job, attempt=1)
                continue
            self.stats.submitted += 1
            place = self._submit(job, attempt=1)
            # The next job's deadline check wants the controller's estimate for this one, which comes with
            # the ACK (and waits for a credit when the controller's queue is full: back-pressure too).
            with contextlib.suppress(Exception):
                await place.accepted()

    def _skip(self, job: PickPlaceJob, attempt: int) -> None:
        self.stats.skipped_late += 1
        log.info("motion.job_skipped_late", item_id=job.item_id, job_id=job.job_id, attempt=attempt,
                 deadline_in_s=round(job.deadline_s - self.clock(), 3), ahead_s=round(self.ahead_s(), 3))

    def _submit(self, job: PickPlaceJob, attempt: int) -> MotionHandle:
        tool = place_pose(self.frames, self.grasp, (job.x_belt_mm, job.y_s_mm), 0.0, job.theta_deg, job.count)
        t_submit = self.clock()
        pick = self.robot.submit(Pick())
        self._track(pick)
        place = self.robot.submit(PlaceTrack(tool.x_mm, tool.y_mm, tool.theta_deg, tool.count))
        self._track(place)
        self._spawn(self._watch(job, attempt, pick, place, t_submit))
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
