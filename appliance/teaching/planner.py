# Planning: where and at what angle each taught component goes on a new substrate, in the new scan's frame.
"""From a template and a scan of a new bare substrate to one placement per taught stage.

The taught substrate is morphed onto the new one (morph.morph_substrate: rotation, shift, two scales), every
taught hole is warped through that transform, and the learned component is matched to each morphed hole,
starting from the taught placement's angle carried through the transform. The pixels near a hole that the
teaching scans did not see (StageTemplate.unknown) are warped with it and left out of the match. A placement
whose footprint would then hang over the new substrate's edge, or come nearer than a margin, is pulled inward
by the smallest shift (edge_margin.py; a step beyond the paper): each Placement records what that did
(edge_status, the shift, the clearance before and after), and the Plan counts it. A Planner keeps the
per-template work (the taught substrate's crop, fill and pyramids, the component's outline, each stage's
taught clearance) for a caller that plans many scans with one template.

Several component kinds: each stage is matched with the learned component of the kind it added, and its
Placement names that kind (``component``); a template of one kind names "component" throughout.

Frames: the new scan is repaired into the system frame, which keeps the scan's origin convention (pixel
(i, j) at i * pitch, j * pitch), so the placement mm are in the new scan file's own scan frame, whatever its
pitches. theta_deg is the rotation to apply to the component as it lies in its kind's component scan (ccw,
+x to +y), normalised to that kind's symmetry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from appliance.config.profiles import DEFAULT_KIND
from appliance.errors import MatchError
from appliance.matching.api import METHODS, ComponentModel, match, normalise_theta_deg
from appliance.matching.api import warm_up as matching_warm_up
from appliance.scanfile import Scan
from appliance.teaching import morph_kernels
from appliance.teaching.edge_margin import (
    STATUS_EXEMPT,
    STATUS_OFF,
    STATUS_SHIFTED,
    STATUS_UNRESOLVED,
    STATUSES,
    EdgeFit,
    EdgeMargin,
    SubstrateEdge,
    clearance_mm,
    component_outline_mm,
    fit_to_edge,
)
from appliance.teaching.edge_margin import warm_up as edge_warm_up
from appliance.teaching.geometry import MaskCrop, warp_mask_local
from appliance.teaching.half_turn import TurnDecision, keep_taught_half, taught_ambiguous
from appliance.teaching.morph import FULL_BAND_DEG, Morph, morph_substrate, prepare_taught
from appliance.teaching.registration import substrate_footprint
from appliance.teaching.teach import to_system
from appliance.teaching.template import Template

log = structlog.get_logger(__name__)

DEFAULT_EDGE_MARGIN = EdgeMargin()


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
    # The edge margin (edge_margin.py): x_mm, y_mm include the shift; the matched point is x_mm - dx.
    edge_status: str = STATUS_OFF
    edge_dx_mm: float = 0.0
    edge_dy_mm: float = 0.0
    edge_clearance_mm: float = math.nan        # of the footprint as matched (negative: over the edge)
    edge_clearance_after_mm: float = math.nan  # as placed
    component: str = DEFAULT_KIND               # the kind to place (theta_deg is relative to its scan)
    # A one-fold component's half-turn where the outline's fit did not keep it (half_turn.py); None: it did.
    turn: TurnDecision | None = None

    @property
    def offset_from_mapped_mm(self) -> float:
        return math.hypot(self.x_mm - self.mapped_x_mm, self.y_mm - self.mapped_y_mm)

    @property
    def edge_shift_mm(self) -> float:
        return math.hypot(self.edge_dx_mm, self.edge_dy_mm)

    def to_json(self) -> dict[str, Any]:
        return {
            "stage": self.stage, "component": self.component, "x_mm": round(self.x_mm, 4),
            "y_mm": round(self.y_mm, 4), "theta_deg": round(self.theta_deg, 4),
            "residual_px": self.residual_px, "residual_frac": round(self.residual_frac, 5),
            "scale": round(self.scale, 5), "symmetry": self.symmetry,
            "mapped_x_mm": round(self.mapped_x_mm, 4), "mapped_y_mm": round(self.mapped_y_mm, 4),
            "mapped_theta_deg": round(self.mapped_theta_deg, 4),
            "offset_from_mapped_mm": round(self.offset_from_mapped_mm, 4), "method": self.method,
            "edge": {"status": self.edge_status, "dx_mm": round(self.edge_dx_mm, 4),
                     "dy_mm": round(self.edge_dy_mm, 4), "shift_mm": round(self.edge_shift_mm, 4),
                     "clearance_mm": _finite_or_none(self.edge_clearance_mm),
                     "clearance_after_mm": _finite_or_none(self.edge_clearance_after_mm)},
            "orientation": None if self.turn is None else self.turn.to_json(),
        }


def _finite_or_none(v: float) -> float | None:
    return round(v, 4) if math.isfinite(v) else None


@dataclass(frozen=True)
class Plan:
    product: str
    placements: tuple[Placement, ...]
    morph: Morph
    edge_margin: EdgeMargin | None = None

    def edge_counts(self) -> dict[str, int]:
        """Placements by edge status (every status, zeros included), for counting what the margin did."""
        counts = dict.fromkeys(STATUSES, 0)
        for p in self.placements:
            counts[p.edge_status] += 1
        return counts

    def to_json(self) -> dict[str, Any]:
        m = self.morph
        edge: dict[str, Any] = {"policy": None if self.edge_margin is None else self.edge_margin.to_json()}
        edge.update(self.edge_counts())
        return {
            "product": self.product,
            "placements": [p.to_json() for p in self.placements],
            "substrate": {"theta_deg": round(m.theta_deg, 4), "scale_x": round(m.scale_x, 5),
                          "scale_y": round(m.scale_y, 5), "scale_axis_deg": round(m.scale_axis_deg, 3),
                          "iou": round(m.iou, 5),
                          "orientation": None if m.orientation is None else m.orientation.to_json()},
            "edge_margin": edge,
        }


class Planner:
    """plan() for one template, keeping what does not depend on the new scan (the taught substrate's crop,
    fill and pyramids, each kind's component model), so that an assembling daemon pays for it once, not per
    item. ``symmetry`` overrides the learned order of every kind.

    ``edge_margin``: the policy of edge_margin.py (default DEFAULT_EDGE_MARGIN), None for the paper's
    behaviour (placements as matched). ``band_deg``: the orientation band of morph.morph_substrate (new
    substrates arrive within it of the taught orientation; the plan reports the turn taken and any equally
    good ones in ``plan["substrate"]["orientation"]``). Not thread-safe to construct concurrently with use;
    once built, ``plan`` only reads it.
    """

    def __init__(self, template: Template, *, method: str | None = None, symmetry: int | None = None,
                 morph_scale: bool = True, edge_margin: EdgeMargin | None = DEFAULT_EDGE_MARGIN,
                 band_deg: float = FULL_BAND_DEG):
        self.method = method or template.method
        if not (math.isfinite(band_deg) and 0.0 < band_deg <= FULL_BAND_DEG):
            raise MatchError(f"orientation band must be in (0, {FULL_BAND_DEG:g}] degrees, got {band_deg!r}")
        self.band_deg = float(band_deg)
        if self.method not in METHODS:
            raise MatchError(f"unknown match method {self.method!r}; expected one of {', '.join(METHODS)}")
        if edge_margin is not None and not isinstance(edge_margin, EdgeMargin):
            raise MatchError(f"edge_margin must be an EdgeMargin or None, got {type(edge_margin).__name__}")
        self.template = template
        self.morph_scale = morph_scale
        assert template.components is not None
        self.models: dict[str, ComponentModel] = {kind: c.model(symmetry)
                                                  for kind, c in template.components.items()}
        self.model = self.models[template.kinds[0]]
        self.taught = prepare_taught(template.substrate_mm, template.substrate_mask, template.pitch_mm)
        # Each taught hole's bounding box, warped onto every new scan.
        self.hole_crops: tuple[MaskCrop | None, ...] = tuple(MaskCrop.of(st.hole) for st in template.stages)
        # ... and the pixels near it the teaching scans did not see (None: every pixel was seen).
        self.unknown_crops: tuple[MaskCrop | None, ...] = tuple(
            None if st.unknown is None else MaskCrop.of(st.unknown) for st in template.stages)
        self.edge_margin = edge_margin
        self.outlines_mm: dict[str, np.ndarray] = {}
        self.taught_clearance_mm: tuple[float, ...] = ()
        self.exempt: frozenset[int] = frozenset()
        if edge_margin is not None:
            self._prepare_edge(edge_margin)

    def _prepare_edge(self, policy: EdgeMargin) -> None:
        """Each kind's outline, and each stage's clearance as taught (an overhang there is meant)."""
        template = self.template
        self.outlines_mm = {kind: component_outline_mm(m) for kind, m in self.models.items()}
        taught_edge = SubstrateEdge(template.substrate_mask, f"template {template.product!r}")
        self.taught_clearance_mm = tuple(
            clearance_mm(self.outlines_mm[st.component], st.x_mm, st.y_mm, st.theta_deg,
                         taught_edge, template.pitch_mm,
                         what=f"template {template.product!r} stage {k}")
            for k, st in enumerate(template.stages, 1))
        self.exempt = frozenset(k for k, c in enumerate(self.taught_clearance_mm, 1)
                                if c < -policy.taught_overhang_mm)
        for k in sorted(self.exempt):
            log.info("plan.edge_exempt", product=template.product, stage=k,
                     taught_clearance_mm=round(self.taught_clearance_mm[k - 1], 2),
                     reason=f"taught more than {policy.taught_overhang_mm:g} mm over the substrate's edge")

    @property
    def outline_mm(self) -> np.ndarray | None:
        """The first kind's outline (None without an edge margin)."""
        return self.outlines_mm.get(self.template.kinds[0])

    def _edge_fit(self, k: int, x_mm: float, y_mm: float, theta_deg: float, new_fp: SubstrateEdge | None,
                  what: str) -> EdgeFit | None:
        policy = self.edge_margin
        outline = self.outlines_mm.get(self.template.stages[k - 1].component)
        if policy is None or outline is None or new_fp is None:
            return None
        pitch = self.template.pitch_mm
        if k in self.exempt:
            c = clearance_mm(outline, x_mm, y_mm, theta_deg, new_fp, pitch, what=what)
            return EdgeFit(STATUS_EXEMPT, 0.0, 0.0, c, c)
        fit = fit_to_edge(outline, x_mm, y_mm, theta_deg, new_fp, pitch, policy,
                          what=f"{what}: stage {k}")
        if fit.status == STATUS_SHIFTED:
            log.info("plan.edge_shifted", product=self.template.product, stage=k,
                     shift_mm=round(fit.shift_mm, 3), dx_mm=round(fit.dx_mm, 3), dy_mm=round(fit.dy_mm, 3),
                     clearance_mm=round(fit.clearance_mm, 3),
                     clearance_after_mm=round(fit.clearance_after_mm, 3), margin_mm=policy.margin_mm)
        elif fit.status == STATUS_UNRESOLVED:
            log.warning("plan.edge_unresolved", product=self.template.product, stage=k,
                        clearance_mm=round(fit.clearance_mm, 3), margin_mm=policy.margin_mm,
                        reason=f"no shift within {policy.max_shift_mm:g} mm keeps the margin: left as "
                               "matched")
        return fit

    def plan(self, new_scan: Scan, *, what: str = "new scan") -> Plan:
        """Placements for every taught stage on the substrate in ``new_scan`` (see module doc for frames)."""
        template, method = self.template, self.method
        pitch = template.pitch_mm
        new = to_system(new_scan, pitch, what)
        new_fp = substrate_footprint(new, pitch, what=what)
        morph = morph_substrate(template.substrate_mm, template.substrate_mask, new, new_fp, pitch,
                                allow_scale=self.morph_scale, what=what, taught=self.taught,
                                band_deg=self.band_deg)
        t = morph.taught_to_new
        # The new footprint prepared once for every stage's edge margin.
        new_edge = None if self.edge_margin is None else SubstrateEdge(new_fp, what)
        placements = []
        for k, stage in enumerate(template.stages, 1):
            model = self.models[stage.component]
            mapped_xy = t.apply([stage.x_mm, stage.y_mm])
            mapped_theta = normalise_theta_deg(stage.theta_deg + t.rotation_deg, model.symmetry)
            hole = warp_mask_local(self.hole_crops[k - 1], t, new.shape, pitch)
            if not hole.any():
                raise MatchError(f"{what}: stage {k}'s place falls outside the scan "
                                 f"(at x = {mapped_xy[0]:.1f} mm, y = {mapped_xy[1]:.1f} mm)")
            unknown = None
            if self.unknown_crops[k - 1] is not None:
                unknown = warp_mask_local(self.unknown_crops[k - 1], t, new.shape, pitch) & ~hole
                unknown = unknown if unknown.any() else None
            try:
                res = match(model, hole, method=method, theta0_deg=mapped_theta, hole_pitch_mm=pitch,
                            unknown=unknown)
            except MatchError as exc:
                raise MatchError(f"{what}: stage {k}: {exc}") from exc
            turn = None
            if model.symmetry == 1:
                res, turn = keep_taught_half(model, res, mapped_theta, hole, unknown, pitch,
                                             taught_ambiguous(template.source, k))
                if turn is not None:
                    log.info("plan_half_turn_kept", stage=k, matched_deg=round(turn.alternative_deg, 2),
                             taught_half_deg=round(turn.taken_deg, 2))
            x_mm, y_mm, theta_deg = float(res.x_mm), float(res.y_mm), float(res.theta_deg)
            fit = self._edge_fit(k, x_mm, y_mm, theta_deg, new_edge, what)
            edge = {} if fit is None else {
                "edge_status": fit.status, "edge_dx_mm": fit.dx_mm, "edge_dy_mm": fit.dy_mm,
                "edge_clearance_mm": fit.clearance_mm, "edge_clearance_after_mm": fit.clearance_after_mm}
            placements.append(Placement(
                stage=k, x_mm=x_mm + (0.0 if fit is None else fit.dx_mm),
                y_mm=y_mm + (0.0 if fit is None else fit.dy_mm), theta_deg=theta_deg,
                scale=float(res.scale), residual_px=int(res.residual_px),
                residual_frac=float(res.residual_frac), symmetry=int(model.symmetry),
                mapped_x_mm=float(mapped_xy[0]), mapped_y_mm=float(mapped_xy[1]),
                mapped_theta_deg=float(mapped_theta), method=method, component=stage.component, turn=turn,
                **edge))
        return Plan(template.product, tuple(placements), morph, self.edge_margin)


if TYPE_CHECKING:
    from appliance.config.profiles import ProductProfile


def edge_margin_policy(product: ProductProfile) -> EdgeMargin | None:
    """The product profile's [placement] edge margin as the planner's policy (None: placements as matched)."""
    p = product.placement
    if not p.edge_margin:
        return None
    return EdgeMargin(margin_mm=p.edge_margin_mm, max_shift_mm=p.edge_max_shift_mm,
                      taught_overhang_mm=p.edge_taught_overhang_mm)


def product_planner(template: Template, product: ProductProfile, *, method: str | None = None) -> Planner:
    """The Planner a product profile asks for: its [matching] search (unless ``method`` overrides it),
    [component] symmetry (for every kind), [matching] morph_substrate and orientation_band_deg, and
    [placement] edge margin. The daemon and the offline `appliance plan/show --product-profile` both build
    theirs here, so the two plan alike."""
    if template.product != product.label:
        raise MatchError(f"{product.source or 'the product profile'} is for product {product.label!r}, "
                         f"but the template is {template.product!r}")
    sym = product.component.symmetry
    return Planner(template, method=method or product.matching.search,
                   symmetry=None if sym == "auto" else int(sym),
                   morph_scale=product.matching.morph_substrate, edge_margin=edge_margin_policy(product),
                   band_deg=product.matching.orientation_band_deg)


def plan(template: Template, new_scan: Scan, *, method: str | None = None, symmetry: int | None = None,
         morph_scale: bool = True, edge_margin: EdgeMargin | None = DEFAULT_EDGE_MARGIN,
         band_deg: float = FULL_BAND_DEG, what: str = "new scan") -> Plan:
    """Placements for every taught stage on the substrate in ``new_scan`` (see module doc for frames).

    ``method``: the search (default: the template's); ``symmetry``: override of the learned order;
    ``morph_scale``: scale the template to the new substrate (False: rotation and shift only);
    ``edge_margin``: keep placements off the substrate's edge (None: as matched).
    One-off: a caller planning many scans with one template keeps a Planner instead.
    """
    return Planner(template, method=method, symmetry=symmetry, morph_scale=morph_scale,
                   edge_margin=edge_margin, band_deg=band_deg).plan(new_scan, what=what)


def warm_up() -> None:
    """Compile or load the morphing and matching kernels (a daemon calls this before READY)."""
    morph_kernels.warm_up()
    matching_warm_up()
    edge_warm_up()


def placements_array(p: Plan) -> np.ndarray:
    """[n, 3] of x_mm, y_mm, theta_deg (for callers that draw or compare plans)."""
    return np.array([[q.x_mm, q.y_mm, q.theta_deg] for q in p.placements], dtype=np.float64)
