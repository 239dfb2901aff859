# The daemon's device tasks (acquisition, motion, panel): one run each, raising when its device is lost.
"""Device tasks, each run by the Supervisor (which restarts a failed run with back-off).

AcquisitionTask: a fresh CanEncoder and the camera, the appliance's acquire() between them; item scans go
to a bounded queue. It watches its inputs: no encoder position for encoder_silent_s, or no camera batch for
camera_silent_s, ends the run with a DeviceTaskError (kind "encoder" / "camera"). Every encoder sample also
feeds the BeltTracker (what the planner needs: the count now, the belt speed, when the belt passed a
position).

MotionTask: a connected RobotLink, homed, told the belt direction, and a MotionQueue on it. The link
reconnects by itself; if it stays down for robot_outage_s the run ends (kind "robot"), so the supervisor
opens the port afresh and, when that keeps failing, stops safely. A controller that restarted (a new boot id
after a reconnect) ends the run too: its queue is stopped without waiting (the jobs not finished get their
outcome, none is sent again) and the next run homes the arm and tells it the belt again.

PanelTask: a PanelDriver showing the current indication; its events go to a bounded queue (the newest
win); a panel fault ends the run (kind "panel").

Heartbeats ("acquisition", "motion", "panel") are beaten only while the device is delivering.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from appliance.daemon.devices import DeviceFactory
from appliance.daemon.supervisor import DaemonError, Heartbeats
from appliance.frames import Frames
from appliance.imaging.acquisition import AcquisitionStats, acquire
from appliance.leds import Indication, display_for
from appliance.motion.count_sync import CountSync, CountSyncedRobot, interpolate_count
from appliance.motion.queue import MotionQueue
from appliance.scanfile import Scan
from firmware_io.camera.base import ProfileBatch
from firmware_io.encoder.base import EncoderSample
from firmware_io.encoder.driver import CanEncoder
from firmware_io.errors import DeviceError
from firmware_io.panel.driver import PanelDriver, PanelEvent, PanelEventKind
from firmware_io.robot.base import RobotStatus
from firmware_io.robot.link import RobotLink
from firmware_io.runtime import clock
from firmware_io.runtime.tasks import wait_within

log = structlog.get_logger(__name__)

MONITOR_PERIOD_S = 0.05  # device tasks look at their inputs this often
# A monitor wake-up this much later than due found a loop held up: what the devices sent meanwhile waits
# behind the monitor, so their silence is not judged on that wake-up.
LATE_WAKE_S = 0.1
COUNT_SYNC_WAIT_S = 3.0  # at most this long for the first count-offset reading after the link comes up
TRACKER_KEEP = 4096  # encoder samples kept by the BeltTracker (8 s at a 2 ms cycle)
SPEED_WINDOW_S = 0.2  # belt speed estimated over this much encoder history
PANEL_EVENT_QUEUE = 32
# A button held this long is jammed: a deliberate long press (cell [panel] long_press_s) is released well
# before. It is named once (panel_button_stuck) and its presses are not passed on until it is released.
PANEL_STUCK_S = 5.0
REARM_TIMEOUT_S = 5.0  # a re-arm request must be served by a running acquisition within this
MAX_NOT_SCANNED_MM = 20_000.0  # a longer span between two runs means the count was re-based: not reported


class DeviceTaskError(DaemonError):
    """A device task lost its device; kind names the device ("encoder", "camera", "robot", "panel")."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class DeviceTimeouts:
    """How long a device may be silent before its task gives up (tests shrink these)."""

    encoder_silent_s: float = 1.0
    camera_silent_s: float = 2.0
    robot_outage_s: float = 5.0


# ---- belt tracking ---------------------------------------------------------------------------------------


