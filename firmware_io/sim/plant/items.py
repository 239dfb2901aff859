# Simulated food items and containers: local thickness rasters with materials, natural variation from a seed.
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import cv2
import numpy as np

from firmware_io.errors import DeviceError
from firmware_io.sim.plant import item_shapes as S

DEFAULT_PITCH_MM = 0.2
# Inside the footprint every pixel has at least this thickness, so "height > 0" is the footprint exactly.
MIN_THICKNESS_MM = 0.05
# Finer than this and a 180 mm container raster no longer fits the < 50 ms generation budget.
MIN_PITCH_MM = 0.05
MAX_PITCH_MM = 2.0
# The outline distance field is kept to this many pixels either side: enough that bilinear interpolation
# between the four pixels around any point near the outline never meets a clipped value.
EDGE_CLIP_PITCHES = 2.0


class Material(IntEnum):
    """Surface material codes: what the camera's laser return depends on (re-exported by world.py)."""

    BELT = 0
    MATTE = 1
    GLOSSY = 2
    DARK = 3
    TRANSPARENT = 4


class ItemError(DeviceError, ValueError):
    """An item raster or generator parameter is invalid."""


@dataclass(eq=False)
class Item:
    """One physical item as a local raster.

    Pixel [a, b] is centred at local (u, v) = origin_uv_mm + (a, b) * pitch_mm. The local origin (0, 0) is the
    centroid of the footprint's pixel centres (exact for this raster). height_mm is the item's thickness
    (0 outside its footprint); opaque_mm, when given, is the thickness up to the top of the first opaque
    layer seen from above (0 where the item is transparent all the way down, e.g. container walls); None
    means the item is opaque everywhere (opaque_mm == height_mm). edge_mm, when given, is the signed distance
    to the true outline (mm, >= 0 exactly on the footprint, clipped to +-EDGE_CLIP_PITCHES pixels): rendering
    interpolates it to place the outline with sub-pixel accuracy; None derives a pixel-exact one. symmetry
    is the rotational symmetry order of the ideal shape: 0 circular, 1 unique orientation, 2 two-fold. params
    holds the drawn nominal dimensions (truth for tests). Arrays are made read-only: an item never changes
    after it is made.
    """

    kind: str
    pitch_mm: float
    height_mm: np.ndarray
    material: np.ndarray
    origin_uv_mm: tuple[float, float]
    symmetry: int
    artificial: bool
    opaque_mm: np.ndarray | None = None
    edge_mm: np.ndarray | None = None
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"item {self.kind!r}"
        if not (math.isfinite(self.pitch_mm) and MIN_PITCH_MM <= self.pitch_mm <= MAX_PITCH_MM):
            raise ItemError(
                f"{where}: pitch_mm must be in [{MIN_PITCH_MM}, {MAX_PITCH_MM}], got {self.pitch_mm!r}"
            )
        h = np.asarray(self.height_mm)
        if h.ndim != 2 or h.dtype != np.float32 or min(h.shape) < 1:
            raise ItemError(
                f"{where}: height_mm must be a non-empty 2-D float32 array, got {h.dtype} {h.shape}"
            )
        if not np.all(np.isfinite(h)) or h.min() < 0:
            raise ItemError(f"{where}: height_mm must be finite and >= 0")
        m = np.asarray(self.material)
        if m.shape != h.shape or m.dtype != np.uint8:
            raise ItemError(f"{where}: material must be uint8 of shape {h.shape}, got {m.dtype} {m.shape}")
        if self.opaque_mm is not None:
            o = np.asarray(self.opaque_mm)
            if o.shape != h.shape or o.dtype != np.float32 or np.any(o > h) or np.any(o < 0):
                raise ItemError(f"{where}: opaque_mm must be float32 {h.shape} with 0 <= opaque <= height")
        if self.symmetry not in (0, 1, 2):
            raise ItemError(f"{where}: symmetry must be 0, 1 or 2, got {self.symmetry!r}")
        if len(self.origin_uv_mm) != 2 or not all(math.isfinite(x) for x in self.origin_uv_mm):
            raise ItemError(f"{where}: origin_uv_mm must be two finite numbers, got {self.origin_uv_mm!r}")
        if self.edge_mm is not None:
            e = np.asarray(self.edge_mm)
            if e.shape != h.shape or e.dtype != np.float32 or np.any((e >= 0) != (h > 0)):
                raise ItemError(
                    f"{where}: edge_mm must be float32 {h.shape}, >= 0 exactly where height_mm > 0"
                )
        for arr in (self.height_mm, self.material, self.opaque_mm, self.edge_mm):
            if arr is not None:
                arr.flags.writeable = False

    # ---- releasing the rasters of an item that has left the cell -------------------------------------

    @property
    def released(self) -> bool:
        """True once release_rasters() dropped the rasters (only the truth summaries below remain)."""
        return self.height_mm is None

    def release_rasters(self) -> int:
        """Drop the rasters, keeping the truth summaries (area, moments, axes, outline, hull, bbox): for an
        item that has left the cell but whose record is kept for scoring, so a plant running for hours does
        not keep every item's rasters (a few MB each). Returns the bytes released. A released item can no
        longer be placed or rendered (World.place refuses it)."""
        if self.released:
            return 0
        for name in ("area_mm2", "moments_uv", "major_axis_uv_deg", "ellipse_axes_mm", "outline_uv_mm",
                     "hull_uv_mm", "bbox_uv_mm"):
            getattr(self, name)  # computed now, while the raster is still there (cached properties)
        arrays = {id(a): a for a in (self.height_mm, self.material, self.opaque_mm, self.edge_mm,
                                     self.__dict__.get("edge")) if a is not None}
        self.height_mm = self.material = None  # type: ignore[assignment]
        self.opaque_mm = self.edge_mm = None
        self.__dict__.pop("edge", None)
        return sum(a.nbytes for a in arrays.values())

    # ---- truth derived from the raster (cached: items are immutable) ---------------------------------

    @property
    def footprint(self) -> np.ndarray:
        """bool [nu, nv]: pixels that belong to the item."""
        return self.height_mm > 0

    @property
    def opaque(self) -> np.ndarray:
        """The opaque thickness field (height_mm itself for an opaque item)."""
        return self.height_mm if self.opaque_mm is None else self.opaque_mm

    @functools.cached_property
    def edge(self) -> np.ndarray:
        """Signed outline distance field (edge_mm, or +-half a pixel from the footprint when not given)."""
        if self.edge_mm is not None:
            return self.edge_mm
        e = np.where(self.footprint, 0.5 * self.pitch_mm, -0.5 * self.pitch_mm).astype(np.float32)
        e.flags.writeable = False
        return e

    @property
    def u_mm(self) -> np.ndarray:
        """Local u of each row's pixel centre."""
        return self.origin_uv_mm[0] + self.pitch_mm * np.arange(self.height_mm.shape[0])

    @property
    def v_mm(self) -> np.ndarray:
        """Local v of each column's pixel centre."""
        return self.origin_uv_mm[1] + self.pitch_mm * np.arange(self.height_mm.shape[1])

    @functools.cached_property
    def area_mm2(self) -> float:
        """Footprint area (pixel count times pixel area)."""
        return float(np.count_nonzero(self.footprint)) * self.pitch_mm**2

    @functools.cached_property
    def moments_uv(self) -> tuple[float, float, float, float, float]:
        """(cu, cv, suu, svv, suv): footprint centroid (~0 by construction), central second moments (mm^2)."""
        a, b = np.nonzero(self.footprint)
        u = self.origin_uv_mm[0] + self.pitch_mm * a
        v = self.origin_uv_mm[1] + self.pitch_mm * b
        cu, cv = float(u.mean()), float(v.mean())
        du, dv = u - cu, v - cv
        # + pitch^2/12: a pixel is a square, not a point, so the continuous shape's moments are larger.
        px = self.pitch_mm**2 / 12.0
        return cu, cv, float(du @ du) / u.size + px, float(dv @ dv) / v.size + px, float(du @ dv) / u.size

    @property
    def centroid_uv_mm(self) -> tuple[float, float]:
        """Footprint centroid in local coordinates (zero up to rounding)."""
        cu, cv, *_ = self.moments_uv
        return cu, cv

    @functools.cached_property
    def major_axis_uv_deg(self) -> float:
        """Angle of the footprint's major principal axis from +u toward +v, in (-90, 90]."""
        _, _, suu, svv, suv = self.moments_uv
        ang = 0.5 * math.degrees(math.atan2(2.0 * suv, suu - svv))
        return 90.0 if ang <= -90.0 else ang

    @functools.cached_property
    def ellipse_axes_mm(self) -> tuple[float, float]:
        """(major, minor) full axis lengths of the ellipse with the footprint's second moments.

        For an elliptical or circular footprint these are its true diameters.
        """
        _, _, suu, svv, suv = self.moments_uv
        mean = 0.5 * (suu + svv)
        rad = math.sqrt(0.25 * (suu - svv) ** 2 + suv**2)
        return 4.0 * math.sqrt(mean + rad), 4.0 * math.sqrt(max(mean - rad, 0.0))

    @property
    def equivalent_diameter_mm(self) -> float:
        """Diameter of the disc with the footprint's area."""
        return 2.0 * math.sqrt(self.area_mm2 / math.pi)

    @functools.cached_property
    def outline_uv_mm(self) -> np.ndarray:
        """float64 [n, 2] closed outline (u, v) of the largest footprint part, traced on pixel corners."""
        mask = self.footprint.astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        c = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
        # cv2 gives (col, row) = (b, a) of pixel centres on the boundary.
        return np.column_stack(
            (self.origin_uv_mm[0] + self.pitch_mm * c[:, 1], self.origin_uv_mm[1] + self.pitch_mm * c[:, 0])
        )

    @functools.cached_property
    def hull_uv_mm(self) -> np.ndarray:
        """float64 [n, 2] convex hull of the footprint's pixel centres (for extents under rotation). Only each
        row's first and last pixel can be a vertex, so the hull is taken of those (a container's footprint
        holds hundreds of thousands of pixels)."""
        fp = self.footprint
        rows = np.flatnonzero(fp.any(axis=1))
        spans = fp[rows]
        first = spans.argmax(axis=1)
        last = fp.shape[1] - 1 - spans[:, ::-1].argmax(axis=1)
        pts = np.column_stack((np.concatenate((first, last)), np.concatenate((rows, rows)))).astype(np.int32)
        hull = cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)
        return np.column_stack(
            (
                self.origin_uv_mm[0] + self.pitch_mm * hull[:, 1],
                self.origin_uv_mm[1] + self.pitch_mm * hull[:, 0],
            )
        )

    @functools.cached_property
    def bbox_uv_mm(self) -> tuple[float, float, float, float]:
        """(u_min, u_max, v_min, v_max) of the footprint, pixel edges included."""
        a, b = np.nonzero(self.footprint)
        hp = 0.5 * self.pitch_mm
        u0, v0 = self.origin_uv_mm
        return (
            u0 + self.pitch_mm * a.min() - hp,
            u0 + self.pitch_mm * a.max() + hp,
            v0 + self.pitch_mm * b.min() - hp,
            v0 + self.pitch_mm * b.max() + hp,
        )


