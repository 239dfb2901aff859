# `appliance bench plant`: CPU seconds per simulated second of assembly, per thread, and memory over time.
"""The whole daemon (Service) and the simulated plant (SimCell) in one process, assembling product A with a
substrate every --interval s, at --time-scale k (firmware_io.runtime.clock.run). Figures:

- CPU seconds per simulated second of assembly (process user+sys time over scaled time elapsed), the figure
  that says which time scale a machine can keep up with: k_max ~ cores available / cpu_per_sim_s (and one
  thread, the event loop, must itself stay below 1 / k per simulated second);
- the same split by thread (event loop, planner / render workers, python-can Notifier readers, Numba);
- resident memory (the whole process: daemon and plant): after the imports, after the plant was built, after
  the daemon reached assembling, and while assembling its exact peak (VmHWM, reset when the measurement
  starts), the samples' max split into anonymous and file-backed pages, and its growth (least-squares slope
  of VmRSS sampled every few simulated seconds, also over the second half: a plateau or a leak), with the
  glibc arena limit in effect and the Numba compilations (cache loads included) while assembling;
- --profile FILE: cProfile of the event-loop thread while assembling (pstats dump, top entries printed);
- --tracemalloc: the largest growth of Python allocations while assembling, by source line.

The state (calibration and template of product A) comes from --state-dir, as for `appliance bench daemon`.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import io
import json
import math
import os
import pstats
import resource
import sys
import tempfile
import threading
import time
import tracemalloc
from collections.abc import Mapping
from pathlib import Path

from appliance import logs
from appliance.config.profiles import load_cell_profile, load_product_profile
from appliance.daemon.service import Service, ServiceOptions
from firmware_io.runtime import clock
from firmware_io.sim.bench.common import add_state_dir_argument, ensure_taught_state
from firmware_io.sim.plant.cell import SimCell
from firmware_io.sim.trial import demo_run

DEFAULT_DURATION_S = 60.0  # simulated seconds of assembly measured
DEFAULT_INTERVAL_S = 10.0  # about what the arm needs per product: the cell as an operator would run it
WARMUP_S = 10.0  # simulated seconds of assembly before the measurement (first renders, caches, JIT)
RSS_SAMPLE_S = 2.0  # simulated seconds
ASSEMBLING_TIMEOUT_S = 180.0
CLK_TCK = os.sysconf("SC_CLK_TCK")
MEMORY_FIELDS = ("VmRSS", "VmHWM", "RssAnon", "RssFile")
# systemd/appliance.service runs the daemon with Environment=MALLOC_ARENA_MAX=2 (tests check they agree).
UNIT_MALLOC_ARENA_MAX = "2"
REEXEC_MARK = "APPLIANCE_BENCH_REEXEC"  # set in the environment of a bench that re-executed itself


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_state_dir_argument(p)
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                   help=f"simulated seconds of assembly measured (default {DEFAULT_DURATION_S:g})")
    p.add_argument("--interval", type=float, default=DEFAULT_INTERVAL_S,
                   help=f"simulated seconds between substrates (default {DEFAULT_INTERVAL_S:g})")
    p.add_argument("--warmup", type=float, default=WARMUP_S,
                   help=f"simulated seconds of assembly before measuring (default {WARMUP_S:g})")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="simulated seconds per wall second (default 1: real time)")
    p.add_argument("--profile", type=Path, default=None,
                   help="cProfile the event-loop thread while assembling; write the pstats here")
    p.add_argument("--tracemalloc", action="store_true",
                   help="trace Python allocations while assembling (slows everything down)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    add_arena_argument(p)


def memory_mb(pid: int | str = "self") -> dict[str, float]:
    """A process's (default this one's) VmRSS (resident now), VmHWM (its peak since start or the last
    reset_peak_rss()), and RssAnon / RssFile (the resident set's anonymous and file-backed parts), MB, from
    /proc/<pid>/status."""
    out = dict.fromkeys(MEMORY_FIELDS, math.nan)
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            key = line.split(":", 1)[0]
            if key in out:
                out[key] = int(line.split()[1]) / 1024.0
    return out


def rss_mb() -> float:
    return memory_mb()["VmRSS"]


def reset_peak_rss(pid: int | str = "self") -> bool:
    """Reset a process's VmHWM to its current VmRSS (writing 5 to /proc/<pid>/clear_refs, Linux >= 4.0), so
    that VmHWM then gives the exact peak from now on, not just the samples' max. False when refused."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        return False
    return True


class NumbaCompiles:
    """Counts Numba dispatcher compilations (a cache load included) while installed: zero while assembling
    means every kernel was compiled or loaded before READY and the LLVM compiler sat idle."""

    def __init__(self) -> None:
        self.count = 0
        self.names: list[str] = []
        self._listener = None

    def __enter__(self) -> NumbaCompiles:
        from numba.core import event

        outer = self

        class _Listener(event.Listener):
            def on_start(self, ev: event.Event) -> None:
                outer.count += 1
                if len(outer.names) < 10:
                    outer.names.append(str(getattr(ev.data.get("dispatcher"), "__qualname__", "?")))

            def on_end(self, ev: event.Event) -> None:
                pass

        self._listener = _Listener()
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc: object) -> None:
        from numba.core import event

        event.unregister("numba:compile", self._listener)


