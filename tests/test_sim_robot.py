# The simulated SCARA controller: kinematics, move times, and the controller on its pty driven by raw frames.
from __future__ import annotations

import asyncio
import itertools
import math
import os
import time
import tty

import numpy as np
import pytest
import pytest_asyncio

from firmware_io.robot import protocol as P
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.items import cucumber_slice, sausage_slice
from firmware_io.sim.plant.robot import RobotMount, SimRobot, SupplyStation
from firmware_io.sim.plant.robot_arm import (
    ArmGeometry,
    JointMove,
    Joints,
    Pose,
    ReachError,
    forward,
    inverse,
    move_time_s,
    trapezoid_fraction,
    trapezoid_time_s,
)
from firmware_io.sim.plant.world import World

GEOM = ArmGeometry()
SPEED = 20.0  # tests run the arm 20x faster than real


# ---- kinematics --------------------------------------------------------------------------------

def test_ik_fk_round_trip_within_limits():
    rng = np.random.default_rng(1)
    reached = 0
    for _ in range(500):
        r = rng.uniform(0.0, 820.0)
        a = rng.uniform(-math.pi, math.pi)
        pose = Pose(r * math.cos(a), r * math.sin(a), rng.uniform(0, 200), rng.uniform(-180, 180))
        try:
            j = inverse(GEOM, pose)
        except ReachError:
            continue
        reached += 1
        assert abs(j.q1_deg) <= GEOM.q1_limit_deg and abs(j.q2_deg) <= GEOM.q2_limit_deg
        assert abs(j.q4_deg) <= GEOM.q4_limit_deg
        back = forward(GEOM, j)
        assert math.hypot(back.x_mm - pose.x_mm, back.y_mm - pose.y_mm) < 1e-6
        assert abs((back.theta_deg - pose.theta_deg + 180) % 360 - 180) < 1e-6 and back.z_mm == pose.z_mm
    assert 250 < reached < 500  # most of the disc is reachable, not all of it


@pytest.mark.parametrize("pose, why", [
    (Pose(810.0, 0.0, 50.0, 0.0), "beyond the reach"),
    (Pose(0.0, 20.0, 50.0, 0.0), "inner dead zone"),
    (Pose(100.0, 0.0, 50.0, 0.0), "elbow"),
    (Pose(-700.0, 0.0, 50.0, 0.0), "shoulder"),
    (Pose(400.0, 0.0, 250.0, 0.0), "stroke"),
])
def test_reach_errors_say_which_limit(pose, why):
    with pytest.raises(ReachError, match=why):
        inverse(GEOM, pose)


def test_ik_picks_the_elbow_solution_nearest_the_current_joints():
    pose = Pose(500.0, 200.0, 50.0, 0.0)
    left = inverse(GEOM, pose, Joints(0.0, 60.0, 50.0, 0.0))
    right = inverse(GEOM, pose, Joints(0.0, -60.0, 50.0, 0.0))
    assert left.q2_deg > 0 > right.q2_deg
    for j in (left, right):
        assert math.hypot(forward(GEOM, j).x_mm - 500.0, forward(GEOM, j).y_mm - 200.0) < 1e-6


def test_trapezoid_profile_shape():
    v, a = 180.0, 720.0
    d_knee = v * v / a  # triangle below, trapezoid above
    assert trapezoid_time_s(d_knee, v, a) == pytest.approx(2 * v / a)
    assert trapezoid_time_s(d_knee * 1.0001, v, a) == pytest.approx(2 * v / a, rel=1e-3)
    assert trapezoid_time_s(90.0, v, a) == pytest.approx(90.0 / v + v / a)
    for d in (10.0, 90.0):
        t_end = trapezoid_time_s(d, v, a) * 1.5  # stretched, as for a joint that waits for the slowest
        fs = [trapezoid_fraction(t, t_end, d, v, a) for t in np.linspace(0, t_end, 101)]
        assert fs[0] == 0.0 and fs[-1] == 1.0 and all(b >= a_ - 1e-12 for a_, b in itertools.pairwise(fs))
        assert fs[50] == pytest.approx(0.5, abs=1e-9)  # symmetric profile


