# The robot link's request table: commands waiting and in flight, the controller's credits, what replies do.
"""RequestTable: the host's account of the controller's queue, without any I/O.

Commands wait in the backlog (queued commands, sent within the window and the controller's credits) or in
the priority queue (STATUS: answered at once, no credit). Once sent they are in flight by sequence number
until their DONE/ERR, a refusing NAK, or a failure (timeout, malformed reply, outage). A command failed
before the controller said it finished is retired: its seq is remembered (the last DUPLICATE_MEMORY), so
what the controller still says about it counts as late rather than stray, and a late DONE/ERR gives back
the queue slot it held.

Credits: the controller reports its free slots (ACK, PONG); the table knows how many queued commands it
had first sent (sent_count) and how many have finished (done_count) at that moment, so the credits now are
the free slots then, less what was sent since, plus what finished since.
"""

from __future__ import annotations

from collections import OrderedDict, deque

import structlog

from firmware_io.errors import DeviceOperationError
from firmware_io.robot import protocol as P
from firmware_io.robot.base import RobotStatus
from firmware_io.robot.errors import (
    RobotFrameError,
    RobotProtocolError,
    RobotRejectedError,
    RobotRestartedError,
    command_error,
)
from firmware_io.robot.requests import Request, checked_frame, result_from

log = structlog.get_logger("firmware_io.robot.link")


