# `appliance bench imaging`: geometry, shadow repair and throughput of the imaging chain against sim truth.
"""Imaging benchmark.

(a) geometry: an artificial disc (35 mm) and an artificial ellipse (40 x 25 mm) scanned offline
    (SimRanger.profiles_between + an encoder sample stream made from the belt at the encoder's cycle,
    quantised to ticks, stamped with a CAN receive delay) through the appliance's acquisition and repair,
    while the belt speed varies +-20 % and stops once under each item. Measured on the repaired footprint
    (height > half the thickness) in the scan frame against the truth mapped by x_s = x_b - belt_x0_mm,
    y_s = y_b - y_col0_mm.
(b) shadow repair: natural bread with cucumber; RMS height error of the pixels the camera could not see
    and the repair filled, against the unoccluded truth (world.render at the system pixel centres).
(d) tall items: centroid error against thickness. Artificial boxes (40 x 30 mm) and discs (35 mm) 5, 10, 15
    and 20 mm thick, artificial and natural chicken pieces (10-15 mm, rounded edges), each alone on the bare
    belt at a few orientations, same belt and scan as (a). The error of the footprint (height > half the
    thickness) along x (the belt, where the shadows are) and y, raw (scanner frame) and repaired, against the
    true footprint centroid; "ideal" is the same threshold applied to the true surface on the system grid,
    i.e. what the threshold alone does to a tapered or domed piece.
(c) throughput: profiles per second on one core through pairing, resampling, segmentation and the full
    repair (filters + system-frame resampling) for 1536-column profiles; and the CPU share of one core
    taken by the running acquire() coroutine at a 2 kHz profile rate (real time, paced inputs).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time
from collections.abc import Iterable

import numpy as np

from appliance.imaging.acquisition import AcquisitionStats, BeltResampler, ItemSegmenter, acquire
from appliance.imaging.clocksync import CameraClockTracker
from appliance.imaging.repair import repair_scan, resample_isotropic
from appliance.scanfile import Scan
from firmware_io.camera.base import CameraGeometry, ProfileBatch
from firmware_io.encoder.base import EncoderSample
from firmware_io.runtime import clock
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.items import Item, Material, make_item
from firmware_io.sim.plant.operator import arrange_on
from firmware_io.sim.plant.ranger import SimRanger
from firmware_io.sim.plant.world import World

TICKS_PER_MM = 40.0
ENCODER_CYCLE_S = 0.002  # the rig's CiA 406 cycle (6200h)
CAN_DELAY_S = (50e-6, 400e-6)  # receive-stamp delay of an encoder frame, uniform
PITCH_MM = 0.5
T0_S = 1.765e9  # an arbitrary host epoch: the pipeline must not care
TALL_THICKNESS_MM = (5.0, 10.0, 15.0, 20.0)
TALL_SPACING_MM = 130.0  # between item centres on the belt: well apart for the segmenter
TARGETS = {
    "centroid_err_mm": 0.3,
    "diameter_err_mm": 0.5,
    "axis_ratio_err_pct": 1.0,
    "profiles_per_s": 35_000.0,
    "cpu_share_2khz_pct": 25.0,
}


# -- offline acquisition ------------------------------------------------------------------------------------

def encoder_samples(belt: Belt, t_start_s: float, t_end_s: float, *, cycle_s: float = ENCODER_CYCLE_S,
                    ticks_per_mm: float = TICKS_PER_MM, seed: int = 0) -> list[EncoderSample]:
    """What the encoder driver would hand on: the belt position at each cycle, floored to whole ticks,
    stamped when the frame was received (a little after the position was latched)."""
    rng = np.random.default_rng([seed, 0x454E43])
    t = np.arange(t_start_s, t_end_s, cycle_s)
    counts = np.floor(np.asarray(belt.position_mm(t)) * ticks_per_mm).astype(np.int64)
    stamps = t + rng.uniform(*CAN_DELAY_S, t.shape)
    return [EncoderSample(float(s), int(c)) for s, c in zip(stamps, counts, strict=True)]


def merged_events(samples: list[EncoderSample], batches: list[ProfileBatch]) -> list[tuple[float, object]]:
    """Both streams in host arrival order, as the event loop would see them."""
    ev: list[tuple[float, object]] = [(s.t_s, s) for s in samples]
    ev += [(b.t_rx_s, b) for b in batches]
    ev.sort(key=lambda e: e[0])
    return ev


def offline_acquire(events: Iterable[tuple[float, object]], geometry: CameraGeometry, *,
                    pitch_mm: float = PITCH_MM, ticks_per_mm: float = TICKS_PER_MM,
                    latency_floor_s: float = 0.0) -> tuple[list[Scan], AcquisitionStats]:
    """The appliance's synchronous acquisition core over recorded events; returns the item scans."""
    stats = AcquisitionStats()
    res = BeltResampler(geometry, ticks_per_mm=ticks_per_mm, pitch_mm=pitch_mm, stats=stats,
                        clock=CameraClockTracker(latency_floor_s=latency_floor_s))
    seg = ItemSegmenter(geometry.n_cols, pitch_mm, geometry.y_pitch_mm, stats=stats)
    items: list[Scan] = []
    for _, e in events:
        block = res.push_encoder(e.t_s, e.count) if isinstance(e, EncoderSample) else res.push_batch(e)
        if block is not None:
            items += seg.push(block)
    block = res.flush()
    if block is not None:
        items += seg.push(block)
    items += seg.flush()
    stats.items_out = len(items)
    return items, stats


