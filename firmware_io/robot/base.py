# The robot interface the appliance uses: typed commands, results and a handle per submitted command.
from __future__ import annotations

import abc
import asyncio
from dataclasses import dataclass
from typing import Any, TypeVar

from firmware_io.errors import DeviceOperationError


@dataclass(frozen=True, slots=True)
class RobotPose:
    """Tool pose in the robot frame (mm, tool yaw in degrees ccw from +x_robot)."""

    x_mm: float
    y_mm: float
    z_mm: float
    theta_deg: float


@dataclass(frozen=True, slots=True)
class RobotStatus:
    pose: RobotPose
    vacuum: bool  # vacuum sensed at the gripper
    holding: bool
    homed: bool
    free_slots: int  # controller queue credits
    slots: int  # controller queue capacity
    boot_id: str
    t_s: float  # host time the status arrived
    count: int | None = None  # the controller's encoder count as it answered (None: it does not say)


@dataclass(frozen=True, slots=True)
class CountReading:
    """The controller's encoder count (``cnt`` of a PONG), read somewhere between the host sending the PING
    (t_send_s) and the PONG arriving (t_rx_s), both host time (firmware_io.runtime.clock)."""

    count: int
    t_send_s: float
    t_rx_s: float
    boot_id: str


@dataclass(frozen=True, slots=True)
class MotionResult:
    seq: int
    pose: RobotPose  # where the arm ended


@dataclass(frozen=True, slots=True)
class PickResult(MotionResult):
    vacuum: bool


@dataclass(frozen=True, slots=True)
class PlaceResult(MotionResult):
    count: int  # controller encoder count when the component was released


# ---- commands ----------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Home:
    pass


@dataclass(frozen=True, slots=True)
class Move:
    x_mm: float
    y_mm: float
    z_mm: float
    theta_deg: float


@dataclass(frozen=True, slots=True)
class Pick:
    """From the dispenser (supply station): go there, lower, vacuum on, lift."""


@dataclass(frozen=True, slots=True)
class PlaceTrack:
    """Place on the moving belt: the robot-frame pose the target point had when the encoder read `count`."""

    x_mm: float
    y_mm: float
    theta_deg: float
    count: int


@dataclass(frozen=True, slots=True)
class Release:
    pass


@dataclass(frozen=True, slots=True)
class SetBelt:
    """Conveyor tracking set-up: belt forward direction in the robot frame, encoder ticks per mm."""

    dir_deg: float
    ticks_per_mm: float


RobotCommand = Home | Move | Pick | PlaceTrack | Release | SetBelt


class MotionHandle(abc.ABC):
    """A submitted command. `accepted()` returns once the controller has queued it (ACK); `result()` once it
    finished, raising a RobotCommandError subclass for ERR, DeviceTimeoutError, or DeviceOperationError."""

    seq: int | None  # None until the link has sent it
    command: RobotCommand

    @abc.abstractmethod
    async def accepted(self) -> None: ...

    @abc.abstractmethod
    async def result(self) -> MotionResult: ...

    @abc.abstractmethod
    def done(self) -> bool: ...

    @property
    @abc.abstractmethod
    def ahead_s(self) -> float | None:
        """The controller's estimate at ACK of the time until this command finishes (None before the ACK)."""


def quiet(fut: asyncio.Future[Any]) -> None:
    # A failure nobody awaited (e.g. accepted() of a command whose result() was awaited) is not an error.
    if not fut.cancelled():
        fut.exception()


class PendingHandle(MotionHandle):
    """A MotionHandle resolved by its backend: `accept(ahead_s)` at the ACK, `finish(result)` at the end, or
    `fail(exc)`; an outcome nobody awaits is not an unretrieved-exception error. Created on a running loop."""

    def __init__(self, command: RobotCommand) -> None:
        loop = asyncio.get_running_loop()
        self.command = command
        self.seq = None
        self._ahead: float | None = None
        self._accepted: asyncio.Future[None] = loop.create_future()
        self._result: asyncio.Future[Any] = loop.create_future()
        self._accepted.add_done_callback(quiet)
        self._result.add_done_callback(quiet)

    async def accepted(self) -> None:
        await asyncio.shield(self._accepted)

    async def result(self) -> Any:
        return await asyncio.shield(self._result)

    def done(self) -> bool:
        return self._result.done()

    @property
    def ahead_s(self) -> float | None:
        return self._ahead

    def accept(self, ahead_s: float | None = None) -> None:
        """The controller queued the command (ACK): `accepted()` returns; `ahead_s` is its estimate."""
        if ahead_s is not None:
            self._ahead = ahead_s
        if not self._accepted.done():
            self._accepted.set_result(None)

    def finish(self, result: Any) -> None:
        """The command finished with `result` (accepted too, if its ACK never came)."""
        self.accept()
        if not self._result.done():
            self._result.set_result(result)

    def fail(self, exc: BaseException) -> None:
        """The command failed (or its fate is unknown): `accepted()` and `result()` raise `exc`."""
        for fut in (self._accepted, self._result):
            if not fut.done():
                fut.set_exception(exc)


class Robot(abc.ABC):
    """A robot arm with a suction gripper, a dispenser and belt tracking. Commands run in submission order;
    several may be outstanding (the controller queues them), which `submit` exposes for pipelining."""

    @abc.abstractmethod
    def submit(self, command: RobotCommand) -> MotionHandle:
        """Queue `command` for sending (in order, respecting the window and the controller's credits)."""

    @abc.abstractmethod
    async def status(self) -> RobotStatus: ...

    @abc.abstractmethod
    async def close(self) -> None: ...

    async def home(self) -> MotionResult:
        return await self.submit(Home()).result()

    async def move(self, x_mm: float, y_mm: float, z_mm: float, theta_deg: float) -> MotionResult:
        return await self.submit(Move(x_mm, y_mm, z_mm, theta_deg)).result()

    async def pick(self) -> PickResult:
        return _expect(await self.submit(Pick()).result(), PickResult)

    async def place(self, x_mm: float, y_mm: float, theta_deg: float, count: int) -> PlaceResult:
        return _expect(await self.submit(PlaceTrack(x_mm, y_mm, theta_deg, count)).result(), PlaceResult)

    async def release(self) -> MotionResult:
        return await self.submit(Release()).result()

    async def set_belt(self, dir_deg: float, ticks_per_mm: float) -> None:
        await self.submit(SetBelt(dir_deg, ticks_per_mm)).result()


_R = TypeVar("_R", bound=MotionResult)


def _expect(result: MotionResult, kind: type[_R]) -> _R:
    if not isinstance(result, kind):
        raise DeviceOperationError(f"robot backend returned {type(result).__name__}, "
                                   f"expected {kind.__name__}")
    return result
