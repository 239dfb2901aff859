# The reject bin: configured or computed, and where a part goes that a failed place left on the gripper.
from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import pytest
from structlog.testing import capture_logs
from test_motion_queue import FAR_S, FRAMES, REJECT, FakeHandle, FakeRobot, _job, _kinds
from test_pick_ahead_pipeline import _assembler, _scan

from appliance.frames import place_pose
from appliance.motion import MotionQueue
from appliance.motion.jobs import REJECT_REACH_MARGIN_MM, reject_point_mm, reject_point_problem
from firmware_io.errors import DeviceOperationError
from firmware_io.robot.base import Move, PlaceTrack, RobotCommand, RobotPose

BIN = (REJECT.x_mm, REJECT.y_mm, REJECT.z_mm)
MAY_BE_HELD = "the part may still be on the gripper"


def _aimed_at(q: MotionQueue, job) -> float:
    return place_pose(FRAMES, q.grasp, (job.x_belt_mm, job.y_s_mm), 0.0, job.theta_deg, job.count).x_mm


# ---- the motion queue: a place that fails without releasing ----------------------------------------------

@pytest.mark.asyncio
@pytest.mark.parametrize("code", ["OUT_OF_REACH", "INTERNAL"])
async def test_a_place_that_keeps_its_part_sends_it_to_the_bin_before_the_next_pick(code):
    robot = FakeRobot()
    robot.place_outcomes.append(code)
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    jobs = [_job(1), _job(2)]
    with capture_logs() as logs:
        for j in jobs:
            await q.put(j, reject_pose=REJECT)
        await asyncio.wait_for(q.drain(), 5.0)
    # The second job's first Pick was queued behind the failed place: the controller refused it (HOLDING),
    # the part went to the bin, and the second job was picked again before its place was sent.
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "Move", "Release", "Pick", "PlaceTrack"]
    assert robot.released_at == [BIN] and not robot.holding
    assert [p.x_mm for p in robot.placed] == pytest.approx([_aimed_at(q, jobs[1])])
    assert (q.stats.failed, q.stats.discarded, q.stats.done, q.stats.pick_retries) == (1, 1, 1, 0)
    discards = [e for e in logs if e["event"] == "motion.part_discarded"]
    assert len(discards) == 1 and code in discards[0]["reason"] and discards[0]["item_id"] == 1
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_the_queue_reject_pose_serves_jobs_put_without_one_and_the_last_job_is_discarded_too():
    robot = FakeRobot()
    robot.place_outcomes.append("OUT_OF_REACH")
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, reject_pose=REJECT)
    q.start()
    await q.put(_job(1))
    await asyncio.wait_for(q.drain(), 5.0)
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Move", "Release"]
    assert robot.released_at == [BIN] and q.stats.discarded == 1
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
@pytest.mark.parametrize("code", ["DROPPED", "NOT_HOLDING"])
async def test_a_place_that_leaves_nothing_held_sends_nothing_to_the_bin(code):
    robot = FakeRobot()
    if code == "DROPPED":
        robot.place_outcomes.append(code)
    else:
        robot.pick_outcomes.append("BROKEN")  # a pick error other than NO_VACUUM: nothing held, no retry
    # max_repicks=0: a drop is not picked again here (the drop recovery has its own tests)
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, max_repicks=0)
    q.start()
    for k in (1, 2):
        await q.put(_job(k), reject_pose=REJECT)
    await asyncio.wait_for(q.drain(), 5.0)
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "PlaceTrack"]
    assert q.stats.discarded == 0 and q.stats.done == 1
    assert (q.stats.dropped, q.stats.failed) == ((1, 0) if code == "DROPPED" else (0, 1))
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_picked_ahead_part_whose_place_is_out_of_reach_goes_to_its_tickets_bin():
    robot = FakeRobot()
    robot.place_outcomes.append("OUT_OF_REACH")
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    ticket = await q.put_pick(1, deadline_s=FAR_S, reject_pose=REJECT)
    await asyncio.sleep(0.02)
    assert ticket.place(_job(1))
    await q.put(_job(2), reject_pose=REJECT)
    await asyncio.wait_for(q.drain(), 5.0)
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "Move", "Release", "Pick", "PlaceTrack"]
    assert robot.released_at == [BIN] and len(robot.placed) == 1
    assert (q.stats.picks_ahead, q.stats.failed, q.stats.discarded, q.stats.done) == (1, 1, 1, 1)
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
@pytest.mark.parametrize("then", ["cancel", "place"])
async def test_a_pick_ahead_queued_behind_the_failed_place_is_void(then):
    robot = FakeRobot()
    robot.gate.clear()  # the arm works once everything below is queued
    robot.place_outcomes.append("OUT_OF_REACH")
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    await q.put(_job(1), reject_pose=REJECT)
    ticket = await q.put_pick(2, deadline_s=FAR_S, reject_pose=REJECT)
    while len(robot.sent) < 3:  # Pick, PlaceTrack of job 1, then the Pick ahead
        await asyncio.sleep(0.005)
    robot.gate.set()
    while not robot.released_at:  # the place failed and its part went to the bin
        await asyncio.sleep(0.005)
    if then == "cancel":
        ticket.cancel("plan refused")
    else:
        ticket.place(_job(2))
    await asyncio.wait_for(q.drain(), 5.0)
    # The Pick ahead met the held part (HOLDING): the discard took that part, so the ticket has nothing to
    # discard; given its job, it is picked again.
    tail = [] if then == "cancel" else ["Pick", "PlaceTrack"]
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "Move", "Release", *tail]
    assert robot.released_at == [BIN] and q.stats.discarded == 1
    assert q.stats.done == (0 if then == "cancel" else 1)
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_no_vacuum_retry_waits_for_its_turn_and_never_takes_a_part_picked_for_another():
    robot = FakeRobot()
    robot.pick_outcomes.extend(["NO_VACUUM", "ok"])
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    jobs = [_job(1), _job(2)]
    for j in jobs:
        await q.put(j, reject_pose=REJECT)
    await asyncio.wait_for(q.drain(), 5.0)
    # Pick 1 fails; job 2 goes on; the retry of job 1 comes after job 2's place, never between a pick and
    # its place.
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "PlaceTrack", "Pick", "PlaceTrack"]
    assert [p.x_mm for p in robot.placed] == pytest.approx([_aimed_at(q, jobs[1]), _aimed_at(q, jobs[0])])
    assert (q.stats.done, q.stats.pick_retries, q.stats.failed, q.stats.discarded) == (2, 1, 0, 0)
    await q.stop()
    await robot.close()


