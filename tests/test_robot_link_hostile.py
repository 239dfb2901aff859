# The robot link against a hostile controller on a real pty: malformed replies, garbage, strays, late lines.
from __future__ import annotations

import asyncio
import contextlib
import os
import time
import tty
from collections.abc import Callable

import pytest
import pytest_asyncio

from firmware_io.errors import DeviceInitError, DeviceOperationError, DeviceTimeoutError
from firmware_io.robot import protocol as P
from firmware_io.robot.base import Move, Pick, PickResult, PlaceResult, PlaceTrack, RobotStatus
from firmware_io.robot.errors import RobotProtocolError
from firmware_io.robot.link import RobotLink

POSE = ("x=1.000", "y=2.000", "z=3.000", "th=4.000")


class FastLink(RobotLink):
    """The link with its timeouts shrunk for tests."""

    ACK_TIMEOUT_S = 0.08
    DONE_MARGIN_S = 0.15
    DONE_POLL_S = 0.15
    HEARTBEAT_INTERVAL_S = 0.1
    SILENCE_TIMEOUT_S = 0.6
    HANDSHAKE_TIMEOUT_S = 0.2
    RECONNECT_INITIAL_S = 0.05
    RECONNECT_MAX_S = 0.2
    OUTAGE_LIMIT_S = 0.8


def line(seq: int, verb: str, *args: str, crc_ok: bool = True) -> bytes:
    """A reply frame's bytes, built by hand so that it may say anything (the encoder refuses some of it)."""
    body = " ".join((str(seq), verb, *args)).encode("ascii")
    crc = P.crc16(body) ^ (0 if crc_ok else 0x0101)
    return body + b" *" + b"%04X" % crc + b"\n"


