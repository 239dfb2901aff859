# CiA 406 conveyor encoder driver on python-can (asyncio): node bring-up, unwrapped positions, supervision.
"""CanEncoder: follows a CANopen CiA 406 encoder's TPDO1 position and hands out continuous EncoderSamples.

Receive path (firmware_io.canopen.rx.NodeBus): a can.Notifier reader thread hands each frame to the event
loop (RxListener, call_soon_threadsafe), where `_on_frame` decodes it; frames are sent from the loop thread
(python-can buses allow send and recv from two threads). Nothing here blocks the loop: stopping the notifier
and closing the bus run in the default executor. SDO: firmware_io.canopen.sdo.SdoClient.

Configuration: EncoderConfig (config.py), validated once and frozen.

Bring-up: NMT enter pre-operational -> SDO write 1017h (optional) and 6200h cyclic timer -> SDO read 6002h
total measuring range (unless given) -> NMT start; start() returns once the first position has arrived.

Listen-only (EncoderConfig.listen_only, with measuring_range given): the node is another host's, e.g. the
line's one encoder that the station owning the belt brings up. The driver sends nothing at all (an NMT
pre-operational or an SDO write would stop the positions under the owner, which would re-start the node in
turn): its bring-up only prepares the unwrapping, start() returns at the first position the owner's node
sends (within LISTEN_FIRST_POSITION_TIMEOUT_S), and after a node reset it raises the fault and waits for the
owner to start the node again. Supervision, faults and re-basing are the same. A node's frames reach the
bus in the order it sent them, so a position after its boot-up or pre-operational heartbeat is one the
restarted node sent.

Faults (EncoderFault subclasses in stream.py, re-exported here) are delivered in band: each `samples()`
stream raises the fault at the point of the sample stream where it happened, and can be iterated again
afterwards. Samples on both sides of a fault are still continuous counts, but the positions across the gap
are untrusted (after a node reset or a reconnect they are extrapolated at the last speed, unless the position
value itself continues across the gap, see unwrap.py; logged encoder.count_continued or
encoder.count_extrapolated, counted in stats["rebases_continued"] and stats["rebases"]).
The same faults are counted in `stats`, kept in `recent_faults`, and the conditions still present are in
`active_faults`.

- stale:      no position for stale_periods * cycle_ms; cleared by the next position.
- heartbeat:  no heartbeat for heartbeat_timeout_s; cleared by the next heartbeat.
- node_reset: boot-up heartbeat, or the node left operational on its own; the driver re-runs the bring-up
              (retrying every BRINGUP_RETRY_S; listen-only: waits for the owner's) and re-bases the
              unwrapping so the count does not jump; positions arriving before its NMT start are discarded
              (stats["positions_before_start"]). Cleared by the first position after the restart.
- rx:         the notifier's reader thread died (bus raised in recv), or no frame at all arrived for
              RX_WATCHDOG_TIMEOUT_S of wall length (clock.watchdog_s; a hung reader cannot be told apart
              from a silent bus, and reopening a healthy bus costs only the frames missed meanwhile); the
              bus is re-opened with exponential back-off and the node re-started.

Supervision judges by receive stamps, never by when the loop got to a frame: a frame's time is its
python-can timestamp (the kernel's receive time on socketcan, the sender's on the virtual bus; clock.now_s()
at hand-over if a stamp is implausible, counted in stats["stamps_replaced"]), and a silence is measured
between those stamps and clock.now_s(). While it lasts, frames may still be on their way through the host
(a reader thread that did not get its turn; in the simulation, a node on the same loop that has not yet sent
what fell due), so a live verdict allows RX_LATENCY_ALLOWANCE_S beyond the limit; a supervisor that wakes
more than LATE_TOLERANCE_S late forgets what it saw and gives the receive path CATCH_UP_S to hand over what
it holds (stats["watchdog_deferrals"]; at most MAX_DEFER_S in a row); and a silence is a fault only when two
on-time checks CATCH_UP_S apart both see it. A loop stalled 200 ms with frames queued is therefore not a
stale encoder. A silence that shows in the stamps of the frames themselves is a fault at the limit itself:
raised when positions (heartbeats) resume, and cleared at once.

Malformed frames (wrong DLC, bad SDO, unknown state) and frames on unknown COB-IDs are logged and counted in
`stats`, never fatal.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from typing import Any

import can
import structlog

from firmware_io.canopen import cia301
from firmware_io.canopen.rx import NodeBus
from firmware_io.canopen.sdo import SdoAbortError, SdoClient
from firmware_io.encoder import cia406
from firmware_io.encoder.base import EncoderSample
from firmware_io.encoder.config import EncoderConfig
from firmware_io.encoder.stats import EncoderStats
from firmware_io.encoder.stream import (
    EncoderFaultEvent,
    FaultRecord,
    HeartbeatFault,
    NodeResetFault,
    ReceivePathFault,
    SampleStream,
    StaleEncoderFault,
)
from firmware_io.encoder.unwrap import Unwrapper
from firmware_io.errors import DeviceError, DeviceInitError, DeviceOperationError, FrameError
from firmware_io.runtime import clock
from firmware_io.runtime.tasks import cancel_and_wait, wait_within

__all__ = [
    "CanEncoder", "EncoderConfig", "EncoderFaultEvent", "EncoderStats", "FaultRecord", "HeartbeatFault",
    "NodeResetFault", "ReceivePathFault", "SampleStream", "SdoAbortError", "StaleEncoderFault",
]

log = structlog.get_logger(__name__)

# A receive stamp this far from clock.now_s() at hand-over is not host time (a bus with another time base).
STAMP_AHEAD_MAX_S = 1.0
STAMP_BEHIND_MAX_S = 60.0


class CanEncoder(NodeBus):
    # Timeouts, retries and back-off (s unless noted); class attributes so tests can shrink them (the bus
    # reader's NOTIFIER_POLL_S, NOTIFIER_STOP_TIMEOUT_S and SEND_TIMEOUT_S come with NodeBus).
    LOG_NAME = "encoder"
    SDO_TIMEOUT_S = 0.3  # per SDO request
    SDO_RETRIES = 2  # extra attempts after the first
    FIRST_POSITION_TIMEOUT_S = 1.0  # start(): from NMT start to the first TPDO1
    LISTEN_FIRST_POSITION_TIMEOUT_S = 3.0  # start(), listen-only: the owner may be bringing the node up
    START_BRINGUP_ATTEMPTS = 2  # start(): bring-ups tried if the node reboots during the first one
    BRINGUP_RETRY_S = 0.2  # between failed node re-starts after a reset or reconnect
    RX_WATCHDOG_TIMEOUT_S = 1.0  # no frame of any kind for this long (wall length): receive path dead
    RECONNECT_BACKOFF_INITIAL_S = 0.1
    RECONNECT_BACKOFF_MAX_S = 5.0
    RECONNECT_BACKOFF_FACTOR = 2.0
    SUPERVISION_MAX_SLEEP_S = 0.05  # the supervisor checks the reader thread at least this often
    # wall s a frame may take from its receive stamp to the loop (the reader thread's turn, the loop's) before
    # a silence seen while waiting counts; a silence shown by the stamps themselves counts at the stale limit
    RX_LATENCY_ALLOWANCE_S = 0.1
    LATE_TOLERANCE_S = 0.01  # wall s: a supervisor wake-up later than this means the loop was held up
    CATCH_UP_S = 0.02  # wall s the receive path then gets to hand over what it holds before judging
    MAX_DEFER_S = 1.0  # wall s: judged anyway after deferring this long (a loop that never catches up)
    SAMPLE_STREAM_MAXSIZE = 4096  # per subscriber: about 8 s at the default 2 ms cycle
    RECENT_FAULTS_KEPT = 100

    def __init__(self, config: EncoderConfig | str, interface: str = "virtual", **settings: Any) -> None:
        """config: the validated settings. CanEncoder(channel, interface, node_id=..., ticks_per_mm=..., ...)
        is shorthand for CanEncoder(EncoderConfig(channel, interface, node_id=..., ...))."""
        if isinstance(config, str):
            config = EncoderConfig(config, interface, **settings)
        elif not isinstance(config, EncoderConfig) or settings or interface != "virtual":
            raise TypeError("CanEncoder takes an EncoderConfig, or a channel name and EncoderConfig's "
                            "settings")
        self.config = config
        self.node_id = config.node_id
        self._init_node_bus(config.channel, config.interface, dict(config.bus_kwargs))
        self.measuring_range = config.measuring_range  # read from 6002h at bring-up when not configured
        self._running = False
        self._stopped = False
        self._tasks: set[asyncio.Task[None]] = set()
        self._recovery_task: asyncio.Task[None] | None = None

        self._unwrapper: Unwrapper | None = None
        self._latest: EncoderSample | None = None
        self._first_position = asyncio.Event()
        self._subs: list[SampleStream] = []
        self._node_state: cia301.NmtState | None = None
        self._expect_operational = False  # set once NMT start is sent
        self._operational_confirmed = False  # a position or operational heartbeat seen since NMT start
        self._bringup_invalidated = False  # boot-up seen while a bring-up was running: run it again
        self._initial_bringup_done = False
        # receive stamps (host time, clock.now_s() base) of the last frame, position and heartbeat
        self._last_frame_t_s = 0.0
        self._last_position_t_s: float | None = None
        self._last_heartbeat_t_s = 0.0
        self._reconnect_backoff_s = self.RECONNECT_BACKOFF_INITIAL_S
        self._active_faults: set[str] = set()
        self._suspects: dict[str, float] = {}  # kind -> loop time a silence was first seen (see _confirmed)
        self.recent_faults: deque[FaultRecord] = deque(maxlen=self.RECENT_FAULTS_KEPT)
        self._stats: dict[str, int] = EncoderStats.counters()
        self._sdo = SdoClient(f"encoder node {self.node_id}", self.node_id,
                              lambda request, _what: self._send(self._cob_sdo_request, request), self._stats,
                              log_name=self.LOG_NAME)
        self._handlers = {  # COB-ID -> (kind of frame, handler), see NodeBus._dispatch
            self._cob_tpdo1: ("position", self._on_position),
            self._cob_heartbeat: ("heartbeat", self._on_heartbeat),
            self._cob_sdo_response: ("sdo", self._on_sdo_response),
        }

    # ----------------------------------------------------------------------------------------- public API

    @property
    def latest(self) -> EncoderSample | None:
        return self._latest

    @property
    def position_mm(self) -> float | None:
        return None if self._latest is None else self._latest.count / self.config.ticks_per_mm

    @property
    def node_state(self) -> cia301.NmtState | None:
        """State from the last heartbeat (None before the first)."""
        return self._node_state

    @property
    def active_faults(self) -> frozenset[str]:
        return frozenset(self._active_faults)

    @property
    def stats(self) -> EncoderStats:
        """The counters now, the unwrapping's wraps and re-bases included (a frozen snapshot)."""
        u = self._unwrapper
        unwrap = {} if u is None else {"wraps_forward": u.wraps_forward, "wraps_backward": u.wraps_backward,
                                       "rebases": u.rebases, "rebases_continued": u.rebases_continued}
        return EncoderStats(**self._stats, **unwrap)

    @property
    def last_extrapolated_count(self) -> int | None:
        """The first count after the last re-base by extrapolation (the counts below it were exact)."""
        return None if self._unwrapper is None else self._unwrapper.last_extrapolated_count

    def samples(self, maxsize: int | None = None, *, raise_faults: bool = True) -> SampleStream:
        """A new subscription to the samples from now on (see SampleStream for the overflow policy)."""
        stream = SampleStream(maxsize or self.SAMPLE_STREAM_MAXSIZE, raise_faults, on_drop=self._count_drop,
                              on_close=self._unsubscribe)
        if self._stopped:
            stream._put(None)
        else:
            self._subs.append(stream)
        return stream

    async def start(self) -> None:
        if self._running or self._stopped:
            raise DeviceInitError(f"encoder node {self.node_id}: start() called twice (or after stop())")
        self._loop = asyncio.get_running_loop()
        self._running = True
        try:
            self._open_rx()
            listen = self.config.listen_only
            timeout_s = self.LISTEN_FIRST_POSITION_TIMEOUT_S if listen else self.FIRST_POSITION_TIMEOUT_S
            for attempt in range(1, self.START_BRINGUP_ATTEMPTS + 1):
                self._bringup_invalidated = False
                await self._bring_up()
                try:
                    await wait_within(self._first_position.wait(), timeout_s)
                    break
                except TimeoutError as exc:
                    if self._bringup_invalidated and attempt < self.START_BRINGUP_ATTEMPTS and not listen:
                        continue  # the node rebooted under us and lost the configuration: again
                    node = self._node_state
                    state = "no heartbeat" if node is None else f"its heartbeat says {node.name}"
                    after = ("of listening (listen-only: the host that owns the node has not started it; "
                             f"{state})") if listen else "of NMT start"
                    raise DeviceInitError(
                        f"encoder node {self.node_id} on {self.interface}:{self.channel}: no TPDO1 "
                        f"position (COB-ID 0x{self._cob_tpdo1:03X}) within {timeout_s} s {after}"
                    ) from exc
        except DeviceInitError:
            await self.stop()
            raise
        except DeviceError as exc:
            await self.stop()
            raise DeviceInitError(f"encoder node {self.node_id}: bring-up failed: {exc}") from exc
        except BaseException:
            await self.stop()
            raise
        self._initial_bringup_done = True
        self._last_heartbeat_t_s = max(self._last_heartbeat_t_s, clock.now_s())
        self._spawn(self._supervise())
        log.info("encoder.started", node_id=self.node_id, channel=self.channel, range=self.measuring_range,
                 cycle_ms=self.config.cycle_ms, listen_only=self.config.listen_only)

    async def stop(self) -> None:
        """Stop supervision, close the bus, end every sample stream. Idempotent. The node is left running."""
        if self._stopped:
            return
        self._stopped = True
        self._running = False
        current = asyncio.current_task()
        tasks = [t for t in self._tasks if t is not current]
        await cancel_and_wait(tasks, swallow_errors=True)
        await self._close_rx()
        for stream in list(self._subs):
            stream.close()

    async def sdo_read(self, index: int, subindex: int = 0) -> int:
        """Expedited SDO upload of an unsigned value (<= 4 bytes)."""
        return await self._sdo.read(index, subindex, timeout_s=self.SDO_TIMEOUT_S, retries=self.SDO_RETRIES)

    async def sdo_write(self, index: int, subindex: int, value: int, size: int) -> None:
        """Expedited SDO download of an unsigned value of `size` bytes."""
        await self._sdo.write(index, subindex, value, size, timeout_s=self.SDO_TIMEOUT_S,
                              retries=self.SDO_RETRIES)

    # ------------------------------------------------------------------------------------- bus and reader

    def _open_rx(self) -> None:
        assert self._loop is not None
        self._start_rx(self._loop, lambda why: DeviceInitError(f"encoder node {self.node_id}: {why}"))
        self._last_frame_t_s = clock.now_s()

    def _send(self, cob_id: int, data: bytes) -> None:
        self._send_frame(cob_id, data, self._operation_error)

    def _operation_error(self, why: str) -> DeviceOperationError:
        return DeviceOperationError(f"encoder node {self.node_id}: {why}")

    def _send_nmt(self, command: cia301.NmtCommand) -> None:
        self._send(cia301.NMT_COB_ID, cia301.encode_nmt(command, self.node_id))

    # ------------------------------------------------------------------------------------------- bring-up

    async def _bring_up(self) -> None:
        self._expect_operational = False
        self._operational_confirmed = False
        if self.config.listen_only:  # the owner brings the node up; its positions are taken as they come
            if self._unwrapper is None:
                assert self.measuring_range is not None  # EncoderConfig: listen_only needs measuring_range
                self._unwrapper = Unwrapper(self.measuring_range)
            self._expect_operational = True
            return
        self._stats["bringups"] += 1
        self._send_nmt(cia301.NmtCommand.ENTER_PRE_OPERATIONAL)
        if self.config.heartbeat_producer_ms is not None:
            await self.sdo_write(cia301.OD_PRODUCER_HEARTBEAT_TIME, 0, self.config.heartbeat_producer_ms, 2)
        await self.sdo_write(cia406.OD_CYCLIC_TIMER, 0, self.config.cycle_ms, 2)
        if self.measuring_range is None:
            measuring_range = await self.sdo_read(cia406.OD_TOTAL_MEASURING_RANGE, 0)
            if measuring_range < 2:
                raise DeviceInitError(
                    f"encoder node {self.node_id}: total measuring range 6002h is {measuring_range}, "
                    "need >= 2"
                )
            self.measuring_range = measuring_range
        if self._unwrapper is None:
            self._unwrapper = Unwrapper(self.measuring_range)
        self._expect_operational = True
        self._send_nmt(cia301.NmtCommand.START)

    async def _recover_node(self) -> None:
        """Re-run the bring-up until it succeeds (after a node reset or a reconnect)."""
        while self._running:
            self._bringup_invalidated = False
            try:
                await self._bring_up()
            except DeviceError as exc:
                self._stats["bringup_failures"] += 1
                log.warning("encoder.restart_failed", node_id=self.node_id, error=str(exc))
                await asyncio.sleep(self.BRINGUP_RETRY_S)
                continue
            if not self._bringup_invalidated:
                log.info("encoder.listening" if self.config.listen_only else "encoder.node_restarted",
                         node_id=self.node_id)
                return

    def _start_recovery(self) -> None:
        if self._running and (self._recovery_task is None or self._recovery_task.done()):
            self._recovery_task = self._spawn(self._recover_node())

    def _spawn(self, coro: Any) -> asyncio.Task[None]:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("encoder.task_failed", node_id=self.node_id, error=repr(task.exception()))

    # ------------------------------------------------------------------------------------ frame handling

    def _on_frame(self, msg: can.Message, generation: int) -> None:
        """Called in the event loop for every received frame; never raises."""
        if generation != self._generation or self._loop is None:
            return
        self._last_frame_t_s = max(self._last_frame_t_s, self._stamp(msg))
        self._reconnect_backoff_s = self.RECONNECT_BACKOFF_INITIAL_S
        self._stats["frames"] += 1
        if "rx" in self._active_faults:
            self._clear_fault("rx")
        self._dispatch(msg, self._handlers)

    def _stamp(self, msg: can.Message) -> float:
        """The frame's receive time in host time (see the module doc); sets msg.timestamp to it."""
        now = clock.now_s()
        t = msg.timestamp
        if not (now - clock.watchdog_s(STAMP_BEHIND_MAX_S) <= t <= now + STAMP_AHEAD_MAX_S):  # NaN too
            self._stats["stamps_replaced"] += 1
            msg.timestamp = t = now
        return t

    def _on_sdo_response(self, msg: can.Message) -> None:
        self._sdo.on_response(msg.data)

    def _on_position(self, msg: can.Message) -> None:
        t_s = msg.timestamp  # its receive stamp (_on_frame checked it)
        raw = cia406.decode_position(msg.data)
        unwrapper = self._unwrapper
        if unwrapper is None:
            self._stats["positions_before_range"] += 1
            return
        if not self._expect_operational:
            # Between a detected reset (or a reconnect) and our NMT start, a position can only be a frame sent
            # before the reset that arrived late; using it would spend the re-base on the old position.
            self._stats["positions_before_start"] += 1
            return
        if raw >= unwrapper.measuring_range:
            self._stats["position_out_of_range"] += 1
            raise FrameError(
                f"TPDO1 position {raw} outside the measuring range 0..{unwrapper.measuring_range - 1}"
            )
        rebasing, continued = unwrapper.rebase_pending, unwrapper.rebases_continued
        sample = EncoderSample(t_s=msg.timestamp, count=unwrapper.feed(msg.timestamp, raw))
        if rebasing:
            self._log_rebase(unwrapper, continued=unwrapper.rebases_continued > continued)
        self._stats["positions"] += 1
        previous_t_s = self._last_position_t_s
        self._last_position_t_s = t_s if previous_t_s is None else max(t_s, previous_t_s)
        limit_s = clock.watchdog_s(self.config.stale_timeout_s)
        if previous_t_s is not None and t_s - previous_t_s > limit_s and not self._active_faults:
            # A silence the supervisor did not see while it waited for the receive path: the stamps show it.
            self._raise_fault("stale", f"encoder node {self.node_id}: no position for "
                              f"{t_s - previous_t_s:.3f} s (limit {self.config.stale_timeout_s} s; seen in "
                              "the receive stamps when positions resumed)")
        self._latest = sample
        self._operational_confirmed = True
        for kind in ("stale", "node_reset"):  # positions flow again: the node is back
            if kind in self._active_faults:
                self._clear_fault(kind)
        self._first_position.set()
        for stream in self._subs:
            stream._put(sample)

    def _log_rebase(self, unwrapper: Unwrapper, *, continued: bool) -> None:
        """The first position after a reset or a reconnect: did the count stay exact?"""
        gap_s = round(unwrapper.last_rebase_gap_s, 3)
        if continued:
            log.info("encoder.count_continued", node_id=self.node_id, gap_s=gap_s,
                     note="the position value continued across the gap: the count stays exact")
        else:
            log.warning("encoder.count_extrapolated", node_id=self.node_id, gap_s=gap_s,
                        note="the position value restarted: the count continues from the last speed over the "
                             "gap, an estimate off by however far the belt's travel over it differed, from "
                             "here on")

    def _on_heartbeat(self, msg: can.Message) -> None:
        state = cia301.decode_heartbeat(msg.data)
        self._stats["heartbeats"] += 1
        previous_t_s = self._last_heartbeat_t_s
        self._last_heartbeat_t_s = max(previous_t_s, msg.timestamp)
        limit_s = self.config.heartbeat_timeout_s
        if (limit_s is not None and self._initial_bringup_done and not self._active_faults
                and msg.timestamp - previous_t_s > clock.watchdog_s(limit_s)):
            self._raise_fault("heartbeat", f"encoder node {self.node_id}: no heartbeat for "
                              f"{msg.timestamp - previous_t_s:.3f} s (limit {limit_s} s; seen in the receive "
                              "stamps when heartbeats resumed)")
        if "heartbeat" in self._active_faults:
            self._clear_fault("heartbeat")
        previous, self._node_state = self._node_state, state
        if state is cia301.NmtState.BOOT_UP:
            if not self._initial_bringup_done:
                self._bringup_invalidated = True  # our configuration was lost; start() sees no position
            elif self._recovery_task is not None and not self._recovery_task.done():
                self._bringup_invalidated = True
                if self._unwrapper is not None:
                    self._unwrapper.rebase()
            else:
                self._node_reset("boot-up heartbeat (node reset)")
        elif state is cia301.NmtState.OPERATIONAL:
            if self._expect_operational:
                self._operational_confirmed = True
        elif self._expect_operational and self._operational_confirmed and self._initial_bringup_done:
            was = previous.name if previous is not None else "unknown"
            self._node_reset(f"node left OPERATIONAL on its own ({was} -> {state.name})")

    def _node_reset(self, reason: str) -> None:
        self._operational_confirmed = False
        if self._unwrapper is not None:
            self._unwrapper.rebase()
        if self.config.listen_only:
            # Not ours to restart: the next position is the restarted node's (module doc), the re-base's.
            self._raise_fault("node_reset", f"encoder node {self.node_id}: {reason}; listen-only, waiting "
                              "for the host that owns it to start it again")
            return
        self._expect_operational = False
        self._raise_fault("node_reset", f"encoder node {self.node_id}: {reason}; re-starting it")
        self._start_recovery()

    # --------------------------------------------------------------------------------------------- faults

    def _raise_fault(self, kind: str, message: str) -> None:
        record = FaultRecord(kind, message, clock.now_s(), None if self._latest is None else self._latest.t_s)
        self._stats[f"faults_{kind}"] += 1
        self._active_faults.add(kind)
        self.recent_faults.append(record)
        log.warning("encoder.fault", node_id=self.node_id, kind=kind, message=message)
        for stream in self._subs:
            stream._put(record)

    def _clear_fault(self, kind: str) -> None:
        self._active_faults.discard(kind)
        log.info("encoder.fault_cleared", node_id=self.node_id, kind=kind)

    def _count_drop(self) -> None:
        self._stats["samples_dropped"] += 1

    def _unsubscribe(self, stream: SampleStream) -> None:
        with contextlib.suppress(ValueError):
            self._subs.remove(stream)

    async def _supervise(self) -> None:
        loop = asyncio.get_running_loop()
        wake_mono = loop.time()
        held_since: float | None = None
        while self._running:
            mono = loop.time()
            if mono - wake_mono > clock.watchdog_s(self.LATE_TOLERANCE_S):
                # The loop was held up: what was seen so far proves nothing; let the receive path hand over
                # what it holds, then look again.
                self._suspects.clear()
                held_since = mono if held_since is None else held_since
                if mono - held_since < clock.watchdog_s(self.MAX_DEFER_S):
                    self._stats["watchdog_deferrals"] += 1
                    wake_mono = mono + clock.watchdog_s(self.CATCH_UP_S)
                    await asyncio.sleep(max(0.0, wake_mono - loop.time()))
                    continue
            held_since = None
            wait_s = await self._judge(mono)
            if wait_s is None:
                wake_mono = loop.time()
                continue  # reconnected: judge afresh
            wake_mono = loop.time() + wait_s
            await asyncio.sleep(max(0.0, wake_mono - loop.time()))

    def _confirmed(self, kind: str, overdue: bool, mono: float) -> tuple[bool, float]:
        """A silence is a fault only when seen at two on-time checks CATCH_UP_S apart (the loop ran in
        between, so the receive path, and a simulated node on the same loop, had their turn). Returns
        (fault now, cell s until this kind needs looking at again, inf if not overdue)."""
        if not overdue:
            self._suspects.pop(kind, None)
            return False, math.inf
        since = self._suspects.setdefault(kind, mono)
        left_s = since + clock.watchdog_s(self.CATCH_UP_S) - mono
        if left_s <= 0:
            del self._suspects[kind]
            return True, math.inf
        return False, left_s

    async def _judge(self, mono: float) -> float | None:
        """Check the receive path, the positions and the heartbeats against their receive stamps; returns
        how long (cell s) until the next check is due, or None after a reconnect."""
        now = clock.now_s()
        dead = self._reader_dead()
        # A wall-length guard (clock.watchdog_s): at a time scale k a host stall of L wall seconds is
        # k*L cell seconds without frames, and a stall is not a dead receive path.
        rx_deadline = (self._last_frame_t_s + clock.watchdog_s(self.RX_WATCHDOG_TIMEOUT_S)
                       + self._reconnect_backoff_s)
        silent, wait_rx = self._confirmed("rx", dead is None and now >= rx_deadline, mono)
        if silent:
            dead = f"no frame for {now - self._last_frame_t_s:.3f} s (watchdog)"
        if dead is not None:
            self._suspects.clear()
            await self._reconnect(dead)
            return None
        wait_s = min(self.SUPERVISION_MAX_SLEEP_S, wait_rx, max(0.0, rx_deadline - now))
        if "stale" not in self._active_faults:
            last_s = self._last_position_t_s if self._last_position_t_s is not None else self._last_frame_t_s
            stale_deadline = last_s + clock.watchdog_s(self.config.stale_timeout_s
                                                       + self.RX_LATENCY_ALLOWANCE_S)
            fault, wait_k = self._confirmed("stale", now >= stale_deadline, mono)
            if fault:
                self._raise_fault("stale", f"encoder node {self.node_id}: no position for "
                                  f"{now - last_s:.3f} s (limit {self.config.stale_timeout_s} s)")
            wait_s = min(wait_s, wait_k, max(0.0, stale_deadline - now))
        if self.config.heartbeat_timeout_s is not None and "heartbeat" not in self._active_faults:
            hb_deadline = self._last_heartbeat_t_s + clock.watchdog_s(self.config.heartbeat_timeout_s
                                                                      + self.RX_LATENCY_ALLOWANCE_S)
            fault, wait_k = self._confirmed("heartbeat", now >= hb_deadline, mono)
            if fault:
                self._raise_fault("heartbeat", f"encoder node {self.node_id}: no heartbeat for "
                                  f"{now - self._last_heartbeat_t_s:.3f} s (limit "
                                  f"{self.config.heartbeat_timeout_s} s)")
            wait_s = min(wait_s, wait_k, max(0.0, hb_deadline - now))
        return max(0.0, wait_s)

    async def _reconnect(self, reason: str) -> None:
        self._raise_fault("rx", f"encoder node {self.node_id}: receive path dead ({reason}); reconnecting")
        if self._recovery_task is not None and not self._recovery_task.done():
            self._recovery_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._recovery_task
        self._expect_operational = False
        self._operational_confirmed = False
        if self._unwrapper is not None:
            self._unwrapper.rebase()  # a node reset may have gone unseen while we were deaf
        await self._close_rx()
        while self._running:
            await asyncio.sleep(self._reconnect_backoff_s)
            self._reconnect_backoff_s = min(self._reconnect_backoff_s * self.RECONNECT_BACKOFF_FACTOR,
                                            self.RECONNECT_BACKOFF_MAX_S)
            try:
                self._open_rx()
            except DeviceInitError as exc:
                self._stats["reconnect_failures"] += 1
                log.warning("encoder.reconnect_failed", node_id=self.node_id, error=str(exc),
                            next_try_s=self._reconnect_backoff_s)
                continue
            self._stats["reconnects"] += 1
            log.info("encoder.reconnected", node_id=self.node_id)
            self._start_recovery()
            return
