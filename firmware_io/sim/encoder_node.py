# Simulated CiA 406 conveyor encoder node on python-can's virtual bus, driven by the belt; injects faults.
"""SimEncoderNode: a CANopen node that measures a simulated belt and talks like a CiA 406 encoder.

It runs as an asyncio task in real time (clock.now_s()): NMT slave (operational only after NMT start; boot-up
heartbeat at power-on and after a reset), expedited SDO server for 1017h, 6002h, 6004h and 6200h, TPDO1 with
the position value every cyclic-timer period while operational, and a periodic heartbeat. A TPDO1 carries
the belt position at the instant it is sent, and is stamped with that instant (the bus keeps the sender's
timestamps), so tests can compare against the belt's truth exactly.

The position value is round(p_mm * ticks_per_mm) - offset, modulo the total measuring range; the offset is 0
at power-on and, after a reset that does not keep the position (an incremental encoder), makes the value
restart at 0.

Faults: random TPDO loss (loss_probability) and explicit bursts (lose_next), a silent period (silence),
wrong DLC TPDOs (send_wrong_dlc), garbage frames on unknown COB-IDs (send_garbage), any raw frame
(send_frame), and a node reset (reset).

Cost. A real node's timer is never late, but the simulated one is an asyncio task: a wake-up per 2 ms cycle is
500 wake-ups per simulated second, and under a time scale k (firmware_io.clock) the loop would have to wake
every 2/k ms of wall time, which it cannot. So the node wakes at most every BURST_WALL_S of wall time and then
sends every TPDO1 that fell due since the last wake-up, each stamped with its own due instant and carrying
the belt position at that instant (one vectorised belt query per burst): the frames on the bus are the ones a
punctual node would have sent, only handed over together (as a USB CAN adapter hands frames over per USB
frame). At scale 1 BURST_WALL_S equals the default cycle, so nothing is bunched. Only a task late by more
than MAX_CATCH_UP_S (a stalled process) re-aligns its schedule to now, sending one frame, as a node
restarted by its watchdog would.

Across processes (interface "udp_multicast", the plant in its own process) the receiver stamps each frame on
arrival, as SocketCAN does on a real bus, so the sender's stamp is lost: there a TPDO1 carries the belt
position at the instant it is actually handed to the bus, like a real encoder that latches on transmission.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Protocol

import can
import numpy as np
import structlog

from firmware_io import clock
from firmware_io.encoder import cia406
from firmware_io.errors import FrameError
from firmware_io.sim.belt import Belt

log = structlog.get_logger(__name__)

RX_POLL_S = 0.002  # how often the node looks at its receive queue when it has nothing to send
BURST_WALL_S = 0.002  # wall seconds: the task wakes at most this often (frames due meanwhile go together)
MAX_CATCH_UP_S = 1.0  # wall s: a task later than this re-aligns its TPDO1 schedule instead of sending
#                       what it missed (a suspended process; shorter host stalls lose no frame)
BOOT_TIME_S = 0.01  # from a reset to the boot-up message
INITIALISING = None  # node state while booting: it sends nothing


class BeltLike(Protocol):
    def position_mm(self, t_s: float) -> float: ...


class _Frame(can.Message):
    """A frame whose copy is cheap: python-can's virtual bus deep-copies every sent frame once per receiver,
    and can.Message.__deepcopy__ copies its data bytearray through copy's generic reduce protocol, the
    dearest part of sending on the simulated bus. The receivers get the same plain can.Message copy."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, object] | None) -> can.Message:
        return can.Message(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                           is_extended_id=self.is_extended_id, is_remote_frame=self.is_remote_frame,
                           is_error_frame=self.is_error_frame, channel=self.channel, dlc=self.dlc,
                           data=bytearray(self.data), is_fd=self.is_fd, is_rx=self.is_rx,
                           bitrate_switch=self.bitrate_switch,
                           error_state_indicator=self.error_state_indicator)


