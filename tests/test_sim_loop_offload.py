# The simulated plant's heavy work stays off the event loop: substrates, their truth, the camera's renders.
"""The trial runs the daemon and the simulated cell on one event loop at several times real time, so a
callback that computes for a tenth of a second delays every device and the daemon by half a cell second.

The probe measures the CPU time the loop's own thread spends in each callback (time.thread_time), not wall
time: it is not inflated by other processes on a busy machine, and a thread holding the GIL meanwhile does
not count either. The substrate test also shows the probe catching CPU work done in a loop callback.
"""

from __future__ import annotations

import asyncio
import asyncio.events
import contextlib
import time

import numpy as np
import pytest

from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.cell import SubstrateFeeder
from firmware_io.sim.plant.items import bread_slice, cucumber_slice
from firmware_io.sim.plant.ranger import SimRanger
from firmware_io.sim.plant.ranger_optics import SensorModel
from firmware_io.sim.plant.world import World
from firmware_io.sim.trial.setups import make_setup
from firmware_io.sim.trial.supply import SUMMARIES, SubstrateSupply

SPEED_MM_S = 100.0
LOOP_CPU_BOUND_S = 0.030  # the longest callback allowed on the loop's thread, CPU seconds


@contextlib.contextmanager
def loop_cpu_probe():
    """Yields a list that gets, for every loop callback run meanwhile, its CPU seconds on the loop thread."""
    cpu: list[float] = []
    orig = asyncio.events.Handle._run

    def timed(handle):
        c0 = time.thread_time()
        try:
            return orig(handle)
        finally:
            cpu.append(time.thread_time() - c0)

    asyncio.events.Handle._run = timed
    try:
        yield cpu
    finally:
        asyncio.events.Handle._run = orig


async def _feed(world: World, make, count: int, interval_s: float) -> SubstrateFeeder:
    feeder = SubstrateFeeder(world, make, SPEED_MM_S, seed=3)
    feeder.start(interval_s, count)
    while len(feeder.fed) < count:
        await asyncio.sleep(0.01)
    await feeder.stop()
    for fed in feeder.fed:  # what the camera, the reaper and the trial ask of every fed substrate
        fed.placed.bbox_b_mm()
    world.extent_mm()
    return feeder


@pytest.mark.asyncio
async def test_substrates_are_made_off_the_loop() -> None:
    setup = make_setup("C", "iii", 1)  # a salad container: the costliest substrate of the trial
    supply = SubstrateSupply(setup.substrate, seed=1)
    try:
        await asyncio.to_thread(supply._ahead[0].result)  # made while the cell calibrates, in a trial
        world = World(Belt(time.time(), SPEED_MM_S))
        with loop_cpu_probe() as cpu:
            feeder = await _feed(world, supply, 3, 0.05)
        assert max(cpu) < LOOP_CPU_BOUND_S, f"longest loop callback {1e3 * max(cpu):.0f} ms CPU"
        for fed in feeder.fed:
            assert all(name in fed.placed.item.__dict__ for name in SUMMARIES)  # computed in the thread
    finally:
        supply.close()
    # The probe sees CPU work done in a loop callback (a busy wait of twice its bound).
    def busy() -> None:
        t_end = time.thread_time() + 2 * LOOP_CPU_BOUND_S
        while time.thread_time() < t_end:
            pass

    with loop_cpu_probe() as cpu:
        asyncio.get_running_loop().call_soon(busy)
        await asyncio.sleep(0.01)
    assert max(cpu) > LOOP_CPU_BOUND_S


def test_supply_is_the_same_however_it_is_paced() -> None:
    setup = make_setup("A", "iii", 4)
    with SubstrateSupply(setup.substrate, seed=4, ahead=1) as slow, \
            SubstrateSupply(setup.substrate, seed=4, ahead=3) as fast:
        rng = np.random.default_rng(0)
        a = [slow(rng).base for _ in range(3)]
        b = [fast(None).base for _ in range(3)]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.height_mm, y.height_mm) and x.params == y.params
    assert not np.array_equal(a[0].height_mm.shape, a[1].height_mm.shape) or \
        not np.array_equal(a[0].height_mm, a[1].height_mm)
    with pytest.raises(RuntimeError, match="after close"):
        slow(None)


