# A component's footprint is cut as its hole is: a thin sheet through its outline's mid-height.
from __future__ import annotations

import numpy as np

from appliance.teaching.component import learn_component
from appliance.teaching.difference import MIN_RISE_MM, cut_threshold_mm

PITCH_MM = 0.5


def _sheet(thickness_mm: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 40 x 20 mm sheet ``thickness_mm`` thick (its edge rounded over 2 mm) with two folds 2 mm higher
    across it, on a belt with 0.05 mm noise; and its true footprint."""
    ii, jj = np.mgrid[0:160, 0:160] * PITCH_MM
    u, v = ii - 40.0, jj - 40.0
    fp = (np.abs(u) <= 20.0) & (np.abs(v) <= 10.0)
    folds = 2.0 * (np.exp(-(((u - 8.0) / 2.5) ** 2)) + np.exp(-(((u + 10.0) / 2.5) ** 2)))
    edge = np.clip(np.minimum(20.0 - np.abs(u), 10.0 - np.abs(v)) / 2.0, 0.0, 1.0)
    h = np.where(fp, (thickness_mm + folds) * edge, 0.0)
    h = h + np.random.default_rng(seed).normal(0.0, 0.05, h.shape)
    return h.astype(np.float32), fp


def test_a_thin_folded_sheet_is_learned_whole_not_only_its_folds():
    h, fp = _sheet(1.3)
    c = learn_component(h, PITCH_MM)
    true_mm2 = np.count_nonzero(fp) * PITCH_MM**2
    # Cut at MIN_RISE_MM, only the folds rose: about a third of the sheet.
    assert np.count_nonzero(h > MIN_RISE_MM) * PITCH_MM**2 < 0.5 * true_mm2
    # Cut through its rounded edge's mid-height, above the belt's noise: all but about a millimetre of rim.
    inset_mm2 = (40.0 - 2 * 1.2) * (20.0 - 2 * 1.2)
    assert inset_mm2 * 0.97 <= c.area_mm2 <= true_mm2, (c.area_mm2, inset_mm2, true_mm2)
    # The level a hole of it is cut at in a difference surface with the same noise.
    assert cut_threshold_mm(0.05, c.thickness_mm) < MIN_RISE_MM


def test_a_thick_component_is_cut_where_it_was():
    h, _ = _sheet(4.0)
    c = learn_component(h, PITCH_MM)
    cut_at_min_rise = learn_component(np.where(h > MIN_RISE_MM, h, 0.0).astype(np.float32), PITCH_MM)
    assert np.array_equal(c.mask, cut_at_min_rise.mask) and c.origin_mm == cut_at_min_rise.origin_mm
    # Cut any lower, its rounded edge would add area.
    assert np.count_nonzero(h > 0.75) > np.count_nonzero(h > MIN_RISE_MM) + 50
