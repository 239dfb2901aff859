# Component learning: footprint, reference point, orientation as picked and symmetry from one component scan.
from __future__ import annotations

import numpy as np
import pytest
from teaching_synth import Component, Pose, render

from appliance.errors import ImagingError
from appliance.teaching.component import learn_component
from appliance.teaching.geometry import mask_centroid_mm
from appliance.teaching.teach import to_system

PITCH = 0.5


def _comp_scan(comp, pose, *, x_pitch=PITCH, y_pitch=PITCH, noise=0.15, seed=0):
    return render((120.0, 140.0), x_pitch, y_pitch, substrate=None, substrate_pose=None,
                  components=[(comp, pose)], noise_mm=noise, seed=seed)


def _truth_centroid(comp, pose):
    ideal = render((120.0, 140.0), 0.1, 0.1, substrate=None, substrate_pose=None, components=[(comp, pose)],
                   supersample=1).range_mm > 0
    return mask_centroid_mm(ideal, 0.1)


@pytest.mark.parametrize(("comp", "angle", "symmetry"), [
    (Component("disc", 17.0, 17.0, 5.0), 0.0, 0),
    (Component("ellipse", 20.0, 12.5, 4.5), 30.0, 2),
    (Component("tear", 20.0, 11.0, 6.0), -65.0, 1),
])
def test_learns_reference_orientation_and_symmetry(comp, angle, symmetry):
    pose = Pose(55.0, 72.0, angle)
    learned = learn_component(_comp_scan(comp, pose).range_mm, PITCH)
    assert learned.symmetry == symmetry
    np.testing.assert_allclose(learned.ref_xy_mm, _truth_centroid(comp, pose), atol=0.1)
    if symmetry == 2:  # the principal axis is the ellipse's long axis
        assert abs(learned.orientation_deg - angle) < 1.0
    expected_area = np.pi * comp.a_mm * comp.b_mm
    if comp.kind != "tear":
        assert learned.area_mm2 == pytest.approx(expected_area, rel=0.05)
    assert learned.thickness_mm == pytest.approx(comp.thickness_mm, abs=0.3)
    # The matcher's model: reference point relative to the cropped mask, which is the mask's centroid.
    model = learned.model()
    np.testing.assert_allclose(model.ref_xy_mm, mask_centroid_mm(model.mask, PITCH), atol=1e-9)
    assert model.symmetry == symmetry


def test_symmetry_override_from_profile():
    learned = learn_component(_comp_scan(Component("ellipse", 20, 12, 5), Pose(60, 70, 10)).range_mm, PITCH,
                              symmetry=1)
    assert learned.symmetry == 1 and learned.model().symmetry == 1
    assert learned.model(symmetry=2).symmetry == 2


def test_raw_anisotropic_scan_keeps_the_scan_frame():
    comp, pose = Component("tear", 20.0, 11.0, 6.0), Pose(61.3, 77.7, 40.0)
    raw = _comp_scan(comp, pose, y_pitch=1.4, noise=0.1)
    assert raw.meta["frame"] == "scanner"
    learned = learn_component(to_system(raw, PITCH, "COMP.npz"), PITCH)
    # 1.4 mm columns blur the outline across the belt; the centroid stays put.
    np.testing.assert_allclose(learned.ref_xy_mm, _truth_centroid(comp, pose), atol=0.25)
    assert learned.symmetry == 1


def test_refusals():
    empty = _comp_scan(Component("disc", 17, 17, 0.5), Pose(60, 70, 0))
    with pytest.raises(ImagingError, match=r"COMP\.npz: no component found"):
        learn_component(empty.range_mm, PITCH, what="COMP.npz")
    big = render((250.0, 250.0), PITCH, PITCH, substrate=None, substrate_pose=None,
                 components=[(Component("disc", 120, 120, 10), Pose(125, 125, 0))])
    with pytest.raises(ImagingError, match="scan one component, not a substrate"):
        learn_component(big.range_mm, PITCH, what="COMP.npz")