class LinkFailingRobot(FakeRobot):
    """A fake whose link fails during the first place ("it may or may not have run"); with `then_closed`
    the link is closed from then on, so nothing more can be sent."""

    def __init__(self, *, then_closed: bool) -> None:
        super().__init__()
        self.then_closed = then_closed
        self.closed = False
        self.link_failed = False

    def submit(self, command: RobotCommand):
        if self.closed:
            raise DeviceOperationError("robot link is closed")
        return super().submit(command)

    def _finish(self, h: FakeHandle) -> None:
        if isinstance(h.command, PlaceTrack) and not self.link_failed:
            self.link_failed = True
            self.closed = self.then_closed
            h.fail(DeviceOperationError("robot link down with PLACE_TRACK outstanding: "
                                        "it may or may not have run"))
            return
        super()._finish(h)


@pytest.mark.asyncio
async def test_a_place_lost_on_the_link_is_followed_by_a_trip_to_the_bin_to_be_sure():
    robot = LinkFailingRobot(then_closed=False)
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    with capture_logs() as logs:
        for k in (1, 2):
            await q.put(_job(k), reject_pose=REJECT)
        await asyncio.wait_for(q.drain(), 5.0)
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "Move", "Release", "Pick", "PlaceTrack"]
    assert robot.released_at == [BIN] and len(robot.placed) == 1
    # Whether the part was still there is unknown: the trip is logged, not counted as a discard.
    assert (q.stats.failed, q.stats.discarded, q.stats.done) == (1, 0, 1)
    place_error = next(e for e in logs if e["event"] == "motion.place_error")
    assert place_error["note"] == MAY_BE_HELD
    assert any(e["event"] == "motion.reject_bin_visited" for e in logs)
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_when_the_link_is_gone_the_log_says_the_part_may_still_be_on_the_gripper():
    robot = LinkFailingRobot(then_closed=True)
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    with capture_logs() as logs:
        await q.put(_job(1), reject_pose=REJECT)
        await asyncio.wait_for(q.drain(), 5.0)
    assert _kinds(robot) == ["Pick", "PlaceTrack"] and robot.released_at == []
    failed = next(e for e in logs if e["event"] == "motion.discard_failed")
    assert failed["note"] == MAY_BE_HELD and "closed" in failed["error"]
    assert q.stats.failed == 1 and q.stats.discarded == 0
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_job_without_a_reject_bin_logs_the_part_left_on_the_gripper():
    robot = FakeRobot()
    robot.place_outcomes.append("OUT_OF_REACH")
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    with capture_logs() as logs:
        await q.put(_job(1))
        await asyncio.wait_for(q.drain(), 5.0)
    assert _kinds(robot) == ["Pick", "PlaceTrack"] and robot.holding
    left = next(e for e in logs if e["event"] == "motion.part_left_on_gripper")
    assert MAY_BE_HELD in left["note"] and "OUT_OF_REACH" in left["reason"]
    await q.stop()
    await robot.close()


