# The product zoo: product families beyond A, B and C, and the teach-and-assemble cases drawn from them.
"""Families of products the appliance was not tuned for, and what happens on the line for one of them.

A family names its substrate kind, its components (each of its kind, in the order they are added) at their
layout in the substrate's own frame (u, v, angle: the substrate's local origin is its footprint centroid and
+u its local axis), how the operator puts the substrate back between teaching scans (RESEAT_*), and how new
substrates arrive (ARRIVAL_*). Two conditions, as the paper's tests:

    artificial  one rigid substrate for teaching and for every new one, rigid identical components, the
                example laid exactly on the layout (ctrl / i)
    natural     every substrate and component drawn anew from the seed (size 93-107 %, anisotropy up to 3 %,
                outline wobble, relief, texture), the example laid by hand a little off the layout

The intended position of a component on a new substrate (the truth the scoring compares with) is the example
as it was laid, in the new substrate's own frame, scaled by the size ratio new / taught along u and v for food
bases (a person spreads the toppings of a larger pizza further out) and unscaled in a rigid tray. A substrate
that is exactly symmetric (artificial or rigid, params["symmetry_ideal"] 0, 2 or 4) has no distinguished
frame beyond that symmetry: turning it by a symmetry angle gives the same object, so the intended layout may
turn with it (``equivalent_turns_deg``). A round base has no frame to carry from one item to the next even
when natural: its wobble and rim are its own, drawn anew, so the layout may take any turn on it. The
appliance never sees any of this.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from firmware_io.errors import DeviceError
from firmware_io.sim.plant import items
from firmware_io.sim.plant.items import Item
from firmware_io.sim.plant.items_zoo import ZOO_GENERATORS
from firmware_io.sim.plant.world import Pose, compose_pose

GENERATORS: dict[str, Callable[..., Item]] = {**items.GENERATORS, **ZOO_GENERATORS}
CONDITIONS = ("artificial", "natural")
RESEAT_DEG = 3.0          # the operator puts the substrate back within this of its first pose, between scans
RESEAT_MM = 5.0           # ... and within this of the same place
ARRIVAL_DEG = 8.0         # new substrates arrive turned within this of the taught substrate's first pose
ARRIVAL_MM = 8.0          # ... and within this across the belt
HAND_SIGMA_MM = 0.7       # a person laying the natural example, 1 sigma per axis
HAND_SIGMA_DEG = 2.0      # ... and in angle
COMPONENT_SCAN_THETA_DEG = (-180.0, 180.0)  # how a component lies for its scan at the dispenser


class ZooError(DeviceError, ValueError):
    """An unknown family or condition, or a bad request for a case."""


@dataclass(frozen=True)
class Part:
    """One component of a family's layout: its generator and its pose in the substrate's own frame."""

    kind: str
    u_mm: float
    v_mm: float
    angle_deg: float = 0.0

    @property
    def local(self) -> Pose:
        return (self.u_mm, self.v_mm, self.angle_deg)


@dataclass(frozen=True)
class Family:
    name: str
    description: str
    substrate: str
    parts: tuple[Part, ...]
    scaled_layout: bool = True        # food base: the layout scales with the substrate's size
    hand_sigma_mm: float = HAND_SIGMA_MM
    hand_sigma_deg: float = HAND_SIGMA_DEG
    tags: tuple[str, ...] = ()

    @property
    def kinds(self) -> tuple[str, ...]:
        """The component kinds in the order they are first added (one dispenser each)."""
        return tuple(dict.fromkeys(p.kind for p in self.parts))

    @property
    def multi_kind(self) -> bool:
        return len(self.kinds) > 1


def _ring(n: int, radius_mm: float, start_deg: float, kind: str, spin_deg: float) -> list[Part]:
    """n parts on a ring at uneven angles (no symmetry a half-turn could hide), each turned along it."""
    out = []
    for k in range(n):
        a = start_deg + k * 360.0 / n + 9.0 * math.sin(2.3 * k + 0.7)
        r = radius_mm * (1.0 + 0.05 * math.cos(1.7 * k))
        out.append(Part(kind, r * math.cos(math.radians(a)), r * math.sin(math.radians(a)), a + spin_deg))
    return out


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("pizza_salami", "round pizza 160 mm with a raised crust, 5 round salami slices", "pizza_base",
           (Part("salami_slice", 0, 0), Part("salami_slice", 38, 8), Part("salami_slice", -12, 37),
            Part("salami_slice", -34, -14), Part("salami_slice", 14, -36)), tags=("round base",)),
    Family("pizza_olives", "round pizza 160 mm, 8 olive halves (small two-fold)", "pizza_base",
           (*_ring(7, 45.0, 10.0, "olive_half", 90.0), Part("olive_half", 8, -6, 30)),
           tags=("round base", "small 2-fold", "8+ components")),
    Family("cracker_olives", "round cracker 65 mm, 3 olive halves 22 x 15 mm", "round_cracker",
           (Part("olive_half", -14, 12, 30), Part("olive_half", 14, 10, -45), Part("olive_half", 0, -16, 90)),
           tags=("round base", "small 2-fold")),
    Family("square_bread", "near-square bread 100 x 96 mm, 3 cucumber slices", "square_bread",
           (Part("cucumber_slice", 25, 22), Part("cucumber_slice", -24, 18), Part("cucumber_slice", 2, -24)),
           tags=("near-square",)),
    Family("rye_wedges", "rectangular rye 120 x 80 mm, 3 potato wedges (small one-fold)", "rye_slice",
           (Part("potato_wedge", -35, 10, 20), Part("potato_wedge", 5, -12, -70),
            Part("potato_wedge", 34, 12, 160)), tags=("rectangular", "small 1-fold")),
    Family("tray_fillet", "rigid tray 190 x 130 mm, 25 mm walls, one oriented fish fillet", "fish_tray",
           (Part("fish_fillet", 8, 6, 12),), scaled_layout=False, tags=("tray with walls", "1-fold")),
    Family("lunchbox_wedges", "rigid box 160 x 110 mm, 35 mm walls, 4 potato wedges", "lunch_box",
           (Part("potato_wedge", -45, -25, 0), Part("potato_wedge", -40, 25, 90),
            Part("potato_wedge", 20, -20, 200), Part("potato_wedge", 50, 25, -40)),
           scaled_layout=False, tags=("tray with walls", "small 1-fold")),
    Family("cheese_toast", "60 mm square cheese slice 2.5 mm on a 105 mm textured toast", "toast_slice",
           (Part("cheese_slice", 4, -3, 10),), tags=("large thin",)),
    Family("ham_bread", "square ham slice 82 mm, 2 mm, covering ~70 % of a bread slice", "bread_slice",
           (Part("ham_slice", 1, -1, 3),), tags=("large thin",)),
    Family("flatbread_radish", "flatbread 170 x 120 mm, 8 radish slices", "flatbread",
           tuple(Part("radish_slice", u, v) for u, v in ((-62, 27), (-22, 30), (18, 26), (58, 29),
                                                         (-58, -28), (-18, -25), (22, -30), (62, -27))),
           tags=("rectangular", "8+ components")),
    Family("crowded_radish", "9 radish slices 24 mm at 27 mm spacing (nearly touching) on bread",
           "bread_slice", tuple(Part("radish_slice", u, v) for v in (-27, 0, 27) for u in (-27, 0, 27)),
           hand_sigma_mm=0.3, hand_sigma_deg=1.0, tags=("crowded", "8+ components")),
    Family("hex_cracker_basil", "hexagonal rice cracker 96 mm (six-fold), 4 cupped basil leaves 34 x 20 mm",
           "hex_cracker", (Part("basil_leaf", 24.9, 9.1, 100), Part("basil_leaf", -9.1, 24.9, 215),
                           Part("basil_leaf", -24.9, -9.1, 280), Part("basil_leaf", 9.1, -24.9, 35)),
           tags=("6-fold base", "thin 1-fold")),
    Family("bagel_salmon", "bagel 105 mm with a 32 mm hole, 28 mm high, 3 torn salmon folds on its top",
           "bagel", tuple(_ring(3, 34.0, 25.0, "salmon_fold", 90.0)), tags=("ring base", "irregular 1-fold")),
    Family("stacked_sandwich", "ham, then cheese on the ham, then tomato on the cheese, on bread",
           "bread_slice", (Part("ham_slice", 0, 0, 0), Part("cheese_slice", 3, -2, 8),
                           Part("tomato_slice", -2, 3, 0)), tags=("stacked", "multi-kind")),
)}


def make(kind: str, rng: np.random.Generator, artificial: bool) -> Item:
    try:
        gen = GENERATORS[kind]
    except KeyError:
        raise ZooError(f"unknown item kind {kind!r}; known: {', '.join(GENERATORS)}") from None
    if kind == "lettuce_container":
        return gen(rng, flat=artificial, artificial=artificial)
    return gen(rng, artificial=artificial)


def family(name: str) -> Family:
    try:
        return FAMILIES[name]
    except KeyError:
        raise ZooError(f"unknown zoo family {name!r}; known: {', '.join(FAMILIES)}") from None


def symmetry_ideal(item: Item) -> int:
    """Rotational order of the item's nominal shape (0 round), beyond Item.symmetry's 0/1/2 codes."""
    return int(item.params.get("symmetry_ideal", item.symmetry))


def exactly_symmetric(item: Item) -> bool:
    """True when a turn by a symmetry angle gives the very same object (rigid or artificial items)."""
    return bool(item.artificial or item.params.get("rigid", False))


def equivalent_turns_deg(substrate: Item) -> tuple[float, ...] | None:
    """Turns of the whole layout about the substrate's centroid that give the same product: (0,) for a
    substrate with a frame of its own, (0, 180) or the four quarter turns for an exactly 2- or 4-fold one,
    None for a round one (any turn: nothing on a new pizza says where the taught one's axes were)."""
    n = symmetry_ideal(substrate)
    if n == 0:
        return None
    if not exactly_symmetric(substrate):
        return (0.0,)
    return tuple(k * 360.0 / n for k in range(max(n, 1)))


@dataclass
class Arrival:
    """A new substrate as it arrives, the components the robot will put on it, and where they belong."""

    substrate: Item
    pose: Pose                      # belt frame (x_b, y_b, theta)
    components: list[Item]          # one per layout part, dispensed for this substrate
    targets_local: list[Pose]       # intended poses in the substrate's own frame

    def targets_b(self) -> list[Pose]:
        return [compose_pose(self.pose, t) for t in self.targets_local]


@dataclass
class Case:
    """One family in one condition: the teaching example and the new substrates that follow it."""

    family: Family
    artificial: bool
    seed: int
    substrate: Item                         # the taught substrate
    components: list[Item]                  # the example's components, in the order they were added
    layout: list[Pose]                      # where the operator laid them (substrate frame)
    teach_poses: list[Pose]                 # the substrate's pose in the bare scan, then after each stage
    component_items: dict[str, Item]        # per kind: the component scanned at the dispenser
    component_poses: dict[str, Pose]
    arrivals: list[Arrival] = field(default_factory=list)

    def teach_scene(self, stage: int) -> list[tuple[Item, float, float, float]]:
        """What lies on the belt for teaching scan ``stage`` (0 the bare substrate, k after k components)."""
        pose = self.teach_poses[stage]
        out = [(self.substrate, *pose)]
        out += [(self.components[k], *compose_pose(pose, self.layout[k])) for k in range(stage)]
        return out

    def arrival_scene(self, k: int) -> list[tuple[Item, float, float, float]]:
        a = self.arrivals[k]
        return [(a.substrate, *a.pose)]


def size_ratio(taught: Item, new: Item) -> tuple[float, float]:
    pt, pn = taught.params, new.params
    if "size_u_mm" not in pt or "size_u_mm" not in pn:
        return 1.0, 1.0
    return pn["size_u_mm"] / pt["size_u_mm"], pn["size_v_mm"] / pt["size_v_mm"]


def make_case(name: str, condition: str, seed: int, n_new: int, *, x_b_mm: float = 0.0) -> Case:
    """Draw one family's case: the example (substrate, components, hand-laid layout, re-seat poses), the
    component scanned per kind, and n_new arriving substrates with their components and intended poses.
    x_b_mm: where along the belt the substrates are put (the scanning code moves them to its window)."""
    fam = family(name)
    if condition not in CONDITIONS:
        raise ZooError(f"unknown condition {condition!r}; one of {', '.join(CONDITIONS)}")
    if n_new < 1:
        raise ZooError(f"n_new must be >= 1, got {n_new}")
    art = condition == "artificial"
    rng = np.random.default_rng([int(seed), CONDITIONS.index(condition), sum(map(ord, fam.name))])
    substrate = make(fam.substrate, rng, art)
    comps = [make(p.kind, rng, art) for p in fam.parts]
    if art:
        layout = [p.local for p in fam.parts]
    else:
        sxy, sth = fam.hand_sigma_mm, fam.hand_sigma_deg
        layout = [(p.u_mm + float(rng.normal(0, sxy)), p.v_mm + float(rng.normal(0, sxy)),
                   p.angle_deg + float(rng.normal(0, sth))) for p in fam.parts]
    theta0 = float(rng.uniform(-20.0, 20.0))
    y0 = float(rng.uniform(-4.0, 4.0))
    teach_poses = [(x_b_mm, y0, theta0)]
    for _ in fam.parts:
        teach_poses.append((x_b_mm + float(rng.uniform(-RESEAT_MM, RESEAT_MM)) * 0.3,
                            y0 + float(rng.uniform(-RESEAT_MM, RESEAT_MM)),
                            theta0 + float(rng.uniform(-RESEAT_DEG, RESEAT_DEG))))
    comp_items, comp_poses = {}, {}
    for kind in fam.kinds:
        comp_items[kind] = make(kind, rng, art)
        comp_poses[kind] = (x_b_mm, float(rng.uniform(-20.0, 20.0)),
                            float(rng.uniform(*COMPONENT_SCAN_THETA_DEG)))
    case = Case(fam, art, int(seed), substrate, comps, layout, teach_poses, comp_items, comp_poses)
    for _ in range(n_new):
        # Artificial: the same rigid substrate every time (a copy per trip, as the trial does).
        new_sub = copy.deepcopy(substrate) if art else make(fam.substrate, rng, False)
        pose = (x_b_mm, y0 + float(rng.uniform(-ARRIVAL_MM, ARRIVAL_MM)),
                theta0 + float(rng.uniform(-ARRIVAL_DEG, ARRIVAL_DEG)))
        new_comps = [comp_items[p.kind] if art else make(p.kind, rng, False) for p in fam.parts]
        su, sv = size_ratio(substrate, new_sub) if fam.scaled_layout else (1.0, 1.0)
        targets = [(u * su, v * sv, a) for u, v, a in layout]
        case.arrivals.append(Arrival(new_sub, pose, new_comps, targets))
    return case
