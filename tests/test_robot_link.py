# The host robot link: window/resend/credits against a scripted in-memory peer; every fault on the pty robot.
from __future__ import annotations

import asyncio
import dataclasses
import gc
import time

import pytest
import pytest_asyncio

from firmware_io.errors import DeviceInitError, DeviceOperationError, DeviceTimeoutError
from firmware_io.robot import link as link_mod
from firmware_io.robot import protocol as P
from firmware_io.robot.base import (
    MotionResult,
    Move,
    PendingHandle,
    PickResult,
    PlaceResult,
    RobotPose,
    RobotStatus,
)
from firmware_io.robot.errors import (
    NoVacuumError,
    OutOfReachError,
    RobotCommandError,
    RobotRejectedError,
    RobotRestartedError,
)
from firmware_io.robot.link import RobotLink, RobotLinkStats
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.items import cucumber_slice
from firmware_io.sim.plant.robot import SimRobot
from firmware_io.sim.plant.world import World


class FastLink(RobotLink):
    """The link with its timeouts shrunk for tests."""

    ACK_TIMEOUT_S = 0.08
    DONE_MARGIN_S = 0.15
    DONE_POLL_S = 0.15
    HEARTBEAT_INTERVAL_S = 0.1
    SILENCE_TIMEOUT_S = 1.0
    HANDSHAKE_TIMEOUT_S = 0.3
    RECONNECT_INITIAL_S = 0.05
    RECONNECT_MAX_S = 0.4
    QUEUE_FULL_BACKOFF_S = 0.05


# ---- a scripted in-memory peer ----------------------------------------------------------------------------

class _MemTransport(asyncio.Transport):
    def __init__(self, peer: ScriptedPeer) -> None:
        super().__init__()
        self.peer = peer
        self._closing = False

    def write(self, data: bytes) -> None:
        if not self._closing:
            self.peer.on_bytes(data)

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if not self._closing:
            self._closing = True
            asyncio.get_running_loop().call_soon(self.peer.protocol.connection_lost, None)

    def get_extra_info(self, name, default=None):
        return default


class ScriptedPeer:
    """A controller written for the test: ACKs, finishes after `run_s`, remembers frames like the real one.
    Knobs: ignore_sends[seq] = n transmissions to ignore; drop_done = seqs whose first DONE is lost;
    never_ack; err[verb] = code; nak[seq] = reason for the first transmission."""

    def __init__(self, *, slots: int = 4, last: int = -1, run_s: float = 0.0) -> None:
        self.slots = slots
        self.last = last
        self.run_s = run_s
        self.boot = "0badc0de"
        self.lines: list[bytes] = []
        self.frames: list[P.Frame] = []
        self.executed: list[int] = []
        self.queue: list[int] = []
        self.max_occupancy = 0
        self.overruns = 0
        self.finals: dict[int, P.Frame] = {}
        self.ignore_sends: dict[int, int] = {}
        self.drop_done: set[int] = set()
        self.never_ack = False
        self.answer_ping = True
        self.err: dict[str, str] = {}
        self.nak: dict[int, str] = {}
        self.dec = P.LineDecoder()
        self.reader: asyncio.StreamReader | None = None
        self.protocol: asyncio.StreamReaderProtocol | None = None
        self._busy = asyncio.Lock()

    async def open(self, **kwargs):
        loop = asyncio.get_running_loop()
        self.reader = asyncio.StreamReader()
        self.protocol = asyncio.StreamReaderProtocol(self.reader)
        transport = _MemTransport(self)
        self.protocol.connection_made(transport)
        return self.reader, asyncio.StreamWriter(transport, self.protocol, self.reader, loop)

    def send(self, frame: P.Frame) -> None:
        self.reader.feed_data(P.encode(frame))

    def on_bytes(self, data: bytes) -> None:
        for item in self.dec.feed(data):
            if isinstance(item, P.Frame):
                self.lines.append(P.encode(item))
                self.frames.append(item)
                self.on_frame(item)

    def fields(self) -> tuple[str, ...]:
        return P.fmt_fields({"x": 1.0, "y": 2.0, "z": 3.0, "th": 4.0, "vac": False, "hold": False,
                             "free": self.slots - len(self.queue), "slots": self.slots, "homed": True,
                             "last": self.last, "boot": self.boot})

    def on_frame(self, f: P.Frame) -> None:
        if f.verb == "PING":
            if self.answer_ping:
                self.send(P.Frame(f.seq, "PONG", self.fields()))
            return
        if self.ignore_sends.get(f.seq, 0) > 0:
            self.ignore_sends[f.seq] -= 1
            return
        if f.seq in self.nak:
            self.send(P.Frame(f.seq, "NAK", (self.nak.pop(f.seq),)))
            return
        if self.never_ack:
            return
        if f.seq in self.finals:  # duplicate of a finished frame
            self.send(self.finals[f.seq])
            return
        if f.seq in self.queue:  # duplicate while queued or running
            self.send(P.Frame(f.seq, "ACK", (str(self.slots - len(self.queue)), "10")))
            return
        if len(self.queue) >= self.slots:
            self.overruns += 1
            self.send(P.Frame(f.seq, "NAK", ("QUEUE_FULL",)))
            return
        self.queue.append(f.seq)
        self.max_occupancy = max(self.max_occupancy, len(self.queue))
        self.last = f.seq
        self.send(P.Frame(f.seq, "ACK", (str(self.slots - len(self.queue)), "10")))
        asyncio.get_running_loop().create_task(self._run(f))

    async def _run(self, f: P.Frame) -> None:
        async with self._busy:  # one motion at a time, in order
            await asyncio.sleep(self.run_s)
            self.executed.append(f.seq)
            self.queue.remove(f.seq)
            if f.verb in self.err:
                final = P.Frame(f.seq, "ERR", (self.err[f.verb], "test", "detail"))
            elif f.verb == "PICK":
                final = P.Frame(f.seq, "DONE", (*self.fields()[:4], "vac=1"))
            else:
                final = P.Frame(f.seq, "DONE", self.fields()[:4])
            self.finals[f.seq] = final
            if f.seq in self.drop_done:
                self.drop_done.discard(f.seq)
                return
            self.send(final)