# ---- finishing an item raster --------------------------------------------------------------------------


def _finish(
    kind: str,
    pitch_mm: float,
    edge: np.ndarray,
    height: np.ndarray,
    material: np.ndarray,
    *,
    symmetry: int,
    artificial: bool,
    params: dict[str, Any],
    opaque: np.ndarray | None = None,
) -> Item:
    """Crop to the footprint (edge >= 0), zero outside it, put the local origin on the footprint centroid."""
    inside = edge >= 0
    rows = np.count_nonzero(inside, axis=1)
    cols = np.count_nonzero(inside, axis=0)
    n_in = int(rows.sum())
    if n_in == 0:
        raise ItemError(f"item {kind!r}: empty footprint (pitch {pitch_mm} mm too coarse?)")
    ra, cb = np.nonzero(rows)[0], np.nonzero(cols)[0]
    # One pixel of margin keeps the outline distance ramp on both sides of the outline.
    a0, a1 = max(int(ra[0]) - 1, 0), min(int(ra[-1]) + 2, inside.shape[0])
    b0, b1 = max(int(cb[0]) - 1, 0), min(int(cb[-1]) + 2, inside.shape[1])
    ins = inside[a0:a1, b0:b1]
    out = ~ins
    height = np.broadcast_to(height, inside.shape)
    h = np.maximum(height[a0:a1, b0:b1], np.float32(MIN_THICKNESS_MM), dtype=np.float32)
    h[out] = 0.0
    m = np.array(material[a0:a1, b0:b1], dtype=np.uint8)
    m[out] = Material.BELT
    o = None
    if opaque is not None:
        o = np.clip(opaque[a0:a1, b0:b1], 0.0, h, dtype=np.float32)
        o[out] = 0.0
    clip = EDGE_CLIP_PITCHES * pitch_mm
    e = np.clip(edge[a0:a1, b0:b1], -clip, clip, dtype=np.float32)
    mean_a = float(rows[a0:a1] @ np.arange(a1 - a0)) / n_in
    mean_b = float(cols[b0:b1] @ np.arange(b1 - b0)) / n_in
    origin = (-pitch_mm * mean_a, -pitch_mm * mean_b)
    return Item(kind, pitch_mm, h, m, origin, symmetry, artificial, opaque_mm=o, edge_mm=e, params=params)