def arena_note() -> str:
    """How glibc malloc's arenas are limited in this process (MALLOC_ARENA_MAX, read by glibc at start)."""
    value = os.environ.get("MALLOC_ARENA_MAX")
    if not value:
        return "MALLOC_ARENA_MAX unset (glibc: up to 8 arenas per core)"
    how = "set by the bench, as systemd/appliance.service runs the daemon" if os.environ.get(REEXEC_MARK) \
        else "from the environment"
    return f"MALLOC_ARENA_MAX={value}, {how}"


def unit_malloc_env(environ: Mapping[str, str], *, glibc_default: bool) -> dict[str, str] | None:
    """The environment to re-execute a bench in so that the daemon in it allocates as under systemd
    (MALLOC_ARENA_MAX as the unit sets it), or None when this process already does (or the variable was
    set by the caller, who chose, or glibc_default asks for glibc's own arenas)."""
    if glibc_default or "MALLOC_ARENA_MAX" in environ:
        return None
    return {**environ, "MALLOC_ARENA_MAX": UNIT_MALLOC_ARENA_MAX, REEXEC_MARK: "1"}


def run_as_the_unit(args: argparse.Namespace) -> None:
    """glibc reads MALLOC_ARENA_MAX once, at the first malloc: set it means starting again. Re-execute this
    command line with it (once: the new process finds it set), saying so."""
    env = unit_malloc_env(os.environ, glibc_default=getattr(args, "glibc_arenas", False))
    if env is None:
        return
    print(f"re-executing with MALLOC_ARENA_MAX={UNIT_MALLOC_ARENA_MAX}, as systemd/appliance.service runs "
          f"the daemon (--glibc-arenas: without it)", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os.execve(sys.executable, sys.orig_argv, env)


def add_arena_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--glibc-arenas", action="store_true",
                   help="run with glibc's default malloc arenas instead of MALLOC_ARENA_MAX="
                        f"{UNIT_MALLOC_ARENA_MAX} as the systemd unit sets (a MALLOC_ARENA_MAX in the "
                        "environment is always kept)")


def growth_mb_per_min(series: list[tuple[float, float]]) -> float:
    """Least-squares slope of (seconds, MB) samples, MB per minute (NaN with fewer than 3 samples)."""
    if len(series) < 3:
        return math.nan
    t = [a for a, _ in series]
    y = [b for _, b in series]
    tm, ym = sum(t) / len(t), sum(y) / len(y)
    var = sum((a - tm) ** 2 for a in t)
    return 60.0 * sum((a - tm) * (b - ym) for a, b in zip(t, y, strict=True)) / var if var > 0 else math.nan


