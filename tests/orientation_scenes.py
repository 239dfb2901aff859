# Test helpers: products whose outline leaves the rotation ambiguous, scanned at the paper's pitches.
"""Scenes for orientation tests: a round pizza with round toppings, a near-square slice, a rectangular tray
with an oriented fillet, olive halves on a cracker.

Items are made here from firmware_io.sim.plant.item_shapes (the simulated plant has no pizza or tray). Scans
are rendered ideal at 0.5 mm, then given the paper's sensor geometry where asked: columns resampled to the
1.4 mm cross pitch, 0.25 mm noise and dropouts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from appliance.matching.api import angle_error_deg
from appliance.scanfile import Scan
from appliance.teaching.planner import Plan
from firmware_io.sim.bench.teach_scenarios import on
from firmware_io.sim.plant import item_shapes as S
from firmware_io.sim.plant import items
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.world import World

RENDER_PITCH_MM = 0.5
CROSS_PITCH_MM = 1.4
NOISE_MM = 0.25
DROPOUT_FRAC = 0.003
WINDOW = (0.0, 239.5, 0.0, 249.5)
ITEM_PITCH_MM = 0.25


def _item(kind, edge, height, *, symmetry=1, artificial=False, params=None) -> items.Item:
    mat = np.full(edge.shape, items.Material.MATTE, np.uint8)
    return items._finish(kind, ITEM_PITCH_MM, edge.astype(np.float32), height.astype(np.float32), mat,
                         symmetry=symmetry, artificial=artificial, params=params or {})


def pizza(rng, diameter_mm: float = 160.0) -> items.Item:
    """A round base 6 mm thick with a crust ring 4 mm higher; an outline irregular by <= 0.6 mm."""
    r = diameter_mm / 2
    u, v = S.grid(r + 2, r + 2, ITEM_PITCH_MM)
    edge = S.outline_offset(u, v, S.fourier_outline(rng, rng.uniform(0.3, 0.6))) - (np.hypot(u, v) - r)
    crust = S.smoothstep((12.0 - edge) / 4.0)
    tex = 0.2 * S.smooth_noise(rng, edge.shape, ITEM_PITCH_MM, 4.0)
    return _item("pizza", edge, 6.0 + 4.0 * crust + tex, params={"diameter_mm": diameter_mm})


def topping_disc(rng, diameter_mm: float = 30.0, thickness_mm: float = 3.0) -> items.Item:
    d = diameter_mm * rng.uniform(0.97, 1.03)
    u, v = S.grid(d / 2 + 1, d / 2 + 1, ITEM_PITCH_MM)
    edge = d / 2 - np.hypot(u, v)
    return _item("topping", edge, np.full(edge.shape, thickness_mm), symmetry=0)


def slice_rect(rng, su_mm: float, sv_mm: float, corner_mm: float = 14.0, *, outline_mm: float = 0.8,
               thickness_mm: float = 11.0, dome_mm: float = 0.8, kind: str = "slice") -> items.Item:
    """A rounded rectangle with a natural outline (outline_mm = 0: exact, an artificial part)."""
    u, v = S.grid(su_mm / 2 + 2, sv_mm / 2 + 2, ITEM_PITCH_MM)
    edge = -S.rounded_rect_sdf(u, v, su_mm / 2, sv_mm / 2, corner_mm)
    if outline_mm > 0:
        edge = edge + S.outline_offset(u, v, S.fourier_outline(rng, outline_mm))
    h = thickness_mm + dome_mm * S.smoothstep(edge / (0.5 * min(su_mm, sv_mm)))
    if outline_mm > 0:
        h = h + 0.15 * S.smooth_noise(rng, edge.shape, ITEM_PITCH_MM, 1.5)
    return _item(kind, edge, h, artificial=outline_mm == 0)


def tray(su_mm: float = 180.0, sv_mm: float = 120.0, wall_mm: float = 25.0) -> items.Item:
    """A rigid tray: walls 4 mm thick, wall_mm high, a floor 2.5 mm thick (exactly two-fold)."""
    u, v = S.grid(su_mm / 2, sv_mm / 2, ITEM_PITCH_MM)
    edge = -S.rounded_rect_sdf(u, v, su_mm / 2, sv_mm / 2, 8.0)
    h = np.where(edge < 4.0, wall_mm, 2.5)
    return _item("tray", edge, h, artificial=True)


def fillet(rng, length_mm: float = 110.0, width_mm: float = 50.0) -> items.Item:
    """An oriented fish fillet: wide and thick at the head end (+u), tapering to the tail."""
    u, v = S.grid(length_mm / 2 + 1, width_mm / 2 + 1, ITEM_PITCH_MM)
    s = np.clip((u + length_mm / 2) / length_mm, 0, 1)        # 0 at the tail, 1 at the head
    half_w = width_mm / 2 * (0.35 + 0.65 * np.sqrt(np.sin(np.pi * np.clip(0.15 + 0.8 * s, 0, 1))))
    edge = np.minimum(half_w - np.abs(v), length_mm / 2 - np.abs(u))
    h = 4.0 + 8.0 * s * np.clip(edge / 8.0, 0, 1)
    return _item("fillet", edge, h)


def olive_half(rng) -> items.Item:
    """A halved olive lying cut face down: a 22 x 15 mm ellipse, domed 6 mm (two-fold)."""
    a, b = 11.0 * rng.uniform(0.97, 1.03), 7.5 * rng.uniform(0.97, 1.03)
    u, v = S.grid(a + 1, b + 1, ITEM_PITCH_MM)
    rho = np.clip(1 - (u / a) ** 2 - (v / b) ** 2, 0, 1)
    edge = -S.ellipse_sdf(u, v, a, b)
    return _item("olive_half", edge, 1.6 + 4.4 * np.sqrt(rho), symmetry=2)


def scan_of(placements, seed: int, *, paper: bool = True) -> Scan:
    """Render (item, x, y, theta) in stacking order; ``paper``: 1.4 mm across, 0.25 mm noise, dropouts."""
    w = World(Belt(0.0))
    for item, x, y, th in placements:
        w.place(item, x, y, th)
    r = w.render(*WINDOW, RENDER_PITCH_MM)
    h = np.array(r.height_mm, dtype=np.float32)
    meta = {"frame": "scanner", "repaired": False, "belt_x0_mm": 0.0}
    if not paper:
        return Scan(h, RENDER_PITCH_MM, RENDER_PITCH_MM, meta)
    rng = np.random.default_rng(seed)
    y_src = np.arange(h.shape[1]) * RENDER_PITCH_MM
    y_dst = np.arange(0.0, y_src[-1], CROSS_PITCH_MM)
    h = np.stack([np.interp(y_dst, y_src, row) for row in h]).astype(np.float32)
    h += rng.normal(0.0, NOISE_MM, h.shape).astype(np.float32)
    h[rng.random(h.shape) < DROPOUT_FRAC] = np.nan
    return Scan(h, RENDER_PITCH_MM, CROSS_PITCH_MM, meta)


@dataclass
class Product:
    substrate: items.Item
    components: list          # items added in the taught stages, in order
    locals_: list             # (u, v, angle) of each on the substrate
    comp_item: items.Item
    comp_pose: tuple[float, float, float]


def teaching_scans(p: Product, poses, *, paper: bool = True, seed: int = 0):
    """(S0, [S1..Sn], C) with the substrate at poses[k] in scan k."""
    def scene(pose, n):
        return [(p.substrate, *pose)] + [(p.components[k], *on(pose, p.locals_[k])) for k in range(n)]

    s0 = scan_of(scene(poses[0], 0), seed + 1, paper=paper)
    n = len(p.components)
    stages = [scan_of(scene(poses[k], k), seed + 10 + k, paper=paper) for k in range(1, n + 1)]
    comp = scan_of([(p.comp_item, *p.comp_pose)], seed + 3, paper=paper)
    return s0, stages, comp


def errors(p: Product, plan: Plan, new_pose, scale=(1.0, 1.0)):
    """Position (mm) and angle (deg) error of every placement against the taught layout on the new pose."""
    pos, ang = [], []
    for k, q in enumerate(plan.placements):
        tx, ty, tth = on(new_pose, p.locals_[k], scale)
        pos.append(math.hypot(q.x_mm - tx, q.y_mm - ty))
        ang.append(angle_error_deg(q.theta_deg, tth - p.comp_pose[2], q.symmetry))
    return pos, ang
