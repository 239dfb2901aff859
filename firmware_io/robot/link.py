# Host side of the robot serial link: window, resend, credits, heartbeat, reconnect (pyserial-asyncio-fast).
"""RobotLink: the appliance's Robot over a serial line speaking firmware_io.robot.protocol.

One connection task owns the port. While connected, three tasks run: the reader (bytes -> LineDecoder ->
replies matched to the request table by seq), the sender (new frames within the window and the controller's
credits, resends when an ACK or a DONE is overdue) and the heartbeat (PING every HEARTBEAT_INTERVAL_S). The
controller is alive while it answers: a well-formed PONG to one of the host's PINGs, or a well-formed reply
to a frame in flight. Bytes alone are not life: a line without an answer for SILENCE_TIMEOUT_S is dead,
whether it was silent or carried only garbage, stray frames or malformed replies. When any of the tasks ends
(I/O error, EOF, no answers) the port is closed and reopened with exponential back-off; after the handshake
PING the unfinished frames are resent with their own sequence numbers, which the controller recognises as
duplicates, so no motion is lost or repeated. If the controller's boot id changed in between, it restarted
and forgot them: those commands fail with RobotRestartedError instead. Down for OUTAGE_LIMIT_S, every
pending command fails, naming why the link went.

A reply to a frame in flight that does not read (a field that does not parse, a non-finite or out-of-range
number, a missing field) fails that command at once with RobotProtocolError naming the reply; the link goes
on. Replies to sequence numbers the host does not expect are counted (stray_replies), those to commands that
already failed separately (late_replies), undecodable lines by the decoder (all in stats()); none of them
changes anything.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from typing import Any

import serial
import serial_asyncio_fast
import structlog

from firmware_io.errors import DeviceInitError, DeviceOperationError, DeviceTimeoutError
from firmware_io.robot import protocol as P
from firmware_io.robot.base import CountReading, MotionHandle, Robot, RobotCommand, RobotStatus, quiet
from firmware_io.robot.errors import RobotFrameError, RobotProtocolError
from firmware_io.robot.link_stats import RobotLinkStats
from firmware_io.robot.request_table import RequestTable
from firmware_io.robot.requests import PickFrom, Request, checked_frame, status_from
from firmware_io.runtime.clock import now_s, watchdog_s

__all__ = ["PickFrom", "RobotLink", "RobotLinkStats"]

log = structlog.get_logger(__name__)


class _LinkLost(Exception):
    """The connection ended (I/O error, EOF, silence); the connection task reconnects."""


class RobotLink(Robot):
    """Robot on a serial port. `await RobotLink.connect(path)`; `port` may be a callable giving the path."""

    BAUDRATE = 115200
    ACK_TIMEOUT_S = 0.3  # resend a frame not ACKed within this
    MAX_SENDS = 6  # transmissions without ACK (on a live connection) before DeviceTimeoutError
    DONE_MARGIN_S = 1.0  # past the controller's ahead_ms estimate before an ACKed frame is resent (a poll)
    DONE_POLL_S = 1.0  # then poll this often while its DONE/ERR does not come
    COMPLETION_TIMEOUT_S = 120.0  # first send to DONE/ERR, reconnects included
    QUEUE_FULL_BACKOFF_S = 0.1  # after NAK QUEUE_FULL
    HEARTBEAT_INTERVAL_S = 0.5
    SILENCE_TIMEOUT_S = 2.0  # nothing received for this long: the connection is dead
    HANDSHAKE_TIMEOUT_S = 1.0  # PONG after opening the port
    RECONNECT_INITIAL_S = 0.1
    RECONNECT_FACTOR = 2.0
    RECONNECT_MAX_S = 5.0
    OUTAGE_LIMIT_S = 30.0  # disconnected this long: outstanding commands fail (their fate is unknown)
    READ_CHUNK = 4096

    def __init__(self, port: str | Callable[[], str], *, baudrate: int | None = None,
                 clock: Callable[[], float] = now_s) -> None:
        self._port = port if callable(port) else (lambda: port)
        self.baudrate = baudrate or self.BAUDRATE
        self.clock = clock
        self._decoder = P.LineDecoder()
        self._writer: asyncio.StreamWriter | None = None
        self._table = RequestTable()
        # PING seq -> (its PONG's future, the sent mark then, host time it was sent)
        self._pings: dict[int, tuple[asyncio.Future[dict[str, str]], int, float]] = {}
        # Called with every PONG that carries the controller's encoder count (the host's count sync).
        self.count_listeners: list[Callable[[CountReading], None]] = []
        self._ping_seq = 0
        self._wake = asyncio.Event()
        self._connected = asyncio.Event()
        self._closing = False
        self._task: asyncio.Task[None] | None = None
        self._last_alive_s = 0.0  # the controller's last well-formed answer
        self._last_rx_s = 0.0  # the last bytes of any kind
        self._junk_at_alive = 0  # _junk() at the last answer
        self._down_since_s: float | None = None
        self._down_reason = ""
        self.boot_id: str | None = None
        # counters for tests, logs and benchmarks
        self.resends = 0
        self.polls = 0
        self.reconnects = 0
        self.reconnect_attempts = 0

    # ---- life cycle ----------------------------------------------------------------------------------------

    @classmethod
    async def connect(cls, port: str | Callable[[], str], **kw: Any) -> RobotLink:
        link = cls(port, **kw)
        await link.open()
        return link

    async def open(self) -> None:
        """Open the port and handshake once; raise DeviceInitError if that fails. Reconnects are automatic."""
        rx = await self._connect_once()
        self._task = asyncio.get_running_loop().create_task(self._run(rx), name="robot-link")

    async def close(self) -> None:
        self._closing = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        await self._close_writer()
        self._fail_all("robot link closed")

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    async def wait_connected(self) -> None:
        await self._connected.wait()

    @property
    def last_status(self) -> RobotStatus | None:
        """The controller's status as last reported (handshake, PONG, STATUS)."""
        return self._table.last_status

    def stats(self) -> RobotLinkStats:
        """The link's counters and queue lengths now (see RobotLinkStats)."""
        d, t = self._decoder, self._table
        return RobotLinkStats(
            resends=self.resends, polls=self.polls, reconnects=self.reconnects,
            reconnect_attempts=self.reconnect_attempts, naks=t.naks, stray_replies=t.stray_replies,
            late_replies=t.late_replies, malformed_replies=t.malformed_replies, frames=d.frames,
            garbage_lines=d.garbage_lines, garbage_bytes=d.garbage_bytes, crc_errors=d.crc_errors,
            long_lines=d.long_lines, backlog=len(t.backlog), in_flight=len(t.inflight),
            retired=len(t.retired))

    async def _connect_once(self) -> asyncio.Task[None]:
        path = self._port()
        try:
            reader, writer = await serial_asyncio_fast.open_serial_connection(url=path,
                                                                              baudrate=self.baudrate)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceInitError(f"robot port {path}: cannot open: {exc}") from exc
        self._writer = writer
        self._alive(self.clock())
        rx = asyncio.get_running_loop().create_task(self._read_loop(reader), name="robot-link-reader")
        try:
            async with asyncio.timeout(watchdog_s(self.HANDSHAKE_TIMEOUT_S)):
                fields = await self._ping()
            self._on_handshake(fields)
        except (TimeoutError, _LinkLost, RobotProtocolError) as exc:
            rx.cancel()
            with contextlib.suppress(asyncio.CancelledError, _LinkLost):
                await rx
            await self._close_writer()
            raise DeviceInitError(f"robot on {path} gave no valid PONG within {self.HANDSHAKE_TIMEOUT_S} s "
                                  f"({type(exc).__name__}: {exc})") from exc
        except BaseException:  # cancelled (close) during the handshake: leave no reader behind
            rx.cancel()
            writer, self._writer = self._writer, None
            if writer is not None:
                writer.close()
            raise
        return rx

    async def _close_writer(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()

    def _on_handshake(self, fields: dict[str, str]) -> None:
        # (the PONG's fields were checked when it arrived)
        now = self.clock()
        status = status_from(fields, now)
        self._table.connected(self.boot_id, status, int(fields["last"]), now)
        self.boot_id = status.boot_id
        self._wake.set()

    async def _run(self, rx: asyncio.Task[None]) -> None:
        loop = asyncio.get_running_loop()
        while True:
            tasks = [rx, loop.create_task(self._send_loop(), name="robot-link-sender"),
                     loop.create_task(self._heartbeat_loop(), name="robot-link-heartbeat")]
            self._connected.set()
            self._down_since_s = None
            try:
                done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for t in tasks:
                    t.cancel()
                for t in tasks:
                    with contextlib.suppress(BaseException):
                        await t
            self._connected.clear()
            ended = next(iter(done))
            reason = None if ended.cancelled() else ended.exception()
            if isinstance(reason, _LinkLost):
                log.warning("robot_link_lost", reason=str(reason))
                self._down_reason = str(reason)
            else:
                log.error("robot_link_task_failed", error=repr(reason))
                self._down_reason = f"link task failed: {reason!r}"
            await self._close_writer()
            self._down_since_s = self.clock()
            rx = await self._reconnect()

    async def _reconnect(self) -> asyncio.Task[None]:
        delay_s = self.RECONNECT_INITIAL_S
        while True:
            await asyncio.sleep(delay_s)
            delay_s = min(delay_s * self.RECONNECT_FACTOR, self.RECONNECT_MAX_S)
            if self._down_since_s is not None and self.clock() - self._down_since_s > self.OUTAGE_LIMIT_S:
                self._fail_all(f"robot link down for more than {self.OUTAGE_LIMIT_S} s ({self._down_reason})")
            self.reconnect_attempts += 1
            try:
                rx = await self._connect_once()
            except DeviceInitError as exc:
                log.info("robot_link_reconnect_failed", error=str(exc), retry_in_s=delay_s)
                continue
            self.reconnects += 1
            log.info("robot_link_reconnected", reconnects=self.reconnects)
            return rx

    def _fail_all(self, why: str) -> None:
        self._table.fail_all(why)
        for fut, _, _ in self._pings.values():
            if not fut.done():
                fut.set_exception(_LinkLost("link closed"))
                quiet(fut)
        self._pings.clear()

    # ---- Robot interface -----------------------------------------------------------------------------------

    def submit(self, command: RobotCommand) -> MotionHandle:
        if self._closing:
            raise DeviceOperationError("robot link is closed")
        checked_frame(command, 0)  # reject a malformed command here, at the caller, not in the sender
        req = Request(command)
        self._table.backlog.append(req)
        self._wake.set()
        return req

    async def status(self) -> RobotStatus:
        if self._closing:
            raise DeviceOperationError("robot link is closed")
        req = Request("STATUS")
        self._table.priority.append(req)
        self._wake.set()
        return await req.result()

    # ---- reader --------------------------------------------------------------------------------------------

    async def _read_loop(self, reader: asyncio.StreamReader) -> None:
        while True:
            try:
                data = await reader.read(self.READ_CHUNK)
            except (serial.SerialException, OSError) as exc:
                raise _LinkLost(f"read failed: {exc}") from exc
            if not data:
                raise _LinkLost("port closed (EOF)")
            self._last_rx_s = self.clock()
            for item in self._decoder.feed(data):  # undecodable lines: counted there, not logged each
                if isinstance(item, P.Frame):
                    self._on_frame(item)

    def _junk(self) -> int:
        """Lines and replies that were no answer, so far."""
        d, t = self._decoder, self._table
        return d.garbage_lines + d.crc_errors + d.long_lines + t.stray_replies + t.late_replies \
            + t.malformed_replies

    def _alive(self, now: float) -> None:
        self._last_alive_s = now
        self._junk_at_alive = self._junk()

    def _on_frame(self, f: P.Frame) -> None:
        now = self.clock()
        if f.verb == "PONG":
            self._on_pong(f, now)
        elif self._table.on_reply(f, now, done_margin_s=self.DONE_MARGIN_S,
                                  queue_full_backoff_s=self.QUEUE_FULL_BACKOFF_S):
            self._alive(now)
        self._wake.set()

    def _on_pong(self, f: P.Frame, now: float) -> None:
        entry = self._pings.pop(f.seq, None)
        if entry is None:
            self._table.stray_replies += 1
            return
        fut, mark, t_send_s = entry
        try:
            fields = P.parse_fields(f.args)
            status = status_from(fields, now)
        except RobotFrameError as exc:
            self._table.malformed_replies += 1
            body = f.body().decode()
            log.warning("robot_pong_malformed", reply=body, error=str(exc))
            if not fut.done():
                fut.set_exception(RobotProtocolError(f"robot PONG {body!r} is malformed: {exc}", reply=body))
            return
        self._alive(now)
        if self.boot_id is not None and status.boot_id == self.boot_id:
            self._table.status_seen(status, mark)
        if status.count is not None:
            reading = CountReading(status.count, t_send_s, now, status.boot_id)
            for listener in list(self.count_listeners):
                try:
                    listener(reading)
                except Exception:  # a listener's bug must not take the link down
                    log.exception("robot_count_listener_failed", listener=repr(listener))
        if not fut.done():
            fut.set_result(fields)

    async def _send_loop(self) -> None:
        t = self._table
        while True:
            self._wake.clear()
            now = self.clock()
            for req in list(t.inflight.values()):
                if req.first_send_s is not None and now - req.first_send_s > self.COMPLETION_TIMEOUT_S:
                    t.retire(req, holds_slot=req.state == "acked")
                    req.fail(DeviceTimeoutError(f"robot {req.verb} seq {req.seq} not finished within "
                                                f"{self.COMPLETION_TIMEOUT_S} s"))
                elif req.due_s <= now:
                    await self._transmit(req)
            while t.priority and t.window_open():
                await self._transmit(t.priority.popleft())
            while t.backlog and t.window_open() and t.credits() > 0:
                await self._transmit(t.backlog.popleft())
            due = min((r.due_s for r in t.inflight.values()), default=math.inf)
            timeout = None if due == math.inf else max(0.0, due - self.clock())
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a cancel that races its timeout
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout):
                    await self._wake.wait()

    async def _transmit(self, req: Request) -> None:
        now = self.clock()
        if req.state == "new":
            self._table.assign(req, now)
        elif req.state == "acked":
            self.polls += 1
        else:
            self.resends += 1
        if req.state == "sent":
            req.sends += 1
            if req.sends > self.MAX_SENDS:
                self._table.retire(req, holds_slot=False)
                req.fail(DeviceTimeoutError(f"robot did not acknowledge {req.verb} seq {req.seq} after "
                                            f"{self.MAX_SENDS} sends {self.ACK_TIMEOUT_S} s apart"))
                return
            req.due_s = now + watchdog_s(self.ACK_TIMEOUT_S)
        else:
            req.due_s = now + self.DONE_POLL_S
        await self._write(req.line)

    async def _write(self, line: bytes) -> None:
        writer = self._writer
        if writer is None:
            raise _LinkLost("no port open")
        try:
            writer.write(line)
            await writer.drain()
        except (serial.SerialException, OSError) as exc:
            raise _LinkLost(f"write failed: {exc}") from exc

    # ---- heartbeat -----------------------------------------------------------------------------------------

    async def _send_ping(self) -> asyncio.Future[dict[str, str]]:
        """Send a PING; the future gets the PONG's fields (it is dropped unanswered after 8 newer pings)."""
        seq = self._ping_seq
        self._ping_seq = P.seq_next(seq)
        fut: asyncio.Future[dict[str, str]] = asyncio.get_running_loop().create_future()
        fut.add_done_callback(quiet)
        self._pings[seq] = (fut, self._table.sent_count, self.clock())
        while len(self._pings) > 8:
            old, _, _ = self._pings.pop(next(iter(self._pings)))
            old.cancel()
        await self._write(P.encode(P.Frame(seq, "PING")))
        return fut

    async def _ping(self) -> dict[str, str]:
        return await (await self._send_ping())

    async def _heartbeat_loop(self) -> None:
        next_s = self.clock()
        while True:
            next_s += self.HEARTBEAT_INTERVAL_S
            await asyncio.sleep(max(0.0, next_s - self.clock()))
            now = self.clock()
            silent_s = now - self._last_alive_s
            if silent_s > watchdog_s(self.SILENCE_TIMEOUT_S):
                if self._last_rx_s <= self._last_alive_s:
                    raise _LinkLost(f"robot silent for {silent_s:.1f} s")
                junk = self._junk() - self._junk_at_alive
                raise _LinkLost(f"robot sent no valid reply for {silent_s:.1f} s, only {junk} lines that are "
                                "no answer (garbage, bad CRC, over-long, stray or malformed)")
            await self._send_ping()
