# Table 1 scores from an inspection scan of the assembled product, without the simulation's truth.
"""Inspection scoring: what a real line would use to reject a bad product.

Inputs: the product scanned again after assembly (the after scan), the substrate's scan before assembly (the
before scan, the frame the plan's placements are in), the plan's targets (x_mm, y_mm, theta_deg: where the
component's reference point goes and how the component is turned from how it lay in the component scan) and
the learned component (footprint mask at the system pitch, reference point, symmetry).

1. Both scans are repaired into the system frame at the component's pitch. The before scan is registered
   onto the after scan (appliance.teaching.registration: full-circle search, ECC refinement, the added
   components found and excluded). When both scans carry belt_x0_mm the belt offset is tried first as the
   initial guess, and the full search is run as well if that fit is poor.
2. The difference surface (after - registered before) rose by more than max(MIN_RISE_MM, NOISE_K sigma of
   its noise over the quiet substrate) where a component was added. The rise is opened and closed against
   speckle and outline slivers; blobs smaller than MIN_PART_FRAC of the component's area are crumbs or noise.
3. Each blob holds floor(area / component area) components (at least one), or one more when the fitted
   shapes explain the blob clearly better with it (stacked components). A blob of several touching
   components is split by assigning its pixels to the nearest of that many centres, started at the nearest
   targets and moved by a few k-means rounds (so displaced components split where they really touch).
4. The learned component is matched to each part (appliance.matching), giving its pose; touching
   components are then re-split by their fitted shapes and fitted again until the fits settle; the found
   components are assigned to targets by the smallest total distance. The placed footprint is the learned
   component drawn at the found pose (so overlaps between touching components can be seen), the target
   footprint the same mask at the target pose, the substrate the before scan's footprint.
5. Each is scored by appliance.inspection.table1 against the others found; a target with no component is
   reported missing (0, "not found in inspection scan").

Components already on the substrate before this stage (product B's cucumbers) are substrate to the
difference: overlap with them is only judged when their footprints are given as ``neighbours`` (for example
``footprints_of`` the previous stage's inspection, whose after scan is this stage's before scan). Two
components stacked by more than half most of their area look like one.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from appliance.errors import ImagingError, MatchError
from appliance.inspection.table1 import (
    DEFAULT_THRESHOLDS,
    MAX_SCORE,
    N_SCORES,
    ScoreResult,
    ScoreSummary,
    ScoringError,
    Table1Thresholds,
    score_component,
    summarise,
)
from appliance.matching.api import ComponentModel, angle_error_deg, match
from appliance.scanfile import Scan
from appliance.teaching.difference import CLOSE_RADIUS_MM, MIN_RISE_MM, NOISE_K, OPEN_RADIUS_MM, robust_sigma
from appliance.teaching.geometry import (
    Affine2D,
    disc_kernel,
    fill_holes,
    largest_blobs,
    warp_heights,
    warp_mask,
)
from appliance.teaching.registration import Registration, register_rigid, substrate_footprint
from appliance.teaching.teach import to_system
from appliance.teaching.template import LearnedComponent

# A blob smaller than this share of the component's area is a crumb, a registration sliver or noise.
MIN_PART_FRAC = 0.3
# Rounds of k-means moving the split centres from the targets to the components that touch.
SPLIT_ROUNDS = 8
# A blob larger than a whole number of components by this share of one may hold one more (stacked ones).
MIN_EXTRA_AREA_FRAC = 0.2
# ... which is believed when it lowers |blob xor drawn components| by more than this share of a component.
EXTRA_COMPONENT_COST = 0.15
# Touching components: rounds of re-splitting by the fitted shapes, until no fit moves by more than
# GROUP_SETTLED_MM (a degree of turn counted as GROUP_DEG_AS_MM: about what it moves a 40 mm slice's ends).
GROUP_REFINE_ROUNDS = 4
GROUP_SETTLED_MM = 0.1
GROUP_DEG_AS_MM = 0.3
# A registration from the belt offset with a larger height residual (robust sigma) is retried from scratch.
MAX_INIT_RESIDUAL_MM = 0.5
# Optimal target assignment is searched exhaustively up to this many targets or parts; beyond, greedily.
MAX_EXHAUSTIVE_ASSIGN = 7
# Pixels missing in the before scan this far outside its substrate are bare belt (height 0).
BELT_FILL_MARGIN_MM = 3.0


class InspectionError(ImagingError):
    """An inspection scan cannot be scored (no substrate, registration failed, bad targets)."""


@dataclass(frozen=True)
class InspectionTarget:
    """Where a component should go, in the before scan's frame (a plan placement has the same fields)."""

    x_mm: float
    y_mm: float
    theta_deg: float


