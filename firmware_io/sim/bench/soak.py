# `appliance bench soak`: hours of simulated assembly; memory, queues, handles and the counters sampled.
"""The daemon (Service) and the simulated plant (SimCell) in one process assembling product A, a substrate
every --interval s, for --hours simulated hours at --time-scale k (firmware_io.runtime.clock.run). Every
--sample-min simulated minutes it samples:

- resident memory (VmRSS and its anonymous part, /proc/self/status) of the process;
- open file descriptors (/proc/self/fd), asyncio tasks, threads (Python's and the kernel's, /proc/self/task);
- the daemon's counters: items scanned by the acquisition, products taken in and planned, placements
  planned, refused, queued, placed, skipped late, dropped, failed and cancelled, supervised task failures,
  encoder driver faults, acquisition gaps and drops; and checks that they add up (below).

Queue lengths are looked at every QUEUE_LOOK_S simulated seconds and their maximum kept: the motion queue
(jobs not yet submitted, and the time ahead of the arm it bounds), the robot link's backlog and commands in
flight, the scan queue between acquisition and planning, the acquisition's items waiting for it and
profiles waiting for an encoder sample, the encoder driver's sample stream, the camera's batch queue, the
panel's events, and the bounded histories (belt tracker, product records, latencies).

Figures: RSS growth per simulated hour after --warmup-hours (least-squares slope; target <= 1 MB per
simulated hour), the maximum of every queue, fd / task / thread counts at the first and the last sample
(and after the daemon stopped and the plant closed, against before they started), the counters' checks,
the event loop's lag (p50 / p99 / max in wall ms and in cell ms, lag times the scale) and the share of jobs
skipped late, the two figures that say whether the time scale was honest (compare a run at --time-scale 1).
--tracemalloc adds the largest growth of Python allocations between the end of the warm-up and the end.

Counter checks. At every sample, with the jobs still in the motion queue or on the arm as "in flight":
placed + skipped late + dropped + failed + cancelled + in flight + refused + not queued = planned (every
placement of every plan, from the product records; "not queued": placements of an item whose jobs could
not be made), with 0 <= in flight <= the queue's bound plus what the arm holds; products taken in = items
scanned (less the scan queue and the one being planned). At the end, after the feeder stopped and the last
products were finished, the same with nothing in flight, and against the plant's truth: the components the
arm really put on the belt = placed, parts it lost in transit = dropped, substrates fed = items scanned +
items the acquisition dropped or discarded as too small.

The plant keeps truth records (every substrate fed, every part placed, every command executed) for
scoring; the soak reads them at each sample and keeps only the last PLANT_RECORDS_KEPT, so that the
process's memory is the daemon's and the plant's working set, not a growing score sheet
(--keep-plant-records keeps them all). The trial's sampling is used (the encoder every 20 ms, the camera at
500 profiles/s in batches of 25, firmware_io.sim.trial.run.trial_cell): the algorithms do not notice it and
it costs the host a tenth of the CPU per cell second; --profile-sampling runs cell_sim.toml's own.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import json
import math
import os
import sys
import tempfile
import threading
import time
import tracemalloc
import types
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from appliance import logs
from appliance.config.profiles import CellProfile, load_cell_profile, load_product_profile
from appliance.daemon.device_tasks import TRACKER_KEEP
from appliance.daemon.pipeline import LATENCIES_KEPT, RECORDS_KEPT, ProductRecord
from appliance.daemon.service import Service, ServiceOptions
from firmware_io.runtime import clock
from firmware_io.sim.bench.common import add_state_dir_argument, ensure_taught_state
from firmware_io.sim.bench.plant import (
    add_arena_argument,
    arena_note,
    memory_mb,
    process_cpu_s,
    rss_mb,
    run_as_the_unit,
)
from firmware_io.sim.plant.cell import CLEAR_DOWNSTREAM_MM, SimCell
from firmware_io.sim.trial import demo_run
from firmware_io.sim.trial import run as trial_run

DEFAULT_HOURS = 8.0
# The fastest scale at which a 2-core machine kept the loop lag and the jobs skipped late as at scale 1 in
# short runs (6 and 8 skipped 1-3 % of the jobs, 12 fell behind); a host busy with other work holds less:
# compare a short run at --time-scale 1.
DEFAULT_TIME_SCALE = 4.0
DEFAULT_INTERVAL_S = demo_run.FEED_INTERVAL_S
DEFAULT_SAMPLE_MIN = 10.0  # simulated minutes between samples
DEFAULT_WARMUP_H = 1.0  # simulated hours before the RSS growth is measured
TARGET_RSS_GROWTH_MB_PER_H = 1.0
# The daemon's histories that fill to a fixed bound and then only turn over (queue_lengths names, bounds).
BOUNDED_HISTORIES = {"product_records": RECORDS_KEPT, "belt_tracker_samples": TRACKER_KEEP}
QUEUE_LOOK_S = 0.5  # simulated seconds between looks at the queue lengths
POLL_S = 5.0  # simulated seconds between looks at the daemon's state while waiting for a sample
ASSEMBLING_TIMEOUT_S = 180.0
DRAIN_TIMEOUT_S = 180.0  # simulated s for the last substrates to be scanned and their jobs finished
PLANT_RECORDS_KEPT = 50  # the plant's truth records kept after each sample (the older ones are counted)
LAG_BIN_MS = 0.25  # loop-lag histogram resolution (a bounded record of a run of any length)
LAG_BINS = 40_000  # ... up to 10 s
TRACEMALLOC_FRAMES = 8
SETTLE_S = 120.0  # simulated s after feeding by which a substrate must have been scanned (or counted)
FED_BEFORE_S = 5.0  # an unscanned substrate's context starts this long before it was fed
SCANS_KEPT = 4_096  # scanned items' belt spans kept for matching (minutes of production)
UNSCANNED_KEPT = 50  # substrates that no scan covers, listed in full (the rest only counted)
LOOKS_KEPT = int(2 * SETTLE_S / QUEUE_LOOK_S) + 8  # recent looks at lag and acquisition counters
LOOK_COUNTERS = ("profiles_in", "profiles_unpaired", "profiles_dropped", "gaps", "rows_out", "rows_missing",
                 "items_out", "items_dropped", "items_discarded", "items_truncated", "clock_resets",
                 "encoder_rejected", "encoder_samples")
TRACEMALLOC_TOP = 15
OUR_PACKAGES = (f"{os.sep}appliance{os.sep}", f"{os.sep}firmware_io{os.sep}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_state_dir_argument(p)
    p.add_argument("--hours", type=float, default=DEFAULT_HOURS,
                   help=f"simulated hours of assembly (default {DEFAULT_HOURS:g})")
    p.add_argument("--time-scale", type=float, default=DEFAULT_TIME_SCALE,
                   help=f"simulated seconds per wall second (default {DEFAULT_TIME_SCALE:g})")
    p.add_argument("--interval", type=float, default=DEFAULT_INTERVAL_S,
                   help=f"simulated seconds between substrates (default {DEFAULT_INTERVAL_S:g})")
    p.add_argument("--sample-min", type=float, default=DEFAULT_SAMPLE_MIN,
                   help=f"simulated minutes between samples (default {DEFAULT_SAMPLE_MIN:g})")
    p.add_argument("--warmup-hours", type=float, default=DEFAULT_WARMUP_H,
                   help=f"simulated hours before the RSS growth is measured (default {DEFAULT_WARMUP_H:g})")
    p.add_argument("--seed", type=int, default=1, help="seed of the simulated plant")
    p.add_argument("--tracemalloc", action="store_true",
                   help="trace Python allocations: the largest growth from the warm-up's end to the end "
                        "(slow)")
    p.add_argument("--census", action="store_true",
                   help="count the live objects by type at the warm-up's end and at the end (the gc's view, "
                        "numpy arrays found through their holders) and report the largest growth")
    p.add_argument("--keep-plant-records", action="store_true",
                   help="keep every truth record of the plant (they grow with the run)")
    p.add_argument("--profile-sampling", action="store_true",
                   help="the cell profile's encoder cycle and camera rate instead of the trial's")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    add_arena_argument(p)


def soak_cell(args: argparse.Namespace) -> CellProfile:
    cell = load_cell_profile(demo_run.PROFILES_DIR / demo_run.CELL_PROFILE)
    cell = dataclasses.replace(cell, sim=dataclasses.replace(cell.sim, seed=args.seed))
    if args.profile_sampling:
        return cell
    enc = dataclasses.replace(cell.encoder, cycle_ms=trial_run.TRIAL_ENCODER_CYCLE_MS,
                              stale_periods=max(1, cell.encoder.stale_periods * cell.encoder.cycle_ms
                                                // trial_run.TRIAL_ENCODER_CYCLE_MS))
    cam = dataclasses.replace(cell.camera, rate_hz=trial_run.TRIAL_CAMERA_RATE_HZ,
                              batch_size=trial_run.TRIAL_CAMERA_BATCH)
    return dataclasses.replace(cell, encoder=enc, camera=cam)


# ---- what is sampled -------------------------------------------------------------------------------------


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd")) - 1  # less the listing's own


def native_threads() -> int:
    return len(os.listdir("/proc/self/task"))


def handles() -> dict[str, int]:
    try:
        tasks = len(asyncio.all_tasks())
    except RuntimeError:  # no running loop
        tasks = 0
    return {"fds": open_fds(), "asyncio_tasks": tasks, "threads": threading.active_count(),
            "native_threads": native_threads()}


def _acquire_locals(svc: Service) -> dict[str, Any]:
    """The running acquire() coroutine's locals (its resampler and the items waiting for the scan queue):
    read, never changed."""
    try:
        tasks = asyncio.all_tasks()
    except RuntimeError:  # no running loop
        return {}
    for task in tasks:
        if task.get_name() == "acquisition.acquire" and not task.done():
            frame = getattr(task.get_coro(), "cr_frame", None)
            if frame is not None:
                return dict(frame.f_locals)
    return {}


def queue_lengths(svc: Service, sim: SimCell) -> dict[str, float]:
    """Every queue and bounded history between the devices and the arm, now."""
    out: dict[str, float] = {}
    q = svc.motion.queue
    out["motion_jobs"] = len(q._jobs) if q is not None else 0
    out["motion_ahead_s"] = round(q.ahead_s(), 3) if q is not None else 0.0
    out["motion_submitted_unfinished"] = len(q._tails) if q is not None else 0
    out["motion_watchers"] = len(q._watchers) if q is not None else 0
    link = svc.motion.link.stats() if svc.motion.link is not None else None
    out["robot_link_backlog"] = link.backlog if link is not None else 0
    out["robot_link_in_flight"] = link.in_flight if link is not None else 0
    out["robot_link_retired"] = link.retired if link is not None else 0
    out["scan_queue"] = svc.scans.qsize()
    acq = _acquire_locals(svc)
    waiting, res = acq.get("waiting"), acq.get("res")
    out["acquisition_items_waiting"] = len(waiting) if waiting is not None else 0
    out["acquisition_profiles_pending"] = int(getattr(res, "_n_pending", 0))
    stream = svc.acquisition._stream
    out["encoder_sample_stream"] = stream._queue.qsize() if stream is not None else 0
    cam_q = getattr(sim.camera, "_queue", None)
    out["camera_batches"] = cam_q.qsize() if cam_q is not None else 0
    out["panel_events"] = svc.panel.events.qsize() if svc.panel is not None else 0
    out["belt_tracker_samples"] = len(svc.tracker._samples)
    a = svc.assembler
    out["product_records"] = len(a.records) if a is not None else 0
    out["latencies_kept"] = len(a.stats.latencies_s) if a is not None else 0
    prod = svc.production
    out["production_open"] = len(prod._open)
    out["production_outcomes_waiting"] = len(prod._outcomes)
    out["production_jobs_waiting"] = len(prod._by_job)
    out["records_write_queue"] = svc.records.queued if svc.records is not None else 0
    out["supervisor_background_tasks"] = len(svc.supervisor._background)
    out["supervisor_faults_kept"] = len(svc.supervisor.faults)
    out["controller_queue"] = len(sim.robot._queue)  # the simulated controller's own (plant)
    return out


@dataclass
class PlanCounts:
    """From every product record, as the daemon hands it on (Service.on_record)."""

    records: int = 0
    planned_products: int = 0
    placements_planned: int = 0
    placements_refused: int = 0
    placements_not_queued: int = 0  # of items whose jobs could not be made or queued
    jobs_made: int = 0

    def add(self, r: ProductRecord) -> None:
        self.records += 1
        if r.plan is None:
            return
        self.planned_products += 1
        n = len(r.plan.placements)
        self.placements_planned += n
        self.placements_refused += len(r.refused)
        self.jobs_made += len(r.jobs)
        self.placements_not_queued += n - len(r.refused) - len(r.jobs)


@dataclass
class PlantTally:
    """The plant's truth records, counted before they are trimmed."""

    fed: int = 0
    placed: int = 0
    executed: int = 0
    diverted: int = 0  # items the reject gate took off the belt
    trimmed: int = 0
    gone: dict[str, int] = field(default_factory=dict)  # records trimmed so far, per list

    def update(self, sim: SimCell, keep_all: bool, match: SubstrateMatch | None = None) -> None:
        if match is not None:
            match.fed(sim)
        # The reject gate's diverted items keep their rasters (it takes them off the belt with World.remove,
        # not retire): a few hundred kB per incomplete product, the plant's memory, not the daemon's.
        gate = getattr(sim, "reject_gate", None)  # a plant without one diverts nothing
        lists = {"fed": sim.feeder.fed, "placed": sim.robot.placed, "executed": sim.robot.executed,
                 "picked_from": sim.robot.picked_from, "naks": sim.robot.naks,
                 "diverted": gate.diverted if gate is not None else []}
        for name, lst in lists.items():
            if not keep_all and len(lst) > PLANT_RECORDS_KEPT:
                n = len(lst) - PLANT_RECORDS_KEPT
                del lst[:n]
                self.gone[name] = self.gone.get(name, 0) + n
                self.trimmed += n
        self.fed = self.gone.get("fed", 0) + len(sim.feeder.fed)
        self.placed = self.gone.get("placed", 0) + len(sim.robot.placed)
        self.executed = self.gone.get("executed", 0) + len(sim.robot.executed)
        self.diverted = self.gone.get("diverted", 0) + len(lists["diverted"])