class BeltTracker:
    """Recent encoder samples: the count now, the belt speed, and when the belt reached a position."""

    def __init__(self, ticks_per_mm: float) -> None:
        self.ticks_per_mm = float(ticks_per_mm)
        self._samples: deque[tuple[float, int]] = deque(maxlen=TRACKER_KEEP)

    def push(self, t_s: float, count: int) -> None:
        self._samples.append((t_s, count))

    @property
    def latest(self) -> tuple[float, int] | None:
        return self._samples[-1] if self._samples else None

    def speed_mm_s(self) -> float:
        """Encoder mm/s over the last SPEED_WINDOW_S (0 when unknown)."""
        if len(self._samples) < 2:
            return 0.0
        t1, c1 = self._samples[-1]
        t0, c0 = self._samples[0]
        for t, c in reversed(self._samples):
            t0, c0 = t, c
            if t1 - t >= SPEED_WINDOW_S:
                break
        if t1 <= t0:
            return 0.0
        return (c1 - c0) / self.ticks_per_mm / (t1 - t0)

    def count_at(self, t_s: float) -> tuple[float, float] | None:
        """(count, ticks/s) at host time t_s from the kept samples (None: not covered; count_sync.py)."""
        return interpolate_count(self._samples, t_s)

    def time_at_mm(self, p_mm: float) -> float | None:
        """Host time at which the belt first reached p_mm within the kept history (None: not in it)."""
        target = p_mm * self.ticks_per_mm
        prev: tuple[float, int] | None = None
        for t_s, count in self._samples:
            if count >= target:
                if prev is None:
                    return None  # already past it before the history starts
                (t0, c0), (t1, c1) = prev, (t_s, count)
                return t0 + (t1 - t0) * ((target - c0) / (c1 - c0) if c1 != c0 else 1.0)
            prev = (t_s, count)
        return None


# ---- acquisition -----------------------------------------------------------------------------------------


