# The edge margin: a planned footprint over (or near) the substrate's edge is pulled in by the smallest shift,
# one well inside is left alone, one too far out is left and reported; and the planner records what it did.
from __future__ import annotations

import math

import numpy as np
import pytest
from teaching_synth import Component, Pose, Substrate, render

from appliance.errors import MatchError
from appliance.matching.model import ComponentModel
from appliance.scanfile import Scan
from appliance.teaching import edge_margin as em
from appliance.teaching.edge_margin import EdgeMargin, EdgeMarginError, clearance_mm, fit_to_edge
from appliance.teaching.geometry import rotation_matrix
from appliance.teaching.planner import Planner
from appliance.teaching.teach import teach

PITCH = 0.5
EDGE_PX = 100                       # substrate rows 0..99: its edge is where rows 99 and 100 meet
EDGE_X_MM = (EDGE_PX - 0.5) * PITCH
GRID_MM = em.SEARCH_STEP_PX * PITCH  # resolution of the shift search
POLICY = EdgeMargin(margin_mm=1.5, max_shift_mm=5.0)


def _rect_model(len_x_mm=20.0, len_y_mm=10.0) -> ComponentModel:
    mask = np.zeros((round(len_x_mm / PITCH) + 4, round(len_y_mm / PITCH) + 4), bool)
    mask[2:-2, 2:-2] = True
    return ComponentModel.from_mask(mask, PITCH, symmetry=2)