class SubstrateMatch:
    """Every fed substrate (the plant's truth, its footprint along the belt) against the belt spans of the
    items the daemon scanned (its product records: belt_x0_mm and length_mm, the same belt frame as the
    encoder's count): which substrates no scan covered, when they were fed, and scans that covered more
    than one. Bounded: the pending substrates are at most SETTLE_S of feeding, the spans SCANS_KEPT."""

    def __init__(self) -> None:
        self.pending: list[tuple[int, float, float, float]] = []  # (index, t_fed_s, x_lo_mm, x_hi_mm)
        self.scans: list[tuple[float, float, int]] = []  # (x0_mm, x1_mm, item_index), sorted by x0
        self.last_index = 0
        self.matched = 0
        self.unscanned = 0
        self.unscanned_first: list[dict[str, Any]] = []
        self.merged_scans = 0  # scans whose span held more than one fed substrate
        self.unscanned_near_gap = 0  # unscanned, with rows marked missing around their passage
        self._hits: dict[int, int] = {}  # item_index -> substrates it covered (for the scans kept)

    def scanned(self, r: ProductRecord) -> None:
        self.scans.append((r.belt_x0_mm, r.belt_x0_mm + r.length_mm, r.item_index))
        if len(self.scans) > SCANS_KEPT:
            gone = self.scans[: len(self.scans) - SCANS_KEPT]
            del self.scans[: len(gone)]
            for _, _, k in gone:
                self._hits.pop(k, None)

    def fed(self, sim: SimCell) -> None:
        """Take in the substrates fed since the last call (before the soak trims the plant's list)."""
        for f in sim.feeder.fed:
            if f.index > self.last_index:
                x_lo, x_hi, _, _ = f.placed.bbox_b_mm()
                self.pending.append((f.index, f.t_s, x_lo, x_hi))
                self.last_index = f.index

    def settle(self, now_s: float, t0_s: float, *, around: Callable[[float], dict[str, Any]],
               all_: bool = False) -> None:
        """Match the substrates fed more than SETTLE_S ago (all of them with all_) against the scans."""
        keep = []
        for index, t_s, x_lo, x_hi in self.pending:
            if not all_ and now_s - t_s < SETTLE_S:
                keep.append((index, t_s, x_lo, x_hi))
                continue
            covering = [k for x0, x1, k in self.scans if x0 < x_hi and x1 > x_lo]
            if covering:
                self.matched += 1
                for k in covering:
                    self._hits[k] = self._hits.get(k, 0) + 1
                    if self._hits[k] == 2:
                        self.merged_scans += 1
                continue
            self.unscanned += 1
            context = around(t_s)
            # Rows the acquisition marked missing near its passage: the substrate may lie in that gap (a
            # gap counts once however many substrates it hides); none: nothing the daemon counted covers it.
            if context.get("rows_missing", 0) > 0:
                self.unscanned_near_gap += 1
            if len(self.unscanned_first) < UNSCANNED_KEPT:
                self.unscanned_first.append({"index": index, "t_fed_h": round((t_s - t0_s) / 3600.0, 4),
                                             "x_mm": [round(x_lo, 1), round(x_hi, 1)], **context})
        self.pending = keep

    def summary(self) -> dict[str, Any]:
        return {"matched": self.matched, "unscanned": self.unscanned,
                "unscanned_near_gap": self.unscanned_near_gap, "merged_scans": self.merged_scans,
                "pending": len(self.pending), "unscanned_first": self.unscanned_first}


