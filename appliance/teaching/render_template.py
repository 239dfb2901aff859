# Drawing templates and plans for people: taught holes outlined and numbered, components at planned poses.
"""Images of a template and of a plan, on top of appliance.imaging.render's height images.

- Template: the taught substrate (the template's substrate frame, system pitch) with each stage's hole
  outlined in the stage's colour and numbered, and the taught placement marked (cross at the component's
  reference point, its +x axis turned by the taught theta for oriented components).
- Plan: a scan of a new substrate (any pitches: everything is drawn in the scan frame's mm) with each
  placement drawn as the learned component's outline at its pose: a component point p, relative to its
  reference point in the component scan, drawn at R(theta) p + (x, y).

Both add legend lines under the image (one per stage, in its colour, with residual_frac).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from appliance.config.schema import read_text_file
from appliance.errors import ApplianceError
from appliance.imaging.render import (
    MmToPx,
    add_text_lines,
    draw_outline,
    draw_pose,
    height_image,
)
from appliance.scanfile import Scan
from appliance.teaching.planner import Plan
from appliance.teaching.template import LearnedComponent, Template

# Distinct on each other and, with the dark halo, on every colour of the maps (BGR). Magenta is avoided:
# it marks missing pixels.
STAGE_COLOURS_BGR: tuple[tuple[int, int, int], ...] = (
    (255, 255, 255),  # white
    (0, 215, 255),    # gold
    (255, 255, 0),    # cyan
    (60, 60, 255),    # red
    (0, 255, 0),      # green
    (255, 140, 40),   # azure
    (203, 170, 255),  # pink
    (0, 140, 255),    # orange
)
TEXT_BGR = (235, 235, 235)
# The component outline is traced on its mask upsampled this much: the traced line then lies within
# 0.5 / OUTLINE_UPSAMPLE pixel inside the footprint's true pixel edge (0.06 mm at 0.5 mm pitch).
OUTLINE_UPSAMPLE = 4
AXIS_OF_RADIUS = 0.6            # orientation line length, as a fraction of the component's largest radius
MIN_AXIS_MM, MAX_AXIS_MM = 5.0, 40.0
MAX_PLAN_JSON_BYTES = 1024 * 1024
SYMMETRY_NAMES = {0: "circular", 1: "unique orientation", 2: "two-fold"}


class PlanFileError(ApplianceError):
    """A plan JSON file (as printed by `appliance plan --json`) is missing, malformed or does not fit the
    template; the message names the file and what is wrong."""


@dataclass(frozen=True)
class DrawnPlacement:
    """What the plan image needs of one placement (scan frame of the drawn scan)."""

    stage: int
    x_mm: float
    y_mm: float
    theta_deg: float
    residual_frac: float | None = None


def stage_colour(stage: int) -> tuple[int, int, int]:
    """The colour of a stage (1-based): the fixed palette, then golden-ratio hues, so neighbours differ."""
    if stage < 1:
        raise ValueError(f"stages are numbered from 1, got {stage}")
    if stage <= len(STAGE_COLOURS_BGR):
        return STAGE_COLOURS_BGR[stage - 1]
    hue = round((stage * 0.618033988749895 % 1.0) * 179)
    bgr = cv2.cvtColor(np.array([[[hue, 200, 255]]], np.uint8), cv2.COLOR_HSV2BGR)[0, 0]
    return int(bgr[0]), int(bgr[1]), int(bgr[2])


def axis_style(symmetry: int) -> str:
    """How draw_pose shows the component's +x axis: none for a disc, an arrow for a unique orientation, a
    plain line when the axis's sign means nothing (n-fold)."""
    if symmetry == 0:
        return "none"
    return "arrow" if symmetry == 1 else "line"


def component_outline_mm(component: LearnedComponent) -> np.ndarray:
    """(N, 2) polygon of the component's footprint outline in mm, (x, y) of the component scan's axes,
    relative to its reference point (so a placement's pose applies to it directly)."""
    mask = np.ascontiguousarray(component.mask, dtype=np.uint8)
    k = OUTLINE_UPSAMPLE
    big = np.pad(np.kron(mask, np.ones((k, k), np.uint8)), 1)
    contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise ApplianceError("component outline: the component's mask is empty")
    pts = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64) - 1.0  # undo the pad
    # cv2 points are (column, row) of upsampled pixels; back to the mask's pixel coordinates, then to mm.
    row = (pts[:, 1] + 0.5) / k - 0.5
    col = (pts[:, 0] + 0.5) / k - 0.5
    p = component.pitch_mm
    x = component.origin_mm[0] + row * p - component.ref_xy_mm[0]
    y = component.origin_mm[1] + col * p - component.ref_xy_mm[1]
    return np.stack([x, y], axis=1)