class AcquisitionTask:
    def __init__(self, devices: DeviceFactory, scans: asyncio.Queue[Scan], heartbeats: Heartbeats,
                 tracker: BeltTracker, *, timeouts: DeviceTimeouts, stats: AcquisitionStats | None = None,
                 on_scan_time: Callable[[Scan, float], None] | None = None) -> None:
        self.devices = devices
        self.scans = scans
        self.heartbeats = heartbeats
        self.tracker = tracker
        self.timeouts = timeouts
        self.stats = stats or AcquisitionStats()
        self._last_enc_t_s = -math.inf  # the newest encoder sample's own time (clock.now_s base)
        self._last_batch_s = -math.inf
        self._rearm: asyncio.Future[None] | None = None
        self._stream = None
        self.runs = 0
        self.rearms = 0
        self.late_checks_skipped = 0  # silence checks skipped because the monitor woke late
        # Belt not scanned across a failed run: from the end of the last item scan handed on (else the first
        # row position of that run) to where the next run's first profiles are.
        self.on_not_scanned: Callable[[float, float, str], None] | None = None
        self.spans_not_scanned = 0
        self.items_numbered = 0  # the highest item index handed on (unique across acquisition runs)
        self.mm_not_scanned = 0.0
        self._scanned_to_mm: float | None = None
        self._run_first_mm: float | None = None
        self._gap_from_mm: float | None = None  # set while a new run has not yet seen its first batch
        self._gap_reason = ""
        self._ended_reason = ""  # why the previous run ended
        self._encoder: CanEncoder | None = None  # the latest run's encoder driver (for its counters)

    async def rearm(self) -> None:
        """Restart the acquisition on the running devices, so belt positions already scanned are scanned
        again (after the belt carried something back upstream; acquisition emits a position only once)."""
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._rearm = fut
        try:
            await wait_within(asyncio.shield(fut), REARM_TIMEOUT_S)
        except TimeoutError:
            raise DeviceTaskError("camera", f"acquisition not re-armed within {REARM_TIMEOUT_S:g} s") \
                from None

    def _start(self, encoder, camera) -> asyncio.Task:
        if self._stream is not None:
            self._stream.close()  # the previous run's subscription
        self._stream = encoder.samples(raise_faults=False)
        return asyncio.get_running_loop().create_task(
            acquire(self._encoder_tap(self._stream),
                    self._camera_tap(camera.batches()), camera.geometry, _ScanTap(self),  # type: ignore[arg-type]
                    ticks_per_mm=self.devices.cell.encoder.ticks_per_mm, stats=self.stats),
            name="acquisition.acquire")

    async def _encoder_tap(self, samples: AsyncIterator[EncoderSample]) -> AsyncIterator[EncoderSample]:
        async for s in samples:
            self._last_enc_t_s = max(self._last_enc_t_s, s.t_s)
            self.tracker.push(s.t_s, s.count)
            yield s

    async def _camera_tap(self, batches: AsyncIterator[ProfileBatch]) -> AsyncIterator[ProfileBatch]:
        async for b in batches:
            self._last_batch_s = clock.monotonic_s()
            if self._run_first_mm is None or self._gap_from_mm is not None:
                self._first_batch()
            yield b

    def _belt_mm(self) -> float | None:
        latest = self.tracker.latest
        return None if latest is None else latest[1] / self.tracker.ticks_per_mm

    def _first_batch(self) -> None:
        """The run's first camera batch: where its rows start; the span no run scanned, when one ended."""
        here_mm = self._belt_mm()
        if here_mm is None:
            return
        if self._run_first_mm is None:
            self._run_first_mm = here_mm
        from_mm, self._gap_from_mm = self._gap_from_mm, None
        if from_mm is None or not 0.0 < here_mm - from_mm <= MAX_NOT_SCANNED_MM:
            return  # nothing passed unscanned, or the count was re-based meanwhile (no common base)
        self.spans_not_scanned += 1
        self.mm_not_scanned += here_mm - from_mm
        log.error("acquisition.not_scanned", from_mm=round(from_mm, 1), to_mm=round(here_mm, 1),
                  length_mm=round(here_mm - from_mm, 1), reason=self._gap_reason,
                  spans=self.spans_not_scanned,
                  action="whatever lay on this span passed the laser without a whole scan: it is not "
                         "assembled (diverted at the reject gate where the cell has one)")
        if self.on_not_scanned is not None:
            try:
                self.on_not_scanned(from_mm, here_mm, self._gap_reason)
            except Exception as exc:  # the daemon's reaction must not stop the acquisition
                log.error("acquisition.not_scanned_hook_failed", error=repr(exc))

    def scan_handed_on(self, scan: Scan) -> None:
        end_mm = float(scan.meta.get("belt_x0_mm", 0.0)) + scan.shape[0] * scan.x_pitch_mm
        self._scanned_to_mm = end_mm if self._scanned_to_mm is None else max(self._scanned_to_mm, end_mm)

    @property
    def encoder_stats(self) -> dict[str, int]:
        """The latest run's encoder driver counters (faults, reconnects, count re-bases); {} before a run."""
        return {} if self._encoder is None else self._encoder.stats

    @property
    def last_extrapolated_count(self) -> int | None:
        """The latest run's first count after its encoder driver's last extrapolated re-base (None: none)."""
        return None if self._encoder is None else self._encoder.last_extrapolated_count

    async def run(self) -> None:
        self.runs += 1
        if self.runs > 1 and self._run_first_mm is not None:
            # The previous run failed (or was restarted): what it did not hand on as a whole scan and what
            # passed before this run's first profiles was not scanned (reported at this run's first batch).
            starts = [x for x in (self._scanned_to_mm, self._run_first_mm) if x is not None]
            self._gap_from_mm = max(starts)
            self._gap_reason = self._ended_reason or "the acquisition restarted"
        self._run_first_mm = None
        encoder = self.devices.encoder()
        self._encoder = encoder
        camera = self.devices.camera()
        acq: asyncio.Task | None = None
        try:
            try:
                await encoder.start()
            except DeviceError as exc:
                raise DeviceTaskError("encoder", f"encoder did not start: {exc}") from exc
            try:
                await camera.start()
            except DeviceError as exc:
                raise DeviceTaskError("camera", f"camera did not start: {exc}") from exc
            self._last_batch_s = clock.monotonic_s()
            self._last_enc_t_s = clock.now_s()
            acq = self._start(encoder, camera)
            log.info("daemon.acquisition_started", run=self.runs)
            while True:
                due_s = clock.monotonic_s() + MONITOR_PERIOD_S
                await asyncio.sleep(MONITOR_PERIOD_S)
                late = clock.monotonic_s() - due_s > clock.watchdog_s(LATE_WAKE_S)
                if self._rearm is not None:
                    fut, self._rearm = self._rearm, None
                    acq.cancel()
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await acq
                    acq = self._start(encoder, camera)
                    self.rearms += 1
                    if not fut.done():
                        fut.set_result(None)
                if acq.done():
                    exc = acq.exception()
                    if exc is not None:
                        raise DeviceTaskError("camera", f"acquisition stopped: {exc}") from exc
                    raise DeviceTaskError("camera", "the camera stream ended")
                if late:
                    self.late_checks_skipped += 1
                    continue
                enc_silent_s = clock.now_s() - self._last_enc_t_s
                cam_silent_s = clock.monotonic_s() - self._last_batch_s
                if enc_silent_s > clock.watchdog_s(self.timeouts.encoder_silent_s):
                    raise DeviceTaskError("encoder", f"no encoder position for {enc_silent_s:.1f} s "
                                          f"(faults: {sorted(encoder.active_faults)})")
                if cam_silent_s > clock.watchdog_s(self.timeouts.camera_silent_s):
                    raise DeviceTaskError("camera", f"no camera profiles for {cam_silent_s:.1f} s")
                self.heartbeats.beat("acquisition")
        except BaseException as exc:
            self._ended_reason = f"the acquisition run ended: {exc}" if str(exc) else \
                f"the acquisition run ended ({type(exc).__name__})"
            raise
        finally:
            self.heartbeats.forget("acquisition")
            if acq is not None:
                acq.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await acq
            if self._stream is not None:
                self._stream.close()
                self._stream = None
            with contextlib.suppress(Exception):
                await camera.stop()
            with contextlib.suppress(Exception):
                await encoder.stop()


