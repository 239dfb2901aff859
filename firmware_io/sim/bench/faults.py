# `appliance bench faults`: a fault campaign, the real daemon on the simulated cell, one fault per run.
"""The fault campaign.

Each run starts the plant in this process (firmware_io.sim.plant.cell.SimCell with its encoder and panel
nodes on a udp_multicast CAN bus, the belt drive as a CiA 402 node on it, the camera behind its TCP stream
server, the robot controller on a pty: `appliance plant`'s wiring) and the daemon as a process of its own
(`appliance run` on the plant's wire profile, through fault_kinds.daemon_main), on a fresh copy of a
calibrated and taught state directory. Once the daemon assembles, substrates are fed every --interval s;
after the first product is complete one fault (fault_kinds.KINDS) is injected at a seeded random moment,
then the run goes on until a product scanned after the fault was over is assembled completely (recovered),
or the kind's recovery window passes. Feeding stops, the substrates fed up to that product are completed or
leave the arm's reach (those fed after it are not counted), and the daemon is stopped with SIGTERM.

Per run, from the daemon's log (JSON lines on its stdout) and the world's truth:

- detected: the first event naming the fault after its injection (the kind's ``detect``) and how long after;
- what the daemon did: its warning and error events from the injection to the recovery, by name;
- products: every fed substrate's components on it (truth); an incomplete one is *marked* when the daemon's
  log names it (its scan ignored or dropped, its plan or jobs failed, a job skipped, dropped or failed:
  matched to the substrate by the scan's belt position, or by its item number next to one that was, or a
  belt span the daemon names as passed unscanned that overlaps it),
  else *lost unmarked*; components placed twice (more on a substrate than the product has, must be 0) and
  placements on no substrate;
- recovery: from the injection to the completion of that first good product; the nominal time from a
  substrate's scan to its completion (before the fault) is shown beside it.

State: --state-dir (calibrated, taught product A, target practice passed), else one is made first by the
demo (calibration and teaching through the panel; a minute or two, not part of the figures).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from appliance import logs
from appliance.config.profiles import CellProfile, ProductProfile, load_cell_profile, load_product_profile
from appliance.errors import ApplianceError
from appliance.teaching.store import TemplateStore
from firmware_io.runtime import clock
from firmware_io.sim.bench import fault_kinds
from firmware_io.sim.bench.common import add_state_dir_argument, ensure_taught_state, is_taught
from firmware_io.sim.bench.daemon import _cell_profile_for
from firmware_io.sim.bench.fault_kinds import KINDS, FaultKind
from firmware_io.sim.commands.plant import (
    CAN_INTERFACE,
    LOOPBACK,
    free_udp_port,
    multicast_group,
    wire_profile,
    write_wire_profile,
)
from firmware_io.sim.trial import demo_run

DEFAULT_INTERVAL_S = 8.0  # between substrates: the arm needs about 2 s per component of product A's 3
ASSEMBLING_TIMEOUT_S = 120.0  # daemon start to assembling (kernels from the Numba cache)
FIRST_PRODUCT_TIMEOUT_S = 90.0  # assembling to the first complete product, before any fault
DONE_PAST_LASER_MM = 1400.0  # a substrate this far past the laser has left the arm's reach
ON_SUBSTRATE_MARGIN_MM = 5.0
MATCH_SCAN_MM = 60.0  # a scan starting this close to a substrate's upstream edge is of that substrate
DRAIN_TIMEOUT_S = 25.0
STOP_TIMEOUT_S = 30.0
POLL_S = 0.1
INJECT_DELAY_S = (0.0, 4.0)  # the fault comes this long (seeded uniform) after the first complete product
MARKING_EVENTS = frozenset({
    "assembly.plan_failed", "assembly.jobs_failed", "assembly.no_motion", "assembly.placement_refused",
    "assembly.pick_ahead_cancelled", "motion.dropped", "motion.job_skipped_late", "motion.place_error",
    "motion.pick_failed", "motion.job_abandoned", "motion.place_not_sent", "motion.pick_not_sent",
    "motion.part_discarded", "motion.part_left_on_gripper", "production.incomplete", "production.divert"})
POSITION_MARKING_EVENTS = frozenset({"daemon.scan_ignored", "acquisition.item_dropped"})
SPAN_MARKING_EVENTS = frozenset({"acquisition.not_scanned"})  # a belt span (from_mm, to_mm) nothing scanned


class FaultBenchError(RuntimeError):
    """A run could not be set up or driven (the message names the run and the step)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--only", nargs="+", metavar="KIND", default=None,
                   help=f"run only these fault kinds (known: {', '.join(KINDS)})")
    p.add_argument("--seed", type=int, default=1, help="seeds the plant and the moment of each fault")
    add_state_dir_argument(p, help="a calibrated, taught state directory (product A) to copy for each run; "
                                   "default: made first by the demo in a temporary directory")
    p.add_argument("--interval", type=float, default=DEFAULT_INTERVAL_S,
                   help=f"seconds between substrates (default {DEFAULT_INTERVAL_S:g})")


