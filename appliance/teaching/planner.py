# Planning: where and at what angle each taught component goes on a new substrate, in the new scan's frame.
"""From a template and a scan of a new bare substrate to one placement per taught stage.

The taught substrate is morphed onto the new one (morph.morph_substrate: rotation, shift, two scales), every
taught hole is warped through that transform, and the learned component is matched to each morphed hole,
starting from the taught placement's angle carried through the transform. A Planner keeps the per-template
work (the taught substrate's crop, fill and pyramids) for a caller that plans many scans with one template.

Frames: the new scan is repaired into the system frame, which keeps the scan's origin convention (pixel
(i, j) at i * pitch, j * pitch), so the placement mm are in the new scan file's own scan frame, whatever its
pitches. theta_deg is the rotation to apply to the component as it lies in the component scan (ccw, +x to
+y), normalised to the component's symmetry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.errors import MatchError
from appliance.matching.api import METHODS, match, normalise_theta_deg
from appliance.matching.api import warm_up as matching_warm_up
from appliance.scanfile import Scan
from appliance.teaching import morph_kernels
from appliance.teaching.geometry import warp_mask
from appliance.teaching.morph import Morph, morph_substrate, prepare_taught
from appliance.teaching.registration import substrate_footprint
from appliance.teaching.teach import to_system
from appliance.teaching.template import Template


@dataclass(frozen=True)
class Placement:
    stage: int
    x_mm: float                 # where the component's reference point goes (new scan frame)
    y_mm: float
    theta_deg: float            # rotation of the component as it lies in the component scan
    scale: float                # matcher's size factor (component vs hole)
    residual_px: int            # matcher's mismatched area
    residual_frac: float        # ... relative to the hole's area; large = a poor fit, refuse to place
    symmetry: int
    mapped_x_mm: float          # the taught placement carried through the morph, before matching
    mapped_y_mm: float
    mapped_theta_deg: float
    method: str

    @property
    def offset_from_mapped_mm(self) -> float:
        return math.hypot(self.x_mm - self.mapped_x_mm, self.y_mm - self.mapped_y_mm)

    def to_json(self) -> dict[str, Any]:
        return {
            "stage": self.stage, "x_mm": round(self.x_mm, 4), "y_mm": round(self.y_mm, 4),
            "theta_deg": round(self.theta_deg, 4), "residual_px": self.residual_px,
            "residual_frac": round(self.residual_frac, 5), "scale": round(self.scale, 5),
            "symmetry": self.symmetry, "mapped_x_mm": round(self.mapped_x_mm, 4),
            "mapped_y_mm": round(self.mapped_y_mm, 4), "mapped_theta_deg": round(self.mapped_theta_deg, 4),
            "offset_from_mapped_mm": round(self.offset_from_mapped_mm, 4), "method": self.method,
        }


@dataclass(frozen=True)
class Plan:
    product: str
    placements: tuple[Placement, ...]
    morph: Morph

    def to_json(self) -> dict[str, Any]:
        m = self.morph
        return {
            "product": self.product,
            "placements": [p.to_json() for p in self.placements],
            "substrate": {"theta_deg": round(m.theta_deg, 4), "scale_x": round(m.scale_x, 5),
                          "scale_y": round(m.scale_y, 5), "scale_axis_deg": round(m.scale_axis_deg, 3),
                          "iou": round(m.iou, 5)},
        }


class Planner:
    """plan() for one template, keeping what does not depend on the new scan (the taught substrate's crop,
    fill and pyramids, the component model), so that an assembling daemon pays for it once, not per item.

    Not thread-safe to construct concurrently with use; once built, ``plan`` only reads it.
    """

    def __init__(self, template: Template, *, method: str | None = None, symmetry: int | None = None,
                 morph_scale: bool = True):
        self.method = method or template.method
        if self.method not in METHODS:
            raise MatchError(f"unknown match method {self.method!r}; expected one of {', '.join(METHODS)}")
        self.template = template
        self.morph_scale = morph_scale
        self.model = template.component.model(symmetry)
        self.taught = prepare_taught(template.substrate_mm, template.substrate_mask, template.pitch_mm)

    def plan(self, new_scan: Scan, *, what: str = "new scan") -> Plan:
        """Placements for every taught stage on the substrate in ``new_scan`` (see module doc for frames)."""
        template, model, method = self.template, self.model, self.method
        pitch = template.pitch_mm
        new = to_system(new_scan, pitch, what)
        new_fp = substrate_footprint(new, pitch, what=what)
        morph = morph_substrate(template.substrate_mm, template.substrate_mask, new, new_fp, pitch,
                                allow_scale=self.morph_scale, what=what, taught=self.taught)
        t = morph.taught_to_new
        placements = []
        for k, stage in enumerate(template.stages, 1):
            mapped_xy = t.apply([stage.x_mm, stage.y_mm])
            mapped_theta = normalise_theta_deg(stage.theta_deg + t.rotation_deg, model.symmetry)
            hole = warp_mask(stage.hole, t, new.shape, pitch)
            if not hole.any():
                raise MatchError(f"{what}: stage {k}'s place falls outside the scan "
                                 f"(at x = {mapped_xy[0]:.1f} mm, y = {mapped_xy[1]:.1f} mm)")
            try:
                res = match(model, hole, method=method, theta0_deg=mapped_theta, hole_pitch_mm=pitch)
            except MatchError as exc:
                raise MatchError(f"{what}: stage {k}: {exc}") from exc
            placements.append(Placement(
                stage=k, x_mm=float(res.x_mm), y_mm=float(res.y_mm), theta_deg=float(res.theta_deg),
                scale=float(res.scale), residual_px=int(res.residual_px),
                residual_frac=float(res.residual_frac), symmetry=int(model.symmetry),
                mapped_x_mm=float(mapped_xy[0]), mapped_y_mm=float(mapped_xy[1]),
                mapped_theta_deg=float(mapped_theta), method=method))
        return Plan(template.product, tuple(placements), morph)


def plan(template: Template, new_scan: Scan, *, method: str | None = None, symmetry: int | None = None,
         morph_scale: bool = True, what: str = "new scan") -> Plan:
    """Placements for every taught stage on the substrate in ``new_scan`` (see module doc for frames).

    ``method``: the search (default: the template's); ``symmetry``: override of the learned order;
    ``morph_scale``: scale the template to the new substrate (False: rotation and shift only).
    One-off: a caller planning many scans with one template keeps a Planner instead.
    """
    return Planner(template, method=method, symmetry=symmetry, morph_scale=morph_scale).plan(new_scan,
                                                                                            what=what)


def warm_up() -> None:
    """Compile or load the morphing and matching kernels (a daemon calls this before READY)."""
    morph_kernels.warm_up()
    matching_warm_up()


def placements_array(p: Plan) -> np.ndarray:
    """[n, 3] of x_mm, y_mm, theta_deg (for callers that draw or compare plans)."""
    return np.array([[q.x_mm, q.y_mm, q.theta_deg] for q in p.placements], dtype=np.float64)
