# A one-fold component's half-turn: decided by its heights at teaching, kept from the template when planning.
from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.matching.api import ComponentModel, MatchResult, angle_error_deg
from appliance.teaching.geometry import warp_heights, wrap_deg
from appliance.teaching.half_turn import (
    HALF_TURN_TIE,
    component_pose,
    decide_half_turn,
    keep_taught_half,
    taught_ambiguous,
)

PITCH_MM = 0.5


def _leaf_scan(stalk_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A component scan: an ellipse 34 x 20 mm (its outline the same turned half a turn), 2 mm thick, with
    ``stalk_mm`` more at its +x end; and its footprint."""
    ii, jj = np.mgrid[0:120, 0:120] * PITCH_MM
    u, v = ii - 30.0, jj - 30.0
    fp = (u / 17.0) ** 2 + (v / 10.0) ** 2 <= 1.0
    h = np.where(fp, 2.0 + stalk_mm * np.clip(u / 17.0, 0.0, 1.0), 0.0).astype(np.float32)
    return h, fp


def _scene(h: np.ndarray, fp: np.ndarray, theta_deg: float):
    """The leaf placed turned by ``theta_deg`` with its centroid at (40, 45) mm: hole, difference surface."""
    pose = component_pose((30.0, 30.0), 40.0, 45.0, theta_deg)
    diff = warp_heights(h, pose, (180, 180), PITCH_MM)
    hole = warp_heights(fp.astype(np.float32), pose, (180, 180), PITCH_MM) >= 0.5
    noise = np.random.default_rng(int(theta_deg) % 97).normal(0.0, 0.1, diff.shape)
    return hole, (np.nan_to_num(diff, nan=0.0) + noise).astype(np.float32)


def _model(fp: np.ndarray) -> tuple[ComponentModel, tuple[float, float]]:
    rows = np.flatnonzero(fp.any(axis=1))
    cols = np.flatnonzero(fp.any(axis=0))
    mask = fp[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    origin = (rows[0] * PITCH_MM, cols[0] * PITCH_MM)
    ref = (30.0 - origin[0], 30.0 - origin[1])
    return ComponentModel(mask=mask, pitch_mm=PITCH_MM, ref_xy_mm=ref, symmetry=1,
                          area_px=int(np.count_nonzero(mask))), (30.0, 30.0)


def _fit(theta_deg: float) -> MatchResult:
    return MatchResult(x_mm=40.0, y_mm=45.0, theta_deg=theta_deg, scale=1.0, residual_px=0, residual_frac=0.0,
                       evaluations=0, method="improved", elapsed_s=0.0)


@pytest.mark.parametrize("true_deg", [30.0, -120.0])
def test_the_heights_turn_an_outline_fit_taken_half_a_turn_wrong(true_deg):
    h, fp = _leaf_scan(stalk_mm=1.5)
    hole, diff = _scene(h, fp, true_deg)
    model, ref_scan = _model(fp)
    wrong = _fit(wrap_deg(true_deg + 180.0))
    res, turn = decide_half_turn(model, wrong, hole, diff, h, np.zeros(2), ref_scan, PITCH_MM)
    assert angle_error_deg(res.theta_deg, true_deg, 1) < 0.01, res
    assert (res.x_mm, res.y_mm) == (40.0, 45.0)
    assert turn.decided_by == "heights" and not turn.ambiguous, turn
    assert turn.alternative_mm > (1.0 + HALF_TURN_TIE) * turn.taken_mm
    assert turn.to_json()["candidates"] == 1
    # The right turn given is kept.
    res, turn = decide_half_turn(model, _fit(true_deg), hole, diff, h, np.zeros(2), ref_scan, PITCH_MM)
    assert angle_error_deg(res.theta_deg, true_deg, 1) < 0.01 and not turn.ambiguous


def test_heights_the_same_either_way_leave_the_turn_ambiguous_and_say_so():
    h, fp = _leaf_scan(stalk_mm=0.0)
    hole, diff = _scene(h, fp, 30.0)
    model, ref_scan = _model(fp)
    _, turn = decide_half_turn(model, _fit(-150.0), hole, diff, h, np.zeros(2), ref_scan, PITCH_MM)
    assert turn.ambiguous and turn.to_json()["candidates"] == 2, turn
    assert sorted(round(abs(a)) for a in (turn.taken_deg, turn.alternative_deg)) == [30, 150]


def test_a_plan_keeps_the_taught_half_and_reports_the_turn_it_undid():
    _, fp = _leaf_scan(stalk_mm=0.0)
    model, _ = _model(fp)
    hole, _ = _scene(*_leaf_scan(0.0), 30.0)
    # The outline's fit 2 degrees off the leaf's other half: turned back, then polished on the taught half.
    res, turn = keep_taught_half(model, _fit(-148.0), 28.0, hole, None, PITCH_MM)
    assert angle_error_deg(res.theta_deg, 30.0, 1) < 0.5, res
    assert turn is not None and turn.decided_by == "taught" and turn.alternative_deg == -148.0
    assert res.residual_px < 0.02 * np.count_nonzero(hole)  # the exact mismatch at the turn taken
    # A fit on the taught half stands, silently unless teaching found the half-turn ambiguous.
    res, turn = keep_taught_half(model, _fit(33.0), 28.0, hole, None, PITCH_MM)
    assert res.theta_deg == 33.0 and turn is None
    res, turn = keep_taught_half(model, _fit(33.0), 28.0, hole, None, PITCH_MM, ambiguous=True)
    assert res.theta_deg == 33.0 and turn.ambiguous and turn.to_json()["candidates"] == 2
    assert taught_ambiguous({"half_turns": {"2": turn.to_json()}}, 2)
    assert not taught_ambiguous({"half_turns": {"2": turn.to_json()}}, 1) and not taught_ambiguous({}, 1)


def test_hex_cracker_leaf_taught_and_planned_on_the_half_turn_it_lay():
    """The zoo's basil leaf: stage 4's outline fits best turned half a turn; teaching takes the turn the
    heights show, and a plan whose outline fit takes the other half keeps the taught one."""
    zoo_bench = pytest.importorskip("firmware_io.sim.bench.zoo")
    from appliance.teaching.planner import Planner
    from appliance.teaching.teach import teach
    from firmware_io.sim.plant import zoo

    case = zoo.make_case("hex_cracker_basil", "artificial", 0, 3)
    fam = case.family
    shots = [zoo_bench.scan_scene(case.teach_scene(k), k) for k in range(len(fam.parts) + 1)]
    kind = fam.kinds[0]
    comp = zoo_bench.scan_scene([(case.component_items[kind], *case.component_poses[kind])], 100).scan
    template = teach("basil", shots[0].scan, [s.scan for s in shots[1:]], comp)
    comp_theta = case.component_poses[kind][2]
    for k, st in enumerate(template.stages):
        truth = case.teach_poses[0][2] + case.layout[k][2]
        assert abs(wrap_deg(comp_theta + st.theta_deg - truth)) < 3.0, (k + 1, st.theta_deg)
    assert set(template.source["half_turns"]) == {"1", "2", "3", "4"}
    shot = zoo_bench.scan_scene(case.arrival_scene(2), 202)
    plan = Planner(template).plan(shot.scan)
    for st, p in zip(template.stages, plan.placements, strict=True):
        turn = wrap_deg(p.theta_deg - st.theta_deg - plan.morph.theta_deg)
        assert abs(turn) < 3.0, (p.stage, turn, p.turn)
    kept = [p for p in plan.placements if p.turn is not None and p.turn.decided_by == "taught"]
    assert kept and all(math.isfinite(p.theta_deg) for p in kept)
    assert kept[0].to_json()["orientation"]["decided_by"] == "taught"


def test_half_turn_pose_is_the_matchers_convention():
    """component_pose puts the reference point at (x, y) turned ccw by theta, as MatchResult reads."""
    pose = component_pose((1.0, 2.0), 10.0, 20.0, 90.0)
    assert np.allclose(pose.apply([1.0, 2.0]), [10.0, 20.0])
    assert np.allclose(pose.apply([2.0, 2.0]), [10.0, 21.0])