@dataclass(frozen=True)
class FoundComponent:
    """A component found in the after scan (after-scan frame) and the fit behind it."""

    x_mm: float
    y_mm: float
    theta_deg: float
    part_area_mm2: float     # its share of the rise
    residual_frac: float     # matcher's mismatch / part area


@dataclass(frozen=True)
class InspectionResult:
    results: list[ScoreResult]                # one per target, in the targets' order
    found: list[FoundComponent | None]        # the component assigned to each target (None = missing)
    unexpected: list[FoundComponent]          # found but assigned to no target (an extra or foreign item)
    summary: ScoreSummary
    before_to_after: Affine2D                 # before-scan mm -> after-scan mm
    registration_residual_mm: float
    threshold_mm: float
    noise_mm: float
    after_shape: tuple[int, int]              # the after scan's system-frame raster (for footprints_of)

    def to_json(self) -> dict[str, Any]:
        def pose(f: FoundComponent | None):
            return None if f is None else {"x_mm": round(f.x_mm, 3), "y_mm": round(f.y_mm, 3),
                                           "theta_deg": round(f.theta_deg, 3),
                                           "residual_frac": round(f.residual_frac, 4)}

        return {"components": [dict(r.to_json(), found=pose(f)) for r, f in zip(self.results, self.found,
                                                                                  strict=True)],
                "unexpected": [pose(f) for f in self.unexpected], "summary": self.summary.to_json(),
                "registration_residual_mm": round(self.registration_residual_mm, 4),
                "threshold_mm": round(self.threshold_mm, 4), "noise_mm": round(self.noise_mm, 4)}


def _model(component: LearnedComponent | ComponentModel) -> ComponentModel:
    if isinstance(component, LearnedComponent):
        return component.model()
    if isinstance(component, ComponentModel):
        return component
    raise InspectionError(f"inspection: component must be a LearnedComponent or ComponentModel, got "
                          f"{type(component).__name__}")


def _targets(targets: Sequence[Any]) -> list[InspectionTarget]:
    out = []
    for k, t in enumerate(targets):
        try:
            x, y, th = (t.x_mm, t.y_mm, t.theta_deg) if hasattr(t, "x_mm") else t
            tt = InspectionTarget(float(x), float(y), float(th))
        except (TypeError, ValueError) as exc:
            raise InspectionError(f"inspection: target {k} must have x_mm, y_mm, theta_deg, got {t!r}"
                                  ) from exc
        if not all(math.isfinite(v) for v in (tt.x_mm, tt.y_mm, tt.theta_deg)):
            raise InspectionError(f"inspection: target {k} is not finite: {tt}")
        out.append(tt)
    if not out:
        raise InspectionError("inspection: no targets to inspect")
    return out


def draw_component(model: ComponentModel, x_mm: float, y_mm: float, theta_deg: float,
                   shape: tuple[int, int]) -> np.ndarray:
    """The component's footprint with its reference point at (x_mm, y_mm), turned by theta_deg."""
    t = Affine2D.rigid(theta_deg, np.array(model.ref_xy_mm), np.array([x_mm, y_mm]))
    return warp_mask(np.asarray(model.mask, bool), t, shape, model.pitch_mm)