@pytest_asyncio.fixture
async def peer_link(monkeypatch):
    peers: list[ScriptedPeer] = []
    links: list[RobotLink] = []

    async def make(peer: ScriptedPeer, cls: type[RobotLink] = FastLink) -> RobotLink:
        monkeypatch.setattr(link_mod.serial_asyncio_fast, "open_serial_connection", peer.open)
        link = cls("mem://peer")
        await link.open()
        peers.append(peer)
        links.append(link)
        return link

    yield make
    for link in links:
        await link.close()


def _moves(n: int) -> list[Move]:
    return [Move(100.0 + k, 0.0, 50.0, 0.0) for k in range(n)]


@pytest.mark.asyncio
async def test_window_caps_unacknowledged_frames(peer_link):
    peer = ScriptedPeer(slots=16)
    peer.never_ack = True
    link = await peer_link(peer)
    link.ACK_TIMEOUT_S = 10.0  # no resends during the look
    handles = [link.submit(m) for m in _moves(8)]
    await asyncio.sleep(0.1)
    assert sorted({f.seq for f in peer.frames if f.verb == "MOVE"}) == [0, 1, 2, 3]  # WINDOW = 4
    peer.never_ack = False
    for f in [f for f in peer.frames if f.verb == "MOVE"]:  # the controller wakes up and takes them
        peer.on_frame(f)
    results = await asyncio.wait_for(asyncio.gather(*(h.result() for h in handles)), 3.0)
    assert [r.seq for r in results] == list(range(8)) and peer.executed == list(range(8))


@pytest.mark.asyncio
async def test_a_pending_handle_resolves_once_and_an_unawaited_failure_is_quiet(caplog):
    h = PendingHandle(Move(1.0, 2.0, 3.0, 4.0))
    assert (h.seq, h.ahead_s, h.done()) == (None, None, False)
    h.accept(0.25)
    await asyncio.wait_for(h.accepted(), 1.0)
    result = MotionResult(3, RobotPose(1.0, 2.0, 3.0, 4.0))
    h.finish(result)
    h.fail(DeviceOperationError("too late"))  # an outcome, once given, stays
    assert h.done() and h.ahead_s == 0.25 and await h.result() is result
    lost = PendingHandle(Move(0.0, 0.0, 0.0, 0.0))
    lost.fail(DeviceOperationError("link down"))
    with pytest.raises(DeviceOperationError, match="link down"):
        await lost.accepted()  # never ACKed: accepted() fails as result() does
    PendingHandle(Move(0.0, 0.0, 0.0, 0.0)).fail(DeviceOperationError("nobody awaits this"))
    gc.collect()
    await asyncio.sleep(0)
    assert "never retrieved" not in caplog.text