# ---- the pipeline: which reject bin ---------------------------------------------------------------------

def _with_bin(asm_cell, x_mm: float, y_mm: float):
    return dataclasses.replace(asm_cell, robot=dataclasses.replace(asm_cell.robot, reject_x_mm=x_mm,
                                                                   reject_y_mm=y_mm))


def _assembler_with_bin(monkeypatch, robot: FakeRobot, outcome: str, xy: tuple[float, float] | None):
    asm, _ = _assembler(monkeypatch, robot, outcome)
    if xy is None:
        return asm
    from appliance.daemon import pipeline
    return pipeline.Assembler(_with_bin(asm.cell, *xy), asm.product, asm.template, FRAMES, asm.tracker)


def _computed_xy(cell) -> tuple[float, float]:
    xy = reject_point_mm(FRAMES, centre_y_s_mm=-cell.camera.y_col0_mm, half_width_mm=cell.belt.half_width_mm,
                         reach_min_mm=cell.robot.reach_min_mm, reach_max_mm=cell.robot.reach_max_mm)
    assert xy is not None
    return xy


CONFIGURED = (300.0, -420.0)  # 516 mm from the shoulder, well inside the sim arm's reach


@pytest.mark.asyncio
@pytest.mark.parametrize("xy", [CONFIGURED, None])
async def test_the_part_of_a_failed_plan_goes_to_the_configured_bin_else_the_computed_one(monkeypatch, xy):
    robot = FakeRobot()
    with capture_logs() as logs:
        asm = _assembler_with_bin(monkeypatch, robot, "fail", xy)
    want_xy = CONFIGURED if xy is not None else _computed_xy(asm.cell)
    assert xy is None or pytest.approx(_computed_xy(asm.cell)) != CONFIGURED  # the two cases differ
    chosen = [e for e in logs if e["event"] == "assembly.reject_bin"][-1]  # the Assembler under test
    assert chosen["source"] == ("configured" if xy is not None else "computed")
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    await asm.handle(_scan(), q)
    await asyncio.wait_for(q.drain(), 5.0)
    assert _kinds(robot) == ["Pick", "Move", "Release"]
    move = robot.sent[1]
    assert isinstance(move, Move)
    assert (move.x_mm, move.y_mm, move.z_mm) == pytest.approx((*want_xy, asm.cell.robot.z_travel_mm))
    assert robot.released_at == [pytest.approx((*want_xy, asm.cell.robot.z_travel_mm))]
    assert q.stats.discarded == 1
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
@pytest.mark.parametrize("failing", [0, 1])  # the picked-ahead first job, or the second, put() one
async def test_through_the_pipeline_an_out_of_reach_place_goes_to_the_configured_bin(monkeypatch, failing):
    robot = FakeRobot()
    robot.place_outcomes.extend(["ok"] * failing + ["OUT_OF_REACH"])
    asm = _assembler_with_bin(monkeypatch, robot, "ok", CONFIGURED)
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    record = await asm.handle(_scan(), q)
    await asyncio.wait_for(q.drain(), 5.0)
    assert record.picked_ahead and len(record.jobs) == 2
    assert robot.released_at == [pytest.approx((*CONFIGURED, asm.cell.robot.z_travel_mm))]
    assert (q.stats.done, q.stats.failed, q.stats.discarded) == (1, 1, 1)
    assert not robot.holding
    await q.stop()
    await robot.close()


def test_a_configured_bin_too_near_the_reach_limit_is_refused_and_there_is_no_pick_ahead(monkeypatch):
    robot_cell = _assembler(monkeypatch, None, "fail")[0].cell.robot  # type: ignore[arg-type]
    r_mm = robot_cell.reach_max_mm - REJECT_REACH_MARGIN_MM / 2  # inside the profile's limits, not the band
    xy = (r_mm * math.cos(math.radians(-60.0)), r_mm * math.sin(math.radians(-60.0)))
    with capture_logs() as logs:
        asm = _assembler_with_bin(monkeypatch, None, "fail", xy)  # type: ignore[arg-type]
    assert asm.reject_pose is None
    refused = [e for e in logs if e["event"] == "assembly.no_reject_point"][-1]
    assert refused["source"] == "configured" and "reject_x_mm" in refused["reason"]
    assert reject_point_problem(xy, reach_min_mm=robot_cell.reach_min_mm,
                                reach_max_mm=robot_cell.reach_max_mm) is not None
    assert reject_point_problem(CONFIGURED, reach_min_mm=robot_cell.reach_min_mm,
                                reach_max_mm=robot_cell.reach_max_mm) is None