class _ScanTap:
    """The acquisition's output as acquire() sees it: numbers each item scan for the daemon's life and notes
    where it ends. acquire() numbers the items of its own run from 1; a restarted run (camera or encoder
    lost) would reuse the numbers its jobs and production records go by, so its numbers continue past
    the highest one handed on before."""

    def __init__(self, task: AcquisitionTask) -> None:
        self._task = task
        self._base = task.items_numbered  # this acquire() run's items come after every earlier one

    async def put(self, scan: Scan) -> None:
        task = self._task
        own = scan.meta.get("item_index")
        if isinstance(own, (int, np.integer)):
            scan.meta["item_index"] = index = self._base + int(own)
            task.items_numbered = max(task.items_numbered, index)
        await task.scans.put(scan)
        task.scan_handed_on(scan)


# ---- motion ----------------------------------------------------------------------------------------------


class MotionTask:
    """Owns the robot link and the motion queue of the current run (None between runs)."""

    def __init__(self, devices: DeviceFactory, heartbeats: Heartbeats, frames: Callable[[], Frames], *,
                 timeouts: DeviceTimeouts, grasp: Callable[[], object | None] = lambda: None,
                 grasps: Callable[[], Mapping[str, Any]] = dict,
                 count_sync: CountSync | None = None) -> None:
        self.devices = devices
        self.heartbeats = heartbeats
        self.frames = frames
        self.grasp = grasp
        self.grasps = grasps  # every component kind's grasp (several dispensers)
        self.timeouts = timeouts
        self.count_sync = count_sync
        self.link: RobotLink | None = None
        # What the queue and the procedures drive: the link in the host's encoder counts (count_sync.py).
        self.robot: CountSyncedRobot | RobotLink | None = None
        self.queue: MotionQueue | None = None
        self.ready = asyncio.Event()  # link up, arm homed, queue running
        self._pong_boot_id: str | None = None  # the boot id the controller's latest PONG gave
        self.runs = 0
        self.finished_stats: list[dict[str, int]] = []

    async def run(self) -> None:
        self.runs += 1
        try:
            link = await self.devices.robot()
        except DeviceError as exc:
            raise DeviceTaskError("robot", f"robot link did not open: {exc}") from exc
        self.link = link
        self._pong_boot_id = None
        listeners = getattr(link, "count_listeners", None)
        if listeners is not None:
            listeners.append(self._note_boot)  # the boot id of every PONG with a count
        robot = link if self.count_sync is None else CountSyncedRobot(link, self.count_sync)
        try:
            try:
                status = await robot.status()
                if not status.homed:
                    await link.home()
                await self.configure_belt()
            except DeviceError as exc:
                raise DeviceTaskError("robot", f"robot set-up failed: {exc}") from exc
            await self._await_count_sync(status)
            self.robot = robot
            self.queue = MotionQueue(robot, self.frames(), grasp=self.grasp(),  # type: ignore[arg-type]
                                     grasps=self.grasps())
            self.queue.start()
            self.ready.set()
            boot_id = link.boot_id
            log.info("daemon.motion_started", run=self.runs, boot_id=boot_id)
            down_since: float | None = None
            while True:
                await asyncio.sleep(MONITOR_PERIOD_S)
                now = clock.monotonic_s()
                booted = self._new_boot(link, boot_id)
                if booted is not None:
                    # The controller restarted: unhomed, its belt settings and queue forgotten. This run's
                    # queue ends (every job not finished gets its outcome, none is sent again) and the next
                    # run, on a fresh link, homes the arm and resynchronises.
                    raise DeviceTaskError("robot", f"robot controller restarted (boot {boot_id} -> "
                                          f"{booted}): re-homing and resynchronising")
                if link.connected:
                    down_since = None
                    self.heartbeats.beat("motion")
                    continue
                down_since = now if down_since is None else down_since
                if now - down_since > clock.watchdog_s(self.timeouts.robot_outage_s):
                    raise DeviceTaskError("robot", f"robot link down for {now - down_since:.1f} s "
                                          f"(port {self.devices.robot_port})")
        finally:
            self.ready.clear()
            self.heartbeats.forget("motion")
            await self._close(finish_current=False)

    def _new_boot(self, link: RobotLink, boot_id: str | None) -> str | None:
        """The controller's boot id when it is no longer ``boot_id`` (from the link's handshake after a
        reconnect, or from a PONG on a line that never dropped), else None."""
        if link.boot_id != boot_id:
            return link.boot_id
        seen = self._pong_boot_id
        return seen if seen is not None and seen != boot_id else None

    def _note_boot(self, reading: Any) -> None:
        self._pong_boot_id = getattr(reading, "boot_id", None)

    async def _await_count_sync(self, status: RobotStatus) -> None:
        """Until the first PONG has given the counts' offset (a heartbeat period), so that the first place
        is not refused; bounded: without an encoder the sync cannot come, and a place then says why."""
        sync = self.count_sync
        if sync is None or status.count is None:
            return
        limit_s = clock.monotonic_s() + clock.watchdog_s(COUNT_SYNC_WAIT_S)
        while sync.offset is None and clock.monotonic_s() < limit_s:
            await asyncio.sleep(0.05)
        if sync.offset is None:
            log.warning("daemon.count_sync_pending", reason=sync.reset_reason,
                        note="placing is refused until the robot's and the host's counts are synchronised")

    async def configure_belt(self) -> None:
        """Tell the controller the belt direction and scale of the current frames."""
        if self.link is None:
            return
        dir_deg, tpm = self.frames().set_belt_args()
        await self.link.set_belt(dir_deg, tpm)

    def replace_frames(self) -> None:
        """New calibration: the queue plans with the new frames and grasp from its next job on."""
        if self.queue is not None:
            self.queue.frames = self.frames()
            g = self.grasp()
            if g is not None:
                self.queue.grasp = g  # type: ignore[assignment]
            self.queue.grasps = dict(self.grasps())

    async def finish(self) -> None:
        """SIGTERM: no new jobs, wait for the motions in hand, close the link (the run then ends)."""
        await self._close(finish_current=True)

    async def _close(self, *, finish_current: bool) -> None:
        queue, self.queue = self.queue, None
        if queue is not None:
            with contextlib.suppress(Exception):
                stats = await queue.stop(finish_current=finish_current)
                self.finished_stats.append(stats.as_dict())
        link, self.link = self.link, None
        robot, self.robot = self.robot, None
        if link is not None:
            with contextlib.suppress(Exception):
                await (link if robot is None else robot).close()


