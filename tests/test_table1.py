# Table 1 scoring rules on hand-made rasters: every score 0-8, every tie rule, dropped, errors, thresholds.
from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.inspection.table1 import (
    DEFAULT_THRESHOLDS,
    STATUS_DROPPED,
    STATUS_MISSING,
    ScoreResult,
    ScoringError,
    Table1Thresholds,
    mask_errors,
    score_component,
    summarise,
)

PITCH = 0.25                       # mm per pixel
N = 720                            # 180 x 180 mm raster
X = (np.arange(N) * PITCH)[:, None]
Y = (np.arange(N) * PITCH)[None, :]
R = 17.5                           # a 35 mm disc, like the artificial cucumber slice
SUB = (X >= 30) & (X <= 130) & (Y >= 30) & (Y <= 130)   # a 100 mm square substrate


def disc(x, y, r=R):
    return (X - x) ** 2 + (Y - y) ** 2 <= r * r


def rect(x, y, length, width, theta_deg=0.0):
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    u = (X - x) * c + (Y - y) * s
    v = -(X - x) * s + (Y - y) * c
    return (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2)


def score_disc(x, y, tx, ty, others=(), **kw):
    return score_component(disc(x, y), disc(tx, ty), SUB, list(others), pitch_mm=PITCH, **kw)


# ---- every score --------------------------------------------------------------------------------------


def test_8_visually_perfect_at_the_target():
    r = score_disc(80, 80, 80, 80)
    assert r.score == 8 and r.pos_err_mm < 0.05 and r.on_target_frac == 1.0
    assert r.reasons[0].startswith("visually perfect")


def test_8_allows_sub_millimetre_error():
    assert score_disc(80.75, 80, 80, 80).score == 8


def test_7_very_good_match_2mm_off():
    r = score_disc(82, 80, 80, 80)
    assert r.score == 7 and abs(r.pos_err_mm - 2.0) < 0.05


def test_6_noticeably_off_target_4mm():
    assert score_disc(84, 80, 80, 80).score == 6


def test_5_more_than_half_on_target_but_visibly_off():
    r = score_disc(86, 80, 80, 80)
    assert r.score == 5 and r.on_target_frac > 0.5


def test_4_less_than_half_on_target():
    r = score_disc(105, 80, 80, 80)
    assert r.score == 4 and 0.0 < r.on_target_frac < 0.5 and r.crossing_frac == 0.0


def test_3_fully_on_substrate_none_on_target():
    r = score_disc(100, 100, 60, 60)
    assert r.score == 3 and r.on_target_frac == 0.0 and r.on_substrate_frac == 1.0


def test_2_more_than_half_on_substrate():
    # centre 5 mm inside the edge: about a third hangs over
    r = score_disc(125, 80, 105, 80)
    assert r.score == 2 and 0.5 < r.on_substrate_frac < 1.0


def test_1_less_than_half_on_substrate():
    r = score_disc(135, 80, 105, 80)
    assert r.score == 1 and 0.0 < r.on_substrate_frac < 0.5


def test_0_completely_off_substrate():
    r = score_disc(150, 80, 105, 80)
    assert r.score == 0 and r.on_substrate_frac == 0.0
    assert r.reasons[0].startswith("completely off")


def test_6_slightly_over_the_edge_without_target_error():
    # a 2 mm overhang, 2 mm off target (a 7 by the target alone)
    r = score_disc(114.5, 80, 112.5, 80)
    assert 0.01 < r.crossing_frac <= 0.05
    assert r.score == 6 and "over the substrate edge" in r.reasons[0]


def test_6_small_overlap_with_another_component():
    # neighbour 0.5 mm beyond the target's rim; the component is 2.5 mm off towards it
    neighbour = disc(95.5, 80)
    r = score_disc(62.5, 80, 60, 80, others=[neighbour])
    assert 0.01 < r.overlap_frac <= 0.10
    assert r.score == 6 and "small overlap" in r.reasons[0]