def placed_outline_mm(outline_mm: np.ndarray, x_mm: float, y_mm: float, theta_deg: float) -> np.ndarray:
    """The outline (relative to the reference point) at a pose: R(theta) p + (x, y), theta ccw +x -> +y."""
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    loc = np.asarray(outline_mm, dtype=np.float64).reshape(-1, 2)
    return np.stack([x_mm + c * loc[:, 0] - s * loc[:, 1], y_mm + s * loc[:, 0] + c * loc[:, 1]], axis=1)


def _axis_mm(outline_mm: np.ndarray) -> float:
    radius = float(np.max(np.hypot(outline_mm[:, 0], outline_mm[:, 1])))
    return min(max(AXIS_OF_RADIUS * radius, MIN_AXIS_MM), MAX_AXIS_MM)


def template_scan(template: Template) -> Scan:
    """The taught substrate as a system-frame scan (the substrate frame every stage is drawn in)."""
    return Scan(template.substrate_mm, template.pitch_mm, template.pitch_mm,
                {"frame": "system", "repaired": True})


def _symmetry_text(n: int) -> str:
    return SYMMETRY_NAMES.get(n, f"{n}-fold")


def _kinds(template: Template) -> dict[str, LearnedComponent]:
    assert template.components is not None
    return dict(template.components)


def _kind_note(template: Template, kind: str) -> str:
    """" (ham)" after a stage's number in a template of several kinds; nothing for one kind."""
    return f" ({kind})" if len(template.kinds) > 1 else ""


def draw_template(template: Template, *, title: str = "", z_range_mm: tuple[float, float] | None = None,
                  colormap: str = "turbo", px_per_mm: float | None = None) -> tuple[np.ndarray, MmToPx]:
    """The taught substrate with each stage's hole outlined and numbered, and the taught placements."""
    img, tf = height_image(template_scan(template), z_range_mm=z_range_mm, colormap=colormap,
                           px_per_mm=px_per_mm, title=title or f"template {template.product}")
    area_px_mm2 = template.pitch_mm**2
    lines = [(f"template {template.product}: {len(template.stages)} stage(s), substrate frame; method "
              f"{template.method}", TEXT_BGR)]
    for name, comp in _kinds(template).items():
        lines.append((f"{name}: {comp.area_mm2:.0f} mm^2, {_symmetry_text(comp.symmetry)}, "
                      f"{comp.thickness_mm:.1f} mm thick", TEXT_BGR))
    for k, st in enumerate(template.stages, 1):
        colour = stage_colour(k)
        comp = template.stage_component(k)
        axis = axis_style(comp.symmetry)
        axis_mm = _axis_mm(component_outline_mm(comp))
        draw_outline(img, tf, st.hole, colour, str(k), halo=True)
        draw_pose(img, tf, st.x_mm, st.y_mm, st.theta_deg, colour=colour, axis=axis, axis_mm=axis_mm,
                  halo=True)
        hole_mm2 = np.count_nonzero(st.hole) * area_px_mm2
        lines.append((f"{k}{_kind_note(template, st.component)}: hole {hole_mm2:.0f} mm^2, taught x "
                      f"{st.x_mm:.2f} mm, y {st.y_mm:.2f} mm, theta {st.theta_deg:.2f} deg, residual_frac "
                      f"{st.residual_frac:.4f}", colour))
    return add_text_lines(img, lines), tf


def placements_from_plan(p: Plan) -> list[DrawnPlacement]:
    return [DrawnPlacement(q.stage, q.x_mm, q.y_mm, q.theta_deg, q.residual_frac) for q in p.placements]


def plan_summary(p: Plan) -> str:
    m = p.morph
    method = p.placements[0].method if p.placements else "?"
    return (f"plan for {p.product} (computed, method {method}): substrate turned {m.theta_deg:.2f} deg, "
            f"scaled {m.scale_x:.3f} x {m.scale_y:.3f}")


def _number(obj: dict[str, Any], key: str, where: str, *, required: bool = True) -> float | None:
    if key not in obj:
        if required:
            raise PlanFileError(f"{where}: missing key {key!r}")
        return None
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise PlanFileError(f"{where}: {key!r} must be a finite number, got {v!r}")
    return float(v)


