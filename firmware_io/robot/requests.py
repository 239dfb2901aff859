# The robot link's commands as frames and its replies as results, and the record of one command sent.
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from firmware_io.robot import protocol as P
from firmware_io.robot.base import (
    Home,
    MotionResult,
    Move,
    PendingHandle,
    Pick,
    PickResult,
    PlaceResult,
    PlaceTrack,
    Release,
    RobotCommand,
    RobotPose,
    RobotStatus,
    SetBelt,
)


@dataclass(frozen=True, slots=True)
class PickFrom(Pick):
    """Pick from supply station ``dispenser`` of a cell with several (``PICK n``); 0 is the bare PICK."""

    dispenser: int = 0


def frame_for(command: RobotCommand | str, seq: int) -> P.Frame:
    """The frame that sends `command` (a RobotCommand, or "STATUS") as sequence number `seq`."""
    f = P.fmt_num
    if isinstance(command, Home):
        return P.Frame(seq, "HOME")
    if isinstance(command, Move):
        return P.Frame(seq, "MOVE", (f(command.x_mm), f(command.y_mm), f(command.z_mm), f(command.theta_deg)))
    if isinstance(command, Pick):
        return P.Frame(seq, "PICK", P.pick_args(getattr(command, "dispenser", 0)))
    if isinstance(command, PlaceTrack):
        return P.Frame(seq, "PLACE_TRACK", (f(command.x_mm), f(command.y_mm), f(command.theta_deg),
                                            P.fmt_count(command.count)))
    if isinstance(command, Release):
        return P.Frame(seq, "RELEASE")
    if isinstance(command, SetBelt):
        return P.Frame(seq, "BELT", (f(command.dir_deg), f(command.ticks_per_mm, 6)))
    if command == "STATUS":
        return P.Frame(seq, "STATUS")
    raise TypeError(f"not a robot command: {command!r}")


def checked_frame(command: RobotCommand | str, seq: int) -> P.Frame:
    """The command's frame, its numbers checked against the protocol's limits as the controller checks them
    (so the host never sends what the controller must refuse)."""
    frame = frame_for(command, seq)
    if frame.verb in P.COMMAND_LIMITS:
        P.parse_nums(frame, len(frame.args))
    return frame


def _pose(fields: dict[str, str]) -> RobotPose:
    return RobotPose(*P.field_pose(fields))


def status_from(fields: dict[str, str], t_s: float) -> RobotStatus:
    """The status fields of a PONG or of STATUS's DONE, every one checked (RobotFrameError naming it)."""
    pose = _pose(fields)
    slots = P.field_int(fields, "slots", 1, P.MAX_QUEUE_SLOTS)
    free = P.field_int(fields, "free", 0, slots)
    P.field_int(fields, "last", -1, P.SEQ_MODULO - 1)
    cnt = P.field_count(fields, "cnt") if "cnt" in fields else None
    return RobotStatus(pose, P.field_flag(fields, "vac"), P.field_flag(fields, "hold"),
                       P.field_flag(fields, "homed"), free, slots, P.field_token(fields, "boot"), t_s, cnt)


def result_from(verb: str, f: P.Frame, now: float) -> Any:
    """The result a DONE reports for a command `verb` (RobotFrameError if a field does not read)."""
    fields = P.parse_fields(f.args)
    if verb == "STATUS":
        return status_from(fields, now)
    if verb == "PICK":
        return PickResult(f.seq, _pose(fields), P.field_flag(fields, "vac"))
    if verb == "PLACE_TRACK":
        return PlaceResult(f.seq, _pose(fields), P.field_count(fields, "count"))
    return MotionResult(f.seq, _pose(fields))


class Request(PendingHandle):
    """One command on its way through the link: new -> sent -> acked -> finished."""

    def __init__(self, command: RobotCommand | str) -> None:
        super().__init__(command)  # type: ignore[arg-type]
        self.queued = command != "STATUS"  # STATUS is answered at once, not queued by the controller
        self.frame: P.Frame | None = None
        self.line = b""
        self.state = "new"
        self.sends = 0  # transmissions without an ACK since the last (re)connect
        self.due_s = math.inf
        self.first_send_s: float | None = None
        self.mark = 0  # the table's sent count right after the first transmission (credit accounting)

    @property
    def verb(self) -> str:
        return self.frame.verb if self.frame is not None else ""

    def fail(self, exc: BaseException) -> None:
        self.state = "finished"
        super().fail(exc)
