# Interop: CanEncoder follows an encoder built on canopen's LocalNode (an independent CANopen stack).
"""The peer is canopen.LocalNode with a CiA 406 object dictionary built in code (1017h, 6002h, 6004h, 6200h,
TPDO1 1800h/1A00h mapping 6004h). canopen's SDO server answers the driver's configuration, its NMT slave and
heartbeat producer handle the state, and its own PDO machinery (tpdo[1].start(period), a python-can cyclic
task) sends the position. The few lines of "encoder firmware" below only do what canopen leaves to the
application: start/stop the cyclic TPDO on NMT state changes and 6200h writes, and put the belt position
into 6004h.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import time
import uuid

import canopen
import pytest
from canopen import objectdictionary as od
from encoder_helpers import collect

from firmware_io.encoder import cia406
from firmware_io.encoder.driver import CanEncoder, NodeResetFault

NODE_ID = 9
TICKS_PER_MM = 40.0
# 2000 ticks = 50 mm: wraps a few times in the test. The firmware loop below is an asyncio task that a loaded
# machine can stall for tens of ms while canopen's cyclic thread keeps sending the old value; the range must
# keep the step after such a stall below half a range (166 ms at 150 mm/s), as a real encoder's would.
RANGE = 2000
SPEED_MM_S = 150.0
POSITION_UPDATE_S = 0.001  # how often the firmware loop copies the belt position into 6004h
RESET_JUMP_TOLERANCE_MM = 10.0  # re-basing extrapolates across the reset gap at the last measured speed


class FastEncoder(CanEncoder):
    SDO_TIMEOUT_S = 0.2
    SDO_RETRIES = 2
    FIRST_POSITION_TIMEOUT_S = 1.0
    BRINGUP_RETRY_S = 0.05


def _var(name: str, index: int, subindex: int, data_type: int, default: int,
         access: str = "rw") -> od.ODVariable:
    var = od.ODVariable(name, index, subindex)
    var.data_type = data_type
    var.default = default
    var.access_type = access
    var.pdo_mappable = index == cia406.OD_POSITION_VALUE
    return var


def cia406_object_dictionary(node_id: int) -> od.ObjectDictionary:
    d = od.ObjectDictionary()
    d.add_object(_var("Producer heartbeat time", 0x1017, 0, od.UNSIGNED16, 0))
    d.add_object(_var("Total measuring range", 0x6002, 0, od.UNSIGNED32, RANGE, "ro"))
    d.add_object(_var("Position value", 0x6004, 0, od.UNSIGNED32, 0, "ro"))
    d.add_object(_var("Cyclic timer", 0x6200, 0, od.UNSIGNED16, 0))
    comm = od.ODRecord("Transmit PDO 1 communication parameter", 0x1800)
    comm.add_member(_var("Highest sub-index supported", 0x1800, 0, od.UNSIGNED8, 5, "const"))
    comm.add_member(_var("COB-ID used by TPDO", 0x1800, 1, od.UNSIGNED32, 0x180 + node_id))
    comm.add_member(_var("Transmission type", 0x1800, 2, od.UNSIGNED8, 254))
    comm.add_member(_var("Event timer", 0x1800, 5, od.UNSIGNED16, 0))
    d.add_object(comm)
    mapping = od.ODRecord("Transmit PDO 1 mapping parameter", 0x1A00)
    mapping.add_member(_var("Number of mapped objects", 0x1A00, 0, od.UNSIGNED8, 1))
    mapping.add_member(_var("Mapped object 1", 0x1A00, 1, od.UNSIGNED32, (0x6004 << 16) | (0 << 8) | 32))
    d.add_object(mapping)
    return d


class LocalNodeEncoder:
    """canopen LocalNode plus the minimal application glue of an encoder."""

    def __init__(self, channel: str, t0_s: float) -> None:
        self.t0_s = t0_s
        self.offset_ticks = 0
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.node = canopen.LocalNode(NODE_ID, cia406_object_dictionary(NODE_ID))
        self.network.add_node(self.node)
        self.tpdo = self.node.tpdo[1]
        self.tpdo.read(from_od=True)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(0, self._on_nmt)  # after the NmtSlave's own callback: state is already new
        self.transmitting = False
        self.updates_t_s: list[float] = []  # when 6004h was updated ...
        self.updates_count: list[int] = []  # ... to the belt position in (unwrapped, offset-free) ticks
        self.update_position()
        self.power_on()

    def true_count_at(self, t_s: float) -> int:
        return round(SPEED_MM_S * (t_s - self.t0_s) * TICKS_PER_MM)

    def power_on(self) -> None:
        self.node.nmt.state = "INITIALISING"  # sends the boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"
        self._apply_state()

    def reset(self) -> None:
        """Node reset of an incremental encoder: the position restarts at 0."""
        self.offset_ticks = self.true_count_at(time.time())
        self.power_on()

    def raw_now(self) -> int:
        return (self.true_count_at(time.time()) - self.offset_ticks) % RANGE

    def update_position(self) -> None:
        t_s = time.time()
        true_count = self.true_count_at(t_s)
        raw = (true_count - self.offset_ticks) % RANGE
        self.node.sdo["Position value"].raw = raw  # what an SDO read of 6004h returns
        self.tpdo["Position value"].raw = raw  # the cyclic TPDO task sends this from now on
        self.updates_t_s.append(t_s)
        self.updates_count.append(true_count)

    def sent_candidates(self, t_s: float) -> tuple[int, ...]:
        """Belt counts a PDO sent at t_s can carry: the last update before t_s, or the one before it (the
        cyclic thread may have copied the data just before that update landed)."""
        i = bisect.bisect_right(self.updates_t_s, t_s)
        return tuple(self.updates_count[max(0, i - 2):i])

    def _cycle_s(self) -> float:
        return self.node.sdo["Cyclic timer"].raw / 1000.0

    def _apply_state(self) -> None:
        operational = self.node.nmt.state == "OPERATIONAL"
        if operational and self._cycle_s() > 0 and not self.transmitting:
            self.tpdo.start(self._cycle_s())
            self.transmitting = True
        elif not operational and self.transmitting:
            self.tpdo.stop()
            self.transmitting = False

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._apply_state()

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index == cia406.OD_CYCLIC_TIMER and self.transmitting:
            period_s = int.from_bytes(data, "little") / 1000.0
            self.tpdo.stop()
            self.transmitting = False
            if period_s > 0:
                self.tpdo.start(period_s)
                self.transmitting = True

    def close(self) -> None:
        self.node.nmt.stop_heartbeat()
        self.tpdo.stop()
        self.network.disconnect()


async def run_firmware(peer: LocalNodeEncoder) -> None:
    while True:
        peer.update_position()
        await asyncio.sleep(POSITION_UPDATE_S)


def mismatches(peer: LocalNodeEncoder, samples: list, offset_ticks: int) -> list:
    """Samples whose count is not what the peer sent (up to the driver's constant origin offset)."""
    return [s for s in samples if s.count - offset_ticks not in peer.sent_candidates(s.t_s)]


def origin_offset(peer: LocalNodeEncoder, sample) -> int:
    return sample.count - peer.sent_candidates(sample.t_s)[-1]


@pytest.mark.asyncio
async def test_driver_follows_canopen_local_node_across_wraps_and_a_reset() -> None:
    channel = f"interop-{uuid.uuid4().hex[:8]}"
    peer = LocalNodeEncoder(channel, time.time())
    firmware = asyncio.get_running_loop().create_task(run_firmware(peer))
    enc = FastEncoder(channel, node_id=NODE_ID, ticks_per_mm=TICKS_PER_MM, cycle_ms=4, stale_periods=10,
                      heartbeat_producer_ms=50, heartbeat_timeout_s=0.3)
    try:
        await enc.start()
        # The driver configured the peer through canopen's SDO server and started it with NMT.
        assert enc.measuring_range == RANGE
        assert peer.node.sdo["Cyclic timer"].raw == 4
        assert peer.node.sdo["Producer heartbeat time"].raw == 50
        assert peer.node.nmt.state == "OPERATIONAL"
        async with enc.samples() as stream:
            samples, faults = await collect(stream, 0.6)
            assert not faults
            assert len(samples) > 60
            assert enc.node_state is cia406.NmtState.OPERATIONAL  # canopen's heartbeat producer
            assert enc.stats["wraps_forward"] >= 1  # 0.6 s * 150 mm/s = 90 mm = 1.8 ranges
            offset = origin_offset(peer, samples[-1])
            assert mismatches(peer, samples, offset) == []
            assert samples[-1].count - samples[0].count > 60 * TICKS_PER_MM  # not the wrapped raw value

            # Reset mid-range, where a missing re-base would show as a jump of about half a range.
            while not 0.4 * RANGE < peer.raw_now() < 0.6 * RANGE:
                await asyncio.sleep(0.001)
            t_reset_s = time.time()
            peer.reset()
            more, faults = await collect(stream, 0.6)
        assert any(isinstance(f, NodeResetFault) for f in faults)
        assert peer.node.nmt.state == "OPERATIONAL"  # the driver re-started it
        after = [s for s in more if s.t_s > t_reset_s + 0.01]
        assert len(after) > 50
        # The count continued across the reset (re-based at the last speed) and then follows the peer exactly.
        offset_after = origin_offset(peer, after[-1])
        assert mismatches(peer, after, offset_after) == []
        assert abs(offset_after - offset) / TICKS_PER_MM < RESET_JUMP_TOLERANCE_MM
        assert enc.stats["rebases"] == 1
        assert enc.stats["malformed_position"] == 0 and enc.stats["handler_errors"] == 0
    finally:
        await enc.stop()
        firmware.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await firmware
        peer.close()
