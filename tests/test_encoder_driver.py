# Device-level tests: CanEncoder against SimEncoderNode on python-can's virtual bus, with injected faults.
from __future__ import annotations

import asyncio
import dataclasses
import itertools
import threading
import time
import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus
from encoder_helpers import collect

from firmware_io.encoder import cia406
from firmware_io.encoder.base import EncoderSample
from firmware_io.encoder.config import EncoderConfig
from firmware_io.encoder.driver import (
    CanEncoder,
    HeartbeatFault,
    NodeResetFault,
    ReceivePathFault,
    SdoAbortError,
    StaleEncoderFault,
)
from firmware_io.encoder.stats import EncoderStats
from firmware_io.errors import DeviceInitError, DeviceTimeoutError
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.encoder_node import SimEncoderNode

TICKS_PER_MM = 40.0
NODE_ID = 7


class StepBelt:
    """Stand-in for firmware_io.sim.plant.belt.Belt: piecewise constant speed, exact integral."""

    def __init__(self, t0_s: float, speed_mm_s: float) -> None:
        self._segments = [(t0_s, 0.0, speed_mm_s)]  # (t_start_s, p_start_mm, speed_mm_s)

    def set_speed(self, t_s: float, speed_mm_s: float) -> None:
        self._segments.append((t_s, self.position_mm(t_s), speed_mm_s))

    def position_mm(self, t_s: float) -> float:
        for t_start, p_start, v in reversed(self._segments):
            if t_s >= t_start:
                return p_start + v * (t_s - t_start)
        t_start, p_start, v = self._segments[0]
        return p_start + v * (t_s - t_start)


class FastEncoder(CanEncoder):
    SDO_TIMEOUT_S = 0.1
    SDO_RETRIES = 1
    FIRST_POSITION_TIMEOUT_S = 0.5
    BRINGUP_RETRY_S = 0.05
    RX_WATCHDOG_TIMEOUT_S = 0.3
    RECONNECT_BACKOFF_INITIAL_S = 0.02
    RECONNECT_BACKOFF_MAX_S = 0.1
    NOTIFIER_POLL_S = 0.02


def channel() -> str:
    return f"enc-{uuid.uuid4().hex[:8]}"


async def make_pair(*, speed_mm_s: float = 100.0, encoder_cls: type[CanEncoder] = FastEncoder,
                    node_kw: dict | None = None, **enc_kw) -> tuple[StepBelt, SimEncoderNode, CanEncoder]:
    ch = channel()
    belt = StepBelt(time.time(), speed_mm_s)
    node = SimEncoderNode(belt, ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, **(node_kw or {}))
    await node.start()
    enc_kw.setdefault("stale_periods", 25)  # 50 ms: the sim task can be late on a loaded machine
    enc = encoder_cls(ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, **enc_kw)
    await enc.start()
    return belt, node, enc


async def close(node: SimEncoderNode, enc: CanEncoder) -> None:
    await enc.stop()
    await node.stop()


def offsets_to_truth(node: SimEncoderNode, samples: list[EncoderSample]) -> set[int]:
    return {s.count - node.true_count_at(s.t_s) for s in samples}


