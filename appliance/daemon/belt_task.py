# The belt task: keeps the belt running forward while the daemon assembles, resetting a tripped drive.
"""BeltTask: keeps the belt running forward at the production speed while the daemon assembles, with bounded
fault resets and restarts of the conveyor drive (see its docstring); BeltStartError when that fails."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import structlog

from appliance.daemon.devices import DeviceFactory
from appliance.daemon.supervisor import DaemonError
from firmware_io.canopen.cia301 import EMCY_HEARTBEAT
from firmware_io.errors import DeviceError, DeviceOperationError, DeviceTimeoutError
from firmware_io.runtime import clock

log = structlog.get_logger(__name__)

BELT_CHECK_PERIOD_S = 0.1  # the drive's last reported state is looked at this often
BELT_START_ATTEMPTS = 6  # commands (each after a fault reset when the drive is in FAULT) before a safe stop
BELT_RETRY_INITIAL_S = 0.5  # back-off before the second attempt, doubling up to BELT_RETRY_MAX_S
BELT_RETRY_FACTOR = 2.0
BELT_RETRY_MAX_S = 4.0
BELT_STARTUP_WITHIN_S = 60.0  # at start-up the attempts go on this long (a drive still booting answers late)
# After a trip the attempts go on this long while the drive answers late: a heartbeat trip comes from a
# starved host, and the host may stay starved for a while after it.
BELT_RESTART_WITHIN_S = 30.0
BELT_MAX_TIMEOUT_FACTOR = 8.0  # the drive's command timeout doubles after each timed-out attempt, up to this


class BeltStartError(DaemonError, DeviceOperationError):
    """The belt could not be run forward within BELT_START_ATTEMPTS (the message names the last error).
    Also a device error: whoever handled the drive's own errors from a speed command handles this one."""

    kind = "conveyor"


