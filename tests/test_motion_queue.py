# Motion queue against a scripted fake robot: back-pressure by time ahead, expiry, pick retry, drops, stop.
from __future__ import annotations

import asyncio
import math
import time
from collections import deque

import pytest

from appliance.frames import ComponentGrasp, Frames, place_pose
from appliance.motion import MotionQueue, MotionQueueClosed, PickPlaceJob, deadline_s, job_for, reach_u_max_mm
from appliance.motion.jobs import reject_point_mm
from firmware_io.robot.base import (
    MotionHandle,
    MotionResult,
    Move,
    PendingHandle,
    Pick,
    PickResult,
    PlaceResult,
    PlaceTrack,
    Release,
    Robot,
    RobotCommand,
    RobotPose,
    RobotStatus,
)
from firmware_io.robot.errors import command_error

FRAMES = Frames.from_mount(-700.0, 450.0, 180.0, y_col0_mm=-125.0, ticks_per_mm=40.0)
POSE = RobotPose(0.0, 0.0, 100.0, 0.0)
FAR_S = math.inf  # a deadline nobody reaches in a test


FakeHandle = PendingHandle  # the fake controller hands out the link's own command handle


class FakeRobot(Robot):
    """A controller with `slots` queue credits that ACKs with a scripted ahead_s and finishes each command
    when `gate` is open, with scripted outcomes for picks ("ok" / "NO_VACUUM") and places ("ok" / code),
    and a gripper that keeps a part until a place puts it down (or DROPPED loses it) or a RELEASE."""

    def __init__(self, *, slots: int = 4, ahead_s: float | None = None, step_s: float = 0.002) -> None:
        self.slots = slots
        self.ahead_script = ahead_s
        self.step_s = step_s
        self.gate = asyncio.Event()
        self.gate.set()
        self.pick_outcomes: deque[str] = deque()
        self.place_outcomes: deque[str] = deque()
        self.sent: list[RobotCommand] = []  # in the order the controller accepted them
        self.acked = asyncio.Event()
        self._backlog: deque[FakeHandle] = deque()
        self._queue: deque[FakeHandle] = deque()
        self._wake = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(self._execute())
        self.seq = 0
        self.holding = False  # a part on the gripper
        self.at: tuple[float, float, float] | None = None  # where the last MOVE went
        self.released_at: list[tuple[float, float, float] | None] = []  # where RELEASE let a part go
        self.placed: list[PlaceTrack] = []  # places that put their part down

    def submit(self, command: RobotCommand) -> MotionHandle:
        h = FakeHandle(command)
        self._backlog.append(h)
        self._admit()
        return h

    def _admit(self) -> None:
        while self._backlog and len(self._queue) < self.slots:
            h = self._backlog.popleft()
            h.seq = self.seq
            self.seq += 1
            self._queue.append(h)
            self.sent.append(h.command)
            h.accept(self.ahead_script if self.ahead_script is not None else 0.1 * len(self._queue))
            self.acked.set()
        self._wake.set()

    async def _execute(self) -> None:
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            h = self._queue[0]
            await self.gate.wait()
            await asyncio.sleep(self.step_s)
            self._queue.popleft()
            self._finish(h)
            self._admit()

    def _finish(self, h: FakeHandle) -> None:
        # The gripper as the controller keeps it: a PICK while holding is refused (HOLDING), a place that
        # ends with an ERR other than DROPPED keeps the part, a RELEASE lets it go where the last MOVE went.
        cmd = h.command
        if isinstance(cmd, Pick):
            if self.holding:
                h.fail(command_error("PICK", h.seq, "HOLDING"))
                return
            outcome = self.pick_outcomes.popleft() if self.pick_outcomes else "ok"
            self.holding = outcome == "ok"
            if outcome == "ok":
                h.finish(PickResult(h.seq, POSE, True))
            else:
                h.fail(command_error("PICK", h.seq, outcome))
        elif isinstance(cmd, PlaceTrack):
            if not self.holding:
                h.fail(command_error("PLACE_TRACK", h.seq, "NOT_HOLDING"))
                return
            outcome = self.place_outcomes.popleft() if self.place_outcomes else "ok"
            if outcome in ("ok", "DROPPED"):
                self.holding = False
            if outcome == "ok":
                self.placed.append(cmd)
                h.finish(PlaceResult(h.seq, POSE, cmd.count))
            else:
                h.fail(command_error("PLACE_TRACK", h.seq, outcome))
        else:
            if isinstance(cmd, Move):
                self.at = (cmd.x_mm, cmd.y_mm, cmd.z_mm)
            if isinstance(cmd, Release) and self.holding:
                self.released_at.append(self.at)
                self.holding = False
            h.finish(MotionResult(h.seq, POSE))

    async def status(self) -> RobotStatus:
        free = self.slots - len(self._queue)
        return RobotStatus(POSE, False, False, True, free, self.slots, "fake", time.time())

    async def close(self) -> None:
        self._task.cancel()

    def places(self) -> list[PlaceTrack]:
        return [c for c in self.sent if isinstance(c, PlaceTrack)]


