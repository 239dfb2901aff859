# `appliance bench daemon`: the daemon's figures on the simulated cell (latency, READY, memory, throughput).
"""The daemon's figures (targets in brackets):

- latency from an item's last profile (the encoder time its last scan row passed the laser) to its first
  motion command queued: p50 and p99 [p99 <= 50 ms]. That command is the pick ahead (the item's first Pick,
  queued as soon as its scan arrives, before planning: ProductRecord.t_pick_queued_s), or its first job
  when it got no pick ahead. Also the place latency, to its first pick-and-place job queued (the plan is
  in: ProductRecord.place_latency_s), and the part until the scan came out of the acquisition. Measured
  while the arm keeps up (substrates every --latency-interval s; with the arm as the bottleneck the planner
  waits for it by design, back-pressure);
- start to READY=1 with a warm Numba cache, measured from spawning `appliance run --cell` to the READY=1
  datagram on a NOTIFY_SOCKET of our own (a second run, so the cache is warm) [<= 3 s];
- resident memory while assembling [<= 250 MB]: the peak of this whole process (VmHWM, reset when the
  daemon reaches assembling, so the exact peak over both phases; VmRSS is also sampled for its growth),
  which holds the daemon AND the simulated plant: an upper bound for the daemon. The glibc arena limit in
  effect (MALLOC_ARENA_MAX) is printed. Then the figure the target is for, the daemon alone: the plant in
  a process of its own (`appliance plant`) reached over the wire protocols, the daemon as `appliance run`
  (bench_daemon_alone.py);
- products per minute with the robot as the bottleneck (substrates fed faster than the arm can serve), and
  how often the software made the robot wait: moments when the controller had nothing to do while the
  motion queue held jobs not yet sent to it [never].

The state (calibration and template of product A) comes from --state-dir, or is made first by running the
demo's calibration and teaching (that takes a minute or two and is not part of the figures).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from appliance import logs
from appliance.config.profiles import load_cell_profile, load_product_profile
from appliance.daemon.service import Service, ServiceOptions
from firmware_io.runtime import clock
from firmware_io.sim.bench.common import add_state_dir_argument, ensure_taught_state
from firmware_io.sim.bench.daemon_alone import daemon_alone_figures
from firmware_io.sim.bench.plant import (
    UNIT_MALLOC_ARENA_MAX,
    NumbaCompiles,
    add_arena_argument,
    arena_note,
    growth_mb_per_min,
    memory_mb,
    reset_peak_rss,
    retained_rasters_mb,
    run_as_the_unit,
)
from firmware_io.sim.plant.cell import SimCell
from firmware_io.sim.trial import demo_run

TARGET_LATENCY_P99_S = 0.050
TARGET_READY_S = 3.0
TARGET_RSS_MB = 250.0
DEFAULT_DURATION_S = 60.0
DEFAULT_INTERVAL_S = 4.0  # faster than the arm's ~9 s per product: the robot is the bottleneck
DEFAULT_LATENCY_INTERVAL_S = 12.0  # slower than the arm: nothing waits for it
DEFAULT_LATENCY_PRODUCTS = 5
SAMPLE_S = 0.01  # robot-idle sampling period
RSS_SAMPLE_S = 0.5
READY_TIMEOUT_S = 60.0
WARMUP_RUNS = 1  # `appliance run` started this often before the measured start (fills the Numba cache)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_state_dir_argument(p)
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                   help=f"seconds of assembling measured (default {DEFAULT_DURATION_S:g})")
    p.add_argument("--interval", type=float, default=DEFAULT_INTERVAL_S,
                   help=f"seconds between substrates (default {DEFAULT_INTERVAL_S:g})")
    p.add_argument("--latency-interval", type=float, default=DEFAULT_LATENCY_INTERVAL_S,
                   help="seconds between substrates in the latency phase "
                        f"(default {DEFAULT_LATENCY_INTERVAL_S:g})")
    p.add_argument("--latency-products", type=int, default=DEFAULT_LATENCY_PRODUCTS,
                   help=f"products in the latency phase (default {DEFAULT_LATENCY_PRODUCTS})")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--in-process-only", action="store_true",
                   help="skip the daemon-alone memory phase (the plant in its own process)")
    p.add_argument("--alone-duration", type=float, default=None,
                   help="seconds of the daemon-alone memory phase (default: --duration)")
    p.add_argument("--alone-from-scratch", action="store_true",
                   help="start the daemon-alone phase on an empty state directory: the daemon calibrates, "
                        "runs target practice and is taught through the panel first (at real time, a few "
                        "minutes), and its peak memory over that is reported too")
    add_arena_argument(p)


def _cell_profile_for(state_dir: Path, tmp: Path) -> Path:
    text = (demo_run.PROFILES_DIR / demo_run.CELL_PROFILE).read_text()
    for table, key, value in (("cell", "state_dir", json.dumps(str(state_dir))),
                              ("cell", "products_dir", json.dumps(str(demo_run.PROFILES_DIR)))):
        pattern = re.compile(rf"(\[{table}\][^\[]*?^){key}\s*=.*?$", re.S | re.M)
        text, n = pattern.subn(lambda m, k=key, v=value: f"{m.group(1)}{k} = {v}", text, count=1)
        if n != 1:
            raise RuntimeError(f"{demo_run.CELL_PROFILE}: no [{table}] {key}")
    path = tmp / "cell_bench.toml"
    path.write_text(text)
    return path


def start_to_ready_s(cell_path: Path, tmp: Path) -> float:
    """Spawn `appliance run --cell`, time the READY=1 datagram, then SIGTERM it."""
    sock_path = str(tmp / f"notify-{os.getpid()}.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as rx:
        rx.bind(sock_path)
        rx.settimeout(READY_TIMEOUT_S)
        env = {**os.environ, "NOTIFY_SOCKET": sock_path}
        t0 = clock.monotonic_s()
        proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "run", "--cell", str(cell_path)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        try:
            while True:
                msg = rx.recv(4096).decode()
                if "READY=1" in msg.split("\n"):
                    ready_s = clock.monotonic_s() - t0
                    break
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        os.unlink(sock_path)
    return ready_s


async def assembling_figures(args: argparse.Namespace, state_dir: Path) -> dict:
    cell = load_cell_profile(demo_run.PROFILES_DIR / demo_run.CELL_PROFILE)
    product = load_product_profile(demo_run.PROFILES_DIR / f"product_{demo_run.DEMO_PRODUCT}.toml")
    async with SimCell(cell, product) as sim:
        svc = Service(cell, product, sim.endpoints, options=ServiceOptions(state_dir=state_dir))
        run = asyncio.create_task(svc.run())
        deadline = clock.monotonic_s() + 120.0
        while svc.indication.value != "assembling":
            if svc.supervisor.safe_stopped or clock.monotonic_s() > deadline:
                raise demo_run.DemoError(f"the daemon did not reach assembling: {svc.status_text}")
            await asyncio.sleep(0.1)
        rss_idle = memory_mb()["VmRSS"]
        peak_reset = reset_peak_rss()
        compiles = NumbaCompiles().__enter__()
        rss: list[tuple[float, float]] = []  # (s since the throughput phase began, VmRSS MB)
        # Phase 1, latency: the arm keeps up.
        sim.feeder.start(args.latency_interval, args.latency_products)
        n_records = 0
        phase_end = clock.monotonic_s() + args.latency_interval * (args.latency_products + 1) + 10.0
        while clock.monotonic_s() < phase_end and n_records < args.latency_products:
            await asyncio.sleep(0.2)
            n_records = len([r for r in (svc.assembler.records if svc.assembler else [])
                             if r.t_first_queued_s is not None or r.error])
        await sim.feeder.stop()
        recs = list(svc.assembler.records) if svc.assembler else []
        lat = np.array([r.latency_s for r in recs if r.latency_s is not None])
        place_lat = np.array([r.place_latency_s for r in recs if r.place_latency_s is not None])
        picked_ahead = sum(r.picked_ahead for r in recs if r.latency_s is not None)
        scan_lag = np.array([r.t_scan_s - r.t_last_profile_s for r in recs if r.t_last_profile_s is not None])
        await asyncio.sleep(args.latency_interval)  # the last product's motion ends
        # Phase 2, throughput: substrates faster than the arm can serve.
        robot = sim.robot
        placed0 = len(robot.placed)
        stats0 = svc.motion.queue.stats.as_dict() if svc.motion.queue else {}
        fed0 = len(sim.feeder.fed)
        sim.feeder.start(args.interval)
        t0 = clock.monotonic_s()
        samples = starved = 0
        starved_runs = 0
        run_len = longest = 0
        was_starved = False
        next_rss = t0
        at_max, rasters_at_max = memory_mb(), math.nan
        while clock.monotonic_s() - t0 < args.duration:
            await asyncio.sleep(SAMPLE_S)
            q = svc.motion.queue
            controller_idle = robot._running is None and not robot._queue  # sim truth
            link = svc.motion.link
            jobs_waiting = (q is not None and len(q._jobs) > 0) or (
                link is not None and link.stats().backlog > 0)
            samples += 1
            now_starved = controller_idle and jobs_waiting
            starved += now_starved
            starved_runs += now_starved and not was_starved
            run_len = run_len + 1 if now_starved else 0
            longest = max(longest, run_len)
            was_starved = now_starved
            if clock.monotonic_s() >= next_rss:
                m = memory_mb()
                rss.append((clock.monotonic_s() - t0, m["VmRSS"]))
                if m["VmRSS"] >= max(v for _, v in rss):
                    at_max, rasters_at_max = m, retained_rasters_mb(sim)[0]
                next_rss += RSS_SAMPLE_S
        elapsed_s = clock.monotonic_s() - t0
        await sim.feeder.stop()
        placed = len(robot.placed) - placed0
        stats1 = svc.motion.queue.stats.as_dict() if svc.motion.queue else {}
        stats = {k: v - stats0.get(k, 0) for k, v in stats1.items()}
        fed = len(sim.feeder.fed) - fed0
        mem_end = memory_mb()
        compiles.__exit__(None, None, None)
        svc.request_stop("bench done")
        await run
    per_min = 60.0 / elapsed_s

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q) * 1000) if a.size else math.nan

    return {
        "latency_p50_ms": pct(lat, 50),
        "latency_p99_ms": pct(lat, 99),
        "latency_samples": int(lat.size),
        "latency_picked_ahead": int(picked_ahead),
        "place_latency_p50_ms": pct(place_lat, 50),
        "place_latency_p99_ms": pct(place_lat, 99),
        "place_latency_samples": int(place_lat.size),
        "scan_out_lag_p50_ms": pct(scan_lag, 50),
        "rss_peak_mb": mem_end["VmHWM"] if peak_reset else math.nan,
        "rss_max_mb": max(v for _, v in rss) if rss else math.nan,
        "rss_anon_at_max_mb": at_max["RssAnon"],
        "rss_file_at_max_mb": at_max["RssFile"],
        "item_rasters_on_belt_at_max_mb": rasters_at_max,
        "rss_last_mb": rss[-1][1] if rss else math.nan,
        "rss_series_mb": [[round(t), round(v, 1)] for t, v in rss[::max(1, len(rss) // 12)]],
        "rss_growth_mb_per_min": growth_mb_per_min(rss),
        "rss_before_assembling_mb": rss_idle,
        "malloc_arenas": arena_note(),
        "numba_compiles_while_assembling": compiles.count,
        "components_placed": placed,
        "components_per_min": placed * per_min,
        "products_per_min": placed / product.component.count * per_min,
        "substrates_fed_per_min": fed * per_min,
        "robot_starved_longest_ms": longest * SAMPLE_S * 1000,
        "robot_starved_fraction": starved / max(1, samples),
        "robot_starved_episodes": starved_runs,
        "motion": stats,
        "duration_s": elapsed_s,
    }


def run(args: argparse.Namespace) -> int:
    run_as_the_unit(args)
    logs.configure(level=50)
    tmp = Path(tempfile.mkdtemp(prefix="appliance-bench-"))
    state_dir = args.state_dir or tmp / "state"
    if not ensure_taught_state(state_dir, args.seed):
        return 1
    cell_path = _cell_profile_for(state_dir, tmp)
    for _ in range(WARMUP_RUNS):
        start_to_ready_s(cell_path, tmp)
    ready_s = start_to_ready_s(cell_path, tmp)
    figures = asyncio.run(assembling_figures(args, state_dir))
    figures["start_to_ready_s"] = ready_s
    if not args.in_process_only:
        alone_state = tmp / "state_alone" if args.alone_from_scratch else state_dir
        figures.update(daemon_alone_figures(cell_path, alone_state, tmp,
                                            duration_s=args.alone_duration or args.duration,
                                            interval_s=args.interval, from_scratch=args.alone_from_scratch))
    if args.json:
        print(json.dumps(figures, indent=1))
        return 0
    ok = lambda good: "ok" if good else "MISSED"  # noqa: E731
    f = figures
    print(f"latency last profile -> first motion command queued (the pick ahead, queued as the scan arrives "
          f"before planning; for {f['latency_picked_ahead']} of {f['latency_samples']} products): p50 "
          f"{f['latency_p50_ms']:.0f} ms, p99 {f['latency_p99_ms']:.0f} ms (target p99 <= "
          f"{1000 * TARGET_LATENCY_P99_S:.0f} ms: {ok(f['latency_p99_ms'] <= 1000 * TARGET_LATENCY_P99_S)}); "
          f"of which the scan coming out of acquisition: p50 {f['scan_out_lag_p50_ms']:.0f} ms")
    print(f"place latency last profile -> first pick-and-place job queued (the plan is in): p50 "
          f"{f['place_latency_p50_ms']:.0f} ms, p99 {f['place_latency_p99_ms']:.0f} ms over "
          f"{f['place_latency_samples']} products")
    print(f"start -> READY (warm Numba cache): {ready_s:.2f} s (target <= {TARGET_READY_S:g} s: "
          f"{ok(ready_s <= TARGET_READY_S)})")
    if "daemon_alone_rss_peak_mb" in f:
        peak = f["daemon_alone_rss_peak_mb"]
        print(f"resident memory while assembling, the daemon alone (`appliance run`, MALLOC_ARENA_MAX="
              f"{UNIT_MALLOC_ARENA_MAX} as the unit sets it; the plant in its own process over "
              f"CAN/udp_multicast, pty and TCP): peak {peak:.0f} MB (VmHWM), sampled max "
              f"{f['daemon_alone_rss_max_mb']:.0f} MB = "
              f"{f['daemon_alone_rss_anon_at_max_mb']:.0f} MB anonymous + "
              f"{f['daemon_alone_rss_file_at_max_mb']:.0f} MB file-backed, "
              f"{f['daemon_alone_rss_before_assembling_mb']:.0f} MB before assembling, growth "
              f"{f['daemon_alone_rss_growth_mb_per_min']:+.1f} MB/min over "
              f"{f['daemon_alone_duration_s']:.0f} s, "
              f"{f['daemon_alone_items_planned']} items planned (target <= {TARGET_RSS_MB:g} MB: "
              f"{ok(peak <= TARGET_RSS_MB)}); the plant's process: {f['plant_process_rss_max_mb']:.0f} MB")
        print(f"  daemon-alone motion: {f['daemon_alone_motion']}; exit status after SIGTERM "
              f"{f['daemon_alone_exit_code']}")
        what = ("calibrating, target practice and being taught through the panel"
                if f["daemon_alone_from_scratch"] else "starting and loading the stored state")
        print(f"  the daemon alone, peak before assembling ({what}): "
              f"{f['daemon_alone_rss_peak_before_assembling_mb']:.0f} MB")
    print(f"resident memory while assembling, daemon + simulated plant in one process (an upper bound; "
          f"{f['malloc_arenas']}): peak {f['rss_peak_mb']:.0f} MB (VmHWM over both phases), sampled max "
          f"{f['rss_max_mb']:.0f} MB, {f['rss_before_assembling_mb']:.0f} MB before assembling")
    series = " ".join(f"{t}:{v:.0f}" for t, v in f["rss_series_mb"])
    print(f"  at the sampled max {f['rss_anon_at_max_mb']:.0f} MB anonymous + "
          f"{f['rss_file_at_max_mb']:.0f} MB file-backed (the plant's item rasters on the belt: "
          f"{f['item_rasters_on_belt_at_max_mb']:.1f} MB); last {f['rss_last_mb']:.0f} MB; throughput phase "
          f"growth {f['rss_growth_mb_per_min']:+.1f} MB/min (least-squares), VmRSS (s, MB): {series}; "
          f"Numba compilations while assembling: {f['numba_compiles_while_assembling']}")
    print(f"throughput with the robot as the bottleneck ({f['substrates_fed_per_min']:.1f} substrates/min "
          f"fed): {f['products_per_min']:.2f} products/min ({f['components_per_min']:.1f} components/min) "
          f"over {f['duration_s']:.0f} s; motion {f['motion']}")
    print(f"robot made to wait by the software: {f['robot_starved_episodes']} times, "
          f"{100 * f['robot_starved_fraction']:.2f} % of the time, longest "
          f"{f['robot_starved_longest_ms']:.0f} ms "
          f"(sampled every {1000 * SAMPLE_S:.0f} ms; target never: "
          f"{ok(f['robot_starved_episodes'] == 0)})")
    return 0