def motion_totals(svc: Service) -> dict[str, int]:
    """MotionStats summed over the motion task's runs (a restarted run starts a new queue)."""
    out: dict[str, int] = {}
    runs = list(svc.motion.finished_stats)
    if svc.motion.queue is not None:
        runs.append(svc.motion.queue.stats.as_dict())
    for stats in runs:
        for k, v in stats.items():
            out[k] = out.get(k, 0) + int(v)
    return out


def counters(svc: Service, sim: SimCell, plans: PlanCounts, plant: PlantTally) -> dict[str, Any]:
    m = motion_totals(svc)
    p = svc.assembler.stats if svc.assembler is not None else None
    acq = svc.acq_stats
    enc = svc.acquisition.encoder_stats
    finished = sum(m.get(k, 0) for k in ("done", "skipped_late", "dropped", "failed", "cancelled"))
    jobs_queued = p.jobs_queued if p is not None else 0
    return {
        "items_scanned": acq.items_out,
        "items_dropped_by_acquisition": acq.items_dropped,
        "items_discarded_by_acquisition": acq.items_discarded,
        "products_taken_in": p.scans if p is not None else 0,
        "products_planned": p.planned if p is not None else 0,
        "plan_failed": p.plan_failed if p is not None else 0,
        "product_records": plans.records,
        "placements_planned": plans.placements_planned,
        "placements_refused": p.refused_placements if p is not None else 0,
        "placements_not_queued": plans.placements_not_queued,
        "jobs_queued": jobs_queued,
        "placed": m.get("done", 0),
        "skipped_late": m.get("skipped_late", 0),
        "dropped": m.get("dropped", 0),
        "failed": m.get("failed", 0),
        "cancelled": m.get("cancelled", 0),
        "in_flight": jobs_queued - finished,
        "pick_retries": m.get("pick_retries", 0),
        "discarded": m.get("discarded", 0),
        "picks_ahead": m.get("picks_ahead", 0),
        "faults": len(svc.supervisor.faults),
        "restarts": {n: svc.supervisor.restarts(n) for n in svc.supervisor.task_names
                     if svc.supervisor.restarts(n)},
        "encoder_faults": {k: v for k, v in enc.items() if k.startswith("faults_") and v},
        "acquisition_gaps": acq.gaps,
        "profiles_dropped": acq.profiles_dropped,
        "profiles_unpaired": acq.profiles_unpaired,
        "items_truncated": acq.items_truncated,
        "camera_overflow_batches": sim.camera.overflow_batches,
        "truth_substrates_fed": plant.fed,
        "truth_components_placed": plant.placed,
        "truth_dropped_in_transit": sim.robot.dropped_in_transit,
    }


