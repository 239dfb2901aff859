# Tests of the simulated item generators: stated dimension ranges, exact centroids, rigid artificial versions.
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_io.sim.plant import items as I
from firmware_io.sim.plant.items import Item, ItemError, Material

SEEDS = range(25)


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def _extent_mm(item: Item) -> tuple[float, float]:
    u0, u1, v0, v1 = item.bbox_uv_mm
    return u1 - u0, v1 - v0


def _max_h(item: Item) -> float:
    return float(item.height_mm.max())


def _rot180_iou(item: Item) -> float:
    """Overlap of the footprint with itself turned by 180 degrees about the centroid (the local origin)."""
    fp = item.footprint
    a, b = np.nonzero(fp)
    u = item.origin_uv_mm[0] + item.pitch_mm * a
    v = item.origin_uv_mm[1] + item.pitch_mm * b
    ra = np.rint((-u - item.origin_uv_mm[0]) / item.pitch_mm).astype(int)
    rb = np.rint((-v - item.origin_uv_mm[1]) / item.pitch_mm).astype(int)
    ok = (ra >= 0) & (ra < fp.shape[0]) & (rb >= 0) & (rb < fp.shape[1])
    inter = np.count_nonzero(fp[ra[ok], rb[ok]])
    return inter / (2 * a.size - inter)


@pytest.mark.parametrize("seed", SEEDS)
def test_natural_dimensions_within_stated_ranges(seed: int) -> None:
    bread = I.bread_slice(_rng(seed))
    su, sv = _extent_mm(bread)
    assert 92.0 <= su <= 108.0 and 92.0 <= sv <= 108.0
    assert bread.height_mm[bread.footprint].min() >= 10.0 and _max_h(bread) <= 14.0
    assert np.any(bread.material == Material.DARK)  # crust

    cuc = I.cucumber_slice(_rng(seed))
    major, minor = cuc.ellipse_axes_mm
    assert 30.0 <= minor <= major <= 40.0
    assert major / minor <= 1.08  # near-circular
    assert cuc.height_mm[cuc.footprint].min() >= 4.0 and _max_h(cuc) <= 6.0
    assert np.any(cuc.material == Material.GLOSSY)

    sau = I.sausage_slice(_rng(seed))
    major, minor = sau.ellipse_axes_mm
    assert 37.0 <= major <= 43.0 and 23.0 <= minor <= 27.0
    assert abs(sau.major_axis_uv_deg) < 3.0  # long axis along u
    assert sau.height_mm[sau.footprint].min() >= 4.0 and _max_h(sau) <= 5.0

    diag = I.chicken_diagonal(_rng(seed))
    lu, lv = _extent_mm(diag)
    assert 58.0 <= lu <= 78.0 and 25.0 <= lv <= 35.0
    assert 10.0 <= _max_h(diag) <= 15.0

    strip = I.chicken_strip(_rng(seed))
    lu, lv = _extent_mm(strip)
    assert 72.0 <= lu <= 88.0 and 20.0 <= lv <= 30.0
    assert 10.0 <= _max_h(strip) <= 15.0


@pytest.mark.parametrize("seed", range(8))
def test_lettuce_container_geometry_fixed_and_lettuce_redrawn(seed: int) -> None:
    a = I.lettuce_container(_rng(seed), container_seed=3)
    b = I.lettuce_container(_rng(seed + 100), container_seed=3)
    su, sv = _extent_mm(a)
    assert 177.0 <= su <= 183.0 and 127.0 <= sv <= 133.0
    assert a.height_mm.shape == b.height_mm.shape and a.origin_uv_mm == b.origin_uv_mm
    walls_a = (a.material == Material.TRANSPARENT) & (a.height_mm > 30)
    walls_b = (b.material == Material.TRANSPARENT) & (b.height_mm > 30)
    np.testing.assert_array_equal(walls_a, walls_b)
    np.testing.assert_array_equal(a.height_mm[walls_a], b.height_mm[walls_b])
    assert 38.5 <= float(a.height_mm[walls_a].min()) <= 41.0
    assert np.all(a.opaque[walls_a] == 0)  # see-through
    lettuce = (a.material == Material.MATTE) | (a.material == Material.GLOSSY)
    assert lettuce.sum() > 0.8 * a.footprint.sum()
    assert a.height_mm[lettuce].min() >= 10.0 and a.height_mm[lettuce].max() <= 30.0
    assert np.ptp(a.height_mm[lettuce]) > 8.0  # bumpy, not a plane
    np.testing.assert_array_equal(a.opaque[lettuce], a.height_mm[lettuce])
    both = lettuce & ((b.material == Material.MATTE) | (b.material == Material.GLOSSY))
    assert np.mean(np.abs(a.height_mm[both] - b.height_mm[both])) > 1.0  # redistributed
    other = I.lettuce_container(_rng(seed), container_seed=4)
    assert _extent_mm(other) != (su, sv)