def test_5_large_overlap_with_another_component():
    target = rect(80, 80, 40, 10)
    comp = rect(80, 82, 40, 10)                     # 2 mm off: a 7 by the target alone
    neighbour = rect(80, 90, 40, 10)                # from y = 85, where the target ends
    r = score_component(comp, target, SUB, [neighbour], pitch_mm=PITCH)
    assert r.overlap_frac == pytest.approx(0.2, abs=0.03)
    assert r.score == 5 and "overlaps other components" in r.reasons[0]


# ---- tie rules ----------------------------------------------------------------------------------------


def test_lower_score_wins_small_crossing_and_visibly_off_target():
    # slightly over the edge (6) and visibly off target (5): 5
    r = score_disc(114, 80, 108, 80)
    assert 0.01 < r.crossing_frac <= 0.05
    assert r.score == 5
    assert any("over the substrate edge" in s and s.endswith("[6]") for s in r.reasons)
    assert r.reasons[0].endswith("[5]")


def test_lower_score_wins_small_overlap_and_very_good_match():
    r = score_disc(62.5, 80, 60, 80, others=[disc(95.5, 80)])
    assert [s[-3:] for s in r.reasons] == ["[6]", "[7]"]


def test_crossing_the_edge_is_worse_than_the_same_displacement_inside_figure_4():
    inside = score_disc(86, 80, 80, 80)              # 6 mm off, well inside the substrate
    crossing = score_disc(118, 80, 112, 80)          # the same 6 mm, across the edge
    assert abs(inside.pos_err_mm - crossing.pos_err_mm) < 0.05
    assert inside.score == 5
    assert crossing.score <= 2 < inside.score
    assert crossing.crossing_frac > 0.05


def test_crossing_is_worse_than_none_on_target():
    # none on target (3) and over the edge: the crossing decides
    r = score_disc(120, 100, 60, 60)
    assert r.score == 2 and any(s.endswith("[3]") for s in r.reasons)


def test_crossing_and_overlap_only_count_beyond_the_targets_own():
    # taught hanging 20 % over the edge and lying on a neighbour: placed exactly there, it is perfect
    neighbour = disc(120, 100)
    r = score_disc(125, 80, 125, 80, others=[neighbour])
    assert r.on_substrate_frac < 0.9
    assert r.score == 8 and r.crossing_frac == 0.0 and r.overlap_frac == 0.0


def test_a_neighbour_landing_on_a_perfect_component_is_the_neighbours_fault():
    comp, target = disc(60, 80), disc(60, 80)
    intruder, intruder_target = disc(88, 80), disc(100, 80)
    assert score_component(comp, target, SUB, [intruder], pitch_mm=PITCH).score == 8
    r = score_component(intruder, intruder_target, SUB, [comp], pitch_mm=PITCH)
    assert r.score == 5 and r.overlap_frac > 0.10


def test_dropped_scores_0_without_masks():
    r = score_component(None, None, None, pitch_mm=PITCH, dropped=True)
    assert r.score == 0 and r.status == STATUS_DROPPED and r.pos_err_mm is None
    assert ScoreResult.missing().score == 0 and ScoreResult.missing().status == STATUS_MISSING


# ---- orientation --------------------------------------------------------------------------------------


@pytest.mark.parametrize(("turn_deg", "expected"), [(2.0, 8), (5.0, 7), (12.0, 6), (25.0, 5), (178.0, 8)])
def test_two_fold_rotation_error_from_second_moments(turn_deg, expected):
    target = rect(80, 80, 40, 12)
    comp = rect(80, 80, 40, 12, turn_deg)
    r = score_component(comp, target, SUB, [], pitch_mm=PITCH, symmetry=2)
    assert r.rot_err_deg == pytest.approx(min(turn_deg, 180 - turn_deg), abs=0.5)
    assert r.score == expected


