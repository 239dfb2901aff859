# Difference surfaces: where one teaching stage's scan rose above the previous one, as a clean "hole" mask.
"""Difference surfaces and holes (paper, Section 3).

For a stage, the scan before the component was added is registered onto the scan after it (the operator put
the substrate back by hand), warped into the after-scan's frame and subtracted. The hole is where the height
rose by more than the measured noise allows (and by at least MIN_RISE_MM), cleaned of speckle by an opening,
and reduced to the largest blob, with interior gaps (dark or shiny spots on the component) filled.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from appliance.errors import ImagingError
from appliance.teaching.geometry import disc_kernel, fill_holes, largest_blobs, warp_heights
from appliance.teaching.registration import Registration, register_rigid, substrate_footprint

MIN_RISE_MM = 1.5            # a component thinner than this cannot be told from a re-seated substrate
NOISE_K = 6.0                # threshold in robust sigmas of the stage's own difference noise
OPEN_RADIUS_MM = 1.0         # speckle and sub-pixel outline slivers are thinner than this
CLOSE_RADIUS_MM = 1.0
MIN_HOLE_AREA_MM2 = 30.0
AREA_RATIO_LIMITS = (0.3, 3.0)  # plausible hole area relative to the learned component's footprint


class DifferenceError(ImagingError):
    """A stage's difference surface holds no usable hole."""


@dataclass(frozen=True)
class StageDifference:
    """One stage's difference, in the AFTER scan's frame (system frame, ``pitch_mm``)."""

    diff_mm: np.ndarray          # float32, after - registered before; NaN where either has no data
    hole: np.ndarray             # bool: where the component was added
    threshold_mm: float
    noise_mm: float              # robust sigma of the difference over the substrate
    ignored_area_mm2: float      # other rises, too small or not the largest, left out of the hole
    registration: Registration   # before -> after

    def hole_area_mm2(self, pitch_mm: float) -> float:
        return float(np.count_nonzero(self.hole)) * pitch_mm**2


def robust_sigma(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return float("nan")
    med = np.median(v)
    return 1.4826 * float(np.median(np.abs(v - med)))


def extract_hole(diff_mm: np.ndarray, region: np.ndarray, pitch_mm: float, *,
                 expected_area_mm2: float | None = None, what: str = "stage"
                 ) -> tuple[np.ndarray, float, float, float]:
    """(hole, threshold_mm, noise_mm, ignored_area_mm2) from a difference surface over ``region``."""
    noise = robust_sigma(diff_mm[region])
    if not np.isfinite(noise):
        raise DifferenceError(f"{what}: the two scans do not overlap on the substrate")
    threshold = max(MIN_RISE_MM, NOISE_K * noise)
    rise = np.isfinite(diff_mm) & (diff_mm > threshold)
    rise = cv2.morphologyEx(rise.astype(np.uint8), cv2.MORPH_OPEN,
                            disc_kernel(round(OPEN_RADIUS_MM / pitch_mm)))
    rise = cv2.morphologyEx(rise, cv2.MORPH_CLOSE, disc_kernel(round(CLOSE_RADIUS_MM / pitch_mm)))
    labels, areas = largest_blobs(rise.astype(bool))
    total_px = sum(areas)
    if len(areas) <= 1:
        raise DifferenceError(f"{what}: nothing was added (no height rise above {threshold:.2f} mm; "
                              f"noise {noise:.2f} mm)")
    k = int(np.argmax(areas))
    hole = fill_holes(labels == k)
    area_mm2 = float(np.count_nonzero(hole)) * pitch_mm**2
    if area_mm2 < MIN_HOLE_AREA_MM2:
        raise DifferenceError(f"{what}: the largest rise is only {area_mm2:.0f} mm^2 (less than "
                              f"{MIN_HOLE_AREA_MM2:.0f} mm^2): nothing was added, or it is too small to see")
    if expected_area_mm2:
        lo, hi = AREA_RATIO_LIMITS
        ratio = area_mm2 / expected_area_mm2
        if not lo <= ratio <= hi:
            raise DifferenceError(
                f"{what}: the change found ({area_mm2:.0f} mm^2) is not the size of the component "
                f"({expected_area_mm2:.0f} mm^2): was exactly one component added in this stage?")
    ignored = (total_px - areas[k]) * pitch_mm**2
    return hole, threshold, noise, ignored


def stage_difference(before_mm: np.ndarray, after_mm: np.ndarray, pitch_mm: float, *,
                     expected_area_mm2: float | None = None, before_exclude: np.ndarray | None = None,
                     what: str = "stage") -> StageDifference:
    """Register ``before_mm`` onto ``after_mm`` (both system frame) and find the hole in the after frame.

    ``before_exclude``: pixels of the before scan known to differ from the after scan other than by this
    stage's component (rarely needed; the registration finds the change itself).
    """
    reg = register_rigid(after_mm, before_mm, pitch_mm, moving_exclude=before_exclude, what=what)
    warped = warp_heights(before_mm, reg.moving_to_fixed, after_mm.shape, pitch_mm)
    diff = (after_mm - warped).astype(np.float32)
    fp_after = substrate_footprint(after_mm, pitch_mm, what=f"{what}: after scan")
    # Noise is measured where nothing changed, so a large component does not inflate the threshold.
    quiet = fp_after & ~reg.changed_fixed
    region = quiet if np.count_nonzero(quiet) >= 0.2 * np.count_nonzero(fp_after) else fp_after
    hole, thr, noise, ignored = extract_hole(diff, region, pitch_mm, expected_area_mm2=expected_area_mm2,
                                             what=what)
    return StageDifference(diff, hole, thr, noise, ignored, reg)