def _stop_belt_under(belt: Belt, x_b_mm: float, t_from_s: float, hold_s: float, speed_mm_s: float) -> float:
    """Stop the belt when position x_b_mm reaches the laser; returns the stop time."""
    t = np.arange(t_from_s, t_from_s + 60.0, 1e-3)
    p = np.asarray(belt.position_mm(t))
    i = int(np.searchsorted(p, x_b_mm))
    t_stop = float(t[min(i, len(t) - 1)])
    belt.set_speed(t_stop, 0.0)
    belt.set_speed(t_stop + hold_s, speed_mm_s)
    return t_stop


# -- (a) geometry -------------------------------------------------------------------------------------------

def footprint_moments(mask: np.ndarray, pitch_mm: float) -> tuple[float, float, float, float, float]:
    """(area mm^2, centroid x, centroid y, major axis mm, minor axis mm) of a pixel mask (ellipse fit)."""
    i, j = np.nonzero(mask)
    x, y = i * pitch_mm, j * pitch_mm
    area = mask.sum() * pitch_mm * pitch_mm
    cx, cy = x.mean(), y.mean()
    cov = np.cov(np.stack([x - cx, y - cy]), bias=True)
    # a uniform ellipse of semi-axis a has variance a^2/4 along it; a pixel adds pitch^2/12
    lam = np.sort(np.linalg.eigvalsh(cov))[::-1] - pitch_mm**2 / 12.0
    return float(area), float(cx), float(cy), float(4.0 * math.sqrt(lam[0])), float(4.0 * math.sqrt(lam[1]))


def _acquire_each(cam: SimRanger, belt: Belt, t_end: float, seed: int, n_placed: int, what: str) -> list:
    """The items the acquisition makes of the first t_end s of camera profiles and encoder samples, one
    for each of the n_placed items on the belt (RuntimeError naming `what` otherwise)."""
    batches = cam.profiles_between(T0_S, T0_S + t_end)
    samples = encoder_samples(belt, T0_S - 0.05, T0_S + t_end + 0.1, seed=seed)
    items, stats = offline_acquire(merged_events(samples, batches), cam.geometry,
                                   latency_floor_s=cam.model.latency_min_s)
    if len(items) != n_placed:
        raise RuntimeError(f"{what}: expected {n_placed} items, the acquisition gave {len(items)} "
                           f"(stats {stats})")
    return items


