# The simulated cell's physical state: items placed on the belt, composed into a belt-frame surface raster.
from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

from firmware_io.errors import DeviceError
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.items import EDGE_CLIP_PITCHES, Item, Material

__all__ = ["Material", "PlacedItem", "SurfaceRaster", "World", "WorldError"]

# A render larger than this many pixels is refused: it would be a unit mistake (e.g. pitch in m), not a need.
MAX_RENDER_PIXELS = 60_000_000
# Neighbouring item pixels whose heights differ by more than this are a step (a wall, a crust edge), not a
# slope: the render does not blend across it. Natural slopes change < 1 mm per 0.2 mm pixel.
MAX_BLEND_STEP_MM = 3.0


class WorldError(DeviceError, ValueError):
    """A world operation got an invalid argument (unknown item, bad pose, bad render window)."""


@dataclass(frozen=True)
class PlacedItem:
    """An item at a pose on the belt (simulation truth; the appliance never sees this).

    (x_b_mm, y_b_mm) is where the item's local origin, its footprint centroid, lies in the belt frame;
    theta_deg rotates the local +u axis from +x_b toward +y_b. A belt point p relates to local q by
    p = R(theta) q + (x_b, y_b).
    """

    id: int
    item: Item
    x_b_mm: float
    y_b_mm: float
    theta_deg: float
    # bbox_b_mm() once computed: the pose never changes, and the camera, the reaper and the trial ask for it
    # many times a second for every item on the belt.
    _bbox_b_mm: tuple[float, float, float, float] | None = field(default=None, init=False, repr=False,
                                                                 compare=False)

    def to_belt_mm(self, uv_mm: np.ndarray) -> np.ndarray:
        """Local (u, v) points [n, 2] to belt-frame (x_b, y_b) points [n, 2]."""
        q = np.asarray(uv_mm, dtype=np.float64).reshape(-1, 2)
        c, s = math.cos(math.radians(self.theta_deg)), math.sin(math.radians(self.theta_deg))
        return np.column_stack(
            (c * q[:, 0] - s * q[:, 1] + self.x_b_mm, s * q[:, 0] + c * q[:, 1] + self.y_b_mm)
        )

    def x_reach_b_mm(self) -> tuple[float, float]:
        """(x_min, x_max) in the belt frame that the item's raster cannot reach beyond: its bounding box's
        when known, else the circle around its origin through the raster's farthest corner (no hull computed,
        so that a caller on the event loop never pays for one)."""
        if self._bbox_b_mm is not None or self.item.height_mm is None:
            x0, x1, _, _ = self.bbox_b_mm()
            return x0, x1
        nu, nv = self.item.height_mm.shape
        pitch = self.item.pitch_mm
        u0, v0 = self.item.origin_uv_mm
        r = math.hypot(max(abs(u0 - pitch), abs(u0 + nu * pitch)), max(abs(v0 - pitch), abs(v0 + nv * pitch)))
        return self.x_b_mm - r, self.x_b_mm + r

    def footprint_centroid_b_mm(self) -> tuple[float, float]:
        """True footprint centroid in the belt frame (the pose's position up to rounding)."""
        x, y = self.to_belt_mm(np.array(self.item.centroid_uv_mm))[0]
        return float(x), float(y)

    @property
    def area_mm2(self) -> float:
        """True footprint area."""
        return self.item.area_mm2

    def outline_b_mm(self) -> np.ndarray:
        """True outline polygon [n, 2] in the belt frame (boundary pixel centres of the local raster)."""
        return self.to_belt_mm(self.item.outline_uv_mm)

    def major_axis_b_deg(self) -> float:
        """Angle of the footprint's major principal axis from +x_b toward +y_b, in (-90, 90]."""
        return _wrap_half_turn(self.theta_deg + self.item.major_axis_uv_deg)

    def orientation_b_deg(self) -> float | None:
        """The item's true orientation as matching should recover it: theta modulo 360 / symmetry.

        None for circular items (symmetry 0). In [0, 360) for a unique orientation, [0, 180) for two-fold.
        """
        if self.item.symmetry == 0:
            return None
        return self.theta_deg % (360.0 / self.item.symmetry)

    def bbox_b_mm(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the footprint in the belt frame (within one local pixel)."""
        if self._bbox_b_mm is not None:
            return self._bbox_b_mm
        pts = self.to_belt_mm(self.item.hull_uv_mm)
        c, s = abs(math.cos(math.radians(self.theta_deg))), abs(math.sin(math.radians(self.theta_deg)))
        pad = 0.5 * self.item.pitch_mm * (c + s)  # hull runs through pixel centres; pixels reach further
        box = (
            float(pts[:, 0].min() - pad),
            float(pts[:, 0].max() + pad),
            float(pts[:, 1].min() - pad),
            float(pts[:, 1].max() + pad),
        )
        object.__setattr__(self, "_bbox_b_mm", box)  # frozen: a cache, not a change of state
        return box


@dataclass
class SurfaceRaster:
    """The composed top surface over a belt-frame window. [i, j] is at x_b = x0 + i*pitch, y_b = y0 + j*pitch.

    height_mm: top of everything, transparent walls included (0 = bare belt).
    opaque_mm: top of the first opaque surface seen from above (== height_mm where the top is opaque).
    material: Material code of the top surface.
    Arrays returned by World.render are read-only (they may be shared by a cache).
    """

    height_mm: np.ndarray
    opaque_mm: np.ndarray
    material: np.ndarray
    x0_mm: float
    y0_mm: float
    pitch_mm: float

    @property
    def x_mm(self) -> np.ndarray:
        """x_b of each row."""
        return self.x0_mm + self.pitch_mm * np.arange(self.height_mm.shape[0])

    @property
    def y_mm(self) -> np.ndarray:
        """y_b of each column."""
        return self.y0_mm + self.pitch_mm * np.arange(self.height_mm.shape[1])


@numba.njit(cache=True, nogil=True)  # rendered in a worker thread beside the event loop
def _compose_kernel(
    height, opaque, material, mask, x0, y0, pitch, i_lo, i_hi, j_lo, j_hi,
    h_loc, o_loc, m_loc, e_loc, e_out, u0, v0, pitch_loc, xb, yb, cos_t, sin_t, write_surface,
):  # fmt: skip
    """Add one item onto the surface (write_surface) or only mark its footprint in mask.

    Inverse mapping: each output pixel centre is taken into the item's local raster and sampled bilinearly.
    The pixel is inside when the interpolated outline distance e_loc is >= 0 (e_out beyond the raster), which
    puts the outline where the generator drew it, to a fraction of a pixel. Material and transparency come
    from the inside neighbour with the largest weight; height and opaque height are the weight-normalised
    average of the inside neighbours like it (same transparency, height within MAX_BLEND_STEP_MM), so outer
    edges and inner steps such as a container wall stay cliffs rather than ramps.
    """
    nu, nv = h_loc.shape
    inv = 1.0 / pitch_loc
    for i in range(i_lo, i_hi):
        dx = x0 + i * pitch - xb
        for j in range(j_lo, j_hi):
            dy = y0 + j * pitch - yb
            fu = (cos_t * dx + sin_t * dy - u0) * inv
            fv = (-sin_t * dx + cos_t * dy - v0) * inv
            if fu < -1.0 or fv < -1.0 or fu > nu or fv > nv:
                continue
            a = math.floor(fu)
            b = math.floor(fv)
            wa = fu - a
            wb = fv - b
            esum = 0.0
            best_w = -1.0
            best_a = -1
            best_b = -1
            for da in range(2):
                aa = a + da
                w1 = wa if da == 1 else 1.0 - wa
                for db in range(2):
                    bb = b + db
                    w = w1 * (wb if db == 1 else 1.0 - wb)
                    if aa < 0 or aa >= nu or bb < 0 or bb >= nv:
                        esum += w * e_out
                        continue
                    esum += w * e_loc[aa, bb]
                    if h_loc[aa, bb] > 0.0 and w > best_w:
                        best_w = w
                        best_a = aa
                        best_b = bb
            if esum < 0.0 or best_a < 0:
                continue
            if not write_surface:
                mask[i, j] = True
                continue
            h_best = h_loc[best_a, best_b]
            see_through = o_loc[best_a, best_b] <= 0.0
            wsum = 0.0
            hsum = 0.0
            osum = 0.0
            for da in range(2):
                aa = a + da
                if aa < 0 or aa >= nu:
                    continue
                w1 = wa if da == 1 else 1.0 - wa
                for db in range(2):
                    bb = b + db
                    if bb < 0 or bb >= nv:
                        continue
                    hv = h_loc[aa, bb]
                    if hv <= 0.0 or abs(hv - h_best) > MAX_BLEND_STEP_MM:
                        continue
                    if (o_loc[aa, bb] <= 0.0) != see_through:
                        continue
                    w = w1 * (wb if db == 1 else 1.0 - wb)
                    wsum += w
                    hsum += w * hv
                    osum += w * o_loc[aa, bb]
            base = height[i, j]
            height[i, j] = base + hsum / wsum
            if not see_through:
                opaque[i, j] = base + osum / wsum
            material[i, j] = m_loc[best_a, best_b]


class World:
    """Items on the belt. Thread-safe: the camera and encoder simulators read while a robot places."""

    def __init__(self, belt: Belt) -> None:
        if not isinstance(belt, Belt):
            raise WorldError(f"World needs a Belt, got {type(belt).__name__}")
        self.belt = belt
        self.version = 0
        self._items: dict[int, PlacedItem] = {}
        self._next_id = 1
        self._lock = threading.Lock()
        self._cache_key: tuple | None = None
        self._cache: SurfaceRaster | None = None
        self._extent: tuple[int, tuple[float, float, float, float] | None] | None = None  # (version, extent)
        self._snapshots: weakref.WeakSet[World] = weakref.WeakSet()
        self._held_items: list[Item] = []   # a snapshot's items retired from its source meanwhile
        self._source: World | None = None
        self.kept_gone = 0  # a snapshot's items that had already left its source (snapshot(keep=...))

    # ---- changes --------------------------------------------------------------------------------------

    def place(self, item: Item, x_b_mm: float, y_b_mm: float, theta_deg: float) -> PlacedItem:
        """Put an item with its centroid at (x_b_mm, y_b_mm), turned by theta_deg, on what is beneath it."""
        if not isinstance(item, Item):
            raise WorldError(f"place: expected an Item, got {type(item).__name__}")
        if item.released:
            raise WorldError(f"place: the {item.kind} item's rasters were released (it left the cell)")
        _check_pose("place", x_b_mm, y_b_mm, theta_deg)
        with self._lock:
            placed = PlacedItem(self._next_id, item, float(x_b_mm), float(y_b_mm), float(theta_deg))
            self._next_id += 1
            self._items[placed.id] = placed
            self.version += 1
        return placed

    def move(self, item_id: int, x_b_mm: float, y_b_mm: float, theta_deg: float) -> PlacedItem:
        """Give a placed item a new pose (it keeps its id and its place in the stacking order)."""
        _check_pose("move", x_b_mm, y_b_mm, theta_deg)
        with self._lock:
            old = self._get(item_id, "move")
            new = PlacedItem(old.id, old.item, float(x_b_mm), float(y_b_mm), float(theta_deg))
            self._items[item_id] = new
            self.version += 1
        return new

    def remove(self, item_id: int) -> None:
        """Take an item off the belt; whatever rested on it now rests on what is beneath."""
        with self._lock:
            self._get(item_id, "remove")
            del self._items[item_id]
            self.version += 1

    def retire(self, item_id: int) -> int:
        """An item has left the cell: take it off the belt and release its rasters (Item.release_rasters),
        unless the same Item is still on the belt under another id. Records kept elsewhere for scoring (a
        feeder's, a robot's) keep the pose and the truth summaries. Returns the bytes released."""
        with self._lock:
            placed = self._get(item_id, "retire")
            del self._items[item_id]
            self.version += 1
            if self._holds(placed.item):
                return 0
            for snap in list(self._snapshots):  # a snapshot still reads it: released when that one closes
                if snap._holds(placed.item):
                    snap._held_items.append(placed.item)
                    return 0
        return placed.item.release_rasters()

    def clear(self) -> None:
        """Remove every item."""
        with self._lock:
            self._items.clear()
            self.version += 1

    # ---- snapshots ------------------------------------------------------------------------------------

    def snapshot(self, x_min_mm: float = -math.inf, x_max_mm: float = math.inf, *,
                 keep: Sequence[PlacedItem] = ()) -> World:
        """A world of its own holding, under the same ids and in the same stacking order, the items whose
        footprint meets belt x [x_min_mm, x_max_mm] now: the truth of one place at one moment, to read off the
        event loop while this world goes on changing (a gate diverts a product, the reaper retires it).
        Renders and footprints inside that span equal this world's at the moment of the snapshot. An item
        retired from this world meanwhile keeps its rasters until the snapshot is closed (close()).

        keep: placed items the snapshot holds even if they already left this world (taken off whole by a
        gate: as they lay before), unless their rasters were released; ``snapshot.kept_gone`` counts them."""
        span_ok = all(isinstance(v, int | float) and not math.isnan(v) for v in (x_min_mm, x_max_mm))
        if not span_ok or x_max_mm < x_min_mm:
            raise WorldError(f"snapshot: invalid span x [{x_min_mm!r}, {x_max_mm!r}] mm")
        snap = World(self.belt)
        snap._source = self
        with self._lock:
            items = list(self._items.values())
            snap._next_id = self._next_id
            self._snapshots.add(snap)
        for p in items:
            x0, x1 = p.x_reach_b_mm()  # a few items more than the span's: the same render inside it
            if x0 <= x_max_mm and x1 >= x_min_mm:
                snap._items[p.id] = p
        gone = [p for p in keep if p.id not in snap._items and not p.item.released]
        if gone:
            # ids grow with placement and a move keeps an item's place: id order is the stacking order
            merged = sorted([*snap._items.values(), *gone], key=lambda p: p.id)
            snap._items = {p.id: p for p in merged}
        snap.kept_gone = len(gone)
        return snap

    def close(self) -> int:
        """A snapshot is no longer read: release the rasters of its items that its source retired meanwhile
        (unless the source or another open snapshot still holds them). Returns the bytes released."""
        src, self._source = self._source, None
        if src is None:
            return 0
        with src._lock:
            src._snapshots.discard(self)
            held, self._held_items = self._held_items, []
            with self._lock:
                self._items.clear()
                self.version += 1
            free = []
            for it in {id(it): it for it in held}.values():
                if src._holds(it):
                    continue
                other = next((s for s in src._snapshots if s._holds(it)), None)
                if other is not None:
                    other._held_items.append(it)  # released when that one closes
                else:
                    free.append(it)
        return sum(it.release_rasters() for it in free)

    def holding(self, placed: Sequence[PlacedItem]) -> World:
        """A snapshot holding only these placed items (and those hold() adds): while it is open, the source
        retiring them keeps their rasters, so that a later snapshot(keep=...) still finds them."""
        snap = self.snapshot(math.inf, math.inf)
        snap.hold(placed)
        return snap

    def hold(self, placed: Sequence[PlacedItem]) -> None:
        """This snapshot also holds these placed items, as they lie now (see holding())."""
        src = self._source
        if src is None:
            raise WorldError("hold: only an open snapshot holds items")
        with src._lock:
            items = {**self._items, **{p.id: p for p in placed if p.id not in self._items}}
            self._items = dict(sorted(items.items()))  # id order is the stacking order

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- queries --------------------------------------------------------------------------------------

    @property
    def items(self) -> list[PlacedItem]:
        """Placed items in stacking order (later ones rest on earlier ones)."""
        with self._lock:
            return list(self._items.values())

    def get(self, item_id: int) -> PlacedItem:
        """The placed item with this id."""
        with self._lock:
            return self._get(item_id, "get")

    def render(
        self, x_min_mm: float, x_max_mm: float, y_min_mm: float, y_max_mm: float, pitch_mm: float
    ) -> SurfaceRaster:
        """Compose every item's surface over a belt-frame window.

        Pixel centres run from x_min_mm in steps of pitch_mm up to x_max_mm inclusive (likewise y). Later
        items add their thickness to the surface beneath them. The result is cached per (version, window):
        repeated calls are free, and its arrays are read-only.
        """
        x0, y0, nx, ny = _window("render", x_min_mm, x_max_mm, y_min_mm, y_max_mm, pitch_mm)
        with self._lock:
            key = (self.version, x0, y0, nx, ny, float(pitch_mm))
            if key == self._cache_key and self._cache is not None:
                return self._cache
            items = list(self._items.values())
        height = np.zeros((nx, ny), np.float32)
        opaque = np.zeros((nx, ny), np.float32)
        material = np.zeros((nx, ny), np.uint8)
        dummy = np.zeros((1, 1), np.bool_)
        for placed in items:
            self._apply(placed, height, opaque, material, dummy, x0, y0, nx, ny, pitch_mm, True)
        for arr in (height, opaque, material):
            arr.flags.writeable = False
        raster = SurfaceRaster(height, opaque, material, x0, y0, float(pitch_mm))
        with self._lock:
            self._cache_key, self._cache = key, raster
        return raster

    def footprint(
        self,
        item_id: int,
        x_min_mm: float,
        x_max_mm: float,
        y_min_mm: float,
        y_max_mm: float,
        pitch_mm: float,
    ) -> np.ndarray:
        """bool [nx, ny]: the true footprint of one item on the same grid render() would use."""
        x0, y0, nx, ny = _window("footprint", x_min_mm, x_max_mm, y_min_mm, y_max_mm, pitch_mm)
        placed = self.get(item_id)
        mask = np.zeros((nx, ny), np.bool_)
        dummy_f = np.zeros((1, 1), np.float32)
        dummy_u = np.zeros((1, 1), np.uint8)
        self._apply(placed, dummy_f, dummy_f, dummy_u, mask, x0, y0, nx, ny, pitch_mm, False)
        return mask

    def extent_mm(self) -> tuple[float, float, float, float] | None:
        """(x_min, x_max, y_min, y_max) in the belt frame enclosing every item's footprint; None if empty."""
        with self._lock:
            version, items = self.version, list(self._items.values())
            if self._extent is not None and self._extent[0] == version:
                return self._extent[1]
        extent = None
        if items:
            boxes = np.array([p.bbox_b_mm() for p in items])
            extent = (
                float(boxes[:, 0].min()),
                float(boxes[:, 1].max()),
                float(boxes[:, 2].min()),
                float(boxes[:, 3].max()),
            )
        with self._lock:
            self._extent = (version, extent)
        return extent

    # ---- internals ------------------------------------------------------------------------------------

    def _holds(self, item: Item) -> bool:
        return any(p.item is item for p in self._items.values())

    def _get(self, item_id: int, what: str) -> PlacedItem:
        try:
            return self._items[item_id]
        except (KeyError, TypeError):
            raise WorldError(f"{what}: no item with id {item_id!r} on the belt") from None

    @staticmethod
    def _apply(placed, height, opaque, material, mask, x0, y0, nx, ny, pitch_mm, write_surface) -> None:
        bx0, bx1, by0, by1 = placed.bbox_b_mm()
        i_lo = max(math.floor((bx0 - x0) / pitch_mm) - 1, 0)
        i_hi = min(math.ceil((bx1 - x0) / pitch_mm) + 2, nx)
        j_lo = max(math.floor((by0 - y0) / pitch_mm) - 1, 0)
        j_hi = min(math.ceil((by1 - y0) / pitch_mm) + 2, ny)
        if i_lo >= i_hi or j_lo >= j_hi:
            return
        it = placed.item
        th = math.radians(placed.theta_deg)
        _compose_kernel(
            height, opaque, material, mask, float(x0), float(y0), float(pitch_mm), i_lo, i_hi, j_lo, j_hi,
            it.height_mm, it.opaque, it.material, it.edge, -EDGE_CLIP_PITCHES * it.pitch_mm,
            float(it.origin_uv_mm[0]), float(it.origin_uv_mm[1]),
            float(it.pitch_mm), placed.x_b_mm, placed.y_b_mm, math.cos(th), math.sin(th), write_surface,
        )  # fmt: skip


def _check_pose(what: str, x_b_mm: float, y_b_mm: float, theta_deg: float) -> None:
    for name, val in (("x_b_mm", x_b_mm), ("y_b_mm", y_b_mm), ("theta_deg", theta_deg)):
        if not isinstance(val, int | float | np.floating | np.integer) or not math.isfinite(val):
            raise WorldError(f"{what}: {name} must be a finite number, got {val!r}")


def _window(what: str, x_min: float, x_max: float, y_min: float, y_max: float, pitch: float) -> tuple:
    vals = (x_min, x_max, y_min, y_max, pitch)
    if not all(isinstance(v, int | float | np.floating | np.integer) and math.isfinite(v) for v in vals):
        raise WorldError(f"{what}: window and pitch must be finite numbers, got {vals!r}")
    if pitch <= 0:
        raise WorldError(f"{what}: pitch_mm must be positive, got {pitch!r}")
    if x_max < x_min or y_max < y_min:
        raise WorldError(f"{what}: empty window x [{x_min}, {x_max}] y [{y_min}, {y_max}] mm")
    # The small tolerance keeps x_max itself when (x_max - x_min) / pitch is an integer up to rounding.
    nx = math.floor((x_max - x_min) / pitch + 1e-9) + 1
    ny = math.floor((y_max - y_min) / pitch + 1e-9) + 1
    if nx * ny > MAX_RENDER_PIXELS:
        raise WorldError(f"{what}: window of {nx} x {ny} pixels exceeds {MAX_RENDER_PIXELS}; check pitch_mm")
    return float(x_min), float(y_min), nx, ny


Pose = tuple[float, float, float]  # x, y (or u, v) in mm, angle in degrees


def compose_pose(base: Pose, local: Pose) -> Pose:
    """A pose given in the frame of something lying at `base` (belt frame), as a belt-frame pose."""
    x0, y0, th0 = base
    u, v, a = local
    c, s = math.cos(math.radians(th0)), math.sin(math.radians(th0))
    return x0 + c * u - s * v, y0 + s * u + c * v, th0 + a


def vector_in_frame(dx_mm: float, dy_mm: float, theta_deg: float) -> tuple[float, float]:
    """A belt-frame displacement in the frame of something turned by theta_deg (its u, v axes)."""
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    return c * dx_mm + s * dy_mm, -s * dx_mm + c * dy_mm


def _wrap_half_turn(angle_deg: float) -> float:
    a = (angle_deg + 90.0) % 180.0 - 90.0
    return 90.0 if a == -90.0 else a