@pytest.mark.asyncio
async def test_follows_belt_position_and_reads_range() -> None:
    belt, node, enc = await make_pair(node_kw={"measuring_range": 2**20})
    try:
        assert enc.measuring_range == 2**20  # read from 6002h
        async with enc.samples() as stream:
            samples, faults = await collect(stream, 0.3)
        assert not faults
        assert len(samples) > 50
        # Every sample is exactly the belt position at its timestamp (one constant offset: the unwrapper's
        # origin is the first raw value).
        assert len(offsets_to_truth(node, samples)) == 1
        assert all(b.count >= a.count and b.t_s > a.t_s for a, b in itertools.pairwise(samples))
        assert enc.position_mm == pytest.approx(belt.position_mm(enc.latest.t_s), abs=1 / TICKS_PER_MM)
        assert enc.active_faults == frozenset()
        assert enc.stats.positions >= len(samples)
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_wraps_forward_and_backward_into_continuous_count() -> None:
    # 400 ticks = 10 mm of range: at 200 mm/s the position wraps 20 times a second.
    belt, node, enc = await make_pair(speed_mm_s=200.0, node_kw={"measuring_range": 400})
    try:
        async with enc.samples() as stream:
            forward, f1 = await collect(stream, 0.25)
            belt.set_speed(time.time(), -200.0)
            backward, f2 = await collect(stream, 0.35)
        assert not f1 and not f2
        samples = forward + backward
        assert len(offsets_to_truth(node, samples)) == 1
        assert backward[-1].count < forward[-1].count - 40 * TICKS_PER_MM  # went back more than 40 mm
        stats = enc.stats
        assert stats.wraps_forward >= 4 and stats.wraps_backward >= 6
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_lost_frames_and_long_burst_across_wraps() -> None:
    _belt, node, enc = await make_pair(node_kw={"measuring_range": 400, "loss_probability": 0.3, "seed": 3},
                                      stale_periods=200)
    try:
        async with enc.samples() as stream:
            before, _ = await collect(stream, 0.1)
            node.lose_next(60)  # 120 ms at 100 mm/s = 12 mm = more than a whole range
            after, faults = await collect(stream, 0.3)
        assert not faults
        assert node.stats["tpdo_lost"] > 60
        # The gap is bridged by the speed prediction, so no turn is lost: still one offset to the truth.
        assert len(offsets_to_truth(node, before + after)) == 1
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_silent_period_gives_stale_fault_then_recovers() -> None:
    _belt, node, enc = await make_pair(stale_periods=15, heartbeat_timeout_s=0.12,
                                      node_kw={"heartbeat_ms": 50, "measuring_range": 400})
    try:
        async with enc.samples() as stream:
            before, _ = await collect(stream, 0.05)
            node.silence(0.1, heartbeats=True)  # TPDO1 stops, heartbeats go on
            after, faults = await collect(stream, 0.25)
            assert [type(f) for f in faults] == [StaleEncoderFault]
            # The fault names the edge of the gap: the last sample delivered before it (one may still have
            # come after the first collect ended), and the next one came only after the stale limit.
            times_s = sorted(s.t_s for s in before + after)
            edge_s = faults[0].last_good_t_s
            assert edge_s in times_s and edge_s >= before[-1].t_s
            next_s = times_s[times_s.index(edge_s) + 1]
            assert next_s - edge_s >= 15 * 0.002  # stale_periods x the node's 2 ms cycle
            assert "stale" not in enc.active_faults  # cleared by the positions after the silence
            node.silence(0.2)  # everything stops: stale and heartbeat faults (below the rx watchdog)
            after2, faults2 = await collect(stream, 0.5)
        assert {type(f) for f in faults2} == {StaleEncoderFault, HeartbeatFault}
        assert len(after) > 20 and len(after2) > 20
        assert enc.active_faults == frozenset()
        assert len(offsets_to_truth(node, before + after + after2)) == 1  # no jump across the gaps
        assert enc.stats.faults_stale == 2 and enc.stats.faults_heartbeat == 1
    finally:
        await close(node, enc)