def _job(item_id: int, deadline: float = FAR_S, x: float = 100.0) -> PickPlaceJob:
    return PickPlaceJob(item_id, x_belt_mm=x + item_id, y_s_mm=120.0, theta_deg=10.0, count=4000,
                        deadline_s=deadline)


@pytest.mark.asyncio
async def test_jobs_become_pick_then_place_at_the_frames_pose():
    robot = FakeRobot()
    grasp = ComponentGrasp((3.0, -1.0), 20.0)
    q = MotionQueue(robot, FRAMES, grasp=grasp, buffer_time_high_s=10.0)
    q.start()
    jobs = [_job(k) for k in range(3)]
    for j in jobs:
        await q.put(j)
    await q.drain()
    assert q.stats.done == 3 and q.stats.submitted == 3 and q.stats.failed == 0
    assert [type(c).__name__ for c in robot.sent] == ["Pick", "PlaceTrack"] * 3
    for j, cmd in zip(jobs, robot.places(), strict=True):
        want = place_pose(FRAMES, grasp, (j.x_belt_mm, j.y_s_mm), 0.0, j.theta_deg, j.count)
        assert (cmd.x_mm, cmd.y_mm, cmd.theta_deg, cmd.count) == pytest.approx(
            (want.x_mm, want.y_mm, want.theta_deg, want.count))
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_job_whose_item_left_reach_is_skipped_and_never_sent():
    robot = FakeRobot()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, job_time_s=1.0)
    q.start()
    now = time.time()
    await q.put(_job(1, deadline=now - 1.0))  # already gone
    await q.put(_job(2, deadline=now + 0.5))  # cannot make it: a job takes ~1 s plus the margin
    await q.put(_job(3))
    await q.drain()
    assert q.stats.skipped_late == 2 and q.stats.done == 1
    assert [c.x_mm for c in robot.places()] == pytest.approx(
        [place_pose(FRAMES, q.grasp, (103.0, 120.0), 0.0, 10.0, 4000).x_mm])
    assert len(robot.sent) == 2
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_time_already_committed_to_the_arm_counts_against_the_deadline():
    robot = FakeRobot(ahead_s=30.0)  # the controller says its queue needs 30 s
    robot.gate.clear()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=100.0, job_time_s=1.0)
    q.start()
    await q.put(_job(1))
    await robot.acked.wait()
    # 10 s would do on an idle arm; behind 30 s of motion it cannot, so it is never sent.
    await q.put(_job(2, deadline=time.time() + 10.0))
    await asyncio.sleep(0.05)
    assert q.stats.skipped_late == 1 and len(robot.places()) == 1
    robot.gate.set()
    await q.drain()
    assert q.stats.done == 1
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_put_waits_while_the_arm_is_more_than_buffer_time_ahead():
    robot = FakeRobot(ahead_s=5.0)
    robot.gate.clear()  # the arm is busy with the first job until the test lets it finish
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=1.0)
    q.start()
    await q.put(_job(1))  # nothing ahead: accepted at once
    await robot.acked.wait()
    assert q.ahead_s() > 1.0
    second = asyncio.create_task(q.put(_job(2)))
    for _ in range(20):
        await asyncio.sleep(0.01)
    assert not second.done() and q.stats.backpressure_waits == 1
    assert len(robot.sent) == 2  # only the first job's pick and place reached the controller
    robot.gate.set()  # the arm works off its queue
    await asyncio.wait_for(second, 10.0)
    await q.drain()
    assert q.stats.done == 2 and len(robot.sent) == 4
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_unacked_commands_held_back_for_credits_count_as_time_ahead():
    robot = FakeRobot(slots=1, ahead_s=0.0)  # ACKs say "nothing ahead", but only one command fits
    robot.gate.clear()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=1.0, job_time_s=3.0)
    q.start()
    await q.put(_job(1))
    await robot.acked.wait()
    await asyncio.sleep(0.01)  # let the queue note the ACK
    assert q.ahead_s() == pytest.approx(1.5)  # the place waits for a credit: half a job's estimate
    robot.gate.set()
    await q.drain()
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_pick_without_vacuum_is_retried_from_the_dispenser():
    robot = FakeRobot()
    robot.pick_outcomes.extend(["NO_VACUUM", "ok"])
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    await q.put(_job(1))
    await q.drain()
    assert q.stats.done == 1 and q.stats.pick_retries == 1 and q.stats.failed == 0
    assert [type(c).__name__ for c in robot.sent] == ["Pick", "PlaceTrack", "Pick", "PlaceTrack"]
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_retries_stop_at_the_limit_and_at_the_deadline():
    robot = FakeRobot()
    robot.pick_outcomes.extend(["NO_VACUUM"] * 3)
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, max_pick_attempts=3)
    q.start()
    await q.put(_job(1))
    await q.drain()
    assert q.stats.pick_retries == 2 and q.stats.failed == 1 and q.stats.done == 0
    assert sum(isinstance(c, Pick) for c in robot.sent) == 3
    # A retry that would finish after the item leaves reach is skipped instead of sent.
    robot2 = FakeRobot()
    robot2.pick_outcomes.append("NO_VACUUM")
    q2 = MotionQueue(robot2, FRAMES, buffer_time_high_s=10.0, job_time_s=0.2, deadline_margin_s=0.0)
    q2.start()
    robot2.gate.clear()
    await q2.put(_job(2, deadline=time.time() + 0.5))
    await robot2.acked.wait()
    await asyncio.sleep(0.6)  # the arm is slow today: when the pick fails, the deadline has gone
    robot2.gate.set()
    await q2.drain()
    assert q2.stats.pick_retries == 1 and q2.stats.skipped_late == 1 and q2.stats.done == 0
    assert sum(isinstance(c, Pick) for c in robot2.sent) == 1
    for queue, r in ((q, robot), (q2, robot2)):
        await queue.stop()
        await r.close()


