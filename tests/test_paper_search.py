# The paper's two-stage search, faithfully: known poses, its reach, resizing, counting, and every refusal.
from __future__ import annotations

import math

import numpy as np
import pytest
from matching_shapes import PITCH_MM, _errors, component, draw, true_ref_xy

from appliance.errors import MatchError
from appliance.matching import api, kernels, paper_search
from appliance.matching.model import build_problem


@pytest.mark.parametrize("theta", [-77.0, -62.0, -20.0, 0.0, 33.0, 71.0, 84.0])
def test_unique_shape_within_the_papers_reach_is_found_to_a_pixel_and_a_degree(theta):
    rng = np.random.default_rng(21)
    comp, origin = component("unique", 1, rng)
    x, y = 27.0 + rng.uniform(-1, 1), 27.0 + rng.uniform(-1, 1)
    r = api.match(comp, draw("unique", x, y, theta), method="paper")
    pos, rot = _errors(r, true_ref_xy(comp, origin, x, y, theta), theta, 1)
    assert r.method == "paper"
    # One-pixel moves and a 1-degree finest rotation step: two pixels is the method's precision.
    assert pos <= 2.0 * PITCH_MM
    assert rot <= 1.5


def test_global_stage_spans_minus_90_to_90_only_and_a_prior_recentres_it():
    # A hole turned 175 degrees lies beyond the global stage (+-90) plus the binary search (+-40): the
    # paper's search settles elsewhere. Given the taught orientation as a prior it finds it.
    rng = np.random.default_rng(22)
    comp, origin = component("unique", 1, rng)
    x, y = 27.3, 26.9
    hole = draw("unique", x, y, 175.0)
    truth = true_ref_xy(comp, origin, x, y, 175.0)
    _, rot_blind = _errors(api.match(comp, hole, method="paper"), truth, 175.0, 1)
    assert rot_blind > 30.0
    pos, rot = _errors(api.match(comp, hole, method="paper", theta0_deg=180.0), truth, 175.0, 1)
    assert pos <= PITCH_MM and rot <= 1.5


def test_reported_residual_is_the_exact_mismatch_at_the_reported_pose():
    rng = np.random.default_rng(23)
    comp, _ = component("unique", 1, rng)
    hole = draw("unique", 26.0, 28.0, 40.0) ^ (rng.random((110, 110)) < 0.01)
    prob = build_problem(comp, hole, None, api.DEFAULT_MAX_SCALE_CHANGE)
    r = paper_search.search(prob)
    t_i, t_j = r.x_mm / PITCH_MM - prob.off_i, r.y_mm / PITCH_MM - prob.off_j
    exact = kernels.mismatch_count(prob.comp, prob.cref_i, prob.cref_j, math.radians(r.theta_deg), r.scale,
                                   t_i, t_j, prob.hole, prob.hole_area, kernels.NO_UNKNOWN)
    assert r.residual_px == exact
    assert r.residual_frac == pytest.approx(exact / prob.hole_area)
    # Five global rotations, then at least one pass of four moves, five rotation pairs and two resizes.
    assert r.evaluations >= 5 + 4 + 10 + 2
    assert r.extra["passes"] >= 1


def test_translation_moves_are_whole_pixels_from_the_centroid():
    rng = np.random.default_rng(24)
    comp, _ = component("unique", 1, rng)
    hole = draw("unique", 27.0, 27.0, 10.0)
    hole[:, 70:] = False  # cut off part of the hole: its centroid moves, the search walks back
    prob = build_problem(comp, hole, None, api.DEFAULT_MAX_SCALE_CHANGE)
    r = paper_search.search(prob)
    di = r.x_mm / PITCH_MM - prob.off_i - prob.hole_ci
    dj = r.y_mm / PITCH_MM - prob.off_j - prob.hole_cj
    assert di == pytest.approx(round(di), abs=1e-9)
    assert dj == pytest.approx(round(dj), abs=1e-9)
    assert abs(di) + abs(dj) >= 1