# ---- panel -----------------------------------------------------------------------------------------------


class PanelTask:
    def __init__(self, devices: DeviceFactory, heartbeats: Heartbeats,
                 indication: Callable[[], Indication]) -> None:
        self.devices = devices
        self.heartbeats = heartbeats
        self.indication = indication
        self.driver: PanelDriver | None = None
        self.events: asyncio.Queue[PanelEvent] = asyncio.Queue(PANEL_EVENT_QUEUE)
        self.runs = 0
        self.stuck_s = PANEL_STUCK_S
        # Called once per jam with the button and how long it has been held (the daemon cancels a teaching
        # session the jam started, so assembly goes on).
        self.on_stuck: Callable[[Any, float], None] | None = None
        self._held: dict[Any, float] = {}  # button -> host time of its press (the event's)
        self.stuck: set[Any] = set()  # buttons named stuck, until released

    def show(self, indication: Indication) -> None:
        if self.driver is not None and self.driver.fault is None:
            self.driver.set_leds(display_for(indication))

    def _track(self, event: PanelEvent) -> bool:
        """Note presses and releases; False for an event of a button named stuck (not passed on)."""
        button = event.button
        if event.kind is PanelEventKind.PRESS:
            self._held[button] = event.t_s
        elif event.kind in (PanelEventKind.SHORT_RELEASE, PanelEventKind.LONG_RELEASE):
            self._held.pop(button, None)
            if button in self.stuck:
                self.stuck.discard(button)
                log.warning("panel_button_released", button=getattr(button, "name", str(button)),
                            held_s=round(event.duration_s, 2), note="it was named stuck; presses count again")
                return False
        return button not in self.stuck

    def _check_stuck(self) -> None:
        now = clock.now_s()
        for button, t_press_s in list(self._held.items()):
            held_s = now - t_press_s
            if button in self.stuck or held_s < self.stuck_s:
                continue
            self.stuck.add(button)
            log.error("panel_button_stuck", button=getattr(button, "name", str(button)),
                      held_s=round(held_s, 2), limit_s=self.stuck_s,
                      action="its presses are ignored until it is released; a teaching session it started "
                             "is cancelled")
            if self.on_stuck is not None:
                try:
                    self.on_stuck(button, held_s)
                except Exception as exc:  # the daemon's reaction must not take the panel down
                    log.error("panel_stuck_hook_failed", error=repr(exc))

    def _put(self, event: PanelEvent) -> None:
        if self.events.full():  # overflow: the oldest press is the least relevant
            self.events.get_nowait()
        self.events.put_nowait(event)

    async def run(self) -> None:
        self.runs += 1
        try:
            driver = self.devices.panel()
            await driver.start()
        except DeviceError as exc:
            raise DeviceTaskError("panel", f"panel did not start: {exc}") from exc
        self.driver = driver
        self._held.clear()  # a new run: the node's contacts are read afresh
        self.stuck.clear()
        try:
            self.show(self.indication())
            while True:
                try:
                    event = await driver.next_event(MONITOR_PERIOD_S * 4)
                except TimeoutError:
                    event = None
                if driver.fault is not None:
                    raise DeviceTaskError("panel", f"panel lost: {driver.fault}")
                if event is not None:
                    if event.kind is PanelEventKind.FAULT:
                        raise DeviceTaskError("panel", f"panel lost: {event.detail}")
                    if self._track(event):
                        self._put(event)
                self._check_stuck()
                self.heartbeats.beat("panel")
        finally:
            self.driver = None
            self.heartbeats.forget("panel")
            with contextlib.suppress(Exception):
                await driver.stop()