@pytest.mark.asyncio
async def test_drops_and_other_errors_are_counted_and_reported():
    robot = FakeRobot()
    robot.place_outcomes.extend(["DROPPED", "OUT_OF_REACH", "ok"])
    outcomes: list[tuple[int, str, str]] = []
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, max_repicks=0,
                    on_outcome=lambda job, outcome, why: outcomes.append((job.item_id, outcome, why)))
    q.start()
    for k in range(3):
        await q.put(_job(k))
    await q.drain()
    assert (q.stats.dropped, q.stats.drops_lost, q.stats.failed, q.stats.done) == (1, 1, 1, 1)
    assert [(i, o) for i, o, _ in outcomes] == [(0, "dropped"), (1, "failed"), (2, "placed")]
    assert "ERR DROPPED" in outcomes[0][2] and "OUT_OF_REACH" in outcomes[1][2] and outcomes[2][2] == ""
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_stop_finishes_the_motion_in_hand_and_refuses_more():
    robot = FakeRobot(ahead_s=5.0)
    robot.gate.clear()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=1.0)
    q.start()
    await q.put(_job(1))
    await robot.acked.wait()
    waiting = asyncio.create_task(q.put(_job(2)))  # held back by the time bound
    await asyncio.sleep(0.02)
    stopping = asyncio.create_task(q.stop(finish_current=True))
    with pytest.raises(MotionQueueClosed):
        await asyncio.wait_for(waiting, 5.0)
    await asyncio.sleep(0.02)
    assert not stopping.done()  # the first job's motions are still running
    robot.gate.set()
    stats = await asyncio.wait_for(stopping, 10.0)
    assert stats.done == 1 and len(robot.sent) == 2
    with pytest.raises(MotionQueueClosed, match="item 3"):
        await q.put(_job(3))
    await robot.close()