@pytest.mark.asyncio
async def test_stats_are_a_frozen_snapshot_of_counters_and_queues(peer_link):
    peer = ScriptedPeer(slots=16)
    peer.never_ack = True
    link = await peer_link(peer)
    link.ACK_TIMEOUT_S = 10.0
    handles = [link.submit(m) for m in _moves(6)]
    await asyncio.sleep(0.1)
    before = link.stats()
    assert (before.in_flight, before.backlog, before.resends, before.frames) == (4, 2, 0, 1)  # 1: the PONG
    with pytest.raises(dataclasses.FrozenInstanceError):
        before.resends = 1  # type: ignore[misc]
    peer.never_ack = False
    for f in [f for f in peer.frames if f.verb == "MOVE"]:
        peer.on_frame(f)
    await asyncio.wait_for(asyncio.gather(*(h.result() for h in handles)), 3.0)
    after = link.stats()
    assert (after.in_flight, after.backlog) == (0, 0) and after.frames > before.frames
    assert before.in_flight == 4 and set(after.as_dict()) == {f.name for f in dataclasses.fields(after)}
    with pytest.raises(ValueError, match="resends must be an integer >= 0, got -1"):
        RobotLinkStats(resends=-1)
    with pytest.raises(ValueError, match=r"naks must be an integer >= 0, got 1\.0"):
        RobotLinkStats(naks=1.0)  # type: ignore[arg-type]


@pytest.mark.asyncio
async def test_resend_uses_the_same_seq_and_bytes(peer_link):
    peer = ScriptedPeer()
    peer.ignore_sends = {0: 2}
    link = await peer_link(peer)
    result = await asyncio.wait_for(link.move(1.0, 2.0, 3.0, 4.0), 2.0)
    assert isinstance(result, MotionResult) and result.seq == 0
    sent = [line for line, f in zip(peer.lines, peer.frames, strict=True) if f.verb == "MOVE"]
    assert len(sent) == 3 and len(set(sent)) == 1 and link.stats().resends == 2
    assert peer.executed == [0]


@pytest.mark.asyncio
async def test_credits_are_never_exceeded(peer_link):
    peer = ScriptedPeer(slots=2, run_s=0.02)
    link = await peer_link(peer)
    handles = [link.submit(m) for m in _moves(10)]
    await asyncio.wait_for(asyncio.gather(*(h.result() for h in handles)), 3.0)
    assert peer.max_occupancy == 2 and peer.overruns == 0 and peer.executed == list(range(10))


@pytest.mark.asyncio
async def test_queue_full_nak_backs_off_and_resends(peer_link):
    peer = ScriptedPeer()
    link = await peer_link(peer)
    peer.nak = {0: "QUEUE_FULL"}
    await asyncio.wait_for(link.move(1, 2, 3, 4), 2.0)
    assert [f.seq for f in peer.frames if f.verb == "MOVE"] == [0, 0] and link.stats().naks == 1


@pytest.mark.asyncio
async def test_lost_done_is_recovered_by_a_poll_without_a_second_motion(peer_link):
    peer = ScriptedPeer(run_s=0.02)
    peer.drop_done = {0}
    link = await peer_link(peer)
    t0 = time.time()
    result = await asyncio.wait_for(link.move(1, 2, 3, 4), 2.0)
    assert result.seq == 0 and link.stats().polls >= 1 and peer.executed == [0]
    assert time.time() - t0 >= FastLink.DONE_MARGIN_S  # it waited for the controller's estimate first


@pytest.mark.asyncio
async def test_done_before_ack_and_bad_crc_nak(peer_link):
    peer = ScriptedPeer()
    link = await peer_link(peer)
    peer.nak = {0: "BAD_CRC"}
    await asyncio.wait_for(link.home(), 2.0)
    assert [f.seq for f in peer.frames if f.verb == "HOME"] == [0, 0]
    # an ACK lost on the way: the DONE alone completes the command
    handle = link.submit(Move(1, 2, 3, 4))
    orig = peer.send
    peer.send = lambda frame: None if frame.verb == "ACK" else orig(frame)
    result = await asyncio.wait_for(handle.result(), 2.0)
    await handle.accepted()
    assert result.seq == 1


