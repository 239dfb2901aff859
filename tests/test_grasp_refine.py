# Target practice on a belt that still carries component learning's samples: clear it, or the shots that land
# beside a sample are measured off and folded into the grasp (and a touching one is not found at all).
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from calibration_rig import FAST, Cell

from appliance.calibration.fit import fit
from appliance.calibration.procedure import (
    MIN_CLEARANCE_MM,
    PracticeShot,
    ProcedureError,
    TargetPracticeReport,
    _footprint_near,
    clear_travel_mm,
    learn_component_grasp,
    practice_samples,
    refine_grasp,
    target_practice,
    wait_standstill,
)
from appliance.frames import Frames, GraspSample, ToolPose, average_grasp
from appliance.teaching.difference import MIN_RISE_MM

TPM = 40.0
PITCH_MM = 0.5
LEARN_TOOL_XY = (-420.0, 450.0)
LEARN_TOOL_YAW_DEG = 30.0
N_LEARN = 3
ALONG_MM = 25.0  # the colliding shot: this far along the belt from a learning sample, on top of half of it


def _disc(system: np.ndarray, centre_mm: tuple[float, float], radius_mm: float, height_mm: float) -> None:
    ii, jj = np.mgrid[0:system.shape[0], 0:system.shape[1]]
    inside = np.hypot(ii * PITCH_MM - centre_mm[0], jj * PITCH_MM - centre_mm[1]) <= radius_mm
    system[inside] = height_mm


# ---- the clearance of a footprint ------------------------------------------------------------------------

@pytest.mark.parametrize("gap_mm", [6.0, 10.0, 20.0])
def test_footprint_near_measures_the_bare_belt_to_the_neighbour(gap_mm):
    system = np.zeros((200, 240))
    _disc(system, (50.0, 40.0), 17.5, 5.0)
    _disc(system, (50.0, 40.0 + 35.0 + gap_mm), 17.5, 5.0)  # beside it, across the belt
    system[190:192, 10:12] = 5.0  # a speck of debris: no footprint
    hole, clearance_mm = _footprint_near(system, PITCH_MM, 50.0, 40.0, "shot 1")
    _, jj = np.nonzero(hole)
    assert jj.mean() * PITCH_MM == pytest.approx(40.0, abs=0.3)  # the nearer disc, alone
    assert clearance_mm == pytest.approx(gap_mm, abs=1.5 * PITCH_MM)


def test_footprint_near_counts_a_merged_neighbour_as_touching():
    system = np.zeros((200, 240))
    _disc(system, (50.0, 40.0), 17.5, 5.0)
    _disc(system, (50.0, 40.0 + 35.0 + 1.5), 17.5, 5.0)  # 1.5 mm apart: the closing joins them
    disc_mm2 = math.pi * 17.5**2
    hole, clearance_mm = _footprint_near(system, PITCH_MM, 50.0, 40.0, "shot 1", model_area_mm2=disc_mm2)
    assert hole.sum() * PITCH_MM**2 > 1.9 * disc_mm2 and clearance_mm == 0.0
    assert _footprint_near(system, PITCH_MM, 50.0, 40.0, "shot 1")[1] == math.inf  # no model: not judged
    # A neighbour's sliver at the scan's start (it straddled the laser when the scan began), joined to it.
    sliver = np.zeros((120, 240))
    _disc(sliver, (30.0, 40.0), 17.5, 5.0)
    sliver[0:26, 76:84] = 5.0  # rows 0-12.5 mm, columns 38-42 mm: joins the disc (rows 12.5-47.5 mm)
    hole, clearance_mm = _footprint_near(sliver, PITCH_MM, 30.0, 40.0, "shot 1", model_area_mm2=disc_mm2)
    assert hole[0].any() and clearance_mm == 0.0
    single = np.zeros((200, 240))
    _disc(single, (50.0, 40.0), 17.5 * 1.2, 5.0)  # a part 1.44 times the learned one's area is one part
    assert _footprint_near(single, PITCH_MM, 50.0, 40.0, "shot 1", model_area_mm2=disc_mm2)[1] == math.inf


def test_footprint_near_alone_and_nothing_near():
    system = np.zeros((200, 240))
    _disc(system, (50.0, 40.0), 17.5, 5.0)
    hole, clearance_mm = _footprint_near(system, PITCH_MM, 50.0, 40.0, "shot 1")
    assert hole.sum() * PITCH_MM**2 == pytest.approx(math.pi * 17.5**2, rel=0.05)
    assert clearance_mm == math.inf
    with pytest.raises(ProcedureError, match=r"shot 2: nothing found within 40 mm .*centre is 6\d mm away"):
        _footprint_near(system, PITCH_MM, 50.0, 105.0, "shot 2")
    with pytest.raises(ProcedureError, match="no footprint in its scan"):
        _footprint_near(np.full((50, 50), MIN_RISE_MM / 2), PITCH_MM, 10.0, 10.0, "shot 3")


# ---- refining leaves crowded shots out -----------------------------------------------------------------

