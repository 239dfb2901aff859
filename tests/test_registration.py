# Frames, warping, substrate segmentation and rigid registration of re-seated substrates.
from __future__ import annotations

import numpy as np
import pytest
from teaching_synth import Component, Pose, Substrate, render

from appliance.errors import ImagingError
from appliance.teaching.geometry import (
    Affine2D,
    downsample,
    downsample_shift,
    mask_centroid_mm,
    rotation_matrix,
    warp_heights,
    warp_mask,
    wrap_deg,
)
from appliance.teaching.registration import register_rigid, substrate_footprint

PITCH = 0.5


def test_transform_algebra_and_opencv_conversion():
    t = Affine2D.about(rotation_matrix(30.0) @ np.diag([1.1, 0.9]), [10.0, 20.0], [40.0, -5.0])
    p = np.array([[1.0, 2.0], [30.0, -7.0]])
    np.testing.assert_allclose(t.inverse().apply(t.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(t.compose(t.inverse()).matrix, Affine2D.identity().matrix, atol=1e-12)
    np.testing.assert_allclose(Affine2D.from_cv(t.to_cv(PITCH), PITCH).matrix, t.matrix, atol=1e-12)
    # OpenCV's (col, row) pixel point of mm (x, y) is (y, x) / pitch.
    cv = t.to_cv(PITCH)
    for x, y in p:
        col, row = cv @ np.array([y / PITCH, x / PITCH, 1.0])
        np.testing.assert_allclose([row * PITCH, col * PITCH], t.apply([x, y]), atol=1e-9)
    assert Affine2D.rigid(170.0, [0, 0], [0, 0]).rotation_deg == pytest.approx(170.0)
    assert wrap_deg(190.0) == pytest.approx(-170.0) and wrap_deg(-180.0) == pytest.approx(180.0)


def test_warp_moves_mask_in_the_scan_frame_convention():
    mask = np.zeros((80, 60), bool)
    mask[10:20, 30:36] = True  # centre at rows 14.5, cols 32.5 -> x 7.25 mm, y 16.25 mm
    np.testing.assert_allclose(mask_centroid_mm(mask, PITCH), [7.25, 16.25])
    t = Affine2D.rigid(90.0, [7.25, 16.25], [20.25, 10.25])  # half-pixel centres, like the source
    out = warp_mask(mask, t, mask.shape, PITCH)
    np.testing.assert_allclose(mask_centroid_mm(out, PITCH), [20.25, 10.25], atol=0.01)
    # 10 rows x 6 columns turned by 90 degrees: 6 rows x 10 columns.
    rows, cols = np.nonzero(out)
    assert (rows.max() - rows.min() + 1, cols.max() - cols.min() + 1) == (6, 10)


def test_warp_heights_keeps_missing_data_missing():
    h = np.full((50, 50), 10.0, np.float32)
    h[20:30, 20:30] = np.nan
    out = warp_heights(h, Affine2D.translation(2.0, 0.0), h.shape, PITCH)
    assert np.isnan(out[25:34, 25]).all() and np.isfinite(out[20, 5])
    assert np.nanmax(np.abs(out - 10.0)) < 1e-5  # no blending of NaN into neighbours


def test_downsample_keeps_mm_frame():
    mask = np.zeros((41, 43), bool)
    mask[10:18, 20:26] = True
    small = downsample(mask, 4)
    c_small = mask_centroid_mm(small >= 0.5, PITCH * 4)
    np.testing.assert_allclose(downsample_shift(PITCH, 4).apply(c_small), mask_centroid_mm(mask, PITCH),
                               atol=1e-9)


def test_no_substrate_found_is_a_clear_error():
    belt = np.random.default_rng(0).normal(0.0, 0.2, (200, 200)).astype(np.float32)
    with pytest.raises(ImagingError, match="no substrate found"):
        substrate_footprint(belt, PITCH, what="SUB.npz")
    belt[50:55, 50:55] = 8.0  # a crumb is not a substrate
    with pytest.raises(ImagingError, match=r"SUB.npz: no substrate found .*less than"):
        substrate_footprint(belt, PITCH, what="SUB.npz")
    belt[:] = np.nan
    with pytest.raises(ImagingError, match="no substrate found"):
        substrate_footprint(belt, PITCH)


def test_footprint_fills_shadows_and_picks_largest():
    sub = Substrate(seed=2)
    scan = render((180, 180), PITCH, PITCH, substrate=sub, substrate_pose=Pose(90, 90, 20),
                  components=[(Component("disc", 17, 17, 5), Pose(90, 100, 0)),
                              (Component("disc", 8, 8, 5), Pose(10, 10, 0))], shadows=True)
    assert np.isnan(scan.range_mm).any()
    fp = substrate_footprint(scan.range_mm, PITCH)
    truth = render((180, 180), PITCH, PITCH, substrate=sub, substrate_pose=Pose(90, 90, 20)).range_mm > 2.0
    iou = np.count_nonzero(fp & truth) / np.count_nonzero(fp | truth)
    assert iou > 0.98
    assert not fp[:30, :30].any(), "the small item is not part of the substrate"


def test_footprint_of_a_walled_box_whose_side_walls_were_not_seen():
    # A box 80 x 50 mm (rows x cols), 3 mm floor, 30 mm walls. The oblique camera looks back along x: the
    # far wall hides 20 mm of floor behind it, the wall's own shadow on the belt beyond the near wall is
    # missing too, and stretches of both side walls' tops were not seen, so the wall ring does not close.
    h = np.zeros((200, 140), np.float32)
    h[20:180, 20:120] = 3.0
    h[20:24, 20:120] = h[176:180, 20:120] = 30.0
    h[20:180, 20:24] = h[20:180, 116:120] = 30.0
    h[24:64, 24:116] = np.nan                   # floor hidden behind the far wall
    h[180:190, 20:120] = np.nan                 # the near wall's shadow on the belt
    h[24:110, 18:24] = h[24:150, 116:122] = np.nan  # side-wall tops not seen
    fp = substrate_footprint(h, PITCH)
    rows = np.nonzero(fp)[0]
    assert (rows.min(), rows.max()) == (20, 179), "the whole box, up to its far wall, and no shadow"
    assert fp[24:64, 24:116].all() and not fp[180:, :].any()
    assert np.count_nonzero(fp) * PITCH**2 == pytest.approx(80 * 50, rel=0.03)
    # A shadow behind a tall block on the belt (belt beyond it) is not the block's.
    block = np.zeros((200, 140), np.float32)
    block[40:100, 40:100] = 25.0
    block[100:130, 40:100] = np.nan
    fp = substrate_footprint(block, PITCH)
    assert fp[40:100, 40:100].all() and not fp[100:, :].any()


def _pair(theta0, theta1, comp_local=(20.0, -15.0), comp=None, *, noise=0.15, shadows=False, seed=0,
          earlier=()):
    """Before/after scans of one substrate re-seated at another pose; components given in substrate-local
    coordinates (u, v, angle) so they move with it. Returns scans and the true before->after transform."""
    sub = Substrate(seed=3 + seed)
    p0, p1 = Pose(100.0, 100.0, theta0), Pose(93.0 + seed, 108.0, theta1)
    comp = comp or Component("disc", 17, 17, 5)

    def placed(pose, items):
        out = []
        for c, (u, v, a) in items:
            xy = np.array([pose.x_mm, pose.y_mm]) + rotation_matrix(pose.theta_deg) @ np.array([u, v])
            out.append((c, Pose(xy[0], xy[1], pose.theta_deg + a)))
        return out

    before_items = list(earlier)
    after_items = [*before_items, (comp, (*comp_local, 0.0))]
    before = render((200, 200), PITCH, PITCH, substrate=sub, substrate_pose=p0,
                    components=placed(p0, before_items), noise_mm=noise, shadows=shadows, seed=seed * 2 + 1)
    after = render((200, 200), PITCH, PITCH, substrate=sub, substrate_pose=p1,
                   components=placed(p1, after_items), noise_mm=noise, shadows=shadows, seed=seed * 2 + 2)
    truth = Affine2D.rigid(theta1 - theta0, [p0.x_mm, p0.y_mm], [p1.x_mm, p1.y_mm])
    return before, after, truth, placed(p1, after_items)[-1]


def _max_error_mm(found: Affine2D, truth: Affine2D) -> float:
    corners = np.array([[55.0, 55.0], [145.0, 55.0], [55.0, 145.0], [145.0, 145.0]])
    return float(np.linalg.norm(found.apply(corners) - truth.apply(corners), axis=1).max())


@pytest.mark.parametrize("turn_deg", [3.0, 37.0, 91.0, 178.0, -150.0])
def test_rigid_registration_any_angle_with_a_new_component(turn_deg):
    before, after, truth, _ = _pair(10.0, 10.0 + turn_deg)
    reg = register_rigid(after.range_mm, before.range_mm, PITCH)
    assert _max_error_mm(reg.moving_to_fixed, truth) < 0.1
    assert reg.residual_mm < 0.3
    assert reg.changed_fixed.any()


def test_registration_with_shadows_and_a_large_component():
    strip = Component("ellipse", 40.0, 13.0, 12.0)  # a chicken strip: a large, tall change
    before, after, truth, _ = _pair(-5.0, 120.0, comp_local=(5.0, 10.0), comp=strip, shadows=True, seed=1)
    assert np.isnan(after.range_mm).sum() > 500
    reg = register_rigid(after.range_mm, before.range_mm, PITCH)
    assert _max_error_mm(reg.moving_to_fixed, truth) < 0.2


def test_registration_with_initial_guess_and_known_changes():
    before, after, truth, _ = _pair(0.0, 60.0, seed=2)
    turn = Affine2D.rigid(2.0, [100, 100], [100, 100])
    rough = Affine2D.translation(1.5, -1.0).compose(truth).compose(turn)
    reg = register_rigid(after.range_mm, before.range_mm, PITCH, init=rough)
    assert _max_error_mm(reg.moving_to_fixed, truth) < 0.1


def _rigid_fit_residuals_mm(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distances left after the least-squares turn and shift of ``found`` onto ``truth`` (points [n, 2])."""
    f, t = found - found.mean(axis=0), truth - truth.mean(axis=0)
    u, _, vt = np.linalg.svd(f.T @ t)
    r = (u @ vt).T
    return np.linalg.norm(f @ r.T - t, axis=1)


@pytest.fixture(scope="module")
def zoo_pizza():
    """The zoo's artificial pizza (an exact disc with a crust ring) and five salami slices, scanned for
    teaching through the simulated oblique Ranger: a turn-symmetric base whose occluded crust side and
    cross-sampled walls look the same at any turn, so they favour none at all."""
    from firmware_io.sim.bench.zoo import scan_scene
    from firmware_io.sim.plant.zoo import make_case

    case = make_case("pizza_salami", "artificial", 0, 1)
    shots = [scan_scene(case.teach_scene(k), k) for k in range(len(case.components) + 1)]
    return case, shots


def test_turn_on_a_round_base_comes_from_the_components_not_the_view(zoo_pizza):
    from appliance.teaching.teach import to_system

    case, shots = zoo_pizza
    heights = [to_system(s.scan, PITCH, f"scan {k}") for k, s in enumerate(shots)]
    # From stage 3 on, the earlier slices off the centre fix the turn between re-seats (2-3 degrees here).
    for k in (3, 4, 5):
        reg = register_rigid(heights[k], heights[k - 1], PITCH)
        truth = case.teach_poses[k][2] - case.teach_poses[k - 1][2]
        assert abs(reg.theta_deg - truth) <= 0.5, (k, reg.theta_deg, truth)


def test_round_base_taught_layout_is_rigid(zoo_pizza):
    """Every stage lands in one frame: the taught places differ from the laid ones by one turn and shift."""
    from appliance.teaching.teach import teach
    from firmware_io.sim.bench.zoo import scan_scene
    from firmware_io.sim.plant.world import compose_pose

    case, shots = zoo_pizza
    kind = case.family.kinds[0]
    comp = scan_scene([(case.component_items[kind], *case.component_poses[kind])], 100)
    template = teach("pizza", shots[0].scan, [s.scan for s in shots[1:]], comp.scan)
    ox, oy = template.substrate_origin_mm
    found = np.array([[st.x_mm + ox, st.y_mm + oy] for st in template.stages])
    truth = np.array([shots[0].to_scan(*compose_pose(case.teach_poses[0], lay)[:2]) for lay in case.layout])
    res = _rigid_fit_residuals_mm(found, truth)
    assert res.max() <= 0.5, res


def test_outline_shows_turn_for_a_slice_not_for_a_disc():
    from appliance.teaching.registration import outline_shows_turn

    ii, jj = np.mgrid[0:400, 0:400] * PITCH
    r = np.hypot(ii - 100.0, jj - 100.0)
    assert not outline_shows_turn(r <= 80.0, PITCH)
    # Pixel-scale jitter of the edge (the sensor's) is no frame either: a turn moves it no further.
    jitter = np.random.default_rng(0).normal(0.0, 0.4, r.shape)
    assert not outline_shows_turn(r <= 80.0 + jitter, PITCH)
    square = (np.abs(ii - 100.0) <= 50.0) & (np.abs(jj - 100.0) <= 48.0)
    assert outline_shows_turn(square, PITCH)
    assert outline_shows_turn((np.abs(ii - 100.0) <= 60.0) & (np.abs(jj - 100.0) <= 40.0), PITCH)


def test_a_tall_round_base_turns_by_its_relief_not_by_the_side_it_hides():
    """The zoo's natural bagel (28 mm tall, its hole off the centre): the oblique camera does not see its far
    side nor part of its hole, and where the seen surface ends is fixed in the camera's frame as the bagel
    turns. Its bare scan registered onto the scan with the first salmon fold on it takes the true turn (the
    silhouette left out of the turn's evidence; with it, 6.4 degrees off)."""
    from appliance.teaching.teach import to_system
    from firmware_io.sim.bench.zoo import scan_scene
    from firmware_io.sim.plant.zoo import make_case

    case = make_case("bagel_salmon", "natural", 0, 1)
    bare, first = (to_system(scan_scene(case.teach_scene(k), 500 + k).scan, PITCH, f"scan {k}")
                   for k in (0, 1))
    reg = register_rigid(bare, first, PITCH)
    truth = case.teach_poses[0][2] - case.teach_poses[1][2]
    assert abs(wrap_deg(reg.theta_deg - truth)) <= 1.0, (reg.theta_deg, truth)
    assert reg.residual_mm < 0.25, reg.residual_mm
