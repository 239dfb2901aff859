# The simulated robot controller: the arm cell of robot_cell.py behind the line protocol, on a real pty.
"""Simulated robot controller speaking firmware_io.robot.protocol on a pseudo-terminal.

The controller owns a pty (os.openpty, raw mode) and reads the master side with loop.add_reader; the host
opens `port_path`, a symlink in a temporary directory pointing at the current slave device, the way a udev
rule names a USB serial adapter. `vanish()` closes the pty (the adapter is unplugged) and `reappear()` opens
a new one and re-points the symlink (it re-enumerates); the controller itself keeps running, with its queue
and its memory of recent frames, so a host that resends after reconnecting never moves the arm twice.
Geometry, outcomes and placement: see robot_cell.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import tempfile
import tty
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from firmware_io.robot import protocol as P
from firmware_io.robot.errors import RobotFrameError
from firmware_io.sim.plant.robot_arm import ReachError
from firmware_io.sim.plant.robot_cell import HOME_JOINTS, ArmCell, CommandFailed, RobotMount, SupplyStation

__all__ = ["RobotMount", "SimRobot", "SupplyStation"]

log = structlog.get_logger(__name__)

FALL_SCATTER_MM = 8.0  # a part let go at travel height lands this far (sigma, per axis) from under the tool

READ_CHUNK = 4096


@dataclass(slots=True)
class _Entry:
    seq: int
    body: bytes
    frame: P.Frame
    estimate_s: float = 0.0
    final: P.Frame | None = None



def _detail_tokens(text: str, budget_chars: int = 100) -> tuple[str, ...]:
    """Free text as frame arguments (one per word), short enough for a line."""
    out: list[str] = []
    for word in text.split():
        token = "".join(c if c.isascii() and c.isprintable() and c != "*" else "_" for c in word)
        token = token[: P.MAX_ARG_CHARS]
        budget_chars -= len(token) + 1
        if budget_chars < 0:
            break
        out.append(token)
    return tuple(out)


class SimRobot(ArmCell):
    """The controller. Construct, `await start()`, hand `port_path` to the host link, `await close()`."""

    def __init__(
        self,
        world: Any,
        make_component: Callable[[np.random.Generator], Any],
        *,
        queue_slots: int = 4,
        link_dir: str | os.PathLike[str] | None = None,
        **arm: Any,
    ) -> None:
        """`arm`: the arm, gripper and dispensers' keywords (ArmCell: geometry, mount, supply, more_stations,
        speed_factor, pick_fail_rate, drop_rate, repeatability_mm/_deg, encoder_ticks_per_mm,
        belt_half_width_mm, seed, clock); `queue_slots` the controller's command credits, `link_dir` where
        its pseudo-terminal's link is made."""
        super().__init__(world, make_component, **arm)
        if queue_slots < 1:
            raise ValueError(f"SimRobot queue_slots={queue_slots} must be >= 1")
        self.queue_slots = queue_slots
        self.boot_id = f"{int(self.rng.integers(0, 2**32)):08x}"
        self._link_dir = Path(link_dir if link_dir is not None else tempfile.mkdtemp(prefix="simrobot-"))
        self.port_path = str(self._link_dir / "robot0")
        self._decoder = P.LineDecoder()
        self._queue: deque[_Entry] = deque()
        self._running: _Entry | None = None
        self._running_end_s = 0.0
        self._plan_end = HOME_JOINTS  # where the last queued command is expected to leave the arm
        self._memory: OrderedDict[int, _Entry] = OrderedDict()
        self._newest_seq: int | None = None
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.device_path: str | None = None
        self._out = bytearray()
        self._writer_on = False
        self._stall_until_s = 0.0
        self._stall_handle: asyncio.TimerHandle | None = None
        self._drop: dict[str, int] = {}
        # what happened, for tests and benchmarks
        self.executed: list[tuple[int, str, tuple[str, ...]]] = []
        self.duplicates = 0
        self.naks: list[tuple[int, str]] = []
        self.rejected_lines = 0
        self.handler_errors = 0  # frames whose handling raised (answered NAK BAD_ARGS, logged)
        self._replies = 0  # replies sent (or dropped by fault injection) so far
        # Parts lost in transit: (time, where it landed in the world; None: beside the belt, on the floor)
        self.fallen: list[tuple[float, Any | None]] = []

    # ---- a part lost in transit falls where the arm was ----------------------------------------------------

    @property
    def held(self) -> Any:
        return getattr(self, "_held_part", None)

    @held.setter
    def held(self, value: Any) -> None:
        # The arm cell lets go of the part mid-move when the vacuum is lost (ERR DROPPED); a release or a
        # place happens at rest. A part let go mid-move falls from under the tool onto whatever is below.
        old = self.held
        self._held_part = value
        if old is not None and value is None and getattr(self, "_move", None) is not None:
            self._fall(old)

    def _fall(self, part: Any) -> None:
        t_s = self.clock()
        tool = self.pose_now()
        c, s = math.cos(math.radians(tool.theta_deg)), math.sin(math.radians(tool.theta_deg))
        x_mm = tool.x_mm + c * part.du_mm - s * part.dv_mm + float(self.rng.normal(0.0, FALL_SCATTER_MM))
        y_mm = tool.y_mm + s * part.du_mm + c * part.dv_mm + float(self.rng.normal(0.0, FALL_SCATTER_MM))
        theta_deg = tool.theta_deg + part.dtheta_deg + float(self.rng.uniform(-180.0, 180.0))
        x_b, y_b, th_b = self.mount.to_belt(x_mm, y_mm, theta_deg, float(self.world.belt.position_mm(t_s)))
        if abs(y_b) > self.belt_half_width_mm:
            self.fallen.append((t_s, None))
            log.info("sim.part_fell", where="beside the belt", x_robot_mm=round(x_mm, 1),
                     y_robot_mm=round(y_mm, 1))
            return
        placed = self.world.place(part.item, x_b, y_b, th_b % 360.0)
        self.fallen.append((t_s, placed))
        log.info("sim.part_fell", where="on the belt or what lies on it", x_b_mm=round(x_b, 1),
                 y_b_mm=round(y_b, 1))

    # ---- life cycle ----------------------------------------------------------------------------------------

    async def start(self) -> None:
        self._open_pty()
        self._task = asyncio.get_running_loop().create_task(self._executor(), name="simrobot-executor")
        for station in self.stations:
            self._prepare_next_component(station)

    async def close(self) -> None:
        self._close_pty()
        await self._close_dispenser()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.port_path)

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        # The controller keeps its own slave fd open: without it the master would report hang-up (and spin the
        # reader) whenever the host has the port closed.
        self._master, self._slave = master, slave
        self.device_path = os.ttyname(slave)
        tmp = self.port_path + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.device_path, tmp)
        os.replace(tmp, self.port_path)
        asyncio.get_running_loop().add_reader(master, self._on_readable)

    def _close_pty(self) -> None:
        loop = asyncio.get_running_loop()
        if self._master is not None:
            loop.remove_reader(self._master)
            if self._writer_on:
                loop.remove_writer(self._master)
                self._writer_on = False
            os.close(self._master)
            self._master = None
        if self._slave is not None:
            os.close(self._slave)
            self._slave = None
        self._out.clear()

    # ---- fault injection -----------------------------------------------------------------------------------

    def vanish(self) -> None:
        """The USB adapter is unplugged: the pty closes (the host sees an I/O error) and its symlink goes, as
        udev removes a by-id link (a stale one could reach a recycled /dev/pts number); the arm goes on."""
        self._close_pty()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.port_path)

    def reappear(self) -> None:
        """The adapter re-enumerates: a new pty, `port_path` re-pointed at it."""
        if self._master is None:
            self._open_pty()

    def inject_garbage(self, data: bytes = b"\x00\xff#noise@@\x7f garbage\n") -> None:
        """Bytes that are no frame, sent to the host in line with the replies."""
        self._emit(data)

    def drop_replies(self, verb: str, count: int = 1) -> None:
        """The next `count` replies with this verb (ACK, DONE, ERR, PONG, NAK) are never sent."""
        self._drop[verb] = self._drop.get(verb, 0) + count

    def stall(self, seconds: float) -> None:
        """Hold every outgoing byte for `seconds` (then send them in order), as a busy controller would."""
        self._stall_until_s = max(self._stall_until_s, self.clock() + seconds)
        if self._stall_handle is not None:
            self._stall_handle.cancel()
        self._stall_handle = asyncio.get_running_loop().call_later(seconds, self._flush)

    def power_cycle(self) -> None:
        """The controller restarts: queue and frame memory lost, new boot id, arm not homed, gripper off."""
        self._reset_arm()
        self._queue.clear()
        self._memory.clear()
        self._newest_seq = None
        self.boot_id = f"{int(self.rng.integers(0, 2**32)):08x}"
        self.count_origin_ticks += self.encoder_count(self.clock())  # its counter restarts at 0
        if self._task is not None:
            self._task.cancel()
            self._task = asyncio.get_running_loop().create_task(self._executor(), name="simrobot-executor")
        self._running = None

    # ---- line I/O ------------------------------------------------------------------------------------------

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, READ_CHUNK) if self._master is not None else b""
        except BlockingIOError:
            return
        except OSError:
            return  # EIO while the host side is in transition; the controller keeps its slave open
        for item in self._decoder.feed(data):
            if isinstance(item, RobotFrameError):
                self.rejected_lines += 1
                if item.reason == P.NAK_BAD_CRC and item.seq is not None:
                    self._nak(item.seq, P.NAK_BAD_CRC)
                continue
            replies = self._replies
            try:
                self._on_frame(item)
            except Exception:  # whatever one frame does, the rest of the read is still served
                self.handler_errors += 1
                log.exception("simrobot_frame_failed", frame=item.body().decode())
                if self._replies == replies:  # unanswered: refused, like any frame it cannot work with
                    self._nak(item.seq, P.NAK_BAD_ARGS)

    def _send(self, frame: P.Frame) -> None:
        self._replies += 1
        if self._drop.get(frame.verb, 0) > 0:
            self._drop[frame.verb] -= 1
            return
        self._emit(P.encode(frame))

    def _emit(self, data: bytes) -> None:
        if self._master is None:
            return  # unplugged: the bytes go nowhere
        self._out += data
        self._flush()

    def _flush(self) -> None:
        if self._master is None or not self._out or self.clock() < self._stall_until_s:
            return
        try:
            n = os.write(self._master, self._out)
        except BlockingIOError:
            n = 0
        except OSError:
            self._out.clear()
            return
        del self._out[:n]
        loop = asyncio.get_running_loop()
        if self._out and not self._writer_on:
            loop.add_writer(self._master, self._flush)
            self._writer_on = True
        elif not self._out and self._writer_on:
            loop.remove_writer(self._master)
            self._writer_on = False

    def _nak(self, seq: int, reason: str) -> None:
        self.naks.append((seq, reason))
        self._send(P.Frame(seq, "NAK", (reason,)))

    # ---- frame handling ------------------------------------------------------------------------------------

    def _on_frame(self, frame: P.Frame) -> None:
        verb = frame.verb
        if verb not in P.COMMAND_ARITY:
            self._nak(frame.seq, P.NAK_UNKNOWN_VERB)
            return
        if verb == "PING":
            self._send(P.Frame(frame.seq, "PONG", P.fmt_fields(self.status_fields())))
            return
        try:
            self._check_args(frame)
        except RobotFrameError:
            self._nak(frame.seq, P.NAK_BAD_ARGS)
            return
        if verb == "STATUS":
            self._send(P.Frame(frame.seq, "ACK", (str(self._free()), str(round(self._ahead_s() * 1000)))))
            self._send(P.Frame(frame.seq, "DONE", P.fmt_fields(self.status_fields())))
            return
        body = frame.body()
        old = self._memory.get(frame.seq)
        if old is not None and old.body == body and self._behind(frame.seq) < P.DUPLICATE_MEMORY:
            self.duplicates += 1
            if old.final is not None:
                self._send(old.final)
            else:
                self._ack(old)
            return
        if len(self._queue) + (self._running is not None) >= self.queue_slots:
            self._nak(frame.seq, P.NAK_QUEUE_FULL)
            return
        entry = _Entry(frame.seq, body, frame)
        entry.estimate_s = self._estimate_s(frame)
        self._remember(entry)
        self._queue.append(entry)
        self._ack(entry)
        self._wake.set()

    def _check_args(self, frame: P.Frame) -> None:
        n = P.COMMAND_ARITY[frame.verb]
        if frame.verb == "PICK":
            if P.parse_pick(frame) >= len(self.stations):
                raise RobotFrameError(P.NAK_BAD_ARGS, f"PICK {frame.args[0]}: this cell has "
                                                      f"{len(self.stations)} dispenser(s)", seq=frame.seq)
            return
        if n == 0:
            if frame.args:
                raise RobotFrameError(P.NAK_BAD_ARGS, f"{frame.verb} takes no arguments", seq=frame.seq)
            return
        values = P.parse_nums(frame, n)  # finite, decimal and within the protocol's limits
        if frame.verb == "BELT" and not 1.0 <= values[1] <= 1e5:
            raise RobotFrameError(P.NAK_BAD_ARGS, "BELT ticks_per_mm must be 1..1e5", seq=frame.seq)
        if frame.verb == "PLACE_TRACK" and P.read_int(frame.args[3]) is None:
            raise RobotFrameError(P.NAK_BAD_ARGS, f"PLACE_TRACK count {frame.args[3]!r} must be an integer",
                                  seq=frame.seq)

    def _behind(self, seq: int) -> int:
        return 0 if self._newest_seq is None else (self._newest_seq - seq) % P.SEQ_MODULO

    def _remember(self, entry: _Entry) -> None:
        if self._newest_seq is None or (entry.seq - self._newest_seq) % P.SEQ_MODULO < P.SEQ_MODULO // 2:
            self._newest_seq = entry.seq
        self._memory.pop(entry.seq, None)
        self._memory[entry.seq] = entry
        for seq in [s for s, e in self._memory.items() if e.final is not None
                    and self._behind(s) >= P.DUPLICATE_MEMORY]:
            del self._memory[seq]

    def _free(self) -> int:
        return self.queue_slots - len(self._queue) - (self._running is not None)

    def _ahead_s(self, upto: _Entry | None = None) -> float:
        total = max(0.0, self._running_end_s - self.clock()) if self._running is not None else 0.0
        for e in self._queue:
            total += e.estimate_s
            if e is upto:
                break
        return total

    def _ack(self, entry: _Entry) -> None:
        ahead_ms = round(self._ahead_s(entry) * 1000)
        self._send(P.Frame(entry.seq, "ACK", (str(self._free()), str(ahead_ms))))

    def status_fields(self) -> dict[str, object]:
        pose = self.pose_now()
        return {"x": pose.x_mm, "y": pose.y_mm, "z": pose.z_mm, "th": pose.theta_deg, "vac": self.vacuum,
                "hold": self.held is not None, "free": self._free(), "slots": self.queue_slots,
                "homed": self.homed, "last": -1 if self._newest_seq is None else self._newest_seq,
                "boot": self.boot_id, "cnt": self.encoder_count(self.clock())}

    def _estimate_s(self, frame: P.Frame) -> float:
        """Duration of `frame` queued behind the others, for ACK's ahead_ms: joint moves chained from where
        the previous queued command will leave the arm (tracking approximated by the belt speed now)."""
        start = self._plan_end if (self._queue or self._running is not None) else self._joints
        try:
            duration_s, self._plan_end = self._estimate(frame, start)
        except (ReachError, RobotFrameError, ArithmeticError, ValueError):
            return 0.0  # it will fail at once
        return duration_s / self.speed_factor

    # ---- execution -----------------------------------------------------------------------------------------

    async def _executor(self) -> None:
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            entry = self._queue.popleft()
            self._running = entry
            self._running_end_s = self.clock() + entry.estimate_s
            frame = entry.frame
            self.executed.append((frame.seq, frame.verb, frame.args))
            try:
                fields = await self._execute(frame)
                entry.final = P.Frame(frame.seq, "DONE", P.fmt_fields(fields))
            except CommandFailed as failed:
                args = (failed.code, *_detail_tokens(failed.detail))
                entry.final = P.Frame(frame.seq, "ERR", args)
            except Exception as exc:  # a simulator bug or a failing make_component: report it, keep serving
                log.exception("simrobot_command_failed", seq=frame.seq, verb=frame.verb)
                entry.final = P.Frame(frame.seq, "ERR", ("INTERNAL", *_detail_tokens(repr(exc))))
            finally:
                self._running = None
                self._move = None
                self._tracking = None
            self._send(entry.final)
