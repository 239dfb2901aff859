# The grasp learned from several picks and refined by target practice, against the sim dispenser's truth.
from __future__ import annotations

import math

import numpy as np
import pytest
from calibration_rig import FAST, Cell

from appliance.calibration.fit import fit
from appliance.calibration.procedure import (
    FOLD_OUTLIER_MM,
    LEARN_SPACING_MM,
    PracticeShot,
    ProcedureError,
    TargetPracticeReport,
    clear_of_shots,
    learn_component_grasp,
    practice_samples,
    refine_grasp,
    target_practice,
    wait_standstill,
)
from appliance.frames import (
    ComponentGrasp,
    Frames,
    FramesError,
    GraspSample,
    ToolPose,
    average_grasp,
    fold_samples,
    grasp_sample,
    place_pose,
    wrap_deg,
)

TPM = 40.0
LEARN_TOOL_XY = (-420.0, 450.0)
LEARN_TOOL_YAW_DEG = 30.0
SHOTS = [(-470.0, 420.0, 0.0), (-380.0, 480.0, 40.0), (-430.0, 400.0, -65.0)]
DISPENSER_SIGMA_XY_MM = 1.5  # the simulated cell's presentation scatter (profiles/cell_sim.toml [sim])
DISPENSER_SIGMA_THETA_DEG = 2.0


