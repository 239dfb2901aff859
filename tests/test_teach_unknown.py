# Pixels the teaching scans did not see: left out of the taught fit and of every plan's match.
from __future__ import annotations

import math

import numpy as np
import pytest
import teaching_synth as ts
from teaching_synth import Component, Pose

from appliance.teaching import teach as teach_mod
from appliance.teaching.geometry import mask_centroid_mm
from appliance.teaching.planner import Planner
from appliance.teaching.teach import teach, unseen_near

PART = Component("tear", 15.0, 10.0, 4.0)   # one orientation only
LOCAL = (4.0, -3.0, 30.0)                   # on the bread
BREAD_POSE = Pose(100.0, 105.0, 5.0)
KIND_POSE = Pose(70.0, 80.0, 0.0)
NEW_POSE = Pose(97.0, 108.0, -20.0)
HIDDEN_MM = 9.0                             # the strip of the part the stage scan does not see


def _truth_xy(pose: Pose) -> tuple[float, float]:
    (c, p), = ts.placed_on(pose, [(PART, LOCAL)])
    ideal = ts.render(ts.SCAN_MM, 0.1, 0.1, substrate=None, substrate_pose=None, components=[(c, p)],
                      supersample=1).range_mm > 0
    x, y = mask_centroid_mm(ideal, 0.1)
    return float(x), float(y)


def _scans():
    bare = ts.raw_scan(BREAD_POSE, [], 201)
    stage = ts.raw_scan(BREAD_POSE, ts.placed_on(BREAD_POSE, [(PART, LOCAL)]), 202)
    # A wall's shadow: the stage scan misses the part's far end (and the bread beside it) in x.
    x_mm, y_mm = _truth_xy(BREAD_POSE)
    rows = np.arange(stage.range_mm.shape[0]) * stage.x_pitch_mm
    cols = np.arange(stage.range_mm.shape[1]) * stage.y_pitch_mm
    box = (rows[:, None] > x_mm + 14.0 - HIDDEN_MM) & (rows[:, None] < x_mm + 24.0) \
        & (np.abs(cols[None, :] - y_mm) < 22.0)
    stage.range_mm[box] = np.nan
    comp = ts.render((150.0, 160.0), ts.X_PITCH_MM, ts.Y_PITCH_MM, substrate=None, substrate_pose=None,
                     components=[(PART, KIND_POSE)], noise_mm=0.15, shadows=True, seed=203)
    new = ts.raw_scan(NEW_POSE, [], 204)
    return bare, stage, comp, new


@pytest.fixture(scope="module")
def scans():
    return _scans()


def _errors(scans) -> tuple[float, float, np.ndarray | None]:
    bare, stage, comp, new = scans
    t = teach("part", bare, [stage], comp)
    st = t.stages[0]
    x0, y0 = st.x_mm + t.substrate_origin_mm[0], st.y_mm + t.substrate_origin_mm[1]
    taught_err = math.hypot(x0 - _truth_xy(BREAD_POSE)[0], y0 - _truth_xy(BREAD_POSE)[1])
    p = Planner(t, edge_margin=None).plan(new).placements[0]
    plan_err = math.hypot(p.x_mm - _truth_xy(NEW_POSE)[0], p.y_mm - _truth_xy(NEW_POSE)[1])
    return taught_err, plan_err, st.unknown


def test_unseen_near_is_the_missing_pixels_within_reach_of_the_hole_and_not_the_hole():
    diff = np.zeros((40, 40), np.float32)
    diff[:, 30:] = np.nan
    diff[2, 2] = np.nan
    hole = np.zeros((40, 40), bool)
    hole[15:25, 22:32] = True
    got = unseen_near(diff, hole, 5)
    assert got[20, 34] and not got[20, 30] and not got[2, 2] and not got[20, 38]
    assert not (got & hole).any() and not (got & np.isfinite(diff)).any()


def test_a_hidden_strip_of_the_part_is_left_out_of_teaching_and_planning(scans):
    taught_err, plan_err, unknown = _errors(scans)
    assert unknown is not None and unknown.sum() * 0.25 > 50.0   # mm^2 of the strip near the part
    assert taught_err < 0.5 and plan_err < 0.8, (taught_err, plan_err)


def test_without_the_unseen_pixels_the_hidden_strip_pulls_the_part_off(scans, monkeypatch):
    monkeypatch.setattr(teach_mod, "unseen_near", lambda diff, hole, reach: np.zeros(hole.shape, bool))
    taught_err, plan_err, _ = _errors(scans)
    assert taught_err > 1.0 and plan_err > 1.0, (taught_err, plan_err)


def test_the_planner_leaves_out_the_taught_unseen_pixels(scans):
    from dataclasses import replace

    bare, stage, comp, new = scans
    t = teach("part", bare, [stage], comp)
    blind = replace(t, stages=(replace(t.stages[0], unknown=None),))
    truth = _truth_xy(NEW_POSE)
    errs = [math.hypot(p.x_mm - truth[0], p.y_mm - truth[1])
            for p in (Planner(x, edge_margin=None).plan(new).placements[0] for x in (t, blind))]
    assert errs[0] < 0.8 and errs[1] > 1.0, errs