def _artificial_slab(kind: str, pitch_mm: float, edge: np.ndarray, thickness_mm: float, *, symmetry: int,
                     params: dict[str, Any]) -> Item:
    """A rigid control item: flat top of thickness_mm over the outline given by edge (> 0 inside), MATTE."""
    height = np.full(edge.shape, thickness_mm, np.float32)
    mat = np.full(edge.shape, Material.MATTE, np.uint8)
    params = {**params, "thickness_mm": thickness_mm}
    return _finish(kind, pitch_mm, edge, height, mat, symmetry=symmetry, artificial=True, params=params)


def _check_pitch(pitch_mm: float) -> float:
    if not (math.isfinite(pitch_mm) and MIN_PITCH_MM <= pitch_mm <= MAX_PITCH_MM):
        raise ItemError(f"item pitch_mm must be in [{MIN_PITCH_MM}, {MAX_PITCH_MM}], got {pitch_mm!r}")
    return float(pitch_mm)


def _glossy_spots(rng, shape, pitch_mm, feature_mm, fraction_sigma: float) -> np.ndarray:
    """Random wet patches: where a smooth field exceeds fraction_sigma standard deviations."""
    return S.smooth_noise(rng, shape, pitch_mm, feature_mm) > fraction_sigma


# ---- generators ---------------------------------------------------------------------------------------