@pytest.mark.asyncio
async def test_errors_are_typed(peer_link):
    peer = ScriptedPeer()
    peer.err = {"MOVE": "OUT_OF_REACH", "PICK": "NO_VACUUM", "HOME": "ESTOP"}
    link = await peer_link(peer)
    with pytest.raises(OutOfReachError) as info:
        await link.move(900, 0, 50, 0)
    assert info.value.code == "OUT_OF_REACH" and info.value.detail == "test detail" and info.value.seq == 0
    with pytest.raises(NoVacuumError):
        await link.pick()
    with pytest.raises(RobotCommandError, match="ESTOP"):
        await link.home()
    peer.nak = {3: "BAD_ARGS"}
    with pytest.raises(RobotRejectedError, match="BAD_ARGS"):
        await link.release()
    del peer.err["PICK"]
    assert isinstance(await link.pick(), PickResult)  # the link goes on after all of these


@pytest.mark.asyncio
async def test_unacknowledged_frame_times_out_after_max_sends(peer_link):
    peer = ScriptedPeer()
    peer.never_ack = True  # PINGs still answered: the line is alive, the controller ignores the frame
    link = await peer_link(peer)
    t0 = time.time()
    with pytest.raises(DeviceTimeoutError, match="did not acknowledge MOVE seq 0"):
        await asyncio.wait_for(link.move(1, 2, 3, 4), 3.0)
    assert len([f for f in peer.frames if f.verb == "MOVE"]) == FastLink.MAX_SENDS
    assert time.time() - t0 >= FastLink.MAX_SENDS * FastLink.ACK_TIMEOUT_S * 0.9
    peer.never_ack = False
    assert (await asyncio.wait_for(link.home(), 2.0)).seq == 1  # the link itself is fine


@pytest.mark.asyncio
async def test_seq_starts_after_what_the_controller_remembers(peer_link):
    peer = ScriptedPeer(last=254)
    link = await peer_link(peer)
    results = [await link.submit(m).result() for m in _moves(3)]
    assert [r.seq for r in results] == [255, 0, 1]


@pytest.mark.asyncio
async def test_close_right_after_a_result_returns(peer_link):
    # close() once hung in robot_bench: 3.11's wait_for (then used in the sender) can swallow a cancel that
    # comes with the wake-up. This drives the close path at several timings; it did not reproduce the race.
    for run_s in (0.0, 0.001, 0.005, 0.01, 0.02) * 4:
        link = await peer_link(ScriptedPeer(run_s=run_s))
        await link.move(1, 2, 3, 4)
        await link.submit(Move(1, 2, 3, 4)).result()
        await asyncio.wait_for(link.close(), 1.0)


@pytest.mark.asyncio
async def test_open_failures_are_device_init_errors(peer_link, monkeypatch, tmp_path):
    with pytest.raises(DeviceInitError, match="cannot open"):
        await FastLink(str(tmp_path / "no-such-tty")).open()
    peer = ScriptedPeer()
    peer.answer_ping = False
    with pytest.raises(DeviceInitError, match="no valid PONG"):
        await peer_link(peer)


# ---- the link against the pty robot ----------------------------------------------------------------------

SPEED = 20.0


@pytest_asyncio.fixture
async def cell(tmp_path):
    world = World(Belt(time.time(), 100.0))
    sim = SimRobot(world, cucumber_slice, speed_factor=SPEED, link_dir=tmp_path, seed=11)
    await sim.start()
    link = await FastLink.connect(sim.port_path)
    await asyncio.wait_for(link.home(), 3.0)
    yield sim, link
    await link.close()
    await sim.close()


def _count(sim: SimRobot, seq: int) -> int:
    return sum(1 for e in sim.executed if e[0] == seq)