def parse_plan_json(obj: Any, where: str) -> tuple[str, list[DrawnPlacement]]:
    """(product, placements) from the object `appliance plan --json` prints; extra keys are ignored."""
    if not isinstance(obj, dict):
        raise PlanFileError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    product = obj.get("product")
    if not isinstance(product, str) or not product:
        raise PlanFileError(f"{where}: 'product' must be a non-empty string, got {product!r}")
    items = obj.get("placements")
    if not isinstance(items, list) or not items:
        raise PlanFileError(f"{where}: 'placements' must be a non-empty list, got {items!r:.60}")
    out: list[DrawnPlacement] = []
    seen: set[int] = set()
    for n, item in enumerate(items):
        at = f"{where}: placements[{n}]"
        if not isinstance(item, dict):
            raise PlanFileError(f"{at}: expected an object, got {type(item).__name__}")
        stage = item.get("stage")
        if isinstance(stage, bool) or not isinstance(stage, int) or stage < 1:
            raise PlanFileError(f"{at}: 'stage' must be an integer >= 1, got {stage!r}")
        if stage in seen:
            raise PlanFileError(f"{at}: stage {stage} appears twice")
        seen.add(stage)
        x, y, th = (_number(item, key, at) for key in ("x_mm", "y_mm", "theta_deg"))
        res = _number(item, "residual_frac", at, required=False)
        out.append(DrawnPlacement(stage, x, y, th, res))  # type: ignore[arg-type]
    return product, out


def read_plan_json(path: str | Path) -> tuple[str, list[DrawnPlacement]]:
    """Read a plan printed by `appliance plan --json` (raises PlanFileError naming the file)."""
    p = Path(path)
    text = read_text_file(p, max_bytes=MAX_PLAN_JSON_BYTES, what="plan", error=PlanFileError,
                          missing="no such plan file")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanFileError(f"{p}: not a plan: invalid JSON at line {exc.lineno} column {exc.colno} "
                            f"({exc.msg})") from exc
    return parse_plan_json(obj, str(p))


def check_fits_template(placements: list[DrawnPlacement], template: Template, where: str) -> None:
    """A plan drawn with a template must come from that template: no stage beyond its stages."""
    n = len(template.stages)
    for q in placements:
        if q.stage > n:
            raise PlanFileError(f"{where}: stage {q.stage}, but the template for {template.product!r} has "
                                f"{n} stage(s): the plan is not from this template")


def draw_plan(scan: Scan, template: Template, placements: list[DrawnPlacement], *, title: str = "",
              summary: str = "", z_range_mm: tuple[float, float] | None = None, colormap: str = "turbo",
              px_per_mm: float | None = None) -> tuple[np.ndarray, MmToPx]:
    """The new substrate's scan with each placement drawn as the component's outline at its pose."""
    img, tf = height_image(scan, z_range_mm=z_range_mm, colormap=colormap, px_per_mm=px_per_mm, title=title)
    nr, nc = scan.shape
    lines = [(summary or f"plan for {template.product}", TEXT_BGR)]
    for name, comp in _kinds(template).items():
        lines.append((f"{name}: {comp.area_mm2:.0f} mm^2, {_symmetry_text(comp.symmetry)}; outline at each "
                      f"pose, cross = reference point", TEXT_BGR))
    for q in placements:
        colour = stage_colour(q.stage)
        kind = (template.stages[q.stage - 1].component if 1 <= q.stage <= len(template.stages)
                else template.kinds[0])
        comp = template.components[kind]
        outline = component_outline_mm(comp)
        axis = axis_style(comp.symmetry)
        axis_mm = _axis_mm(outline)
        draw_outline(img, tf, placed_outline_mm(outline, q.x_mm, q.y_mm, q.theta_deg), colour, str(q.stage),
                     halo=True)
        draw_pose(img, tf, q.x_mm, q.y_mm, q.theta_deg, colour=colour, axis=axis, axis_mm=axis_mm, halo=True)
        res = "n/a" if q.residual_frac is None else f"{q.residual_frac:.4f}"
        inside = (-0.5 * scan.x_pitch_mm <= q.x_mm <= (nr - 0.5) * scan.x_pitch_mm
                  and -0.5 * scan.y_pitch_mm <= q.y_mm <= (nc - 0.5) * scan.y_pitch_mm)
        lines.append((f"{q.stage}{_kind_note(template, kind)}: x {q.x_mm:.2f} mm, y {q.y_mm:.2f} mm, theta "
                      f"{q.theta_deg:.2f} deg, residual_frac {res}"
                      f"{'' if inside else '  (OUTSIDE THE SCAN)'}", colour))
    return add_text_lines(img, lines), tf
