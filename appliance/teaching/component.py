# Component learning: footprint, reference point, orientation as picked and symmetry from one component scan.
"""Learning a component (paper, Section 3: the extra "part acquisition" stage).

The component lies on the bare belt as the dispenser presents it. Its footprint is the largest blob that rose
above MIN_RISE_MM, the level a hole in a difference surface is cut at; a component thinner than twice that is
cut as its hole is (difference.cut_threshold_mm: through its outline's mid-height, above the belt's noise), so
that footprint and hole are cut at the same level and a thin sheet is not cut through its noise; the
reference point is the footprint's centroid in the component scan's frame; the
orientation as picked is the principal axis; the symmetry order comes from appliance.matching.symmetry and
may be overridden by the product profile.
"""

from __future__ import annotations

import cv2
import numpy as np

from appliance.errors import ImagingError
from appliance.matching.symmetry import detect_symmetry
from appliance.teaching.difference import MIN_RISE_MM, NOISE_K, RISE_FLOOR_MM, cut_threshold_mm, robust_sigma
from appliance.teaching.geometry import bbox_slices, disc_kernel, mask_moments_mm, principal_angle_deg
from appliance.teaching.registration import substrate_footprint
from appliance.teaching.template import LearnedComponent

MIN_COMPONENT_AREA_MM2 = 20.0
MAX_COMPONENT_AREA_MM2 = 40_000.0   # larger than a 200 mm disc: that is a substrate, not a component
CROP_MARGIN_PX = 2
BELT_MARGIN_MM = 5.0    # the belt's noise is measured this far from the item (its blurred foot and shadow)
MIN_BELT_PX = 200


def _belt_noise_mm(height_mm: np.ndarray, found: np.ndarray, pitch_mm: float) -> float:
    """Robust sigma of the belt's heights beyond BELT_MARGIN_MM of the item ``found`` (0: too little belt)."""
    near = cv2.dilate(found.astype(np.uint8), disc_kernel(round(BELT_MARGIN_MM / pitch_mm))).astype(bool)
    belt = height_mm[~near & np.isfinite(height_mm)]
    noise = robust_sigma(belt) if belt.size >= MIN_BELT_PX else 0.0
    return noise if np.isfinite(noise) else 0.0


def learn_component(height_mm: np.ndarray, pitch_mm: float, *, symmetry: int | None = None,
                    what: str = "component scan") -> LearnedComponent:
    """Learn the component from its system-frame scan (``height_mm`` at ``pitch_mm``)."""
    fp = substrate_footprint(height_mm, pitch_mm, threshold_mm=MIN_RISE_MM,
                             min_area_mm2=MIN_COMPONENT_AREA_MM2, what=what, noun="component")
    noise = _belt_noise_mm(height_mm, fp, pitch_mm)
    floor = max(RISE_FLOOR_MM, NOISE_K * noise)
    if floor < MIN_RISE_MM:
        # The rise as a hole's is measured: over everything above the belt's noise floor.
        rose = substrate_footprint(height_mm, pitch_mm, threshold_mm=floor,
                                   min_area_mm2=MIN_COMPONENT_AREA_MM2, what=what, noun="component")
        cut = min(MIN_RISE_MM, cut_threshold_mm(noise, float(np.nanmedian(height_mm[rose]))))
        if cut < MIN_RISE_MM:
            fp = substrate_footprint(height_mm, pitch_mm, threshold_mm=cut,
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
