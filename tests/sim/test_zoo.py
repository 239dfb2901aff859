# The product zoo's families and item generators: every family generates, its truth is consistent, seeds
# reproduce, natural sizes vary within the stated band.
import math

import numpy as np
import pytest

from firmware_io.sim.plant import zoo
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.items_zoo import ZOO_ANISOTROPY, ZOO_GENERATORS, ZOO_SCALE
from firmware_io.sim.plant.world import World, compose_pose

FOOTPRINT_PITCH_MM = 0.5


def _footprints(scene):
    world = World(Belt(0.0))
    placed = [world.place(item, x, y, th) for item, x, y, th in scene]
    x0, x1, y0, y1 = world.extent_mm()
    masks = [world.footprint(p.id, x0, x1, y0, y1, FOOTPRINT_PITCH_MM) for p in placed]
    return placed, masks


@pytest.mark.parametrize("condition", zoo.CONDITIONS)
@pytest.mark.parametrize("name", list(zoo.FAMILIES))
def test_every_family_generates_a_consistent_case(name, condition):
    fam = zoo.FAMILIES[name]
    case = zoo.make_case(name, condition, seed=3, n_new=2)
    n = len(fam.parts)
    assert len(case.components) == len(case.layout) == n
    assert len(case.teach_poses) == n + 1
    assert set(case.component_items) == set(fam.kinds)
    for p, item in zip(fam.parts, case.components, strict=True):
        assert item.kind == p.kind
        assert item.artificial == (condition == "artificial")
    # The operator re-seats within a few degrees; new substrates arrive within the band.
    th0 = case.teach_poses[0][2]
    assert all(abs(p[2] - th0) <= zoo.RESEAT_DEG for p in case.teach_poses)
    assert all(abs(a.pose[2] - th0) <= zoo.ARRIVAL_DEG for a in case.arrivals)
    if condition == "artificial":
        assert case.layout == [p.local for p in fam.parts]
    else:
        for (u, v, a), p in zip(case.layout, fam.parts, strict=True):
            assert math.hypot(u - p.u_mm, v - p.v_mm) < 6 * fam.hand_sigma_mm
            assert abs(a - p.angle_deg) < 6 * fam.hand_sigma_deg
    # The finished example: every component lies wholly on the substrate, and components of one layer
    # (all but a stacked family's) do not overlap.
    _, masks = _footprints(case.teach_scene(n))
    sub = masks[0]
    for k, m in enumerate(masks[1:]):
        assert m.any()
        assert np.count_nonzero(m & ~sub) / np.count_nonzero(m) < 0.01, (name, k)
    if "stacked" not in fam.tags:
        for i in range(1, len(masks)):
            for j in range(i + 1, len(masks)):
                assert not (masks[i] & masks[j]).any(), (name, i, j)
    # Each arrival's intended poses are the example's layout in its own frame, scaled for food bases.
    for a in case.arrivals:
        assert len(a.components) == len(a.targets_local) == n
        su, sv = zoo.size_ratio(case.substrate, a.substrate) if fam.scaled_layout else (1.0, 1.0)
        for (u, v, ang), (tu, tv, ta) in zip(case.layout, a.targets_local, strict=True):
            assert (tu, tv, ta) == pytest.approx((u * su, v * sv, ang))
        tb = a.targets_b()
        assert tb[0] == pytest.approx(compose_pose(a.pose, a.targets_local[0]))


def test_artificial_condition_reuses_one_rigid_substrate_and_identical_components():
    case = zoo.make_case("pizza_salami", "artificial", seed=1, n_new=3)
    for a in case.arrivals:
        assert np.array_equal(a.substrate.height_mm, case.substrate.height_mm)
        assert all(c is case.component_items["salami_slice"] for c in a.components)
        assert a.targets_local == case.layout


