# Calibration and target practice on a belt the station does not drive: forward-only, or refused up front.
"""A station downstream on a line has no conveyor drive (conveyor None): the belt runs forward at line speed
under another station's control. The procedures then place upstream of the laser on the moving belt (the
controller tracking it) and scan on the belt's own travel; an arm whose reach ends downstream of its laser
cannot do that, and is refused with the reason before anything is picked. The whole-chain runs use the
calibration rig (a SimRobot on a pty, the real-time scanning rig) with the arm mounted closer to the laser
than the reference cell, so that its reach covers belt upstream of the laser; the test drives the belt
forward itself, as the station owning it would."""

from __future__ import annotations

import itertools
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
from calibration_rig import TARGETS_ROBOT_XY, Cell

from appliance.calibration import procedure as P
from appliance.frames import Frames
from firmware_io.encoder.base import EncoderSample
from firmware_io.sim.plant.robot import RobotMount

TPM = 40.0
LINE_MM_S = 180.0  # the line's speed, set by the station that drives the belt
NEAR_MOUNT = RobotMount(gx_mm=-200.0, gy_mm=450.0, yaw_deg=180.0)  # 200 mm downstream of the laser


def robot_xy(x_ground_mm: float, y_ground_mm: float) -> tuple[float, float]:
    """NEAR_MOUNT's robot point over a ground point (x upstream of the laser, y across)."""
    return NEAR_MOUNT.gx_mm - x_ground_mm, NEAR_MOUNT.gy_mm - y_ground_mm


# Upstream of the laser (210-380 mm), across the belt, within the near arm's reach.
UPSTREAM_TARGETS = [robot_xy(x, y) for x, y in ((380.0, 60.0), (360.0, -65.0), (300.0, 0.0), (240.0, 65.0),
                                                (210.0, -60.0))]


