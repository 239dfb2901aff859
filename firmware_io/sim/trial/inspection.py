# The trial's inspection station: each product scanned again downstream and scored without the world's truth.
"""Inspection scans for ``appliance trial`` (and the noisy scan of a World window the agreement study uses).

A line would have a second range scanner downstream of the robot. Ours renders the simulated world offline
with the sensor model of the agreement study (noise, dropouts, dark skin half missing, transparent walls seen
at their top edge) over a belt-frame window around one product: the substrate's bounding box plus
WINDOW_MARGIN_MM (less than the feeder's 60 mm gap, so the next product stays out of it). The world is static
in the belt frame, so the time of the render does not matter, only what has been placed by then.

``scan_before`` is called when a bare substrate is fed, ``inspect`` when its product is complete: the product
is scanned over the same window again and appliance.inspection.inspect scores every one of the appliance's own
intended placements from the two scans. A component lost on the way to the belt is simply not in the after
scan, so it is reported missing (0), never silently scored.

Scan frame: pixel [i, j] is at belt (x0 + i * pitch, y0 + j * pitch), (x0, y0) the window's corner; targets
given in the belt frame are mapped into it. The LearnedComponent must be the one the plan's targets refer to
(targets' theta is the turn from how the component lay in its component scan).

Product B's substrate carries A's cucumbers. They are substrate to the difference, and the new components must
not overlap them: as in the agreement study, the earlier stage is inspected too (its before scan is the bare
base item, as the upstream station would have scanned it; its nominal targets are only the seeds of the fit),
and the footprints it finds are the neighbours of this stage. No true footprint is used for any score.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.inspection.inspect import (
    InspectionError,
    InspectionResult,
    InspectionTarget,
    agreement,
    footprints_of,
    inspect_assembly,
)
from appliance.scanfile import Scan
from appliance.teaching.component import learn_component
from appliance.teaching.template import LearnedComponent
from firmware_io.errors import DeviceError
from firmware_io.sim.plant import items
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.world import PlacedItem, World

# Sensor model of the inspection scanner (the agreement study's).
NOISE_MM = 0.12                 # height noise, one sigma
DROPOUT_FRAC = 0.002            # pixels with no return anywhere
DARK_DROPOUT = 0.5              # ... and on dark skin (sausage)
WALL_SEEN = 0.7                 # transparent container walls seen at their top edge this often
# Around the substrate's bounding box: a component pushed off the edge is still in the window, and the next
# product (at least FEED_GAP_MM = 60 mm of bare belt away) is not.
WINDOW_MARGIN_MM = 25.0
# Products fed but never inspected (a run stopped mid-product): past this many pending before scans the
# oldest is dropped (and counted in InspectionStation.evicted) so a long run does not grow.
MAX_PENDING = 64


class StationError(InspectionError, ValueError):
    """The inspection station was called wrongly (unknown or repeated key, bad substrate or targets)."""


def noisy_scan(world: World, window_b: tuple[float, float, float, float], pitch_mm: float,
               rng: np.random.Generator) -> Scan:
    """An unrepaired scanner-frame scan of the belt-frame window (x_min, x_max, y_min, y_max): opaque top,
    transparent walls seen at their top edge, noise, gaps. Row 0 is at belt x = x_min (meta belt_x0_mm)."""
    r = world.render(*window_b, pitch_mm)
    h = np.array(r.opaque_mm, dtype=np.float32)
    walls = r.height_mm > r.opaque_mm + 1.0
    h[walls] = np.where(rng.random(np.count_nonzero(walls)) < WALL_SEEN, r.height_mm[walls], np.nan)
    h = h + rng.normal(0.0, NOISE_MM, h.shape).astype(np.float32)
    h[rng.random(h.shape) < DROPOUT_FRAC] = np.nan
    h[(r.material == items.Material.DARK) & (rng.random(h.shape) < DARK_DROPOUT)] = np.nan
    return Scan(h, pitch_mm, pitch_mm, {"frame": "scanner", "repaired": False, "belt_x0_mm": window_b[0]})


def learn_on_bare_belt(item: items.Item, pitch_mm: float) -> LearnedComponent:
    """The component as the appliance learns it: the item alone on the bare belt at theta 0."""
    w = World(Belt(0.0))
    p = w.place(item, 0.0, 0.0, 0.0)
    x0, x1, y0, y1 = _window_around([p], pitch_mm)
    return learn_component(np.array(w.render(x0, x1, y0, y1, pitch_mm).opaque_mm), pitch_mm)


def _window_around(placed: Sequence[PlacedItem], pitch_mm: float) -> tuple[float, float, float, float]:
    """Union of the items' bounding boxes plus WINDOW_MARGIN_MM, its corners on the pitch grid."""
    b = np.array([p.bbox_b_mm() for p in placed])
    lo_x = math.floor((b[:, 0].min() - WINDOW_MARGIN_MM) / pitch_mm) * pitch_mm
    hi_x = math.ceil((b[:, 1].max() + WINDOW_MARGIN_MM) / pitch_mm) * pitch_mm
    lo_y = math.floor((b[:, 2].min() - WINDOW_MARGIN_MM) / pitch_mm) * pitch_mm
    hi_y = math.ceil((b[:, 3].max() + WINDOW_MARGIN_MM) / pitch_mm) * pitch_mm
    return float(lo_x), float(hi_x), float(lo_y), float(hi_y)