def bread_slice(
    rng: np.random.Generator, *, artificial: bool = False, pitch_mm: float = DEFAULT_PITCH_MM
) -> Item:
    """A sandwich-bread slice: rounded square about 100 x 100 mm (+-8 %), 10-14 mm thick, domed, with crust.

    Natural: size scale 0.96-1.04 and aspect +-1 %, corner radius 12-20 mm, outline perturbed by low-order
    Fourier terms (<= 1.2 mm), so the bounding box stays within 92-108 mm. Crumb 10.8-12.4 mm thick plus a
    dome of 0.4-1.2 mm; a crust ring 3-5 mm wide, 0.5 mm lower to 0.2 mm higher than the crumb, DARK in
    patches. Artificial: 100 x 100 mm, corner radius 12 mm, flat 12 mm, MATTE.
    symmetry is coded 1: the codes are 0/1/2 only, and a natural slice has no exact symmetry; the artificial
    square is ideally four-fold, which params["symmetry_ideal"] = 4 records for registration code that cares.
    """
    p = _check_pitch(pitch_mm)
    if artificial:
        su = sv = 100.0
        r = 12.0
        u, v = S.grid(su / 2, sv / 2, p)
        sdf = S.rounded_rect_sdf(u, v, su / 2, sv / 2, r)
        params = {"size_u_mm": su, "size_v_mm": sv, "corner_mm": r, "symmetry_ideal": 4}
        return _artificial_slab("bread_slice", p, -sdf, 12.0, symmetry=1, params=params)
    scale = rng.uniform(0.96, 1.04)
    aspect = rng.uniform(-0.01, 0.01)
    su, sv = 100.0 * scale * (1 + aspect), 100.0 * scale * (1 - aspect)
    r = rng.uniform(12.0, 20.0)
    coeffs = S.fourier_outline(rng, rng.uniform(0.5, 1.2))
    u, v = S.grid(su / 2 + 2, sv / 2 + 2, p)
    d_edge = S.outline_offset(u, v, coeffs) - S.rounded_rect_sdf(u, v, su / 2, sv / 2, r)  # > 0 inside
    inside = d_edge >= 0
    t_base = rng.uniform(10.8, 12.4)
    dome = rng.uniform(0.4, 1.2)
    crust_w = rng.uniform(3.0, 5.0)
    crust_dh = rng.uniform(-0.5, 0.2)
    shape = inside.shape
    pores = 0.15 * np.clip(S.smooth_noise(rng, shape, p, 1.5), -1, 1)
    crust = d_edge < crust_w
    # Crust height blends into the crumb over 1 mm so the ring is a step, not a cliff.
    blend = S.smoothstep((d_edge - crust_w + 1.0) / 1.0)
    height = t_base + dome * S.smoothstep(d_edge / (0.5 * min(su, sv))) + crust_dh * (1 - blend)
    height = (height + np.where(crust, 0.0, pores)).astype(np.float32)
    mat = np.full(shape, Material.MATTE, np.uint8)
    dark = S.smooth_noise(rng, shape, p, 8.0) > 0.0
    mat[crust & dark] = Material.DARK
    params = {
        "size_u_mm": su,
        "size_v_mm": sv,
        "corner_mm": r,
        "thickness_mm": t_base,
        "dome_mm": dome,
        "crust_width_mm": crust_w,
        "crust_dh_mm": crust_dh,
    }
    return _finish("bread_slice", p, d_edge, height, mat, symmetry=1, artificial=False, params=params)