@pytest.mark.parametrize("scale", [0.92, 1.08])
def test_resizing_one_pixel_at_a_time_follows_the_hole_size(scale):
    rng = np.random.default_rng(25)
    comp, origin = component("unique", 1, rng)
    x, y, theta = 27.0, 27.0, 20.0
    r = api.match(comp, draw("unique", x, y, theta, scale=scale), method="paper")
    prob = build_problem(comp, np.ones((2, 2), bool), None, api.DEFAULT_MAX_SCALE_CHANGE)
    step = 1.0 / prob.comp_size_px
    # Whole steps of one pixel of the component's size, ending within two steps of the truth.
    n_steps = (r.scale - 1.0) / step
    assert n_steps == pytest.approx(round(n_steps), abs=1e-6)
    assert abs(r.scale - scale) <= 2 * step
    pos, rot = _errors(r, true_ref_xy(comp, origin, x, y, theta, scale), theta, 1)
    assert pos <= 1.5 * PITCH_MM and rot <= 2.0


def test_symmetric_components_compare_modulo_their_order():
    rng = np.random.default_rng(26)
    comp, origin = component("ellipse", 2, rng)
    for theta in (-150.0, 100.0, 35.0):
        x, y = 27.0 + rng.uniform(-1, 1), 27.0 + rng.uniform(-1, 1)
        r = api.match(comp, draw("ellipse", x, y, theta), method="paper")
        assert -90.0 < r.theta_deg <= 90.0
        pos, rot = _errors(r, true_ref_xy(comp, origin, x, y, theta), theta, 2)
        assert pos <= PITCH_MM and rot <= 1.5
    disc, _ = component("disc", 0, rng)
    r = api.match(disc, draw("disc", 27.0, 26.0, 0.0), method="paper")
    assert r.theta_deg == 0.0
    assert math.hypot(r.x_mm - 27.0, r.y_mm - 26.0) <= PITCH_MM


def _comp():
    return api.ComponentModel.from_mask(draw("disc", 20.0, 20.0, 0.0, shape=(80, 80)), PITCH_MM, symmetry=0)


@pytest.mark.parametrize("method", api.METHODS)
def test_refusals_name_the_problem(method):
    comp = _comp()
    hole = draw("disc", 27.0, 27.0, 0.0)
    with pytest.raises(MatchError, match="hole is empty"):
        api.match(comp, np.zeros((50, 50), bool), method=method)
    empty = api.ComponentModel(mask=np.zeros((10, 10), bool), pitch_mm=PITCH_MM, ref_xy_mm=(1.0, 1.0))
    with pytest.raises(MatchError, match="component mask is empty"):
        api.match(empty, hole, method=method)
    with pytest.raises(MatchError, match="pitch mismatch"):
        api.match(comp, hole, method=method, hole_pitch_mm=0.4)
    with pytest.raises(MatchError, match="2-D"):
        api.match(comp, np.ones(10, bool), method=method)
    with pytest.raises(MatchError, match="max_scale_change"):
        api.match(comp, hole, method=method, max_scale_change=0.9)
    with pytest.raises(MatchError, match="theta0_deg"):
        api.match(comp, hole, method=method, theta0_deg=float("nan"))


def test_unknown_method_and_bad_models_are_refused():
    comp = _comp()
    hole = draw("disc", 27.0, 27.0, 0.0)
    with pytest.raises(MatchError, match="unknown match method 'genetic'"):
        api.match(comp, hole, method="genetic")
    bad_pitch = api.ComponentModel(mask=comp.mask, pitch_mm=0.0, ref_xy_mm=comp.ref_xy_mm)
    with pytest.raises(MatchError, match="pitch_mm must be positive"):
        api.match(bad_pitch, hole)
    bad_sym = api.ComponentModel(mask=comp.mask, pitch_mm=PITCH_MM, ref_xy_mm=comp.ref_xy_mm, symmetry=-1)
    with pytest.raises(MatchError, match="symmetry"):
        api.match(bad_sym, hole)
    with pytest.raises(MatchError, match="non-empty"):
        api.ComponentModel.from_mask(np.zeros((4, 4), bool), PITCH_MM)
