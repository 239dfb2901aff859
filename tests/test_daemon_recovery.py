# The daemon recovers from device faults: the belt drive (fault reset, heartbeat trip, lost commands), the
# robot controller's restart.
from __future__ import annotations

import asyncio
import contextlib
import time
import types
import uuid
from collections.abc import Callable

import pytest

from appliance.daemon.device_tasks import (
    BeltStartError,
    BeltTask,
    DeviceTaskError,
    DeviceTimeouts,
    MotionTask,
)
from appliance.daemon.supervisor import Heartbeats
from appliance.frames import Frames
from firmware_io.conveyor.can_drive import CanConveyorDrive, CanDriveConfig
from firmware_io.conveyor.cia402 import DriveState
from firmware_io.robot.link import RobotLink
from firmware_io.runtime import clock
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.conveyor import SimConveyorDrive
from firmware_io.sim.plant.conveyor_node import SimConveyorNode
from firmware_io.sim.plant.items import cucumber_slice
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
        with pytest.raises(BeltStartError, match=r"could not be run at 120 mm/s in 4 attempts: .*0x4310"):
            await asyncio.wait_for(belt.run(), WAIT_S)
        assert node.stats["fault_resets_refused"] == belt.START_ATTEMPTS == 4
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
