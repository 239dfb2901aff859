# The teaching result: the taught substrate, per-stage holes and placements, and the learned components.
"""Template data model.

The "substrate frame" is the taught (bare) substrate's repaired scan, cropped around the substrate:
pixel (i, j) centre at x = i * pitch_mm, y = j * pitch_mm. ``substrate_origin_mm`` says where that crop's
pixel (0, 0) lay in the bare-substrate scan's own frame (for reference; planning never needs it). Every
stage's hole, difference surface and taught placement are in the substrate frame, so all stages share it.

Component kinds: a product may be made of several kinds (ham, cheese, tomato), each learned from its own
component scan. ``Template.components`` maps each kind's name to its LearnedComponent, in the order they
were given; ``Template.component`` is the first (a template of one kind has the single kind DEFAULT_KIND,
"component"). Each stage names the kind it added, and its taught theta_deg is relative to that kind's scan.

The file format's kind members (formats 3 and 4; written and read by the template store) are built and
checked here, beside the data model they describe: ``kind_arrays`` and ``kinds_from_arrays``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from appliance.config.profiles import DEFAULT_KIND, NAME_PATTERN
from appliance.errors import TemplateError
from appliance.matching.api import METHODS, ComponentModel

KIND_NAME_RE = re.compile(NAME_PATTERN)  # as a cell profile's dispenser kinds: letters, digits, _ and -
MAX_KINDS = 16                           # the robot protocol's dispenser index range


@dataclass(frozen=True)
class LearnedComponent:
    """One component as the dispenser presents it (learned from the component scan, system frame)."""

    mask: np.ndarray                  # bool [h, w], the footprint cropped
    pitch_mm: float
    origin_mm: tuple[float, float]    # mask pixel (0, 0) in the component scan's frame
    ref_xy_mm: tuple[float, float]    # reference point (footprint centroid) in the component scan's frame
    symmetry: int                     # 0 circular, 1 unique, 2 two-fold, n n-fold
    orientation_deg: float            # principal axis as picked, (-90, 90] (meaningless when circular)
    thickness_mm: float               # median height of the footprint

    @property
    def area_mm2(self) -> float:
        return float(np.count_nonzero(self.mask)) * self.pitch_mm**2

    def model(self, symmetry: int | None = None) -> ComponentModel:
        """The matcher's view: reference point relative to the cropped mask. ``symmetry`` overrides the
        detected order (from the product profile)."""
        ref = (self.ref_xy_mm[0] - self.origin_mm[0], self.ref_xy_mm[1] - self.origin_mm[1])
        sym = self.symmetry if symmetry is None else int(symmetry)
        return ComponentModel(mask=self.mask, pitch_mm=self.pitch_mm, ref_xy_mm=ref, symmetry=sym,
                              area_px=int(np.count_nonzero(self.mask)))


@dataclass(frozen=True)
class StageRegistration:
    """How a stage scan's turn was found: onto the previous stage's scan and onto the bare substrate's.

    ``*_candidates``: how many equally good distinct turns the scans allowed (1: the scans fix it); the one
    taken (the nearest to the operator's re-seat: no turn, or the chained estimate) and the others, degrees.
    """

    previous_candidates: int
    previous_taken_deg: float
    previous_alternatives_deg: tuple[float, ...]
    substrate_candidates: int
    substrate_taken_deg: float
    substrate_alternatives_deg: tuple[float, ...]

    def to_json(self) -> dict[str, Any]:
        return {"previous": {"candidates": self.previous_candidates,
                             "taken_deg": round(self.previous_taken_deg, 3),
                             "alternatives_deg": [round(a, 3) for a in self.previous_alternatives_deg]},
                "substrate": {"candidates": self.substrate_candidates,
                              "taken_deg": round(self.substrate_taken_deg, 3),
                              "alternatives_deg": [round(a, 3) for a in self.substrate_alternatives_deg]}}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StageRegistration:
        p, s = d["previous"], d["substrate"]
        return cls(int(p["candidates"]), float(p["taken_deg"]),
                   tuple(float(a) for a in p["alternatives_deg"]), int(s["candidates"]),
                   float(s["taken_deg"]),
                   tuple(float(a) for a in s["alternatives_deg"]))


@dataclass(frozen=True)
class StageTemplate:
    """One taught stage, in the substrate frame."""

    hole: np.ndarray        # bool [H, W]: where this stage's component was added
    diff_mm: np.ndarray     # float32 [H, W]: the difference surface (NaN = no data)
    x_mm: float             # taught placement: where the component's reference point went
    y_mm: float
    theta_deg: float        # rotation of the component as it lies in the component scan
    scale: float            # the matcher's size factor of the taught fit
    residual_frac: float    # the matcher's mismatch / hole area of the taught fit
    threshold_mm: float     # height rise that counted as "added"
    noise_mm: float         # robust sigma of the stage's difference noise
    registration: StageRegistration | None = None   # None: taught before it was recorded
    component: str = DEFAULT_KIND   # the kind this stage added (a key of Template.components)
    # bool [H, W]: pixels near the hole that this stage's scans did not see (missing in either: a wall's
    # shadow, a dropout), so whether the component covers them is unknown; None: none (or taught before
    # they were recorded).
    unknown: np.ndarray | None = None


@dataclass(frozen=True)
class Template:
    product: str
    pitch_mm: float
    substrate_mm: np.ndarray          # float32 [H, W], repaired heights of the bare substrate (NaN = no data)
    substrate_mask: np.ndarray        # bool [H, W], its footprint
    substrate_origin_mm: tuple[float, float]
    stages: tuple[StageTemplate, ...]
    component: LearnedComponent       # the first kind's (the only one's, in a template of one kind)
    method: str = "improved"
    created_unix_s: float = 0.0
    source: dict[str, Any] = field(default_factory=dict)
    # kind -> learned component, in teaching order; None: one kind, {DEFAULT_KIND: component}.
    components: Mapping[str, LearnedComponent] | None = None

    def __post_init__(self) -> None:
        if self.components is None:
            object.__setattr__(self, "components", {DEFAULT_KIND: self.component})
        elif not isinstance(self.components, Mapping):
            raise TemplateError(f"template for {self.product!r} is invalid: components must map kind names "
                                f"to learned components, got {type(self.components).__name__}")
        else:
            object.__setattr__(self, "components", dict(self.components))
        problem = self.problem()
        if problem:
            raise TemplateError(f"template for {self.product!r} is invalid: {problem}")

    def problem(self) -> str | None:
        """What is inconsistent about this template, or None."""
        if not (math.isfinite(self.pitch_mm) and self.pitch_mm > 0):
            return f"pitch_mm must be positive, got {self.pitch_mm!r}"
        if self.substrate_mm.ndim != 2 or self.substrate_mm.dtype != np.float32:
            return f"substrate_mm must be 2-D float32, got {self.substrate_mm.dtype} " \
                   f"{self.substrate_mm.shape}"
        shape = self.substrate_mm.shape
        if self.substrate_mask.shape != shape or self.substrate_mask.dtype != np.bool_:
            return f"substrate_mask must be bool {shape}, got {self.substrate_mask.dtype} " \
                   f"{self.substrate_mask.shape}"
        if not self.substrate_mask.any():
            return "substrate_mask is empty"
        if not self.stages:
            return "no stages"
        for k, st in enumerate(self.stages, 1):
            if st.hole.shape != shape or st.hole.dtype != np.bool_ or not st.hole.any():
                return f"stage {k}: hole must be a non-empty bool array of shape {shape}"
            if st.diff_mm.shape != shape or st.diff_mm.dtype != np.float32:
                return f"stage {k}: diff_mm must be float32 of shape {shape}"
            if st.unknown is not None and (st.unknown.shape != shape or st.unknown.dtype != np.bool_):
                return f"stage {k}: unknown must be a bool array of shape {shape}"
            nums = (st.x_mm, st.y_mm, st.theta_deg, st.scale, st.residual_frac, st.threshold_mm, st.noise_mm)
            if not all(math.isfinite(v) for v in nums):
                return f"stage {k}: non-finite placement or fit values {nums}"
        problem = self._kinds_problem()
        if problem:
            return problem
        if self.method not in METHODS:
            return f"method {self.method!r} is not one of {', '.join(METHODS)}"
        return None

    def _kinds_problem(self) -> str | None:
        kinds = self.components
        assert kinds is not None
        if not kinds:
            return "no component kinds"
        if len(kinds) > MAX_KINDS:
            return f"{len(kinds)} component kinds (at most {MAX_KINDS})"
        for name, c in kinds.items():
            if not isinstance(name, str) or not KIND_NAME_RE.fullmatch(name):
                return f"component kind name {name!r} is not 1-32 of letters, digits, _ and - (a letter or " \
                       f"digit first)"
            if not isinstance(c, LearnedComponent):
                return f"component kind {name!r} is a {type(c).__name__}, not a learned component"
            if c.mask.ndim != 2 or c.mask.dtype != np.bool_ or not c.mask.any():
                return f"component {name!r}: mask must be a non-empty 2-D bool array"
            if abs(c.pitch_mm - self.pitch_mm) > 1e-9:
                return f"component {name!r}: pitch {c.pitch_mm} differs from the template's {self.pitch_mm}"
            if c.symmetry < 0:
                return f"component {name!r}: symmetry must be >= 0, got {c.symmetry}"
        if next(iter(kinds.values())) is not self.component:
            return f"component must be the first kind's ({next(iter(kinds))!r})"
        for k, st in enumerate(self.stages, 1):
            if st.component not in kinds:
                return f"stage {k} added kind {st.component!r}, which is not one of the template's kinds " \
                       f"({', '.join(kinds)})"
        return None

    @property
    def shape(self) -> tuple[int, int]:
        return self.substrate_mm.shape  # type: ignore[return-value]

    @property
    def kinds(self) -> tuple[str, ...]:
        """The component kinds' names, in teaching order."""
        assert self.components is not None
        return tuple(self.components)

    def stage_component(self, k: int) -> LearnedComponent:
        """The learned component that stage ``k`` (1-based) added."""
        assert self.components is not None
        return self.components[self.stages[k - 1].component]


# The file format's kind members (formats 3 and 4). Kinds' masks differ in size: they are stored padded into
# one array, with each one's own shape beside it.
KIND_FIELDS: dict[str, tuple[str, int]] = {
    "component_kinds": ("U", 1),            # [m] names, in teaching order (the first is Template.component)
    "stage_kinds": ("U", 1),                # [n] the kind each stage added
    "kind_masks": ("b1", 3),                # [m, H, W] footprints, padded with False
    "kind_mask_shapes": ("i", 2),           # [m, 2] each footprint's own shape
    "kind_origin_mm": ("f8", 2),            # [m, 2]
    "kind_ref_mm": ("f8", 2),               # [m, 2]
    "kind_symmetry": ("i", 1),              # [m]
    "kind_orientation_deg": ("f8", 1),      # [m]
    "kind_thickness_mm": ("f8", 1),         # [m]
}
MAX_KIND_MASK_PIXELS = 4_000_000            # per kind: a 1 m x 1 m component at 0.5 mm


def kind_arrays(t: Template) -> dict[str, np.ndarray]:
    """The template's component kinds and each stage's kind as the file format's KIND_FIELDS arrays."""
    assert t.components is not None
    comps = list(t.components.values())
    h = max(c.mask.shape[0] for c in comps)
    w = max(c.mask.shape[1] for c in comps)
    masks = np.zeros((len(comps), h, w), np.bool_)
    for i, c in enumerate(comps):
        masks[i, : c.mask.shape[0], : c.mask.shape[1]] = c.mask
    return {
        "component_kinds": np.array(list(t.components), dtype=np.str_),
        "stage_kinds": np.array([s.component for s in t.stages], dtype=np.str_),
        "kind_masks": masks,
        "kind_mask_shapes": np.array([c.mask.shape for c in comps], np.int64),
        "kind_origin_mm": np.array([c.origin_mm for c in comps], np.float64),
        "kind_ref_mm": np.array([c.ref_xy_mm for c in comps], np.float64),
        "kind_symmetry": np.array([c.symmetry for c in comps], np.int64),
        "kind_orientation_deg": np.array([c.orientation_deg for c in comps], np.float64),
        "kind_thickness_mm": np.array([c.thickness_mm for c in comps], np.float64),
    }


def kinds_from_arrays(a: Mapping[str, np.ndarray], pitch_mm: float,
                      n_stages: int) -> tuple[dict[str, LearnedComponent], tuple[str, ...]]:
    """(kind -> LearnedComponent, each stage's kind) from KIND_FIELDS arrays whose dtypes and dimensions
    the caller checked; TemplateError (without the file's name: the caller adds it) if they are corrupt."""
    names = [str(v) for v in a["component_kinds"]]
    m = len(names)
    if m == 0:
        raise TemplateError("corrupt template: component_kinds is empty (no kind names)")
    if m > MAX_KINDS:
        raise TemplateError(f"corrupt template: {m} component kinds (at most {MAX_KINDS})")
    for name in names:
        if not KIND_NAME_RE.fullmatch(name):
            raise TemplateError(f"corrupt template: component kind name {name!r} is not a kind name")
    if len(set(names)) != m:
        raise TemplateError(f"corrupt template: component kind names repeat ({', '.join(names)})")
    expected = {"kind_mask_shapes": (m, 2), "kind_origin_mm": (m, 2), "kind_ref_mm": (m, 2),
                "kind_symmetry": (m,), "kind_orientation_deg": (m,), "kind_thickness_mm": (m,),
                "stage_kinds": (n_stages,)}
    for key, want in expected.items():
        if a[key].shape != want:
            raise TemplateError(f"corrupt template: key {key!r} has shape {a[key].shape}, expected {want}")
    masks = a["kind_masks"]
    if masks.shape[0] != m or masks.shape[1] * masks.shape[2] > MAX_KIND_MASK_PIXELS:
        raise TemplateError(f"corrupt template: key 'kind_masks' has shape {masks.shape} for {m} kind(s)")
    stage_kinds = tuple(str(v) for v in a["stage_kinds"])
    for k, kind in enumerate(stage_kinds, 1):
        if kind not in names:
            raise TemplateError(f"corrupt template: stage {k} names component kind {kind!r}, which the file "
                                f"does not hold ({', '.join(names)})")
    comps: dict[str, LearnedComponent] = {}
    for i, name in enumerate(names):
        h, w = (int(v) for v in a["kind_mask_shapes"][i])
        if not (1 <= h <= masks.shape[1] and 1 <= w <= masks.shape[2]):
            raise TemplateError(f"corrupt template: component kind {name!r}: mask shape {(h, w)} "
                                f"does not fit kind_masks {masks.shape[1:]}")
        comps[name] = LearnedComponent(
            mask=np.ascontiguousarray(masks[i, :h, :w]), pitch_mm=float(pitch_mm),
            origin_mm=(float(a["kind_origin_mm"][i, 0]), float(a["kind_origin_mm"][i, 1])),
            ref_xy_mm=(float(a["kind_ref_mm"][i, 0]), float(a["kind_ref_mm"][i, 1])),
            symmetry=int(a["kind_symmetry"][i]), orientation_deg=float(a["kind_orientation_deg"][i]),
            thickness_mm=float(a["kind_thickness_mm"][i]))
    return comps, stage_kinds

