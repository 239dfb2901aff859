# Teaching by example: from the bare substrate, one scan per added component and one per kind, a Template.
"""The teaching pipeline (paper, Section 3).

Scans: S0 the bare substrate, S1 after the first component was added by hand, S2 after the second, ...; one
component scan per component kind (a component lying as its dispenser presents it). Every scan is repaired
into the system frame first (raw or already repaired scans are both accepted; the system frame keeps the
scan's origin, so mm agree).

For stage k the difference S_k - S_(k-1) gives the hole in S_k's frame (difference.stage_difference). S_k is
then registered directly onto S0 (starting from the chained estimate, with every earlier hole excluded), the
hole is mapped into S0's frame, and the learned components are matched to it there: the taught placement. So
all stages share one frame, and registration errors do not accumulate along the chain. Pixels near the hole
that either scan missed (a box wall or the component itself hides them from the oblique camera, a dropout)
are unknown: the match leaves them out, and the template keeps them (StageTemplate.unknown) for planning.

Several component kinds (ham, cheese, tomato): which kind a stage added is decided by how well each fits its
hole: a kind is tried when the hole is of its size (difference.AREA_RATIO_LIMITS), the one the matcher fits
with the least mismatch (residual_frac) is taken, and a stage no kind fits within KIND_RESIDUAL_LIMIT is
refused, naming each kind's residual. Components may lie on earlier ones: the hole is where the heights rose,
on whatever was there. A template of one kind ("component") is taught the same way.

Wrong examples are refused with the reason, before anything is saved (difference.py): scans at different
scales, a stage that does not match the previous scan (a different substrate), nothing added, more than one
component added, and (here) an added shape no kind fits.

Where a registration leaves the turn ambiguous (a round pizza, a square slice, an empty tray: equally good
fits at several turns), the turn nearest the operator's re-seat is taken (no turn onto the previous scan; the
chained estimate onto the bare substrate), and each stage's StageRegistration records how many equally good
turns there were, which was taken and the others.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from appliance.config.profiles import DEFAULT_KIND
from appliance.errors import ImagingError, MatchError, TemplateError
from appliance.imaging.repair import repair_scan
from appliance.matching.api import DEFAULT_MAX_SCALE_CHANGE, ComponentModel, MatchResult, match
from appliance.scanfile import Scan
from appliance.teaching.component import learn_component
from appliance.teaching.difference import AREA_RATIO_LIMITS, stage_difference
from appliance.teaching.geometry import Affine2D, bbox_slices, disc_kernel, warp_heights, warp_mask
from appliance.teaching.half_turn import TurnDecision, component_heights, decide_half_turn
from appliance.teaching.registration import CHANGE_DILATE_MM, register_rigid, substrate_footprint
from appliance.teaching.template import (
    KIND_NAME_RE,
    MAX_KINDS,
    LearnedComponent,
    StageRegistration,
    StageTemplate,
    Template,
)
from firmware_io.runtime import clock

DEFAULT_SYSTEM_PITCH_MM = 0.5
TEMPLATE_MARGIN_MM = 15.0       # kept around the substrate (and any overhanging component) in the template
KIND_RESIDUAL_LIMIT = 0.25      # the matcher's mismatch / hole area: above it, the kind does not fit the hole


def to_system(scan: Scan, pitch_mm: float, what: str) -> np.ndarray:
    """The scan's heights repaired into the system frame; same origin, so mm coordinates agree."""
    try:
        return repair_scan(scan, system_pitch_mm=pitch_mm).range_mm
    except ImagingError as exc:
        raise ImagingError(f"{what}: {exc}") from exc


def component_scans(components: Scan | Mapping[str, Scan]) -> dict[str, Scan]:
    """Kind name -> component scan: one Scan is the single kind DEFAULT_KIND. Names are checked."""
    if isinstance(components, Scan):
        return {DEFAULT_KIND: components}
    scans = dict(components)
    if not scans:
        raise TemplateError("teaching needs at least one component scan")
    if len(scans) > MAX_KINDS:
        raise TemplateError(f"{len(scans)} component kinds: at most {MAX_KINDS}")
    for kind, scan in scans.items():
        if not isinstance(kind, str) or not KIND_NAME_RE.fullmatch(kind):
            raise TemplateError(f"component kind name {kind!r}: use 1-32 of letters, digits, _ and - (a "
                                f"letter or digit first)")
        if not isinstance(scan, Scan):
            raise TemplateError(f"component kind {kind!r}: expected a scan, got {type(scan).__name__}")
    return scans


