# Range-image filters against known truth: median, spikes, islands, shadow gaps, the full chain.
from __future__ import annotations

import warnings

import numpy as np
import pytest

from appliance.errors import ImagingError
from appliance.imaging.filters import (
    FilterParams,
    fill_gaps_x,
    filter_scan,
    median_nan,
    remove_islands,
    remove_spikes,
)


def _brute_median(img: np.ndarray, r: int) -> np.ndarray:
    nr, nc = img.shape
    out = np.full_like(img, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for i in range(nr):
            for j in range(nc):
                if np.isfinite(img[i, j]):
                    w = img[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1]
                    out[i, j] = np.nanmedian(w)
    return out


@pytest.mark.parametrize("size", [3, 5])
def test_median_matches_a_brute_force_nan_median(size):
    rng = np.random.default_rng(1)
    img = rng.normal(5, 2, (40, 37)).astype(np.float32)
    img[rng.random(img.shape) < 0.2] = np.nan
    img[10:14, 5:20] = np.nan  # a hole
    got = median_nan(img, size)
    want = _brute_median(img, size // 2)
    assert np.array_equal(np.isnan(got), np.isnan(img))  # holes stay holes
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5, equal_nan=True)


def test_median_fast_path_on_full_data():
    rng = np.random.default_rng(2)
    img = rng.normal(0, 1, (30, 50)).astype(np.float32)
    np.testing.assert_allclose(median_nan(img, 3), _brute_median(img, 1), atol=1e-6)


def test_spikes_and_isolated_returns_are_removed_and_nothing_else():
    rng = np.random.default_rng(3)
    img = (10.0 + rng.normal(0, 0.2, (60, 60))).astype(np.float32)
    spikes = [(10, 10), (20, 33), (40, 7), (55, 50)]
    for i, j in spikes:
        img[i, j] += 8.0 if i % 20 else -9.0
    img[30:40, 30:40] = np.nan
    img[35, 35] = 3.0  # a stray return alone inside a hole
    out = remove_spikes(img, spike_mm=2.5, min_neighbours=2)
    for i, j in spikes:
        assert np.isnan(out[i, j])
    assert np.isnan(out[35, 35])
    changed = np.isnan(out) & ~np.isnan(img)
    assert changed.sum() == len(spikes) + 1


def test_small_islands_go_big_regions_stay():
    img = np.full((50, 50), np.nan, np.float32)
    img[2:4, 2:5] = 1.0  # 6 px: an island
    img[10, 10] = 1.0
    img[11, 11] = 1.0  # 2 px, diagonal: one 8-connected island
    img[20:23, 20:23] = 1.0  # 9 px: kept
    img[30:50, 0:50] = 0.0  # the belt: kept
    out = remove_islands(img, 6)
    assert np.isnan(out[2:4, 2:5]).all() and np.isnan(out[10, 10]) and np.isnan(out[11, 11])
    assert np.isfinite(out[20:23, 20:23]).all() and np.isfinite(out[30:, :]).all()
    assert np.isfinite(img[2, 2])  # input untouched


def test_shadow_gaps_fill_with_the_lower_side_and_smooth_gaps_interpolate():
    img = np.zeros((60, 4), np.float32)
    img[10:30, :] = 12.0  # a slab
    img[30:46, 0] = np.nan  # 8 mm shadow behind it at 0.5 mm pitch: fill with belt level
    img[5:10, 1] = np.nan  # shadow in front of it, other side
    ramp = np.linspace(0, 5.9, 60).astype(np.float32)
    img[:, 2] = ramp
    img[20:30, 2] = np.nan  # smooth surface: linear
    img[10:50, 3] = np.nan  # 20 mm: too long, stays
    out = fill_gaps_x(img, 0.5, max_gap_mm=12.0, step_mm=1.5)
    assert (out[30:46, 0] == 0.0).all()
    assert (out[5:10, 1] == 0.0).all()
    np.testing.assert_allclose(out[20:30, 2], ramp[20:30], atol=1e-5)
    assert np.isnan(out[10:50, 3]).all()
    top = np.zeros((10, 1), np.float32)
    top[:4] = np.nan  # touching the border: not bounded, stays
    assert np.isnan(fill_gaps_x(top, 0.5, 12.0, 1.5)[:4]).all()


def _box_scene(rng):
    """A 12 mm box on the belt at 0.5 x 1.4 mm pitch with its true surface, then what a camera sees."""
    nr, nc = 200, 120
    truth = np.zeros((nr, nc), np.float32)
    truth[60:140, 30:90] = 12.0
    truth[90:110, 50:70] += 5.0  # a cucumber on the bread
    seen = truth + rng.normal(0, 0.15, truth.shape).astype(np.float32)
    seen[140:157, 30:90] = np.nan  # shadow behind the box (8.5 mm)
    seen[110:114, 50:70] = np.nan  # shadow behind the cucumber on the bread
    flips = rng.random(truth.shape) < 0.003
    seen[flips] += rng.choice([-1, 1], flips.sum()) * rng.uniform(4, 10, flips.sum())  # speckle
    seen[(rng.random(truth.shape) < 0.01)] = np.nan  # missing returns
    seen[160:195, 100:115] = np.nan  # a big hole (17.5 mm along x): must stay a hole
    return truth, seen


def test_full_chain_restores_the_surface_within_noise():
    rng = np.random.default_rng(4)
    truth, seen = _box_scene(rng)
    out = filter_scan(seen, 0.5, FilterParams())
    hole = np.zeros_like(truth, bool)
    hole[160:195, 100:115] = True
    assert np.isnan(out[hole]).all()
    valid = np.isfinite(out)
    assert valid[~hole].mean() > 0.995
    # away from the edges (where a 3x3 median rounds corners) the error is below the noise
    edges = np.zeros_like(hole)
    for sl in ((slice(58, 62), slice(28, 92)), (slice(138, 142), slice(28, 92)),
               (slice(58, 142), slice(28, 32)), (slice(58, 142), slice(88, 92)),
               (slice(88, 112), slice(48, 72))):
        edges[sl] = True
    err = (out - truth)[valid & ~edges]
    assert np.sqrt(np.mean(err**2)) < 0.15
    assert np.abs(err).max() < 1.5
    # the shadows were filled with the lower surface
    assert np.abs(out[142:156, 33:87]).max() < 0.5
    assert np.abs(out[111:113, 53:67] - 12.0).max() < 0.5


def test_bad_inputs_are_refused():
    with pytest.raises(ImagingError, match="2-D"):
        median_nan(np.zeros(5, np.float32))
    with pytest.raises(ImagingError, match="median_size"):
        FilterParams(median_size=4)
    with pytest.raises(ImagingError, match="max_gap_mm"):
        FilterParams(max_gap_mm=float("nan"))