@pytest.mark.asyncio
async def test_a_refused_bin_means_no_pick_ahead(monkeypatch):
    robot = FakeRobot()
    asm = _assembler_with_bin(monkeypatch, robot, "fail", (0.0, 260.0))  # 260 mm: inside reach_min + margin
    assert asm.reject_pose is None
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    record = await asm.handle(_scan(), q)
    await asyncio.wait_for(q.drain(), 5.0)
    assert not record.picked_ahead and robot.sent == []
    await q.stop()
    await robot.close()


# ---- against the simulated controller on a pty: a target out of reach -----------------------------------

@pytest.mark.asyncio
async def test_an_unreachable_place_on_the_sim_leaves_nothing_on_the_gripper_and_the_next_job_lands(tmp_path):
    from appliance.frames import ComponentGrasp
    from appliance.motion import job_for
    from firmware_io.robot.link import RobotLink
    from firmware_io.sim.plant.belt import Belt
    from firmware_io.sim.plant.items import sausage_slice
    from firmware_io.sim.plant.robot import SimRobot, SupplyStation
    from firmware_io.sim.plant.world import World

    belt = Belt(time.time(), 100.0)
    world = World(belt)
    sim = SimRobot(world, lambda rng: sausage_slice(rng, artificial=True), speed_factor=20.0,
                   supply=SupplyStation(sigma_xy_mm=0.0, sigma_theta_deg=0.0), link_dir=tmp_path, seed=4)
    sim.count_origin_ticks = 0  # the queue is given the controller's own counts here
    await sim.start()
    link = await RobotLink.connect(sim.port_path)
    xy = reject_point_mm(FRAMES, centre_y_s_mm=125.0, half_width_mm=150.0, reach_min_mm=240.0,
                         reach_max_mm=790.0)
    assert xy is not None
    try:
        await link.home()
        await link.set_belt(*FRAMES.set_belt_args())
        q = MotionQueue(link, FRAMES, grasp=ComponentGrasp((0.0, 0.0), 0.0), buffer_time_high_s=1.0,
                        reject_pose=RobotPose(*xy, 100.0, 0.0))
        q.start()
        now = time.time()
        count = sim.encoder_count(now)
        p_mm = count / 40.0
        # 1.5 m across the belt from the arm: the controller ends the place OUT_OF_REACH, still holding.
        unreachable = dataclasses.replace(
            job_for(FRAMES, item_id=1, x_belt_mm=p_mm - 250.0, y_s_mm=100.0, theta_deg=0.0, count=count,
                    t_count_s=now, speed_mm_s=100.0, reach_max_mm=790.0), y_s_mm=-1500.0, deadline_s=math.inf)
        good = job_for(FRAMES, item_id=2, x_belt_mm=p_mm - 300.0, y_s_mm=140.0, theta_deg=0.0, count=count,
                       t_count_s=now, speed_mm_s=100.0, reach_max_mm=790.0, reach_margin_mm=30.0)
        with capture_logs() as logs:
            await q.put(unreachable)
            await q.put(good)
            await asyncio.wait_for(q.drain(), 30.0)
        stats = await q.stop()
    finally:
        await link.close()
        await sim.close()
    discards = [e for e in logs if e["event"] == "motion.part_discarded"]
    assert len(discards) == 1 and "OUT_OF_REACH" in discards[0]["reason"]
    assert (stats.failed, stats.discarded, stats.done) == (1, 1, 1)
    verbs = [verb for _, verb, _ in sim.executed if verb != "STATUS"]
    assert verbs[-7:] == ["PICK", "PLACE_TRACK", "PICK", "MOVE", "RELEASE", "PICK", "PLACE_TRACK"]
    # Truth from the sim: the first part went into the bin (not onto the belt), the second landed.
    assert sim.held is None and len(sim.placed) == 1 and len(world.items) == 1
    item = world.items[0]
    assert math.hypot(item.x_b_mm - good.x_belt_mm, item.y_b_mm - (good.y_s_mm - 125.0)) < 1.0
