# Test helpers: teaching scenarios built from the simulated world's items, with truth (tests may read it).
"""Teach-and-plan scenarios on the simulation's natural (or artificial) items.

The world renders ideal surfaces; sensor noise and dropouts are added here, and the scans go through the
appliance's real repair. Between teaching scans the operator lifts the substrate and puts it back at another
pose. A new substrate (another natural item of the same kind) is then planned. The target of each component
is its taught position in the substrate's own (u, v) coordinates scaled by the new item's size ratio (the
paper's "correctly proportioned scaled product"); its orientation is the taught one turned with the
substrate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from appliance.matching.api import angle_error_deg
from appliance.scanfile import Scan
from appliance.teaching.planner import plan
from appliance.teaching.teach import teach
from firmware_io.sim.plant import items
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.world import World
from firmware_io.sim.trial.inspection import noisy_scan

PITCH = 0.5
WINDOW = (0.0, 239.5, 0.0, 249.5)    # belt-frame window = scan frame (x_min = y_min = 0)


def scan_of(placements, seed: int) -> Scan:
    """Render (item, x, y, theta) in stacking order with noise and dropouts, as an unrepaired scan (the
    trial's simulated scanner: transparent walls seen at their top edge, noise, gaps)."""
    w = World(Belt(0.0))
    for item, x, y, th in placements:
        w.place(item, x, y, th)
    return noisy_scan(w, WINDOW, PITCH, np.random.default_rng(seed))


def on(sub_pose, local, scale=(1.0, 1.0)):
    """A component's belt pose from its pose (u, v, angle) in the substrate's coordinates."""
    x0, y0, th0 = sub_pose
    u, v, a = local
    c, s = math.cos(math.radians(th0)), math.sin(math.radians(th0))
    uu, vv = u * scale[0], v * scale[1]
    return x0 + c * uu - s * vv, y0 + s * uu + c * vv, th0 + a


@dataclass
class Scenario:
    substrate: items.Item
    new_substrate: items.Item
    scale: tuple[float, float]                 # new / taught size along the substrate's u and v
    base: list                                 # (item, local) already on the substrate (product B)
    components: list                           # items added in the taught stages
    locals_: list                              # their (u, v, angle) on the substrate
    comp_item: items.Item                      # the component scanned for learning
    teach_poses: list                          # substrate pose of each teaching scan
    new_pose: tuple[float, float, float]
    comp_pose: tuple[float, float, float]


@dataclass
class Outcome:
    errors_mm: list[float]
    angle_errors_deg: list[float]
    symmetries: list[int]
    teach_s: float
    plan_s: float


def run(sc: Scenario, method: str = "improved") -> Outcome:
    def scene(pose, n, substrate, scl=(1.0, 1.0)):
        out = [(substrate, *pose)]
        out += [(it, *on(pose, loc, scl)) for it, loc in sc.base]
        out += [(sc.components[k], *on(pose, sc.locals_[k], scl)) for k in range(n)]
        return out

    n = len(sc.components)
    sub_scan = scan_of(scene(sc.teach_poses[0], 0, sc.substrate), 1)
    stage_scans = [scan_of(scene(sc.teach_poses[k], k, sc.substrate), 10 + k) for k in range(1, n + 1)]
    comp_scan = scan_of([(sc.comp_item, *sc.comp_pose)], 3)
    t0 = time.perf_counter()
    template = teach("p", sub_scan, stage_scans, comp_scan, method=method)
    t1 = time.perf_counter()
    new_scan = scan_of(scene(sc.new_pose, 0, sc.new_substrate, sc.scale), 4)
    t2 = time.perf_counter()
    result = plan(template, new_scan)
    t3 = time.perf_counter()
    errs, angs, syms = [], [], []
    for k, p in enumerate(result.placements):
        tx, ty, tth = on(sc.new_pose, sc.locals_[k], sc.scale)
        errs.append(math.hypot(p.x_mm - tx, p.y_mm - ty))
        angs.append(angle_error_deg(p.theta_deg, tth - sc.comp_pose[2], p.symmetry))
        syms.append(p.symmetry)
    return Outcome(errs, angs, syms, t1 - t0, t3 - t2)


def size_ratio(a: items.Item, b: items.Item) -> tuple[float, float]:
    """How much larger b is than a along u and v (1, 1 for items without a size)."""
    pa, pb = a.params, b.params
    if "size_u_mm" in pa:
        return pb["size_u_mm"] / pa["size_u_mm"], pb["size_v_mm"] / pa["size_v_mm"]
    return 1.0, 1.0


def _poses(rng, n, centre=(120.0, 125.0), turn_deg=180.0, about_deg=0.0):
    """Substrate poses as an operator puts them down: anywhere near the centre, turned up to turn_deg."""
    return [(centre[0] + rng.uniform(-6, 6), centre[1] + rng.uniform(-6, 6),
             about_deg + rng.uniform(-turn_deg, turn_deg)) for _ in range(n)]


# A new substrate whose outline is (near) four- or two-fold symmetric and which carries nothing yet can only
# be oriented by assuming the line loads it roughly as the taught one lay: within this of it. The same holds
# when an artificial (exactly symmetric) substrate is put back between teaching scans.
LOADING_TURN_DEG = 30.0
RESEAT_TURN_DEG = 20.0  # each re-seat within this of a common angle: within 40 degrees of each other


def product_a(seed: int, artificial: bool = False) -> Scenario:
    """Three cucumber slices on a slice of bread."""
    rng = np.random.default_rng(seed)
    bread, new_bread = (items.bread_slice(rng, artificial=artificial) for _ in range(2))
    cukes = [items.cucumber_slice(rng, artificial=artificial) for _ in range(3)]
    locals_ = [(25.0, 22.0, 0.0), (-24.0, 20.0, 0.0), (0.0, -25.0, 0.0)]
    teach_poses = _poses(rng, 4, turn_deg=RESEAT_TURN_DEG if artificial else 180.0)
    new_pose = _poses(rng, 1, turn_deg=LOADING_TURN_DEG, about_deg=teach_poses[0][2])[0]
    return Scenario(bread, new_bread, size_ratio(bread, new_bread), [], cukes, locals_,
                    items.cucumber_slice(rng, artificial=artificial), teach_poses, new_pose,
                    (60.0, 60.0, rng.uniform(-180, 180)))


def product_b(seed: int, artificial: bool = False) -> Scenario:
    """Two oriented sausage slices on bread that already carries three cucumber slices."""
    rng = np.random.default_rng(seed)
    bread, new_bread = (items.bread_slice(rng, artificial=artificial) for _ in range(2))
    base = [(items.cucumber_slice(rng, artificial=artificial), loc)
            for loc in ((25.0, 22.0, 0.0), (-24.0, 20.0, 0.0), (0.0, -25.0, 0.0))]
    sausages = [items.sausage_slice(rng, artificial=artificial) for _ in range(2)]
    locals_ = [(10.0, 5.0, 40.0), (-15.0, -15.0, -60.0)]
    return Scenario(bread, new_bread, size_ratio(bread, new_bread), base, sausages, locals_,
                    items.sausage_slice(rng, artificial=artificial), _poses(rng, 3), _poses(rng, 1)[0],
                    (60.0, 60.0, rng.uniform(-180, 180)))


def product_c(seed: int, artificial: bool = False) -> Scenario:
    """Two diagonal chicken pieces on lettuce in a transparent container (lettuce redrawn each time)."""
    rng = np.random.default_rng(seed)
    bed, new_bed = (items.lettuce_container(rng, container_seed=seed, flat=artificial, artificial=artificial)
                    for _ in range(2))
    chicken = [items.chicken_diagonal(rng, artificial=artificial) for _ in range(2)]
    locals_ = [(-40.0, 5.0, 80.0), (40.0, -5.0, -100.0)]
    # Teaching re-seats may turn it any way; a new container comes loaded roughly as the taught one lay.
    teach_poses = _poses(rng, 3, turn_deg=RESEAT_TURN_DEG if artificial else 180.0)
    new_pose = _poses(rng, 1, turn_deg=LOADING_TURN_DEG, about_deg=teach_poses[0][2])[0]
    return Scenario(bed, new_bed, (1.0, 1.0), [], chicken, locals_,
                    items.chicken_diagonal(rng, artificial=artificial), teach_poses, new_pose,
                    (60.0, 60.0, rng.uniform(-180, 180)))
