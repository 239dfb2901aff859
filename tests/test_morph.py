# Morphing the taught substrate onto scaled, rotated and shifted new substrates.
from __future__ import annotations

import numpy as np
import pytest
from teaching_synth import Component, Pose, Substrate, render

from appliance.teaching.geometry import Affine2D, rotation_matrix, warp_mask
from appliance.teaching.morph import MorphError, morph_substrate
from appliance.teaching.registration import substrate_footprint

PITCH = 0.5
TAUGHT_POSE = Pose(100.0, 100.0, 10.0)


def _scan(sub, pose, scale=(1.0, 1.0), components=(), noise=0.1, seed=0, shadows=False):
    return render((210, 210), PITCH, PITCH, substrate=sub, substrate_pose=pose, scale_xy=scale,
                  components=list(components), noise_mm=noise, seed=seed, shadows=shadows).range_mm


def _morph(taught, new, **kw):
    return morph_substrate(taught, substrate_footprint(taught, PITCH), new, substrate_footprint(new, PITCH),
                           PITCH, **kw)


def _truth(pose_new: Pose, scale) -> Affine2D:
    """Taught frame -> new frame for a substrate whose own (u, v) axes were scaled."""
    lin = rotation_matrix(pose_new.theta_deg) @ np.diag(scale) @ rotation_matrix(-TAUGHT_POSE.theta_deg)
    return Affine2D.about(lin, [TAUGHT_POSE.x_mm, TAUGHT_POSE.y_mm], [pose_new.x_mm, pose_new.y_mm])


def _max_err(found: Affine2D, truth: Affine2D) -> float:
    # Points over the taught substrate: where components go.
    pts = np.array([[100.0, 100.0], [130.0, 120.0], [70.0, 85.0], [125.0, 65.0], [75.0, 135.0]])
    return float(np.linalg.norm(found.apply(pts) - truth.apply(pts), axis=1).max())


@pytest.mark.parametrize(("pose", "scale", "shadows"), [
    (Pose(100.0, 100.0, 10.0), (1.0, 1.0), False),
    (Pose(92.0, 110.0, 47.0), (1.06, 0.94), False),
    (Pose(110.0, 95.0, 190.0), (0.92, 1.0), False),
    (Pose(98.0, 102.0, -80.0), (1.08, 1.07), False),
    (Pose(92.0, 110.0, 47.0), (1.06, 0.94), True),
])
def test_morph_recovers_rotation_shift_and_two_scales(pose, scale, shadows):
    sub = Substrate(seed=3)
    taught = _scan(sub, TAUGHT_POSE, seed=1)
    new = _scan(sub, pose, scale, seed=2, shadows=shadows)
    m = _morph(taught, new)
    # A shadow eats the outline's partly covered pixels on one side: up to half a pixel of bias there.
    assert _max_err(m.taught_to_new, _truth(pose, scale)) < (0.5 if shadows else 0.25)
    assert m.iou > 0.98
    # Reported figures: the rotation, and the scales (which of the two is along which axis is the fit's
    # choice, so compare as a set).
    assert abs(((m.theta_deg - (pose.theta_deg - TAUGHT_POSE.theta_deg)) + 90.0) % 180.0 - 90.0) < 1.0
    assert sorted([m.scale_x, m.scale_y]) == pytest.approx(sorted(scale), abs=0.01)


def test_morph_maps_holes_to_where_components_belong():
    sub = Substrate(seed=4)
    taught = _scan(sub, TAUGHT_POSE, seed=3)
    pose, scale = Pose(95.0, 105.0, 135.0), (1.05, 0.96)
    new = _scan(sub, pose, scale, seed=4)
    m = _morph(taught, new)
    hole = render((210, 210), PITCH, PITCH, substrate=None, substrate_pose=None,
                  components=[(Component("disc", 15, 15, 5), Pose(120.0, 90.0, 0.0))]).range_mm > 2.5
    moved = warp_mask(hole, m.taught_to_new, new.shape, PITCH)
    expected = warp_mask(hole, _truth(pose, scale), new.shape, PITCH)
    assert np.count_nonzero(moved & expected) / np.count_nonzero(moved | expected) > 0.95


def test_near_square_ambiguity_broken_by_components_on_the_substrate():
    # A square, symmetric slice: its outline fits at 0, 90, 180 and 270 degrees; the cucumber slices already
    # on it (product B's substrate) say which.
    sub = Substrate(half_u_mm=47.0, half_v_mm=47.0, harmonics=[(4, 0.0, 0.0)])
    discs = [(Component("disc", 15, 15, 5), (25.0, 20.0)), (Component("disc", 15, 15, 5), (-20.0, 25.0))]

    def scan(pose, seed):
        r = rotation_matrix(pose.theta_deg)
        comps = [(c, Pose(*(np.array([pose.x_mm, pose.y_mm]) + r @ np.array(uv)), 0.0)) for c, uv in discs]
        return _scan(sub, pose, components=comps, seed=seed)

    taught = scan(TAUGHT_POSE, 5)
    pose = Pose(100.0, 100.0, 10.0 + 90.0 + 3.0)
    new = scan(pose, 6)
    m = _morph(taught, new)
    assert _max_err(m.taught_to_new, _truth(pose, (1.0, 1.0))) < 0.5
    assert m.height_ncc > 0.9


def test_unlike_substrate_is_refused():
    taught = _scan(Substrate(seed=3), TAUGHT_POSE, seed=1)
    strip = render((210, 210), PITCH, PITCH, substrate=None, substrate_pose=None,
                   components=[(Component("ellipse", 70.0, 20.0, 12.0), Pose(100.0, 100.0, 0.0))]).range_mm
    with pytest.raises(MorphError, match=r"NEW.npz: (its outline does not match|scales .* out of range)"):
        _morph(taught, strip, what="NEW.npz")
    small = _scan(Substrate(half_u_mm=20.0, half_v_mm=20.0), TAUGHT_POSE, seed=2)
    with pytest.raises(MorphError, match=r"area is 0\.1"):
        _morph(taught, small)


def test_rotation_and_shift_only_when_scaling_is_off():
    sub = Substrate(seed=3)
    taught = _scan(sub, TAUGHT_POSE, seed=1)
    pose = Pose(92.0, 110.0, 30.0)  # a bare near-square slice: loaded within 45 degrees of the taught one
    rigid = _morph(taught, _scan(sub, pose, seed=2), allow_scale=False)
    assert (rigid.scale_x, rigid.scale_y) == (1.0, 1.0)
    assert _max_err(rigid.taught_to_new, _truth(pose, (1.0, 1.0))) < 0.25
    bigger = _morph(taught, _scan(sub, pose, (1.06, 1.06), seed=3), allow_scale=False)
    assert (bigger.scale_x, bigger.scale_y) == (1.0, 1.0)
    # Unscaled, the taught slice sits inside the bigger one with ~3 mm to spare on every side; the fit
    # centres it, though the cost is flat there, so the centre lands within a fraction of that slack.
    centre = bigger.taught_to_new.apply([100.0, 100.0])
    np.testing.assert_allclose(centre, [pose.x_mm, pose.y_mm], atol=1.5)
    corner = np.array([130.0, 130.0])
    short = np.linalg.norm(bigger.taught_to_new.apply(corner) - _truth(pose, (1.06, 1.06)).apply(corner))
    assert 1.5 < short < 6.0  # about 6 % of the ~42 mm from the centre, plus the unscaled fit's compromise