# ---- the daemon's process and its log -----------------------------------------------------------------


def event_time_s(event: dict[str, Any]) -> float:
    """The event's wall time (structlog's ISO timestamp, UTC)."""
    text = str(event.get("timestamp", ""))
    try:
        return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return math.nan


def _die_with_parent() -> None:
    """In the child: SIGKILL when the campaign's process dies (a killed bench leaves no daemon behind)."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


class DaemonProcess:
    """One `appliance run` process; its JSON log lines are read on a thread and kept (tagged with epoch)."""

    def __init__(self, cell_path: Path, state_dir: Path, env: dict[str, str], epoch: int,
                 events: list[dict[str, Any]], lock: threading.Lock) -> None:
        code = "from firmware_io.sim.bench.fault_kinds import daemon_main; daemon_main()"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, "run", "--cell", str(cell_path), "--state-dir", str(state_dir)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, preexec_fn=_die_with_parent)
        self.epoch = epoch
        self._events, self._lock = events, lock
        self.tail: list[str] = []
        self._thread = threading.Thread(target=self._read, name=f"daemon-log-{epoch}", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            line = raw.decode(errors="replace").strip()
            self.tail = [*self.tail[-29:], line]
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if isinstance(event, dict):
                event["_epoch"] = self.epoch
                event["_t"] = event_time_s(event)
                with self._lock:
                    self._events.append(event)

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    async def stop(self) -> int | None:
        """SIGTERM (SIGCONT first, in case it is stopped), then SIGKILL after STOP_TIMEOUT_S."""
        self.signal(signal.SIGCONT)
        self.signal(signal.SIGTERM)
        deadline = clock.monotonic_s() + STOP_TIMEOUT_S
        while self.proc.poll() is None and clock.monotonic_s() < deadline:
            await asyncio.sleep(0.1)
        if self.proc.poll() is None:
            self.proc.kill()
            await asyncio.to_thread(self.proc.wait)
            return None
        await asyncio.to_thread(self._thread.join, 5.0)
        return self.proc.returncode


# ---- the world's truth ----------------------------------------------------------------------------------


@dataclass
class SubstrateTruth:
    index: int
    x0_mm: float
    x1_mm: float
    y0_mm: float
    y1_mm: float
    t_fed_s: float
    t_scanned_s: float | None = None  # its last edge passed the laser
    placed_t_s: list[float] = field(default_factory=list)
    gone: bool = False

    def holds(self, x_mm: float, y_mm: float) -> bool:
        m = ON_SUBSTRATE_MARGIN_MM
        return self.x0_mm - m <= x_mm <= self.x1_mm + m and self.y0_mm - m <= y_mm <= self.y1_mm + m


class Truth:
    """Polls the plant: when each substrate passed the laser, when each component landed on which."""

    def __init__(self, sim: Any, count: int) -> None:
        self.sim = sim
        self.count = count
        self.subs: list[SubstrateTruth] = []
        self.stray: list[float] = []  # placement times on no substrate
        self._n_placed = 0

    def poll(self) -> None:
        now = clock.now_s()
        for fed in self.sim.feeder.fed[len(self.subs):]:
            x0, x1, y0, y1 = fed.placed.bbox_b_mm()
            self.subs.append(SubstrateTruth(fed.index, x0, x1, y0, y1, fed.t_s))
        placed = self.sim.robot.placed
        for p in placed[self._n_placed:]:
            sub = next((s for s in self.subs if s.holds(p.x_b_mm, p.y_b_mm)), None)
            (self.stray if sub is None else sub.placed_t_s).append(now)
        self._n_placed = len(placed)
        p_now = float(self.sim.belt.position_mm(now))
        for s in self.subs:
            if s.t_scanned_s is None and p_now >= s.x1_mm:
                s.t_scanned_s = now
            s.gone = s.gone or p_now - s.x1_mm > DONE_PAST_LASER_MM

    def complete(self, s: SubstrateTruth) -> bool:
        return len(s.placed_t_s) >= self.count

    def settled(self, upto: int | None = None) -> bool:
        """Every substrate (up to index ``upto``) complete or out of the arm's reach."""
        return all(self.complete(s) or s.gone for s in self.subs if upto is None or s.index <= upto)

    def keep_upto(self, index: int) -> None:
        """Forget the substrates fed after ``index`` (fed after the product that showed the recovery)."""
        self.subs = [s for s in self.subs if s.index <= index]


