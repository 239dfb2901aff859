# Item generators for the product zoo: pizzas, crackers, slices, trays and their toppings, beyond A, B and C.
"""More simulated food items (the zoo of firmware_io/sim/plant/zoo.py), built like those of items.py.

Every natural item draws its size from a seed: a common scale of 93-107 % of nominal and an anisotropy of up
to 3 % between its two axes (ZOO_SCALE, ZOO_ANISOTROPY), an outline perturbed by low-order Fourier terms, and
its own relief and texture. Every artificial item is the rigid control version: nominal size, flat top(s),
MATTE, no randomness. ``params`` holds the drawn dimensions (size_u_mm, size_v_mm for every item: the truth
that maps a layout onto a differently sized substrate) and ``symmetry_ideal``, the rotational order of the
nominal shape (0 round, 1, 2, 4, 6), which the symmetry code of Item (0/1/2 only) cannot always say.
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Any

import numpy as np

from firmware_io.sim.plant import item_shapes as S
from firmware_io.sim.plant.items import (
    DEFAULT_PITCH_MM,
    Item,
    Material,
    _artificial_slab,
    _check_pitch,
    _finish,
    _glossy_spots,
)

ZOO_SCALE = (0.93, 1.07)   # natural size as a fraction of nominal
ZOO_ANISOTROPY = 0.0148    # +-: the two axes differ by up to 3 % ((1 + a) / (1 - a) <= 1.030)


def natural_size(rng: np.random.Generator, nominal_u_mm: float, nominal_v_mm: float) -> tuple[float, float]:
    """(size_u_mm, size_v_mm) of one natural item: a common scale and a small anisotropy."""
    scale = rng.uniform(*ZOO_SCALE)
    aniso = rng.uniform(-ZOO_ANISOTROPY, ZOO_ANISOTROPY)
    return nominal_u_mm * scale * (1.0 + aniso), nominal_v_mm * scale * (1.0 - aniso)


# ---- substrates ---------------------------------------------------------------------------------------


def _round_base(rng, kind: str, p: float, diameter_mm: float, *, artificial: bool, base_mm: float,
                rim_mm: float, rim_width_mm: float, wobble_mm: float, texture_mm: float,
                dark_rim: bool, glossy: bool) -> Item:
    """A round base (pizza, cracker) with a raised rim: flat in the artificial version, else natural."""
    if artificial:
        r = diameter_mm / 2
        u, v = S.grid(r, r, p)
        d_edge = r - np.sqrt(u * u + v * v)
        height = np.where(d_edge < rim_width_mm, base_mm + rim_mm, base_mm).astype(np.float32)
        mat = np.full(d_edge.shape, Material.MATTE, np.uint8)
        params = {"size_u_mm": diameter_mm, "size_v_mm": diameter_mm, "thickness_mm": base_mm,
                  "rim_mm": rim_mm, "rim_width_mm": rim_width_mm, "symmetry_ideal": 0}
        return _finish(kind, p, d_edge, height, mat, symmetry=0, artificial=True, params=params)
    su, sv = natural_size(rng, diameter_mm, diameter_mm)
    a, b = su / 2, sv / 2
    coeffs = S.fourier_outline(rng, rng.uniform(0.5, 1.0) * wobble_mm, 2, 7)
    u, v = S.grid(a + wobble_mm + 1, b + wobble_mm + 1, p)
    d_edge = S.outline_offset(u, v, coeffs) - S.ellipse_sdf(u, v, a, b)
    shape = d_edge.shape
    t = base_mm * rng.uniform(0.9, 1.1)
    # The rim's width and height vary around the base: hand-made, and an orientation cue a person sees.
    w_rim = rim_width_mm * (1.0 + 0.25 * S.outline_offset(u, v, S.fourier_outline(rng, 1.0, 1, 4)))
    rim_var = 0.15 * np.clip(S.smooth_noise(rng, shape, p, 25.0), -2, 2)
    rim = rim_mm * rng.uniform(0.85, 1.15) * (1.0 + rim_var)
    x = np.clip(d_edge / np.maximum(w_rim, 1.0), 0.0, 1.5)
    hill = np.exp(-(((x - 0.5) / 0.35) ** 2))
    height = (t + rim * hill) * S.edge_round(d_edge, 3.0, 0.4)
    height = height + texture_mm * np.clip(S.smooth_noise(rng, shape, p, 2.5), -2, 2)
    height = height + 0.5 * texture_mm * np.clip(S.smooth_noise(rng, shape, p, 10.0), -2, 2)
    mat = np.full(shape, Material.MATTE, np.uint8)
    if glossy:
        mat[_glossy_spots(rng, shape, p, 5.0, 1.3) & (x > 1.0)] = Material.GLOSSY
    if dark_rim:
        mat[(x < 1.0) & (S.smooth_noise(rng, shape, p, 7.0) > 0.8)] = Material.DARK
    params = {"size_u_mm": su, "size_v_mm": sv, "thickness_mm": t, "rim_mm": rim_mm,
              "rim_width_mm": rim_width_mm, "symmetry_ideal": 0}
    return _finish(kind, p, d_edge, height.astype(np.float32), mat, symmetry=0, artificial=False,
                   params=params)


def pizza_base(rng: np.random.Generator, *, artificial: bool = False,
               pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A round pizza, 160 mm, 6 mm of topped dough with a raised crust (8 mm higher, 16 mm wide) whose width
    and height vary around it, cheese bubbles, oily GLOSSY spots, DARK burnt patches on the crust.
    Artificial: a 160 mm disc, 6 mm, with a flat 16 mm wide ring 14 mm high."""
    p = _check_pitch(pitch_mm)
    return _round_base(rng, "pizza_base", p, 160.0, artificial=artificial, base_mm=6.0, rim_mm=8.0,
                       rim_width_mm=16.0, wobble_mm=2.0, texture_mm=0.25, dark_rim=True, glossy=True)


