# `appliance bench plan`: time and accuracy of planning whole products (morph + match) on simulated items.
"""Planning benchmark: teach products A, B and C once per seed on simulated items, then plan several new,
naturally different substrates with one Planner (as the assembling daemon does), on one core.

Products (as firmware_io/sim/bench/teach_scenarios.py, which the accuracy figures of the teaching issue come
from):
- A: three cucumber slices on a slice of bread;
- B: two oriented sausage slices on bread that already carries three cucumber slices;
- C: two diagonal chicken pieces on lettuce in a transparent container (lettuce redrawn every time).
Scans are rendered by the simulated world at 0.5 mm with sensor noise and dropouts, unrepaired, and go
through the appliance's own repair. Between teaching scans the operator re-seats the substrate (any turn);
a new substrate arrives within LOADING_TURN_DEG of the taught one's pose (a near-square slice carrying
nothing cannot be oriented otherwise). Truth: each component's taught (u, v) on the substrate scaled by
the new item's size ratio, turned with the substrate.

Timing: the process is pinned to one CPU with Numba and OpenCV single-threaded; every timed plan counts.
Wall time (perf_counter) includes waiting while other processes hold the CPU, so on a shared machine its p99
is theirs as much as ours; the thread's CPU time (thread_time) is what planning itself costs one core.
Time covers Planner.plan(scan): repair to the system frame, segmentation, morphing and matching every
stage: what the daemon spends between an item's last profile and its first queued motion, less the
queueing itself. "plan() p50" is the one-off plan(template, scan), which also prepares the template.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from appliance.matching.api import angle_error_deg
from appliance.teaching.planner import Planner, plan, warm_up
from appliance.teaching.teach import teach
from firmware_io.sim.bench.teach_scenarios import on, scan_of, size_ratio
from firmware_io.sim.plant import items

CENTRE_MM = (120.0, 125.0)
PLACE_SPREAD_MM = 6.0
LOADING_TURN_DEG = 30.0
RESEAT_TURN_DEG = 20.0                  # artificial (exactly symmetric) substrates: re-seated near one angle
TARGETS = {"p99_plan_ms": 50.0, "natural_mean_pos_mm": 0.5, "control_mean_pos_mm": 0.1}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, default=4, help="templates taught per product")
    parser.add_argument("--items", type=int, default=4, help="new substrates planned per template")
    parser.add_argument("--repeats", type=int, default=3, help="timed plans per new substrate")
    parser.add_argument("--products", default="A,B,C", help="comma-separated subset of A, B, C")
    parser.add_argument("--control", action="store_true",
                        help="also artificial (control) items; by default natural ones only")
    parser.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the first allowed)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def _pose(rng, turn_deg: float, about_deg: float = 0.0):
    return (CENTRE_MM[0] + rng.uniform(-PLACE_SPREAD_MM, PLACE_SPREAD_MM),
            CENTRE_MM[1] + rng.uniform(-PLACE_SPREAD_MM, PLACE_SPREAD_MM),
            about_deg + rng.uniform(-turn_deg, turn_deg))


@dataclass
class Product:
    """What one product is made of, drawn from a seed."""

    new_substrate: Callable[[np.random.Generator], items.Item]
    substrate: items.Item
    base: list          # (item, (u, v, angle)) already on the substrate when teaching starts
    components: list    # items added in the taught stages
    locals_: list       # their (u, v, angle) on the substrate
    comp_item: items.Item
    scaled: bool        # components move with the substrate's size (bread) or not (container)


def _product(name: str, rng: np.random.Generator, artificial: bool, seed: int) -> Product:
    art = {"artificial": artificial}
    if name == "A":
        return Product(lambda r: items.bread_slice(r, **art), items.bread_slice(rng, **art), [],
                       [items.cucumber_slice(rng, **art) for _ in range(3)],
                       [(25.0, 22.0, 0.0), (-24.0, 20.0, 0.0), (0.0, -25.0, 0.0)],
                       items.cucumber_slice(rng, **art), True)
    if name == "B":
        base = [(items.cucumber_slice(rng, **art), loc)
                for loc in ((25.0, 22.0, 0.0), (-24.0, 20.0, 0.0), (0.0, -25.0, 0.0))]
        return Product(lambda r: items.bread_slice(r, **art), items.bread_slice(rng, **art), base,
                       [items.sausage_slice(rng, **art) for _ in range(2)],
                       [(10.0, 5.0, 40.0), (-15.0, -15.0, -60.0)], items.sausage_slice(rng, **art), True)
    if name == "C":
        def bed(r):
            return items.lettuce_container(r, container_seed=seed, flat=artificial, **art)
        return Product(bed, bed(rng), [], [items.chicken_diagonal(rng, **art) for _ in range(2)],
                       [(-40.0, 5.0, 80.0), (40.0, -5.0, -100.0)], items.chicken_diagonal(rng, **art), False)
    raise SystemExit(f"bench plan: unknown product {name!r} (A, B or C)")


def _scene(pr: Product, pose, n: int, substrate: items.Item, scale=(1.0, 1.0)):
    out = [(substrate, *pose)]
    out += [(it, *on(pose, loc, scale)) for it, loc in pr.base]
    out += [(pr.components[k], *on(pose, pr.locals_[k], scale)) for k in range(n)]
    return out


def _case(name: str, seed: int, artificial: bool, n_items: int):
    """(template, [(new scan, truth [(x, y, theta)] per stage)]) for one product and seed."""
    rng = np.random.default_rng(10_000 + seed)
    pr = _product(name, rng, artificial, seed)
    n = len(pr.components)
    turn = RESEAT_TURN_DEG if artificial else 180.0
    poses = [_pose(rng, turn) for _ in range(n + 1)]
    comp_pose = (60.0, 60.0, rng.uniform(-180, 180))
    sub = scan_of(_scene(pr, poses[0], 0, pr.substrate), 1)
    stages = [scan_of(_scene(pr, poses[k], k, pr.substrate), 10 + k) for k in range(1, n + 1)]
    template = teach(f"bench-{name}", sub, stages, scan_of([(pr.comp_item, *comp_pose)], 3))
    news = []
    for j in range(n_items):
        new_sub = pr.new_substrate(rng)
        scale = size_ratio(pr.substrate, new_sub) if pr.scaled else (1.0, 1.0)
        pose = _pose(rng, LOADING_TURN_DEG, poses[0][2])
        scan = scan_of(_scene(pr, pose, 0, new_sub, scale), 100 + j)
        truth = [on(pose, pr.locals_[k], scale) for k in range(n)]
        news.append((scan, [(x, y, th - comp_pose[2]) for x, y, th in truth]))
    return template, news


def _pin(cpu: int | None) -> int | None:
    numba.set_num_threads(1)
    cv2.setNumThreads(1)
    if not hasattr(os, "sched_setaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[0] if cpu is None else cpu
    os.sched_setaffinity(0, {cpu})
    return cpu


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else math.nan


def run(args: argparse.Namespace) -> int:
    # Pinning and thread counts are process-wide: put them back afterwards (run() may be called in-process).
    saved = (os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None, cv2.getNumThreads(),
             numba.get_num_threads())
    try:
        cpu = _pin(args.cpu)
        warm_up()
        return _run(args, cpu)
    finally:
        if saved[0] is not None:
            os.sched_setaffinity(0, saved[0])
        cv2.setNumThreads(saved[1])
        numba.set_num_threads(saved[2])


def _run(args: argparse.Namespace, cpu: int | None) -> int:
    products = [p.strip().upper() for p in args.products.split(",") if p.strip()]
    kinds = [False, True] if args.control else [False]
    rows = []
    for name in products:
        for artificial in kinds:
            times_ms, cpu_ms, one_off_ms, pos_mm, rot_deg, failures = [], [], [], [], [], []
            for seed in range(args.seeds):
                template, news = _case(name, seed, artificial, args.items)
                planner = Planner(template)
                for scan, truth in news:
                    t0 = time.perf_counter()
                    plan(template, scan)
                    one_off_ms.append((time.perf_counter() - t0) * 1e3)
                    result = None
                    for _ in range(max(1, args.repeats)):
                        t0, c0 = time.perf_counter(), time.thread_time()
                        try:
                            result = planner.plan(scan)
                        except Exception as exc:  # a refused item is a result of the benchmark, not a crash
                            failures.append(f"seed {seed}: {exc}")
                            result = None
                            break
                        times_ms.append((time.perf_counter() - t0) * 1e3)
                        cpu_ms.append((time.thread_time() - c0) * 1e3)
                    if result is None:
                        continue
                    for p, (tx, ty, tth) in zip(result.placements, truth, strict=True):
                        pos_mm.append(math.hypot(p.x_mm - tx, p.y_mm - ty))
                        if p.symmetry != 0:
                            rot_deg.append(angle_error_deg(p.theta_deg, tth, p.symmetry))
            rows.append({
                "product": name, "kind": "control" if artificial else "natural",
                "plans": len(times_ms), "placements": len(pos_mm), "refused": failures,
                "p50_ms": _pct(times_ms, 50), "p99_ms": _pct(times_ms, 99),
                "max_ms": max(times_ms) if times_ms else math.nan, "one_off_p50_ms": _pct(one_off_ms, 50),
                "cpu_p50_ms": _pct(cpu_ms, 50), "cpu_p99_ms": _pct(cpu_ms, 99),
                "pos_mean_mm": float(np.mean(pos_mm)) if pos_mm else math.nan,
                "pos_max_mm": float(np.max(pos_mm)) if pos_mm else math.nan,
                "rot_mean_deg": float(np.mean(rot_deg)) if rot_deg else math.nan,
                "rot_max_deg": float(np.max(rot_deg)) if rot_deg else math.nan,
            })
    if args.json:
        print(json.dumps({"cpu": cpu, "targets": TARGETS, "rows": rows}, indent=2))
        return 0
    print(f"planning a whole product with a Planner, one core (cpu {cpu}); "
          f"target p99 <= {TARGETS['p99_plan_ms']:.0f} ms")
    print("wall: elapsed ms (includes waiting for other processes on the CPU); cpu: this thread's CPU ms")
    print(f"{'product':8s} {'kind':8s} {'plans':>5s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} "
          f"{'cpu p50':>7s} {'cpu p99':>7s} {'plan() p50':>10s} {'n':>4s} {'pos mean':>8s} {'pos max':>8s} "
          f"{'rot mean':>8s} {'rot max':>8s}")
    for r in rows:
        print(f"{r['product']:8s} {r['kind']:8s} {r['plans']:5d} {r['p50_ms']:7.1f} {r['p99_ms']:7.1f} "
              f"{r['max_ms']:7.1f} {r['cpu_p50_ms']:7.1f} {r['cpu_p99_ms']:7.1f} {r['one_off_p50_ms']:10.1f} "
              f"{r['placements']:4d} {r['pos_mean_mm']:8.3f} {r['pos_max_mm']:8.3f} {r['rot_mean_deg']:8.2f} "
              f"{r['rot_max_deg']:8.2f}")
        for f in r["refused"]:
            print(f"  refused: {f}")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    raise SystemExit(run(ap.parse_args()))