# ---- one run ---------------------------------------------------------------------------------------------


class Rig:
    """The plant of one run and the daemon's process (what fault_kinds.Rig describes)."""

    def __init__(self, cell: CellProfile, product: ProductProfile, state_dir: Path, tmp: Path,
                 seed: int) -> None:
        self.cell, self.product, self.state_dir, self.tmp = cell, product, state_dir, tmp
        self.rng = np.random.default_rng([seed, 0xFA17])
        self.notes: list[str] = []
        self.events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self.daemons: list[DaemonProcess] = []
        self.disk_full_trigger = tmp / "disk_full"
        self.sim: Any = None
        self.camera_server: Any = None
        self.drive: Any = None
        self.cell_path = tmp / "cell_wire.toml"
        self.feeding_interval_s: float | None = None

    # ---- the fault_kinds.Rig interface ----

    def note(self, text: str) -> None:
        self.notes.append(text)

    def signal_daemon(self, sig: int) -> None:
        self.daemons[-1].signal(sig)

    async def restart_daemon(self) -> None:
        await asyncio.to_thread(self.daemons[-1].proc.wait)
        self.start_daemon()

    def set_disk_full(self, full: bool) -> None:
        if full:
            self.disk_full_trigger.touch()
        else:
            self.disk_full_trigger.unlink(missing_ok=True)

    async def teach_again(self) -> str:
        """The operator holds TEACH while the cell assembles and teaches product A once more (the feeder is
        stopped meanwhile, the operator uses the belt)."""
        from firmware_io.sim.plant.cell import substrate_maker
        from firmware_io.sim.plant.items import make_item
        from firmware_io.sim.plant.teach_operator import OperatorError, TeachOperator

        await self.sim.feeder.stop()
        await asyncio.sleep(2 * DONE_PAST_LASER_MM / self.cell.belt.speed_mm_s / 3)  # the belt clears
        rng = np.random.default_rng([int(self.rng.integers(1 << 31)), 0x7EAC])
        substrate = substrate_maker(self.product.substrate.kind)(rng)
        comps = [make_item(self.product.component.type, rng) for _ in range(self.product.component.count)]
        op = TeachOperator(self.sim.world, self.sim.panel_node, long_press_s=self.cell.panel.long_press_s,
                           rng=rng)
        try:
            report = await op.teach(substrate, comps)
            final = report.final.value
        except OperatorError as exc:
            final = f"the operator gave up: {exc}"
        if self.feeding_interval_s is not None:
            self.sim.feeder.start(self.feeding_interval_s)
        return final

    async def busy_processes(self, n: int, duration_s: float) -> None:
        code = f"import time\nt = time.time() + {duration_s}\nwhile time.time() < t: pass\n"
        procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]
        try:
            await asyncio.sleep(duration_s)
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
            for proc in procs:
                await asyncio.to_thread(proc.wait)

    # ---- plant and daemon ----

    def start_daemon(self) -> DaemonProcess:
        env = {**os.environ, fault_kinds.DISK_FULL_ENV: str(self.disk_full_trigger),
               fault_kinds.DISK_FULL_DIR_ENV: str(self.state_dir)}
        env.pop("NOTIFY_SOCKET", None)
        d = DaemonProcess(self.cell_path, self.state_dir, env, len(self.daemons), self.events, self._lock)
        self.daemons.append(d)
        return d

    def events_since(self, t_s: float) -> list[dict[str, Any]]:
        with self._lock:
            return [e for e in self.events if e["_t"] >= t_s]

    async def wait_event(self, name: str, timeout_s: float, *, epoch: int, **fields: str) -> dict[str, Any]:
        deadline = clock.monotonic_s() + timeout_s
        while True:
            with self._lock:
                for e in self.events:
                    if e["_epoch"] == epoch and e.get("event") == name and all(
                            str(e.get(k)) == v for k, v in fields.items()):
                        return e
            d = self.daemons[epoch]
            if d.proc.poll() is not None:
                raise FaultBenchError(f"the daemon exited ({d.proc.returncode}) before {name}; its last "
                                      f"lines:\n" + "\n".join(d.tail[-15:]))
            if clock.monotonic_s() > deadline:
                raise FaultBenchError(f"no {name} {fields or ''} within {timeout_s:g} s; the daemon's last "
                                      f"lines:\n" + "\n".join(d.tail[-15:]))
            await asyncio.sleep(POLL_S)