# ---- pick ahead: the Pick before the plan, the Place when it comes, the reject bin otherwise -------------

REJECT = RobotPose(144.0, 240.0, 100.0, 0.0)


def _kinds(robot: FakeRobot) -> list[str]:
    return [type(c).__name__ for c in robot.sent]


@pytest.mark.asyncio
async def test_pick_ahead_is_sent_before_its_job_and_the_place_follows_the_job():
    robot = FakeRobot()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    ticket = await q.put_pick(1, deadline_s=FAR_S, reject_pose=REJECT)
    await robot.acked.wait()
    await asyncio.sleep(0.02)
    assert _kinds(robot) == ["Pick"] and ticket.picked  # no plan yet, the arm already goes to the dispenser
    job = _job(1)
    assert ticket.place(job)
    await q.put(_job(2))
    await q.drain()
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "PlaceTrack"]
    want = place_pose(FRAMES, q.grasp, (job.x_belt_mm, job.y_s_mm), 0.0, job.theta_deg, job.count)
    assert robot.places()[0].x_mm == pytest.approx(want.x_mm)
    assert (q.stats.done, q.stats.picks_ahead, q.stats.discarded, q.stats.submitted) == (2, 1, 0, 2)
    assert q.stats.waited_for_plan == 1  # the fake pick is over in 2 ms: the arm waited for this "plan"
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_cancelled_pick_ahead_takes_its_part_to_the_reject_bin_and_the_next_job_goes_on():
    robot = FakeRobot()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    ticket = await q.put_pick(1, deadline_s=FAR_S, reject_pose=REJECT)
    await asyncio.sleep(0.02)
    ticket.cancel("plan refused")
    assert not ticket.place(_job(1))  # resolved once
    await q.put(_job(2))
    await q.drain()
    assert _kinds(robot) == ["Pick", "Move", "Release", "Pick", "PlaceTrack"]
    move = robot.sent[1]
    assert (move.x_mm, move.y_mm, move.z_mm) == (REJECT.x_mm, REJECT.y_mm, REJECT.z_mm)
    assert (q.stats.discarded, q.stats.done, q.stats.failed) == (1, 1, 0)
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_part_held_past_the_hold_timeout_is_discarded_and_its_late_job_runs_as_any_other():
    robot = FakeRobot()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, hold_timeout_s=0.05)
    q.start()
    ticket = await q.put_pick(1, deadline_s=FAR_S, reject_pose=REJECT)
    await asyncio.sleep(0.2)
    assert ticket.resolved and "no plan within" in ticket.reason
    assert not ticket.place(_job(1))
    await q.put(_job(1))
    await q.drain()
    assert _kinds(robot) == ["Pick", "Move", "Release", "Pick", "PlaceTrack"]
    assert (q.stats.discarded, q.stats.done) == (1, 1)
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_job_too_late_for_its_picked_part_is_skipped_and_the_part_discarded():
    robot = FakeRobot()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, job_time_s=1.0)
    q.start()
    ticket = await q.put_pick(1, deadline_s=FAR_S, reject_pose=REJECT)
    await asyncio.sleep(0.02)
    ticket.place(_job(1, deadline=time.time() + 0.5))
    await q.drain()
    assert _kinds(robot) == ["Pick", "Move", "Release"]
    assert (q.stats.skipped_late, q.stats.discarded, q.stats.done) == (1, 1, 0)
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_no_pick_ahead_when_the_item_is_already_too_late_then_its_job_is_checked_as_usual():
    robot = FakeRobot()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0, job_time_s=1.0)
    q.start()
    ticket = await q.put_pick(1, deadline_s=time.time() + 0.5, reject_pose=REJECT)
    await asyncio.sleep(0.02)
    assert robot.sent == [] and not ticket.picked
    ticket.place(_job(1))  # the placements' own deadlines are later than the estimate
    await q.drain()
    assert _kinds(robot) == ["Pick", "PlaceTrack"] and q.stats.picks_ahead == 0 and q.stats.done == 1
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_a_pick_ahead_without_vacuum_is_retried_when_its_job_comes():
    robot = FakeRobot()
    robot.pick_outcomes.extend(["NO_VACUUM", "ok"])
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    ticket = await q.put_pick(1, deadline_s=FAR_S, reject_pose=REJECT)
    await asyncio.sleep(0.05)
    ticket.place(_job(1))
    await q.drain()
    assert _kinds(robot) == ["Pick", "PlaceTrack", "Pick", "PlaceTrack"]
    assert (q.stats.done, q.stats.pick_retries, q.stats.discarded) == (1, 1, 0)
    await q.stop()
    await robot.close()