def process_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def thread_cpu_s() -> dict[int, tuple[str, float]]:
    """native thread id -> (name, user+sys CPU seconds), from /proc (threads that ended are not listed)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[int, tuple[str, float]] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as fh:
                stat = fh.read()
            with open(f"/proc/self/task/{tid}/comm") as fh:
                comm = fh.read().strip()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        cpu = (int(fields[11]) + int(fields[12])) / CLK_TCK
        out[int(tid)] = (names.get(int(tid), f"native:{comm}"), cpu)
    return out


def _thread_group(name: str) -> str:
    """Thread names to groups (numbered pool workers together)."""
    for prefix, group in (("MainThread", "event loop"), ("asyncio_", "asyncio.to_thread workers"),
                          ("Notifier", "python-can Notifier readers"), ("simrobot", "sim dispenser"),
                          ("ThreadPoolExecutor", "other executors"), ("native:", "native (Numba / BLAS)")):
        if name.startswith(prefix):
            return group
    return name


def _by_group(t0: dict[int, tuple[str, float]], t1: dict[int, tuple[str, float]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for tid, (name, cpu) in t1.items():
        before = t0.get(tid, (name, 0.0))[1]
        g = _thread_group(name)
        out[g] = out.get(g, 0.0) + cpu - before
    return {k: round(v, 3) for k, v in sorted(out.items(), key=lambda kv: -kv[1])}


def retained_rasters_mb(sim: SimCell) -> tuple[float, float]:
    """(MB of item rasters on the belt, MB of rasters of items that left the world but whose records the
    feeder and the robot still hold): the plant's own share of the memory that grows with running time."""
    on_belt = {id(p.item): p.item for p in sim.world.items}
    kept: dict[int, object] = {}
    for fed in sim.feeder.fed:
        for placed in (fed.placed, *getattr(fed, "layers", ())):
            kept[id(placed.item)] = placed.item
    for placed in sim.robot.placed:
        kept[id(placed.item)] = placed.item

    def nbytes(item: object) -> int:
        arrays = {id(a): a for a in (getattr(item, n, None) for n in ("height_mm", "material", "opaque_mm",
                                                                       "edge_mm")) if a is not None}
        return sum(a.nbytes for a in arrays.values())

    off = sum(nbytes(it) for k, it in kept.items() if k not in on_belt)
    return sum(nbytes(it) for it in on_belt.values()) / 1e6, off / 1e6