@contextlib.asynccontextmanager
async def plant(rig: Rig):
    from firmware_io.sim.plant.cell import SimCell
    from firmware_io.sim.plant.conveyor_node import SimConveyorNode
    from firmware_io.sim.plant.ranger_server import RangerStreamServer

    cell = rig.cell
    channel, udp_port = multicast_group(), free_udp_port()
    bus_kwargs = {"port": udp_port}
    async with SimCell(cell, rig.product, calibration_targets=0, can_interface=CAN_INTERFACE,
                       can_channel=channel, can_bus_kwargs=bus_kwargs) as sim:
        server = RangerStreamServer(sim.camera, host=LOOPBACK, port=0)
        drive = SimConveyorNode(sim.conveyor, channel, cell.conveyor.node_id, interface=CAN_INTERFACE,
                                seed=cell.sim.seed, bus_kwargs=bus_kwargs)
        await server.start()
        await drive.start()
        rig.sim, rig.camera_server, rig.drive = sim, server, drive
        try:
            write_wire_profile(rig.cell_path, wire_profile(
                cell, channel=channel, udp_port=udp_port, robot_port=sim.robot.port_path,
                camera_port=server.port, state_dir=rig.state_dir))
            yield sim
        finally:
            await drive.stop()
            await server.stop()


def _matches(event: dict[str, Any], pattern: str) -> bool:
    name, _, cond = pattern.partition(":")
    if "." not in name and "_" not in name:  # free text: anywhere in the event
        return name in json.dumps(event)
    if event.get("event") != name:
        return False
    if not cond:
        return True
    key, _, text = cond.partition("=")
    return text in str(event.get(key, ""))


def _marks(events: list[dict[str, Any]], subs: list[SubstrateTruth]) -> dict[int, list[str]]:
    """Substrate index -> the daemon's events that name it (see the module doc)."""
    def by_position(x_mm: Any) -> SubstrateTruth | None:
        try:
            x = float(x_mm)
        except (TypeError, ValueError):
            return None
        best = min(subs, key=lambda s: abs(s.x0_mm - x), default=None)
        return best if best is not None and abs(best.x0_mm - x) <= MATCH_SCAN_MM else None

    out: dict[int, list[str]] = {}
    known: dict[tuple[int, int], int] = {}  # (epoch, item) -> substrate index
    last: dict[int, tuple[int, int]] = {}  # epoch -> (item, substrate index) of the latest known
    for e in events:
        name, epoch = e.get("event"), e["_epoch"]
        item = e.get("item", e.get("item_id"))
        if name in SPAN_MARKING_EVENTS:
            with contextlib.suppress(KeyError, TypeError, ValueError):
                a_mm, b_mm = float(e["from_mm"]), float(e["to_mm"])
                for s in subs:
                    if s.x1_mm >= a_mm and s.x0_mm <= b_mm:
                        out.setdefault(s.index, []).append(str(name))
            continue
        if name == "assembly.planned" or name in POSITION_MARKING_EVENTS:
            sub = by_position(e.get("belt_x0_mm"))
            if sub is None:
                continue
            if isinstance(item, int):
                known[(epoch, item)] = sub.index
                last[epoch] = (item, sub.index)
            if name in POSITION_MARKING_EVENTS:
                out.setdefault(sub.index, []).append(str(name))
        elif name in MARKING_EVENTS and isinstance(item, int):
            idx = known.get((epoch, item))
            if idx is None and epoch in last and item > last[epoch][0]:
                idx = last[epoch][1] + (item - last[epoch][0])
            if idx is not None:
                out.setdefault(idx, []).append(str(name))
    return out