def test_given_errors_take_precedence_over_the_masks():
    r = score_disc(80, 80, 80, 80, pos_err_mm=0.2, rot_err_deg=-20.0)
    assert r.rot_err_deg == 20.0 and r.score == 5
    assert score_disc(80, 80, 80, 80, pos_err_mm=4.0).score == 6


def test_circular_components_have_no_rotation_error():
    r = score_disc(80, 80, 80, 80, symmetry=0, rot_err_deg=40.0)
    assert r.rot_err_deg is None and r.score == 8


def test_unique_orientation_needs_a_measured_rotation():
    with pytest.raises(ScoringError, match="pass rot_err_deg"):
        score_component(rect(80, 80, 40, 12), rect(80, 80, 40, 12), SUB, [], pitch_mm=PITCH, symmetry=1)
    r = score_component(rect(80, 80, 40, 12), rect(80, 80, 40, 12), SUB, [], pitch_mm=PITCH, symmetry=1,
                        rot_err_deg=9.0)
    assert r.score == 6


def test_mask_errors_centroid_distance():
    pos, rot = mask_errors(disc(83, 84), disc(80, 80), PITCH, None)
    assert pos == pytest.approx(5.0, abs=0.05) and rot is None


# ---- bad input ----------------------------------------------------------------------------------------


def test_bad_inputs_are_refused_with_a_reason():
    with pytest.raises(ScoringError, match="empty"):
        score_component(np.zeros((N, N), bool), disc(80, 80), SUB, pitch_mm=PITCH)
    with pytest.raises(ScoringError, match="target mask is empty"):
        score_component(disc(80, 80), np.zeros((N, N), bool), SUB, pitch_mm=PITCH)
    with pytest.raises(ScoringError, match="shape"):
        score_component(disc(80, 80), disc(80, 80)[:-1], SUB, pitch_mm=PITCH)
    with pytest.raises(ScoringError, match="boolean"):
        score_component(disc(80, 80).astype(np.uint8), disc(80, 80), SUB, pitch_mm=PITCH)
    with pytest.raises(ScoringError, match="pitch_mm"):
        score_component(disc(80, 80), disc(80, 80), SUB, pitch_mm=0.0)
    with pytest.raises(ScoringError, match="perfect_pos_mm <= good_pos_mm"):
        Table1Thresholds(perfect_pos_mm=4.0)
    with pytest.raises(ScoringError, match="finite"):
        Table1Thresholds(small_overlap_frac=float("nan"))


def test_thresholds_change_the_verdict():
    loose = Table1Thresholds(perfect_pos_mm=2.5, good_pos_mm=3.0)
    assert score_disc(82, 80, 80, 80).score == 7
    assert score_disc(82, 80, 80, 80, thresholds=loose).score == 8
    assert DEFAULT_THRESHOLDS.to_json()["visible_pos_mm"] == 5.0


# ---- summary ------------------------------------------------------------------------------------------


def test_summary_counts_and_errors():
    results = [score_disc(80, 80, 80, 80), score_disc(82, 80, 80, 80), score_disc(86, 80, 80, 80),
               ScoreResult.dropped(), ScoreResult.missing(),
               score_component(rect(80, 80, 40, 12, 5.0), rect(80, 80, 40, 12), SUB, [], pitch_mm=PITCH,
                               symmetry=2)]
    s = summarise(results)
    assert s.n == 6 and s.counts == [2, 0, 0, 0, 0, 1, 0, 2, 1]
    assert s.dropped == 1 and s.missing == 1
    assert s.pos_err_max_mm == pytest.approx(6.0, abs=0.05)
    assert s.rot_err_mean_deg == pytest.approx(5.0, abs=0.5)
    assert s.fraction_at_least(6) == pytest.approx(3 / 6)
    js = s.to_json()
    assert len(js["scores"]) == 9 and js["dropped"] == 1