def cucumber_slice(
    rng: np.random.Generator, *, artificial: bool = False, pitch_mm: float = DEFAULT_PITCH_MM
) -> Item:
    """A cucumber slice: near-circular disc, diameter 30-40 mm, 4-6 mm thick, slightly elliptical.

    Natural: mean diameter 32-38 mm, ellipticity up to 3 % (major axis along u), outline perturbation
    <= 0.25 mm, thickness 4.4-5.6 mm with a cut wedge of up to +-0.3 mm; GLOSSY wet spots (~15 % of the
    area) and a 1 mm dark-green skin ring (DARK) in patches. Artificial: disc 35 mm x 5 mm, MATTE.
    """
    p = _check_pitch(pitch_mm)
    if artificial:
        d = 35.0
        u, v = S.grid(d / 2, d / 2, p)
        edge = d / 2 - np.sqrt(u * u + v * v)
        params = {"diameter_mm": d, "major_mm": d, "minor_mm": d}
        return _artificial_slab("cucumber_slice", p, edge, 5.0, symmetry=0, params=params)
    d = rng.uniform(32.0, 38.0)
    e = rng.uniform(0.0, 0.03)
    a, b = d / 2 * (1 + e), d / 2 * (1 - e)
    coeffs = S.fourier_outline(rng, rng.uniform(0.05, 0.25), 3, 6)
    u, v = S.grid(a + 1, b + 1, p)
    d_edge = S.outline_offset(u, v, coeffs) - S.ellipse_sdf(u, v, a, b)
    inside = d_edge >= 0
    t = rng.uniform(4.4, 5.6)
    tilt = rng.uniform(-0.3, 0.3)
    alpha = rng.uniform(0, 2 * math.pi)
    height = (t + tilt * (u * math.cos(alpha) + v * math.sin(alpha)) / (d / 2)).astype(np.float32)
    shape = inside.shape
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 4.0, 1.0)] = Material.GLOSSY
    skin = (d_edge < 1.0) & (S.smooth_noise(rng, shape, p, 6.0) > 0.5)
    mat[skin] = Material.DARK
    params = {"diameter_mm": d, "major_mm": 2 * a, "minor_mm": 2 * b, "thickness_mm": t, "wedge_mm": tilt}
    return _finish("cucumber_slice", p, d_edge, height, mat, symmetry=0, artificial=False, params=params)