async def run_kind(kind: FaultKind, cell: CellProfile, product: ProductProfile, state_src: Path,
                   seed: int, interval_s: float) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix=f"appliance-faults-{kind.name}-"))
    state_dir = tmp / "state"
    shutil.copytree(state_src, state_dir)
    template_path = TemplateStore(state_dir).path_for(product.label)
    template_sha = _sha(template_path)
    rig = Rig(cell, product, state_dir, tmp, seed)
    result: dict[str, Any] = {"kind": kind.name, "what": kind.what}
    try:
        async with plant(rig) as sim:
            truth = Truth(sim, product.component.count)
            rig.start_daemon()
            await rig.wait_event("daemon.state", ASSEMBLING_TIMEOUT_S, epoch=0, indication="assembling")
            rig.feeding_interval_s = interval_s
            sim.feeder.start(interval_s)
            deadline = clock.monotonic_s() + FIRST_PRODUCT_TIMEOUT_S
            while not any(truth.complete(s) for s in truth.subs):
                if clock.monotonic_s() > deadline:
                    raise FaultBenchError(f"{kind.name}: no complete product within "
                                          f"{FIRST_PRODUCT_TIMEOUT_S:g} s of assembling, before the fault; "
                                          "the daemon's last lines:\n" + "\n".join(rig.daemons[-1].tail[-9:]))
                await asyncio.sleep(POLL_S)
                truth.poll()
            await asyncio.sleep(float(rig.rng.uniform(*INJECT_DELAY_S)))
            poller = asyncio.get_running_loop().create_task(_poll_forever(truth))
            try:
                t_inject = clock.now_s()
                await kind.inject(rig)
                t_over = clock.now_s()
                recovered_by = await _await_recovery(truth, t_over, kind.recovery_window_s)
                await sim.feeder.stop()
                upto = None if recovered_by is None else recovered_by.index
                deadline = clock.monotonic_s() + DRAIN_TIMEOUT_S
                while not truth.settled(upto) and clock.monotonic_s() < deadline:
                    await asyncio.sleep(POLL_S)
            finally:
                poller.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await poller
            exit_codes = [await d.stop() for d in rig.daemons]
            truth.poll()
            if upto is not None:
                truth.keep_upto(upto)
        result.update(_score(kind, rig, truth, t_inject, t_over, recovered_by, exit_codes))
        leftovers = sorted(str(p.relative_to(state_dir)) for p in state_dir.rglob("*.tmp"))
        result["state"] = {"template_unchanged": _sha(template_path) == template_sha,
                           "temp_files_left": leftovers}
        return result
    finally:
        rig.set_disk_full(False)
        for d in rig.daemons:
            if d.proc.poll() is None:
                d.proc.kill()
                await asyncio.to_thread(d.proc.wait)
        shutil.rmtree(tmp, ignore_errors=True)


def _sha(path: Path) -> str | None:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


async def _poll_forever(truth: Truth) -> None:
    while True:
        truth.poll()
        await asyncio.sleep(POLL_S)


async def _await_recovery(truth: Truth, t_over_s: float, window_s: float) -> SubstrateTruth | None:
    """The first substrate scanned after the fault was over that is assembled completely (None: none
    within the window)."""
    deadline = clock.monotonic_s() + window_s
    while clock.monotonic_s() < deadline:
        for s in truth.subs:
            if s.t_scanned_s is not None and s.t_scanned_s >= t_over_s and truth.complete(s):
                return s
        await asyncio.sleep(POLL_S)
    return None