async def measure(args: argparse.Namespace, state_dir: Path, rss_imports_mb: float) -> dict:
    cell = load_cell_profile(demo_run.PROFILES_DIR / demo_run.CELL_PROFILE)
    product = load_product_profile(demo_run.PROFILES_DIR / f"product_{demo_run.DEMO_PRODUCT}.toml")
    loop = asyncio.get_running_loop()
    async with SimCell(cell, product) as sim:
        rss_plant = rss_mb()
        svc = Service(cell, product, sim.endpoints, options=ServiceOptions(state_dir=state_dir))
        run = asyncio.create_task(svc.run())
        deadline = loop.time() + ASSEMBLING_TIMEOUT_S
        while svc.indication.value != "assembling":
            if svc.supervisor.safe_stopped or loop.time() > deadline:
                raise demo_run.DemoError(f"the daemon did not reach assembling: {svc.status_text}")
            await asyncio.sleep(0.1)
        rss_ready = rss_mb()
        sim.feeder.start(args.interval)
        await asyncio.sleep(args.warmup)
        rss_warm = rss_mb()
        lag = clock.LoopLagMonitor()
        lag.start()
        prof = cProfile.Profile() if args.profile else None
        if args.tracemalloc:
            tracemalloc.start(8)
            snap0 = tracemalloc.take_snapshot()
        placed0, fed0 = len(sim.robot.placed), len(sim.feeder.fed)
        peak_reset = reset_peak_rss()
        compiles = NumbaCompiles().__enter__()
        threads0 = thread_cpu_s()
        cpu0, wall0, sim0 = process_cpu_s(), time.perf_counter(), loop.time()
        if prof is not None:
            prof.enable()  # the loop thread only: cProfile follows the thread that enabled it
        series: list[tuple[float, dict[str, float]]] = []  # (simulated s since the start, memory_mb())
        held = (math.nan, math.nan)
        at_max = memory_mb()
        while loop.time() - sim0 < args.duration:
            await asyncio.sleep(RSS_SAMPLE_S)
            series.append((loop.time() - sim0, memory_mb()))
            if series[-1][1]["VmRSS"] >= max(m["VmRSS"] for _, m in series):
                held, at_max = retained_rasters_mb(sim), series[-1][1]
        held_last = retained_rasters_mb(sim)
        if prof is not None:
            prof.disable()
        cpu1, wall1, sim1 = process_cpu_s(), time.perf_counter(), loop.time()
        mem_end = memory_mb()
        compiles.__exit__(None, None, None)
        threads1 = thread_cpu_s()
        top_growth: list[str] = []
        if args.tracemalloc:
            snap1 = tracemalloc.take_snapshot()
            tracemalloc.stop()
            for stat in snap1.compare_to(snap0, "lineno")[:15]:
                top_growth.append(f"{stat.size_diff / 1e6:+.2f} MB ({stat.count_diff:+d} blocks) "
                                  f"{stat.traceback[0].filename}:{stat.traceback[0].lineno}")
        await lag.stop()
        placed, fed = len(sim.robot.placed) - placed0, len(sim.feeder.fed) - fed0
        await sim.feeder.stop()
        svc.request_stop("bench done")
        await run
    sim_s = sim1 - sim0
    rss_t = [(t, m["VmRSS"]) for t, m in series]
    rss = [v for _, v in rss_t]
    figures = {
        "time_scale": clock.time_scale() if args.time_scale == 1.0 else args.time_scale,
        "sim_s": round(sim_s, 2),
        "wall_s": round(wall1 - wall0, 2),
        "cpu_s": round(cpu1 - cpu0, 2),
        "cpu_per_sim_s": round((cpu1 - cpu0) / sim_s, 4),
        "cpu_per_sim_s_by_thread": {k: round(v / sim_s, 4) for k, v in _by_group(threads0, threads1).items()},
        "loop_lag_wall_ms": lag.summary(),
        "components_placed": placed,
        "substrates_fed": fed,
        "rss_after_imports_mb": round(rss_imports_mb, 1),
        "rss_plant_built_mb": round(rss_plant, 1),
        "rss_assembling_start_mb": round(rss_ready, 1),
        "rss_after_warmup_mb": round(rss_warm, 1),
        "rss_max_mb": round(max(rss), 1) if rss else math.nan,
        "rss_peak_mb": round(mem_end["VmHWM"], 1) if peak_reset else math.nan,
        "rss_last_mb": round(rss[-1], 1) if rss else math.nan,
        "rss_anon_at_max_mb": round(at_max["RssAnon"], 1),
        "rss_file_at_max_mb": round(at_max["RssFile"], 1),
        "rss_growth_mb_per_sim_min": round(growth_mb_per_min(rss_t), 2),
        "rss_growth_second_half_mb_per_sim_min": round(growth_mb_per_min(rss_t[len(rss_t) // 2:]), 2),
        "rss_anon_growth_mb_per_sim_min": round(growth_mb_per_min(
            [(t, m["RssAnon"]) for t, m in series]), 2),
        "rss_series_mb": [[round(t), round(v, 1)] for t, v in rss_t[::max(1, len(rss_t) // 12)]],
        "item_rasters_on_belt_at_max_mb": round(held[0], 1),
        "item_rasters_left_cell_at_max_mb": round(held[1], 1),
        "item_rasters_left_cell_last_mb": round(held_last[1], 1),
        "numba_compiles_while_assembling": compiles.count,
        "numba_compiled_while_assembling": compiles.names,
        "malloc_arenas": arena_note(),
    }
    if top_growth:
        figures["tracemalloc_top_growth"] = top_growth
    if prof is not None:
        prof.dump_stats(str(args.profile))
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(25)
        figures["profile_top"] = buf.getvalue()
    return figures


def product_components() -> int:
    product = load_product_profile(demo_run.PROFILES_DIR / f"product_{demo_run.DEMO_PRODUCT}.toml")
    return int(product.component.count)


def run(args: argparse.Namespace) -> int:
    run_as_the_unit(args)
    logs.configure(level=50)
    rss_imports = rss_mb()
    tmp = Path(tempfile.mkdtemp(prefix="appliance-bench-"))
    state_dir = args.state_dir or tmp / "state"
    if not ensure_taught_state(state_dir, 1):
        return 1
    f = clock.run(measure(args, state_dir, rss_imports), time_scale=args.time_scale)
    profile_top = f.pop("profile_top", None)
    if args.json:
        print(json.dumps(f, indent=1))
        return 0
    print(f"CPU per simulated second of assembly: {f['cpu_per_sim_s']:.3f} s ({f['cpu_s']:.1f} CPU-s over "
          f"{f['sim_s']:.0f} simulated s, {f['wall_s']:.0f} wall s, time scale {args.time_scale:g}; "
          f"{f['components_placed']} components placed, {f['substrates_fed']} substrates fed)")
    expected = f["substrates_fed"] * product_components()
    if f["components_placed"] < 0.5 * expected:
        print(f"  WARNING: {f['components_placed']} components placed for {f['substrates_fed']} substrates "
              f"fed (~{expected} expected): the cell did not keep up (planning takes wall time), so this "
              f"is less than the CPU of assembling at this time scale")
    print("  by thread: " + ", ".join(f"{k} {v:.3f}" for k, v in f["cpu_per_sim_s_by_thread"].items()))
    loop_share = f["cpu_per_sim_s_by_thread"].get("event loop", math.nan)
    print(f"  a time scale k needs k * {f['cpu_per_sim_s']:.3f} cores in all and k * {loop_share:.3f} of the "
          f"event loop's one core (k <= {1 / loop_share if loop_share > 0 else math.inf:.1f} for the loop "
          f"alone); loop lag (wall) {f['loop_lag_wall_ms']}")
    print(f"resident memory of the process (daemon + simulated plant; {f['malloc_arenas']}): "
          f"{f['rss_after_imports_mb']:.0f} MB after imports, {f['rss_plant_built_mb']:.0f} MB with the "
          f"plant built, {f['rss_assembling_start_mb']:.0f} MB when the daemon began assembling, "
          f"{f['rss_after_warmup_mb']:.0f} MB after {args.warmup:g} s; while assembling peak "
          f"{f['rss_peak_mb']:.0f} MB (VmHWM), sampled max {f['rss_max_mb']:.0f} MB "
          f"({f['rss_anon_at_max_mb']:.0f} anonymous + {f['rss_file_at_max_mb']:.0f} file-backed), last "
          f"{f['rss_last_mb']:.0f} MB")
    print(f"  growth (least-squares slope of VmRSS every {RSS_SAMPLE_S:g} simulated s): "
          f"{f['rss_growth_mb_per_sim_min']:+.2f} MB per simulated minute, "
          f"{f['rss_growth_second_half_mb_per_sim_min']:+.2f} over the second half, anonymous memory "
          f"{f['rss_anon_growth_mb_per_sim_min']:+.2f}; VmRSS over time (s, MB): "
          + " ".join(f"{t}:{v:.0f}" for t, v in f["rss_series_mb"]))
    print(f"  Numba dispatchers compiled or loaded from cache while assembling: "
          f"{f['numba_compiles_while_assembling']}" + (f" ({', '.join(f['numba_compiled_while_assembling'])})"
                                                       if f["numba_compiled_while_assembling"] else ""))
    print(f"  the plant's growing share: item rasters of items that left the world, kept for scoring by "
          f"the feeder's and the robot's records: {f['item_rasters_left_cell_at_max_mb']:.1f} MB at the "
          f"max, {f['item_rasters_left_cell_last_mb']:.1f} MB at the end (on the belt: "
          f"{f['item_rasters_on_belt_at_max_mb']:.1f} MB)")
    for line in f.get("tracemalloc_top_growth", []):
        print(f"  tracemalloc growth: {line}")
    if profile_top:
        print(profile_top)
    return 0