def _half_plane(shape=(200, 200)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[:EDGE_PX, :] = True
    return m


def _quadrant(shape=(200, 200)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[:EDGE_PX, :EDGE_PX] = True
    return m


def test_outline_lies_where_pixels_meet():
    out = em.component_outline_mm(_rect_model(20.0, 10.0))
    # The reference point is the centroid: the rectangle's sides are at +-10 and +-5 mm from it.
    assert out[:, 0].min() == pytest.approx(-10.0)
    assert out[:, 0].max() == pytest.approx(10.0)
    assert out[:, 1].min() == pytest.approx(-5.0)
    assert out[:, 1].max() == pytest.approx(5.0)
    assert len(out) == 2 * (40 + 20)  # one point per boundary pixel edge


@pytest.mark.parametrize("over_mm", [1.0, 0.3, -0.7])
def test_footprint_over_or_near_the_edge_is_pulled_in_along_the_normal(over_mm):
    out = em.component_outline_mm(_rect_model())
    x = EDGE_X_MM - 10.0 + over_mm          # its +x side lies over_mm beyond the edge (negative: inside)
    fit = fit_to_edge(out, x, 50.0, 0.0, _half_plane(), PITCH, POLICY)
    assert fit.status == em.STATUS_SHIFTED
    assert fit.clearance_mm == pytest.approx(-over_mm, abs=0.01)
    need = over_mm + POLICY.margin_mm
    assert -need - GRID_MM <= fit.dx_mm <= -need + 1e-9     # the smallest shift on the search grid
    assert fit.dy_mm == pytest.approx(0.0, abs=1e-9)        # along the inward normal only
    assert POLICY.margin_mm - 0.01 <= fit.clearance_after_mm <= POLICY.margin_mm + GRID_MM
    after = clearance_mm(out, x + fit.dx_mm, 50.0, 0.0, _half_plane(), PITCH)
    assert after == pytest.approx(fit.clearance_after_mm, abs=1e-6)


def test_turned_footprint_is_pulled_in_by_its_corner():
    out = em.component_outline_mm(_rect_model())
    theta = 30.0
    # The outline's farthest point along +x at 30 deg (a corner of the pixel outline, less half a pixel edge).
    reach = float((out @ rotation_matrix(theta).T)[:, 0].max())
    x = EDGE_X_MM - reach + 0.8
    fit = fit_to_edge(out, x, 50.0, theta, _half_plane(), PITCH, POLICY)
    assert fit.status == em.STATUS_SHIFTED
    assert fit.clearance_mm == pytest.approx(-0.8, abs=0.05)
    assert fit.dx_mm == pytest.approx(-(0.8 + POLICY.margin_mm), abs=GRID_MM + 0.05)
    assert abs(fit.dy_mm) < 1e-9


def test_corner_of_the_substrate_pulls_in_along_both_edges():
    out = em.component_outline_mm(_rect_model())
    x, y = EDGE_X_MM - 10.0 + 1.0, EDGE_X_MM - 5.0 + 0.5  # 1 mm over one edge, 0.5 mm over the other
    fit = fit_to_edge(out, x, y, 0.0, _quadrant(), PITCH, POLICY)
    assert fit.status == em.STATUS_SHIFTED
    assert fit.dx_mm == pytest.approx(-2.5, abs=GRID_MM)
    assert fit.dy_mm == pytest.approx(-2.0, abs=GRID_MM)
    assert fit.shift_mm == pytest.approx(math.hypot(2.5, 2.0), abs=2 * GRID_MM)


def test_footprint_well_inside_is_not_moved():
    out = em.component_outline_mm(_rect_model())
    x = EDGE_X_MM - 10.0 - 4.0                            # 4 mm from the edge
    fit = fit_to_edge(out, x, 50.0, 0.0, _half_plane(), PITCH, POLICY)
    assert fit.status == em.STATUS_CLEAR
    assert (fit.dx_mm, fit.dy_mm) == (0.0, 0.0)
    assert fit.clearance_mm == pytest.approx(4.0, abs=0.01)
    assert fit.clearance_after_mm == fit.clearance_mm


def test_footprint_too_far_out_is_left_and_reported():
    out = em.component_outline_mm(_rect_model())
    x = EDGE_X_MM - 10.0 + 4.0            # needs 5.5 mm, more than the 5 mm bound
    fit = fit_to_edge(out, x, 50.0, 0.0, _half_plane(), PITCH, POLICY)
    assert fit.status == em.STATUS_UNRESOLVED
    assert (fit.dx_mm, fit.dy_mm) == (0.0, 0.0)
    assert fit.clearance_mm == pytest.approx(-4.0, abs=0.01)
    # ... while 0.5 mm less over the edge is within the bound
    fit = fit_to_edge(out, x - 0.5, 50.0, 0.0, _half_plane(), PITCH, POLICY)
    assert fit.status == em.STATUS_SHIFTED
    assert fit.shift_mm <= POLICY.max_shift_mm


def test_substrate_narrower_than_the_component_is_unresolved():
    out = em.component_outline_mm(_rect_model())   # 10 mm across y
    strip = np.zeros((200, 200), bool)
    strip[:, 90:110] = True                         # 10 mm wide: no room for 1.5 mm on both sides
    fit = fit_to_edge(out, 50.0, 49.75, 0.0, strip, PITCH, POLICY)
    assert fit.status == em.STATUS_UNRESOLVED


def test_footprint_beyond_the_image_counts_as_off_the_substrate():
    out = em.component_outline_mm(_rect_model())
    full = np.ones((60, 200), bool)                 # substrate to the image's edge at x = 29.75 mm
    fit = fit_to_edge(out, 29.75 - 10.0 + 1.0, 50.0, 0.0, full, PITCH, POLICY)
    assert fit.status == em.STATUS_SHIFTED
    assert fit.dx_mm == pytest.approx(-2.5, abs=GRID_MM)


def test_bad_inputs_name_what_is_wrong():
    with pytest.raises(EdgeMarginError, match="margin_mm"):
        EdgeMargin(margin_mm=-1.0)
    with pytest.raises(EdgeMarginError, match="max_shift_mm"):
        EdgeMargin(max_shift_mm=math.nan)
    out = em.component_outline_mm(_rect_model())
    with pytest.raises(EdgeMarginError, match="stage 2: the substrate footprint must be a 2-D bool"):
        fit_to_edge(out, 10.0, 10.0, 0.0, _half_plane().astype(np.uint8), PITCH, POLICY, what="stage 2")
    with pytest.raises(EdgeMarginError, match="not finite"):
        fit_to_edge(out, math.nan, 10.0, 0.0, _half_plane(), PITCH, POLICY)
    with pytest.raises(EdgeMarginError, match="outline"):
        fit_to_edge(np.zeros((0, 2)), 10.0, 10.0, 0.0, _half_plane(), PITCH, POLICY)


# ---- through the planner -------------------------------------------------------------------------------

SUB_POSE = Pose(70.0, 70.0, 0.0)
SAUSAGE = Component("ellipse", 20.0, 12.5)
# Taught with its long side 1.5 mm from the substrate's +x edge (as product B's sausages lie).
STAGE_POSE = Pose(70.0 + 48.0 - 12.5 - 3.0, 70.0, 90.0)


def _scan(components, seed, bite=None) -> Scan:
    s = render((140, 140), PITCH, PITCH, substrate=Substrate(seed=3), substrate_pose=SUB_POSE,
               components=components, noise_mm=0.05, seed=seed)
    if bite is None:
        return s
    # A bite out of the edge: a slice of another shape, which the morph (affine) cannot follow.
    h = s.range_mm.copy()
    xx = np.arange(h.shape[0])[:, None] * PITCH
    yy = np.arange(h.shape[1])[None, :] * PITCH
    bx, by, r = bite
    h[(xx - bx) ** 2 + (yy - by) ** 2 < r * r] = 0.0
    return Scan(h, PITCH, PITCH, s.meta)


@pytest.fixture(scope="module")
def near_edge_template():
    comp = render((80, 80), PITCH, PITCH, substrate=None, substrate_pose=None,
                  components=[(SAUSAGE, Pose(40.0, 40.0, 0.0))], seed=3)
    return teach("edge", _scan([], 1), [_scan([(SAUSAGE, STAGE_POSE)], 2)], comp)


def test_planner_pulls_a_placement_in_from_a_bitten_edge_and_records_it(near_edge_template):
    planner = Planner(near_edge_template, edge_margin=POLICY)
    assert planner.taught_clearance_mm[0] == pytest.approx(1.5, abs=0.5)
    bitten = _scan([], 5, bite=(70.0 + 48.0 + 15.0, 70.0, 20.0))   # the edge 5 mm nearer, beside the stage
    as_matched = Planner(near_edge_template, edge_margin=None).plan(bitten).placements[0]
    plan = planner.plan(bitten)
    p = plan.placements[0]
    assert as_matched.edge_status == em.STATUS_OFF
    assert p.edge_status == em.STATUS_SHIFTED
    assert p.edge_clearance_mm < 0.0                       # as matched it hung over the bitten edge
    assert p.edge_clearance_after_mm >= POLICY.margin_mm - 0.01
    # The shift is inward (-x here) and is exactly what separates the placement from the matched one.
    assert p.edge_dx_mm < -1.0
    assert p.x_mm == pytest.approx(as_matched.x_mm + p.edge_dx_mm, abs=1e-9)
    assert p.y_mm == pytest.approx(as_matched.y_mm + p.edge_dy_mm, abs=1e-9)
    assert p.theta_deg == as_matched.theta_deg
    assert p.edge_shift_mm == pytest.approx(-p.edge_clearance_mm + POLICY.margin_mm, abs=0.3)
    assert plan.edge_counts()[em.STATUS_SHIFTED] == 1
    j = plan.to_json()
    assert j["edge_margin"]["shifted"] == 1
    assert j["edge_margin"]["policy"]["margin_mm"] == POLICY.margin_mm
    assert j["placements"][0]["edge"]["status"] == "shifted"


def test_planner_leaves_a_placement_that_keeps_the_margin(near_edge_template):
    scan = _scan([], 6, bite=(70.0 - 48.0 - 15.0, 70.0, 20.0))   # bitten on the far side, not beside it
    planner = Planner(near_edge_template, edge_margin=EdgeMargin(margin_mm=0.5))
    p = planner.plan(scan).placements[0]
    q = Planner(near_edge_template, edge_margin=None).plan(scan).placements[0]
    assert p.edge_status == em.STATUS_CLEAR
    assert (p.x_mm, p.y_mm) == (q.x_mm, q.y_mm)
    assert p.edge_clearance_mm >= 0.5


def test_planner_leaves_a_placement_it_cannot_pull_in_far_enough(near_edge_template):
    bitten = _scan([], 7, bite=(70.0 + 48.0 + 12.0, 70.0, 20.0))   # the edge 8 mm nearer
    planner = Planner(near_edge_template, edge_margin=EdgeMargin(margin_mm=1.5, max_shift_mm=2.0))
    p = planner.plan(bitten).placements[0]
    q = Planner(near_edge_template, edge_margin=None).plan(bitten).placements[0]
    assert p.edge_status == em.STATUS_UNRESOLVED
    assert (p.x_mm, p.y_mm) == (q.x_mm, q.y_mm)
    assert p.edge_clearance_mm < -0.5


def test_a_stage_taught_over_the_edge_is_exempt():
    over = Pose(70.0 + 48.0 - 12.5 + 4.0, 70.0, 90.0)   # taught hanging 4 mm over the edge, on purpose
    comp = render((80, 80), PITCH, PITCH, substrate=None, substrate_pose=None,
                  components=[(SAUSAGE, Pose(40.0, 40.0, 0.0))], seed=3)
    template = teach("over", _scan([], 1), [_scan([(SAUSAGE, over)], 2)], comp)
    planner = Planner(template)  # the default policy
    assert planner.taught_clearance_mm[0] < -POLICY.taught_overhang_mm
    assert planner.exempt == frozenset({1})
    p = planner.plan(_scan([], 8)).placements[0]
    q = Planner(template, edge_margin=None).plan(_scan([], 8)).placements[0]
    assert p.edge_status == em.STATUS_EXEMPT
    assert (p.x_mm, p.y_mm) == (q.x_mm, q.y_mm)
    assert p.edge_clearance_mm < 0.0


def test_planner_refuses_a_policy_of_the_wrong_type(near_edge_template):
    with pytest.raises(MatchError, match="edge_margin must be an EdgeMargin"):
        Planner(near_edge_template, edge_margin=1.5)  # type: ignore[arg-type]


def _blob(shape=(160, 200)) -> np.ndarray:
    ii, jj = np.mgrid[:shape[0], :shape[1]]
    return ((ii - 70) / 55.0) ** 2 + ((jj - 110) / 80.0) ** 2 <= 1.0


def test_prepared_substrate_edge_equals_a_transform_of_every_crop():
    """SubstrateEdge skips the distance transform of a crop with no outline in it: the same crop as a
    transform of each crop, for crops on, off, across and beyond the substrate and the image border."""
    outline = em.component_outline_mm(_rect_model(8.0, 5.0))
    fp = _blob()
    edge = em.SubstrateEdge(fp)
    kinds = set()
    for x_mm, y_mm, theta in [(35.0, 55.0, 0.0), (35.0, 55.0, 33.0), (2.0, 55.0, 10.0), (75.0, 98.0, 0.0),
                              (35.0, 3.0, 80.0), (0.0, 0.0, 45.0), (-8.0, 40.0, 0.0), (79.0, 99.0, 20.0),
                              (64.0, 55.0, 0.0), (40.0, 150.0, 0.0), (500.0, 500.0, 0.0)]:
        pts = em._placed_px(outline, x_mm, y_mm, theta, PITCH)
        for reach in (3, 13, 40):
            want, wi, wj = em._crop_sdf_px(fp, pts, reach)
            got, gi, gj = edge.crop_sdf_px(pts, reach)
            assert (gi, gj) == (wi, wj) and got.dtype == want.dtype
            kind = "on" if want.min() == em.FAR_PX else "off" if want.max() == -em.FAR_PX else "across"
            kinds.add(kind)
            if kind == "across":
                # OpenCV's float32 transform varies in its last bits with the buffer's alignment, call to call
                # (two ulps of a 120-pixel distance are 1.5e-5)
                np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
            else:
                np.testing.assert_array_equal(got, want)
        for policy in (POLICY, EdgeMargin(margin_mm=0.5, max_shift_mm=3.0)):
            a = fit_to_edge(outline, x_mm, y_mm, theta, edge, PITCH, policy)
            b = fit_to_edge(outline, x_mm, y_mm, theta, fp, PITCH, policy)
            assert (a.status, a.dx_mm, a.dy_mm) == (b.status, b.dx_mm, b.dy_mm)
            assert a.clearance_mm == pytest.approx(b.clearance_mm, abs=1e-5)
            assert a.clearance_after_mm == pytest.approx(b.clearance_after_mm, abs=1e-5)
        assert clearance_mm(outline, x_mm, y_mm, theta, edge, PITCH) == \
            pytest.approx(clearance_mm(outline, x_mm, y_mm, theta, fp, PITCH), abs=1e-5)
    assert kinds == {"on", "off", "across"}   # the constant crops and the transformed ones were all tried
    with pytest.raises(EdgeMarginError, match="substrate footprint must be a 2-D bool array"):
        em.SubstrateEdge(fp.astype(np.uint8))