def test_snapshot_keeps_a_product_the_world_diverts_and_retires() -> None:
    world = World(Belt(0.0, SPEED_MM_S))
    rng = np.random.default_rng(5)
    bread = world.place(bread_slice(rng), 300.0, 0.0, 10.0)
    cuc = world.place(cucumber_slice(rng), 310.0, 5.0, 0.0)
    far = world.place(cucumber_slice(rng), 900.0, 0.0, 0.0)
    window = (200.0, 420.0, -80.0, 80.0, 0.5)
    before = world.render(*window).height_mm.copy()
    snap = world.snapshot(150.0, 450.0)
    assert [p.id for p in snap.items] == [bread.id, cuc.id]  # same ids, same stacking order
    world.remove(cuc.id)        # the gate diverts it
    world.retire(bread.id)      # the reaper retires it: its rasters stay while the snapshot reads them
    assert not bread.item.released
    assert np.array_equal(snap.render(*window).height_mm, before)
    assert snap.footprint(bread.id, 200.0, 420.0, -80.0, 80.0, 0.5).any()
    assert snap.close() > 0 and bread.item.released  # retired meanwhile: released now
    assert not cuc.item.released  # removed, not retired: not the snapshot's to release
    assert world.get(far.id) is far and snap.close() == 0
    # Taken when the gate already had part of the product: what it took is kept as it lay.
    late = world.snapshot(150.0, 450.0, keep=[cuc])
    assert [p.id for p in late.items] == [cuc.id] and late.kept_gone == 1
    late.close()
    # A product held from the start keeps the rasters of what the gate retires before its snapshot.
    sub = world.place(bread_slice(rng), 600.0, 0.0, 0.0)
    hold = world.holding([sub])
    part = world.place(cucumber_slice(rng), 605.0, 0.0, 0.0)
    hold.hold([part])
    world.retire(sub.id)
    world.retire(part.id)
    assert not sub.item.released and not part.item.released
    scoring = world.snapshot(500.0, 700.0, keep=[sub, part])
    assert [p.id for p in scoring.items] == [sub.id, part.id] and scoring.kept_gone == 2
    assert hold.close() == 0 and not sub.item.released  # the scoring snapshot reads them now
    assert scoring.close() > 0 and sub.item.released and part.item.released


async def _stream_with_robot(cam: SimRanger, world: World, duration_s: float, x_place_mm: float) -> int:
    """Stream while a robot keeps placing a part at belt x x_place_mm; returns the batches received."""
    got = 0

    async def reader():
        nonlocal got
        async for _ in cam.batches():
            got += 1

    async def robot():
        rng = np.random.default_rng(8)
        part = cucumber_slice(rng)
        placed = None
        while True:
            if placed is not None:
                world.remove(placed.id)
            placed = world.place(part, x_place_mm, 0.0, 0.0)
            await asyncio.sleep(0.02)

    await cam.start()
    tasks = [asyncio.create_task(reader()), asyncio.create_task(robot())]
    await asyncio.sleep(duration_s)
    tasks[1].cancel()
    await cam.stop()
    await asyncio.wait_for(tasks[0], timeout=5.0)
    with contextlib.suppress(asyncio.CancelledError):
        await tasks[1]
    return got


@pytest.mark.asyncio
async def test_camera_renders_off_the_loop() -> None:
    t0 = time.time()
    world = World(Belt(t0 - 2.0, SPEED_MM_S))  # belt x under the laser is about 200 mm now
    rng = np.random.default_rng(9)
    for k in range(4):
        world.place(bread_slice(rng), 150.0 + 110.0 * k, 0.0, 5.0 * k)
    for p in world.items:
        p.bbox_b_mm()  # as the trial's supply leaves them: their hulls already known
    SimRanger(world).profiles_between(t0, t0 + 0.05)  # the kernels compiled (or loaded from Numba's cache)
    cam = SimRanger(world, rate_hz=500.0, batch_size=25, model=SensorModel())
    with loop_cpu_probe() as cpu:
        got = await _stream_with_robot(cam, world, 1.0, x_place_mm=-800.0)  # far downstream of the laser
    assert got >= 15 and cam.optics.renders >= 10  # the robot's changes render again, in the thread
    assert max(cpu) < LOOP_CPU_BOUND_S, f"longest loop callback {1e3 * max(cpu):.0f} ms CPU"
