# CiA 402 conveyor drive over CANopen (python-can, asyncio): bring-up from cold, acknowledged speed commands.
"""CanConveyorDrive: commands a CANopen CiA 402 drive in profile velocity mode, as a ConveyorDrive.

Wire protocol (framing: firmware_io.conveyor.cia402; CiA 301 NMT/SDO/heartbeat/EMCY: firmware_io.canopen):

    host -> drive  NMT 0x000                      start the node (PDOs flow only while OPERATIONAL)
                   SDO 0x600+n                    6060h := 3 (profile velocity), reads of 6061h, 6041h, 6083h;
                                                  60FFh := 0 when stop() has no PDO path; with a host
                                                  heartbeat 6007h := abort_option and 1016h:1 := h << 16 |
                                                  consumer ms at bring-up, 1016h:1 := 0 on an orderly close();
                                                  603Fh read when a bring-up finds FAULT and no EMCY came
                   RPDO1 0x200+n (6 bytes)        controlword 6040h + target velocity 60FFh
    host -> bus    heartbeat 0x700+h (1 byte 05h) the host's own, NMT OPERATIONAL, every host_heartbeat_ms,
                                                  only with host_node_id = h set
    drive -> host  TPDO1 0x180+n (6 bytes)        statusword 6041h + velocity actual 606Ch, on every RPDO1
                                                  and cyclically
                   heartbeat 0x700+n, SDO 0x580+n, EMCY 0x080+n (8130h: the drive lost the host's heartbeat)

The drive needs no start() call: the first set_speed() brings it up (a bring-up also runs again after the
node reset, left OPERATIONAL, left OPERATION_ENABLED or was silent past the heartbeat timeout):

    1. SDO write 6060h = 3 (set_mode=True), SDO read 6061h: the drive must report mode 3
    2. SDO read 6083h profile acceleration (once; an abort leaves ramp_s None)
    2a. with host_node_id: SDO write 6007h = abort_option, then 1016h sub 1 = host_node_id << 16 |
       consumer_heartbeat_ms (an abort of either fails the command: supervision was asked for)
    3. SDO read 6041h statusword: the drive's state; FAULT refuses with ConveyorFaultError (naming 603Fh
       when no EMCY was seen), local control (bit 9 remote = 0) with ConveyorError
    4. NMT start, then one RPDO1 per state-machine step (shutdown 0x06, switch on 0x07, enable operation 0x0F,
       or disable voltage 0x00 from QUICK_STOP_ACTIVE), each carrying target velocity 0 and each confirmed by
       a TPDO1 reporting the step's state (cia402.BRING_UP_STEPS)

and then every speed command is one RPDO1 (enable operation, target velocity), accepted when a TPDO1
received after it still reports OPERATION_ENABLED. The belt then ramps at the drive's own acceleration.

Errors: an unanswered step (no SDO answer, no TPDO1 with the expected state) within command_timeout_s raises
ConveyorTimeoutError (a DeviceTimeoutError) naming the node and the command; a drive in FAULT raises
ConveyorFaultError with the statusword and the last EMCY code; an SDO abort raises ConveyorSdoAbortError. A
heartbeat older than heartbeat_timeout_s (counted from the bus opening while none has come) makes the next
command fail at once with ConveyorTimeoutError. Nothing is retried behind the caller's back except an SDO
during bring-up (SDO_RETRIES); the next call starts over, so a drive that comes back is used again.

stop() is best effort and bounded (about 2 * command_timeout_s): it does not wait for a set_speed() in
progress (which then gives up before sending its target), sends target velocity 0 by RPDO1 if the drive is
known to be operation enabled (confirmed by the second TPDO1 after it: the first may have crossed it on the
bus, sent by a drive that had not yet read it), otherwise (or if that is not confirmed) writes 60FFh = 0 by
SDO, which works in PRE-OPERATIONAL too and leaves the state machine alone; if neither is confirmed it sends a
quick stop RPDO1 blind (it never enables a drive) and raises ConveyorTimeoutError. A drive that is not
OPERATION_ENABLED does not drive the belt, so finding it so counts as stopped. A hardwired stop input (the
safety chain) is what a real cell must have besides.

Host supervision at the drive (optional: host_node_id). Without it a drive whose host died, hung or lost its
cable keeps the belt running. With it the host produces its own CiA 301 heartbeat (a task on the event loop,
started when the bus opens, stopped by close(); its first frame goes out before anything else), and the drive
consumes it (1016h): a gap longer than consumer_heartbeat_ms, counted from the first heartbeat the drive
received, makes it send EMCY 8130h and react as 6007h says (0 nothing, 1 fault, 2 disable voltage, 3 quick
stop; firmware_io.sim.plant.conveyor_node describes the simulated drive's reaction; a real one's is in its
manual).
The heartbeat comes from the loop on purpose: a loop too stalled to send it is too stalled to command the
belt, so consumer_heartbeat_ms must exceed the longest stall the host may have (default 3 periods). The host
learns of the trip from the EMCY and the FAULT TPDO1 (a fresh driver after a restart from 603Fh): the next
command raises ConveyorFaultError naming the lost heartbeat; reset_fault() clears it and the next set_speed()
brings the drive up and configures it again. One exception: a heartbeat fault the driver finds before it
first has the drive supervise it (1016h) is the previous host's (a daemon that crashed or was killed with the
belt running); this host is alive, so the driver clears it once by itself and logs
conveyor.previous_host_lost_cleared. A restarted daemon (systemd Restart=on-failure) thus runs the belt again
without an operator; a heartbeat fault of its own is reported as above. An orderly close() after the belt
was stopped first sets 1016h:1 = 0, so that leaving does not fault the drive.

Timeouts are wall-length guards (clock.watchdog_s): at a time scale k they last k times as many cell seconds
(so do the host heartbeat's period and the drive's consumer time).

Configuration: CanDriveConfig (can_config.py), validated once and frozen; counters: stats, a ConveyorStats.
The driver is four parts: this module's commands (set_speed, stop, reset_fault, close), the link to the node
(can_link.DriveLink: bus, receive path, what the drive last said; a dead reader thread is noticed at the
next command, which re-opens the bus), the bring-up and fault reset (bring_up.BringUp) and the heartbeat
supervision both ways (supervision.HeartbeatSupervision).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math

import structlog

from firmware_io.canopen import cia301
from firmware_io.conveyor import cia402
from firmware_io.conveyor.base import ConveyorDrive, ConveyorError, check_speed
from firmware_io.conveyor.bring_up import BringUp
from firmware_io.conveyor.can_config import (
    CanDriveConfig,
    ConveyorFaultError,
    ConveyorSdoAbortError,
    ConveyorStats,
    ConveyorTimeoutError,
)
from firmware_io.conveyor.can_link import DriveLink
from firmware_io.conveyor.cia402 import Controlword, DriveState, Status
from firmware_io.conveyor.supervision import HeartbeatSupervision
from firmware_io.runtime import clock

__all__ = ["CanConveyorDrive", "CanDriveConfig", "ConveyorFaultError", "ConveyorSdoAbortError",
           "ConveyorStats", "ConveyorTimeoutError"]

log = structlog.get_logger(__name__)


class CanConveyorDrive(ConveyorDrive):
    """The drive that `config` names, as a ConveyorDrive (see the module docstring). Nothing is opened until
    the first command."""

    def __init__(self, config: CanDriveConfig) -> None:
        if not isinstance(config, CanDriveConfig):
            raise TypeError(f"CanConveyorDrive takes a CanDriveConfig, got {type(config).__name__}")
        self.link = DriveLink(config)
        self._configured = config  # what command_timeout_s returns to (set_timeout_factor)
        self.supervision = HeartbeatSupervision(self.link)
        self.bring_up = BringUp(self.link, self.supervision)
        self._command_lock = asyncio.Lock()
        self._stop_seq = 0  # bumped by stop(): a set_speed() in progress gives up before sending its target

    # ----------------------------------------------------------------------------------------- public API

    @property
    def config(self) -> CanDriveConfig:
        return self.link.config

    @property
    def node_id(self) -> int:
        return self.link.node_id

    @property
    def commanded_mm_s(self) -> float:
        """The last speed the drive accepted; 0 once it is seen not to be OPERATION_ENABLED (it then does
        not drive the belt) or to reset. After a failed command it is the speed before it."""
        return self.link.commanded_mm_s

    @property
    def ramp_s(self) -> float | None:
        """Standstill to the commanded speed at the drive's 6083h profile acceleration (None until read)."""
        accel = self.bring_up.accel_mm_s2
        if not accel:
            return None
        return abs(self.link.commanded_mm_s) / accel

    @property
    def accel_mm_s2(self) -> float | None:
        return self.bring_up.accel_mm_s2

    @property
    def status(self) -> Status | None:
        """The last statusword received (TPDO1 or SDO), None before any or after a node reset."""
        return self.link.status

    @property
    def velocity_actual_mm_s(self) -> float | None:
        """606Ch from the last TPDO1."""
        return self.link.velocity_actual_mm_s

    @property
    def nmt_state(self) -> cia301.NmtState | None:
        return self.link.nmt_state

    @property
    def last_emcy_code(self) -> int | None:
        """Error code of the last EMCY (0 = the drive announced an error reset)."""
        return self.link.last_emcy_code

    @property
    def stats(self) -> ConveyorStats:
        return self.link.stats()

    @property
    def host_heartbeat_running(self) -> bool:
        """The host's heartbeat producer is running (bus open, host_node_id set)."""
        return self.supervision.running

    @property
    def timeout_factor(self) -> float:
        return self.link.config.command_timeout_s / self._configured.command_timeout_s

    def set_timeout_factor(self, factor: float) -> None:
        """Stretch command_timeout_s to ``factor`` (>= 1) times the configured one for the commands that
        follow: a caller that retries after a timeout under host load (answers late, not lost) waits longer
        at each attempt; 1 restores the configured timeout."""
        if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor >= 1.0):
            raise ValueError(f"{self.link.name}: timeout factor {factor!r} must be finite and >= 1")
        base = self._configured
        self.link.config = dataclasses.replace(base, command_timeout_s=base.command_timeout_s * factor)

    async def set_speed(self, speed_mm_s: float) -> None:
        link = self.link
        v_mm_s = check_speed(speed_mm_s)
        try:
            target = cia402.mm_s_to_velocity(v_mm_s, link.config.velocity_units_per_mm_s)
        except ValueError as exc:
            raise ConveyorError(f"{link.name}: {exc}") from exc
        what = f"set_speed({v_mm_s:g} mm/s)"
        stop_seq = self._stop_seq  # before the lock: a stop() called while this one waits for it wins
        async with self._command_lock:
            link.count("commands")
            await self._ensure_open(what)
            self.supervision.check_drive_heartbeat(what)
            try:
                if not link.ready:
                    await self.bring_up.run(what, lambda doing: self._check_superseded(stop_seq, doing))
                self._check_superseded(stop_seq, what)
                seq = link.tpdo_seq
                link.send_rpdo1(Controlword.ENABLE_OPERATION, target, what)
                await link.await_status(seq, lambda s: s.state is DriveState.OPERATION_ENABLED, what,
                                        f"an OPERATION_ENABLED TPDO1 after RPDO1 enable operation, target "
                                        f"velocity {target}")
            except ConveyorError:
                link.ready = False  # the next command reads the drive's state afresh
                raise
            self._check_superseded(stop_seq, what)  # a stop() overtook this target on the bus
            link.commanded_mm_s = v_mm_s
        log.info("conveyor.speed", node_id=link.node_id, speed_mm_s=v_mm_s)

    async def stop(self) -> None:
        """Target velocity 0, best effort, bounded in time (see the module docstring)."""
        link = self.link
        what = "stop()"
        if link.closed:
            raise ConveyorError(f"{link.name}: {what} after close()")
        self._stop_seq += 1
        link.count("stops")
        await self._ensure_open(what)
        status = link.status
        if link.ready and status is not None and status.state is DriveState.OPERATION_ENABLED:
            seq = link.tpdo_seq
            try:
                link.send_rpdo1(Controlword.ENABLE_OPERATION, 0, what)
                # Any state will do: OPERATION_ENABLED took the 0, any other state does not drive the belt.
                # The second TPDO1 after the RPDO1: a cyclic one may cross it, sent before the drive read it.
                await link.await_status(seq + 1, lambda s: True, what,
                                        "a second TPDO1 after RPDO1 target velocity 0", fail_on_fault=False)
                link.commanded_mm_s = 0.0
                return
            except ConveyorError as exc:
                log.warning("conveyor.stop_pdo_unconfirmed", node_id=link.node_id, error=str(exc))
        try:
            async with asyncio.timeout(clock.watchdog_s(link.config.command_timeout_s)):  # with the SDO lock
                await link.sdo_write(cia402.OD_TARGET_VELOCITY, 0, 4, what, retries=0)
        except (ConveyorError, TimeoutError) as exc:
            link.count("stops_unconfirmed")
            with contextlib.suppress(ConveyorError):
                link.send_rpdo1(Controlword.QUICK_STOP, 0, what)
            raise ConveyorTimeoutError(
                f"{link.name}: {what} not confirmed (no TPDO1 after RPDO1 target 0, and SDO write 60FFh = 0 "
                f"failed: {str(exc) or 'timed out'}); a quick stop RPDO1 was sent unconfirmed"
            ) from exc
        link.commanded_mm_s = 0.0

    async def reset_fault(self) -> None:
        """Fault reset (controlword bit 7 edge, CiA 402 transition 15); the next set_speed() brings the drive
        up again. ConveyorFaultError if the drive stays in FAULT (its cause is still there)."""
        what = "reset_fault()"
        async with self._command_lock:
            await self._ensure_open(what)
            self.supervision.check_drive_heartbeat(what)
            self.link.ready = False
            status = await self.bring_up.read_status(what)
            if status.state not in cia402.FAULT_STATES:
                return
            await self.bring_up.fault_reset_steps(what)
        log.info("conveyor.fault_reset", node_id=self.link.node_id, status=str(self.link.status))

    async def close(self) -> None:
        """Release the bus (the drive keeps its speed unless stop() was called). Idempotent; final.

        With a host heartbeat: if the belt is known stopped (commanded 0, no command in progress) the drive
        is told first to stop supervising this host (1016h sub 1 := 0, best effort, bounded), so that an
        orderly exit does not fault it; otherwise the heartbeat just stops and the drive's 6007h reaction
        stops the belt."""
        if self.link.closed:
            return
        await self.supervision.disarm_if_stopped(self._command_lock)
        if self.link.closed:  # closed by someone else meanwhile
            return
        self.link.close()
        await self.supervision.stop()
        await self.link.close_bus()

    # ------------------------------------------------------------------------------------------- helpers

    def _check_superseded(self, stop_seq: int, what: str) -> None:
        if self._stop_seq != stop_seq:
            raise ConveyorError(f"{self.link.name}: {what} abandoned: stop() was called meanwhile")

    async def _ensure_open(self, what: str) -> None:
        """Open the bus and its reader on first use, re-open them if the reader died; the host heartbeat
        (re)starts with each opening."""
        link = self.link
        if link.closed:
            raise ConveyorError(f"{link.name}: {what} after close()")
        dead = link.reader_dead()
        if link.is_open and dead is None:
            return
        if link.is_open:
            log.warning("conveyor.reader_dead", node_id=link.node_id, reason=dead)
            link.ready = False
            await self.supervision.stop()
            await link.close_bus()
        link.open(what)
        self.supervision.start()