def test_move_times_are_adept_one_like():
    start = inverse(GEOM, Pose(500.0, -150.0, 100.0, 0.0))
    end = inverse(GEOM, Pose(500.0, 150.0, 100.0, 0.0), start)
    t300 = move_time_s(GEOM, start, end)
    assert 0.4 <= t300 <= 1.0, t300  # a 300 mm move
    far = inverse(GEOM, Pose(-400.0, 500.0, 100.0, 90.0), start)
    assert move_time_s(GEOM, start, far) > t300
    move = JointMove.plan(GEOM, start, end, 10.0, speed_factor=4.0)
    assert move.duration_s == pytest.approx(t300 / 4.0)
    assert move.at(10.0) == start and move.at(move.t_end_s) == end
    mid = forward(GEOM, move.at(10.0 + move.duration_s / 2))
    assert abs(mid.y_mm) < 60.0  # joint-interpolated: roughly half way, not on the straight line exactly


def test_mount_maps_robot_to_belt_frame():
    mount = RobotMount(gx_mm=-700.0, gy_mm=450.0, yaw_deg=180.0)
    assert mount.to_belt(0.0, 450.0, 0.0, 0.0) == pytest.approx((-700.0, 0.0, -180.0))
    assert mount.to_belt(100.0, 450.0, 30.0, 50.0) == pytest.approx((-750.0, 0.0, -150.0))
    assert mount.belt_forward_robot_deg() == pytest.approx(0.0)


# ---- the controller on its pty ------------------------------------------------------------