def _score(kind: FaultKind, rig: Rig, truth: Truth, t_inject: float, t_over: float,
           recovered_by: SubstrateTruth | None, exit_codes: list[int | None]) -> dict[str, Any]:
    events = rig.events_since(-math.inf)
    after = [e for e in events if e["_t"] >= t_inject - 0.05]
    hit = next((e for e in after if any(_matches(e, p) for p in kind.detect)), None)
    t_rec = max(recovered_by.placed_t_s[:truth.count]) if recovered_by is not None else None
    t_end = t_rec if t_rec is not None else max((e["_t"] for e in events), default=t_over)
    did: dict[str, int] = {}
    for e in after:
        if e["_t"] <= t_end and e.get("level") in ("warning", "error", "critical"):
            did[str(e.get("event"))] = did.get(str(e.get("event")), 0) + 1
    marks = _marks(events, truth.subs)
    incomplete = [s for s in truth.subs if not truth.complete(s)]
    doubled = [s.index for s in truth.subs if len(s.placed_t_s) > truth.count]
    nominal = [max(s.placed_t_s[:truth.count]) - s.t_scanned_s for s in truth.subs
               if truth.complete(s) and s.t_scanned_s is not None and s.t_scanned_s < t_inject]
    safe_stop = next((e for e in after if e.get("event") == "daemon.safe_stop"), None)
    return {
        "detected": hit is not None,
        "detect_s": None if hit is None else round(hit["_t"] - t_inject, 3),
        "detected_by": None if hit is None else _brief(hit),
        "fault_s": round(t_over - t_inject, 2),
        "daemon_did": dict(sorted(did.items(), key=lambda kv: -kv[1])),
        "safe_stop": None if safe_stop is None else _brief(safe_stop),
        "daemon_runs": len(rig.daemons),
        "daemon_exit_codes": exit_codes,
        "products": {
            "fed": len(truth.subs),
            "complete": len(truth.subs) - len(incomplete),
            "incomplete_marked": sum(1 for s in incomplete if s.index in marks),
            "lost_unmarked": sum(1 for s in incomplete if s.index not in marks),
            "lost_unmarked_substrates": [s.index for s in incomplete if s.index not in marks],
            "placed_twice": len(doubled),
            "placed_twice_substrates": doubled,
            "placed_off_substrates": len(truth.stray),
        },
        "recovered": recovered_by is not None,
        "recovery_s": None if t_rec is None else round(t_rec - t_inject, 2),
        "nominal_scan_to_done_s": round(float(np.median(nominal)), 2) if nominal else None,
        "notes": rig.notes,
    }


def _brief(event: dict[str, Any]) -> str:
    skip = {"timestamp", "_t", "_epoch", "level", "exc_info", "exception"}
    fields = " ".join(f"{k}={v}" for k, v in event.items() if k not in skip and k != "event")
    return f"{event.get('event')} {fields}"[:220]


def defects(results: list[dict[str, Any]]) -> list[str]:
    out = []
    for r in results:
        if "error" in r:
            out.append(f"{r['kind']}: the run failed: {r['error'].splitlines()[0]}")
            continue
        p = r["products"]
        if not r["detected"]:
            out.append(f"{r['kind']}: not detected (no {' / '.join(KINDS[r['kind']].detect)} event)")
        if p["placed_twice"]:
            out.append(f"{r['kind']}: {p['placed_twice']} substrate(s) got more components than the product "
                       f"has: {p['placed_twice_substrates']}")
        if p["lost_unmarked"]:
            out.append(f"{r['kind']}: {p['lost_unmarked']} substrate(s) left incomplete with no log event "
                       f"naming them: {p['lost_unmarked_substrates']}")
        if not r["recovered"]:
            out.append(f"{r['kind']}: no complete product within {KINDS[r['kind']].recovery_window_s:g} s "
                       f"after the fault" + (f" ({r['safe_stop']})" if r["safe_stop"] else ""))
        if not r["state"]["template_unchanged"] or r["state"]["temp_files_left"]:
            out.append(f"{r['kind']}: the state directory changed: {r['state']}")
    return out


# ---- the command ------------------------------------------------------------------------------------------


def prepare_state(seed: int) -> Path:
    state_dir = Path(tempfile.mkdtemp(prefix="appliance-faults-state-")) / "state"
    if not ensure_taught_state(state_dir, seed):
        raise FaultBenchError("the demo could not prepare a calibrated and taught state")
    return state_dir