def consistency(c: dict[str, Any], *, final: bool, in_flight_max: int) -> list[dict[str, Any]]:
    """The checks the counters must pass (see the module doc); each {"check", "ok", "detail"}."""
    out: list[dict[str, Any]] = []

    def check(name: str, ok: bool, detail: str) -> None:
        out.append({"check": name, "ok": bool(ok), "detail": detail})

    terms = ("placed", "skipped_late", "dropped", "failed", "cancelled", "in_flight", "placements_refused",
             "placements_not_queued")
    total = sum(c[k] for k in terms)
    check("placements", total == c["placements_planned"],
          " + ".join(f"{k} {c[k]}" for k in terms) + f" = {total}, planned {c['placements_planned']}")
    check("jobs", c["jobs_queued"] + c["placements_refused"] + c["placements_not_queued"]
          == c["placements_planned"],
          f"jobs queued {c['jobs_queued']} + refused {c['placements_refused']} + not queued "
          f"{c['placements_not_queued']}, planned {c['placements_planned']}")
    limit = 0 if final else in_flight_max
    check("in_flight", 0 <= c["in_flight"] <= limit, f"{c['in_flight']} jobs in flight (0..{limit})")
    waiting = c["items_scanned"] - c["products_taken_in"]
    check("products", waiting == 0 if final else 0 <= waiting <= 2,
          f"products taken in {c['products_taken_in']}, items scanned {c['items_scanned']}")
    check("records", c["product_records"] == c["products_taken_in"] if final
          else 0 <= c["products_taken_in"] - c["product_records"] <= 1,
          f"product records {c['product_records']}, products taken in {c['products_taken_in']}")
    if final:
        check("truth_placed", c["placed"] == c["truth_components_placed"],
              f"placed {c['placed']}, the arm put {c['truth_components_placed']} on the belt")
        check("truth_dropped", c["dropped"] == c["truth_dropped_in_transit"],
              f"dropped {c['dropped']}, the arm lost {c['truth_dropped_in_transit']} in transit")
        lost = c.get("items_discarded_by_acquisition", 0)
        check("truth_fed", c["truth_substrates_fed"] == c["items_scanned"]
              + c["items_dropped_by_acquisition"] + lost,
              f"substrates fed {c['truth_substrates_fed']}, items scanned {c['items_scanned']} + dropped "
              f"{c['items_dropped_by_acquisition']} + discarded as too small {lost}")
    return out


# ---- loop lag, bounded -----------------------------------------------------------------------------------


class LagHistogram:
    """Loop lag (wall seconds, clock.LoopLagMonitor's) folded into fixed bins, so that a run of any length
    keeps a bounded record."""

    def __init__(self) -> None:
        self.counts = np.zeros(LAG_BINS + 1, dtype=np.int64)
        self.max_s = 0.0

    def fold(self, monitor: clock.LoopLagMonitor) -> dict[str, float]:
        lags, monitor.lags_wall_s = monitor.lags_wall_s, []
        window = {"p99_ms": 0.0, "max_ms": 0.0}
        if lags:
            a = np.asarray(lags)
            np.add.at(self.counts, np.minimum((a * 1000 / LAG_BIN_MS).astype(np.int64), LAG_BINS), 1)
            self.max_s = max(self.max_s, float(a.max()))
            window = {"p99_ms": round(float(np.percentile(a, 99)) * 1000, 1),
                      "max_ms": round(float(a.max()) * 1000, 1)}
        return window

    def quantile_ms(self, q: float) -> float:
        n = int(self.counts.sum())
        if n == 0:
            return 0.0
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q * n)))
        return round((k + 1) * LAG_BIN_MS, 2)

    def summary(self, scale: float) -> dict[str, float]:
        p50, p99, mx = self.quantile_ms(0.5), self.quantile_ms(0.99), round(self.max_s * 1000, 1)
        return {"samples": int(self.counts.sum()), "p50_wall_ms": p50, "p99_wall_ms": p99, "max_wall_ms": mx,
                "p50_cell_ms": round(p50 * scale, 1), "p99_cell_ms": round(p99 * scale, 1),
                "max_cell_ms": round(mx * scale, 1)}


def growth_mb_per_h(series: list[tuple[float, float]]) -> float:
    """Least-squares slope of (simulated hours, MB) samples (NaN with fewer than 3)."""
    return growth_and_error(series)[0]


def growth_and_error(series: list[tuple[float, float]]) -> tuple[float, float]:
    """Least-squares slope of (simulated hours, MB) samples and its standard error (from the residuals:
    how far the samples' scatter lets the slope be known); NaN with fewer than 3 samples."""
    if len(series) < 3:
        return math.nan, math.nan
    t = np.array([a for a, _ in series])
    y = np.array([b for _, b in series])
    var = float(((t - t.mean()) ** 2).sum())
    if var <= 0:
        return math.nan, math.nan
    slope = float(((t - t.mean()) * (y - y.mean())).sum() / var)
    resid = y - y.mean() - slope * (t - t.mean())
    return slope, float(math.sqrt(float((resid ** 2).sum()) / (len(t) - 2) / var))


def retained_mb(root: object, shared: tuple[object, ...] = ()) -> float:
    """Memory held by ``root`` and what it alone reaches (sys.getsizeof: an array's counts the buffer it
    owns); objects reachable from ``shared`` (the template, the planner, the profiles: not the root's to
    hold), modules, classes and functions are not counted."""
    skip = (types.ModuleType, type, types.FunctionType, types.BuiltinFunctionType, types.MethodType)
    seen: set[int] = set()
    stack = list(shared)
    while stack:  # mark what is shared
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, skip):
            continue
        seen.add(id(obj))
        stack.extend(gc.get_referents(obj))
    total = 0
    stack = [root]
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, skip):
            continue
        seen.add(id(obj))
        total += sys.getsizeof(obj)  # an array's includes the buffer it owns
        stack.extend(gc.get_referents(obj))
    return total / 1e6


