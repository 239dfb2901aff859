# The daemon recovers from device faults: the belt drive (fault reset, heartbeat trip, lost commands), the
# robot controller's restart, a jammed panel button, belt that passed the laser unscanned.
from __future__ import annotations

import asyncio
import contextlib
import time
import types
import uuid
from collections.abc import Callable

import can
import numpy as np
import pytest

from appliance.daemon import device_tasks
from appliance.daemon.belt_task import BeltStartError, BeltTask
from appliance.daemon.device_tasks import (
    AcquisitionTask,
    BeltTracker,
    DeviceTaskError,
    DeviceTimeouts,
    MotionTask,
    PanelTask,
)
from appliance.daemon.supervisor import Heartbeats
from appliance.frames import Frames
from appliance.leds import Indication
from appliance.scanfile import Scan
from firmware_io.conveyor.can_drive import CanConveyorDrive, CanDriveConfig
from firmware_io.conveyor.cia402 import DriveState
from firmware_io.encoder.base import EncoderSample
from firmware_io.errors import DeviceError, DeviceTimeoutError
from firmware_io.panel.dio_frames import Button
from firmware_io.panel.driver import PanelDriver, PanelEventKind
from firmware_io.robot.link import RobotLink
from firmware_io.runtime import clock
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.conveyor import SimConveyorDrive
from firmware_io.sim.plant.conveyor_node import SimConveyorNode
from firmware_io.sim.plant.items import cucumber_slice
from firmware_io.sim.plant.panel_node import SimPanelNode
from firmware_io.sim.plant.robot import SimRobot
from firmware_io.sim.plant.world import World

NODE_ID = 30
HOST_NODE_ID = 127
SPEED_MM_S = 120.0
COMMAND_TIMEOUT_S = 1.0  # for commands that must succeed on a loaded machine
WAIT_S = 10.0  # hang guard of until(); never reached when the code works


async def until(condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"still not true after {timeout_s} s: {what}")
        await asyncio.sleep(0.005)


class FastBelt(BeltTask):
    RETRY_INITIAL_S = 0.02
    RETRY_MAX_S = 0.05
    CHECK_PERIOD_S = 0.01


@contextlib.asynccontextmanager
async def cell(*, wanted: Callable[[], bool] = lambda: True, **drive_kw):
    """A belt, its simulated CiA 402 node on a virtual bus, the CAN driver and a BeltTask on it."""
    ch = f"recover-{uuid.uuid4().hex[:8]}"
    belt = Belt(clock.now_s(), 0.0, accel_mm_s2=2000.0)
    node = SimConveyorNode(SimConveyorDrive(belt), ch, NODE_ID, interface="virtual", heartbeat_ms=50)
    await node.start()
    drive_kw.setdefault("command_timeout_s", COMMAND_TIMEOUT_S)
    drive = CanConveyorDrive(CanDriveConfig(ch, "virtual", NODE_ID, **drive_kw))
    faults: list[tuple[str, str]] = []
    task = FastBelt(types.SimpleNamespace(conveyor=drive), SPEED_MM_S, wanted=wanted,
                    on_fault=lambda kind, message: faults.append((kind, message)))
    task.faults = faults  # type: ignore[attr-defined]
    try:
        yield node, drive, task
    finally:
        await drive.close()
        await node.stop()


def running(node: SimConveyorNode) -> bool:
    return node.state is DriveState.OPERATION_ENABLED and node.target_velocity == int(SPEED_MM_S * 100)


@pytest.mark.asyncio
async def test_a_drive_fault_is_named_reset_and_the_belt_runs_again() -> None:
    async with cell() as (node, _drive, belt):
        await belt.forward()
        watch = asyncio.get_running_loop().create_task(belt.run())
        try:
            node.inject_fault(0x2310)  # over-current: the drive trips, the belt ramps to 0
            await until(lambda: belt.restarts == 1, "belt restarted after the drive fault")
            assert running(node)
            assert node.stats["fault_resets"] == 1 and belt.stops == 1
            assert belt.faults[0][0] == "conveyor" and "FAULT" in belt.faults[0][1]  # type: ignore[attr-defined]
            assert "0x2310" in belt.faults[0][1]  # type: ignore[attr-defined]
        finally:
            watch.cancel()
            await asyncio.gather(watch, return_exceptions=True)