def _rot(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


def _frames() -> Frames:
    return Frames.from_matrix(_rot(180.0) @ np.diag([-1.0, 1.0]), (-700.0, 575.0), TPM)


# ---- averaging ------------------------------------------------------------------------------------------

def test_mean_in_the_tool_frame_and_spread():
    samples = [GraspSample((1.0, -2.0), 10.0), GraspSample((3.0, 0.0), 12.0), GraspSample((2.0, 2.0), 14.0)]
    g = average_grasp(samples, symmetry=1)
    assert g.ref_tool_mm == pytest.approx((2.0, 0.0))
    assert g.tool_yaw_deg == pytest.approx(12.0)
    assert g.n_samples == 3
    assert g.spread_xy_mm == pytest.approx((1.0, 2.0))  # sample standard deviations (ddof 1)
    assert g.spread_deg == pytest.approx(2.0)
    one = average_grasp(samples[:1], symmetry=1)
    assert one.spread_xy_mm is None and one.spread_deg is None and one.n_samples == 1


def test_yaw_is_averaged_on_the_circle_modulo_the_symmetry():
    across = [GraspSample((0.0, 0.0), 178.0), GraspSample((0.0, 0.0), -176.0)]
    assert wrap_deg(average_grasp(across, symmetry=1).tool_yaw_deg - 181.0) == pytest.approx(0.0, abs=1e-9)
    # Two-fold: 89 and -89 are 2 deg apart (-89 == 91), mean 90; reported near the first sample.
    two = [GraspSample((0.0, 0.0), 89.0), GraspSample((0.0, 0.0), -89.0)]
    g2 = average_grasp(two, symmetry=2)
    assert g2.tool_yaw_deg == pytest.approx(90.0)
    assert g2.spread_deg == pytest.approx(math.sqrt(2.0))
    # Circular: the yaw carries no information, the first sample's is kept and no angle spread exists.
    circ = average_grasp([GraspSample((1.0, 0.0), 5.0), GraspSample((3.0, 0.0), 60.0)], symmetry=0)
    assert circ.tool_yaw_deg == 5.0 and circ.spread_deg is None and circ.ref_tool_mm == (2.0, 0.0)
    with pytest.raises(FramesError, match="cancel"):
        average_grasp([GraspSample((0.0, 0.0), 0.0), GraspSample((0.0, 0.0), 180.0)], symmetry=1)
    with pytest.raises(FramesError, match="no samples"):
        average_grasp([], symmetry=1)


def test_fold_is_the_running_mean_over_all_samples():
    first = [GraspSample((1.0, 1.0), 0.0), GraspSample((2.0, -1.0), 2.0)]
    more = [GraspSample((4.0, 3.0), 4.0, "practice")]
    folded = fold_samples(average_grasp(first, symmetry=1), more)
    assert folded.ref_tool_mm == pytest.approx(average_grasp(first + more, symmetry=1).ref_tool_mm)
    assert folded.ref_tool_mm == pytest.approx((7.0 / 3.0, 1.0))
    assert folded.tool_yaw_deg == pytest.approx(2.0) and folded.n_samples == 3
    # A grasp given without samples (an old grasp file) counts as one sample.
    given = fold_samples(ComponentGrasp((0.0, 0.0), 10.0), [GraspSample((2.0, 0.0), 12.0)])
    assert given.ref_tool_mm == pytest.approx((1.0, 0.0)) and given.tool_yaw_deg == pytest.approx(11.0)


def test_json_keeps_samples_and_reads_old_files():
    g = average_grasp([GraspSample((1.0, -2.0), 10.0), GraspSample((3.0, 0.5), 12.0, "practice")], symmetry=2)
    doc = g.to_json()
    assert doc["samples"] == 2 and doc["spread_xy_mm"] == [pytest.approx(1.414, abs=1e-3),
                                                          pytest.approx(1.768, abs=1e-3)]
    assert ComponentGrasp.from_json(doc) == g
    old = ComponentGrasp.from_json({"ref_tool_mm": [0.5, 0.25], "tool_yaw_deg": -150.0})
    assert old == ComponentGrasp((0.5, 0.25), -150.0) and old.samples == () and old.n_samples == 1
    with pytest.raises(FramesError):
        ComponentGrasp.from_json({**doc, "sample_list": [{"ref_tool_mm": [1.0], "tool_yaw_deg": 0.0}]})


# ---- samples from known releases ------------------------------------------------------------------------

def _released(f: Frames, tool: ToolPose, hold_mm: np.ndarray, hold_deg: float, comp_yaw_robot_deg: float):
    """Truth for a release at `tool` of a part held at hold_mm / hold_deg in the tool frame: its reference
    point (robot frame) and its turn (scan frame) from how the part in the component scan lay (whose axis
    pointed comp_yaw_robot_deg in the robot frame)."""
    ref_r = np.array([tool.x_mm, tool.y_mm]) + _rot(tool.theta_deg) @ hold_mm
    turn_robot = tool.theta_deg + hold_deg - comp_yaw_robot_deg
    return (float(ref_r[0]), float(ref_r[1])), f.orientation_sign * turn_robot


def test_a_sample_reproduces_the_hold_it_came_from():
    f = _frames()
    hold_mm, hold_deg = np.array([1.2, -0.7]), 1.5
    comp_yaw = 30.0 + 0.4  # the component scan's part: laid from tool yaw 30 with its own hold of 0.4 deg
    tool = ToolPose(-400.0, 470.0, 75.0, 12_000)
    ref_r, turn = _released(f, tool, hold_mm, hold_deg, comp_yaw)
    s = grasp_sample(f, tool, ref_r, turn)
    assert s.ref_tool_mm == pytest.approx(tuple(hold_mm))
    # Laying the part "as in the component scan" takes tool yaw comp_yaw - hold_deg.
    assert wrap_deg(s.tool_yaw_deg - (comp_yaw - hold_deg)) == pytest.approx(0.0, abs=1e-9)


def _report(f: Frames, grasp: ComponentGrasp, holds: list[tuple[np.ndarray, float]], comp_yaw: float,
            symmetry: int) -> TargetPracticeReport:
    """A target practice whose shots were released by place_pose(grasp) and measured exactly (truth)."""
    shots = []
    for (x_r, y_r, theta), (hold_mm, hold_deg) in zip(SHOTS, holds, strict=True):
        count = 50_000
        x_b, y_s = f.robot_to_belt(x_r, y_r, count)
        tool = place_pose(f, grasp, (x_b, y_s), 0.0, theta, count)
        ref_r, turn = _released(f, tool, hold_mm, hold_deg, comp_yaw)
        err = math.dist(ref_r, (x_r, y_r))
        shots.append(PracticeShot((x_r, y_r), theta, ref_r, wrap_deg(turn), count, err, 0.0, 0.02, tool))
    return TargetPracticeReport(tuple(shots), symmetry)


def test_refine_folds_practice_shots_into_the_running_mean():
    f = _frames()
    comp_yaw = 30.0
    learned = average_grasp([GraspSample((0.9, -0.4), 30.0), GraspSample((-0.3, 0.8), 31.0),
                             GraspSample((0.3, 0.1), 29.0)], symmetry=2)
    holds = [(np.array([1.5, 0.5]), 2.0), (np.array([-1.0, 1.0]), -1.0), (np.array([0.4, -1.6]), 0.5)]
    report = _report(f, learned, holds, comp_yaw, symmetry=2)
    refined, info = refine_grasp(f, learned, report)
    truth = [*learned.samples, *(GraspSample(tuple(h), comp_yaw - d) for h, d in holds)]
    expect = average_grasp(truth, symmetry=2)
    assert refined.n_samples == 6 and info["folded"] == 3 and info["left_out_shots"] == []
    assert refined.ref_tool_mm == pytest.approx(expect.ref_tool_mm, abs=1e-9)
    assert wrap_deg(refined.tool_yaw_deg - expect.tool_yaw_deg) == pytest.approx(0.0, abs=1e-9)
    assert [s.source for s in refined.samples] == ["learning"] * 3 + ["practice"] * 3


def test_refine_leaves_out_mismatches_and_ignores_a_discs_turn():
    f = _frames()
    learned = average_grasp([GraspSample((0.0, 0.0), 30.0)], symmetry=0)
    holds = [(np.array([0.5, 0.0]), 40.0), (np.array([FOLD_OUTLIER_MM + 1.0, 0.0]), 0.0),
             (np.array([0.0, -0.5]), -25.0)]
    report = _report(f, learned, holds, 30.0, symmetry=0)
    more, left_out = practice_samples(f, learned, report)
    assert left_out == [2] and len(more) == 2
    # A disc's yaw samples say nothing: every one is the grasp's yaw, whatever the turn measured.
    assert all(wrap_deg(s.tool_yaw_deg - 30.0) == pytest.approx(0.0, abs=1e-9) for s in more)
    refined, info = refine_grasp(f, learned, report)
    assert refined.ref_tool_mm == pytest.approx((0.5 / 3, -0.5 / 3)) and info["left_out_shots"] == [2]
    no_tool = TargetPracticeReport(tuple(PracticeShot(s.commanded_xy_robot, 0.0, s.measured_xy_robot, 0.0,
                                                      s.count, s.error_mm, math.nan, 0.0)
                                         for s in report.shots), 0)
    same, info = refine_grasp(f, learned, no_tool)
    assert same == learned and info["folded"] == 0


# ---- the whole chain on the simulated cell, against its truth --------------------------------------------

def _true_ref_robot(cell: Cell, item, count: int) -> np.ndarray:
    """Where the sim put a part's reference point (its centroid), robot frame, at encoder count `count`."""
    mount = cell.sim.mount
    gx, gy = item.x_b_mm - count / TPM, item.y_b_mm
    return _rot(-mount.yaw_deg) @ np.array([gx - mount.gx_mm, gy - mount.gy_mm])


def _true_sample(cell: Cell, f: Frames, item, first, tool: ToolPose) -> GraspSample:
    """The grasp sample the sim's truth gives for a release at `tool` (turn relative to the first part)."""
    ref = _true_ref_robot(cell, item, tool.count)
    turn = (item.theta_deg - first.theta_deg + 90.0) % 180.0 - 90.0  # sausage slices: two-fold
    return grasp_sample(f, tool, (float(ref[0]), float(ref[1])), turn)


@pytest.mark.asyncio
async def test_learning_from_three_picks_and_refining_with_practice_on_the_sim():
    n_learn = 3
    plan = ["artificial"] * (n_learn + len(SHOTS))
    sigmas = {"sigma_xy_mm": DISPENSER_SIGMA_XY_MM, "sigma_theta_deg": DISPENSER_SIGMA_THETA_DEG}
    async with Cell(plan, **sigmas) as cell:
        f = Frames.from_mount(-700.0, 450.0, 180.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=TPM)
        uv = np.array([[300.0, 60.0], [400.0, 200.0], [500.0, 120.0]])
        cal = fit(uv, np.array([f.conveyor_to_robot(u, v) for u, v in uv]), ticks_per_mm=TPM)  # exact
        count_learn = await wait_standstill(cell.latest_sample)
        _, comp, grasp = await learn_component_grasp(
            cell.link, cell.conveyor, cell.next_scan, f, tool_xy_robot=LEARN_TOOL_XY,
            tool_theta_deg=LEARN_TOOL_YAW_DEG, latest_sample=cell.latest_sample, rearm_scanner=cell.rearm,
            samples=n_learn, clear_belt_first=False, **FAST)  # count_learn: the belt stays where it is
        learned_items = list(cell.sim.placed[-n_learn:])
        cell.clear_belt()
        report = await target_practice(cell.link, cell.conveyor, cell.next_scan, cal, comp, grasp,
                                       latest_sample=cell.latest_sample, shots=SHOTS,
                                       rearm_scanner=cell.rearm, **FAST)
        shot_items = list(cell.sim.placed[-len(SHOTS):])
        # A second round with the refined grasp, the first round's parts left on the belt (as in the daemon).
        refined, _ = refine_grasp(cal.frames, grasp, report)
        await clear_of_shots(cell.conveyor, cell.latest_sample, cal.frames, report, speed_mm_s=800.0)
        report2 = await target_practice(cell.link, cell.conveyor, cell.next_scan, cal, comp, refined,
                                        latest_sample=cell.latest_sample, shots=SHOTS,
                                        rearm_scanner=cell.rearm, **FAST)
        items2 = list(cell.sim.placed[-len(SHOTS):])
    assert comp.symmetry == 2 and grasp.n_samples == n_learn
    # The learning tools: the first at the given pose, the others LEARN_SPACING_MM apart towards the laser,
    # all released while the belt stood at count_learn.
    u0, v0 = f.robot_to_conveyor(*LEARN_TOOL_XY)
    first = learned_items[0]
    truth = []
    for k, item in enumerate(learned_items):
        x, y = LEARN_TOOL_XY if k == 0 else f.conveyor_to_robot(u0 - LEARN_SPACING_MM * k, v0)
        tool = ToolPose(float(x), float(y), LEARN_TOOL_YAW_DEG, count_learn)
        truth.append(_true_sample(cell, f, item, first, tool))
    true_mean = average_grasp(truth, symmetry=2)
    spread_true = np.array([t.ref_tool_mm for t in truth]).std(axis=0, ddof=1)
    print(f"\nlearned {grasp.to_json()}\ntruth mean {true_mean.ref_tool_mm}, spread {spread_true}")
    # The chain measures each pick to a few tenths of a mm, so the mean is the truth's mean ...
    assert math.dist(grasp.ref_tool_mm, true_mean.ref_tool_mm) < 0.6
    assert abs(wrap_deg(grasp.tool_yaw_deg - true_mean.tool_yaw_deg)) < 3.0
    # ... and the spread reported is the dispenser's (the truth's spread of these three picks).
    assert np.allclose(grasp.spread_xy_mm, spread_true, atol=0.5)
    # Target practice's shots folded in: the running mean of all six, measured against the truth's six.
    refined, info = refine_grasp(cal.frames, grasp, report)
    assert info["folded"] == len(SHOTS) and refined.n_samples == n_learn + len(SHOTS)
    truth_shots = [_true_sample(cell, f, item, first, shot.tool) for item, shot in
                   zip(shot_items, report.shots, strict=True)]
    true_all = average_grasp(truth + truth_shots, symmetry=2)
    print(f"refined {refined.ref_tool_mm}, truth mean of all {true_all.ref_tool_mm}; {info}")
    assert math.dist(refined.ref_tool_mm, true_all.ref_tool_mm) < 0.6
    assert abs(wrap_deg(refined.tool_yaw_deg - true_all.tool_yaw_deg)) < 3.0
    # The second round measured its own parts, not the first round's: what it reports is the truth.
    for shot, item in zip(report2.shots, items2, strict=True):
        assert math.dist(shot.measured_xy_robot, _true_ref_robot(cell, item, shot.count)) < 0.8


@pytest.mark.asyncio
async def test_learning_refuses_bad_sample_counts():
    with pytest.raises(ProcedureError, match="samples must be"):
        await learn_component_grasp(None, None, None, _frames(), tool_xy_robot=(0.0, 0.0), tool_theta_deg=0.0,
                                    latest_sample=lambda: None, samples=0)
    with pytest.raises(ProcedureError, match="spacing_mm"):
        await learn_component_grasp(None, None, None, _frames(), tool_xy_robot=(0.0, 0.0), tool_theta_deg=0.0,
                                    latest_sample=lambda: None, samples=2, spacing_mm=10.0)