def _register(after: np.ndarray, before: np.ndarray, pitch: float, init: Affine2D | None,
              what: str) -> Registration:
    """before -> after; the belt-offset guess first when there is one, the full search if it fits poorly."""
    try:
        if init is not None:
            reg = register_rigid(after, before, pitch, init=init, what=what)
            if reg.residual_mm <= MAX_INIT_RESIDUAL_MM:
                return reg
            full = register_rigid(after, before, pitch, what=what)
            return full if full.residual_mm < reg.residual_mm else reg
        return register_rigid(after, before, pitch, what=what)
    except ImagingError as exc:
        raise InspectionError(f"{what}: cannot register the scan before assembly onto the one after: "
                              f"{exc}") from exc


def _belt_offset(before: Scan, after: Scan) -> Affine2D | None:
    """Row 0 of each scan is at belt position belt_x0_mm: an unmoved product is offset by the difference."""
    b, a = before.meta.get("belt_x0_mm"), after.meta.get("belt_x0_mm")
    try:
        if b is None or a is None or not (math.isfinite(float(a)) and math.isfinite(float(b))):
            return None
        return Affine2D.translation(float(b) - float(a), 0.0)
    except (TypeError, ValueError):
        return None


def _split(blob: np.ndarray, n: int, seeds_mm: list[np.ndarray], pitch: float) -> list[np.ndarray]:
    """Split a blob into n parts by nearest centre, centres started at seeds_mm and moved by k-means."""
    ii, jj = np.nonzero(blob)
    pts = np.stack([ii * pitch, jj * pitch], axis=1)
    centres = [np.asarray(s, float) for s in seeds_mm[:n]]
    while len(centres) < n:   # more components than targets nearby: farthest point from the centres
        d = np.min([np.hypot(*(pts - c).T) for c in centres], axis=0) if centres else np.zeros(len(pts))
        centres.append(pts[int(np.argmax(d))])
    c = np.array(centres)
    label = np.zeros(len(pts), int)
    for _ in range(SPLIT_ROUNDS):
        d2 = ((pts[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
        label = np.argmin(d2, axis=1)
        new = np.array([pts[label == k].mean(axis=0) if np.any(label == k) else c[k] for k in range(n)])
        if np.allclose(new, c, atol=0.1 * pitch):
            break
        c = new
    parts = []
    for k in range(n):
        m = np.zeros(blob.shape, bool)
        m[ii[label == k], jj[label == k]] = True
        if m.any():
            parts.append(m)
    return parts


def _fit(part: np.ndarray, theta0_deg: float | None, t_after, model: ComponentModel, method: str,
         what: str) -> FoundComponent:
    """Match the component to one part of the rise, starting from the nearest target's angle."""
    pitch = model.pitch_mm
    if theta0_deg is None:
        ii, jj = np.nonzero(part)
        c_mm = np.array([ii.mean(), jj.mean()]) * pitch
        theta0_deg = min(t_after, key=lambda t: float(np.hypot(*(t[0] - c_mm))))[1]
    try:
        res = match(model, part, method=method, theta0_deg=theta0_deg, hole_pitch_mm=pitch)
    except MatchError as exc:
        raise InspectionError(f"{what}: cannot fit the component to a part of the rise: {exc}") from exc
    return FoundComponent(float(res.x_mm), float(res.y_mm), float(res.theta_deg),
                          float(np.count_nonzero(part)) * pitch**2, float(res.residual_frac))


def _refine_group(blob: np.ndarray, fits: list[FoundComponent], t_after, model: ComponentModel, method: str,
                  what: str) -> list[FoundComponent]:
    """Re-split a blob of touching components by the fitted shapes and fit again, a few rounds.

    A straight k-means border cuts two ellipses lying across each other badly; each drawn fit claims the
    blob pixels it covers (the shared ones go to both, as the eye sees them), the rest go to the nearest.
    """
    shape = blob.shape
    for _ in range(GROUP_REFINE_ROUNDS):
        drawn = [draw_component(model, f.x_mm, f.y_mm, f.theta_deg, shape) for f in fits]
        dist = np.stack([cv2.distanceTransform((~d).astype(np.uint8), cv2.DIST_L2, 3) for d in drawn])
        owner = np.argmin(dist, axis=0)
        uncovered = blob & ~np.logical_or.reduce(drawn)
        new = []
        for k, (f, d) in enumerate(zip(fits, drawn, strict=True)):
            part = (blob & d) | (uncovered & (owner == k))
            new.append(_fit(part, f.theta_deg, t_after, model, method, what) if part.any() else f)
        moved = max(max(math.hypot(a.x_mm - b.x_mm, a.y_mm - b.y_mm),
                        angle_error_deg(a.theta_deg, b.theta_deg, max(model.symmetry, 1)) * GROUP_DEG_AS_MM)
                    for a, b in zip(fits, new, strict=True))
        fits = new
        if moved < GROUP_SETTLED_MM:
            break
    return fits


def _fit_group(blob: np.ndarray, n: int, t_after, model: ComponentModel, method: str, what: str,
               ) -> list[FoundComponent]:
    if n == 1:
        return [_fit(blob, None, t_after, model, method, what)]
    pitch = model.pitch_mm
    ii, jj = np.nonzero(blob)
    pts = np.stack([ii * pitch, jj * pitch], axis=1)
    near = sorted(t_after, key=lambda t: float(np.min(np.hypot(*(pts - t[0]).T))))
    fits = [_fit(part, None, t_after, model, method, what)
            for part in _split(blob, n, [t[0] for t in near], pitch)]
    return _refine_group(blob, fits, t_after, model, method, what)


def _fit_blob(blob: np.ndarray, area_ratio: float, t_after, model: ComponentModel, method: str, what: str,
              ) -> list[FoundComponent]:
    """The components in one blob of the rise: as many as its area says, or one more when that explains
    the blob much better (components stacked by half their area leave a blob of 1.5 components)."""
    n_lo = max(1, math.floor(area_ratio))
    counts = [n_lo] if area_ratio - n_lo < MIN_EXTRA_AREA_FRAC else [n_lo, n_lo + 1]
    area_px = float(np.count_nonzero(model.mask))
    best: tuple[float, list[FoundComponent]] | None = None
    for n in counts:
        fits = _fit_group(blob, n, t_after, model, method, what)
        drawn = np.logical_or.reduce([draw_component(model, f.x_mm, f.y_mm, f.theta_deg, blob.shape)
                                      for f in fits])
        # Each extra component must earn its place by explaining a good share of a component's area.
        cost = np.count_nonzero(drawn ^ blob) + EXTRA_COMPONENT_COST * area_px * (n - n_lo)
        if best is None or cost < best[0]:
            best = (cost, fits)
    assert best is not None
    return best[1]


def _assign(cost: np.ndarray) -> list[int | None]:
    """For each target (row), the part (column) of the least total cost, None where parts ran out."""
    n, m = cost.shape
    if m == 0:
        return [None] * n
    if max(n, m) <= MAX_EXHAUSTIVE_ASSIGN:
        best: tuple[float, tuple] | None = None
        if m >= n:
            for perm in itertools.permutations(range(m), n):
                c = sum(cost[r, p] for r, p in enumerate(perm))
                if best is None or c < best[0]:
                    best = (c, perm)
            assert best is not None
            return list(best[1])
        for perm in itertools.permutations(range(n), m):
            c = sum(cost[r, p] for p, r in enumerate(perm))
            if best is None or c < best[0]:
                best = (c, perm)
        assert best is not None
        out: list[int | None] = [None] * n
        for p, r in enumerate(best[1]):
            out[r] = p
        return out
    out = [None] * n
    used: set[int] = set()
    for flat in np.argsort(cost, axis=None):
        r, p = divmod(int(flat), m)
        if out[r] is None and p not in used:
            out[r] = p
            used.add(p)
    return out


def footprints_of(found: Sequence[FoundComponent | None], component: LearnedComponent | ComponentModel,
                  shape: tuple[int, int]) -> list[np.ndarray]:
    """The found components' footprints in their scan's frame (missing ones left out).

    An inspection's after scan is the next stage's before scan, so these are the next inspection's
    ``neighbours`` (product B's sausages must not overlap product A's cucumbers)."""
    model = _model(component)
    return [draw_component(model, f.x_mm, f.y_mm, f.theta_deg, shape) for f in found if f is not None]


def inspect_assembly(after: Scan, before: Scan, targets: Sequence[Any],
                     component: LearnedComponent | ComponentModel, *,
                     neighbours: Sequence[np.ndarray] = (), method: str = "improved",
                     thresholds: Table1Thresholds = DEFAULT_THRESHOLDS, what: str = "inspection",
                     ) -> InspectionResult:
    """Score every target's component from the after scan (see the module doc for the steps).

    neighbours: footprints (bool, the before scan's system frame) of components already on the substrate
    that the new ones must not overlap, for instance ``footprints_of`` the previous stage's inspection.
    """
    model = _model(component)
    tgts = _targets(targets)
    pitch = float(model.pitch_mm)
    area_model = float(np.count_nonzero(model.mask)) * pitch**2
    after_h = to_system(after, pitch, f"{what}: after scan")
    before_h = to_system(before, pitch, f"{what}: before scan")
    for k, m in enumerate(neighbours):
        if not (isinstance(m, np.ndarray) and m.dtype == np.bool_ and m.shape == before_h.shape):
            raise InspectionError(f"{what}: neighbours[{k}] must be a bool mask of the before scan's system "
                                  f"frame, shape {before_h.shape}")
    reg = _register(after_h, before_h, pitch, _belt_offset(before, after), what)
    b2a = reg.moving_to_fixed
    shape = after_h.shape

    try:
        sub_before = substrate_footprint(before_h, pitch, what=f"{what}: before scan")
    except ImagingError as exc:
        raise InspectionError(str(exc)) from exc
    substrate = warp_mask(sub_before, b2a, shape, pitch)
    near_sub = cv2.dilate(substrate.astype(np.uint8),
                          disc_kernel(round(BELT_FILL_MARGIN_MM / pitch))).astype(bool)
    warped = warp_heights(before_h, b2a, shape, pitch)
    warped = np.where(np.isfinite(warped) | near_sub, warped, 0.0)
    diff = after_h - warped
    quiet = substrate & ~reg.changed_fixed
    region = quiet if np.count_nonzero(quiet) >= 0.2 * np.count_nonzero(substrate) else substrate
    noise = robust_sigma(diff[region])
    if not math.isfinite(noise):
        raise InspectionError(f"{what}: the scans before and after assembly do not overlap on the substrate")
    threshold = max(MIN_RISE_MM, NOISE_K * noise)
    rise = (np.isfinite(diff) & (diff > threshold)).astype(np.uint8)
    rise = cv2.morphologyEx(rise, cv2.MORPH_OPEN, disc_kernel(round(OPEN_RADIUS_MM / pitch)))
    rise = cv2.morphologyEx(rise, cv2.MORPH_CLOSE, disc_kernel(round(CLOSE_RADIUS_MM / pitch)))
    labels, areas = largest_blobs(fill_holes(rise.astype(bool)))

    t_after = [(b2a.apply([t.x_mm, t.y_mm]), t.theta_deg + b2a.rotation_deg) for t in tgts]
    found: list[FoundComponent] = []
    for k in range(1, len(areas)):
        a_mm2 = areas[k] * pitch**2
        if a_mm2 < MIN_PART_FRAC * area_model:
            continue
        found.extend(_fit_blob(labels == k, a_mm2 / area_model, t_after, model, method, what))

    cost = np.array([[math.hypot(f.x_mm - xy[0], f.y_mm - xy[1]) for f in found] for xy, _ in t_after])
    assigned = _assign(cost.reshape(len(tgts), len(found)))
    drawn = [draw_component(model, f.x_mm, f.y_mm, f.theta_deg, shape) for f in found]
    earlier = [warp_mask(m, b2a, shape, pitch) for m in neighbours]
    results: list[ScoreResult] = []
    per_target: list[FoundComponent | None] = []
    for (xy, th), j in zip(t_after, assigned, strict=True):
        if j is None:
            results.append(ScoreResult.missing())
            per_target.append(None)
            continue
        f = found[j]
        target_fp = draw_component(model, float(xy[0]), float(xy[1]), th, shape)
        if not target_fp.any():
            raise InspectionError(f"{what}: target at ({xy[0]:.1f}, {xy[1]:.1f}) mm lies outside the after "
                                  f"scan")
        pos = math.hypot(f.x_mm - xy[0], f.y_mm - xy[1])
        rot = None if model.symmetry == 0 else angle_error_deg(f.theta_deg, th, model.symmetry)
        others = [d for i, d in enumerate(drawn) if i != j] + earlier
        try:
            results.append(score_component(drawn[j], target_fp, substrate, others, pitch_mm=pitch,
                                           pos_err_mm=pos, rot_err_deg=rot, symmetry=model.symmetry,
                                           thresholds=thresholds))
        except ScoringError as exc:
            raise InspectionError(f"{what}: {exc}") from exc
        per_target.append(f)
    used = {j for j in assigned if j is not None}
    unexpected = [f for i, f in enumerate(found) if i not in used]
    return InspectionResult(results, per_target, unexpected, summarise(results), b2a, float(reg.residual_mm),
                            float(threshold), float(noise), (int(shape[0]), int(shape[1])))


def agreement(truth_scores: Sequence[int | ScoreResult], inspection_scores: Sequence[int | ScoreResult], *,
              accept_min_score: int = 6) -> dict[str, Any]:
    """How often inspection agrees with the truth, component by component (same order in both).

    exact / within_one: shares of equal scores and of scores at most one apart; accept_agree: share where
    both accept (score >= accept_min_score) or both reject; confusion[t][i]: components scored t by the truth
    and i by the inspection; disagreements: (index, truth, inspection) where they differ.
    """
    def as_int(s: int | ScoreResult, where: str) -> int:
        v = s.score if isinstance(s, ScoreResult) else s
        if not (isinstance(v, int | np.integer) and 0 <= v <= MAX_SCORE):
            raise ScoringError(f"agreement: {where} must be a score 0..8, got {s!r}")
        return int(v)

    if len(truth_scores) != len(inspection_scores):
        raise ScoringError(f"agreement: {len(truth_scores)} truth scores but {len(inspection_scores)} "
                           f"inspection scores")
    t = [as_int(s, f"truth[{k}]") for k, s in enumerate(truth_scores)]
    i = [as_int(s, f"inspection[{k}]") for k, s in enumerate(inspection_scores)]
    n = len(t)
    confusion = [[0] * N_SCORES for _ in range(N_SCORES)]
    for a, b in zip(t, i, strict=True):
        confusion[a][b] += 1

    def share(k: int) -> float | None:
        return k / n if n else None

    return {
        "n": n,
        "exact": share(sum(a == b for a, b in zip(t, i, strict=True))),
        "within_one": share(sum(abs(a - b) <= 1 for a, b in zip(t, i, strict=True))),
        "accept_agree": share(sum((a >= accept_min_score) == (b >= accept_min_score)
                                  for a, b in zip(t, i, strict=True))),
        "accept_min_score": accept_min_score,
        "confusion": confusion,
        "disagreements": [(k, a, b) for k, (a, b) in enumerate(zip(t, i, strict=True)) if a != b],
    }