class RawPort:
    """A bare host: writes frames or bytes to the pty slave and collects the decoded replies."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.dec = P.LineDecoder()
        self.frames: asyncio.Queue[P.Frame] = asyncio.Queue()
        asyncio.get_running_loop().add_reader(self.fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 4096)
        except (BlockingIOError, OSError):
            return
        for item in self.dec.feed(data):
            if isinstance(item, P.Frame):
                self.frames.put_nowait(item)

    def send(self, seq: int, verb: str, *args: object) -> bytes:
        line = P.encode(P.Frame(seq, verb, tuple(str(a) for a in args)))
        os.write(self.fd, line)
        return line

    async def next(self, timeout_s: float = 2.0) -> P.Frame:
        return await asyncio.wait_for(self.frames.get(), timeout_s)

    async def until(self, seq: int, verbs: tuple[str, ...], timeout_s: float = 3.0) -> P.Frame:
        while True:
            f = await self.next(timeout_s)
            if f.seq == seq and f.verb in verbs:
                return f

    async def quiet(self, seconds: float) -> list[P.Frame]:
        await asyncio.sleep(seconds)
        out = []
        while not self.frames.empty():
            out.append(self.frames.get_nowait())
        return out

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.fd)
        os.close(self.fd)


def _world() -> World:
    return World(Belt(time.time(), 100.0))


@pytest_asyncio.fixture
async def sim(tmp_path):
    robot = SimRobot(_world(), cucumber_slice, speed_factor=SPEED, link_dir=tmp_path, seed=3)
    await robot.start()
    yield robot
    await robot.close()


@pytest_asyncio.fixture
async def port(sim):
    p = RawPort(sim.port_path)
    yield p
    p.close()


async def _home(port: RawPort, seq: int = 0) -> None:
    port.send(seq, "HOME")
    assert (await port.until(seq, ("DONE", "ERR"))).verb == "DONE"


@pytest.mark.asyncio
async def test_pty_is_real_and_symlinked(sim, tmp_path):
    assert sim.device_path.startswith("/dev/pts/") and os.path.realpath(sim.port_path) == sim.device_path
    fd = os.open(sim.port_path, os.O_RDWR | os.O_NOCTTY)
    try:
        assert os.isatty(fd)
    finally:
        os.close(fd)


@pytest.mark.asyncio
async def test_ping_reports_status(sim, port):
    port.send(9, "PING")
    f = await port.until(9, ("PONG",))
    fields = P.parse_fields(f.args)
    assert fields["homed"] == "0" and fields["free"] == "4" and fields["slots"] == "4"
    assert fields["boot"] == sim.boot_id and fields["last"] == "-1" and fields["vac"] == "0"
    assert float(fields["x"]) == pytest.approx(425.0) and float(fields["y"]) == pytest.approx(375.0)


@pytest.mark.asyncio
async def test_motion_before_home_is_refused(sim, port):
    port.send(1, "MOVE", "400", "0", "50", "0")
    assert (await port.until(1, ("ACK",))).args[0] == "3"
    err = await port.until(1, ("ERR", "DONE"))
    assert err.verb == "ERR" and err.args[0] == "NOT_HOMED"


@pytest.mark.asyncio
async def test_duplicate_is_never_executed_twice(sim, port):
    await _home(port, 0)
    port.send(1, "MOVE", "400.000", "-200.000", "50.000", "0.000")
    await port.until(1, ("ACK",))
    port.send(1, "MOVE", "400.000", "-200.000", "50.000", "0.000")  # resend while it runs: re-ACK only
    assert (await port.until(1, ("ACK", "DONE"))).verb == "ACK"
    done = await port.until(1, ("DONE",))
    port.send(1, "MOVE", "400.000", "-200.000", "50.000", "0.000")  # resend after: the same DONE again
    again = await port.until(1, ("DONE", "ACK"))
    assert again == done
    await port.quiet(0.2)
    assert [e for e in sim.executed if e[0] == 1] == [(1, "MOVE", ("400.000", "-200.000", "50.000", "0.000"))]
    assert sim.duplicates == 2
    # the same seq with another body is a new frame (a host that wrapped around), executed
    port.send(1, "MOVE", "450.000", "-200.000", "50.000", "0.000")
    assert (await port.until(1, ("DONE",))).args[0] == "x=450.000"


@pytest.mark.asyncio
async def test_seq_far_behind_newest_is_not_a_duplicate(sim, port):
    await _home(port, 0)
    port.send(1, "RELEASE")
    await port.until(1, ("DONE",))
    for seq in range(2, 2 + P.DUPLICATE_MEMORY):  # the controller moves on past its memory
        port.send(seq, "BELT", "0.000", "40.000000")
        await port.until(seq, ("DONE",))
    port.send(1, "RELEASE")
    await port.until(1, ("DONE",))
    assert sum(1 for e in sim.executed if e[0] == 1) == 2


@pytest.mark.asyncio
async def test_naks_and_garbage(sim, port):
    line = bytearray(P.encode(P.Frame(5, "MOVE", ("1.000", "2.000", "3.000", "4.000"))))
    line[9] ^= 0x02
    os.write(port.fd, bytes(line))
    assert (await port.next()) == P.Frame(5, "NAK", ("BAD_CRC",))
    port.send(6, "JUMP")
    assert (await port.next()) == P.Frame(6, "NAK", ("UNKNOWN_VERB",))
    port.send(7, "MOVE", "1", "2", "x", "4")
    assert (await port.next()) == P.Frame(7, "NAK", ("BAD_ARGS",))
    port.send(8, "HOME", "now")
    assert (await port.next()) == P.Frame(8, "NAK", ("BAD_ARGS",))
    os.write(port.fd, b"\x00\x01 line noise \xfe\n" + b"Z" * 400 + b"\n")
    port.send(9, "PING")
    assert (await port.next()).verb == "PONG"  # garbage and the long line got no answer at all
    assert sim._decoder.garbage_lines == 1 and sim._decoder.long_lines == 1 and sim._decoder.crc_errors == 1
    assert sim.executed == []


@pytest.mark.asyncio
async def test_queue_full_and_credits(tmp_path):
    robot = SimRobot(_world(), cucumber_slice, speed_factor=2.0, queue_slots=2, link_dir=tmp_path)
    await robot.start()
    port = RawPort(robot.port_path)
    try:
        # one write, so the controller sees all three before its executor can finish the first
        frames = [P.Frame(0, "HOME"), P.Frame(1, "MOVE", ("400", "-300", "50", "0")),
                  P.Frame(2, "MOVE", ("400", "300", "50", "0"))]
        os.write(port.fd, b"".join(P.encode(f) for f in frames))
        replies = [await port.next() for _ in range(3)]
        assert replies[0].verb == "ACK" and replies[0].args[0] == "1"
        assert replies[1].verb == "ACK" and replies[1].args[0] == "0"
        assert int(replies[1].args[1]) > int(replies[0].args[1]) >= 0  # time ahead grows with the queue
        assert replies[2] == P.Frame(2, "NAK", ("QUEUE_FULL",))
        await port.until(0, ("DONE",))
        port.send(2, "MOVE", "400", "300", "50", "0")  # a slot is free again
        assert (await port.until(2, ("ACK", "NAK"))).verb == "ACK"
        await port.until(2, ("DONE",), timeout_s=5.0)
    finally:
        port.close()
        await robot.close()


@pytest.mark.asyncio
async def test_move_out_of_reach_and_timing(sim, port):
    await _home(port, 0)
    port.send(1, "MOVE", "900", "0", "50", "0")
    err = await port.until(1, ("ERR", "DONE"))
    assert err.verb == "ERR" and err.args[0] == "OUT_OF_REACH" and "beyond the reach" in " ".join(err.args)
    port.send(2, "MOVE", "500", "-150", "100", "0")
    await port.until(2, ("DONE",))
    t0 = time.time()
    port.send(3, "MOVE", "500", "150", "100", "0")
    done = await port.until(3, ("DONE",))
    elapsed_s = time.time() - t0
    # the 300 mm move takes its real time (0.4..1 s, here scaled); the loose upper bound allows for CPU load
    assert 0.4 / SPEED <= elapsed_s <= 1.0 / SPEED + 0.3, elapsed_s
    assert P.parse_fields(done.args)["y"] == "150.000"


async def _pick(port: RawPort, seq: int, *args: str) -> P.Frame:
    port.send(seq, "PICK", *args)
    return await port.until(seq, ("DONE", "ERR"))


@pytest.mark.asyncio
async def test_pick_failure_keeps_the_component_at_the_dispenser(sim, port):
    await _home(port, 0)
    sim.pick_fail_rate = 1.0
    err = await _pick(port, 1)
    assert err.verb == "ERR" and err.args[0] == "NO_VACUUM" and sim.held is None
    presented = sim._presented[0]
    sim.pick_fail_rate = 0.0
    done = await _pick(port, 2)
    assert done.verb == "DONE" and P.parse_fields(done.args)["vac"] == "1"
    assert sim.held.item is presented and sim.vacuum
    assert (await _pick(port, 3)).args[0] == "HOLDING"
    # another kind of component from a refilled dispenser
    port.send(4, "RELEASE")
    await port.until(4, ("DONE",))
    sim.load_dispenser(sausage_slice)
    await _pick(port, 5)
    assert sim.held.item.kind == "sausage_slice"


async def _place_noise_free(tmp_path, **kw):
    world = _world()
    robot = SimRobot(world, cucumber_slice, speed_factor=SPEED, link_dir=tmp_path, repeatability_mm=0.0,
                     repeatability_deg=0.0, supply=SupplyStation(sigma_xy_mm=0.0, sigma_theta_deg=0.0), **kw)
    await robot.start()
    port = RawPort(robot.port_path)
    return world, robot, port


@pytest.mark.asyncio
async def test_place_track_lands_where_the_belt_point_is(tmp_path):
    world, robot, port = await _place_noise_free(tmp_path)
    try:
        await _home(port, 0)
        assert (await _pick(port, 1)).verb == "DONE"
        count = robot.encoder_count(time.time())
        await asyncio.sleep(0.3)  # the point has travelled ~30 mm since `count`
        port.send(2, "PLACE_TRACK", "-150.000", "430.000", "25.000", count)
        done = await port.until(2, ("DONE", "ERR"))
        assert done.verb == "DONE", done
        fields = P.parse_fields(done.args)
        travelled_mm = (int(fields["count"]) - count) / 40.0
        assert travelled_mm > 25.0  # it really tracked a moving point
        assert float(fields["x"]) > -150.0 + 25.0
        (placed,) = world.items
        want_x, want_y, want_th = robot.mount.to_belt(-150.0, 430.0, 25.0, robot.belt_mm_at_count(count))
        assert placed.x_b_mm == pytest.approx(want_x, abs=0.05)
        assert placed.y_b_mm == pytest.approx(want_y, abs=0.05)
        assert (placed.theta_deg - want_th + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-6)
        assert robot.held is None and not robot.vacuum
        # nothing in hand now
        port.send(3, "PLACE_TRACK", "-150.000", "430.000", "25.000", count)
        assert (await port.until(3, ("ERR", "DONE"))).args[0] == "NOT_HOLDING"
    finally:
        port.close()
        await robot.close()


@pytest.mark.asyncio
async def test_wrong_tracking_setup_misplaces_and_noise_is_small(tmp_path):
    world, robot, port = await _place_noise_free(tmp_path)
    try:
        await _home(port, 0)
        port.send(1, "BELT", "3.000", "40.000000")  # 3 deg off the true belt direction
        await port.until(1, ("DONE",))
        await _pick(port, 2)
        count = robot.encoder_count(time.time())
        await asyncio.sleep(0.5)
        port.send(3, "PLACE_TRACK", "-150.000", "430.000", "0.000", count)
        done = await port.until(3, ("DONE",))
        travelled_mm = (int(P.parse_fields(done.args)["count"]) - count) / 40.0
        want_x, want_y, _ = robot.mount.to_belt(-150.0, 430.0, 0.0, robot.belt_mm_at_count(count))
        (placed,) = world.items
        assert placed.y_b_mm - want_y == pytest.approx(-travelled_mm * math.sin(math.radians(3.0)), abs=0.1)
    finally:
        port.close()
        await robot.close()
    # with the default noise the placement error is small but real
    robot = SimRobot(_world(), cucumber_slice, speed_factor=SPEED, link_dir=tmp_path, seed=5)
    await robot.start()
    port = RawPort(robot.port_path)
    try:
        await _home(port, 0)
        errors = []
        for k in range(4):
            await _pick(port, 1 + 2 * k)
            count = robot.encoder_count(time.time())
            port.send(2 + 2 * k, "PLACE_TRACK", "-100.000", "450.000", "0.000", count)
            await port.until(2 + 2 * k, ("DONE",))
            want_x, want_y, _ = robot.mount.to_belt(-100.0, 450.0, 0.0, robot.belt_mm_at_count(count))
            placed = robot.world.items[-1]
            errors.append(math.hypot(placed.x_b_mm - want_x, placed.y_b_mm - want_y))
        assert 0.01 < max(errors) < 8.0, errors  # dispenser variation (1.5 mm sigma) through the grasp
    finally:
        port.close()
        await robot.close()


@pytest.mark.asyncio
async def test_place_out_of_reach_and_drop_in_transit(tmp_path):
    world, robot, port = await _place_noise_free(tmp_path)
    try:
        await _home(port, 0)
        await _pick(port, 1)
        count = robot.encoder_count(time.time())
        robot.speed_factor = 1.0  # a real-speed arm needs ~1 s to get there: the point has left the reach
        port.send(2, "PLACE_TRACK", "620.000", "450.000", "0.000", count)
        err = await port.until(2, ("ERR", "DONE"))
        assert err.verb == "ERR" and err.args[0] == "OUT_OF_REACH" and robot.held is not None
        assert "tracked point" in " ".join(err.args) and robot.world.items == []
        robot.speed_factor = SPEED
        robot.drop_rate = 1.0
        port.send(3, "PLACE_TRACK", "-100.000", "450.000", "0.000", robot.encoder_count(time.time()))
        err = await port.until(3, ("ERR", "DONE"))
        assert err.args[0] == "DROPPED" and robot.held is None and robot.dropped_in_transit == 1
        # The part fell from under the tool, on the way: onto the belt (then it is in the world) or beside it.
        ((_, landed),) = robot.fallen
        assert world.items == ([] if landed is None else [landed])
    finally:
        port.close()
        await robot.close()


@pytest.mark.asyncio
async def test_release_over_the_belt_and_off_it(sim, port):
    await _home(port, 0)
    await _pick(port, 1)
    port.send(2, "RELEASE")  # above the dispenser: into the bin
    await port.until(2, ("DONE",))
    assert sim.world.items == [] and sim.held is None
    await _pick(port, 3)
    port.send(4, "MOVE", "0.000", "450.000", "30.000", "0.000")
    await port.until(4, ("DONE",))
    port.send(5, "RELEASE")
    await port.until(5, ("DONE",))
    (placed,) = sim.world.items
    assert abs(placed.y_b_mm) < 10.0


@pytest.mark.asyncio
async def test_vanish_reappear_and_power_cycle(sim, port):
    await _home(port, 0)
    old_device = sim.device_path
    port.send(1, "MOVE", "400", "-300", "50", "0")
    await port.until(1, ("ACK",))
    sim.vanish()
    assert not os.path.lexists(sim.port_path)
    await asyncio.sleep(0.2)  # the motion carries on without a port
    with pytest.raises(OSError):
        os.write(port.fd, b"x")
    sim.reappear()
    assert sim.device_path != old_device and os.path.realpath(sim.port_path) == sim.device_path
    port2 = RawPort(sim.port_path)
    try:
        port2.send(1, "MOVE", "400", "-300", "50", "0")  # the host's resend after reconnecting
        done = await port2.until(1, ("DONE", "ACK"))
        if done.verb == "ACK":
            done = await port2.until(1, ("DONE",))
        assert [e[0] for e in sim.executed] == [0, 1]
        boot = sim.boot_id
        sim.power_cycle()
        port2.send(2, "PING")
        fields = P.parse_fields((await port2.until(2, ("PONG",))).args)
        assert fields["boot"] != boot and fields["homed"] == "0" and fields["last"] == "-1"
    finally:
        port2.close()


@pytest.mark.asyncio
async def test_ack_time_ahead_estimates_the_queue(tmp_path):
    robot = SimRobot(_world(), cucumber_slice, speed_factor=4.0, link_dir=tmp_path)
    await robot.start()
    port = RawPort(robot.port_path)
    try:
        await _home(port, 0)
        frames = [P.Frame(1, "PICK"), P.Frame(2, "MOVE", ("400", "-300", "80", "0")),
                  P.Frame(3, "MOVE", ("400", "300", "80", "90"))]
        t0 = time.time()
        os.write(port.fd, b"".join(P.encode(f) for f in frames))
        acks = {}
        while len(acks) < 3:
            f = await port.next()
            if f.verb == "ACK":
                acks[f.seq] = int(f.args[1]) / 1000.0
        await port.until(3, ("DONE",), timeout_s=5.0)
        actual_s = time.time() - t0
        assert acks[1] < acks[2] < acks[3]
        assert acks[3] == pytest.approx(actual_s, rel=0.3), (acks, actual_s)
    finally:
        port.close()
        await robot.close()


@pytest.mark.asyncio
async def test_pick_from_a_numbered_dispenser(tmp_path):
    # Two dispensers, each with its own kind and place; PICK n goes to station n, the bare PICK to the first.
    stations = [(SupplyStation(-360.0, 150.0, 0.0, 0.0, 0.0), sausage_slice)]
    robot = SimRobot(_world(), cucumber_slice, speed_factor=SPEED, link_dir=tmp_path, seed=3,
                     supply=SupplyStation(-250.0, 150.0, 0.0, 0.0, 0.0), more_stations=stations)
    await robot.start()
    port = RawPort(robot.port_path)
    try:
        await _home(port, 0)
        done = await _pick(port, 1, "1")
        fields = P.parse_fields(done.args)
        assert done.verb == "DONE" and robot.held.item.kind == "sausage_slice"
        assert (float(fields["x"]), float(fields["y"])) == pytest.approx((-360.0, 150.0), abs=0.5)
        port.send(2, "RELEASE")
        await port.until(2, ("DONE",))
        done = await _pick(port, 3)
        assert done.verb == "DONE" and robot.held.item.kind == "cucumber_slice"
        assert float(P.parse_fields(done.args)["x"]) == pytest.approx(-250.0, abs=0.5)
        assert robot.picked_from == [1, 0]
        port.send(4, "PICK", "2")  # no third dispenser: refused before anything moves
        assert (await port.until(4, ("NAK", "ACK"))) == P.Frame(4, "NAK", ("BAD_ARGS",))
    finally:
        port.close()
        await robot.close()


@pytest.mark.asyncio
async def test_link_sends_the_dispenser_index(tmp_path):
    from firmware_io.robot.base import Pick
    from firmware_io.robot.link import PickFrom, RobotLink

    stations = [(SupplyStation(-360.0, 150.0, 0.0, 0.0, 0.0), sausage_slice)]
    robot = SimRobot(_world(), cucumber_slice, speed_factor=SPEED, link_dir=tmp_path, seed=3,
                     supply=SupplyStation(-250.0, 150.0, 0.0, 0.0, 0.0), more_stations=stations)
    await robot.start()
    link = await RobotLink.connect(robot.port_path)
    try:
        await link.home()
        await link.submit(PickFrom(1)).result()
        assert robot.held.item.kind == "sausage_slice"
        await link.release()
        await link.submit(Pick()).result()
        assert robot.held.item.kind == "cucumber_slice"
        picks = [args for _, verb, args in robot.executed if verb == "PICK"]
        assert picks == [("1",), ()]
    finally:
        await link.close()
        await robot.close()


@pytest.mark.asyncio
@pytest.mark.parametrize("verb, args", [
    ("MOVE", ("1e308", "1e308", "50", "0")),
    ("PLACE_TRACK", ("400", "0", "0", "1e308")),
    ("PLACE_TRACK", ("400", "0", "1e308", "5")),
    ("PLACE_TRACK", ("400", "0", "0", "12.5")),
    ("MOVE", ("400", "0", "50", "1e308")),
    ("MOVE", ("1e30", "0", "50", "0")),
    ("MOVE", ("400", "nan", "50", "0")),
    ("MOVE", ("400", "0", "-inf", "0")),
    ("MOVE", ("400", "0", "50", "1e999")),
    ("BELT", ("1e308", "40")),
    ("BELT", ("0", "inf")),
])
async def test_absurd_numbers_are_refused_and_the_rest_of_the_read_is_served(sim, port, verb, args):
    await _home(port, 0)
    # the hostile frame and a PING in one write: the controller must answer both
    os.write(port.fd, P.encode(P.Frame(1, verb, args)) + P.encode(P.Frame(2, "PING")))
    assert await port.next() == P.Frame(1, "NAK", (P.NAK_BAD_ARGS,))
    assert (await port.next()).verb == "PONG"
    assert [e[1] for e in sim.executed] == ["HOME"] and sim.handler_errors == 0
    assert sim.naks == [(1, P.NAK_BAD_ARGS)]
    port.send(3, "MOVE", "400", "0", "50", "0")  # and it goes on
    assert (await port.until(3, ("DONE", "ERR"))).verb == "DONE"


@pytest.mark.asyncio
async def test_a_frame_whose_handling_raises_is_refused_and_the_read_goes_on(sim, port, monkeypatch):
    await _home(port, 0)

    def broken(frame, start):
        raise RuntimeError("estimator bug")

    monkeypatch.setattr(sim, "_estimate", broken)
    os.write(port.fd, P.encode(P.Frame(1, "MOVE", ("400", "0", "50", "0"))) + P.encode(P.Frame(2, "PING")))
    assert await port.next() == P.Frame(1, "NAK", (P.NAK_BAD_ARGS,))
    assert (await port.next()).verb == "PONG"
    assert sim.handler_errors == 1 and [e[1] for e in sim.executed] == ["HOME"]
    monkeypatch.undo()
    port.send(3, "MOVE", "400", "0", "50", "0")
    assert (await port.until(3, ("DONE", "ERR"))).verb == "DONE" and sim.handler_errors == 1


@pytest.mark.asyncio
async def test_link_refuses_absurd_commands_at_submit_and_reads_the_sim_replies(tmp_path):
    from firmware_io.robot.base import Move, PlaceTrack
    from firmware_io.robot.errors import RobotFrameError
    from firmware_io.robot.link import RobotLink

    robot = SimRobot(_world(), cucumber_slice, speed_factor=SPEED, link_dir=tmp_path, seed=3)
    await robot.start()
    link = await RobotLink.connect(robot.port_path)
    try:
        await asyncio.wait_for(link.home(), 3.0)
        for command in (Move(1e308, 1e308, 50.0, 0.0), Move(400.0, 0.0, 50.0, math.inf),
                        PlaceTrack(400.0, 0.0, 0.0, 1e308), PlaceTrack(400.0, 0.0, 0.0, math.nan)):
            with pytest.raises(RobotFrameError):
                link.submit(command)
        assert (await asyncio.wait_for(link.move(400.0, 0.0, 50.0, 0.0), 3.0)).pose.x_mm == 400.0
        stats = link.stats()
        assert robot.naks == [] and stats.malformed_replies == 0 and stats.stray_replies == 0
    finally:
        await link.close()
        await robot.close()