def sausage_slice(
    rng: np.random.Generator, *, artificial: bool = False, pitch_mm: float = DEFAULT_PITCH_MM
) -> Item:
    """A diagonally cut sausage slice: ellipse about 40 x 25 mm (major axis along u), 4-5 mm thick, two-fold.

    Natural: axes +-6 %, outline perturbation <= 0.2 mm, thickness 4.15-4.85 mm with a wedge of +-0.1 mm,
    GLOSSY fat spots (~10 %). Artificial: ellipse 40 x 25 mm, 5 mm, MATTE.
    """
    p = _check_pitch(pitch_mm)
    if artificial:
        a, b, t = 20.0, 12.5, 5.0
        u, v = S.grid(a, b, p)
        params = {"major_mm": 2 * a, "minor_mm": 2 * b}
        return _artificial_slab("sausage_slice", p, -S.ellipse_sdf(u, v, a, b), t, symmetry=2, params=params)
    a = 20.0 * rng.uniform(0.94, 1.06)
    b = 12.5 * rng.uniform(0.94, 1.06)
    coeffs = S.fourier_outline(rng, rng.uniform(0.05, 0.2), 3, 6)
    u, v = S.grid(a + 1, b + 1, p)
    d_edge = S.outline_offset(u, v, coeffs) - S.ellipse_sdf(u, v, a, b)
    inside = d_edge >= 0
    t = rng.uniform(4.15, 4.85)
    tilt = rng.uniform(-0.1, 0.1)
    height = (t + tilt * u / a).astype(np.float32)
    shape = inside.shape
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 2.0, 1.3)] = Material.GLOSSY
    params = {"major_mm": 2 * a, "minor_mm": 2 * b, "thickness_mm": t, "wedge_mm": tilt}
    return _finish("sausage_slice", p, d_edge, height, mat, symmetry=2, artificial=False, params=params)


def _chicken_surface(rng, shape, p, d_edge, t_field) -> tuple[np.ndarray, np.ndarray]:
    """Raw chicken: rounded top edges, slight lumps, wet GLOSSY patches."""
    height = t_field * S.edge_round(d_edge, 3.0, 0.35)
    height = height + 0.3 * np.clip(S.smooth_noise(rng, shape, p, 6.0), -1, 1)
    mat = np.full(shape, Material.MATTE, np.uint8)
    mat[_glossy_spots(rng, shape, p, 5.0, 0.8)] = Material.GLOSSY
    return height.astype(np.float32), mat


def chicken_diagonal(
    rng: np.random.Generator, *, artificial: bool = False, pitch_mm: float = DEFAULT_PITCH_MM
) -> Item:
    """A chicken-breast piece cut diagonally: a wedge with one square and one slanted end, unique orientation.

    Outline: a quadrilateral (-L/2, -W/2), (L/2, -W/2), (L/2 - s, W/2), (-L/2, W/2) with rounded corners,
    so local +u runs from the square end to the slanted end and the long straight side is at -v. The true
    orientation of a placed piece is its pose theta (not the principal axis, which a trapezoid tilts).
    Natural: L 64-76 mm, W 27-33 mm, slant s 0.55-0.8 W, corner radius 3-5 mm, outline perturbation
    <= 0.8 mm; thickness 13-14.5 mm at the square end tapering to 10.5-12 mm, rounded edges, GLOSSY wet
    patches. Artificial: L 70, W 30, s 20, corner 3 mm, flat 12 mm, MATTE.
    """
    p = _check_pitch(pitch_mm)
    if artificial:
        length, width, slant, r = 70.0, 30.0, 20.0, 3.0
    else:
        length = rng.uniform(64.0, 76.0)
        width = rng.uniform(27.0, 33.0)
        slant = width * rng.uniform(0.55, 0.8)
        r = rng.uniform(3.0, 5.0)
    hl, hw = length / 2, width / 2
    # Inset the polygon by r and grow it back by r: exact rounded corners of radius r.
    outline = np.array([[-hl, -hw], [hl, -hw], [hl - slant, hw], [-hl, hw]])
    verts = S.inset_convex_polygon(outline, r)
    u, v = S.grid(hl + 1, hw + 1, p)
    sdf = S.convex_polygon_sdf(u, v, verts) - r
    params: dict[str, Any] = {"length_mm": length, "width_mm": width, "slant_mm": slant, "corner_mm": r}
    if artificial:
        return _artificial_slab("chicken_diagonal", p, -sdf, 12.0, symmetry=1, params=params)
    coeffs = S.fourier_outline(rng, rng.uniform(0.3, 0.8), 2, 6)
    d_edge = S.outline_offset(u, v, coeffs) - sdf
    inside = d_edge >= 0
    t_thick, t_thin = rng.uniform(13.0, 14.5), rng.uniform(10.5, 12.0)
    t_field = t_thick + (t_thin - t_thick) * np.clip((u + hl) / length, 0, 1)
    height, mat = _chicken_surface(rng, inside.shape, p, d_edge, t_field)
    params.update(thickness_max_mm=t_thick, thickness_min_mm=t_thin)
    return _finish("chicken_diagonal", p, d_edge, height, mat, symmetry=1, artificial=False, params=params)