def bench_geometry(seed: int = 0) -> list[dict]:
    speed = 150.0
    belt = Belt(T0_S, speed, variation=0.2, seed=seed)
    world = World(belt)
    rng = np.random.default_rng(seed)
    disc = make_item("cucumber_slice", rng, artificial=True)
    ellipse = make_item("sausage_slice", rng, artificial=True)
    placed = [world.place(disc, 120.0, -30.0, 0.0), world.place(ellipse, 260.0, 40.0, 30.0)]
    for p in placed:
        _stop_belt_under(belt, p.x_b_mm, T0_S, 0.4, speed)
    cam = SimRanger(world, seed=seed, t_ref_s=T0_S)
    t_end = float(np.searchsorted(np.asarray(belt.position_mm(T0_S + np.arange(0, 30, 1e-3))), 340.0)) * 1e-3
    items = _acquire_each(cam, belt, t_end, seed, len(placed), "geometry bench")
    out = []
    for p, raw in zip(placed, items, strict=True):
        rep = repair_scan(raw)
        thick = float(p.item.params["thickness_mm"])
        mask = np.nan_to_num(rep.range_mm, nan=0.0) > 0.5 * thick
        area, cx, cy, major, minor = footprint_moments(mask, rep.x_pitch_mm)
        tx, ty = p.footprint_centroid_b_mm()
        tx -= float(rep.meta["belt_x0_mm"])
        ty -= cam.y_col0_mm
        t_major, t_minor = float(p.item.params["major_mm"]), float(p.item.params["minor_mm"])
        d_meas = 2.0 * math.sqrt(area / math.pi)
        d_true = 2.0 * math.sqrt(p.area_mm2 / math.pi)
        out.append({
            "item": "disc" if p.item.kind == "cucumber_slice" else "ellipse",
            "centroid_err_mm": math.hypot(cx - tx, cy - ty),
            "diameter_err_mm": abs(d_meas - d_true),
            "major_err_mm": abs(major - t_major),
            "minor_err_mm": abs(minor - t_minor),
            "axis_ratio_err_pct": 100.0 * abs((major / minor) / (t_major / t_minor) - 1.0),
            "major_mm": major, "minor_mm": minor,
        })
    return out


# -- (b) shadow repair --------------------------------------------------------------------------------------

def bench_shadow(seed: int = 0) -> dict:
    speed = 150.0
    belt = Belt(T0_S, speed, variation=0.2, seed=seed)
    world = World(belt)
    rng = np.random.default_rng(seed)
    bread = world.place(make_item("bread_slice", rng), 140.0, 0.0, float(rng.uniform(-20, 20)))
    arrange_on(world, bread, [make_item("cucumber_slice", rng) for _ in range(3)], rng)
    cam = SimRanger(world, seed=seed, t_ref_s=T0_S)
    t_end = float(np.searchsorted(np.asarray(belt.position_mm(T0_S + np.arange(0, 30, 1e-3))), 260.0)) * 1e-3
    batches = cam.profiles_between(T0_S, T0_S + t_end)
    samples = encoder_samples(belt, T0_S - 0.05, T0_S + t_end + 0.1, seed=seed)
    items, _ = offline_acquire(merged_events(samples, batches), cam.geometry,
                               latency_floor_s=cam.model.latency_min_s)
    if len(items) != 1:
        raise RuntimeError(f"shadow bench: expected one item, got {len(items)}")
    raw = items[0]
    rep = repair_scan(raw)
    x0 = float(rep.meta["belt_x0_mm"])
    nx, ny = rep.shape
    truth = world.render(x0, x0 + (nx - 1) * rep.x_pitch_mm, cam.y_col0_mm,
                         cam.y_col0_mm + (ny - 1) * rep.y_pitch_mm, rep.x_pitch_mm).height_mm
    # Pixels the camera did not see: the raw NaN mask carried into the system frame.
    unseen = resample_isotropic(np.isnan(raw.range_mm).astype(np.float32), raw.x_pitch_mm, raw.y_pitch_mm,
                                rep.x_pitch_mm, min_weight=1e-6) > 0.0
    valid = np.isfinite(rep.range_mm)
    err = rep.range_mm - truth
    # Steps: within one pixel of a truth edge higher than 1 mm a half-pixel shift is a full-step error.
    gx = np.abs(np.diff(truth, axis=0, prepend=truth[:1]))
    gy = np.abs(np.diff(truth, axis=1, prepend=truth[:, :1]))
    step = (gx > 1.0) | (gy > 1.0)
    step |= np.roll(step, 1, 0) | np.roll(step, -1, 0) | np.roll(step, 1, 1) | np.roll(step, -1, 1)
    filled = unseen & valid

    def rms(m: np.ndarray) -> float:
        return float(np.sqrt(np.mean(err[m] ** 2))) if m.any() else float("nan")

    return {
        "raw_missing_pct": 100.0 * float(np.isnan(raw.range_mm).mean()),
        "repaired_missing_pct": 100.0 * float((~valid).mean()),
        "filled_px": int(filled.sum()),
        "rms_filled_mm": rms(filled),
        "rms_filled_off_steps_mm": rms(filled & ~step),
        "rms_all_valid_mm": rms(valid),
        "rms_all_valid_off_steps_mm": rms(valid & ~step),
    }