@pytest.mark.asyncio
async def test_a_fault_that_will_not_reset_ends_in_a_bounded_number_of_attempts() -> None:
    async with cell(command_timeout_s=0.3) as (node, _drive, belt):
        await belt.forward()
        node.inject_fault(0x4310, resettable=False)  # over-temperature: the cause stays
        with pytest.raises(BeltStartError,
                           match=r"could not be run at 120 mm/s in 6 attempts .*0x4310") as info:
            await asyncio.wait_for(belt.run(), WAIT_S)
        assert isinstance(info.value, DeviceError) and info.value.kind == "conveyor"  # the safe stop's kind
        assert node.stats["fault_resets_refused"] == belt.START_ATTEMPTS == 6
        assert node.state is DriveState.FAULT


@pytest.mark.asyncio
async def test_a_heartbeat_trip_after_a_host_stall_is_reset_once_the_host_is_back() -> None:
    async with cell(host_node_id=HOST_NODE_ID, host_heartbeat_ms=20, consumer_heartbeat_ms=200,
                    abort_option=3) as (node, drive, belt):
        await belt.forward()
        watch = asyncio.get_running_loop().create_task(belt.run())
        try:
            await until(lambda: node.stats["host_heartbeats"] > 2, "the drive supervises the host")
            await drive.supervision.stop()  # the host's heartbeat stops, as in a stalled daemon
            await until(lambda: node.state is DriveState.FAULT, "the drive tripped on the lost heartbeat")
            drive.supervision.start()  # the host is back
            await until(lambda: belt.restarts == 1, "belt restarted after the heartbeat trip")
            assert running(node) and drive.host_heartbeat_running
            assert "0x8130" in belt.faults[0][1]  # type: ignore[attr-defined]
        finally:
            watch.cancel()
            await asyncio.gather(watch, return_exceptions=True)


@pytest.mark.asyncio
async def test_a_command_lost_under_load_is_retried_not_a_safe_stop() -> None:
    async with cell(command_timeout_s=0.1) as (node, _drive, belt):
        node.silence(0.15)  # the first attempt's answers are not sent (a host or bus too loaded)
        await belt.forward("start-up")
        assert running(node) and belt.attempts_failed >= 1


@pytest.mark.asyncio
async def test_the_belt_is_left_alone_while_not_wanted() -> None:
    wanted = False
    async with cell(wanted=lambda: wanted) as (node, _drive, belt):
        await belt.forward()
        watch = asyncio.get_running_loop().create_task(belt.run())
        try:
            node.inject_fault(0x2310)
            await asyncio.sleep(0.2)  # a procedure drives the belt: the watch must not reset it
            assert node.state is DriveState.FAULT and belt.stops == 0
            wanted = True
            await until(lambda: belt.restarts == 1, "belt restarted once wanted")
            assert running(node)
        finally:
            watch.cancel()
            await asyncio.gather(watch, return_exceptions=True)


# ---- the robot controller restarts -------------------------------------------------------------------


class FastLink(RobotLink):
    HEARTBEAT_INTERVAL_S = 0.1
    ACK_TIMEOUT_S = 0.08
    HANDSHAKE_TIMEOUT_S = 0.5


@pytest.mark.asyncio
async def test_a_restarted_robot_controller_ends_the_motion_run_and_the_next_run_homes_it(tmp_path) -> None:
    world = World(Belt(clock.now_s(), 100.0))
    sim = SimRobot(world, cucumber_slice, speed_factor=4.0, link_dir=tmp_path, seed=3)
    await sim.start()
    devices = types.SimpleNamespace(robot=lambda: FastLink.connect(sim.port_path), robot_port=sim.port_path)
    frames = Frames.from_mount(0.0, 0.0, 0.0, y_col0_mm=0.0, ticks_per_mm=10.0)
    motion = MotionTask(devices, Heartbeats(), lambda: frames, timeouts=DeviceTimeouts())  # type: ignore[arg-type]
    try:
        run = asyncio.get_running_loop().create_task(motion.run())
        await asyncio.wait_for(motion.ready.wait(), WAIT_S)
        assert sim.homed
        old_boot = sim.boot_id
        sim.power_cycle()  # new boot id, arm not homed, queue forgotten; the line never drops
        with pytest.raises(DeviceTaskError, match=f"robot controller restarted \\(boot {old_boot} -> "):
            await asyncio.wait_for(run, WAIT_S)
        assert motion.queue is None and not motion.ready.is_set()  # that run's queue is stopped
        assert not sim.homed
        run = asyncio.get_running_loop().create_task(motion.run())  # the supervisor's restart
        await asyncio.wait_for(motion.ready.wait(), WAIT_S)
        assert sim.homed and motion.link is not None and motion.link.boot_id == sim.boot_id
        run.cancel()
        await asyncio.gather(run, return_exceptions=True)
    finally:
        await sim.close()