def chicken_strip(
    rng: np.random.Generator, *, artificial: bool = False, pitch_mm: float = DEFAULT_PITCH_MM
) -> Item:
    """A chicken-breast strip cut along the breast: elongated rounded rectangle ~80 x 25 mm, two-fold.

    Long axis along u. Natural: length 74-86 mm, width 22-28 mm, end radius 6-10 mm, outline perturbation
    <= 0.8 mm, thickness 10.5-14.5 mm domed across (edges ~20 % lower) with rounded edges, GLOSSY patches.
    Artificial: 80 x 25 mm, corner radius 8 mm, flat 12 mm, MATTE.
    """
    p = _check_pitch(pitch_mm)
    if artificial:
        length, width, r = 80.0, 25.0, 8.0
    else:
        length, width, r = rng.uniform(74.0, 86.0), rng.uniform(22.0, 28.0), rng.uniform(6.0, 10.0)
    hl, hw = length / 2, width / 2
    u, v = S.grid(hl + 1, hw + 1, p)
    sdf = S.rounded_rect_sdf(u, v, hl, hw, r)
    params: dict[str, Any] = {"length_mm": length, "width_mm": width, "corner_mm": r}
    if artificial:
        return _artificial_slab("chicken_strip", p, -sdf, 12.0, symmetry=2, params=params)
    coeffs = S.fourier_outline(rng, rng.uniform(0.3, 0.8), 2, 6)
    d_edge = S.outline_offset(u, v, coeffs) - sdf
    inside = d_edge >= 0
    t = rng.uniform(10.5, 14.5)
    t_field = t * (0.8 + 0.2 * (1 - np.clip((v / hw) ** 2, 0, 1)))
    height, mat = _chicken_surface(rng, inside.shape, p, d_edge, t_field)
    params["thickness_mm"] = t
    return _finish("chicken_strip", p, d_edge, height, mat, symmetry=2, artificial=False, params=params)


def container_geometry(container_seed: int) -> dict[str, float]:
    """The fixed geometry of salad container number container_seed (mm): same seed, same container."""
    crng = np.random.default_rng(np.random.SeedSequence([0xC047A1, int(container_seed)]))
    return {
        "size_u_mm": 180.0 + crng.uniform(-2.0, 2.0),
        "size_v_mm": 130.0 + crng.uniform(-2.0, 2.0),
        "corner_mm": crng.uniform(12.0, 18.0),
        "wall_height_mm": 40.0 + crng.uniform(-1.0, 1.0),
        "wall_mm": 1.5,
        "floor_mm": 1.0,
    }


NOMINAL_CONTAINER = {
    "size_u_mm": 180.0,
    "size_v_mm": 130.0,
    "corner_mm": 15.0,
    "wall_height_mm": 40.0,
    "wall_mm": 1.5,
    "floor_mm": 1.0,
}
FLAT_BED_MM = 15.0
LETTUCE_COARSE = 3