# -- (d) tall items -----------------------------------------------------------------------------------------

def box_item(length_mm: float, width_mm: float, thickness_mm: float, pitch_mm: float = 0.2) -> Item:
    """A rigid matte slab with vertical walls (its edges halfway between local pixel centres)."""
    nu, nv = round(length_mm / pitch_mm), round(width_mm / pitch_mm)
    h = np.full((nu, nv), thickness_mm, np.float32)
    return Item("box", pitch_mm, h, np.full((nu, nv), Material.MATTE, np.uint8),
                (-(nu - 1) * pitch_mm / 2, -(nv - 1) * pitch_mm / 2), 2, True,
                params={"thickness_mm": float(thickness_mm)})


def disc_item(diameter_mm: float, thickness_mm: float, pitch_mm: float = 0.2) -> Item:
    """A rigid matte cylinder with a vertical wall and a sub-pixel outline."""
    n = math.ceil(diameter_mm / pitch_mm) + 4
    a = (np.arange(n) - (n - 1) / 2) * pitch_mm
    u, v = np.meshgrid(a, a, indexing="ij")
    edge = (diameter_mm / 2 - np.hypot(u, v)).astype(np.float32)
    inside = edge >= 0
    h = np.where(inside, np.float32(thickness_mm), np.float32(0.0)).astype(np.float32)
    ia, ib = np.nonzero(inside)
    return Item("disc", pitch_mm, h, np.full(h.shape, Material.MATTE, np.uint8),
                (-float(ia.mean()) * pitch_mm, -float(ib.mean()) * pitch_mm), 0, True,
                edge_mm=np.clip(edge, -2 * pitch_mm, 2 * pitch_mm).astype(np.float32),
                params={"thickness_mm": float(thickness_mm), "diameter_mm": float(diameter_mm)})


def nominal_thickness_mm(item: Item) -> float:
    p = item.params
    if "thickness_mm" in p:
        return float(p["thickness_mm"])
    return 0.5 * (float(p["thickness_max_mm"]) + float(p["thickness_min_mm"]))


def _mask_centroid(mask: np.ndarray, x_pitch_mm: float, y_pitch_mm: float) -> tuple[float, float]:
    i, j = np.nonzero(mask)
    if i.size == 0:
        return math.nan, math.nan
    return float(i.mean() * x_pitch_mm), float(j.mean() * y_pitch_mm)