# ---- a jammed panel button ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_jammed_teach_button_is_named_once_and_ignored_until_released() -> None:
    ch = f"panel-{uuid.uuid4().hex[:8]}"
    node = SimPanelNode(ch, 20, seed=7)
    await node.start()
    bus = can.Bus(interface="virtual", channel=ch)
    driver = PanelDriver(bus, 20, long_press_s=0.2, heartbeat_timeout_s=1.0, start_timeout_s=2.0)
    devices = types.SimpleNamespace(panel=lambda: driver)
    panel = PanelTask(devices, Heartbeats(), lambda: Indication.ASSEMBLING)  # type: ignore[arg-type]
    panel.stuck_s = 0.6
    stuck: list[tuple[Button, float]] = []
    panel.on_stuck = lambda button, held_s: stuck.append((button, held_s))
    run = asyncio.get_running_loop().create_task(panel.run())
    try:
        await until(lambda: driver.inputs_known, "panel up")
        await node.hold(Button.TEACH)
        await until(lambda: bool(stuck), "the jam named")
        assert stuck[0][0] is Button.TEACH and stuck[0][1] >= 0.6 and panel.stuck == {Button.TEACH}
        await asyncio.sleep(0.3)
        assert len(stuck) == 1  # named once per jam
        await node.release(Button.TEACH)
        await until(lambda: not panel.stuck, "released")
        await node.press(0.05, Button.TEACH)  # an ordinary press counts again
        await asyncio.sleep(0.2)
        kinds = []
        while not panel.events.empty():
            kinds.append(panel.events.get_nowait().kind)
        # the jam's own long press went on (it was not known to be a jam yet), its release did not
        assert kinds == [PanelEventKind.PRESS, PanelEventKind.LONG_PRESS, PanelEventKind.PRESS,
                         PanelEventKind.SHORT_RELEASE]
    finally:
        run.cancel()
        await asyncio.gather(run, return_exceptions=True)
        bus.shutdown()
        await node.stop()


# ---- belt that passed the laser while the camera was out ---------------------------------------------


class _Belt100:
    """A belt at 100 mm/s from 0 at t0, on the host clock; the encoder reports it at 40 ticks/mm."""

    def __init__(self) -> None:
        self.t0_s = clock.now_s()

    def mm(self) -> float:
        return 100.0 * (clock.now_s() - self.t0_s)


class _FakeEncoder:
    def __init__(self, belt: _Belt100) -> None:
        self.belt, self.active_faults, self.stats, self.last_extrapolated_count = belt, set(), {}, None

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    def samples(self, *, raise_faults: bool):
        belt = self.belt

        class _Stream:
            def __aiter__(self):
                return self

            async def __anext__(self):
                await asyncio.sleep(0.01)
                return EncoderSample(clock.now_s(), round(40.0 * belt.mm()))

            def close(self) -> None: ...

        return _Stream()


class _FakeCamera:
    """Batches every 20 ms except while silent; the belt positions at which an item scan ends come from
    ``emit_at_mm`` (the fake acquire hands one on there)."""

    geometry = None

    def __init__(self) -> None:
        self.silent = False

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    async def batches(self):
        while True:
            await asyncio.sleep(0.02)
            if not self.silent:
                yield object()


def _fake_acquire(scan_at_mm: list[float], tracker: BeltTracker):
    async def acquire(encoder_samples, batches, geometry, out, **kw):
        async def enc() -> None:
            async for _ in encoder_samples:
                pass

        reader = asyncio.get_running_loop().create_task(enc())
        try:
            async for _ in batches:
                latest = tracker.latest
                if scan_at_mm and latest is not None and latest[1] / 40.0 >= scan_at_mm[0]:
                    end_mm = scan_at_mm.pop(0)
                    await out.put(Scan(np.zeros((200, 10), np.float32), 0.5, 1.4,
                                       {"belt_x0_mm": end_mm - 100.0, "item_index": 1}))  # each run's first
        finally:
            reader.cancel()

    return acquire