def test_seeds_reproduce_and_differ():
    a = zoo.make_case("cheese_toast", "natural", seed=7, n_new=2)
    b = zoo.make_case("cheese_toast", "natural", seed=7, n_new=2)
    c = zoo.make_case("cheese_toast", "natural", seed=8, n_new=2)
    assert np.array_equal(a.substrate.height_mm, b.substrate.height_mm)
    assert np.array_equal(a.arrivals[1].components[0].height_mm, b.arrivals[1].components[0].height_mm)
    assert a.teach_poses == b.teach_poses and a.layout == b.layout
    assert [x.pose for x in a.arrivals] == [x.pose for x in b.arrivals]
    assert a.substrate.params["size_u_mm"] != c.substrate.params["size_u_mm"]
    assert a.teach_poses != c.teach_poses


NATURAL_KINDS = [k for k in ZOO_GENERATORS if k not in ("fish_tray", "lunch_box")]


@pytest.mark.parametrize("kind", NATURAL_KINDS)
def test_natural_sizes_vary_within_the_stated_band(kind):
    gen = ZOO_GENERATORS[kind]
    art = gen(np.random.default_rng(0), artificial=True)
    nu, nv = art.params["size_u_mm"], art.params["size_v_mm"]
    au0, au1, av0, av1 = art.bbox_uv_mm
    scales, anisos = [], []
    rng = np.random.default_rng(11)
    for _ in range(25):
        it = gen(rng)
        assert not it.artificial
        su, sv = it.params["size_u_mm"], it.params["size_v_mm"]
        scales.append(math.sqrt(su * sv / (nu * nv)))
        anisos.append((su / sv) / (nu / nv))
        # The drawn size is the item's real extent (the nominal one scaled), up to its outline wobble.
        u0, u1, v0, v1 = it.bbox_uv_mm
        assert abs((u1 - u0) - (au1 - au0) * su / nu) < 0.03 * su + 2.0
        assert abs((v1 - v0) - (av1 - av0) * sv / nv) < 0.03 * sv + 2.0
    assert min(scales) >= ZOO_SCALE[0] - 1e-9 and max(scales) <= ZOO_SCALE[1] + 1e-9
    assert max(scales) - min(scales) > 0.05          # it does vary
    assert all(abs(r - 1.0) <= 2 * ZOO_ANISOTROPY / (1 - ZOO_ANISOTROPY) + 1e-9 for r in anisos)
    assert max(abs(r - 1.0) for r in anisos) > 0.005


@pytest.mark.parametrize("kind", list(ZOO_GENERATORS))
def test_artificial_items_are_identical_whatever_the_seed(kind):
    gen = ZOO_GENERATORS[kind]
    a = gen(np.random.default_rng(1), artificial=True)
    b = gen(np.random.default_rng(2), artificial=True)
    assert np.array_equal(a.height_mm, b.height_mm) and a.params == b.params


@pytest.mark.parametrize("kind", ["rye_slice", "square_bread", "toast_slice", "flatbread"])
def test_a_natural_slice_is_thicker_at_its_plus_u_end(kind):
    # The frame its layout is laid in must be one a person can find on the next slice.
    for seed in range(6):
        item = zoo.make(kind, np.random.default_rng(seed), False)
        h = np.where(item.footprint, item.height_mm, np.nan)
        half = h.shape[0] // 2
        assert np.nanmean(h[half + 1:]) > np.nanmean(h[:half]) + 0.1, (kind, seed)


def test_equivalent_turns_follow_exact_symmetry_and_round_bases():
    rng = np.random.default_rng(0)
    assert zoo.equivalent_turns_deg(zoo.make("pizza_base", rng, True)) is None
    assert zoo.equivalent_turns_deg(zoo.make("pizza_base", rng, False)) is None  # round: no frame to carry
    assert zoo.equivalent_turns_deg(zoo.make("rye_slice", rng, False)) == (0.0,)
    assert zoo.equivalent_turns_deg(zoo.make("fish_tray", rng, False)) == (0.0, 180.0)
    assert zoo.equivalent_turns_deg(zoo.make("toast_slice", rng, True)) == (0.0, 90.0, 180.0, 270.0)


def test_unknown_family_and_condition_are_refused():
    with pytest.raises(zoo.ZooError, match="unknown zoo family"):
        zoo.make_case("no_such", "natural", 0, 1)
    with pytest.raises(zoo.ZooError, match="unknown condition"):
        zoo.make_case("ham_bread", "weird", 0, 1)