def check_state(state_dir: Path) -> None:
    if not is_taught(state_dir):
        raise FaultBenchError(f"--state-dir {state_dir}: no calibration or no template of product "
                              f"{demo_run.DEMO_PRODUCT}")


async def campaign(kinds: list[FaultKind], state_dir: Path, seed: int, interval_s: float,
                   progress: bool) -> list[dict[str, Any]]:
    # A copy of the cell profile taken now: every run of the campaign wires the same cell.
    snapshot = Path(tempfile.mkdtemp(prefix="appliance-faults-cell-"))
    try:
        return await _runs(kinds, load_cell_profile(_cell_profile_for(state_dir, snapshot)), state_dir, seed,
                           interval_s, progress)
    finally:
        shutil.rmtree(snapshot, ignore_errors=True)


async def _runs(kinds: list[FaultKind], cell: CellProfile, state_dir: Path, seed: int, interval_s: float,
                progress: bool) -> list[dict[str, Any]]:
    product = load_product_profile(demo_run.PROFILES_DIR / f"product_{demo_run.DEMO_PRODUCT}.toml")
    results = []
    for k, kind in enumerate(kinds):
        t0 = time.monotonic()
        try:
            r = await run_kind(kind, cell, product, state_dir, seed + k, interval_s)
        except (FaultBenchError, ApplianceError) as exc:
            r = {"kind": kind.name, "what": kind.what, "error": f"{type(exc).__name__}: {exc}"}
        r["wall_s"] = round(time.monotonic() - t0, 1)
        results.append(r)
        if progress:
            print(f"  {row(r)}", file=sys.stderr)
    return results


HEADER = (f"{'fault':26} {'detected':>10} {'by':34} {'fed':>4} {'ok':>3} {'marked':>6} {'unmarked':>8} "
          f"{'twice':>5} {'recovery':>9}")


def row(r: dict[str, Any]) -> str:
    if "error" in r:
        return f"{r['kind']:26} RUN FAILED: {r['error'].splitlines()[0][:100]}"
    p = r["products"]
    det = f"{r['detect_s']:.2f} s" if r["detected"] else "no"
    by = (r["detected_by"] or "-").split(" ")[0][:34]
    rec = f"{r['recovery_s']:.1f} s" if r["recovered"] else "no"
    return (f"{r['kind']:26} {det:>10} {by:34} {p['fed']:>4} {p['complete']:>3} {p['incomplete_marked']:>6} "
            f"{p['lost_unmarked']:>8} {p['placed_twice']:>5} {rec:>9}")


def run(args: argparse.Namespace) -> int:
    logs.configure(level=50)
    names = args.only or list(KINDS)
    unknown = [n for n in names if n not in KINDS]
    if unknown:
        print(f"appliance bench faults: unknown fault kind(s) {', '.join(unknown)}; known: "
              f"{', '.join(KINDS)}", file=sys.stderr)
        return 2
    if args.interval <= 0:
        print(f"appliance bench faults: --interval {args.interval:g} must be > 0 s", file=sys.stderr)
        return 2
    try:
        if args.state_dir is not None:
            check_state(args.state_dir)
            state_dir = args.state_dir
        else:
            state_dir = prepare_state(args.seed)
        results = asyncio.run(campaign([KINDS[n] for n in names], state_dir, args.seed, args.interval,
                                       progress=not args.json))
    except FaultBenchError as exc:
        print(f"appliance bench faults: {exc}", file=sys.stderr)
        return 1
    found = defects(results)
    if args.json:
        print(json.dumps({"seed": args.seed, "interval_s": args.interval, "runs": results,
                          "defects": found}, indent=1))
        return 0
    print(HEADER)
    for r in results:
        print(row(r))
        if "error" not in r:
            print(f"    did: {', '.join(f'{k} x{v}' for k, v in list(r['daemon_did'].items())[:6]) or '-'}; "
                  f"nominal scan->done {r['nominal_scan_to_done_s']} s" +
                  (f"; {'; '.join(r['notes'])}" if r["notes"] else ""))
    print(f"defects ({len(found)}):")
    for d in found:
        print(f"  - {d}")
    return 0