@pytest.mark.asyncio
async def test_belt_that_passed_the_laser_between_two_acquisition_runs_is_named_as_not_scanned(
        monkeypatch) -> None:
    belt, camera = _Belt100(), _FakeCamera()
    tracker = BeltTracker(40.0)
    monkeypatch.setattr(device_tasks, "acquire", _fake_acquire([30.0, 250.0], tracker))
    devices = types.SimpleNamespace(encoder=lambda: _FakeEncoder(belt), camera=lambda: camera,
                                    cell=types.SimpleNamespace(encoder=types.SimpleNamespace(ticks_per_mm=40.0)))
    scans: asyncio.Queue[Scan] = asyncio.Queue(8)
    acq = AcquisitionTask(devices, scans, Heartbeats(), tracker,  # type: ignore[arg-type]
                          timeouts=DeviceTimeouts(encoder_silent_s=1.0, camera_silent_s=0.3))
    spans: list[tuple[float, float, str]] = []
    acq.on_not_scanned = lambda a, b, why: spans.append((a, b, why))
    first = asyncio.get_running_loop().create_task(acq.run())
    await until(lambda: not scans.empty(), "the first item scan handed on")
    camera.silent = True  # the camera goes quiet: the run ends after camera_silent_s
    with pytest.raises(DeviceTaskError, match="no camera profiles"):
        await asyncio.wait_for(first, WAIT_S)
    assert spans == []
    await asyncio.sleep(0.2)  # the supervisor's back-off: the belt runs on, unscanned
    camera.silent = False
    second = asyncio.get_running_loop().create_task(acq.run())
    try:
        await until(lambda: bool(spans), "the span not scanned named")
        (from_mm, to_mm, why), here_mm = spans[0], belt.mm()
        assert from_mm == pytest.approx(30.0)  # where the last whole item scan ended
        assert 30.0 + 0.3 * 100 < to_mm <= here_mm  # at least the silence and the back-off later
        assert "no camera profiles" in why
        assert acq.spans_not_scanned == 1 and acq.mm_not_scanned == pytest.approx(to_mm - from_mm)
        await until(lambda: scans.qsize() == 2, "the second run's first item scan handed on")
        assert len(spans) == 1  # once per outage
        # each acquire() run numbers its items from 1: the daemon's numbers go on across runs
        assert [scans.get_nowait().meta["item_index"] for _ in range(2)] == [1, 2]
    finally:
        second.cancel()
        await asyncio.gather(second, return_exceptions=True)


class _LateDrive:
    """A drive whose answers come later than its configured timeout: a command succeeds only once the
    caller waits at least ``needed`` times as long."""

    status = None

    def __init__(self, needed: float) -> None:
        self.needed, self.timeout_factor, self.factors, self.commanded_mm_s = needed, 1.0, [], 0.0

    def set_timeout_factor(self, factor: float) -> None:
        self.timeout_factor = factor

    async def set_speed(self, speed_mm_s: float) -> None:
        self.factors.append(self.timeout_factor)
        if self.timeout_factor < self.needed:
            raise DeviceTimeoutError("no SDO answer for 6060h:0 within the timeout")
        self.commanded_mm_s = speed_mm_s


@pytest.mark.asyncio
async def test_answers_late_under_load_are_waited_for_longer_at_each_attempt() -> None:
    drive = _LateDrive(needed=4.0)
    belt = FastBelt(types.SimpleNamespace(conveyor=drive), SPEED_MM_S, wanted=lambda: True)
    await belt.forward("start-up")
    assert drive.factors == [1.0, 2.0, 4.0] and drive.commanded_mm_s == SPEED_MM_S
    assert drive.timeout_factor == 1.0  # the configured timeout again once started
    never = _LateDrive(needed=100.0)
    belt = FastBelt(types.SimpleNamespace(conveyor=never), SPEED_MM_S, wanted=lambda: True)
    with pytest.raises(BeltStartError, match="in 6 attempts: no SDO answer"):
        await belt.forward("start-up")
    assert never.factors == [1.0, 2.0, 4.0, 8.0, 8.0, 8.0] and never.timeout_factor == 1.0  # bounded