def round_cracker(rng: np.random.Generator, *, artificial: bool = False,
                  pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A round cracker, 65 mm, 5 mm thick with a low 1 mm rim 5 mm wide and docking dents.
    Artificial: a 65 mm disc, 5 mm, flat rim ring 6 mm high."""
    p = _check_pitch(pitch_mm)
    it = _round_base(rng, "round_cracker", p, 65.0, artificial=artificial, base_mm=5.0, rim_mm=1.0,
                     rim_width_mm=5.0, wobble_mm=0.4, texture_mm=0.08, dark_rim=False, glossy=False)
    if artificial:
        return it
    # Docking dents: 1.5 mm holes 0.8 mm deep on a 9 mm grid turned at random.
    ang = rng.uniform(0, math.pi)
    u = it.u_mm[:, None] - 4.5 * rng.uniform(-1, 1)
    v = it.v_mm[None, :] - 4.5 * rng.uniform(-1, 1)
    gu = u * math.cos(ang) + v * math.sin(ang)
    gv = -u * math.sin(ang) + v * math.cos(ang)
    du, dv = (gu + 4.5) % 9.0 - 4.5, (gv + 4.5) % 9.0 - 4.5
    dent = (du * du + dv * dv) < 0.75**2
    inner = it.edge >= 6.0
    h = np.array(it.height_mm)
    h[dent & inner] = np.maximum(h[dent & inner] - 0.8, 0.5)
    return Item(it.kind, it.pitch_mm, h, np.array(it.material), it.origin_uv_mm, it.symmetry, False,
                edge_mm=np.array(it.edge_mm), params=it.params)


def _rect_slice(rng, kind: str, p: float, size_mm: tuple[float, float], *, artificial: bool,
                corner_mm: tuple[float, float], thickness_mm: float, texture_mm: float, crust_mm: float,
                dark_frac: float, symmetry_ideal: int, blisters_mm: float = 0.0) -> Item:
    """A rounded-rectangle slice (bread, toast, rye, flatbread); long side along u."""
    nu, nv = size_mm
    symmetry = 2 if symmetry_ideal in (2, 4) else 1
    if artificial:
        r = float(np.mean(corner_mm))
        u, v = S.grid(nu / 2, nv / 2, p)
        params = {"size_u_mm": nu, "size_v_mm": nv, "corner_mm": r, "symmetry_ideal": symmetry_ideal}
        sdf = S.rounded_rect_sdf(u, v, nu / 2, nv / 2, r)
        return _artificial_slab(kind, p, -sdf, thickness_mm, symmetry=symmetry, params=params)
    su, sv = natural_size(rng, nu, nv)
    r = rng.uniform(*corner_mm)
    wob = rng.uniform(0.4, 1.2)
    coeffs = S.fourier_outline(rng, wob)
    u, v = S.grid(su / 2 + 2, sv / 2 + 2, p)
    d_edge = S.outline_offset(u, v, coeffs) - S.rounded_rect_sdf(u, v, su / 2, sv / 2, r)
    shape = d_edge.shape
    t = thickness_mm * rng.uniform(0.92, 1.08)
    dome = rng.uniform(0.3, 1.0)
    # A slice is thicker at one end (the loaf's curve): an orientation a person sees in the relief. +u is
    # the thick end, so the frame the layout is laid in is one a person can find on the next slice.
    slope = rng.uniform(0.4, 1.0)
    height = t + dome * S.smoothstep(d_edge / (0.4 * min(su, sv))) + slope * u / su
    crust = d_edge < 4.0
    height = height + np.where(crust, crust_mm, 0.0)
    height = height + texture_mm * np.clip(S.smooth_noise(rng, shape, p, 1.5), -2, 2)
    if blisters_mm > 0:
        height = height + blisters_mm * np.clip(S.smooth_noise(rng, shape, p, 9.0) - 1.0, 0, 2)
    height = height * S.edge_round(d_edge, 2.0, 0.6)
    mat = np.full(shape, Material.MATTE, np.uint8)
    if dark_frac > 0:
        thr = NormalDist().inv_cdf(1.0 - dark_frac)  # the noise field is roughly unit normal
        dark_field = S.smooth_noise(rng, shape, p, 8.0)
        mat[(dark_field > thr) & (crust | (S.smooth_noise(rng, shape, p, 15.0) > 0.7))] = Material.DARK
    params = {"size_u_mm": su, "size_v_mm": sv, "corner_mm": r, "thickness_mm": t, "dome_mm": dome,
              "slope_mm": slope, "wobble_mm": wob, "symmetry_ideal": symmetry_ideal}
    return _finish(kind, p, d_edge, height.astype(np.float32), mat, symmetry=symmetry, artificial=False,
                   params=params)


def square_bread(rng: np.random.Generator, *, artificial: bool = False,
                 pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A near-square bread slice 100 x 96 mm, 12 mm, domed, with crust. Artificial: 100 x 96, flat 12 mm."""
    return _rect_slice(rng, "square_bread", _check_pitch(pitch_mm), (100.0, 96.0), artificial=artificial,
                       corner_mm=(10.0, 16.0), thickness_mm=12.0, texture_mm=0.15, crust_mm=-0.3,
                       dark_frac=0.3, symmetry_ideal=2)


def rye_slice(rng: np.random.Generator, *, artificial: bool = False,
              pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A rectangular rye slice 120 x 80 mm, 10 mm, dark crust. Artificial: 120 x 80, flat 10 mm."""
    return _rect_slice(rng, "rye_slice", _check_pitch(pitch_mm), (120.0, 80.0), artificial=artificial,
                       corner_mm=(6.0, 12.0), thickness_mm=10.0, texture_mm=0.2, crust_mm=0.3,
                       dark_frac=0.5, symmetry_ideal=2)


def toast_slice(rng: np.random.Generator, *, artificial: bool = False,
                pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A 105 mm square toast, 14 mm, strongly textured (pores +-0.5 mm), toasted DARK patches.
    Artificial: 105 x 105, flat 14 mm."""
    return _rect_slice(rng, "toast_slice", _check_pitch(pitch_mm), (105.0, 105.0), artificial=artificial,
                       corner_mm=(8.0, 14.0), thickness_mm=14.0, texture_mm=0.5, crust_mm=0.2,
                       dark_frac=0.35, symmetry_ideal=4)


def flatbread(rng: np.random.Generator, *, artificial: bool = False,
              pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """An oblong flatbread 170 x 120 mm, 8 mm, with blisters up to ~3 mm and charred spots.
    Artificial: 170 x 120, flat 8 mm."""
    return _rect_slice(rng, "flatbread", _check_pitch(pitch_mm), (170.0, 120.0), artificial=artificial,
                       corner_mm=(20.0, 30.0), thickness_mm=8.0, texture_mm=0.2, crust_mm=0.0,
                       dark_frac=0.2, symmetry_ideal=2, blisters_mm=1.5)


def _tray(kind: str, p: float, size_u_mm: float, size_v_mm: float, wall_height_mm: float) -> Item:
    """A rigid opaque plastic tray: rounded rectangle, vertical walls 2 mm thick, 2 mm floor, MATTE."""
    hu, hv, r, wall, floor = size_u_mm / 2, size_v_mm / 2, 10.0, 2.0, 2.0
    u, v = S.grid(hu, hv, p)
    sdf = S.rounded_rect_sdf(u, v, hu, hv, r)
    height = np.where(sdf <= -wall, floor, wall_height_mm).astype(np.float32)
    mat = np.full(sdf.shape, Material.MATTE, np.uint8)
    params = {"size_u_mm": size_u_mm, "size_v_mm": size_v_mm, "corner_mm": r, "wall_height_mm":
              wall_height_mm, "wall_mm": wall, "floor_mm": floor, "rigid": True, "symmetry_ideal": 2}
    return _finish(kind, p, -sdf, height, mat, symmetry=2, artificial=True, params=params)


def fish_tray(rng: np.random.Generator, *, artificial: bool = False,
              pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A rigid rectangular tray 190 x 130 mm with 25 mm walls (the same in every condition: rng unused)."""
    return _tray("fish_tray", _check_pitch(pitch_mm), 190.0, 130.0, 25.0)


def lunch_box(rng: np.random.Generator, *, artificial: bool = False,
              pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A rigid deep container 160 x 110 mm with 35 mm walls (the same in every condition: rng unused)."""
    return _tray("lunch_box", _check_pitch(pitch_mm), 160.0, 110.0, 35.0)


def hex_cracker(rng: np.random.Generator, *, artificial: bool = False,
                pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A puffed rice cracker, a regular hexagon 96 mm across its corners, 7 mm thick, corners rounded 4 mm,
    a puffed surface (grains +-0.4 mm), a low dome, browned DARK grains; nominally six-fold. Artificial:
    the same hexagon, flat 7 mm."""
    p = _check_pitch(pitch_mm)
    r_corner_mm = 48.0
    angles = np.radians(np.arange(6) * 60.0)
    if artificial:
        su = sv = 2 * r_corner_mm
        r = 4.0
    else:
        su, sv = natural_size(rng, 2 * r_corner_mm, 2 * r_corner_mm)
        r = 4.0 * rng.uniform(0.7, 1.3)
    verts = np.stack([0.5 * su * np.cos(angles), 0.5 * sv * np.sin(angles)], axis=1)
    u, v = S.grid(0.5 * su + 2, 0.5 * sv + 2, p)
    sdf = S.convex_polygon_sdf(u, v, S.inset_convex_polygon(verts, r)) - r
    params: dict[str, Any] = {"size_u_mm": su, "size_v_mm": sv, "corner_mm": r, "symmetry_ideal": 6}
    if artificial:
        return _artificial_slab("hex_cracker", p, -sdf, 7.0, symmetry=2, params=params)
    d_edge = S.outline_offset(u, v, S.fourier_outline(rng, rng.uniform(0.3, 0.8), 2, 7)) - sdf
    shape = d_edge.shape
    t = 7.0 * rng.uniform(0.9, 1.1)
    dome = rng.uniform(0.3, 1.2)
    height = t + dome * S.smoothstep(d_edge / 30.0)
    height = height + 0.4 * np.clip(S.smooth_noise(rng, shape, p, 2.0), -2, 2)
    height = height * S.edge_round(d_edge, 2.0, 0.5)
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[S.smooth_noise(rng, shape, p, 3.0) > 1.6] = Material.DARK
    params.update(thickness_mm=t, dome_mm=dome)
    return _finish("hex_cracker", p, d_edge, height.astype(np.float32), mat, symmetry=2, artificial=False,
                   params=params)


def bagel(rng: np.random.Generator, *, artificial: bool = False, pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A bagel lying flat: a ring 105 mm across with a 32 mm hole, 28 mm high, its top rounded like a torus,
    GLOSSY baked crust, sesame seeds (+-0.5 mm bumps); the hole sits off centre by up to 3 mm and both
    outlines wander. Artificial: a flat ring 105 / 32 mm, 26 mm high."""
    p = _check_pitch(pitch_mm)
    outer_mm, inner_mm, high_mm = 105.0, 32.0, 28.0
    if artificial:
        u, v = S.grid(outer_mm / 2, outer_mm / 2, p)
        rho = np.sqrt(u * u + v * v)
        d_edge = np.minimum(outer_mm / 2 - rho, rho - inner_mm / 2)
        params = {"size_u_mm": outer_mm, "size_v_mm": outer_mm, "hole_mm": inner_mm, "symmetry_ideal": 0}
        return _artificial_slab("bagel", p, d_edge, 26.0, symmetry=0, params=params)
    su, sv = natural_size(rng, outer_mm, outer_mm)
    a, b = su / 2, sv / 2
    u, v = S.grid(a + 3, b + 3, p)
    d_out = (S.outline_offset(u, v, S.fourier_outline(rng, rng.uniform(0.8, 2.0), 2, 6))
             - S.ellipse_sdf(u, v, a, b))
    off = rng.uniform(-3.0, 3.0, 2)
    hole_r = 0.5 * inner_mm * rng.uniform(0.85, 1.15)
    uh, vh = u - off[0], v - off[1]
    d_in = S.ellipse_sdf(uh, vh, hole_r, hole_r) - S.outline_offset(uh, vh, S.fourier_outline(rng, 1.0, 2, 5))
    d_edge = np.minimum(d_out, d_in)
    shape = d_edge.shape
    h = high_mm * rng.uniform(0.9, 1.1)
    # Across the ring a rounded profile: the ring's half width from the two outline distances.
    half = 0.5 * np.maximum(d_out + d_in, 1e-3)
    x = np.clip(1.0 - np.abs(d_out - d_in) / (2.0 * half), 0.0, 1.0)
    height = h * np.maximum(np.sqrt(x * (2.0 - x)), 0.3)
    height = height + 0.5 * np.clip(S.smooth_noise(rng, shape, p, 1.2) - 1.0, 0, 2)
    height = height + 0.6 * np.clip(S.smooth_noise(rng, shape, p, 20.0), -2, 2)
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 6.0, 0.7)] = Material.GLOSSY
    params = {"size_u_mm": su, "size_v_mm": sv, "hole_mm": 2 * hole_r, "thickness_mm": h, "symmetry_ideal": 0}
    return _finish("bagel", p, d_edge, height.astype(np.float32), mat, symmetry=0, artificial=False,
                   params=params)


# ---- components ---------------------------------------------------------------------------------------


def _disc(rng, kind: str, p: float, diameter_mm: float, thickness_mm: float, *, artificial: bool,
          glossy_sigma: float, dark_ring: bool, dents_mm: float = 0.0) -> Item:
    """A round slice (salami, radish, tomato): natural size, wobble, wedge-cut thickness, spots."""
    if artificial:
        r = diameter_mm / 2
        u, v = S.grid(r, r, p)
        params = {"size_u_mm": diameter_mm, "size_v_mm": diameter_mm, "symmetry_ideal": 0}
        return _artificial_slab(kind, p, r - np.sqrt(u * u + v * v), thickness_mm, symmetry=0,
                                params=params)
    su, sv = natural_size(rng, diameter_mm, diameter_mm)
    a, b = su / 2, sv / 2
    coeffs = S.fourier_outline(rng, rng.uniform(0.05, 0.3), 3, 6)
    u, v = S.grid(a + 1, b + 1, p)
    d_edge = S.outline_offset(u, v, coeffs) - S.ellipse_sdf(u, v, a, b)
    shape = d_edge.shape
    t = thickness_mm * rng.uniform(0.88, 1.12)
    tilt = rng.uniform(-0.15, 0.15) * thickness_mm
    alpha = rng.uniform(0, 2 * math.pi)
    height = t + tilt * (u * math.cos(alpha) + v * math.sin(alpha)) / a
    if dents_mm > 0:
        height = height - dents_mm * np.clip(S.smooth_noise(rng, shape, p, 4.0) - 0.8, 0, 1)
    height = height * S.edge_round(d_edge, 1.0, 0.7)
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 3.0, glossy_sigma)] = Material.GLOSSY
    if dark_ring:
        mat[(d_edge < 1.0) & (S.smooth_noise(rng, shape, p, 5.0) > 0.3)] = Material.DARK
    params = {"size_u_mm": su, "size_v_mm": sv, "thickness_mm": t, "wedge_mm": tilt, "symmetry_ideal": 0}
    return _finish(kind, p, d_edge, height.astype(np.float32), mat, symmetry=0, artificial=False,
                   params=params)


def salami_slice(rng: np.random.Generator, *, artificial: bool = False,
                 pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A salami slice, 34 mm, 3 mm, GLOSSY fat spots. Artificial: disc 34 x 3 mm."""
    return _disc(rng, "salami_slice", _check_pitch(pitch_mm), 34.0, 3.0, artificial=artificial,
                 glossy_sigma=1.2, dark_ring=False)


def radish_slice(rng: np.random.Generator, *, artificial: bool = False,
                 pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A radish slice, 24 mm, 3 mm, with a DARK red skin ring in patches. Artificial: disc 24 x 3 mm."""
    return _disc(rng, "radish_slice", _check_pitch(pitch_mm), 24.0, 3.0, artificial=artificial,
                 glossy_sigma=1.5, dark_ring=True)


def tomato_slice(rng: np.random.Generator, *, artificial: bool = False,
                 pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A tomato slice, 45 mm, 5 mm, wet (GLOSSY) with sunken seed chambers. Artificial: disc 45 x 5 mm."""
    return _disc(rng, "tomato_slice", _check_pitch(pitch_mm), 45.0, 5.0, artificial=artificial,
                 glossy_sigma=0.6, dark_ring=False, dents_mm=1.0)


def olive_half(rng: np.random.Generator, *, artificial: bool = False,
               pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """Half an olive cut lengthwise, lying cut face down: ellipse 22 x 15 mm, domed 7 mm, two-fold.
    Artificial: a flat ellipse 22 x 15 x 6 mm."""
    p = _check_pitch(pitch_mm)
    if artificial:
        a, b = 11.0, 7.5
        u, v = S.grid(a, b, p)
        params = {"size_u_mm": 2 * a, "size_v_mm": 2 * b, "symmetry_ideal": 2}
        return _artificial_slab("olive_half", p, -S.ellipse_sdf(u, v, a, b), 6.0, symmetry=2, params=params)
    su, sv = natural_size(rng, 22.0, 15.0)
    a, b = su / 2, sv / 2
    coeffs = S.fourier_outline(rng, rng.uniform(0.05, 0.2), 3, 6)
    u, v = S.grid(a + 1, b + 1, p)
    d_edge = S.outline_offset(u, v, coeffs) - S.ellipse_sdf(u, v, a, b)
    t = rng.uniform(6.3, 7.7)
    rho2 = np.clip((u / a) ** 2 + (v / b) ** 2, 0.0, 1.0)
    height = t * np.maximum(np.sqrt(1.0 - rho2), 0.35)
    mat = np.full(d_edge.shape, Material.MATTE, np.uint8)
    mat[rho2 < 0.08] = Material.GLOSSY  # the specular highlight on top of the dome
    params = {"size_u_mm": su, "size_v_mm": sv, "thickness_mm": t, "symmetry_ideal": 2}
    return _finish("olive_half", p, d_edge, height.astype(np.float32), mat, symmetry=2, artificial=False,
                   params=params)


def _polygon_part(rng, kind: str, p: float, verts_mm: np.ndarray, corner_mm: float, *, artificial: bool,
                  thick_mm: float, thin_mm: float, flat_mm: float, wobble_mm: float, glossy: bool) -> Item:
    """A convex rounded polygon part, thick at -u tapering to thin at +u: a unique orientation."""
    size_u = float(np.ptp(verts_mm[:, 0]))
    size_v = float(np.ptp(verts_mm[:, 1]))
    if artificial:
        su, sv, r = size_u, size_v, corner_mm
    else:
        su, sv = natural_size(rng, size_u, size_v)
        r = corner_mm * rng.uniform(0.8, 1.2)
    verts = verts_mm * np.array([su / size_u, sv / size_v])
    inset = S.inset_convex_polygon(verts, r)
    hu = float(np.abs(verts[:, 0]).max())
    hv = float(np.abs(verts[:, 1]).max())
    u, v = S.grid(hu + 1 + wobble_mm, hv + 1 + wobble_mm, p)
    sdf = S.convex_polygon_sdf(u, v, inset) - r
    params: dict[str, Any] = {"size_u_mm": su, "size_v_mm": sv, "corner_mm": r, "symmetry_ideal": 1}
    if artificial:
        return _artificial_slab(kind, p, -sdf, flat_mm, symmetry=1, params=params)
    d_edge = S.outline_offset(u, v, S.fourier_outline(rng, rng.uniform(0.3, 1.0) * wobble_mm, 2, 6)) - sdf
    shape = d_edge.shape
    k = rng.uniform(0.9, 1.1)
    t_field = k * (thick_mm + (thin_mm - thick_mm) * np.clip((u - verts[:, 0].min()) / su, 0, 1))
    height = t_field * S.edge_round(d_edge, 2.5, 0.4)
    height = height + 0.15 * np.clip(S.smooth_noise(rng, shape, p, 5.0), -2, 2)
    mat = np.full(shape, Material.MATTE, np.uint8)
    if glossy:
        mat[_glossy_spots(rng, shape, p, 5.0, 0.9)] = Material.GLOSSY
    params.update(thickness_max_mm=thick_mm * k, thickness_min_mm=thin_mm * k)
    return _finish(kind, p, d_edge, height.astype(np.float32), mat, symmetry=1, artificial=False,
                   params=params)


WEDGE_VERTS_MM = np.array([[-20.0, -12.0], [20.0, -5.0], [-20.0, 12.0]])  # counter-clockwise, scalene
FILLET_VERTS_MM = np.array([[-60.0, -22.0], [60.0, -9.0], [60.0, 9.0], [-60.0, 22.0]])


def potato_wedge(rng: np.random.Generator, *, artificial: bool = False,
                 pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A roast potato wedge: a scalene rounded triangle 40 x 24 mm, 10 mm thick at its broad end tapering
    to 4 mm at its tip, unique orientation. Artificial: the same outline, flat 8 mm."""
    return _polygon_part(rng, "potato_wedge", _check_pitch(pitch_mm), WEDGE_VERTS_MM, 2.5,
                         artificial=artificial, thick_mm=10.0, thin_mm=4.0, flat_mm=8.0, wobble_mm=0.4,
                         glossy=False)


def fish_fillet(rng: np.random.Generator, *, artificial: bool = False,
                pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A fish fillet: a tapered rounded trapezoid 120 x 44 mm (head end at -u), 16 mm thick at the head
    tapering to 6 mm at the tail, wet GLOSSY patches, unique orientation. Artificial: flat 12 mm."""
    return _polygon_part(rng, "fish_fillet", _check_pitch(pitch_mm), FILLET_VERTS_MM, 6.0,
                         artificial=artificial, thick_mm=16.0, thin_mm=6.0, flat_mm=12.0, wobble_mm=1.0,
                         glossy=True)


def _sheet(rng, kind: str, p: float, size_mm: tuple[float, float], corner_mm: float, thickness_mm: float, *,
           artificial: bool, wave_mm: float, symmetry_ideal: int, glossy_sigma: float) -> Item:
    """A large thin slice (cheese, ham): rounded rectangle, thin, draped with a gentle wave."""
    nu, nv = size_mm
    symmetry = 2
    if artificial:
        u, v = S.grid(nu / 2, nv / 2, p)
        params = {"size_u_mm": nu, "size_v_mm": nv, "corner_mm": corner_mm, "symmetry_ideal": symmetry_ideal}
        sdf = S.rounded_rect_sdf(u, v, nu / 2, nv / 2, corner_mm)
        return _artificial_slab(kind, p, -sdf, thickness_mm, symmetry=symmetry, params=params)
    su, sv = natural_size(rng, nu, nv)
    r = corner_mm * rng.uniform(0.8, 1.25)
    u, v = S.grid(su / 2 + 2, sv / 2 + 2, p)
    wob = rng.uniform(0.1, 0.3) * (1.0 + min(su, sv) / 60.0)
    d_edge = S.outline_offset(u, v, S.fourier_outline(rng, wob)) - S.rounded_rect_sdf(u, v, su / 2, sv / 2, r)
    shape = d_edge.shape
    t = thickness_mm * rng.uniform(0.92, 1.08)
    height = t + wave_mm * np.clip(S.smooth_noise(rng, shape, p, 15.0), -2, 2)
    height = np.maximum(height, 0.5 * t)
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 6.0, glossy_sigma)] = Material.GLOSSY
    params = {"size_u_mm": su, "size_v_mm": sv, "corner_mm": r, "thickness_mm": t,
              "symmetry_ideal": symmetry_ideal}
    return _finish(kind, p, d_edge, height.astype(np.float32), mat, symmetry=symmetry, artificial=False,
                   params=params)


def cheese_slice(rng: np.random.Generator, *, artificial: bool = False,
                 pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A 60 mm square cheese slice, 2.5 mm, sharp corners (1.5 mm), nominally four-fold (coded 2).
    Artificial: 60 x 60 x 2.5 mm."""
    return _sheet(rng, "cheese_slice", _check_pitch(pitch_mm), (60.0, 60.0), 1.5, 2.5, artificial=artificial,
                  wave_mm=0.05, symmetry_ideal=4, glossy_sigma=2.0)


def ham_slice(rng: np.random.Generator, *, artificial: bool = False,
              pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A square ham slice 82 mm (about 70 % of a 100 mm bread slice), 2 mm, draped with a 0.3 mm wave, wet
    patches, nominally four-fold (coded 2). Artificial: 82 x 82 x 2 mm, corner 10 mm."""
    return _sheet(rng, "ham_slice", _check_pitch(pitch_mm), (82.0, 82.0), 10.0, 2.0, artificial=artificial,
                  wave_mm=0.15, symmetry_ideal=4, glossy_sigma=1.0)


def basil_leaf(rng: np.random.Generator, *, artificial: bool = False,
               pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A basil leaf, 34 x 20 mm, an oval drawn out to a point at +u with the stalk's stub at -u, 1.2 mm thin
    but cupped (its middle up to 2 mm higher than its rim), a wrinkled GLOSSY surface; unique orientation.
    Artificial: the same outline, flat 3 mm."""
    p = _check_pitch(pitch_mm)
    nu, nv = 34.0, 20.0
    su, sv = (nu, nv) if artificial else natural_size(rng, nu, nv)
    a, b = su / 2, sv / 2
    u, v = S.grid(a + 5, b + 1, p)
    # Narrower towards the tip: the half width shrinks along +u.
    taper = 1.0 - 0.55 * np.clip(u / a, 0.0, 1.0) ** 1.5
    sdf = S.ellipse_sdf(u, v / taper, a, b) * np.minimum(taper, 1.0)
    stalk = S.rounded_rect_sdf(u + a + 2.0, v, 3.0, 1.0, 0.9)
    sdf = np.minimum(sdf, stalk)
    params: dict[str, Any] = {"size_u_mm": su, "size_v_mm": sv, "symmetry_ideal": 1}
    if artificial:
        return _artificial_slab("basil_leaf", p, -sdf, 3.0, symmetry=1, params=params)
    d_edge = S.outline_offset(u, v, S.fourier_outline(rng, rng.uniform(0.2, 0.6), 3, 8)) - sdf
    shape = d_edge.shape
    t = 1.2 * rng.uniform(0.85, 1.15)
    cup = rng.uniform(1.0, 2.0)
    rho2 = np.clip((u / a) ** 2 + (v / (b * taper)) ** 2, 0.0, 1.0)
    height = t + cup * (1.0 - rho2)
    height = height + 0.25 * np.clip(S.smooth_noise(rng, shape, p, 2.5), -2, 2)
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 3.0, 1.0)] = Material.GLOSSY
    params.update(thickness_mm=t, cup_mm=cup)
    return _finish("basil_leaf", p, d_edge, height.astype(np.float32), mat, symmetry=1, artificial=False,
                   params=params)


def salmon_fold(rng: np.random.Generator, *, artificial: bool = False,
                pitch_mm: float = DEFAULT_PITCH_MM) -> Item:
    """A folded piece of smoked salmon, 46 x 22 mm, torn: one end up to 30 % wider than the other, its
    outline wandering by up to 1.2 mm, with two or three folds across it (ridges up to 4 mm over a 1.5 mm
    sheet), wet GLOSSY patches; no symmetry. Artificial: a rounded 46 x 22 mm strip, flat 3 mm."""
    p = _check_pitch(pitch_mm)
    nu, nv = 46.0, 22.0
    if artificial:
        u, v = S.grid(nu / 2, nv / 2, p)
        params = {"size_u_mm": nu, "size_v_mm": nv, "symmetry_ideal": 2}
        return _artificial_slab("salmon_fold", p, -S.rounded_rect_sdf(u, v, nu / 2, nv / 2, 5.0), 3.0,
                                symmetry=2, params=params)
    su, sv = natural_size(rng, nu, nv)
    u, v = S.grid(su / 2 + 3, sv / 2 + 3, p)
    # Torn: one end wider than the other (sv across the wide end), and a wandering outline.
    w = rng.uniform(0.1, 0.3)
    widen = 1.0 + w * np.clip(u / (su / 2), -1, 1)
    sdf = S.rounded_rect_sdf(u, v / widen, su / 2, sv / (2 * (1 + w)), rng.uniform(3.0, 7.0))
    d_edge = S.outline_offset(u, v, S.fourier_outline(rng, rng.uniform(0.6, 1.2), 2, 7)) - sdf
    shape = d_edge.shape
    t = 1.5 * rng.uniform(0.85, 1.15)
    height = np.full(shape, t, np.float32)
    for _ in range(int(rng.integers(2, 4))):
        c = rng.uniform(-0.35, 0.35) * su
        w = rng.uniform(2.5, 5.0)
        tilt = rng.uniform(-0.3, 0.3)
        ridge = rng.uniform(1.5, 4.0)
        height = height + ridge * np.exp(-(((u - c - tilt * v) / w) ** 2))
    height = height + 0.2 * np.clip(S.smooth_noise(rng, shape, p, 4.0), -2, 2)
    height = height * S.edge_round(d_edge, 1.5, 0.6)
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 5.0, 0.6)] = Material.GLOSSY
    params = {"size_u_mm": su, "size_v_mm": sv, "thickness_mm": t, "symmetry_ideal": 1}
    return _finish("salmon_fold", p, d_edge, height.astype(np.float32), mat, symmetry=1, artificial=False,
                   params=params)


ZOO_GENERATORS = {
    "pizza_base": pizza_base,
    "round_cracker": round_cracker,
    "square_bread": square_bread,
    "rye_slice": rye_slice,
    "toast_slice": toast_slice,
    "flatbread": flatbread,
    "fish_tray": fish_tray,
    "lunch_box": lunch_box,
    "salami_slice": salami_slice,
    "radish_slice": radish_slice,
    "tomato_slice": tomato_slice,
    "olive_half": olive_half,
    "potato_wedge": potato_wedge,
    "fish_fillet": fish_fillet,
    "cheese_slice": cheese_slice,
    "ham_slice": ham_slice,
    "hex_cracker": hex_cracker,
    "bagel": bagel,
    "basil_leaf": basil_leaf,
    "salmon_fold": salmon_fold,
}