class PtyPeer:
    """A controller written for the test, on a pseudo-terminal: it decodes the host's frames and writes back
    whatever raw bytes `answer(frame)` returns. The default answer is a well-behaved controller that ACKs and
    finishes every command at once and answers a resend of a finished command with the same final line."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.boot = "0badc0de"
        self.dec = P.LineDecoder()
        self.frames: list[P.Frame] = []
        self.finals: dict[int, bytes] = {}
        self.answer: Callable[[P.Frame], bytes] = self.normal
        self.done_args: dict[str, tuple[str, ...]] = {}  # verb -> DONE arguments instead of the normal ones
        self.ack_args: tuple[str, ...] = ("3", "10")
        asyncio.get_running_loop().add_reader(self.master, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except OSError:
            return
        for item in self.dec.feed(data):
            if isinstance(item, P.Frame):
                self.frames.append(item)
                self.write(self.answer(item))

    def write(self, data: bytes) -> None:
        if data:
            os.write(self.master, data)

    def pong_args(self) -> tuple[str, ...]:
        return (*POSE, "vac=0", "hold=0", "free=4", "slots=4", "homed=1", "last=-1", f"boot={self.boot}",
                "cnt=1000")

    def normal(self, f: P.Frame) -> bytes:
        if f.verb == "PING":
            return line(f.seq, "PONG", *self.pong_args())
        if f.seq in self.finals:
            return self.finals[f.seq]
        default = {"PICK": (*POSE, "vac=1"), "PLACE_TRACK": (*POSE, "count=1234"),
                   "STATUS": self.pong_args()}.get(f.verb, POSE)
        final = line(f.seq, "DONE", *self.done_args.get(f.verb, default))
        if f.verb != "STATUS":
            self.finals[f.seq] = final
        return line(f.seq, "ACK", *self.ack_args) + final

    def sent(self, verb: str) -> list[P.Frame]:
        return [f for f in self.frames if f.verb == verb]

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.master)
        os.close(self.master)
        os.close(self.slave)


@pytest_asyncio.fixture
async def peer():
    p = PtyPeer()
    yield p
    p.close()


@pytest_asyncio.fixture
async def link(peer):
    lk = await FastLink.connect(peer.path)
    yield lk
    await asyncio.wait_for(lk.close(), 2.0)


async def _fails(awaitable, exc_type: type[BaseException], match: str, within_s: float) -> BaseException:
    """The awaitable raises exc_type (message matching `match`) within `within_s`; returns the exception."""
    t0 = time.monotonic()
    with pytest.raises(exc_type, match=match) as info:
        await asyncio.wait_for(awaitable, within_s + 1.0)
    assert time.monotonic() - t0 <= within_s, f"took {time.monotonic() - t0:.2f} s"
    return info.value


# ---- malformed replies to a command fail it at once and the link goes on ----------------------------------

@pytest.mark.asyncio
@pytest.mark.parametrize("verb, command, done_args, why", [
    ("MOVE", Move(1, 2, 3, 4), ("x=1.000", "junk"), "not key=value"),
    ("MOVE", Move(1, 2, 3, 4), ("x=1.000",), "no field 'y'"),
    ("MOVE", Move(1, 2, 3, 4), ("x=abc", "y=2", "z=3", "th=4"), "x='abc'"),
    ("MOVE", Move(1, 2, 3, 4), ("x=nan", "y=2", "z=3", "th=4"), "x='nan'"),
    ("MOVE", Move(1, 2, 3, 4), ("x=1", "y=-inf", "z=3", "th=4"), "y='-inf'"),
    ("MOVE", Move(1, 2, 3, 4), ("x=1e308", "y=2", "z=3", "th=4"), "x='1e308'"),
    ("MOVE", Move(1, 2, 3, 4), ("x=1", "y=2", "z=3", "th=1e9"), "th='1e9'"),
    ("PICK", Pick(), (*POSE, "vac=2"), "vac='2'"),
    ("PICK", Pick(), POSE, "no field 'vac'"),
    ("PLACE_TRACK", PlaceTrack(1, 2, 3, 4), (*POSE, "count=inf"), "count='inf'"),
    ("PLACE_TRACK", PlaceTrack(1, 2, 3, 4), (*POSE, "count=12.5"), "count='12.5'"),
    ("PLACE_TRACK", PlaceTrack(1, 2, 3, 4), (*POSE, "count=" + "9" * 30), "count='9999"),
])
async def test_malformed_done_fails_the_command_at_once(peer, link, verb, command, done_args, why):
    peer.done_args[verb] = done_args
    handle = link.submit(command)
    exc = await _fails(handle.result(), RobotProtocolError, why, within_s=0.5)
    assert f"DONE {' '.join(done_args)}" in exc.reply and "malformed" in str(exc)
    assert link.stats().malformed_replies == 1 and link.stats().resends == 0 and link.stats().polls == 0
    del peer.done_args[verb]
    result = await asyncio.wait_for(link.submit(command).result(), 1.0)
    assert result.pose.x_mm == 1.0 and link.stats().malformed_replies == 1  # the link goes on


@pytest.mark.asyncio
async def test_well_formed_results_of_every_kind_still_read(peer, link):
    picked = await asyncio.wait_for(link.pick(), 1.0)
    placed = await asyncio.wait_for(link.place(1.0, 2.0, 3.0, 99), 1.0)
    status = await asyncio.wait_for(link.status(), 1.0)
    assert isinstance(picked, PickResult) and picked.vacuum
    assert isinstance(placed, PlaceResult) and placed.count == 1234
    assert isinstance(status, RobotStatus) and status.count == 1000 and status.homed and status.slots == 4
    assert link.stats().malformed_replies == 0 and link.stats().stray_replies == 0


@pytest.mark.asyncio
@pytest.mark.parametrize("ack_args, why", [
    (("nan", "10"), "free='nan'"),
    (("3", "-5"), "ahead_ms='-5'"),
    (("3", "1e3"), "ahead_ms='1e3'"),
    (("3",), "takes 2"),
    (("100000", "10"), "free='100000'"),
])
async def test_malformed_ack_fails_the_command_at_once(peer, link, ack_args, why):
    peer.ack_args = ack_args
    exc = await _fails(link.move(1, 2, 3, 4), RobotProtocolError, why, within_s=0.5)
    assert f"ACK {' '.join(ack_args)}" in exc.reply and link.stats().malformed_replies == 1
    await asyncio.sleep(0.05)  # its DONE arrives after the command was failed: a late reply, counted
    assert link.stats().late_replies == 1
    peer.ack_args = ("3", "10")
    assert (await asyncio.wait_for(link.move(1, 2, 3, 4), 1.0)).seq == 1


@pytest.mark.asyncio
@pytest.mark.parametrize("final", [("ERR",), ("NAK",), ("NAK", "BAD_ARGS", "extra")])
async def test_err_or_nak_without_its_code_is_malformed(peer, link, final):
    peer.answer = lambda f: (line(f.seq, "PONG", *peer.pong_args()) if f.verb == "PING"
                             else line(f.seq, *final))
    await _fails(link.move(1, 2, 3, 4), RobotProtocolError, "malformed", within_s=0.5)
    assert link.stats().malformed_replies == 1


@pytest.mark.asyncio
async def test_status_with_non_finite_or_inconsistent_fields_fails(peer, link):
    for bad in ("x=inf", "free=5", "last=300", "hold=yes", "boot=", "cnt=nan"):
        key = bad.split("=")[0]
        args = tuple(bad if a.startswith(key + "=") else a for a in peer.pong_args())
        peer.done_args["STATUS"] = args
        await _fails(link.status(), RobotProtocolError, f"{key}=", within_s=0.5)
    assert link.stats().malformed_replies == 6
    del peer.done_args["STATUS"]
    assert (await asyncio.wait_for(link.status(), 1.0)).free_slots == 4


# ---- heartbeat answers that do not parse -------------------------------------------------------------------

@pytest.mark.asyncio
async def test_malformed_pong_at_the_handshake_is_an_init_error(peer):
    peer.pong_args = lambda: (*POSE, "vac=0", "hold=0", "free=4", "slots=4", "homed=1", "last=nan",
                              "boot=0badc0de")
    with pytest.raises(DeviceInitError, match="last='nan'"):
        await asyncio.wait_for(FastLink.connect(peer.path), 2.0)


@pytest.mark.asyncio
async def test_malformed_pongs_do_not_keep_the_link_alive(peer, link):
    readings: list = []
    link.count_listeners.append(readings.append)
    await asyncio.sleep(0.25)
    good = len(readings)
    assert good >= 1
    peer.pong_args = lambda: (*POSE, "vac=0", "hold=0", "free=4", "slots=4", "homed=1", "last=-1",
                              "boot=0badc0de", "cnt=inf")
    await _until(lambda: not link.connected, FastLink.SILENCE_TIMEOUT_S + 0.5)
    assert link.stats().malformed_replies >= 3 and len(readings) == good  # no count from a bad PONG


# ---- a controller that talks but never answers is a link fault --------------------------------------------

def _garbage_only(peer: PtyPeer) -> Callable[[P.Frame], bytes]:
    return lambda f: b"\x00\xfe noise without a trailer\n" + line(f.seq, "DONE", *POSE, crc_ok=False)


def _valid_but_never_an_answer(peer: PtyPeer) -> Callable[[P.Frame], bytes]:
    # Well-formed frames, none of them a reply to anything the host sent.
    return lambda f: (line((f.seq + 100) % 256, "PONG", *peer.pong_args()) + line(f.seq, "HELLO")
                      + line((f.seq + 50) % 256, "ACK", "3", "10"))


@pytest.mark.asyncio
@pytest.mark.parametrize("make_answer, counter", [
    (_garbage_only, "garbage"), (_valid_but_never_an_answer, "stray"),
])
async def test_chatter_without_answers_is_a_link_fault(peer, link, make_answer, counter):
    streaming = True
    answer = make_answer(peer)

    async def chatter() -> None:  # and it keeps talking between the host's frames too
        while streaming:
            peer.write(answer(P.Frame(7, "PING")))
            await asyncio.sleep(0.02)

    normal = peer.normal
    peer.answer = lambda f: line(f.seq, "ACK", "3", "5000") if f.verb == "MOVE" else normal(f)
    handle = link.submit(Move(1, 2, 3, 4))  # a long motion, under way when the controller goes mad
    await asyncio.wait_for(handle.accepted(), 1.0)
    task = asyncio.create_task(chatter())
    try:
        peer.answer = answer
        limit_s = FastLink.SILENCE_TIMEOUT_S + FastLink.OUTAGE_LIMIT_S + FastLink.HEARTBEAT_INTERVAL_S
        exc = await _fails(handle.result(), DeviceOperationError, "no valid reply", within_s=limit_s + 0.8)
        assert "down for more than" in str(exc) and "MOVE seq 0" in str(exc)
        assert not isinstance(exc, RobotProtocolError)
        assert link.stats().reconnect_attempts >= 1
        stats = link.stats()
        if counter == "garbage":
            assert stats.garbage_lines >= 5 and stats.crc_errors >= 5
        else:
            assert stats.stray_replies >= 10 and stats.garbage_lines == 0
        # the controller comes to its senses: the link reconnects and works
        streaming = False
        await task
        peer.answer = peer.normal
        await asyncio.wait_for(link.wait_connected(), 2.0)
        assert (await asyncio.wait_for(link.move(1, 2, 3, 4), 1.0)).pose.x_mm == 1.0
    finally:
        streaming = False
        with contextlib.suppress(BaseException):
            await task


# ---- line faults: each counted, none hangs -----------------------------------------------------------------

@pytest.mark.asyncio
async def test_over_long_reply_line_is_skipped(peer, link):
    normal = peer.normal
    peer.answer = lambda f: (b"7 DONE " + b"x=1.000 " * 40 + b"*0000\n" + normal(f)) if f.verb == "MOVE" \
        else normal(f)
    assert (await asyncio.wait_for(link.move(1, 2, 3, 4), 1.0)).seq == 0
    assert link.stats().long_lines == 1 and link.stats().malformed_replies == 0


@pytest.mark.asyncio
async def test_done_with_a_bad_crc_is_recovered_by_a_poll(peer, link):
    normal = peer.normal
    bad_once = {0}

    def answer(f: P.Frame) -> bytes:
        if f.verb == "MOVE" and f.seq in bad_once:
            bad_once.discard(f.seq)
            normal(f)  # it finished; only its DONE line is damaged
            return line(f.seq, "ACK", "3", "10") + line(f.seq, "DONE", *POSE, crc_ok=False)
        return normal(f)

    peer.answer = answer
    assert (await asyncio.wait_for(link.move(1, 2, 3, 4), 2.0)).seq == 0
    assert link.stats().crc_errors == 1 and link.stats().polls >= 1 and len(peer.sent("MOVE")) >= 2


@pytest.mark.asyncio
async def test_replies_to_unknown_sequence_numbers_are_counted_and_ignored(peer, link):
    normal = peer.normal
    peer.answer = lambda f: (line(200, "DONE", *POSE) + line(201, "ACK", "3", "10") + line(202, "ERR", "X")
                             + normal(f)) if f.verb == "MOVE" else normal(f)
    assert (await asyncio.wait_for(link.move(1, 2, 3, 4), 1.0)).seq == 0
    s = link.stats()
    assert (s.stray_replies, s.late_replies, s.malformed_replies) == (3, 0, 0)


@pytest.mark.asyncio
async def test_reply_after_the_command_timed_out_is_counted_late(peer, link):
    normal = peer.normal
    peer.answer = lambda f: b"" if f.verb == "MOVE" else normal(f)
    await _fails(link.move(1, 2, 3, 4), DeviceTimeoutError, "did not acknowledge MOVE seq 0",
                 within_s=FastLink.MAX_SENDS * FastLink.ACK_TIMEOUT_S + 0.5)
    peer.write(line(0, "ACK", "3", "10") + line(0, "DONE", *POSE))  # it wakes up at last
    await _until(lambda: link.stats().late_replies == 2, 1.0)
    assert link.stats().stray_replies == 0
    peer.answer = normal
    assert (await asyncio.wait_for(link.move(1, 2, 3, 4), 1.0)).seq == 1


async def _until(condition, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.01)