def test_the_drive_timeout_factor_stretches_the_configured_timeout_and_restores_it() -> None:
    drive = CanConveyorDrive(CanDriveConfig("x", "virtual", NODE_ID, command_timeout_s=0.2))
    drive.set_timeout_factor(4.0)
    assert drive.link.config.command_timeout_s == pytest.approx(0.8) and drive.timeout_factor == 4.0
    drive.set_timeout_factor(1.0)
    assert drive.link.config.command_timeout_s == pytest.approx(0.2)
    for bad in (0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="timeout factor"):
            drive.set_timeout_factor(bad)


@pytest.mark.asyncio
async def test_at_start_up_a_drive_that_answers_only_after_a_while_is_waited_for_within_a_bound() -> None:
    class Booting(_LateDrive):
        def __init__(self, answers_at_call: int) -> None:
            super().__init__(needed=1.0)
            self.answers_at_call = answers_at_call

        async def set_speed(self, speed_mm_s: float) -> None:
            self.factors.append(self.timeout_factor)
            if len(self.factors) < self.answers_at_call:
                raise DeviceTimeoutError("no SDO answer for 6060h:0 (the drive is still booting)")
            self.commanded_mm_s = speed_mm_s

    booting = Booting(answers_at_call=10)  # more than START_ATTEMPTS
    belt = FastBelt(types.SimpleNamespace(conveyor=booting), SPEED_MM_S, wanted=lambda: True)
    with pytest.raises(BeltStartError, match=r"in 6 attempts: no SDO answer"):
        await belt.forward("restart")  # a restart keeps its bound of attempts
    booting.factors.clear()
    await belt.forward("start-up", within_s=2.0)
    assert len(booting.factors) == 10 and booting.commanded_mm_s == SPEED_MM_S
    never = Booting(answers_at_call=10**6)
    belt = FastBelt(types.SimpleNamespace(conveyor=never), SPEED_MM_S, wanted=lambda: True)
    t0 = time.monotonic()
    with pytest.raises(BeltStartError, match=r"attempts \(within 0.5 s\): no SDO answer"):
        await belt.forward("start-up", within_s=0.5)
    assert time.monotonic() - t0 < 0.5 + 1.0  # bounded by within_s (and one more attempt)


@pytest.mark.asyncio
async def test_a_restart_waits_for_a_drive_that_answers_late_but_not_for_one_that_refuses() -> None:
    class Belt2(FastBelt):
        RESTART_WITHIN_S = 2.0

    class Tripped(_LateDrive):
        """Reports FAULT (a heartbeat trip); resets only from the tenth try on (the host starved: first no
        answer in time, then trips again on the heartbeat)."""

        def __init__(self, refuse: bool) -> None:
            super().__init__(needed=1.0)
            self.refuse, self.resets = refuse, 0
            self.status = types.SimpleNamespace(state=DriveState.FAULT)
            self.last_emcy_code = 0x8130

        async def reset_fault(self) -> None:
            self.resets += 1
            if self.refuse:
                raise DeviceError("reset_fault() not accepted: the fault's cause persists")
            if self.resets < 5:
                raise DeviceTimeoutError("reset_fault(): no SDO answer for 6041h:0")
            if self.resets < 10:  # reset, then tripped again: the host's heartbeat still comes late
                error = DeviceError("in FAULT: the drive lost the host's heartbeat")
                error.emcy_code = 0x8130  # type: ignore[attr-defined]
                raise error
            self.status = types.SimpleNamespace(state=DriveState.OPERATION_ENABLED)

    late = Tripped(refuse=False)
    belt = Belt2(types.SimpleNamespace(conveyor=late), SPEED_MM_S, wanted=lambda: True)
    watch = asyncio.get_running_loop().create_task(belt.run())
    try:
        await until(lambda: belt.restarts == 1, "restarted once the host answers again")
        assert late.resets == 10 and late.commanded_mm_s == SPEED_MM_S  # past the 6 attempts
    finally:
        watch.cancel()
        await asyncio.gather(watch, return_exceptions=True)
    refusing = Tripped(refuse=True)
    belt = Belt2(types.SimpleNamespace(conveyor=refusing), SPEED_MM_S, wanted=lambda: True)
    with pytest.raises(BeltStartError, match=r"in 6 attempts.*not accepted"):
        await asyncio.wait_for(belt.run(), WAIT_S)
    assert refusing.resets == 6