@pytest.mark.asyncio
async def test_stop_while_holding_a_picked_ahead_part_discards_it():
    robot = FakeRobot()
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    ticket = await q.put_pick(1, deadline_s=FAR_S, reject_pose=REJECT)
    waiting = await q.put_pick(2, deadline_s=FAR_S, reject_pose=REJECT)  # behind it, never picked
    await asyncio.sleep(0.02)
    stats = await asyncio.wait_for(q.stop(finish_current=True), 5.0)
    assert _kinds(robot) == ["Pick", "Move", "Release"]
    assert ticket.resolved and waiting.resolved and not waiting.picked
    assert stats.discarded == 1 and stats.cancelled == 1
    await robot.close()


def test_the_reject_point_is_beside_the_belt_within_reach():
    xy = reject_point_mm(FRAMES, centre_y_s_mm=125.0, half_width_mm=150.0, reach_min_mm=240.0,
                         reach_max_mm=790.0)
    assert xy is not None
    u, v = FRAMES.robot_to_conveyor(*xy)
    assert abs(v - 125.0) > 150.0 + 50.0 and u >= 0.0  # off the belt, downstream of the laser
    assert 240.0 < math.hypot(*xy) < 790.0
    assert reject_point_mm(FRAMES, centre_y_s_mm=125.0, half_width_mm=150.0, reach_min_mm=240.0,
                           reach_max_mm=300.0) is None  # a reach band this narrow has no room for it


def test_reach_and_deadline_from_the_frames():
    # Sim mount: the shoulder axis is 700 mm downstream of the laser, 450 mm beside the belt centre line.
    y_s = 125.0  # belt centre line
    u_max = reach_u_max_mm(FRAMES, y_s, 790.0)
    assert u_max == pytest.approx(700.0 + math.sqrt(790.0**2 - 450.0**2))
    assert reach_u_max_mm(FRAMES, y_s, 400.0) == -math.inf  # the centre line never comes that close
    count, t0 = 40_000, 1000.0  # belt at 1000 mm
    x_belt = 900.0  # 100 mm past the laser
    dl = deadline_s(FRAMES, x_belt, count=count, t_count_s=t0, speed_mm_s=100.0, u_max_mm=u_max)
    assert dl == pytest.approx(t0 + (u_max - 100.0) / 100.0)
    assert deadline_s(FRAMES, x_belt, count=count, t_count_s=t0, speed_mm_s=0.0, u_max_mm=u_max) == math.inf
    assert deadline_s(FRAMES, -2000.0, count=count, t_count_s=t0, speed_mm_s=100.0, u_max_mm=u_max) < t0
    job = job_for(FRAMES, item_id=7, x_belt_mm=x_belt, y_s_mm=y_s, theta_deg=5.0, count=count, t_count_s=t0,
                  speed_mm_s=100.0, reach_max_mm=790.0, reach_margin_mm=20.0)
    assert job.deadline_s < dl and job.item_id == 7


# ---- against the simulated controller on a pty, the belt moving -------------------------------------------