def tall_cases(seed: int = 0) -> list[tuple[str, Item, float]]:
    """(label, item, theta_deg) for the tall-items figure."""
    cases: list[tuple[str, Item, float]] = []
    # Straight edges are kept off the row and column directions: an edge along a grid line is sampled at one
    # phase everywhere, which shifts a centroid by up to a quarter pitch whatever the item's height.
    for t in TALL_THICKNESS_MM:
        for theta in (20.0, 110.0):
            cases.append((f"box {t:.0f} mm", box_item(40.0, 30.0, t), theta))
            cases.append((f"disc {t:.0f} mm", disc_item(35.0, t), theta))
    rng = np.random.default_rng([seed, 0x5441])
    for kind in ("chicken_diagonal", "chicken_strip"):
        art = make_item(kind, rng, artificial=True)
        for theta in (20.0, 110.0):
            cases.append((f"{kind} artificial", art, theta))
        for k in range(2):
            nat = make_item(kind, rng)
            for theta in (0.0, 30.0, 90.0, 200.0):
                cases.append((f"{kind} natural", nat, theta + 17.0 * k))
    return cases


def measure_tall(cases: list[tuple[str, Item, float]], seed: int = 0, *, variation: float = 0.2
                 ) -> list[dict]:
    """Scan the cases one after another, each alone on the bare belt, and measure their centroids."""
    speed = 150.0
    belt = Belt(T0_S, speed, variation=variation, seed=seed)
    world = World(belt)
    placed = [world.place(item, 120.0 + k * TALL_SPACING_MM, 0.37 * (k % 5) - 3.0, theta)
              for k, (_, item, theta) in enumerate(cases)]
    cam = SimRanger(world, seed=seed, t_ref_s=T0_S)
    x_end = placed[-1].x_b_mm + 80.0
    t = T0_S + np.arange(0.0, 4.0 * x_end / speed, 1e-3)
    t_end = float(t[min(int(np.searchsorted(np.asarray(belt.position_mm(t)), x_end)), t.size - 1)]) - T0_S
    items = _acquire_each(cam, belt, t_end, seed, len(placed), "tall-items bench")
    out = []
    for (label, item, theta), p, raw in zip(cases, placed, items, strict=True):
        thick = nominal_thickness_mm(item)
        x0 = float(raw.meta["belt_x0_mm"])
        tx, ty = p.footprint_centroid_b_mm()
        tx, ty = tx - x0, ty - cam.y_col0_mm
        rep = repair_scan(raw)
        rx, ry = _mask_centroid(np.nan_to_num(raw.range_mm, nan=0.0) > 0.5 * thick, raw.x_pitch_mm,
                                raw.y_pitch_mm)
        sx, sy = _mask_centroid(np.nan_to_num(rep.range_mm, nan=0.0) > 0.5 * thick, rep.x_pitch_mm,
                                rep.y_pitch_mm)
        nx, ny = rep.shape
        truth = world.render(x0, x0 + (nx - 1) * rep.x_pitch_mm, cam.y_col0_mm,
                             cam.y_col0_mm + (ny - 1) * rep.y_pitch_mm, rep.x_pitch_mm).height_mm
        ix, iy = _mask_centroid(truth > 0.5 * thick, rep.x_pitch_mm, rep.y_pitch_mm)
        out.append({
            "item": label, "theta_deg": theta, "thickness_mm": thick,
            "raw_dx_mm": rx - tx, "raw_dy_mm": ry - ty,
            "repaired_dx_mm": sx - tx, "repaired_dy_mm": sy - ty,
            "ideal_dx_mm": ix - tx, "ideal_dy_mm": iy - ty,
            "centroid_err_mm": math.hypot(sx - tx, sy - ty),
        })
    return out


def bench_tall(seed: int = 0) -> list[dict]:
    """Per item kind (and thickness): mean and worst centroid errors over its orientations (see (d))."""
    rows = measure_tall(tall_cases(seed), seed)
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r["item"], []).append(r)
    out = []
    for label, rs in groups.items():
        def col(key: str, rs: list[dict] = rs) -> np.ndarray:
            return np.array([r[key] for r in rs])
        out.append({
            "item": label, "n": len(rs), "thickness_mm": float(col("thickness_mm").mean()),
            "raw_dx_mean_mm": float(col("raw_dx_mm").mean()),
            "repaired_dx_mean_mm": float(col("repaired_dx_mm").mean()),
            "repaired_dy_mean_mm": float(col("repaired_dy_mm").mean()),
            "ideal_dx_mean_mm": float(col("ideal_dx_mm").mean()),
            "repaired_dx_max_mm": float(np.abs(col("repaired_dx_mm")).max()),
            "centroid_err_mm": float(col("centroid_err_mm").max()),
        })
    return out