class ThreadedNode:
    """A SimEncoderNode on its own thread and event loop: a peer that the test's loop cannot hold up, as a
    real encoder on the bus is not held up by the host."""

    def __init__(self, belt: StepBelt, ch: str, **kw) -> None:
        self.node = SimEncoderNode(belt, ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, **kw)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="node-thread", daemon=True)

    def start(self) -> None:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.node.start(), self._loop).result(5.0)

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.node.stop(), self._loop).result(5.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        self._loop.close()


def _assert_continuous(samples: list[EncoderSample], node: SimEncoderNode, span_s: float) -> None:
    stamps = [s.t_s for s in samples]
    assert max(b - a for a, b in itertools.pairwise(stamps)) < 4 * 0.002  # no lost TPDO1: 2 ms apart
    assert stamps[-1] - stamps[0] > span_s
    assert len(offsets_to_truth(node, samples)) == 1


@pytest.mark.asyncio
async def test_a_stalled_loop_with_frames_arriving_is_not_a_stale_encoder() -> None:
    # A real encoder's limit (5 periods, 10 ms) and the loop held up 300 ms while the frames keep coming.
    ch = channel()
    peer = ThreadedNode(StepBelt(time.time(), 100.0), ch)
    peer.start()
    enc = FastEncoder(ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, stale_periods=5)
    try:
        await enc.start()
        async with enc.samples() as stream:
            before, f0 = await collect(stream, 0.1)
            asyncio.get_running_loop().call_soon(time.sleep, 0.3)
            after, f1 = await collect(stream, 0.6)
        assert not f0 and not f1
        stats = enc.stats
        assert stats.faults_stale == stats.faults_heartbeat == stats.faults_rx == 0, stats
        assert stats.samples_dropped == 0
        _assert_continuous(before + after, peer.node, 0.6)
    finally:
        await enc.stop()
        peer.stop()


@pytest.mark.asyncio
async def test_a_stalled_loop_holding_up_a_node_on_it_is_not_a_stale_encoder() -> None:
    # The simulated node on the same loop sends late what fell due during the stall, each frame stamped when
    # it fell due: the supervisor must let it catch up instead of judging the moment the loop resumes.
    _belt, node, enc = await make_pair(stale_periods=5)
    try:
        async with enc.samples() as stream:
            before, _ = await collect(stream, 0.1)
            for _ in range(3):
                asyncio.get_running_loop().call_soon(time.sleep, 0.25)
                await asyncio.sleep(0.1)
            after, faults = await collect(stream, 0.2)
        assert not faults
        stats = enc.stats
        assert stats.faults_stale == stats.faults_heartbeat == stats.faults_rx == 0, stats
        assert stats.watchdog_deferrals >= 3  # it did see the loop held up
        _assert_continuous(before + after, node, 1.0)
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_a_short_real_silence_is_seen_in_the_stamps() -> None:
    # 40 ms without a position: within the live allowance, but the stamps show the gap when positions resume.
    _belt, node, enc = await make_pair(stale_periods=5)
    try:
        async with enc.samples() as stream:
            await collect(stream, 0.05)
            node.silence(0.04, heartbeats=True)
            _, faults = await collect(stream, 0.2)
        assert [type(f) for f in faults] == [StaleEncoderFault]
        assert "seen in the receive stamps" in str(faults[0])
        assert enc.stats.faults_stale == 1 and enc.active_faults == frozenset()
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_malformed_and_unknown_frames_are_counted_not_fatal() -> None:
    _belt, node, enc = await make_pair(stale_periods=100)
    try:
        async with enc.samples() as stream:
            node.send_wrong_dlc(3, dlc=3)
            node.send_wrong_dlc(2, dlc=8)
            node.send_garbage(25)
            node.send_frame(cia406.heartbeat_cob_id(NODE_ID), b"\x05\x00")  # heartbeat DLC 2
            node.send_frame(cia406.heartbeat_cob_id(NODE_ID), b"\x42")  # no such NMT state
            node.send_frame(cia406.sdo_response_cob_id(NODE_ID), b"\x60\x00\x62\x00")  # SDO DLC 4
            unsolicited = cia406.encode_sdo_download_response(0x6200, 0)
            node.send_frame(cia406.sdo_response_cob_id(NODE_ID), unsolicited)
            samples, faults = await collect(stream, 0.2)
        stats = enc.stats
        assert not faults
        assert len(samples) > 30
        assert stats.malformed_position == 5
        assert stats.unknown_cob_id == 25
        assert stats.malformed_heartbeat == 2
        assert stats.malformed_sdo == 1
        assert stats.unexpected_sdo == 1  # well-formed but nobody asked
        assert len(offsets_to_truth(node, samples)) == 1
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_node_reset_faults_restarts_and_keeps_count_continuous() -> None:
    _belt, node, enc = await make_pair(node_kw={"measuring_range": 2**16, "heartbeat_ms": 20})
    try:
        async with enc.samples() as stream:
            samples, _ = await collect(stream, 0.1)
            t_reset_s = time.time()
            node.reset()  # position value restarts at 0
            more, faults = await collect(stream, 0.3)
        before = [s for s in samples + more if s.t_s < t_reset_s]  # frames in flight arrive late
        after = [s for s in samples + more if s.t_s >= t_reset_s]
        assert any(isinstance(f, NodeResetFault) for f in faults)
        assert node.state is cia406.NmtState.OPERATIONAL
        assert node.raw_count_at(time.time()) < 0.5 * 100 * TICKS_PER_MM  # it really restarted near 0
        assert len(after) > 50
        # No jump: the first count after the gap is the extrapolation of the last one before it.
        first, last = after[0], before[-1]
        expected = last.count + 100 * TICKS_PER_MM * (first.t_s - last.t_s)
        assert abs(first.count - expected) < 0.5 * TICKS_PER_MM
        # After the re-base the count follows the belt exactly again.
        assert len(offsets_to_truth(node, after)) == 1
        assert enc.stats.faults_node_reset == 1 and enc.stats.rebases == 1
        assert enc.active_faults == frozenset()
        assert enc.stats.bringups == 2
    finally:
        await close(node, enc)
        # What the daemon logs and the trial reports reads the same snapshot by name.
        snap = enc.stats
        assert snap["rebases"] == snap.get("rebases", 0) == snap.as_dict()["rebases"] == 1
        assert {k for k, v in snap.items() if k.startswith("faults_") and v} == {"faults_node_reset"}
        assert snap.get("no_such_counter", 0) == 0 and "no_such_counter" not in snap
        assert snap.bringups == 2 and enc.stats is not snap


def test_stats_snapshot_is_frozen_and_checked() -> None:
    snap = EncoderStats(positions=3, rebases=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        snap.positions = 4  # type: ignore[misc]
    assert dict(snap) == snap.as_dict() and len(snap) == len(dataclasses.fields(EncoderStats))
    assert set(EncoderStats.counters()) == set(snap) - {"wraps_forward", "wraps_backward", "rebases",
                                                         "rebases_continued"}
    with pytest.raises(ValueError, match="faults_rx must be an integer >= 0, got -1"):
        EncoderStats(faults_rx=-1)
    with pytest.raises(ValueError, match="frames must be an integer >= 0, got True"):
        EncoderStats(frames=True)
    with pytest.raises(TypeError):
        EncoderStats(unknown_key=1)  # type: ignore[call-arg]


@pytest.mark.asyncio
async def test_node_leaving_operational_is_restarted() -> None:
    _belt, node, enc = await make_pair(node_kw={"heartbeat_ms": 20})
    other = can.Bus(channel=enc.channel, interface="virtual")  # a second master on the bus
    try:
        async with enc.samples() as stream:
            await collect(stream, 0.05)
            other.send(can.Message(arbitration_id=0, data=cia406.encode_nmt(cia406.NmtCommand.STOP, NODE_ID),
                                   is_extended_id=False))
            after, faults = await collect(stream, 0.3)
        assert any(isinstance(f, NodeResetFault) and "STOPPED" in str(f) for f in faults)
        assert node.state is cia406.NmtState.OPERATIONAL
        assert len(after) > 30
    finally:
        other.shutdown()
        await close(node, enc)


class FlakyBus(VirtualBus):
    """A virtual bus whose reader can be made to raise (dead Notifier thread) or to hang (swallow frames)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.fail_recv = False
        self.hang = False

    def _recv_internal(self, timeout):
        if self.fail_recv:
            raise can.CanOperationError("simulated bus failure in recv")
        msg, filtered = super()._recv_internal(timeout)
        return (None, False) if self.hang else (msg, filtered)


class FlakyEncoder(FastEncoder):
    def __init__(self, *args, open_failures: int = 0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.buses: list[FlakyBus] = []
        self.open_failures = open_failures

    def _open_bus(self) -> can.BusABC:
        if self.buses and self.open_failures > 0:
            self.open_failures -= 1
            raise can.CanInitializationError("simulated: interface not up yet")
        bus = FlakyBus(channel=self.channel)
        self.buses.append(bus)
        return bus


@pytest.mark.asyncio
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # python-can re-raises
async def test_dead_notifier_becomes_fault_and_reconnect() -> None:
    _belt, node, enc = await make_pair(encoder_cls=FlakyEncoder, open_failures=2,
                                      node_kw={"measuring_range": 2**16})
    assert isinstance(enc, FlakyEncoder)
    try:
        async with enc.samples() as stream:
            before, _ = await collect(stream, 0.05)
            enc.buses[0].fail_recv = True  # the Notifier thread dies on this
            after, faults = await collect(stream, 0.6)
        rx_faults = [f for f in faults if isinstance(f, ReceivePathFault)]
        assert len(rx_faults) == 1 and "reader raised" in str(rx_faults[0])
        assert len(enc.buses) == 2 and enc.stats.reconnect_failures == 2 and enc.stats.reconnects == 1
        reconnected = [s for s in after if s.t_s > rx_faults[0].t_s]
        assert len(reconnected) > 30
        # Continuous and forward across the gap (re-based at the last speed), then exact again.
        gap_s = reconnected[0].t_s - before[-1].t_s
        expected = before[-1].count + 100 * TICKS_PER_MM * gap_s
        assert abs(reconnected[0].count - expected) < 0.5 * TICKS_PER_MM
        assert len(offsets_to_truth(node, reconnected)) == 1
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_hung_reader_is_caught_by_the_watchdog() -> None:
    _belt, node, enc = await make_pair(encoder_cls=FlakyEncoder)
    assert isinstance(enc, FlakyEncoder)
    try:
        async with enc.samples() as stream:
            await collect(stream, 0.05)
            enc.buses[0].hang = True  # thread alive, no exception, but nothing arrives
            after, faults = await collect(stream, 0.8)
        assert any(isinstance(f, ReceivePathFault) and "watchdog" in str(f) for f in faults)
        assert len(enc.buses) == 2 and len(after) > 30
    finally:
        await close(node, enc)


@pytest.mark.asyncio
async def test_reconnect_keeps_the_exact_count_when_the_node_did_not_reset() -> None:
    """The host was deaf (a hung reader; a host stall looks the same) while the node ran on and the belt
    sped up: the position value after the reconnect still is the belt's, and the count must stay on it. The
    extrapolation at the old speed would leave every later count 50 mm/s times the gap behind the belt (and
    behind the robot's tracking input, which counts the same encoder): placements shifted along the belt."""
    t0_s = time.time() - 100.0  # the belt has run 10 m: its position value is nowhere near a restart's
    ch = channel()
    belt = StepBelt(t0_s, 100.0)
    node = SimEncoderNode(belt, ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM)
    await node.start()
    enc = FlakyEncoder(ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, stale_periods=25)
    await enc.start()
    try:
        async with enc.samples() as stream:
            before, _ = await collect(stream, 0.05)
            enc.buses[0].hang = True  # nothing arrives: the watchdog reconnects after 0.3 s
            belt.set_speed(time.time(), 150.0)
            after, faults = await collect(stream, 0.8)
        assert any(isinstance(f, ReceivePathFault) for f in faults)
        assert enc.stats.reconnects == 1
        reconnected = [s for s in after if s.t_s > before[-1].t_s]
        assert len(reconnected) > 30
        assert len(offsets_to_truth(node, before + reconnected)) == 1  # one offset across the gap: exact
        assert (enc.stats.rebases, enc.stats.rebases_continued) == (0, 1)
    finally:
        await close(node, enc)


def test_a_host_stall_under_a_time_scale_is_not_a_dead_receive_path() -> None:
    """At time scale 5, 0.12 wall s without frames (a loaded host that handles none) is 0.6 cell s: the
    receive path watchdog is a wall-length guard (clock.watchdog_s) like the stale and heartbeat ones, so it
    must not declare the path dead and reconnect (which costs the frames of a bring-up and a re-base)."""
    from firmware_io.runtime import clock

    async def main() -> tuple[dict[str, int], int]:
        ch = channel()
        node = SimEncoderNode(StepBelt(clock.now_s() - 100.0, 100.0), ch, node_id=NODE_ID,
                              ticks_per_mm=TICKS_PER_MM)
        await node.start()
        enc = FlakyEncoder(ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, stale_periods=25)
        await enc.start()
        try:
            async with enc.samples(raise_faults=False) as stream:
                await collect(stream, 0.05)
                enc.buses[0].hang = True
                await asyncio.sleep(0.6)  # cell s: twice the 0.3 s watchdog, 0.12 wall s
                enc.buses[0].hang = False
                await collect(stream, 0.2)
        finally:
            await close(node, enc)
        return enc.stats, len(enc.buses)

    stats, buses = clock.run(main(), time_scale=5.0)
    assert stats.faults_rx == 0 and stats.reconnects == 0 and buses == 1
    assert stats.positions > 0


@pytest.mark.asyncio
async def test_start_errors_are_device_init_errors() -> None:
    enc = FastEncoder(channel(), node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM)  # nobody on this channel
    with pytest.raises(DeviceInitError, match="no SDO answer") as info:
        await enc.start()
    assert isinstance(info.value.__cause__, DeviceTimeoutError)
    bad = FastEncoder("x", interface="no-such-interface", node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM)
    with pytest.raises(DeviceInitError, match="cannot open CAN bus") as info:
        await bad.start()
    assert isinstance(info.value.__cause__, can.CanError)
    with pytest.raises(ValueError, match="node id"):
        CanEncoder("x", node_id=200, ticks_per_mm=TICKS_PER_MM)
    with pytest.raises(ValueError, match="cycle_ms"):
        CanEncoder("x", node_id=1, ticks_per_mm=TICKS_PER_MM, cycle_ms=0)


@pytest.mark.parametrize(("kw", "match"), [
    ({"node_id": 0}, "node id"),
    ({"ticks_per_mm": float("nan")}, "ticks_per_mm must be a finite number > 0, got nan"),
    ({"ticks_per_mm": True}, "ticks_per_mm must be a finite number > 0"),
    ({"cycle_ms": 0x1_0000}, r"cycle_ms \(6200h, UNSIGNED16\)"),
    ({"stale_periods": 0}, "stale_periods must be an integer >= 1"),
    ({"heartbeat_timeout_s": 0.0}, "heartbeat_timeout_s must be a finite number > 0 or None"),
    ({"heartbeat_producer_ms": -1}, r"heartbeat_producer_ms \(1017h\)"),
    ({"measuring_range": 1}, r"measuring_range must be an integer 2\.\.2\*\*32"),
])
def test_the_config_refuses_bad_settings_naming_them(kw: dict, match: str) -> None:
    settings = {"node_id": NODE_ID, "ticks_per_mm": TICKS_PER_MM, **kw}
    with pytest.raises(ValueError, match=match):
        EncoderConfig("x", **settings)


def test_the_config_is_frozen_and_the_shorthand_builds_the_same() -> None:
    config = EncoderConfig("x", node_id=NODE_ID, ticks_per_mm=40, cycle_ms=4, stale_periods=3,
                           bus_kwargs={"can_filters": []})
    assert isinstance(config.ticks_per_mm, float) and config.stale_timeout_s == pytest.approx(0.012)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.cycle_ms = 2  # type: ignore[misc]
    with pytest.raises(TypeError):
        config.bus_kwargs["can_filters"] = None  # type: ignore[index]
    enc = CanEncoder(config)
    assert enc.config is config and (enc.channel, enc.interface, enc.node_id) == ("x", "virtual", NODE_ID)
    assert CanEncoder("x", node_id=NODE_ID, ticks_per_mm=40, cycle_ms=4, stale_periods=3,
                      bus_kwargs={"can_filters": []}).config == config
    with pytest.raises(TypeError, match="takes an EncoderConfig"):
        CanEncoder(config, cycle_ms=2)


@pytest.mark.asyncio
async def test_sdo_abort_overflow_policy_and_idempotent_stop() -> None:
    _belt, node, enc = await make_pair(stale_periods=100)
    try:
        with pytest.raises(SdoAbortError) as info:
            await enc.sdo_write(cia406.OD_TOTAL_MEASURING_RANGE, 0, 1234, 4)
        assert info.value.abort_code == cia406.SDO_ABORT_READ_ONLY
        with pytest.raises(SdoAbortError, match="1234h:0 with code 0x06020000"):
            await enc.sdo_read(0x1234)
        with pytest.raises(SdoAbortError) as info:
            await enc.sdo_write(cia406.OD_CYCLIC_TIMER, 0, 2, 4)  # UNSIGNED16 written with 4 bytes
        assert info.value.abort_code == cia406.SDO_ABORT_LENGTH_MISMATCH
        assert await enc.sdo_read(cia406.OD_CYCLIC_TIMER) == 2
        stream = enc.samples(maxsize=5)
        await asyncio.sleep(0.1)  # about 50 positions arrive, the consumer reads none
        got = [await stream.__anext__() for _ in range(5)]
        assert stream.dropped > 10 and enc.stats.samples_dropped == stream.dropped
        assert enc.latest is not None and enc.latest.t_s - got[-1].t_s < 0.02  # the newest were kept
    finally:
        await close(node, enc)
    await enc.stop()  # again: no error
    rest = [s async for s in stream]  # what was queued, then the stream ends
    assert len(rest) <= 5
    with pytest.raises(StopAsyncIteration):
        await stream.__anext__()


@pytest.mark.asyncio
async def test_follows_the_world_belt_through_variation_stop_and_reversal() -> None:
    t0_s = time.time()
    # +-20 % variation; run, stop, reverse, within 0.7 s (accel high so the script fits the test).
    belt = Belt.scripted(t0_s, [(0.0, 150.0), (0.2, 0.0), (0.35, -150.0)], variation=0.2, seed=4,
                         accel_mm_s2=5000.0)
    ch = channel()
    node = SimEncoderNode(belt, ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, measuring_range=800)
    await node.start()
    enc = FastEncoder(ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, stale_periods=25)
    await enc.start()
    try:
        async with enc.samples() as stream:
            samples, faults = await collect(stream, 0.7)
        assert not faults
        assert len(offsets_to_truth(node, samples)) == 1
        counts = [s.count for s in samples]
        assert max(counts) - counts[0] > 15 * TICKS_PER_MM and counts[-1] < max(counts) - 15 * TICKS_PER_MM
        assert enc.stats.wraps_forward >= 1 and enc.stats.wraps_backward >= 1
    finally:
        await close(node, enc)


def test_every_cycle_arrives_under_a_time_scale() -> None:
    """At time scale 10 the node wakes once per 2 ms of wall time and sends the ten TPDO1s due meanwhile, each
    stamped with its own due instant and carrying the belt position then: the stream the driver hands out is
    the one a punctual node would send (a real Belt, so positions come from one query per burst)."""
    import numpy as np

    from firmware_io.runtime import clock

    async def main() -> tuple[SimEncoderNode, Belt, list[EncoderSample]]:
        ch = channel()
        belt = Belt(clock.now_s() - 5.0, 150.0, variation=0.05, seed=2)
        node = SimEncoderNode(belt, ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM)
        await node.start()
        enc = FastEncoder(ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, stale_periods=500)
        await enc.start()
        try:
            async with enc.samples(raise_faults=False) as stream:
                samples, _ = await collect(stream, 0.3)  # wall seconds: 3 simulated seconds
        finally:
            await close(node, enc)
        return node, belt, samples

    node, belt, samples = clock.run(main(), time_scale=10.0)
    assert len(samples) > 500
    t = np.array([s.t_s for s in samples])
    steps = np.diff(t) / 0.002
    assert np.all(np.abs(steps - np.rint(steps)) < 1e-3) and np.all(np.rint(steps) >= 1)  # on the 2 ms grid
    truth = np.rint(np.asarray(belt.position_mm(t)) * TICKS_PER_MM)
    assert len(set((np.array([s.count for s in samples]) - truth).tolist())) == 1  # exact positions
    assert node.stats["tpdo_sent"] >= len(samples)


async def _frame_from_node(host: can.BusABC, cob_id: int, accept=lambda data: True) -> can.Message:
    """The next frame the host receives on cob_id whose data `accept`s (frames on other COB-IDs pass by)."""
    deadline = time.monotonic() + 10.0  # hang guard; never reached when the node answers
    while time.monotonic() < deadline:
        msg = await asyncio.to_thread(host.recv, 0.2)
        if msg is not None and msg.arbitration_id == cob_id and accept(bytes(msg.data)):
            return msg
    raise AssertionError(f"no frame on COB-ID 0x{cob_id:03X}")


@pytest.mark.asyncio
async def test_the_sim_node_is_a_cia301_slave_for_nmt_sdo_and_heartbeat() -> None:
    """The CiA 301 part of the simulated nodes (firmware_io.canopen.slave), driven frame by frame by a bare
    host: 1017h, the SDO aborts, NMT addressing, no SDO while STOPPED, a node reset by NMT."""
    ch = channel()
    node = SimEncoderNode(StepBelt(time.time(), 0.0), ch, node_id=NODE_ID, heartbeat_ms=50)
    host = can.Bus(channel=ch, interface="virtual")
    request_cob, response_cob = cia406.sdo_request_cob_id(NODE_ID), cia406.sdo_response_cob_id(NODE_ID)

    def send(cob_id: int, data: bytes) -> None:
        host.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    async def ask(request: bytes) -> cia406.SdoFrame:
        send(request_cob, request)
        return cia406.decode_sdo_response((await _frame_from_node(host, response_cob)).data)

    await node.start()
    try:
        answer = await ask(cia406.encode_sdo_download_request(cia406.OD_PRODUCER_HEARTBEAT_TIME, 0, 20, 2))
        assert answer.kind is cia406.SdoKind.DOWNLOAD_RESPONSE and node.heartbeat_ms == 20
        assert (await ask(cia406.encode_sdo_upload_request(cia406.OD_PRODUCER_HEARTBEAT_TIME, 0))).value == 20
        for index, request, code in [
            (0x6200, cia406.encode_sdo_upload_request(0x6200, 1), cia406.SDO_ABORT_SUBINDEX_NOT_FOUND),
            (0x1234, cia406.encode_sdo_upload_request(0x1234, 0), cia406.SDO_ABORT_OBJECT_NOT_FOUND),
            (0x6200, bytes([0x60, 0x00, 0x62, 0x00, 0, 0, 0, 0]), cia406.SDO_ABORT_COMMAND_INVALID),  # scs 3
        ]:
            answer = await ask(request)
            assert (answer.kind, answer.index, answer.abort_code) == (cia406.SdoKind.ABORT, index, code)
        assert node.stats["rx_malformed"] == 1 and node.stats["sdo_aborted"] == 3

        send(cia406.NMT_COB_ID, cia406.encode_nmt(cia406.NmtCommand.STOP, NODE_ID + 1))  # another node's
        send(cia406.NMT_COB_ID, cia406.encode_nmt(cia406.NmtCommand.STOP, 0))  # all nodes
        send(request_cob, cia406.encode_sdo_upload_request(cia406.OD_CYCLIC_TIMER, 0))  # STOPPED: no answer
        send(cia406.NMT_COB_ID, cia406.encode_nmt(cia406.NmtCommand.START, NODE_ID))
        answer = await ask(cia406.encode_sdo_upload_request(cia406.OD_TOTAL_MEASURING_RANGE, 0))
        assert answer.index == cia406.OD_TOTAL_MEASURING_RANGE  # the first answer since: not the one to 6200h
        assert node.state is cia406.NmtState.OPERATIONAL and node.stats["nmt_received"] == 2

        send(cia406.NMT_COB_ID, cia406.encode_nmt(cia406.NmtCommand.RESET_NODE, NODE_ID))
        boot_up = cia406.encode_heartbeat(cia406.NmtState.BOOT_UP)
        await _frame_from_node(host, cia406.heartbeat_cob_id(NODE_ID), lambda data: data == boot_up)
        assert node.stats["resets"] == 1 and node.heartbeat_ms == 50  # the power-on 1017h again
        assert node.state is cia406.NmtState.PRE_OPERATIONAL
    finally:
        await node.stop()
        host.shutdown()


class BusWatch(can.Listener):
    """Every frame a third party sees on the bus, by COB-ID (the virtual bus does not echo a sender's own)."""

    def __init__(self, ch: str) -> None:
        self.bus = can.Bus(channel=ch, interface="virtual")
        self.cob_ids: list[int] = []
        self.notifier = can.Notifier(self.bus, [self], 0.02)

    def on_message_received(self, msg: can.Message) -> None:
        self.cob_ids.append(msg.arbitration_id)

    def host_requests(self) -> int:
        """NMT commands and SDO requests to the node: what only a host that brings it up sends."""
        return sum(cob in (0, cia406.sdo_request_cob_id(NODE_ID)) for cob in self.cob_ids)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


class FastListener(FastEncoder):
    LISTEN_FIRST_POSITION_TIMEOUT_S = 0.3


async def listener_on(ch: str, **kw) -> CanEncoder:
    enc = FastListener(ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, listen_only=True,
                       measuring_range=kw.pop("measuring_range", 2**16), stale_periods=25, **kw)
    await enc.start()
    return enc


@pytest.mark.asyncio
async def test_listen_only_reads_a_node_another_host_runs_without_sending_a_frame() -> None:
    _belt, node, owner = await make_pair(node_kw={"measuring_range": 2**16, "heartbeat_ms": 20})
    watch = BusWatch(owner.channel)
    try:
        listener = await listener_on(owner.channel)
        try:
            async with listener.samples() as mine, owner.samples() as theirs:
                (seen, faults), (owned, owner_faults) = await asyncio.gather(collect(mine, 0.3),
                                                                             collect(theirs, 0.3))
            assert not faults and not owner_faults  # the owner's node kept running as it was
            assert len(owned) > 50 and len(offsets_to_truth(node, owned)) == 1
            assert len(seen) > 50 and len(offsets_to_truth(node, seen)) == 1  # the belt's counts, exactly
            assert watch.host_requests() == 0 and listener.stats.bringups == 0
            assert owner.stats.bringups == 1 and node.state is cia406.NmtState.OPERATIONAL
        finally:
            await listener.stop()
    finally:
        watch.close()
        await close(node, owner)


@pytest.mark.asyncio
async def test_listen_only_waits_for_the_owner_to_restart_a_reset_node() -> None:
    _belt, node, owner = await make_pair(node_kw={"measuring_range": 2**16, "heartbeat_ms": 20})
    watch = BusWatch(owner.channel)
    try:
        listener = await listener_on(owner.channel)
        try:
            async with listener.samples() as stream:
                samples, _ = await collect(stream, 0.1)
                t_reset_s = time.time()
                n_before = len(watch.cob_ids)
                node.reset()  # the position value restarts at 0; the owner brings the node up again
                more, faults = await collect(stream, 0.4)
            assert [type(f) for f in faults] == [NodeResetFault]
            assert "listen-only, waiting for the host that owns it" in str(faults[0])
            assert owner.stats.bringups == 2 and listener.stats.bringups == 0
            # The NMT commands on the bus since the reset are the owner's bring-up: pre-operational, start.
            assert watch.cob_ids[n_before:].count(0) == 2
            after = [s for s in samples + more if s.t_s >= t_reset_s]
            before = [s for s in samples + more if s.t_s < t_reset_s]
            assert len(after) > 50 and len(offsets_to_truth(node, after)) == 1
            expected = before[-1].count + 100 * TICKS_PER_MM * (after[0].t_s - before[-1].t_s)
            assert abs(after[0].count - expected) < 0.5 * TICKS_PER_MM  # re-based, no jump
            assert listener.active_faults == frozenset() and listener.stats.rebases == 1
        finally:
            await listener.stop()
    finally:
        watch.close()
        await close(node, owner)


@pytest.mark.asyncio
async def test_listen_only_start_says_the_owner_has_not_started_the_node() -> None:
    ch = channel()
    node = SimEncoderNode(StepBelt(time.time(), 100.0), ch, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM,
                          heartbeat_ms=20)
    await node.start()
    watch = BusWatch(ch)
    try:
        with pytest.raises(DeviceInitError, match=r"no TPDO1 position .* within 0\.3 s of listening "
                                                  r"\(listen-only: the host that owns the node has not "
                                                  r"started it; its heartbeat says PRE_OPERATIONAL\)"):
            await listener_on(ch)
        assert watch.host_requests() == 0 and node.state is cia406.NmtState.PRE_OPERATIONAL
    finally:
        watch.close()
        await node.stop()


def test_listen_only_needs_the_measuring_range() -> None:
    with pytest.raises(ValueError, match="listen_only needs measuring_range"):
        EncoderConfig("x", node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, listen_only=True)
    with pytest.raises(ValueError, match="listen_only must be True or False, got 1"):
        EncoderConfig("x", node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, listen_only=1, measuring_range=2**16)