class _NoRobot:
    """A robot that must not be used (the refusal comes before anything is picked)."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def __getattr__(self, name: str):
        async def call(*args, **kwargs):
            self.calls.append(name)
            raise AssertionError(f"robot.{name} called")
        return call


@pytest.mark.asyncio
async def test_without_a_drive_an_arm_reaching_only_downstream_of_its_laser_is_refused_up_front():
    guess = Frames.from_mount(-700.0, 450.0, 180.0, y_col0_mm=-125.0, ticks_per_mm=TPM)
    robot = _NoRobot()
    fresh = lambda: EncoderSample(time.time(), 4000)  # noqa: E731
    with pytest.raises(P.ProcedureError, match=r"calibration on a belt this station does not drive: .* at "
                                               r"least 120 mm upstream of it, and point 1 lies 160 mm "
                                               r"downstream of it \(carrying it back needs the belt"):
        await P.calibrate(robot, None, None, targets_robot_xy=TARGETS_ROBOT_XY, latest_sample=fresh,
                          ticks_per_mm=TPM, guess=guess)
    assert robot.calls == []
    with pytest.raises(P.ProcedureError, match=r"point 2 lies only 50 mm upstream"):
        P.check_forward_only([-200.0, -50.0], "target practice")
    P.check_forward_only([-120.0, -400.0], "target practice")


@pytest.mark.asyncio
async def test_without_a_drive_the_belt_is_waited_for_never_reversed(monkeypatch):
    monkeypatch.setattr(P, "TRAVEL_SLACK_S", 0.2)
    count = [4000]

    def moving() -> EncoderSample:
        count[0] += 20  # 0.5 mm a poll
        return EncoderSample(time.time(), count[0])

    got = await P.travel_to(None, moving, 4000 + 400, 300.0, TPM, "clearing the belt")
    assert got >= 4400
    with pytest.raises(P.ProcedureError, match=r"needs the belt .* mm backwards, and this station has no "
                                               "conveyor drive to reverse it"):
        await P.travel_to(None, moving, 0, 300.0, TPM, "carrying back")
    standing = lambda: EncoderSample(time.time(), 4000)  # noqa: E731
    with pytest.raises(P.ProcedureError, match=r"did not carry 10 mm .* the belt runs only while the station "
                                               "driving it runs it"):
        await P.ride_to(standing, 4400, TPM, "clearing the belt")


def test_the_tool_at_release_follows_the_belt_args():
    x, y = P.tracked_tool_xy(-500.0, 450.0, 1000, 1000 + 40 * 50, (180.0, 40.0))
    assert (x, y) == pytest.approx((-550.0, 450.0))
    with pytest.raises(P.ProcedureError, match="released only 30 mm upstream of the laser"):
        P.check_released_upstream(130.0, 4000, TPM, "calibration target 3")
    P.check_released_upstream(160.0, 4000, TPM, "calibration target 3")


@pytest.mark.asyncio
async def test_calibration_on_a_belt_someone_else_runs_forward_recovers_the_mount():
    async with Cell(["target"] * len(UPSTREAM_TARGETS), robot_kw={"mount": NEAR_MOUNT}) as cell:
        guess = Frames.from_mount(-195.0, 455.0, 179.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=TPM)
        yaws = P.target_tool_yaws(UPSTREAM_TARGETS)
        poses = [(x, y, yaw) for (x, y), yaw in zip(UPSTREAM_TARGETS, yaws, strict=True)]
        await cell.conveyor.set_speed(LINE_MM_S)  # the station owning the belt runs the line
        start = cell.latest_sample().count
        cal = await P.calibrate(cell.link, None, cell.next_scan, targets_robot_xy=poses,
                                latest_sample=cell.latest_sample, ticks_per_mm=TPM, guess=guess,
                                max_residual_mm=1.0)
        travelled_mm = (cell.latest_sample().count - start) / TPM
        placed = [args for _, verb, args in cell.sim.executed if verb == "PLACE_TRACK"]
        mount = cell.sim.mount
    truth = Frames.from_mount(mount.gx_mm, mount.gy_mm, mount.yaw_deg, y_col0_mm=-125.0, ticks_per_mm=TPM)
    print(f"\nforward-only calibration: {cal.summary()}, belt {travelled_mm:.0f} mm forward")
    assert cell.rearms == 0 and len(placed) == len(poses)  # nothing carried back, nothing re-placed
    assert cal.source["procedure"] == "targets_forward_only"
    counts = cal.source["counts"]
    assert all(b > a for a, b in itertools.pairwise(counts))  # placed on a moving belt
    assert cal.n_targets == len(poses) and cal.rms_mm < 0.7
    f = cal.frames
    assert f.belt_forward_deg == pytest.approx(truth.belt_forward_deg, abs=0.3)
    assert f.corrected_ticks_per_mm == pytest.approx(TPM, rel=0.005)
    rng = np.random.default_rng(1)
    uv = np.column_stack([rng.uniform(-350, -150, 30), rng.uniform(50, 200, 30)])
    got = np.column_stack(f.conveyor_to_robot(uv[:, 0], uv[:, 1]))
    want = np.column_stack(truth.conveyor_to_robot(uv[:, 0], uv[:, 1]))
    assert np.linalg.norm(got - want, axis=1).max() < 1.0
    assert math.isfinite(travelled_mm) and travelled_mm > 300.0


LEARN_GROUND = (330.0, 0.0)


def _calibration(frames: Frames) -> SimpleNamespace:
    """What target_practice reads of a Calibration: its frames."""
    return SimpleNamespace(frames=frames)

SHOTS_GROUND = ((300.0, -40.0, 0.0), (260.0, 40.0, 40.0), (220.0, 0.0, -65.0))


@pytest.mark.asyncio
async def test_component_learning_and_target_practice_on_a_belt_someone_else_runs_forward():
    # The frames are the sim's true mount (a test fixture: the calibration above is what would make them);
    # the components are artificial (identical, rigid), so the errors are the chain's.
    async with Cell(["artificial"] * (1 + len(SHOTS_GROUND)), robot_kw={"mount": NEAR_MOUNT}) as cell:
        m = cell.sim.mount
        frames = Frames.from_mount(m.gx_mm, m.gy_mm, m.yaw_deg, y_col0_mm=cell.rig.y_col0_mm,
                                   ticks_per_mm=TPM)
        await cell.conveyor.set_speed(LINE_MM_S)
        _, comp, grasp = await P.learn_component_grasp(
            cell.link, None, cell.next_scan, frames, tool_xy_robot=robot_xy(*LEARN_GROUND),
            tool_theta_deg=30.0, latest_sample=cell.latest_sample)
        assert comp.symmetry == 2 and grasp.n_samples == 1
        shots = [(*robot_xy(x, y), th) for x, y, th in SHOTS_GROUND]
        report = await P.target_practice(cell.link, None, cell.next_scan, _calibration(frames), comp, grasp,
                                         latest_sample=cell.latest_sample, shots=shots)
        placed = cell.sim.placed[-len(shots):]
        assert cell.rearms == 0
    print(f"\nforward-only target practice: {report.summary()}")
    assert len(report.shots) == len(shots) and report.max_error_mm < 1.0 and report.max_error_deg < 5.0
    for shot, item in zip(report.shots, placed, strict=True):
        # Truth: where the sim put the component, in the robot frame at the shot's (release) count.
        ground = (item.x_b_mm - shot.count / TPM, item.y_b_mm)
        true_xy = robot_xy(*ground)
        assert math.dist(shot.measured_xy_robot, true_xy) < 0.8
        assert math.dist(shot.commanded_xy_robot, true_xy) < 1.2
        assert shot.tool is not None and shot.tool.count == shot.count