class BeltTask:
    """Keeps the belt running forward at the production speed while the daemon wants it so.

    ``forward(what)`` commands the speed with a bounded number of attempts and back-off (a fault reset first
    whenever the drive reports FAULT: CiA 402 transition 15), so one SDO or TPDO1 lost under host load is
    not a safe stop; BeltStartError once every attempt failed. ``run()`` (a supervised task) watches the
    drive's last reported state while ``wanted()`` is true (assembling; a procedure that drives the belt
    itself clears it): a drive seen in FAULT or no longer OPERATION_ENABLED at the commanded speed (a drive
    fault, a trip of its supervision of this host's heartbeat after a stall) is logged once as
    ``conveyor.belt_stopped`` with the reason, ``on_stopped(reason)`` is called (the daemon's safe thing for
    the products on a belt that stopped), and the belt is started again as above, logged
    ``conveyor.belt_restarted``; when that fails the task raises BeltStartError (not recoverable: safe stop
    with the reason). A drive without a reported state (the simulated direct drive) is only commanded."""

    START_ATTEMPTS = BELT_START_ATTEMPTS
    RESTART_WITHIN_S = BELT_RESTART_WITHIN_S
    RETRY_INITIAL_S = BELT_RETRY_INITIAL_S
    RETRY_MAX_S = BELT_RETRY_MAX_S
    CHECK_PERIOD_S = BELT_CHECK_PERIOD_S

    def __init__(self, devices: DeviceFactory, speed_mm_s: float, *, wanted: Callable[[], bool],
                 on_stopped: Callable[[str], None] | None = None,
                 on_fault: Callable[[str, str], None] | None = None) -> None:
        self.devices = devices
        self.speed_mm_s = float(speed_mm_s)
        self.wanted = wanted
        self.on_stopped = on_stopped
        self.on_fault = on_fault  # (kind, message): a fault the belt recovered from, for the records
        self.stops = 0  # times the belt was found stopped while wanted
        self.restarts = 0  # ... and started again
        self.attempts_failed = 0  # speed commands that failed (every one logged)
        self._lock = asyncio.Lock()

    @staticmethod
    def stopped_reason(conveyor: Any) -> str | None:
        """Why the drive is not running the belt forward as commanded (None: it is, or it cannot tell)."""
        status = getattr(conveyor, "status", None)
        if status is None:
            return None
        from firmware_io.conveyor.cia402 import FAULT_STATES, DriveState  # only a CiA 402 drive has a status

        code = getattr(conveyor, "last_emcy_code", None)
        why = "" if not code else f", last EMCY error code 0x{code:04X}"
        if status.state in FAULT_STATES:
            return f"the drive is in {status.state.name} ({status}{why})"
        if status.state is not DriveState.OPERATION_ENABLED or conveyor.commanded_mm_s == 0.0:
            return f"the drive left OPERATION_ENABLED ({status}{why})"
        return None

    async def forward(self, what: str = "belt forward", *, within_s: float | None = None) -> None:
        """The production speed, with bounded attempts (see the class doc); BeltStartError at the end.
        ``within_s``: attempts that time out go on past START_ATTEMPTS for that long (at start-up a drive
        still booting, after a heartbeat trip a host still starved, answers late for a while)."""
        conveyor = self.devices.conveyor
        if conveyor is None:
            return
        stretch = getattr(conveyor, "set_timeout_factor", None)
        until_s = None if within_s is None else clock.monotonic_s() + clock.watchdog_s(within_s)
        async with self._lock:
            delay_s = self.RETRY_INITIAL_S
            factor = 1.0
            last: Exception | None = None
            attempt = 0
            try:
                while True:
                    attempt += 1
                    try:
                        await self._reset_if_faulted(conveyor, what)
                        await conveyor.set_speed(self.speed_mm_s)
                        if attempt > 1:
                            log.info("conveyor.started_after_retry", what=what, attempt=attempt)
                        return
                    except DeviceError as exc:
                        last = exc
                        self.attempts_failed += 1
                        # Past START_ATTEMPTS only while within_s lasts and the failure is the host's
                        # (an answer too late, a heartbeat trip again: a host or bus still too loaded, a
                        # drive booting); a drive fault whose reset is refused keeps the bound of attempts.
                        more = attempt < self.START_ATTEMPTS or (
                            until_s is not None and self._hosts_failure(exc)
                            and clock.monotonic_s() + clock.watchdog_s(delay_s) < until_s)
                        if not more:
                            break
                        if isinstance(exc, DeviceTimeoutError) and stretch is not None:
                            # Late answers under host load: wait longer for them at the next attempt.
                            factor = min(factor * 2.0, BELT_MAX_TIMEOUT_FACTOR)
                            stretch(factor)
                        log.warning("conveyor.command_failed", what=what, attempt=attempt,
                                    attempts=self.START_ATTEMPTS, within_s=within_s, error=str(exc),
                                    retry_in_s=round(delay_s, 3), timeout_factor=factor)
                        await asyncio.sleep(clock.watchdog_s(delay_s))
                        delay_s = min(delay_s * BELT_RETRY_FACTOR, self.RETRY_MAX_S)
            finally:
                if stretch is not None and factor != 1.0:
                    stretch(1.0)
            within = "" if within_s is None else f" (within {within_s:g} s)"
            raise BeltStartError(f"conveyor: {what}: the belt could not be run at {self.speed_mm_s:g} mm/s "
                                 f"in {attempt} attempts{within}: {last}")

    @staticmethod
    def _hosts_failure(exc: Exception) -> bool:
        """A failure that says the host is slow, not the drive broken: no answer in time, or a drive that
        tripped again on the host's heartbeat (EMCY 8130h)."""
        return isinstance(exc, DeviceTimeoutError) or getattr(exc, "emcy_code", None) == EMCY_HEARTBEAT

    @staticmethod
    async def _reset_if_faulted(conveyor: Any, what: str) -> None:
        reset = getattr(conveyor, "reset_fault", None)
        status = getattr(conveyor, "status", None)
        if reset is None or status is None:
            return
        from firmware_io.conveyor.cia402 import FAULT_STATES

        if status.state in FAULT_STATES:
            log.info("conveyor.fault_reset_requested", what=what, status=str(status))
            await reset()

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.CHECK_PERIOD_S)
            conveyor = self.devices.conveyor
            if conveyor is None or not self.wanted() or self._lock.locked():
                continue
            reason = self.stopped_reason(conveyor)
            if reason is None:
                continue
            self.stops += 1
            log.error("conveyor.belt_stopped", reason=reason,
                      action=f"fault reset and restart, {self.START_ATTEMPTS} attempts (unanswered ones "
                             f"for up to {self.RESTART_WITHIN_S:g} s)")
            if self.on_fault is not None:
                self.on_fault("conveyor", reason)
            if self.on_stopped is not None:
                self.on_stopped(reason)
            t0 = clock.monotonic_s()
            await self.forward("restart after the belt stopped", within_s=self.RESTART_WITHIN_S)
            self.restarts += 1
            log.warning("conveyor.belt_restarted", after_s=round(clock.monotonic_s() - t0, 3), reason=reason)