@pytest.mark.asyncio
async def test_full_cycle_on_the_pty_robot(cell):
    sim, link = cell
    await link.set_belt(1.5, 39.5)
    assert (sim.track_dir_deg, sim.track_ticks_per_mm) == (1.5, 39.5)
    await link.set_belt(0.0, 40.0)
    moved = await link.move(450.0, -100.0, 80.0, 30.0)
    assert moved.pose.x_mm == pytest.approx(450.0) and moved.pose.theta_deg == pytest.approx(30.0)
    picked = await link.pick()
    assert isinstance(picked, PickResult) and picked.vacuum
    count = sim.encoder_count(time.time())
    placed = await link.place(-100.0, 450.0, 0.0, count)
    assert isinstance(placed, PlaceResult) and placed.count > count
    assert len(sim.world.items) == 1
    status = await link.status()
    assert isinstance(status, RobotStatus) and status.homed and not status.holding and status.free_slots == 4
    assert status.boot_id == sim.boot_id and sim.naks == [] and link.stats().resends == 0


@pytest.mark.asyncio
async def test_pipelined_commands_respect_the_controller_queue(cell):
    sim, link = cell
    handles = [link.submit(Move(400.0, -300.0 + 100.0 * k, 60.0, 0.0)) for k in range(7)]
    results = await asyncio.wait_for(asyncio.gather(*(h.result() for h in handles)), 5.0)
    assert [r.pose.y_mm for r in results] == pytest.approx([-300.0 + 100.0 * k for k in range(7)])
    assert all(h.ahead_s is not None for h in handles)
    assert sim.naks == []  # credits kept the host from overrunning the 4-slot queue


@pytest.mark.asyncio
async def test_garbage_on_the_line_is_skipped(cell):
    sim, link = cell
    sim.inject_garbage()
    sim.inject_garbage(b"\x00" * 300 + b"\n")  # and an over-long line
    result = await asyncio.wait_for(link.move(400.0, 0.0, 50.0, 0.0), 2.0)
    assert result.pose.x_mm == pytest.approx(400.0)
    stats = link.stats()
    assert (stats.garbage_lines, stats.long_lines) == (1, 1)


@pytest.mark.asyncio
async def test_dropped_ack_is_resent_and_moves_once(cell):
    sim, link = cell
    sim.speed_factor = 2.0  # the move outlasts ACK_TIMEOUT_S: only a resend brings an ACK
    sim.drop_replies("ACK")
    result = await asyncio.wait_for(link.move(400.0, 100.0, 50.0, 0.0), 3.0)
    assert _count(sim, result.seq) == 1 and sim.duplicates >= 1 and link.stats().resends >= 1


@pytest.mark.asyncio
async def test_dropped_done_is_polled_and_moves_once(cell):
    sim, link = cell
    sim.drop_replies("DONE")
    result = await asyncio.wait_for(link.move(400.0, -100.0, 50.0, 0.0), 3.0)
    assert result.pose.y_mm == pytest.approx(-100.0)
    assert _count(sim, result.seq) == 1 and link.stats().polls >= 1 and sim.duplicates >= 1


@pytest.mark.asyncio
async def test_stalled_reply_causes_resends_but_one_motion(cell):
    sim, link = cell
    handle = link.submit(Move(420.0, 50.0, 50.0, 0.0))
    await asyncio.sleep(0)
    sim.stall(0.35)  # longer than ACK_TIMEOUT_S, shorter than SILENCE_TIMEOUT_S
    result = await asyncio.wait_for(handle.result(), 3.0)
    assert _count(sim, result.seq) == 1 and link.stats().resends >= 1 and link.stats().reconnects == 0


@pytest.mark.asyncio
async def test_out_of_reach_is_a_typed_error_and_the_link_goes_on(cell):
    _, link = cell
    with pytest.raises(OutOfReachError, match="OUT_OF_REACH") as info:
        await link.move(900.0, 0.0, 50.0, 0.0)
    assert "beyond the reach" in info.value.detail
    assert (await link.move(400.0, 0.0, 50.0, 0.0)).pose.x_mm == pytest.approx(400.0)