def census() -> dict[str, tuple[int, int]]:
    """Live objects by type: (count, bytes by sys.getsizeof), the gc's tracked objects and the untracked
    ones they hold directly (numpy arrays, strings, floats), each once."""
    out: dict[str, list[int]] = {}
    seen: set[int] = set()
    tracked = gc.get_objects()
    # Types are read with type(), never isinstance(): isinstance falls back to the object's __class__, and a
    # proxy may raise for any attribute (canopen's placeholder network does).
    for obj in tracked:
        for x in (obj, *gc.get_referents(obj)) if type(obj) is not types.FrameType else (obj,):
            if id(x) in seen:
                continue
            seen.add(id(x))
            name = type(x).__qualname__
            if issubclass(type(x), np.ndarray) and x is not obj:  # whose: the first holder found
                holder = obj.get("__qualname__", "") if type(obj) is dict else ""
                name = f"ndarray held by {type(obj).__qualname__}{' ' + holder if holder else ''}"
            row = out.setdefault(name, [0, 0])
            row[0] += 1
            with contextlib.suppress(TypeError):  # an object whose __sizeof__ is broken
                row[1] += sys.getsizeof(x)
    del tracked
    return {k: (v[0], v[1]) for k, v in out.items()}


def census_growth(before: dict[str, tuple[int, int]], after: dict[str, tuple[int, int]],
                  top: int = TRACEMALLOC_TOP) -> list[str]:
    rows = []
    for name, (n1, b1) in after.items():
        n0, b0 = before.get(name, (0, 0))
        rows.append((b1 - b0, n1 - n0, name, b1))
    rows.sort(reverse=True)
    return [f"{db / 1e6:+.3f} MB ({dn:+d}) {name} (now {b / 1e6:.2f} MB)" for db, dn, name, b in rows[:top]]


def where_allocated(tb: tracemalloc.Traceback) -> str:
    """The allocating line, and the innermost line of the project's own code that led to it (the line in a
    library or the standard library alone rarely says whose structure grows)."""
    frames = list(tb)[::-1]  # most recent first
    text = f"{frames[0].filename}:{frames[0].lineno}"
    ours = next((f for f in frames if any(d in f.filename for d in OUR_PACKAGES)), None)
    if ours is not None and ours is not frames[0]:
        text += f" <- {ours.filename}:{ours.lineno}"
    return text


# ---- the run ---------------------------------------------------------------------------------------------


