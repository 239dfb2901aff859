# Matching kernels against plain numpy references on random shapes and poses.
from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.matching import kernels


def _blob(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """An irregular, non-convex component: a union of random discs."""
    ii, jj = np.mgrid[0:h, 0:w]
    m = np.zeros((h, w), dtype=bool)
    for _ in range(4):
        ci, cj = rng.uniform(0.25 * h, 0.75 * h), rng.uniform(0.25 * w, 0.75 * w)
        r = rng.uniform(0.15, 0.3) * min(h, w)
        m |= (ii - ci) ** 2 + (jj - cj) ** 2 <= r * r
    return m


def _inverse_map(shape_ij, origin, cref, theta, scale, t):
    """Component coordinates (float) of every pixel of a canvas starting at origin."""
    ii, jj = np.mgrid[0:shape_ij[0], 0:shape_ij[1]].astype(np.float64)
    dx = ii + origin[0] - t[0]
    dy = jj + origin[1] - t[1]
    c, s = math.cos(theta) / scale, math.sin(theta) / scale
    return cref[0] + c * dx + s * dy, cref[1] - s * dx + c * dy


def _nearest_ref(comp, qi, qj):
    a = np.floor(qi + 0.5).astype(np.int64)
    b = np.floor(qj + 0.5).astype(np.int64)
    ok = (a >= 0) & (a < comp.shape[0]) & (b >= 0) & (b < comp.shape[1])
    out = np.zeros(qi.shape, dtype=bool)
    out[ok] = comp[a[ok], b[ok]]
    return out


def _bilinear_ref(comp, qi, qj):
    f = comp.astype(np.float64)
    i0, j0 = np.floor(qi).astype(np.int64), np.floor(qj).astype(np.int64)
    ai, aj = qi - i0, qj - j0

    def at(i, j):
        ok = (i >= 0) & (i < f.shape[0]) & (j >= 0) & (j < f.shape[1])
        v = np.zeros(qi.shape)
        v[ok] = f[i[ok], j[ok]]
        return v

    return ((1 - ai) * (1 - aj) * at(i0, j0) + (1 - ai) * aj * at(i0, j0 + 1)
            + ai * (1 - aj) * at(i0 + 1, j0) + ai * aj * at(i0 + 1, j0 + 1))


def _canvas(comp, hole):
    margin = math.ceil(math.hypot(*comp.shape) * 1.3) + 4
    shape = (hole.shape[0] + 2 * margin, hole.shape[1] + 2 * margin)
    big_hole = np.zeros(shape, dtype=bool)
    big_hole[margin:margin + hole.shape[0], margin:margin + hole.shape[1]] = hole
    return (-margin, -margin), shape, big_hole


def _poses(rng, n, hole_shape):
    for _ in range(n):
        yield (rng.uniform(-math.pi, math.pi), rng.uniform(0.85, 1.15),
               rng.uniform(-5, hole_shape[0] + 5), rng.uniform(-5, hole_shape[1] + 5))


def test_mismatch_count_equals_numpy_reference_including_parts_outside_the_hole_image():
    rng = np.random.default_rng(3)
    for _ in range(6):
        comp = _blob(rng, int(rng.integers(12, 30)), int(rng.integers(12, 30)))
        hole = _blob(rng, int(rng.integers(20, 40)), int(rng.integers(20, 40)))
        cref = (rng.uniform(0, comp.shape[0]), rng.uniform(0, comp.shape[1]))
        origin, shape, big_hole = _canvas(comp, hole)
        for theta, scale, ti, tj in _poses(rng, 8, hole.shape):
            qi, qj = _inverse_map(shape, origin, cref, theta, scale, (ti, tj))
            ref = int(np.count_nonzero(_nearest_ref(comp, qi, qj) ^ big_hole))
            got = kernels.mismatch_count(comp, cref[0], cref[1], theta, scale, ti, tj, hole, int(hole.sum()),
                                         kernels.NO_UNKNOWN)
            assert got == ref


def test_render_nearest_matches_reference_and_counts_pixels():
    rng = np.random.default_rng(4)
    comp = _blob(rng, 25, 18)
    out = np.zeros((40, 45), dtype=bool)
    n = kernels.render_nearest(comp, 12.3, 8.7, 0.7, 1.1, 20.2, 21.9, -3, 2, out)
    qi, qj = _inverse_map(out.shape, (-3, 2), (12.3, 8.7), 0.7, 1.1, (20.2, 21.9))
    ref = _nearest_ref(comp, qi, qj)
    assert np.array_equal(out, ref)
    assert n == int(ref.sum()) > 0


def test_soft_cost_equals_squared_difference_to_bilinear_rendering():
    rng = np.random.default_rng(5)
    pad = kernels.FIELD_PAD_PX
    for _ in range(4):
        comp = _blob(rng, int(rng.integers(12, 30)), int(rng.integers(12, 30)))
        hole = _blob(rng, 35, 30)
        field = kernels.pad_field(comp, smooth=False)
        cref = (rng.uniform(0, comp.shape[0]), rng.uniform(0, comp.shape[1]))
        origin, shape, big_hole = _canvas(comp, hole)
        for theta, scale, ti, tj in _poses(rng, 5, hole.shape):
            qi, qj = _inverse_map(shape, origin, cref, theta, scale, (ti, tj))
            ref = float(np.sum((big_hole - _bilinear_ref(comp, qi, qj)) ** 2))
            got = kernels.soft_cost(field, cref[0] + pad, cref[1] + pad, theta, scale, ti, tj,
                                    hole.astype(np.float32), float(hole.sum()), kernels.NO_UNKNOWN_F)
            assert got == pytest.approx(ref, rel=1e-4, abs=1e-3)


def test_render_bilinear_matches_reference():
    rng = np.random.default_rng(6)
    comp = _blob(rng, 20, 26)
    pad = kernels.FIELD_PAD_PX
    out = np.zeros((44, 40), dtype=np.float32)
    field = kernels.pad_field(comp, smooth=False)
    s2 = kernels.render_bilinear(field, 9.4 + pad, 13.1 + pad, -2.1, 0.93, 20.5, 19.7, 0, 0, out)
    qi, qj = _inverse_map(out.shape, (0, 0), (9.4, 13.1), -2.1, 0.93, (20.5, 19.7))
    ref = _bilinear_ref(comp, qi, qj)
    np.testing.assert_allclose(out, ref, atol=1e-5)
    assert s2 == pytest.approx(float(np.sum(ref**2)), rel=1e-5)


@pytest.mark.parametrize("cross", [False, True])
def test_soft_cost_shifts_equal_soft_cost_at_each_shift(cross):
    rng = np.random.default_rng(7)
    comp = _blob(rng, 22, 17)
    hole = _blob(rng, 30, 34).astype(np.float32)
    field = kernels.pad_field(comp, smooth=False)
    pad = kernels.FIELD_PAD_PX
    radius = 2
    out = np.zeros((2 * radius + 1, 2 * radius + 1))
    args = (field, 10.2 + pad, 7.9 + pad, 0.4, 1.05)
    hole_sq = float(hole.sum())
    kernels.soft_cost_shifts(*args, 14.3, 16.6, hole, hole_sq, radius, cross, out, kernels.NO_UNKNOWN_F)
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            if cross and di != 0 and dj != 0:
                assert out[di + radius, dj + radius] == np.inf
                continue
            ref = kernels.soft_cost(*args, 14.3 + di, 16.6 + dj, hole, hole_sq, kernels.NO_UNKNOWN_F)
            assert out[di + radius, dj + radius] == pytest.approx(ref, rel=1e-5, abs=1e-3)


def test_transformed_box_contains_every_rendered_pixel():
    rng = np.random.default_rng(8)
    comp = np.ones((15, 9), dtype=bool)
    for theta, scale, ti, tj in _poses(rng, 20, (30, 30)):
        i0, i1, j0, j1 = kernels.transformed_box(15, 9, 7.0, 4.0, theta, scale, ti, tj, 0.0)
        out = np.zeros((80, 80), dtype=bool)
        kernels.render_nearest(comp, 7.0, 4.0, theta, scale, ti, tj, -25, -25, out)
        ii, jj = np.nonzero(out)
        assert ii.min() - 25 >= i0 and ii.max() - 25 <= i1
        assert jj.min() - 25 >= j0 and jj.max() - 25 <= j1


def test_block_mean_matches_reshape_mean_with_zero_outside():
    rng = np.random.default_rng(9)
    src = rng.random((10, 7)).astype(np.float32)
    out = np.zeros((4, 3), dtype=np.float32)
    kernels.block_mean(src, 3, 0, 0, out)
    padded = np.zeros((12, 9), dtype=np.float32)
    padded[:10, :7] = src
    np.testing.assert_allclose(out, padded.reshape(4, 3, 3, 3).mean(axis=(1, 3)), rtol=1e-6)


def test_smoothed_field_keeps_area_and_centroid_inside_its_pad():
    rng = np.random.default_rng(10)
    comp = _blob(rng, 21, 16)
    p = kernels.FIELD_PAD_PX
    f = kernels.pad_field(comp, smooth=True)
    assert f.shape == (21 + 2 * p, 16 + 2 * p)
    assert not f[0].any() and not f[-1].any() and not f[:, 0].any() and not f[:, -1].any()
    assert float(f.sum()) == pytest.approx(float(comp.sum()), rel=1e-5)
    ii, jj = np.mgrid[0:f.shape[0], 0:f.shape[1]]
    ci, cj = np.nonzero(comp)
    assert float((f * ii).sum() / f.sum()) - p == pytest.approx(ci.mean(), abs=1e-4)
    assert float((f * jj).sum() / f.sum()) - p == pytest.approx(cj.mean(), abs=1e-4)


@pytest.mark.parametrize("cross", [False, True])
def test_costs_with_unknown_pixels_equal_numpy_references_over_the_known_pixels(cross):
    rng = np.random.default_rng(8)
    pad = kernels.FIELD_PAD_PX
    radius = 1
    for _ in range(4):
        comp = _blob(rng, int(rng.integers(12, 30)), int(rng.integers(12, 30)))
        unknown = rng.random((35, 30)) < 0.3
        hole = _blob(rng, 35, 30) & ~unknown            # the hole is 0 where nobody saw
        field = kernels.pad_field(comp, smooth=False)
        cref = (rng.uniform(0, comp.shape[0]), rng.uniform(0, comp.shape[1]))
        origin, shape, big_hole = _canvas(comp, hole)
        _, _, big_unknown = _canvas(comp, unknown)
        known = ~big_unknown
        out = np.zeros((3, 3))
        hole_f, unknown_f = hole.astype(np.float32), unknown.astype(np.float32)
        for theta, scale, ti, tj in _poses(rng, 5, unknown.shape):
            qi, qj = _inverse_map(shape, origin, cref, theta, scale, (ti, tj))
            ref = int(np.count_nonzero((_nearest_ref(comp, qi, qj) ^ big_hole) & known))
            assert kernels.mismatch_count(comp, cref[0], cref[1], theta, scale, ti, tj, hole, int(hole.sum()),
                                          unknown) == ref
            ref = float(np.sum(known * (big_hole - _bilinear_ref(comp, qi, qj)) ** 2))
            got = kernels.soft_cost(field, cref[0] + pad, cref[1] + pad, theta, scale, ti, tj, hole_f,
                                    float(hole.sum()), unknown_f)
            assert got == pytest.approx(ref, rel=1e-4, abs=1e-3)
            kernels.soft_cost_shifts(field, cref[0] + pad, cref[1] + pad, theta, scale, ti, tj, hole_f,
                                     float(hole.sum()), radius, cross, out, unknown_f)
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    if cross and di != 0 and dj != 0:
                        assert out[di + 1, dj + 1] == np.inf
                        continue
                    qi, qj = _inverse_map(shape, origin, cref, theta, scale, (ti + di, tj + dj))
                    ref = float(np.sum(known * (big_hole - _bilinear_ref(comp, qi, qj)) ** 2))
                    assert out[di + 1, dj + 1] == pytest.approx(ref, rel=1e-4, abs=1e-3)