# -- (c) throughput -----------------------------------------------------------------------------------------

def synthetic_stream(n_profiles: int, *, n_cols: int = 1536, rate_hz: float = 35_000.0,
                     mm_per_profile: float = 0.1, batch: int = 100, seed: int = 0,
                     t_host0_s: float = T0_S
                     ) -> tuple[CameraGeometry, list[EncoderSample], list[ProfileBatch]]:
    """Wide profiles of a belt carrying 12 mm slabs with shadows, noise, speckle and missing returns."""
    rng = np.random.default_rng(seed)
    geom = CameraGeometry(n_cols, 250.0 / n_cols, 0.05)
    k = np.arange(n_profiles)
    x = k * mm_per_profile
    on = ((x % 160.0) > 20.0) & ((x % 160.0) < 120.0)
    prof = np.zeros((n_profiles, n_cols), np.float32)
    cols = slice(n_cols // 5, 4 * n_cols // 5)
    prof[on, cols] = 12.0
    shadow = ((x % 160.0) >= 120.0) & ((x % 160.0) < 128.0)
    prof += rng.normal(0, 0.25, prof.shape).astype(np.float32)
    prof[shadow, cols] = np.nan
    prof[rng.random(prof.shape) < 0.01] = np.nan
    sp = rng.random(prof.shape) < 5e-4
    prof[sp] += rng.uniform(5, 30, int(sp.sum())).astype(np.float32)
    t_cam = 50.0 + k / rate_hz
    t_host = t_host0_s + k / rate_hz
    batches = [ProfileBatch(seq=k[s:s + batch].astype(np.uint32), t_cam_s=t_cam[s:s + batch],
                            range_mm=prof[s:s + batch],
                            t_rx_s=float(t_host[min(s + batch, n_profiles) - 1]) + 3e-4)
               for s in range(0, n_profiles, batch)]
    speed = mm_per_profile * rate_hz
    t_enc = np.arange(t_host0_s - 0.01, t_host[-1] + 0.01, 0.001)
    samples = [EncoderSample(float(t), math.floor((t - t_host0_s) * speed * TICKS_PER_MM))
               for t in t_enc]
    return geom, samples, batches


def bench_throughput(n_profiles: int = 60_000, mm_per_profile: float = 0.1, repeats: int = 3) -> dict:
    geom, samples, batches = synthetic_stream(n_profiles, mm_per_profile=mm_per_profile)
    events = merged_events(samples, batches)
    offline_acquire(events[:2000], geom)  # load the compiled kernels
    repair_scan(Scan(np.zeros((8, geom.n_cols), np.float32), PITCH_MM, geom.y_pitch_mm))
    best_acq, best_rep, n_rows = math.inf, math.inf, 0
    for _ in range(repeats):
        t = time.process_time()
        items, _ = offline_acquire(events, geom)
        t_acq = time.process_time() - t
        t = time.process_time()
        for item in items:
            repair_scan(item)
        t_rep = time.process_time() - t
        best_acq, best_rep = min(best_acq, t_acq), min(best_rep, t_rep)
        n_rows = sum(i.shape[0] for i in items)
    total = best_acq + best_rep
    return {
        "n_cols": geom.n_cols, "mm_per_profile": mm_per_profile, "profiles": n_profiles,
        "rows_in_items": n_rows, "items": len(items),
        "acquire_us_per_profile": 1e6 * best_acq / n_profiles,
        "repair_us_per_row": 1e6 * best_rep / max(n_rows, 1),
        "profiles_per_s": n_profiles / total,
    }


async def _paced(items: list, stamps: list[float], t_offset_s: float):
    for obj, t in zip(items, stamps, strict=True):
        delay = t + t_offset_s - clock.now_s()
        if delay > 0:
            await asyncio.sleep(delay)
        yield obj


async def _cpu_share(duration_s: float, rate_hz: float, batch: int, n_cols: int) -> dict:
    n = int(duration_s * rate_hz)
    # 150 mm/s at 2 kHz: 0.075 mm per profile
    geom, samples, batches = synthetic_stream(n, n_cols=n_cols, rate_hz=rate_hz,
                                              mm_per_profile=150.0 / rate_hz, batch=batch, t_host0_s=0.0)
    samples = [s for s in samples if s.t_s >= 0.0]
    samples = samples[::2]  # a 2 ms encoder cycle
    out: asyncio.Queue[Scan] = asyncio.Queue(maxsize=64)
    t_offset = clock.now_s() + 0.2
    cam_batches = [ProfileBatch(b.seq, b.t_cam_s, b.range_mm, b.t_rx_s + t_offset) for b in batches]
    enc_samples = [EncoderSample(s.t_s + t_offset, s.count) for s in samples]
    enc = _paced(enc_samples, [s.t_s - t_offset for s in enc_samples], t_offset)
    cam = _paced(cam_batches, [b.t_rx_s - t_offset for b in cam_batches], t_offset)
    await asyncio.sleep(max(0.0, t_offset - clock.now_s()))  # measure from the first profile on
    wall0, cpu0 = time.perf_counter(), time.thread_time()
    stats = await acquire(enc, cam, geom, out, ticks_per_mm=TICKS_PER_MM)
    cpu, wall = time.thread_time() - cpu0, time.perf_counter() - wall0
    return {"rate_hz": rate_hz, "n_cols": n_cols, "batch": batch, "wall_s": wall,
            "cpu_share_2khz_pct": 100.0 * cpu / wall, "items": stats.items_out,
            "profiles_paired": stats.profiles_paired, "profiles_in": stats.profiles_in}


def bench_cpu(duration_s: float = 4.0, rate_hz: float = 2000.0, batch: int = 20, n_cols: int = 1536) -> dict:
    # warm the kernels outside the measured loop
    geom, samples, batches = synthetic_stream(2000, n_cols=n_cols)
    offline_acquire(merged_events(samples, batches), geom)
    return asyncio.run(_cpu_share(duration_s, rate_hz, batch, n_cols))


# -- command ------------------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene, belt variation and sensor")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--only", choices=["geometry", "shadow", "tall", "throughput", "cpu"],
                        action="append", help="run only these parts (repeatable)")
    parser.add_argument("--profiles", type=int, default=60_000, help="profiles in the throughput run")
    parser.add_argument("--cpu-seconds", type=float, default=4.0, help="duration of the 2 kHz real-time run")