class Soak:
    def __init__(self, args: argparse.Namespace, state_dir: Path) -> None:
        self.args = args
        self.state_dir = state_dir
        self.cell = soak_cell(args)
        self.product = load_product_profile(demo_run.PROFILES_DIR / f"product_{demo_run.DEMO_PRODUCT}.toml")
        self.plans = PlanCounts()
        self.plant = PlantTally()
        self.lag = clock.LoopLagMonitor()
        self.lags = LagHistogram()
        self.queue_max: dict[str, float] = {}
        self.samples: list[dict[str, Any]] = []
        self.snap0: tracemalloc.Snapshot | None = None
        self.in_flight_max = 0
        self.match = SubstrateMatch()
        self.looks: deque[tuple[float, ...]] = deque(maxlen=LOOKS_KEPT)
        self._lags_seen: list[float] | None = None
        self._lags_from = 0
        self.t0_plant_s = 0.0
        self.rss_floor_mb = math.inf  # the lowest RSS seen at the looks since the last sample
        self.behind_max_mm: dict[str, float] = {}  # the daemon's newest encoder position / row, at most
        self.records_mb: dict[str, float] = {}
        self.census0: dict[str, tuple[int, int]] | None = None
        self.census_top: list[str] = []

    async def _look_at_queues(self, svc: Service, sim: SimCell) -> None:
        while True:
            for k, v in queue_lengths(svc, sim).items():
                if v > self.queue_max.get(k, -1):
                    self.queue_max[k] = v
            self._look_at_acquisition(svc, sim)
            await asyncio.sleep(QUEUE_LOOK_S)

    def _look_at_acquisition(self, svc: Service, sim: SimCell) -> None:
        """The loop's worst lag since the last look and the acquisition's counters now (the recent ones
        kept, for what happened around a substrate that no scan covered)."""
        lags = self.lag.lags_wall_s
        if lags is not self._lags_seen:
            self._lags_seen, self._lags_from = lags, 0
        new = lags[self._lags_from:]
        self._lags_from = len(lags)
        self.rss_floor_mb = min(self.rss_floor_mb, rss_mb())
        acq = svc.acq_stats
        now = clock.now_s()
        belt_mm = float(sim.belt.position_mm(now))  # truth: the belt under the laser now
        latest = svc.tracker.latest
        encoder_behind_mm = math.nan if latest is None else belt_mm - latest[1] / svc.tracker.ticks_per_mm
        res = _acquire_locals(svc).get("res")
        rows_behind_mm = (belt_mm - res.next_row * res.pitch_mm if res is not None and res._started
                          else math.nan)
        for name, v in (("encoder", encoder_behind_mm), ("rows", rows_behind_mm)):
            if math.isfinite(v) and v > self.behind_max_mm.get(name, -math.inf):
                self.behind_max_mm[name] = v
        self.looks.append((now, max(new) if new else 0.0, sim.camera.overflow_batches,
                           *(getattr(acq, k) for k in LOOK_COUNTERS), encoder_behind_mm, rows_behind_mm))

    def around(self, t0_s: float, t1_s: float) -> dict[str, Any]:
        """The worst loop lag and what the acquisition counted between t0_s and t1_s (simulated)."""
        inside = [x for x in self.looks if t0_s <= x[0] <= t1_s]
        if len(inside) < 2:
            return {}
        first, last = inside[0], inside[-1]
        out = {"lag_max_wall_ms": round(1000 * max(x[1] for x in inside), 1),
               "camera_overflow_batches": last[2] - first[2]}
        out.update({k: last[3 + i] - first[3 + i] for i, k in enumerate(LOOK_COUNTERS)})
        # How far the daemon's newest encoder position and the acquisition's newest row were behind the belt
        # under the laser (truth), at most: a stalled reader or resampler shows here, not in the counters.
        for name, k in (("encoder_behind_max_mm", -2), ("rows_behind_max_mm", -1)):
            v = [x[k] for x in inside if math.isfinite(x[k])]
            out[name] = round(max(v), 1) if v else None
        return out

    def _on_record(self, r: ProductRecord) -> None:
        self.plans.add(r)
        self.match.scanned(r)

    def _settle(self, *, all_: bool = False) -> None:
        """In the plant's time (clock.now_s(), its truth records' clock), from the feeder's start."""
        self.match.settle(clock.now_s(), self.t0_plant_s, all_=all_,
                          around=lambda t_s: self.around(t_s - FED_BEFORE_S, t_s + SETTLE_S))

    def _sample(self, svc: Service, sim: SimCell, t0_s: float, wall0_s: float, cpu0_s: float) -> dict:
        self.plant.update(sim, self.args.keep_plant_records, self.match)
        self._settle()
        mem = memory_mb()
        c = counters(svc, sim, self.plans, self.plant)
        s = {"t_h": round((clock.monotonic_s() - t0_s) / 3600.0, 4),
             "wall_s": round(time.perf_counter() - wall0_s, 1),
             "cpu_s": round(process_cpu_s() - cpu0_s, 1),
             "rss_mb": round(mem["VmRSS"], 2), "rss_anon_mb": round(mem["RssAnon"], 2),
             "rss_floor_mb": round(min(self.rss_floor_mb, mem["VmRSS"]), 2),
             "bounded": {k: v for k, v in queue_lengths(svc, sim).items()
                         if k in BOUNDED_HISTORIES or k == "latencies_kept"},
             **handles(), "loop_lag": self.lags.fold(self.lag), "counters": c,
             "checks_failed": [x for x in consistency(c, final=False, in_flight_max=self.in_flight_max)
                               if not x["ok"]]}
        self.rss_floor_mb = math.inf
        self.samples.append(s)
        print(f"soak {s['t_h']:5.2f} h (wall {s['wall_s']:.0f} s): RSS {s['rss_mb']:.1f} MB (floor "
              f"{s['rss_floor_mb']:.1f}, product records {s['bounded'].get('product_records', 0)}), "
              f"fds {s['fds']}, "
              f"tasks {s['asyncio_tasks']}, threads {s['native_threads']}, fed {c['truth_substrates_fed']}, "
              f"scanned {c['items_scanned']} (dropped {c['items_dropped_by_acquisition']}, discarded "
              f"{c['items_discarded_by_acquisition']}, gaps {c['acquisition_gaps']}), products "
              f"{c['products_planned']}, placed {c['placed']}, skipped late {c['skipped_late']}, in flight "
              f"{c['in_flight']}, faults {c['faults']}, lag p99 {s['loop_lag']['p99_ms']} ms"
              + (f", CHECKS FAILED {[x['check'] for x in s['checks_failed']]}" if s["checks_failed"] else ""),
              file=sys.stderr, flush=True)
        return s

    async def _drain(self, svc: Service, sim: SimCell) -> float:
        """After the feeder stopped: until every fed substrate is scanned and handled and its jobs are
        finished (or DRAIN_TIMEOUT_S); returns the simulated seconds it took."""
        t0 = clock.monotonic_s()
        while clock.monotonic_s() - t0 < DRAIN_TIMEOUT_S:
            self.plant.update(sim, keep_all=True)
            c = counters(svc, sim, self.plans, self.plant)
            scanned = (c["items_scanned"] + c["items_dropped_by_acquisition"]
                       + c["items_discarded_by_acquisition"] >= c["truth_substrates_fed"])
            handled = c["product_records"] == c["products_taken_in"] == c["items_scanned"]
            if scanned and handled and c["in_flight"] == 0:
                break
            await asyncio.sleep(1.0)
        return clock.monotonic_s() - t0

    async def run(self) -> dict[str, Any]:
        args = self.args
        loop = asyncio.get_running_loop()
        async with SimCell(self.cell, self.product) as sim:
            svc = Service(self.cell, self.product, sim.endpoints,
                          options=ServiceOptions(state_dir=self.state_dir))
            svc.on_record = self._on_record
            daemon = asyncio.create_task(svc.run(), name="daemon")
            deadline = loop.time() + ASSEMBLING_TIMEOUT_S
            while svc.indication.value != "assembling":
                if svc.supervisor.safe_stopped or daemon.done() or loop.time() > deadline:
                    raise demo_run.DemoError(f"the daemon did not reach assembling: {svc.status_text}")
                await asyncio.sleep(0.1)
            q = svc.motion.queue
            # What the motion queue may hold plus what the arm has in hand (the job running, the one behind).
            self.in_flight_max = (q.max_jobs if q is not None else 0) + 3
            if args.tracemalloc:
                tracemalloc.start(TRACEMALLOC_FRAMES)
            self.lag.start()
            looker = loop.create_task(self._look_at_queues(svc, sim), name="soak-queues")
            sim.feeder.start(args.interval)
            t0, wall0, cpu0 = clock.monotonic_s(), time.perf_counter(), process_cpu_s()
            self.t0_plant_s = clock.now_s()
            end_s = t0 + args.hours * 3600.0
            sample_s = args.sample_min * 60.0
            self._sample(svc, sim, t0, wall0, cpu0)
            next_s = t0 + sample_s
            error = ""
            try:
                while clock.monotonic_s() < end_s:
                    await asyncio.sleep(max(0.0, min(POLL_S, next_s - clock.monotonic_s(),
                                                     end_s - clock.monotonic_s())))
                    if svc.supervisor.safe_stopped or daemon.done():
                        error = f"the daemon stopped: {svc.status_text}"
                        break
                    if clock.monotonic_s() >= next_s:
                        self._sample(svc, sim, t0, wall0, cpu0)
                        next_s += sample_s
                        warm = clock.monotonic_s() - t0 >= args.warmup_hours * 3600.0
                        if args.tracemalloc and self.snap0 is None and warm:
                            self.snap0 = tracemalloc.take_snapshot()
                        if args.census and self.census0 is None and warm:
                            self.census0 = census()
                await sim.feeder.stop()
                drain_s = await self._drain(svc, sim)
                self.plant.update(sim, keep_all=True, match=self.match)
                self._settle(all_=True)
                last = self._sample(svc, sim, t0, wall0, cpu0)
                final = consistency(last["counters"], final=True, in_flight_max=self.in_flight_max)
                top = self._tracemalloc_top()
                if args.census and self.census0 is not None:
                    self.census_top = census_growth(self.census0, census())
                self.records_mb = self._records_mb(svc)
            finally:
                looker.cancel()
                await asyncio.gather(looker, return_exceptions=True)
                await self.lag.stop()
                svc.request_stop("soak done")
                exit_code = await daemon
            handles_daemon_stopped = handles()
        handles_after = handles()
        return self._figures(last, final, top, drain_s, error, exit_code,
                             {"daemon_stopped": handles_daemon_stopped, "plant_closed": handles_after})

    def _records_mb(self, svc: Service) -> dict[str, float]:
        """What the daemon's in-memory product records hold (a bounded fill: RECORDS_KEPT of them)."""
        a = svc.assembler
        if a is None or not a.records:
            return {}
        mb = retained_mb(a.records, shared=(a.template, a.planner, a.cell, a.product, a.frames, a.tracker))
        n = len(a.records)
        return {"records": n, "mb": round(mb, 3), "kb_each": round(1000 * mb / n, 2),
                "mb_when_full": round(mb * RECORDS_KEPT / n, 2)}

    def _floor_figures(self) -> dict[str, Any]:
        """The RSS floor (the lowest RSS between two samples: the process's retained memory with the least
        of its transient working set, scans and renders, on top) and its growth: after the warm-up, and
        after every bounded history was full (from then on a bounded structure only turns over, so what
        still grows is retained without a bound), each with its standard error."""
        args, on_clock = self.args, self.samples[:-1]  # the drain's sample is not on the clock
        full_h: dict[str, float | None] = {}
        for name, bound in BOUNDED_HISTORIES.items():
            full_h[name] = next((s["t_h"] for s in on_clock if s["bounded"].get(name, 0) >= bound), None)
        floor = [(s["t_h"], s["rss_floor_mb"]) for s in on_clock[1:]]  # the first has no window
        warm = [(t, v) for t, v in floor if t >= args.warmup_hours - 1e-6]
        g, e = growth_and_error(warm)
        all_full = None if None in full_h.values() else max(args.warmup_hours, *full_h.values())
        after = [] if all_full is None else [(t, v) for t, v in floor if t >= all_full - 1e-6]
        g_full, e_full = growth_and_error(after)
        last = on_clock[-1]["bounded"] if on_clock else {}
        return {
            "rss_floor_series_mb": [[t, v] for t, v in floor],
            "rss_floor_growth_mb_per_h": round(g, 3), "rss_floor_growth_se_mb_per_h": round(e, 3),
            "bounded_full_at_h": full_h,
            "bounded_last": {**last, "latencies_bound": LATENCIES_KEPT},
            "rss_floor_growth_after_full_mb_per_h": round(g_full, 3),
            "rss_floor_growth_after_full_se_mb_per_h": round(e_full, 3),
            "rss_floor_after_full_samples": len(after),
        }

    def _tracemalloc_top(self) -> list[str]:
        if not self.args.tracemalloc:
            return []
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
        base = self.snap0 if self.snap0 is not None else snap1
        keep = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, __file__)]
        diffs = snap1.filter_traces(keep).compare_to(base.filter_traces(keep), "traceback")
        return [f"{st.size_diff / 1e6:+.3f} MB ({st.count_diff:+d} blocks) {where_allocated(st.traceback)}"
                for st in diffs[:TRACEMALLOC_TOP]]

    def _figures(self, last: dict, final: list[dict], top: list[str], drain_s: float, error: str,
                 exit_code: int, around: dict[str, dict[str, int]]) -> dict[str, Any]:
        args, first = self.args, self.samples[0]
        rss = [(s["t_h"], s["rss_mb"]) for s in self.samples[:-1]]  # the drain's sample is not on the clock
        warm = [(t, v) for t, v in rss if t >= args.warmup_hours - 1e-6]
        second = warm[len(warm) // 2:]
        c = last["counters"]
        keys = ("fds", "asyncio_tasks", "threads", "native_threads")
        return {
            "time_scale": args.time_scale,
            "hours": args.hours,
            "interval_s": args.interval,
            "sampling": "profile" if args.profile_sampling else "trial",
            "sim_h": last["t_h"],
            "wall_s": last["wall_s"],
            "cpu_s": last["cpu_s"],
            "samples": len(self.samples),
            "warmup_h": args.warmup_hours,
            "rss_first_mb": first["rss_mb"],
            "rss_last_mb": last["rss_mb"],
            "rss_max_mb": max(s["rss_mb"] for s in self.samples),
            "rss_growth_mb_per_h": round(growth_mb_per_h(warm), 3),
            "rss_growth_second_half_mb_per_h": round(growth_mb_per_h(second), 3),
            "rss_anon_growth_mb_per_h": round(growth_mb_per_h(
                [(s["t_h"], s["rss_anon_mb"]) for s in self.samples[:-1]
                 if s["t_h"] >= args.warmup_hours - 1e-6]), 3),
            "rss_growth_target_mb_per_h": TARGET_RSS_GROWTH_MB_PER_H,
            **self._floor_figures(),
            "rss_series_mb": [[s["t_h"], s["rss_mb"]] for s in self.samples],
            "queue_max": self.queue_max,
            "handles_first": {k: first[k] for k in keys},
            "handles_last": {k: last[k] for k in keys},
            "handles": around,
            "counters": c,
            "checks": final,
            "consistent": all(x["ok"] for x in final) and not any(s["checks_failed"] for s in self.samples),
            "sample_checks_failed": [{"t_h": s["t_h"], "failed": s["checks_failed"]}
                                     for s in self.samples if s["checks_failed"]],
            "loop_lag": self.lags.summary(args.time_scale),
            "loop_lag_p99_ms_by_sample": [s["loop_lag"]["p99_ms"] for s in self.samples[1:]],
            "skipped_late_fraction": round(c["skipped_late"] / c["jobs_queued"], 4)
            if c["jobs_queued"] else 0.0,
            "drain_s": round(drain_s, 1),
            "plant_records_trimmed": self.plant.trimmed,
            "substrates": self.match.summary(),
            "behind_belt_max_mm": {k: round(v, 1) for k, v in self.behind_max_mm.items()},
            "plant_clears_downstream_mm": CLEAR_DOWNSTREAM_MM,
            "product_records_held": self.records_mb,
            "daemon_exit_code": exit_code,
            "error": error,
            "malloc_arenas": arena_note(),
            **({"tracemalloc_top_growth": top} if top else {}),
            **({"census_top_growth": self.census_top} if self.census_top else {}),
        }


def print_figures(f: dict[str, Any]) -> None:
    ok = lambda good: "ok" if good else "MISSED"  # noqa: E731
    growth = f["rss_growth_mb_per_h"]
    print(f"soak: {f['sim_h']:.2f} simulated h at time scale {f['time_scale']:g} ({f['sampling']} sampling) "
          f"in {f['wall_s']:.0f} wall s, {f['cpu_s']:.0f} CPU s, a substrate every {f['interval_s']:g} s, "
          f"{f['samples']} samples" + (f"; STOPPED EARLY: {f['error']}" if f["error"] else ""))
    target = f["rss_growth_target_mb_per_h"]
    print(f"resident memory: {f['rss_first_mb']:.1f} MB at the start, {f['rss_last_mb']:.1f} MB at the end, "
          f"max {f['rss_max_mb']:.1f} MB; growth after {f['warmup_h']:g} h {growth:+.3f} MB per simulated "
          f"hour (target <= {target:g}: {ok(growth <= target)}), second half "
          f"{f['rss_growth_second_half_mb_per_h']:+.3f}, anonymous {f['rss_anon_growth_mb_per_h']:+.3f} "
          f"({f['malloc_arenas']})")
    print("  RSS (h, MB): " + " ".join(f"{t:.2f}:{v:.1f}" for t, v in f["rss_series_mb"]))
    full = f["bounded_full_at_h"]
    after = f["rss_floor_growth_after_full_mb_per_h"]
    when = {k: "never" if v is None else f"{v:.2f} h" for k, v in full.items()}
    print(f"RSS floor (the lowest RSS between samples): growth after {f['warmup_h']:g} h "
          f"{f['rss_floor_growth_mb_per_h']:+.3f} +- {f['rss_floor_growth_se_mb_per_h']:.3f} MB per "
          f"simulated hour; bounded histories full at " + ", ".join(f"{k} {v}" for k, v in when.items())
          + (f"; growth after that {after:+.3f} +- {f['rss_floor_growth_after_full_se_mb_per_h']:.3f} over "
             f"{f['rss_floor_after_full_samples']} samples (target <= {target:g}: "
             f"{ok(after <= target) if math.isfinite(after) else 'not measured'})"
             if None not in full.values() else "; growth after they are full: not measured (run longer)"))
    b, held = f["bounded_last"], f["product_records_held"]
    if held:
        print(f"  product records held at the end: {held['records']}, {held['mb']:.2f} MB "
              f"({held['kb_each']:.2f} kB each: {held['mb_when_full']:.2f} MB when all {RECORDS_KEPT} are "
              "held)")
    print(f"  latencies kept {b.get('latencies_kept', 0)} of {b['latencies_bound']} (two floats a product)")
    print("  RSS floor (h, MB): " + " ".join(f"{t:.2f}:{v:.1f}" for t, v in f["rss_floor_series_mb"]))
    print("queue max: " + ", ".join(f"{k} {v:g}" for k, v in f["queue_max"].items()))
    h0, h1, around = f["handles_first"], f["handles_last"], f["handles"]
    print("handles first -> last sample: " + ", ".join(f"{k} {h0[k]} -> {h1[k]}" for k in h0)
          + "; before the loop -> after it closed: "
          + ", ".join(f"{k} {around['before_loop'][k]} -> {around['loop_closed'][k]}" for k in h0))
    c = f["counters"]
    print(f"counters: {c['items_scanned']} items scanned, {c['products_planned']} products planned, "
          f"{c['placements_planned']} placements planned: {c['placed']} placed, {c['skipped_late']} skipped "
          f"late, {c['dropped']} dropped, {c['failed']} failed, {c['cancelled']} cancelled, "
          f"{c['placements_refused']} refused, {c['placements_not_queued']} not queued; faults {c['faults']} "
          f"{c['restarts'] or ''}, encoder {c['encoder_faults'] or 'no faults'}, acquisition gaps "
          f"{c['acquisition_gaps']}, items dropped {c['items_dropped_by_acquisition']}")
    print(f"consistency: {ok(f['consistent'])} (" + "; ".join(
        f"{x['check']} {'ok' if x['ok'] else 'FAILED'}: {x['detail']}" for x in f["checks"]) + ")")
    for s in f["sample_checks_failed"]:
        print(f"  at {s['t_h']:.2f} h: " + "; ".join(x["detail"] for x in s["failed"]))
    m = f["substrates"]
    print(f"substrates fed against the scans' belt spans: {m['matched']} covered by a scan, {m['unscanned']} "
          f"by none ({m['unscanned_near_gap']} with a gap counted around their passage; the acquisition "
          f"dropped {c['items_dropped_by_acquisition']} and discarded "
          f"{c['items_discarded_by_acquisition']} as too small), {m['merged_scans']} scans covering more "
          f"than one substrate")
    for u in m["unscanned_first"]:
        print("  not scanned: " + ", ".join(f"{k} {v}" for k, v in u.items() if v))
    behind = f["behind_belt_max_mm"]
    enc_mm, rows_mm = behind.get("encoder", math.nan), behind.get("rows", math.nan)
    print(f"  behind the belt under the laser, at most: the daemon's newest encoder position {enc_mm:.0f} "
          f"mm, the acquisition's newest row {rows_mm:.0f} mm (the plant retires items "
          f"{f['plant_clears_downstream_mm']:g} mm past the laser: a camera later than that images a belt "
          f"they have left)")
    lag = f["loop_lag"]
    print(f"loop lag: p50 {lag['p50_wall_ms']:g} ms, p99 {lag['p99_wall_ms']:g} ms, max "
          f"{lag['max_wall_ms']:g} ms wall (p99 {lag['p99_cell_ms']:g} ms of cell time); jobs skipped late "
          f"{100 * f['skipped_late_fraction']:.2f} %; drained in {f['drain_s']:g} s; daemon exit "
          f"{f['daemon_exit_code']}; plant records read and trimmed {f['plant_records_trimmed']}")
    for line in f.get("tracemalloc_top_growth", []):
        print(f"  tracemalloc growth: {line}")
    for line in f.get("census_top_growth", []):
        print(f"  live objects' growth: {line}")


def run(args: argparse.Namespace) -> int:
    if not (args.hours > 0 and args.interval > 0 and args.sample_min > 0 and args.warmup_hours >= 0):
        print("appliance bench soak: --hours, --interval and --sample-min must be > 0, --warmup-hours >= 0",
              file=sys.stderr)
        return 2
    if not 1.0 <= args.time_scale <= clock.MAX_TIME_SCALE:
        print(f"appliance bench soak: --time-scale must be between 1 and {clock.MAX_TIME_SCALE:g}",
              file=sys.stderr)
        return 2
    run_as_the_unit(args)
    logs.configure(level=50)
    state_dir = args.state_dir or Path(tempfile.mkdtemp(prefix="appliance-soak-")) / "state"
    if not ensure_taught_state(state_dir, args.seed):
        return 1
    before = handles()
    f = clock.run(Soak(args, state_dir).run(), time_scale=args.time_scale)
    # Before the event loop was made and after it closed (its selector and executor threads gone with it).
    f["handles"] = {"before_loop": before, **f["handles"], "loop_closed": handles()}
    if args.json:
        print(json.dumps(f, indent=1))
    else:
        print_figures(f)
    return 1 if f["error"] else 0