def unseen_near(diff_mm: np.ndarray, hole: np.ndarray, reach_px: int) -> np.ndarray:
    """The pixels within ``reach_px`` of ``hole`` where the difference has no data (either scan missed
    them: a wall's or the component's own shadow, a dropout): whether the component lies there is unknown."""
    near = cv2.dilate(hole.astype(np.uint8), disc_kernel(int(reach_px))).astype(bool)
    return near & ~np.isfinite(diff_mm) & ~hole


def _fit_kind(models: Mapping[str, ComponentModel], areas_mm2: Mapping[str, float], hole: np.ndarray,
              pitch_mm: float, method: str, what: str,
              unknown: np.ndarray | None = None) -> tuple[str, MatchResult]:
    """The kind that fits ``hole`` best (``unknown``: pixels nobody saw, left out), and its fit; MatchError
    naming every kind's fit when none does."""
    hole_mm2 = float(np.count_nonzero(hole)) * pitch_mm**2
    lo, hi = AREA_RATIO_LIMITS
    fits: list[tuple[float, str, MatchResult]] = []
    why: list[str] = []
    for kind, model in models.items():
        ratio = hole_mm2 / areas_mm2[kind]
        if not lo <= ratio <= hi:
            why.append(f"{kind} the wrong size (the shape is {ratio:.2f} times its area)")
            continue
        try:
            res = match(model, hole, method=method, hole_pitch_mm=pitch_mm,
                        unknown=unknown if unknown is not None and unknown.any() else None)
        except MatchError as exc:
            raise MatchError(f"{what}: {kind}: {exc}") from exc
        fits.append((float(res.residual_frac), kind, res))
        why.append(f"{kind} residual {res.residual_frac:.2f}")
    best = min(fits, key=lambda f: f[0], default=None)
    if best is None or best[0] > KIND_RESIDUAL_LIMIT:
        raise MatchError(f"{what}: no component kind fits the added shape ({hole_mm2:.0f} mm^2): "
                         f"{', '.join(why)} (limit {KIND_RESIDUAL_LIMIT:.2f})")
    return best[1], best[2]


