# Component learning: footprint, reference point, orientation as picked and symmetry from one component scan.
"""Learning a component (paper, Section 3: the extra "part acquisition" stage).

The component lies on the bare belt as the dispenser presents it. Its footprint is the largest blob that rose
above MIN_RISE_MM (the same rise that makes a hole in a difference surface, so footprint and hole are cut at
the same level); the reference point is the footprint's centroid in the component scan's frame; the
orientation as picked is the principal axis; the symmetry order comes from appliance.matching.symmetry and
may be overridden by the product profile.
"""

from __future__ import annotations

import numpy as np

from appliance.errors import ImagingError
from appliance.matching.symmetry import detect_symmetry
from appliance.teaching.difference import MIN_RISE_MM
from appliance.teaching.geometry import bbox_slices, mask_moments_mm, principal_angle_deg
from appliance.teaching.registration import substrate_footprint
from appliance.teaching.template import LearnedComponent

MIN_COMPONENT_AREA_MM2 = 20.0
MAX_COMPONENT_AREA_MM2 = 40_000.0   # larger than a 200 mm disc: that is a substrate, not a component
CROP_MARGIN_PX = 2


def learn_component(height_mm: np.ndarray, pitch_mm: float, *, symmetry: int | None = None,
                    what: str = "component scan") -> LearnedComponent:
    """Learn the component from its system-frame scan (``height_mm`` at ``pitch_mm``)."""
    fp = substrate_footprint(height_mm, pitch_mm, threshold_mm=MIN_RISE_MM,
                             min_area_mm2=MIN_COMPONENT_AREA_MM2, what=what, noun="component")
    area_mm2 = float(np.count_nonzero(fp)) * pitch_mm**2
    if area_mm2 > MAX_COMPONENT_AREA_MM2:
        raise ImagingError(f"{what}: the item is {area_mm2:.0f} mm^2, more than {MAX_COMPONENT_AREA_MM2:.0f} "
                           f"mm^2: scan one component, not a substrate")
    rows, cols = bbox_slices(fp, CROP_MARGIN_PX)
    mask = np.ascontiguousarray(fp[rows, cols])
    centroid, cov = mask_moments_mm(fp, pitch_mm)
    sym = detect_symmetry(mask) if symmetry is None else int(symmetry)
    if sym < 0:
        raise ImagingError(f"{what}: symmetry order must be >= 0, got {sym}")
    heights = height_mm[fp]
    thickness = float(np.nanmedian(heights)) if np.isfinite(heights).any() else float("nan")
    return LearnedComponent(mask=mask, pitch_mm=float(pitch_mm),
                            origin_mm=(rows.start * pitch_mm, cols.start * pitch_mm),
                            ref_xy_mm=(float(centroid[0]), float(centroid[1])), symmetry=sym,
                            orientation_deg=principal_angle_deg(cov), thickness_mm=thickness)
