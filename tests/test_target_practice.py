# Target practice end to end on the simulated cell: calibrate, learn the component, place, scan, map back.
from __future__ import annotations

import math
import time

import pytest
from calibration_rig import FAST, TARGETS_ROBOT_XY, Cell

from appliance.calibration.procedure import (
    PracticeShot,
    TargetPracticeReport,
    calibrate,
    learn_component_grasp,
    target_practice,
)
from appliance.frames import Frames

TPM = 40.0
SHOTS = [(-470.0, 420.0, 0.0), (-380.0, 480.0, 40.0), (-430.0, 400.0, -65.0)]
LEARN_TOOL_XY = (-420.0, 450.0)
LEARN_TOOL_YAW_DEG = 30.0


@pytest.mark.asyncio
async def test_target_practice_through_the_whole_chain():
    t0 = time.perf_counter()
    targets = TARGETS_ROBOT_XY[:4]
    # Artificial (identical, rigid) components, as in the paper's control test: the error measured is the
    # chain's, not the natural variation between two slices (which the matcher sees as ~2-3 deg).
    plan = ["target"] * len(targets) + ["artificial"] * (1 + len(SHOTS))
    async with Cell(plan) as cell:
        guess = Frames.from_mount(-700.0, 450.0, 180.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=TPM)
        cal = await calibrate(cell.link, cell.conveyor, cell.next_scan, targets_robot_xy=targets,
                              latest_sample=cell.latest_sample, ticks_per_mm=TPM, guess=guess,
                              rearm_scanner=cell.rearm, max_residual_mm=1.0, **FAST)
        cell.clear_belt()  # the operator takes the targets away
        t_cal = time.perf_counter() - t0
        _, comp, grasp = await learn_component_grasp(
            cell.link, cell.conveyor, cell.next_scan, cal.frames, tool_xy_robot=LEARN_TOOL_XY,
            tool_theta_deg=LEARN_TOOL_YAW_DEG, latest_sample=cell.latest_sample, rearm_scanner=cell.rearm,
            **FAST)
        cell.clear_belt()
        assert comp.symmetry == 2  # a sausage slice: its orientation matters and can be measured
        report = await target_practice(cell.link, cell.conveyor, cell.next_scan, cal, comp, grasp,
                                       latest_sample=cell.latest_sample, shots=SHOTS,
                                       rearm_scanner=cell.rearm, **FAST)
        # The sim's truth, for an independent check of what the chain reported.
        placed = cell.sim.placed[-len(SHOTS):]
        learned_item = cell.sim.placed[-len(SHOTS) - 1]
        mount = cell.sim.mount
        assert cell.dispenser.made[:len(targets)] == ["target"] * len(targets)
    elapsed = time.perf_counter() - t0
    print(f"\ntarget practice: {report.summary()}; calibration {t_cal:.1f} s, all {elapsed:.1f} s")
    assert isinstance(report, TargetPracticeReport) and len(report.shots) == len(SHOTS)
    for shot, item in zip(report.shots, placed, strict=True):
        # The sim's truth for the turn: how the placed component lies relative to the learned one.
        true_turn = (item.theta_deg - learned_item.theta_deg + 90.0) % 180.0 - 90.0
        assert abs(true_turn - shot.commanded_theta_deg) < 1.5
        assert abs(true_turn - shot.measured_theta_deg) < 4.5
    # Angles are measured to a few degrees: the scanner samples 1.4 mm across the belt, which is ~2 deg at the
    # end of a 40 mm slice (observed 1.1-3.7 deg over runs); placement itself is within ~1 deg (truth below).
    assert report.max_error_mm < 1.0 and report.max_error_deg < 5.0
    assert report.acceptable(1.5) and report.acceptable(1.5, limit_deg=3.0)
    assert not report.acceptable(report.max_error_mm / 2)
    # Truth: where the sim actually put each component, in the robot frame at the shot's count.
    for shot, item in zip(report.shots, placed, strict=True):
        assert isinstance(shot, PracticeShot)
        ground_x = item.x_b_mm - shot.count / TPM  # belt frame -> ground frame at that count
        ground_y = item.y_b_mm
        c, s = math.cos(math.radians(-mount.yaw_deg)), math.sin(math.radians(-mount.yaw_deg))
        dx, dy = ground_x - mount.gx_mm, ground_y - mount.gy_mm
        true_xy = (c * dx - s * dy, s * dx + c * dy)
        # What the chain measured agrees with the truth, and the commanded point is near both.
        assert math.dist(shot.measured_xy_robot, true_xy) < 0.8
        assert math.dist(shot.commanded_xy_robot, true_xy) < 1.2


def test_report_verdicts():
    shots = (PracticeShot((0.0, 0.0), 0.0, (0.3, 0.4), 1.0, 0, 0.5, 1.0, 0.05),
             PracticeShot((10.0, 0.0), 0.0, (11.2, 0.0), -2.0, 0, 1.2, 2.0, 0.07))
    r = TargetPracticeReport(shots, symmetry=2)
    assert r.max_error_mm == pytest.approx(1.2) and r.mean_error_mm == pytest.approx(0.85)
    assert r.acceptable(1.5) and not r.acceptable(1.0) and r.acceptable(1.0, statistic="mean")
    assert not r.acceptable(1.5, limit_deg=1.5) and r.acceptable(1.5, limit_deg=2.5)
    circ = TargetPracticeReport((PracticeShot((0.0, 0.0), 0.0, (0.1, 0.0), 0.0, 0, 0.1, math.nan, 0.0),),
                                symmetry=0)
    assert math.isnan(circ.max_error_deg) and circ.acceptable(0.5, limit_deg=0.1)
    assert not TargetPracticeReport((), symmetry=1).acceptable(100.0)