def teach(product: str, substrate: Scan, stages: Sequence[Scan], components: Scan | Mapping[str, Scan], *,
          method: str = "improved", pitch_mm: float = DEFAULT_SYSTEM_PITCH_MM, symmetry: int | None = None,
          names: dict[str, object] | None = None) -> Template:
    """Build the template of ``product`` from its teaching scans.

    ``components``: one component scan (the single kind "component"), or kind name -> component scan in
    teaching order (the first is Template.component). ``symmetry`` overrides every kind's detected order.
    ``names``: where the scans came from (file names), for messages and the template's source record:
    keys "substrate", "stages" (a list), and "component" (one kind) or "components" (kind -> name).
    """
    names = dict(names or {})
    sub_name = str(names.get("substrate", "substrate scan"))
    stage_names = [str(n) for n in names.get("stages", [])] or [f"stage {k} scan" for k in  # type: ignore
                                                                 range(1, len(stages) + 1)]
    scans = component_scans(components)
    given = names.get("components")
    given = given if isinstance(given, Mapping) else {}
    single = str(names.get("component", "component scan"))
    comp_names = {kind: str(given.get(kind, single if len(scans) == 1 else f"{kind} component scan"))
                  for kind in scans}
    if not stages:
        raise ImagingError("teaching needs at least one stage scan (the substrate with one component added)")

    comp_mm = {kind: to_system(scan, pitch_mm, comp_names[kind]) for kind, scan in scans.items()}
    learned: dict[str, LearnedComponent] = {
        kind: learn_component(comp_mm[kind], pitch_mm, symmetry=symmetry, what=comp_names[kind])
        for kind in scans}
    comp_heights = {kind: component_heights(comp_mm[kind], c) for kind, c in learned.items()}
    models = {kind: c.model() for kind, c in learned.items()}
    areas = {kind: c.area_mm2 for kind, c in learned.items()}
    s0 = to_system(substrate, pitch_mm, sub_name)
    fp0 = substrate_footprint(s0, pitch_mm, what=sub_name)

    prev = s0
    prev_name = f"the substrate scan ({sub_name})"
    prev_to_0 = Affine2D.identity()
    holes0: list[np.ndarray] = []
    diffs0: list[np.ndarray] = []
    fits = []
    turns: list[TurnDecision | None] = []
    union0 = np.zeros(s0.shape, bool)
    unknowns0: list[np.ndarray] = []
    dilate = disc_kernel(round(CHANGE_DILATE_MM / pitch_mm))
    # Unseen pixels matter as far as a component could reach from its hole.
    reach_px = math.ceil(max(max(c.mask.shape) for c in learned.values()) * (1.0 + DEFAULT_MAX_SCALE_CHANGE))
    for k, scan in enumerate(stages, 1):
        what = f"stage {k} ({stage_names[k - 1]})"
        after = to_system(scan, pitch_mm, what)
        d = stage_difference(prev, after, pitch_mm, expected_area_mm2=list(areas.values()), what=what,
                             before_what=prev_name)
        # S_k -> S0: chain estimate, then a direct registration excluding every component added so far.
        init = prev_to_0.compose(d.registration.moving_to_fixed.inverse())
        known = warp_mask(union0, init.inverse(), after.shape, pitch_mm) | d.hole
        known = cv2.dilate(known.astype(np.uint8), dilate).astype(bool)
        reg0 = register_rigid(s0, after, pitch_mm, init=init, moving_exclude=known, what=what)
        k_to_0 = reg0.moving_to_fixed
        hole0 = warp_mask(d.hole, k_to_0, s0.shape, pitch_mm)
        if not hole0.any():
            raise ImagingError(f"{what}: the added component lies outside the bare substrate's scan")
        holes0.append(hole0)
        diffs0.append(warp_heights(d.diff_mm, k_to_0, s0.shape, pitch_mm))
        unknown0 = warp_mask(unseen_near(d.diff_mm, d.hole, reach_px), k_to_0, s0.shape, pitch_mm) & ~hole0
        unknowns0.append(unknown0)
        union0 |= hole0
        kind, res = _fit_kind(models, areas, hole0, pitch_mm, method, what, unknown0)
        turn = None
        if models[kind].symmetry == 1:
            res, turn = decide_half_turn(models[kind], res, hole0, diffs0[-1], *comp_heights[kind],
                                         learned[kind].ref_xy_mm, pitch_mm,
                                         unknown0 if unknown0.any() else None)
        turns.append(turn)
        prev_reg = d.registration
        fits.append((kind, res, d.threshold_mm, d.noise_mm, StageRegistration(
            prev_reg.orientations, prev_reg.theta_deg, prev_reg.alternatives_deg,
            reg0.orientations, reg0.theta_deg, reg0.alternatives_deg)))
        prev, prev_to_0, prev_name = after, k_to_0, what

    # Keep the substrate and every hole with a margin; the crop's pixel (0, 0) is the substrate frame origin.
    rows, cols = bbox_slices(fp0 | union0, round(TEMPLATE_MARGIN_MM / pitch_mm))
    origin = np.array([rows.start * pitch_mm, cols.start * pitch_mm])
    stage_templates = tuple(
        StageTemplate(hole=np.ascontiguousarray(h[rows, cols]), diff_mm=np.ascontiguousarray(df[rows, cols]),
                      x_mm=res.x_mm - origin[0], y_mm=res.y_mm - origin[1], theta_deg=res.theta_deg,
                      scale=res.scale, residual_frac=res.residual_frac, threshold_mm=thr, noise_mm=noise,
                      registration=reg, component=kind, unknown=np.ascontiguousarray(u[rows, cols]))
        for h, df, u, (kind, res, thr, noise, reg) in zip(holes0, diffs0, unknowns0, fits, strict=True))
    first = next(iter(learned))
    source = {"substrate": sub_name, "stages": stage_names, "component": comp_names[first],
              "component_orientation_deg": learned[first].orientation_deg}
    if len(learned) > 1 or first != DEFAULT_KIND:
        source["components"] = comp_names
        source["components_orientation_deg"] = {kind: c.orientation_deg for kind, c in learned.items()}
    if any(turns):
        # A one-fold component's half-turn as the heights decided it, by stage (1-based).
        source["half_turns"] = {str(k): t.to_json() for k, t in enumerate(turns, 1) if t is not None}
    return Template(product=product, pitch_mm=float(pitch_mm),
                    substrate_mm=np.ascontiguousarray(s0[rows, cols], dtype=np.float32),
                    substrate_mask=np.ascontiguousarray(fp0[rows, cols]),
                    substrate_origin_mm=(float(origin[0]), float(origin[1])), stages=stage_templates,
                    component=learned[first], method=method, created_unix_s=clock.now_s(), source=source,
                    components=learned)