def test_refine_leaves_out_a_shot_measured_beside_another_footprint():
    f = Frames.from_matrix(np.array([[-1.0, 0.0], [0.0, -1.0]]) @ np.diag([-1.0, 1.0]), (-700.0, 575.0), TPM)
    learned = average_grasp([GraspSample((0.2, -0.1), 0.0)] * 3, symmetry=0)
    shots = []
    for k, (x_r, y_r) in enumerate([(-450.0, 490.0), (-150.0, 410.0), (150.0, 450.0)]):
        tool = ToolPose(x_r - 0.2, y_r + 0.1, 0.0, 40_000)
        off = (1.6, -0.5) if k == 2 else (0.3, 0.0)  # the third: measured 1.6 mm off beside a neighbour
        meas = (x_r + off[0], y_r + off[1])
        shots.append(PracticeShot((x_r, y_r), 0.0, meas, 0.0, 40_000, math.hypot(*off), math.nan, 0.03, tool,
                                  clearance_mm=0.2 if k == 2 else math.inf))
    report = TargetPracticeReport(tuple(shots), symmetry=0)
    more, left_out = practice_samples(f, learned, report)
    assert left_out == [3] and len(more) == 2
    refined, info = refine_grasp(f, learned, report)
    assert info["folded"] == 2 and info["left_out_shots"] == [3]
    assert refined.ref_tool_mm == pytest.approx((0.2 + 0.6 / 5, -0.1))
    # Measured cleanly, the same shot is folded in (1.6 mm is no mismatch by FOLD_OUTLIER_MM).
    clean = TargetPracticeReport(tuple(dataclasses.replace(s, clearance_mm=MIN_CLEARANCE_MM) for s in shots),
                                 symmetry=0)
    assert practice_samples(f, learned, clean)[1] == []


def test_clear_travel_covers_the_shots_their_radius_and_the_carry_back():
    assert clear_travel_mm(850.0) > 850.0 + 100.0 + 70.0
    assert clear_travel_mm(-30.0) == clear_travel_mm(0.0)


# ---- on the simulated cell -----------------------------------------------------------------------------

def _true_robot(cell: Cell, item, count: int) -> np.ndarray:
    """Where the sim put a part's reference point (its centroid), robot frame, at encoder count `count`."""
    mount = cell.sim.mount
    gx, gy = item.x_b_mm - count / TPM, item.y_b_mm
    c, s = math.cos(math.radians(-mount.yaw_deg)), math.sin(math.radians(-mount.yaw_deg))
    dx, dy = gx - mount.gx_mm, gy - mount.gy_mm
    return np.array([c * dx - s * dy, s * dx + c * dy])


@pytest.mark.asyncio
async def test_target_practice_clears_the_learning_samples_first():
    shots_n = N_LEARN - 1
    plan = ["artificial"] * (N_LEARN + 2 * shots_n)
    async with Cell(plan) as cell:
        f = Frames.from_mount(-700.0, 450.0, 180.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=TPM)
        uv = np.array([[300.0, 60.0], [400.0, 200.0], [500.0, 120.0]])
        cal = fit(uv, np.array([f.conveyor_to_robot(u, v) for u, v in uv]), ticks_per_mm=TPM)  # exact
        _, comp, grasp = await learn_component_grasp(
            cell.link, cell.conveyor, cell.next_scan, f, tool_xy_robot=LEARN_TOOL_XY,
            tool_theta_deg=LEARN_TOOL_YAW_DEG, latest_sample=cell.latest_sample, rearm_scanner=cell.rearm,
            samples=N_LEARN, **FAST)
        learned = list(cell.sim.placed[-N_LEARN:])
        # The belt stands as learning left it: its samples just past the laser. Shots commanded half onto
        # two of them (ALONG_MM further downstream), as the daemon's shots once landed beside them.
        count = await wait_standstill(cell.latest_sample)
        shots = []
        for item in learned[:shots_n]:
            u, v = f.robot_to_conveyor(*_true_robot(cell, item, count))
            shots.append((*f.conveyor_to_robot(u + ALONG_MM, v), 0.0))
        try:
            crowded = await target_practice(cell.link, cell.conveyor, cell.next_scan, cal, comp, grasp,
                                            latest_sample=cell.latest_sample, shots=shots,
                                            rearm_scanner=cell.rearm, clear_belt_first=False, **FAST)
            bad = [s for s in crowded.shots if s.error_mm > 3.0 or s.clearance_mm < MIN_CLEARANCE_MM]
        except ProcedureError as exc:  # the merged footprint's centre too far from the shot
            bad = [str(exc)]
        count_before = await wait_standstill(cell.latest_sample)
        report = await target_practice(cell.link, cell.conveyor, cell.next_scan, cal, comp, grasp,
                                       latest_sample=cell.latest_sample, shots=shots,
                                       rearm_scanner=cell.rearm, **FAST)
        placed = list(cell.sim.placed[-shots_n:])
    # Without clearing the belt the shots land on the learning samples, and the chain measures nonsense ...
    assert bad, "the shots placed onto the learning samples were measured as if alone"
    # ... cleared first, every shot is alone in its scan and measured as the sim placed it.
    u_max = max(f.robot_to_conveyor(x, y)[0] for x, y, _ in shots)
    assert report.shots[0].count - count_before >= clear_travel_mm(u_max) * TPM
    for shot, item in zip(report.shots, placed, strict=True):
        assert shot.clearance_mm == math.inf
        assert math.dist(shot.measured_xy_robot, _true_robot(cell, item, shot.count)) < 0.8
    refined, info = refine_grasp(cal.frames, grasp, report)
    assert info["folded"] == shots_n and refined.n_samples == N_LEARN + shots_n