def test_flat_lettuce_plane_for_the_control_test() -> None:
    flat = I.lettuce_container(_rng(1), container_seed=2, flat=True)
    bed = flat.material == Material.MATTE
    assert bed.sum() > 0.9 * flat.footprint.sum()
    np.testing.assert_array_equal(flat.height_mm[bed], np.float32(I.FLAT_BED_MM))
    again = I.lettuce_container(_rng(99), container_seed=2, flat=True)
    np.testing.assert_array_equal(flat.height_mm, again.height_mm)


@pytest.mark.parametrize("kind", list(I.GENERATORS))
def test_artificial_items_are_rigid(kind: str) -> None:
    gen = I.GENERATORS[kind]
    a = gen(_rng(1), artificial=True)
    b = gen(_rng(2), artificial=True)
    assert a.artificial and b.artificial
    np.testing.assert_array_equal(a.height_mm, b.height_mm)
    np.testing.assert_array_equal(a.material, b.material)
    np.testing.assert_array_equal(a.opaque, b.opaque)
    assert a.origin_uv_mm == b.origin_uv_mm
    opaque_mats = set(np.unique(a.material[a.footprint])) - {Material.TRANSPARENT}
    assert opaque_mats == {Material.MATTE}
    natural = gen(_rng(1))
    assert not natural.artificial


def test_artificial_dimensions_are_exact() -> None:
    disc = I.cucumber_slice(_rng(0), artificial=True)
    assert disc.area_mm2 == pytest.approx(math.pi * 17.5**2, rel=2e-3)
    assert disc.ellipse_axes_mm[0] == pytest.approx(35.0, abs=0.05)
    assert disc.ellipse_axes_mm[1] == pytest.approx(35.0, abs=0.05)
    assert np.all(disc.height_mm[disc.footprint] == 5.0)
    ell = I.sausage_slice(_rng(0), artificial=True)
    assert ell.ellipse_axes_mm[0] == pytest.approx(40.0, abs=0.05)
    assert ell.ellipse_axes_mm[1] == pytest.approx(25.0, abs=0.05)
    assert ell.area_mm2 == pytest.approx(math.pi * 20.0 * 12.5, rel=2e-3)
    bread = I.bread_slice(_rng(0), artificial=True)
    assert _extent_mm(bread) == pytest.approx((100.0, 100.0), abs=1e-6)
    assert bread.area_mm2 == pytest.approx(100.0 * 100.0 - (4 - math.pi) * 12.0**2, rel=2e-3)
    strip = I.chicken_strip(_rng(0), artificial=True)
    assert _extent_mm(strip) == pytest.approx((80.0, 25.0), abs=1e-6)
    diag = I.chicken_diagonal(_rng(0), artificial=True)
    # Trapezoid 70 x 30 with the top edge 20 mm shorter, minus what the 3 mm corner rounding removes.
    assert diag.area_mm2 == pytest.approx(0.5 * (70.0 + 50.0) * 30.0, rel=0.02)
    assert np.all(diag.height_mm[diag.footprint] == 12.0)