@dataclass
class _Pending:
    base: PlacedItem                       # substrate[0], only to tell "left the world" from a bad scan
    window_b: tuple[float, float, float, float]
    before: Scan
    neighbours: list[np.ndarray]           # footprints the earlier stage's inspection found (product B)
    base_expected: int                     # items already on the substrate when fed
    base_found: int                        # ... and how many of them its inspection found


class InspectionStation:
    """A second range scanner downstream of the robot (a line would have one; ours scans the simulated world
    offline, with the sensor noise/dropouts of noisy_scan, over a belt-frame window around the product).

    ``base_component``: the learned model of items already on a substrate (product B's cucumbers); by
    default each kind is learned once, from the first such item seen, alone on a bare belt.
    """

    def __init__(self, world: World, component: LearnedComponent, *, seed: int, pitch_mm: float = 0.5,
                 base_component: LearnedComponent | None = None) -> None:
        if not isinstance(world, World):
            raise StationError(f"inspection station: world must be a World, got {type(world).__name__}")
        for name, c in (("component", component), ("base_component", base_component)):
            if c is not None and not isinstance(c, LearnedComponent):
                raise StationError(f"inspection station: {name} must be a LearnedComponent, got "
                                   f"{type(c).__name__}")
        if not (isinstance(pitch_mm, int | float) and math.isfinite(pitch_mm) and 0.05 <= pitch_mm <= 5.0):
            raise StationError(f"inspection station: pitch_mm must be in [0.05, 5] mm, got {pitch_mm!r}")
        if not (isinstance(seed, int | np.integer) and seed >= 0):
            raise StationError(f"inspection station: seed must be an integer >= 0, got {seed!r}")
        self.world = world
        self.component = component
        self.pitch_mm = float(pitch_mm)
        self.seed = int(seed)
        self._base_given = base_component
        self._base_models: dict[str, LearnedComponent] = {}
        self._pending: OrderedDict[int, _Pending] = OrderedDict()
        self.evicted = 0                     # before scans dropped because MAX_PENDING were waiting
        self.last_inspect_s: float | None = None   # time of the last inspect() (scan + scoring)
        self.last_scan_before_s: float | None = None   # ... of the last scan_before (B: + earlier stage)
        self.last_base: tuple[int, int] | None = None  # (expected, found) earlier items of the last product

    @property
    def pending(self) -> int:
        return len(self._pending)

    def _rng(self, key: int, which: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, key, which])

    def _base_model(self, item: items.Item) -> LearnedComponent:
        if self._base_given is not None:
            return self._base_given
        if item.kind not in self._base_models:
            self._base_models[item.kind] = learn_on_bare_belt(item, self.component.pitch_mm)
        return self._base_models[item.kind]

    def scan_before(self, key: int, substrate: Sequence[PlacedItem]) -> None:
        """Scan a substrate as fed: substrate[0] is the base item, further entries items already on it."""
        if not (isinstance(key, int | np.integer) and not isinstance(key, bool) and key >= 0):
            raise StationError(f"inspection station: key must be an integer >= 0, got {key!r}")
        key = int(key)
        if key in self._pending:
            raise StationError(f"inspection station: product {key} already has a before scan")
        subs = list(substrate)
        if not subs or not all(isinstance(p, PlacedItem) for p in subs):
            raise StationError(f"inspection station: product {key}: substrate must be a non-empty sequence "
                               f"of PlacedItem (base item first), got {substrate!r}")
        try:
            for p in subs:
                self.world.get(p.id)
        except DeviceError as exc:
            raise StationError(f"inspection station: product {key}: substrate is not in the world: {exc}"
                               ) from exc
        t0 = time.perf_counter()
        window = _window_around(subs, self.pitch_mm)
        before = noisy_scan(self.world, window, self.pitch_mm, self._rng(key, 0))
        neighbours: list[np.ndarray] = []
        found = 0
        if len(subs) > 1:
            kinds = {p.item.kind for p in subs[1:]}
            if len(kinds) != 1:
                raise StationError(f"inspection station: product {key}: items already on the substrate must "
                                   f"be of one kind, got {sorted(kinds)}")
            base_model = self._base_model(subs[1].item)
            bare = World(self.world.belt)
            b = subs[0]
            bare.place(b.item, b.x_b_mm, b.y_b_mm, b.theta_deg)
            seeds = [InspectionTarget(p.x_b_mm - window[0], p.y_b_mm - window[2], p.theta_deg)
                     for p in subs[1:]]
            prev = inspect_assembly(before, noisy_scan(bare, window, self.pitch_mm, self._rng(key, 2)), seeds,
                                    base_model, what=f"inspection of product {key}'s earlier stage")
            seen = [f for f in prev.found if f is not None] + list(prev.unexpected)
            found = len(seen)
            neighbours = footprints_of(seen, base_model, prev.after_shape)
        if len(self._pending) >= MAX_PENDING:
            self._pending.popitem(last=False)
            self.evicted += 1
        self._pending[key] = _Pending(subs[0], window, before, neighbours, len(subs) - 1, found)
        self.last_scan_before_s = time.perf_counter() - t0

    def discard(self, key: int) -> bool:
        """Forget a product that will not be inspected (aborted); True if it was pending."""
        return self._pending.pop(key, None) is not None

    def inspect(self, key: int, targets_b: Sequence[tuple[float, float, float]], *,
                world: World | None = None) -> InspectionResult:
        """Scan the finished product and score each of the appliance's intended placements (belt frame
        x_b_mm, y_b_mm, theta_deg), one ScoreResult per target; a missing component is scored 0, missing.
        world: what is scanned (default the station's world; a World.snapshot of the product as it passed)."""
        world = self.world if world is None else world
        rec = self._pending.get(key) if isinstance(key, int | np.integer) else None
        if rec is None:
            raise StationError(f"inspection station: no before scan for product {key!r} (never fed, already "
                               f"inspected, or evicted after {MAX_PENDING} pending)")
        x0, x1, y0, y1 = rec.window_b
        targets = []
        for k, t in enumerate(targets_b):
            try:
                x, y, th = (float(v) for v in t)
            except (TypeError, ValueError) as exc:
                raise StationError(f"inspection station: product {key}: target {k} must be (x_b_mm, y_b_mm, "
                                   f"theta_deg), got {t!r}") from exc
            if not all(math.isfinite(v) for v in (x, y, th)):
                raise StationError(f"inspection station: product {key}: target {k} is not finite: {t!r}")
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                raise StationError(f"inspection station: product {key}: target {k} at ({x:.1f}, {y:.1f}) mm "
                                   f"is outside the scanned window x [{x0:.1f}, {x1:.1f}] y [{y0:.1f}, "
                                   f"{y1:.1f}]")
            targets.append(InspectionTarget(x - x0, y - y0, th))
        if not targets:
            raise StationError(f"inspection station: product {key}: no targets to inspect")
        del self._pending[key]
        try:
            world.get(rec.base.id)
        except DeviceError as exc:
            raise StationError(f"inspection station: product {key} left the world before its inspection: "
                               f"{exc}") from exc
        t0 = time.perf_counter()
        after = noisy_scan(world, rec.window_b, self.pitch_mm, self._rng(key, 1))
        res = inspect_assembly(after, rec.before, targets, self.component, neighbours=rec.neighbours,
                               what=f"inspection of product {key}")
        self.last_inspect_s = time.perf_counter() - t0
        self.last_base = (rec.base_expected, rec.base_found)
        return res