@pytest.mark.asyncio
async def test_port_vanishing_reconnects_with_backoff_and_neither_repeats_nor_loses(cell):
    sim, link = cell
    sim.speed_factor = 2.0  # a long move: it is still running while the port is gone
    first = link.submit(Move(400.0, -300.0, 50.0, 0.0))
    await asyncio.wait_for(first.accepted(), 2.0)
    sim.vanish()
    await asyncio.sleep(0.05)
    second = link.submit(Move(400.0, 300.0, 50.0, 0.0))  # submitted while the port is gone
    await asyncio.sleep(0.8)
    assert not link.connected and 2 <= link.stats().reconnect_attempts <= 6  # backing off, not spinning
    sim.reappear()
    r1, r2 = await asyncio.wait_for(asyncio.gather(first.result(), second.result()), 5.0)
    assert link.stats().reconnects == 1 and link.connected
    assert _count(sim, r1.seq) == 1 and _count(sim, r2.seq) == 1
    assert [e[0] for e in sim.executed][-2:] == [r1.seq, r2.seq] and r2.pose.y_mm == pytest.approx(300.0)


@pytest.mark.asyncio
async def test_silent_controller_is_dropped_and_reconnected(cell):
    sim, link = cell
    sim.speed_factor = 2.0
    handle = link.submit(Move(400.0, -200.0, 50.0, 0.0))
    await asyncio.wait_for(handle.accepted(), 2.0)
    sim.stall(1.6)  # longer than SILENCE_TIMEOUT_S: the host gives the connection up and reopens it
    result = await asyncio.wait_for(handle.result(), 5.0)  # (its DONE may come within the new handshake)
    await asyncio.wait_for(link.wait_connected(), 2.0)
    assert link.stats().reconnects >= 1 and _count(sim, result.seq) == 1


@pytest.mark.asyncio
async def test_long_outage_fails_outstanding_commands(cell):
    sim, link = cell
    link.OUTAGE_LIMIT_S = 0.3
    sim.speed_factor = 1.0
    handle = link.submit(Move(400.0, 300.0, 50.0, 0.0))
    await asyncio.wait_for(handle.accepted(), 2.0)
    sim.vanish()
    with pytest.raises(DeviceOperationError, match=r"down for more than 0\.3 s"):
        await asyncio.wait_for(handle.result(), 3.0)
    sim.reappear()
    await asyncio.wait_for(link.wait_connected(), 3.0)
    sim.speed_factor = SPEED
    assert (await asyncio.wait_for(link.move(400.0, 0.0, 50.0, 0.0), 3.0)).pose.x_mm == pytest.approx(400.0)


@pytest.mark.asyncio
async def test_controller_restart_fails_outstanding_commands(cell):
    sim, link = cell
    sim.speed_factor = 1.0
    handle = link.submit(Move(400.0, 300.0, 50.0, 0.0))
    await asyncio.wait_for(handle.accepted(), 2.0)
    sim.vanish()
    sim.power_cycle()
    sim.reappear()
    with pytest.raises(RobotRestartedError, match="restarted"):
        await asyncio.wait_for(handle.result(), 5.0)
    sim.speed_factor = SPEED
    await asyncio.wait_for(link.home(), 3.0)  # a fresh controller: home again and go on
    assert (await link.status()).homed


@pytest.mark.asyncio
async def test_heartbeat_keeps_status_fresh_and_close_fails_pending(cell):
    sim, link = cell
    t0 = link.last_status.t_s
    await asyncio.sleep(0.35)
    assert link.last_status.t_s > t0 and link.last_status.homed
    sim.stall(5.0)
    handle = link.submit(Move(400.0, 0.0, 50.0, 0.0))
    await asyncio.sleep(0.05)
    await link.close()
    with pytest.raises(DeviceOperationError, match="closed"):
        await handle.result()


@pytest.mark.asyncio
async def test_pongs_carry_the_controllers_own_count_to_the_count_listeners(cell):
    sim, link = cell
    readings: list = []
    link.count_listeners.append(readings.append)
    status = await link.status()
    assert status.count is not None
    await _until_true(lambda: len(readings) >= 3)
    for r in readings:
        assert r.t_send_s <= r.t_rx_s and r.boot_id == sim.boot_id
        # The controller read its counter within the round trip; its origin is its own, not the belt's.
        lo, hi = sim.encoder_count(r.t_send_s), sim.encoder_count(r.t_rx_s)
        assert lo <= r.count <= hi
    assert sim.encoder_count(time.time()) != round(sim.world.belt.position_mm(time.time()) * 40.0)


async def _until_true(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.01)