class SimEncoderNode:
    def __init__(
        self,
        belt: BeltLike,
        channel: str,
        *,
        node_id: int,
        ticks_per_mm: float = 40.0,
        measuring_range: int = 2**24,
        cycle_ms: int = 2,
        heartbeat_ms: int = 100,
        seed: int = 0,
        interface: str = "virtual",
        loss_probability: float = 0.0,
        reset_keeps_position: bool = False,
    ) -> None:
        self.node_id = cia406.check_node_id(node_id)
        if not 2 <= measuring_range <= 1 << 32:
            raise ValueError(f"measuring_range must be 2..2**32, got {measuring_range}")
        if not 0 <= cycle_ms <= 0xFFFF or not 0 <= heartbeat_ms <= 0xFFFF:
            raise ValueError(f"cycle_ms and heartbeat_ms must be 0..65535, got {cycle_ms}, {heartbeat_ms}")
        if not 0.0 <= loss_probability <= 1.0:
            raise ValueError(f"loss_probability must be 0..1, got {loss_probability}")
        self.belt = belt
        self.channel = channel
        self.interface = interface
        self.stamps_kept = interface == "virtual"  # only python-can's in-process bus keeps sender stamps
        self.ticks_per_mm = float(ticks_per_mm)
        self.measuring_range = measuring_range
        self.default_cycle_ms = cycle_ms  # power-on values, restored by a reset
        self.default_heartbeat_ms = heartbeat_ms
        self.loss_probability = loss_probability
        self.reset_keeps_position = reset_keeps_position
        self.cycle_ms = cycle_ms
        self.heartbeat_ms = heartbeat_ms
        self._rng = np.random.default_rng(seed)
        self._bus: can.BusABC | None = None
        self._task: asyncio.Task[None] | None = None
        self.state: cia406.NmtState | None = INITIALISING
        self._offset_ticks = 0
        self._boot_at_s: float | None = None
        self._next_pdo_s = 0.0
        self._next_hb_s = 0.0
        self._lose_next = 0
        self._wrong_dlc_next: list[int] = []
        self._silent_until_s = 0.0
        self._silence_keeps_heartbeat = False
        self.stats: dict[str, int] = dict.fromkeys(
            ("tpdo_sent", "tpdo_lost", "tpdo_wrong_dlc", "heartbeats_sent", "sdo_answered", "sdo_aborted",
             "nmt_received", "resets", "rx_malformed", "garbage_sent", "silenced_frames", "tpdo_realigned"),
            0,
        )

    # ------------------------------------------------------------------------------------- truth helpers

    def true_count_at(self, t_s: float) -> int:
        """Unwrapped ticks the belt position corresponds to (no reset offset, no wrap)."""
        return round(float(self.belt.position_mm(t_s)) * self.ticks_per_mm)

    def raw_count_at(self, t_s: float) -> int:
        """The position value 6004h the node reports at t_s."""
        return (self.true_count_at(t_s) - self._offset_ticks) % self.measuring_range

    # ---------------------------------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Power on: open the bus and boot (boot-up heartbeat, then pre-operational)."""
        if self._task is not None:
            raise RuntimeError(f"sim encoder node {self.node_id} already started")
        self._bus = can.Bus(channel=self.channel, interface=self.interface, preserve_timestamps=True)
        self._boot(clock.now_s())  # at once, so a host started right after finds the node pre-operational
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"sim-encoder-{self.node_id}")

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        self.state = INITIALISING

    # ---------------------------------------------------------------------------------- fault injection

    def lose_next(self, n_frames: int) -> None:
        """Drop the next n TPDO1 frames (a burst)."""
        self._lose_next += n_frames

    def silence(self, duration_s: float, *, heartbeats: bool = False) -> None:
        """Transmit nothing for duration_s from now (heartbeats=True: only the TPDO1 stops)."""
        self._silent_until_s = clock.now_s() + duration_s
        self._silence_keeps_heartbeat = heartbeats

    def send_wrong_dlc(self, n_frames: int = 1, dlc: int = 3) -> None:
        """Send the next n TPDO1 frames with `dlc` bytes instead of 4."""
        if not 0 <= dlc <= 8 or dlc == cia406.POSITION_DLC:
            raise ValueError(f"wrong DLC must be 0..8 and not {cia406.POSITION_DLC}, got {dlc}")
        self._wrong_dlc_next.extend([dlc] * n_frames)

    def send_garbage(self, n_frames: int = 1) -> None:
        """Send n frames with random data on random COB-IDs that no part of this node's protocol uses."""
        own = {cia406.NMT_COB_ID, cia406.tpdo1_cob_id(self.node_id), cia406.heartbeat_cob_id(self.node_id),
               cia406.sdo_request_cob_id(self.node_id), cia406.sdo_response_cob_id(self.node_id)}
        for _ in range(n_frames):
            cob_id = int(self._rng.integers(1, 0x800))
            while cob_id in own:
                cob_id = int(self._rng.integers(1, 0x800))
            data = self._rng.integers(0, 256, int(self._rng.integers(0, 9))).astype(np.uint8).tobytes()
            self.send_frame(cob_id, data)
            self.stats["garbage_sent"] += 1

    def send_frame(self, cob_id: int, data: bytes) -> None:
        """Put any frame on the bus now (for malformed-frame tests)."""
        self._tx(cob_id, data, clock.now_s(), force=True)

    def reset(self, *, keep_position: bool | None = None) -> None:
        """Node reset: silent while booting, then boot-up heartbeat and pre-operational with power-on
        settings. keep_position False (default: reset_keeps_position) makes the position value restart
        at 0."""
        now = clock.now_s()
        keep = self.reset_keeps_position if keep_position is None else keep_position
        if not keep:
            self._offset_ticks = self.true_count_at(now)
        self.state = INITIALISING
        self.cycle_ms = self.default_cycle_ms
        self.heartbeat_ms = self.default_heartbeat_ms
        self._boot_at_s = now + BOOT_TIME_S
        self.stats["resets"] += 1
        log.info("sim_encoder.reset", node_id=self.node_id, keep_position=keep)

    # ----------------------------------------------------------------------------------------- main loop

    async def _run(self) -> None:
        while True:
            now = clock.now_s()
            self._drain_rx(now)
            if self._boot_at_s is not None and now >= self._boot_at_s:
                self._boot(now)
            wake = now + RX_POLL_S
            if self.state is cia406.NmtState.OPERATIONAL and self.cycle_ms > 0:
                if now >= self._next_pdo_s:
                    self._send_due_tpdos(now)
                wake = min(wake, self._next_pdo_s)
            if self.state is not INITIALISING and self.heartbeat_ms > 0:
                if now >= self._next_hb_s:
                    self._tx(cia406.heartbeat_cob_id(self.node_id), cia406.encode_heartbeat(self.state), now,
                             heartbeat=True)
                    self.stats["heartbeats_sent"] += 1
                    self._next_hb_s = _next_deadline(self._next_hb_s, self.heartbeat_ms / 1000.0, now)
                wake = min(wake, self._next_hb_s)
            if self._boot_at_s is not None:
                wake = min(wake, self._boot_at_s)
            now = clock.now_s()
            await asyncio.sleep(max(wake - now, BURST_WALL_S * clock.time_scale(), 0.0))

    def _send_due_tpdos(self, now: float) -> None:
        """Every TPDO1 due at or before now, each at its own due instant (see the module docstring)."""
        period_s = self.cycle_ms / 1000.0
        if now - self._next_pdo_s > clock.watchdog_s(MAX_CATCH_UP_S):  # a host stall: wall time
            self.stats["tpdo_realigned"] += 1
            self._next_pdo_s = now
        n = int((now - self._next_pdo_s) / period_s) + 1
        due_s = self._next_pdo_s + period_s * np.arange(n)
        due_s = due_s[due_s <= now]  # rounding of the division
        if due_s.size == 0:
            due_s = np.array([self._next_pdo_s])
        if not self.stamps_kept:  # stamped on arrival: latch the position when it is sent
            p_now_mm = float(self.belt.position_mm(clock.now_s()))
            p_mm = [p_now_mm] * int(due_s.size)
        elif due_s.size > 1 and isinstance(self.belt, Belt):  # one query for the burst
            p_mm = np.asarray(self.belt.position_mm(due_s), np.float64).tolist()
        else:  # any BeltLike: one scalar query per frame
            p_mm = [float(self.belt.position_mm(t)) for t in due_s.tolist()]
        for t_s, mm in zip(due_s.tolist(), p_mm, strict=True):
            self._send_tpdo(t_s, (round(mm * self.ticks_per_mm) - self._offset_ticks) % self.measuring_range)
        self._next_pdo_s = float(due_s[-1]) + period_s

    def _boot(self, now: float) -> None:
        self._boot_at_s = None
        self._tx(cia406.heartbeat_cob_id(self.node_id), cia406.encode_heartbeat(cia406.NmtState.BOOT_UP), now,
                 heartbeat=True)
        self.state = cia406.NmtState.PRE_OPERATIONAL
        self._next_hb_s = now + self.heartbeat_ms / 1000.0

    def _send_tpdo(self, now: float, raw: int) -> None:
        if self._lose_next > 0 or (self.loss_probability > 0 and self._rng.random() < self.loss_probability):
            self._lose_next = max(0, self._lose_next - 1)
            self.stats["tpdo_lost"] += 1
            return
        data = cia406.encode_position(raw)
        if self._wrong_dlc_next:
            dlc = self._wrong_dlc_next.pop(0)
            data = data[:dlc] if dlc < len(data) else data.ljust(dlc, b"\x00")
            self.stats["tpdo_wrong_dlc"] += 1
        if self._tx(cia406.tpdo1_cob_id(self.node_id), data, now):
            self.stats["tpdo_sent"] += 1

    def _tx(self, cob_id: int, data: bytes, t_s: float, *, heartbeat: bool = False,
            force: bool = False) -> bool:
        bus = self._bus
        if bus is None:
            return False
        silent = t_s < self._silent_until_s and not (heartbeat and self._silence_keeps_heartbeat)
        if silent and not force:
            self.stats["silenced_frames"] += 1
            return False
        bus.send(_Frame(timestamp=t_s, arbitration_id=cob_id, data=data, is_extended_id=False))
        return True

    # -------------------------------------------------------------------------------------- NMT and SDO

    def _drain_rx(self, now: float) -> None:
        bus = self._bus
        while bus is not None and (msg := bus.recv(0)) is not None:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            try:
                if msg.arbitration_id == cia406.NMT_COB_ID:
                    self._on_nmt(msg.data, now)
                elif msg.arbitration_id == cia406.sdo_request_cob_id(self.node_id):
                    self._on_sdo(msg.data, now)
            except FrameError as exc:
                self.stats["rx_malformed"] += 1
                log.warning("sim_encoder.malformed_rx", node_id=self.node_id, error=str(exc))

    def _on_nmt(self, data: bytes, now: float) -> None:
        command, target = cia406.decode_nmt(data)
        if target not in (0, self.node_id) or self.state is INITIALISING:
            return
        self.stats["nmt_received"] += 1
        if command is cia406.NmtCommand.START:
            if self.state is not cia406.NmtState.OPERATIONAL:
                self._next_pdo_s = now
            self.state = cia406.NmtState.OPERATIONAL
        elif command is cia406.NmtCommand.STOP:
            self.state = cia406.NmtState.STOPPED
        elif command is cia406.NmtCommand.ENTER_PRE_OPERATIONAL:
            self.state = cia406.NmtState.PRE_OPERATIONAL
        else:
            self.reset()

    def _on_sdo(self, data: bytes, now: float) -> None:
        if self.state in (INITIALISING, cia406.NmtState.STOPPED):
            return  # SDO is not served while booting or stopped (CiA 301)
        cob = cia406.sdo_response_cob_id(self.node_id)
        try:
            request = cia406.decode_sdo_request(data)
        except FrameError:
            if len(data) == cia406.SDO_DLC:
                index, subindex = int.from_bytes(data[1:3], "little"), data[3]
                self._abort(cob, index, subindex, cia406.SDO_ABORT_COMMAND_INVALID, now)
            raise
        index, subindex = request.index, request.subindex
        objects = {
            cia406.OD_PRODUCER_HEARTBEAT_TIME: (2, True),
            cia406.OD_TOTAL_MEASURING_RANGE: (4, False),
            cia406.OD_POSITION_VALUE: (4, False),
            cia406.OD_CYCLIC_TIMER: (2, True),
        }
        if index not in objects:
            return self._abort(cob, index, subindex, cia406.SDO_ABORT_OBJECT_NOT_FOUND, now)
        if subindex != 0:
            return self._abort(cob, index, subindex, cia406.SDO_ABORT_SUBINDEX_NOT_FOUND, now)
        size, writable = objects[index]
        if request.kind is cia406.SdoKind.UPLOAD_REQUEST:
            value = {
                cia406.OD_PRODUCER_HEARTBEAT_TIME: self.heartbeat_ms,
                cia406.OD_TOTAL_MEASURING_RANGE: self.measuring_range % (1 << 32),
                cia406.OD_POSITION_VALUE: self.raw_count_at(now),
                cia406.OD_CYCLIC_TIMER: self.cycle_ms,
            }[index]
            self._tx(cob, cia406.encode_sdo_upload_response(index, 0, value, size), now)
            self.stats["sdo_answered"] += 1
        elif request.kind is cia406.SdoKind.DOWNLOAD_REQUEST:
            if not writable:
                return self._abort(cob, index, subindex, cia406.SDO_ABORT_READ_ONLY, now)
            if len(request.data) != size:
                return self._abort(cob, index, subindex, cia406.SDO_ABORT_LENGTH_MISMATCH, now)
            if index == cia406.OD_CYCLIC_TIMER:
                self.cycle_ms = request.value
                self._next_pdo_s = now
            else:
                self.heartbeat_ms = request.value
                self._next_hb_s = now
            self._tx(cob, cia406.encode_sdo_download_response(index, 0), now)
            self.stats["sdo_answered"] += 1
        return None

    def _abort(self, cob: int, index: int, subindex: int, code: int, now: float) -> None:
        self._tx(cob, cia406.encode_sdo_abort(index, subindex, code), now)
        self.stats["sdo_aborted"] += 1


def _next_deadline(deadline_s: float, period_s: float, now_s: float) -> float:
    """Next deadline on the absolute schedule; if we are late by a period or more, re-align to now."""
    nxt = deadline_s + period_s
    return nxt if nxt > now_s else now_s + period_s