class RequestTable:
    def __init__(self) -> None:
        self.backlog: deque[Request] = deque()
        self.priority: deque[Request] = deque()  # STATUS: not queued by the controller, needs no credit
        self.inflight: dict[int, Request] = {}
        # seq -> whether it still holds a controller queue slot, for commands failed before their DONE/ERR
        self.retired: OrderedDict[int, bool] = OrderedDict()
        self.seq_next = 0
        self.sent_count = 0  # queued commands sent (first transmissions)
        self.done_count = 0  # DONE/ERR received for queued commands
        self.credit_ref: tuple[int, int, int] | None = None  # (free, sent mark, done count) last reported
        self.last_status: RobotStatus | None = None
        self.naks = 0
        self.stray_replies = 0  # replies to sequence numbers the host did not send or expect, unknown verbs
        self.late_replies = 0  # replies to commands that had already failed (timed out, malformed reply)
        self.malformed_replies = 0  # replies to frames in flight whose arguments do not read

    # ---- the window and credits --------------------------------------------------------------------------

    def credits(self) -> int:
        if self.credit_ref is None:
            return 0
        free, mark, done = self.credit_ref
        return free - (self.sent_count - mark) + (self.done_count - done)

    def window_open(self) -> bool:
        return sum(1 for r in self.inflight.values() if r.state == "sent") < P.WINDOW

    def assign(self, req: Request, now: float) -> None:
        """A new command's first transmission: its seq and line; it is in flight from now."""
        req.seq = self.seq_next
        self.seq_next = P.seq_next(self.seq_next)
        req.frame = checked_frame(req.command, req.seq)
        req.line = P.encode(req.frame)
        req.state = "sent"
        req.first_send_s = now
        self.inflight[req.seq] = req
        self.retired.pop(req.seq, None)  # the seq now names this command
        if req.queued:
            self.sent_count += 1
            req.mark = self.sent_count

    def status_seen(self, status: RobotStatus, mark: int) -> None:
        """A PONG of the current controller: its free slots as of `mark` (the sent count when asked)."""
        self.credit_ref = (status.free_slots, mark, self.done_count)
        self.last_status = status

    # ---- (re)connection ----------------------------------------------------------------------------------

    def connected(self, old_boot: str | None, status: RobotStatus, last: int, now: float) -> None:
        """The handshake PONG (`status`, its `last` seq) after opening the port. A controller that booted
        since `old_boot` forgot what was in flight: those commands fail. Everything unfinished is resent."""
        boot = status.boot_id
        if old_boot is not None and boot != old_boot:
            lost = list(self.inflight.values())
            self.inflight.clear()
            for req in lost:
                req.fail(RobotRestartedError(f"robot controller restarted (boot {old_boot} -> {boot}) "
                                             f"with seq {req.seq} {req.verb} outstanding"))
        if old_boot is None or boot != old_boot:
            self.retired.clear()
            # Start beyond everything the controller remembers, so no old frame can match a new one.
            self.seq_next = (last + 1) % P.SEQ_MODULO if last >= 0 else 0
            self.sent_count = self.done_count = 0
        unacked = sum(1 for r in self.inflight.values() if r.queued and r.state == "sent")
        self.credit_ref = (status.free_slots, self.sent_count - unacked, self.done_count)
        for req in self.inflight.values():
            req.sends = 0
            req.due_s = now  # resend all unfinished frames with their own seq
        self.last_status = status

    def fail_all(self, why: str) -> None:
        for req in list(self.inflight.values()):
            self.retire(req, holds_slot=req.state == "acked")
            req.fail(DeviceOperationError(f"{why} with {req.verb} seq {req.seq} outstanding: it may or "
                                          "may not have run"))
        for req in [*self.backlog, *self.priority]:
            req.fail(DeviceOperationError(f"{why} before the command was sent: it has not run"))
        self.inflight.clear()
        self.backlog.clear()
        self.priority.clear()

    # ---- replies -----------------------------------------------------------------------------------------

    def on_reply(self, f: P.Frame, now: float, *, done_margin_s: float, queue_full_backoff_s: float) -> bool:
        """An ACK, NAK, DONE or ERR (or an unknown verb); True if it was a well-formed answer to a frame in
        flight (the controller is alive). DONE_MARGIN_S and QUEUE_FULL_BACKOFF_S are the link's."""
        if f.verb not in ("ACK", "NAK", "DONE", "ERR"):
            self.stray_replies += 1
            return False
        req = self.inflight.get(f.seq)
        if req is None:
            self._on_unmatched(f)
            return False
        try:
            if f.verb == "ACK":
                self._on_ack(req, *P.parse_ack(f), now, done_margin_s)
            elif f.verb == "NAK":
                self._on_nak(req, P.parse_code(f)[0], now, queue_full_backoff_s)
            elif f.verb == "ERR":
                code, detail = P.parse_code(f)
                self._finish(req, f)
                req.fail(command_error(req.verb, f.seq, code, " ".join(detail)))
            else:
                result = result_from(req.verb, f, now)
                self._finish(req, f)
                if isinstance(result, RobotStatus):
                    self.last_status = result
                req.finish(result)
        except RobotFrameError as exc:
            self._on_malformed(req, f, exc)
            return False
        return True

    def _on_unmatched(self, f: P.Frame) -> None:
        holds_slot = self.retired.get(f.seq)
        if holds_slot is None:
            self.stray_replies += 1
            return
        self.late_replies += 1
        log.info("robot_reply_late", frame=f.body().decode())
        if f.verb in ("DONE", "ERR") and holds_slot:
            self.retired[f.seq] = False
            self.done_count += 1  # the controller has now freed the slot it held

    def retire(self, req: Request, *, holds_slot: bool) -> None:
        """Forget a command that failed before the controller said it finished; keep its seq, so that what
        the controller still says about it counts as late, and a late DONE/ERR gives its credit back."""
        self.inflight.pop(req.seq, None)
        self.retired.pop(req.seq, None)
        self.retired[req.seq] = holds_slot and req.queued
        while len(self.retired) > P.DUPLICATE_MEMORY:
            self.retired.popitem(last=False)

    def _on_malformed(self, req: Request, f: P.Frame, exc: RobotFrameError) -> None:
        self.malformed_replies += 1
        body = f.body().decode()
        log.warning("robot_reply_malformed", verb=req.verb, seq=f.seq, reply=body, error=str(exc))
        if f.verb in ("DONE", "ERR"):
            self._finish(req, f)  # it did finish; only what it reported cannot be read
            self.retire(req, holds_slot=False)  # a repeat of that reply is late, not stray
            fate = "it finished, its result unreadable"
        else:
            self.retire(req, holds_slot=f.verb == "ACK")
            fate = "it may or may not run"
        req.fail(RobotProtocolError(f"robot reply {body!r} to {req.verb} seq {f.seq} is malformed: "
                                    f"{exc}; {fate}", reply=body))

    def _on_ack(self, req: Request, free: int, ahead_ms: int, now: float, done_margin_s: float) -> None:
        if req.state == "sent":
            req.state = "acked"
        req.accept(ahead_ms / 1000.0)
        req.due_s = now + ahead_ms / 1000.0 + done_margin_s
        if req.queued:
            self.credit_ref = (free, req.mark, self.done_count)

    def _on_nak(self, req: Request, reason: str, now: float, queue_full_backoff_s: float) -> None:
        self.naks += 1
        if reason == P.NAK_BAD_CRC:
            req.due_s = now
        elif reason == P.NAK_QUEUE_FULL:
            req.sends = 0
            req.due_s = now + queue_full_backoff_s
        else:
            del self.inflight[req.seq]
            if req.queued:
                self.done_count += 1  # never queued by the controller: its credit comes back
            req.fail(RobotRejectedError(f"robot refused {req.line.decode().strip()!r}: NAK {reason}"))

    def _finish(self, req: Request, f: P.Frame) -> None:
        """The controller says the command finished (DONE/ERR): it leaves the window and frees its slot."""
        del self.inflight[f.seq]
        if req.queued:
            self.done_count += 1
        req.accept()
        req.state = "finished"