@pytest.mark.parametrize("kind", list(I.GENERATORS))
@pytest.mark.parametrize("artificial", [False, True])
def test_local_origin_is_the_footprint_centroid(kind: str, artificial: bool) -> None:
    item = I.GENERATORS[kind](_rng(7), artificial=artificial)
    fp = item.footprint
    a, b = np.nonzero(fp)
    # Independent of Item's own properties: pixel centres from origin and pitch.
    cu = item.origin_uv_mm[0] + item.pitch_mm * a.mean()
    cv = item.origin_uv_mm[1] + item.pitch_mm * b.mean()
    assert abs(cu) < 1e-9 and abs(cv) < 1e-9
    assert np.all(item.height_mm[~fp] == 0)
    assert np.all(item.material[~fp] == Material.BELT)
    assert item.height_mm.dtype == np.float32 and item.material.dtype == np.uint8
    assert item.kind == kind


def test_symmetry_codes_and_what_they_mean() -> None:
    expected = {
        "cucumber_slice": 0,
        "sausage_slice": 2,
        "chicken_diagonal": 1,
        "chicken_strip": 2,
        "lettuce_container": 2,
    }
    for kind, sym in expected.items():
        assert I.GENERATORS[kind](_rng(0), artificial=True).symmetry == sym
        assert I.GENERATORS[kind](_rng(0)).symmetry == sym
    # Two-fold shapes coincide with themselves turned by 180 degrees; the diagonal piece does not.
    assert _rot180_iou(I.chicken_strip(_rng(0), artificial=True)) > 0.99
    assert _rot180_iou(I.sausage_slice(_rng(0), artificial=True)) > 0.99
    assert _rot180_iou(I.chicken_diagonal(_rng(0), artificial=True)) < 0.9
    for seed in range(5):
        assert _rot180_iou(I.chicken_diagonal(_rng(seed))) < 0.9


def test_natural_variation_differs_by_seed_and_repeats_for_a_seed() -> None:
    for kind in I.GENERATORS:
        a = I.GENERATORS[kind](_rng(5))
        b = I.GENERATORS[kind](_rng(5))
        c = I.GENERATORS[kind](_rng(6))
        np.testing.assert_array_equal(a.height_mm, b.height_mm)
        assert a.height_mm.shape != c.height_mm.shape or np.any(a.height_mm != c.height_mm)


def test_pitch_is_configurable() -> None:
    coarse = I.cucumber_slice(_rng(0), artificial=True, pitch_mm=0.5)
    assert coarse.pitch_mm == 0.5
    assert coarse.area_mm2 == pytest.approx(math.pi * 17.5**2, rel=0.01)
    with pytest.raises(ItemError, match="pitch_mm"):
        I.cucumber_slice(_rng(0), pitch_mm=0.0)


def test_items_are_immutable_and_validated() -> None:
    item = I.cucumber_slice(_rng(0))
    with pytest.raises(ValueError):
        item.height_mm[0, 0] = 3.0
    h = np.ones((4, 4), np.float32)
    m = np.ones((4, 4), np.uint8)
    with pytest.raises(ItemError, match="material"):
        Item("x", 0.2, h, m.astype(np.int32), (0.0, 0.0), 0, True)
    with pytest.raises(ItemError, match="height_mm"):
        Item("x", 0.2, h.astype(np.float64), m, (0.0, 0.0), 0, True)
    with pytest.raises(ItemError, match="symmetry"):
        Item("x", 0.2, h, m, (0.0, 0.0), 4, True)
    with pytest.raises(ItemError, match="opaque_mm"):
        Item("x", 0.2, h, m, (0.0, 0.0), 0, True, opaque_mm=h * 2)
    with pytest.raises(ItemError, match="unknown item kind"):
        I.make_item("pizza", _rng(0))




@pytest.mark.parametrize("make", [I.lettuce_container, I.bread_slice, I.cucumber_slice])
def test_the_hull_from_row_ends_is_the_hull_of_every_footprint_pixel(make):
    import cv2

    item = make(np.random.default_rng(4))
    a, b = np.nonzero(item.footprint)
    ref = cv2.convexHull(np.column_stack((b, a)).astype(np.int32)).reshape(-1, 2)
    ref_uv = np.column_stack((item.origin_uv_mm[0] + item.pitch_mm * ref[:, 1],
                              item.origin_uv_mm[1] + item.pitch_mm * ref[:, 0]))
    assert {tuple(p) for p in np.round(item.hull_uv_mm, 9)} == {tuple(p) for p in np.round(ref_uv, 9)}