def missing_count(result: InspectionResult) -> int:
    """Targets the inspection found no component for."""
    return sum(f is None for f in result.found)


def inspection_summary(truth_scores: Sequence[int], inspection_scores: Sequence[int],
                       missing_truth: int, missing_seen: int) -> dict[str, Any]:
    """JSON-able: agreement of truth and inspection scores (same components, same order), and how many
    components the inspection reported missing against how many really were (dropped on the way)."""
    a = agreement(truth_scores, inspection_scores)
    n = a["n"]
    for name, v in (("missing_truth", missing_truth), ("missing_seen", missing_seen)):
        if not (isinstance(v, int | np.integer) and not isinstance(v, bool) and 0 <= v <= n):
            raise StationError(f"inspection summary: {name} must be an integer in [0, {n}] (the number of "
                               f"components), got {v!r}")
    return {**a, "disagreements": [list(d) for d in a["disagreements"]],
            "missing_truth": int(missing_truth), "missing_seen": int(missing_seen),
            "missing_agree": int(missing_truth) == int(missing_seen)}


# ---- figures: python -m firmware_io.sim.trial.inspection ------------------------------------------------

def _demo(product: str, n: int, seed: int) -> dict[str, Any]:
    """n products on one belt through the station, components at small random errors, one in ten lost."""
    from firmware_io.sim.trial.scoring import ComponentOutcome, TargetPose, score_assembly

    rng = np.random.default_rng(seed)
    comp_kind = "cucumber_slice" if product == "A" else "sausage_slice"
    locals_a = [(25.0, 22.0, 0.0), (-24.0, 20.0, 0.0), (0.0, -25.0, 0.0)]
    locals_ = locals_a if product == "A" else [(10.0, 5.0, 40.0), (-15.0, -15.0, -60.0)]
    world = World(Belt(0.0))
    station = InspectionStation(world, learn_on_bare_belt(items.make_item(comp_kind, rng), 0.5), seed=seed)
    truth, seen, times, before_times = [], [], [], []
    missing_truth = missing_seen = 0
    for key in range(n):
        bread = world.place(items.make_item("bread_slice", rng), 200.0 + 250.0 * key, rng.uniform(-8, 8),
                            rng.uniform(-25, 25))

        def pose(u, v, a, b=bread):
            c, s = math.cos(math.radians(b.theta_deg)), math.sin(math.radians(b.theta_deg))
            return b.x_b_mm + c * u - s * v, b.y_b_mm + s * u + c * v, b.theta_deg + a

        base = [] if product == "A" else [world.place(items.make_item("cucumber_slice", rng), *pose(*loc))
                                          for loc in locals_a]
        station.scan_before(key, [bread, *base])
        before_times.append(station.last_scan_before_s)
        outcomes, plan = [], []
        for loc in locals_:
            tx, ty, th = pose(*loc)
            lost = rng.random() < 0.1
            placed = None if lost else world.place(items.make_item(comp_kind, rng), tx + rng.normal(0, 1.0),
                                                   ty + rng.normal(0, 1.0), th + rng.normal(0, 2.0))
            outcomes.append(ComponentOutcome(placed, TargetPose(tx, ty, th)))
            plan.append((tx, ty, th))
            missing_truth += lost
        res = station.inspect(key, plan)
        times.append(station.last_inspect_s)
        missing_seen += missing_count(res)
        truth += [r.score for r in score_assembly(world, bread, outcomes, neighbours=base).results]
        seen += [r.score for r in res.results]
    return {"product": product, "products": n, **inspection_summary(truth, seen, missing_truth, missing_seen),
            "inspect_s_mean": float(np.mean(times)), "inspect_s_max": float(np.max(times)),
            "scan_before_s_mean": float(np.mean(before_times)), "pending_after": station.pending}


def main() -> int:
    parser = argparse.ArgumentParser(description="Inspection station figures: agreement with truth, time")
    parser.add_argument("--product", choices=["A", "B"], default="A")
    parser.add_argument("-n", type=int, default=10, help="products")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    out = _demo(args.product, args.n, args.seed)
    print(json.dumps({k: v for k, v in out.items() if k != "confusion"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