@pytest.mark.asyncio
async def test_jobs_on_the_moving_belt_land_where_they_were_aimed(tmp_path):
    from firmware_io.robot.link import RobotLink
    from firmware_io.sim.plant.belt import Belt
    from firmware_io.sim.plant.items import sausage_slice
    from firmware_io.sim.plant.robot import SimRobot, SupplyStation
    from firmware_io.sim.plant.world import World

    belt = Belt(time.time(), 100.0)
    world = World(belt)
    sim = SimRobot(world, lambda rng: sausage_slice(rng, artificial=True), speed_factor=20.0,
                   supply=SupplyStation(sigma_xy_mm=0.0, sigma_theta_deg=0.0), link_dir=tmp_path, seed=2)
    sim.count_origin_ticks = 0  # the queue is given the controller's own counts here
    await sim.start()
    link = await RobotLink.connect(sim.port_path)
    try:
        await link.home()
        await link.set_belt(*FRAMES.set_belt_args())
        # The dispenser presents the component under the tool point, turned as the tool: grasp (0, 0), and
        # "as it lay in the component scan" means tool yaw 0.
        q = MotionQueue(link, FRAMES, grasp=ComponentGrasp((0.0, 0.0), 0.0), buffer_time_high_s=1.0)
        q.start()
        now = time.time()
        count = sim.encoder_count(now)
        p_mm = count / 40.0
        aims = [(p_mm - 250.0, 100.0, 0.0), (p_mm - 300.0, 160.0, 30.0), (p_mm - 350.0, 80.0, -45.0)]
        for k, (x_belt, y_s, theta) in enumerate(aims):
            await q.put(job_for(FRAMES, item_id=k, x_belt_mm=x_belt, y_s_mm=y_s, theta_deg=theta, count=count,
                                t_count_s=now, speed_mm_s=100.0, reach_max_mm=790.0, reach_margin_mm=30.0))
        await asyncio.wait_for(q.drain(), 30.0)
        stats = await q.stop()
    finally:
        await link.close()
        await sim.close()
    assert stats.done == 3 and stats.skipped_late == 0 and stats.failed == 0
    assert len(world.items) == 3
    for (x_belt, y_s, theta), item in zip(aims, world.items, strict=True):
        # Truth: the sim world's pose of the component (belt frame), against the aim in belt coordinates.
        assert math.hypot(item.x_b_mm - x_belt, item.y_b_mm - (y_s - 125.0)) < 0.8
        turn = (item.theta_deg - 180.0 - theta + 90.0) % 180.0 - 90.0  # tool yaw 0 lays it at 180 deg
        assert abs(turn) < 0.5


@pytest.mark.asyncio
async def test_a_part_picked_ahead_for_a_refused_plan_never_lands_on_the_belt(tmp_path):
    from firmware_io.robot.link import RobotLink
    from firmware_io.sim.plant.belt import Belt
    from firmware_io.sim.plant.items import sausage_slice
    from firmware_io.sim.plant.robot import SimRobot
    from firmware_io.sim.plant.world import World

    belt = Belt(time.time(), 100.0)
    world = World(belt)
    sim = SimRobot(world, lambda rng: sausage_slice(rng, artificial=True), speed_factor=20.0,
                   link_dir=tmp_path, seed=3)
    sim.count_origin_ticks = 0  # the queue is given the controller's own counts here
    await sim.start()
    link = await RobotLink.connect(sim.port_path)
    try:
        await link.home()
        await link.set_belt(*FRAMES.set_belt_args())
        q = MotionQueue(link, FRAMES, buffer_time_high_s=1.0)
        q.start()
        xy = reject_point_mm(FRAMES, centre_y_s_mm=125.0, half_width_mm=150.0, reach_min_mm=240.0,
                             reach_max_mm=790.0)
        ticket = await q.put_pick(1, deadline_s=math.inf, reject_pose=RobotPose(*xy, 100.0, 0.0))
        for _ in range(200):  # until the part is on the gripper
            await asyncio.sleep(0.01)
            if sim.held is not None:
                break
        assert sim.held is not None
        ticket.cancel("plan refused")
        await asyncio.wait_for(q.drain(), 30.0)
        stats = await q.stop()
    finally:
        await link.close()
        await sim.close()
    assert stats.discarded == 1 and stats.done == 0
    assert sim.held is None and world.items == [] and sim.placed == []