def lettuce_container(
    rng: np.random.Generator,
    *,
    container_seed: int = 0,
    flat: bool = False,
    artificial: bool = False,
    pitch_mm: float = DEFAULT_PITCH_MM,
) -> Item:
    """A transparent salad container of lettuce: ~180 x 130 mm, walls ~40 mm high, 1.5 mm thick, 1 mm floor.

    The container (TRANSPARENT: height_mm includes the walls, opaque_mm is 0 there) comes from container_seed
    alone (see container_geometry); the lettuce inside is redrawn from rng: a bumpy surface 10-30 mm above
    the belt (MATTE, GLOSSY wet leaves), leaving a 0-3 mm gap of bare floor along the walls. flat=True puts a
    flat opaque MATTE plane 15 mm high across the whole floor instead (the control test), and uses no rng.
    artificial=True is the rigid control version: the nominal container (180 x 130, corner 15 mm, 40 mm walls)
    with the flat plane, independent of container_seed and rng. Long side along u; symmetry 2.
    """
    p = _check_pitch(pitch_mm)
    geo = dict(NOMINAL_CONTAINER) if artificial else container_geometry(container_seed)
    flat = flat or artificial
    hu, hv = geo["size_u_mm"] / 2, geo["size_v_mm"] / 2
    u, v = S.grid(hu, hv, p)
    sdf = S.rounded_rect_sdf(u, v, hu, hv, geo["corner_mm"])
    inside = sdf <= 0
    interior = sdf <= -geo["wall_mm"]
    shape = inside.shape
    height = np.full(shape, geo["wall_height_mm"], np.float32)
    height[interior] = geo["floor_mm"]
    opaque = np.zeros(shape, np.float32)
    mat = np.full(shape, Material.TRANSPARENT, np.uint8)
    params: dict[str, Any] = dict(geo, container_seed=int(container_seed), flat=flat)
    if flat:
        bed = interior
        top = np.full(shape, FLAT_BED_MM, np.float32)
        mat[bed] = Material.MATTE
    else:
        # The lettuce fields are drawn on a 3x coarser grid and upsampled together in one pass: their
        # features are >= 3 mm, and full-resolution noise would blow the generation time budget.
        cp = LETTUCE_COARSE * p
        cshape = (-(-shape[0] // LETTUCE_COARSE), -(-shape[1] // LETTUCE_COARSE))
        n = 0.75 * S.smooth_noise(rng, cshape, cp, 30.0) + 0.5 * S.smooth_noise(rng, cshape, cp, 9.0)
        n += 0.25 * S.smooth_noise(rng, cshape, cp, 3.0)
        # tanh keeps every leaf within 10.5-29.5 mm while most of the bed sits near the middle.
        top_c = 20.0 + 9.5 * np.tanh(n * (7.0 / 9.5))
        gap_c = 1.5 + 1.5 * np.clip(S.smooth_noise(rng, cshape, cp, 20.0), -1, 1)
        wet_c = S.smooth_noise(rng, cshape, cp, 6.0)
        fields = cv2.resize(
            np.dstack((top_c, gap_c, wet_c)), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR
        )
        top, gap, wet = fields[..., 0], fields[..., 1], fields[..., 2]
        bed = sdf <= -(geo["wall_mm"] + gap)
        mat[bed] = Material.MATTE
        mat[bed & (wet > 1.1)] = Material.GLOSSY
    np.copyto(height, top, where=bed)
    np.copyto(opaque, top, where=bed)
    np.negative(sdf, out=sdf)  # the outline distance, > 0 inside
    return _finish(
        "lettuce_container",
        p,
        sdf,
        height,
        mat,
        symmetry=2,
        artificial=artificial,
        params=params,
        opaque=opaque,
    )


GENERATORS = {
    "bread_slice": bread_slice,
    "cucumber_slice": cucumber_slice,
    "sausage_slice": sausage_slice,
    "chicken_diagonal": chicken_diagonal,
    "chicken_strip": chicken_strip,
    "lettuce_container": lettuce_container,
}


def make_item(kind: str, rng: np.random.Generator, **kw: Any) -> Item:
    """Generate an item by kind name (for CLIs and benchmarks)."""
    try:
        gen = GENERATORS[kind]
    except KeyError:
        raise ItemError(f"unknown item kind {kind!r}; known: {', '.join(GENERATORS)}") from None
    return gen(rng, **kw)