def _row(name: str, value: float, target: str, ok: bool | None, unit: str) -> str:
    flag = "" if ok is None else ("ok" if ok else "MISSED")
    return f"  {name:<42} {value:>10.3f} {unit:<6} {target:<10} {flag}"


def run(args: argparse.Namespace) -> int:
    parts = args.only or ["geometry", "shadow", "tall", "throughput", "cpu"]
    figures: dict[str, object] = {"seed": args.seed}
    lines: list[str] = []
    missed = 0

    def check(name: str, value: float, key: str, unit: str, higher_is_better: bool = False) -> None:
        nonlocal missed
        target = TARGETS[key]
        ok = value >= target if higher_is_better else value <= target
        missed += not ok
        lines.append(_row(name, value, (">= " if higher_is_better else "<= ") + f"{target:g}", ok, unit))

    if "geometry" in parts:
        geo = bench_geometry(args.seed)
        figures["geometry"] = geo
        lines.append("(a) geometry vs world truth (belt +-20 % speed variation, one stop under each item)")
        for g in geo:
            check(f"{g['item']} centroid error", g["centroid_err_mm"], "centroid_err_mm", "mm")
            check(f"{g['item']} equivalent-diameter error", g["diameter_err_mm"], "diameter_err_mm", "mm")
            check(f"{g['item']} major-axis error", g["major_err_mm"], "diameter_err_mm", "mm")
            check(f"{g['item']} minor-axis error", g["minor_err_mm"], "diameter_err_mm", "mm")
            check(f"{g['item']} axis-ratio error", g["axis_ratio_err_pct"], "axis_ratio_err_pct", "%")
    if "shadow" in parts:
        sh = bench_shadow(args.seed)
        figures["shadow"] = sh
        lines.append("(b) shadow repair, natural bread with 3 cucumber slices")
        lines.append(_row("raw missing", sh["raw_missing_pct"], "", None, "%"))
        lines.append(_row("repaired missing", sh["repaired_missing_pct"], "", None, "%"))
        lines.append(_row("RMS error of filled pixels", sh["rms_filled_mm"], "", None, "mm"))
        lines.append(_row("  ... away from height steps", sh["rms_filled_off_steps_mm"], "", None, "mm"))
        lines.append(_row("RMS error of all valid pixels", sh["rms_all_valid_mm"], "", None, "mm"))
        lines.append(_row("  ... away from height steps", sh["rms_all_valid_off_steps_mm"], "", None, "mm"))
    if "tall" in parts:
        tall = bench_tall(args.seed)
        figures["tall"] = tall
        lines.append("(d) tall items alone on the belt: centroid error of the footprint (height > half the")
        lines.append("    thickness), mm: mean dx raw / repaired / ideal (threshold on the true surface),")
        lines.append("    mean dy repaired, worst error repaired")
        for g in tall:
            lines.append(f"  {g['item']:<26} t {g['thickness_mm']:5.1f}  dx {g['raw_dx_mean_mm']:+.3f} / "
                         f"{g['repaired_dx_mean_mm']:+.3f} / {g['ideal_dx_mean_mm']:+.3f}  dy "
                         f"{g['repaired_dy_mean_mm']:+.3f}  (n {g['n']})")
            check(f"  worst centroid error, {g['item']}", g["centroid_err_mm"], "centroid_err_mm", "mm")
    if "throughput" in parts:
        th = bench_throughput(args.profiles)
        figures["throughput"] = th
        lines.append(f"(c) throughput, {th['n_cols']}-column profiles, {th['mm_per_profile']} mm per profile "
                     f"({PITCH_MM / th['mm_per_profile']:.0f} profiles per 0.5 mm row), one core")
        lines.append(_row("acquisition (pair, resample, segment)", th["acquire_us_per_profile"], "", None,
                          "us/pr"))
        lines.append(_row("repair (filters + system frame)", th["repair_us_per_row"], "", None, "us/row"))
        check("profiles per second, whole chain", th["profiles_per_s"], "profiles_per_s", "1/s", True)
        th1 = bench_throughput(args.profiles // 4, mm_per_profile=PITCH_MM, repeats=2)
        figures["throughput_one_row_per_profile"] = th1
        lines.append(_row("  same at 0.5 mm per profile (1 row each)", th1["profiles_per_s"], "", None,
                          "1/s"))
    if "cpu" in parts:
        cpu = bench_cpu(args.cpu_seconds)
        figures["cpu"] = cpu
        lines.append(f"(c) acquire() coroutine in real time, {cpu['rate_hz']:.0f} Hz x {cpu['n_cols']} "
                     f"columns, batches of {cpu['batch']}, encoder every 2 ms")
        check("CPU share of one core", cpu["cpu_share_2khz_pct"], "cpu_share_2khz_pct", "%")
    figures["targets_missed"] = missed
    if args.json:
        print(json.dumps(figures, indent=1))
    else:
        print("appliance bench imaging" + f" (seed {args.seed})")
        print("\n".join(lines))
        print(f"targets missed: {missed}")
    return 0 if missed == 0 else 1
