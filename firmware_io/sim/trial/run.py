# One row of the paper's Table 2: the real daemon on the simulated cell, taught once, assembling n products.
"""A trial (`appliance trial --product P --test T -n N`).

The simulated cell (profiles/cell_sim.toml, the trial's seed, pick-failure and drop rates) runs the daemon's
Service exactly as `appliance run` does, on the cell clock at `time_scale` (firmware_io/runtime/clock.py):
the daemon
calibrates (the robot lays targets), the simulated operator teaches the product through the panel with the
test's example (firmware_io/sim/trial/setups.py), the daemon learns the component, runs target practice and
then assembles the n substrates the feeder puts on the belt. Each finished product is scored from the world's
truth (firmware_io/sim/trial/scoring.py: Table 1, every score 0-8) against the intended positions
(trial_setups: the taught layout mapped onto that substrate) and, when an inspection station is given, from an
inspection scan without the truth.

A component that never arrived (the gripper lost it, a late job was skipped, a placement was refused) scores
0; the row's `dropped` counts those the gripper lost (the robot reports a vacuum loss in transit).

A product of several component kinds (D, the sandwich) runs on the sandwich cell (one dispenser per kind,
profiles/cell_sim_sandwich.toml): the daemon learns every kind from its own dispenser, and each placed part is
scored against the target of its own kind only. Its product profile is product_A's with the sandwich's label,
three stages and a measured symmetry (the kinds are the cell's dispensers'). The inspection station scores
one component kind, so a multi-kind row has truth scores only.
"""

from __future__ import annotations

import asyncio
import dataclasses
import heapq
import itertools
import math
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from appliance.calibration.store import CalibrationStore
from appliance.config import examples
from appliance.config.profiles import (
    CellProfile,
    ProductProfile,
    ProductSection,
    StageSection,
    load_cell_profile,
    load_product_profile,
)
from appliance.daemon.pipeline import ProductRecord
from appliance.daemon.service import Service, ServiceOptions
from appliance.errors import ApplianceError
from appliance.inspection.table1 import ScoreResult
from appliance.leds import Indication
from firmware_io.runtime import clock
from firmware_io.sim.plant.cell import FedSubstrate, SimCell
from firmware_io.sim.plant.teach_operator import (
    OperatorError,
    TeachOperator,
    TeachReport,
    truth_in_substrate_scan,
)
from firmware_io.sim.plant.world import PlacedItem, Pose, World, compose_pose, vector_in_frame
from firmware_io.sim.trial.demo_run import wait_indication
from firmware_io.sim.trial.inspection import inspection_summary, missing_count
from firmware_io.sim.trial.pictures import component_crop, product_picture
from firmware_io.sim.trial.scoring import ComponentOutcome, TargetPose, score_assembly
from firmware_io.sim.trial.setups import MULTI_KIND_CELL, PAPER_ROWS, STAGE_KINDS, TrialSetup, make_setup
from firmware_io.sim.trial.supply import SubstrateSupply, finished

log = structlog.get_logger(__name__)

PROFILES_DIR = examples.example_dir()
CELL_PROFILE = "cell_sim.toml"
READY_TIMEOUT_S = 60.0       # scaled seconds
PHASE_TIMEOUT_S = 240.0      # calibration, teaching or target practice longer than this is a failure
LEARN_KIND_S = 120.0         # ... and this much longer for each further component kind the daemon learns
PRODUCT_DONE_U_MM = 1400.0   # a substrate this far past the laser has left the robot's reach
POLL_S = 0.25
MATCH_SCAN_MM = 60.0         # a scan starting this close to a fed substrate's upstream edge is that substrate
ON_SUBSTRATE_MARGIN_MM = 5.0
# The truth a product is scored on is copied (World.snapshot) this far beyond its substrate when scoring
# starts: past every scoring, inspection and picture window around it, which reach a few mm beyond.
SCORING_SNAPSHOT_MARGIN_MM = 100.0
# Seconds between substrates per component: the arm needs about 2.0 s per pick and place from the dispenser
# beside the belt; the rest is room for a pick retry (no vacuum) without a late, skipped job.
FEED_S_PER_COMPONENT = 2.6
# The sandwich cell's cheese and tomato dispensers stand 110 and 220 mm further from the belt than the ham's:
# at 2.6 s per component 13 of 30 jobs of D iii (n 10) came too late, at 3.6 s 7 of 30.
FEED_S_PER_COMPONENT_MULTI_KIND = 3.6
TRIAL_ENCODER_CYCLE_MS = 20
TRIAL_CAMERA_RATE_HZ = 500.0
TRIAL_CAMERA_BATCH = 25
TEACH_TIME_SCALE = 2.0      # the cell's time scale while the operator reads the panel (see _phases)
SAMPLE_PICTURES = 6          # products pictured whole for the report
WORST_CROPS = 12             # components whose crop is kept for the report: the worst so far, by score


class TrialError(ApplianceError):
    """The trial could not run to the end (the message names the phase)."""


@dataclass
class TrialOptions:
    product: str
    test: str
    n: int
    seed: int = 1
    time_scale: float = 1.0
    pick_fail_rate: float = 0.05
    drop_rate: float | None = None    # None: the cell profile's
    interval_s: float | None = None   # None: FEED_S_PER_COMPONENT per component
    pictures: bool = False            # keep pictures for the HTML report
    state_dir: Path | None = None


@dataclass
class Component:
    assembly: int
    index: int
    placed: PlacedItem | None
    target: TargetPose
    score: int
    reason: str
    status: str
    pos_err_mm: float | None
    rot_err_deg: float | None
    picture: Any = None               # trial_report.Picture around the target, when pictures are kept


@dataclass
class Assembly:
    index: int
    fed: FedSubstrate
    record: ProductRecord | None = None
    components: list[Component] = field(default_factory=list)
    done: bool = False
    scoring: asyncio.Task | None = None
    hold: Any = None                  # World.holding() of its items until scoring takes its snapshot
    before: asyncio.Task | None = None  # the inspection's scan of the bare substrate
    inspection: Any = None            # the inspection's InspectionResult
    picture: Any = None               # trial_report.Picture of the product (the first SAMPLE_PICTURES)


@dataclass
class TrialResult:
    summary: dict[str, Any]
    assemblies: list[Assembly]
    taught: Any = None            # the Template, when pictures are kept


def trial_cell(opts: TrialOptions) -> CellProfile:
    name = MULTI_KIND_CELL if opts.product in STAGE_KINDS else CELL_PROFILE
    cell = load_cell_profile(PROFILES_DIR / name)
    sim = dataclasses.replace(cell.sim, seed=opts.seed, pick_fail_rate=opts.pick_fail_rate,
                              drop_rate=cell.sim.drop_rate if opts.drop_rate is None else opts.drop_rate)
    # The trial's cell: the same arm, belt, camera geometry and dispenser as cell_sim.toml, with a cheaper
    # sampling that the algorithms do not notice: the encoder sends its position every 20 ms instead of 2
    # (linear interpolation between 2 mm steps of a belt whose speed varies smoothly over seconds; during a
    # 500 mm/s^2 ramp it is 0.03 mm off), the camera takes 500 profiles per
    # second instead of 1000 (still 2.5 per 0.5 mm row) in batches of 25. Each costs the host CPU per cell
    # second, which is what a time scale multiplies.
    enc = dataclasses.replace(cell.encoder, cycle_ms=TRIAL_ENCODER_CYCLE_MS,
                              stale_periods=max(1, cell.encoder.stale_periods * cell.encoder.cycle_ms
                                                // TRIAL_ENCODER_CYCLE_MS))
    cam = dataclasses.replace(cell.camera, rate_hz=TRIAL_CAMERA_RATE_HZ, batch_size=TRIAL_CAMERA_BATCH)
    return dataclasses.replace(cell, sim=sim, encoder=enc, camera=cam)


def trial_product(setup: TrialSetup) -> ProductProfile:
    if setup.multi_kind:
        base = load_product_profile(PROFILES_DIR / "product_A.toml")
        kinds = setup.stage_kinds
        stages = tuple(StageSection(note=f"{kind} slice" + ("" if k == 0 else f", on the {kinds[k - 1]}"))
                       for k, kind in enumerate(kinds))
        return dataclasses.replace(
            base, product=ProductSection(label=setup.product, description=" on ".join(reversed(kinds)) +
                                         " on bread"),
            component=dataclasses.replace(base.component, count=len(kinds), symmetry="auto"), stages=stages)
    prof = load_product_profile(PROFILES_DIR / f"product_{setup.product}.toml")
    if prof.component.type != setup.component_kind:
        comp = dataclasses.replace(prof.component, type=setup.component_kind,
                                   symmetry=setup.component_symmetry)
        prof = dataclasses.replace(prof, component=comp)
    return prof


def _assign(placed: list[PlacedItem], targets: list[TargetPose],
            kinds: list[str] | None = None) -> list[PlacedItem | None]:
    """Which placed component belongs to which target: the permutation with the least total distance.
    kinds: the item kind each target wants (several kinds): a part goes only to a target of its kind."""
    n = len(targets)
    best: tuple[float, list[PlacedItem | None]] = (math.inf, [None] * n)
    slots = list(placed) + [None] * n
    for perm in itertools.permutations(range(len(slots)), n):
        chosen = [slots[k] for k in perm]
        if len({id(c) for c in chosen if c is not None}) != sum(c is not None for c in chosen):
            continue
        cost = 0.0
        for k, (c, t) in enumerate(zip(chosen, targets, strict=True)):
            if c is not None and kinds is not None and c.item.kind != kinds[k]:
                cost = math.inf
                break
            if c is None:
                cost += 1000.0
            else:
                x, y = c.footprint_centroid_b_mm()
                cost += math.hypot(x - t.x_b_mm, y - t.y_b_mm)
        if cost < best[0]:
            best = (cost, chosen)
    return best[1]


class Trial:
    def __init__(self, opts: TrialOptions, *, on_product: Callable[[Assembly], None] | None = None,
                 on_phase: Callable[[str], None] | None = None, inspection: Any = None) -> None:
        if opts.n < 1:
            raise TrialError(f"-n must be at least 1, got {opts.n}")
        self.opts = opts
        self.setup = make_setup(opts.product, opts.test, opts.seed)
        self.cell = trial_cell(opts)
        self.product = trial_product(self.setup)
        self.state_dir = opts.state_dir or Path(tempfile.mkdtemp(prefix=f"appliance-trial-{opts.product}"
                                                                         f"-{opts.test}-"))
        self.rng = np.random.default_rng([opts.seed, 0x7A1A1])
        self.on_product = on_product or (lambda a: None)
        self.on_phase = on_phase or (lambda s: None)
        self.inspection_factory = None if self.setup.multi_kind else inspection
        self.inspection: Any = None
        self.layout: list[Pose] = []
        self.teach_report: TeachReport | None = None
        self.assemblies: dict[int, Assembly] = {}
        self.unmatched_records = 0
        self.scored_after_leaving = 0  # products whose items had left the belt when scoring began
        self.scoring_wall_s = 0.0  # spent scoring, inspecting and picturing (in threads)
        # The WORST_CROPS worst components so far (a min-heap on badness: the least bad on top), so that a
        # crop is rendered only for a component that enters it, and dropped when it is pushed out.
        self._worst: list[tuple[tuple[int, float], int, Component]] = []
        self._worst_lock = threading.Lock()
        self._worst_seq = itertools.count()
        self.phase_s: dict[str, float] = {}
        self.lag = clock.LoopLagMonitor()
        self._supply: SubstrateSupply | None = None
        self._t_phase = clock.monotonic_s()
        self.phase_cpu_s: dict[str, float] = {}
        self._cpu_phase = time.process_time()

    def _phase(self, name: str) -> None:
        now, cpu = clock.monotonic_s(), time.process_time()
        self.phase_s[name] = round(now - self._t_phase, 1)
        self.phase_cpu_s[name] = round(cpu - self._cpu_phase, 1)
        self._t_phase, self._cpu_phase = now, cpu
        self.on_phase(name)

    # ---- the run ---------------------------------------------------------------------------------------

    async def run(self) -> TrialResult:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        self.lag.start()
        per_component_s = FEED_S_PER_COMPONENT_MULTI_KIND if self.setup.multi_kind else FEED_S_PER_COMPONENT
        interval = self.opts.interval_s or per_component_s * self.product.component.count
        try:
            # The jig's calibration targets come first out of the dispenser only when the cell will calibrate.
            targets = 0 if CalibrationStore(self.state_dir).exists() else self.cell.calibration.targets
            makers = ({"make_components": self.setup.dispenser_makers()} if self.setup.multi_kind
                      else {"make_component": self.setup.component})
            # Substrates are made ahead in a thread (tens of ms each, and their hulls a hundred more): the
            # feeder on the loop takes finished ones.
            supply = SubstrateSupply(self.setup.substrate, self.opts.seed)
            self._supply = supply
            async with SimCell(self.cell, self.product, calibration_targets=targets,
                               make_substrate=supply, nest=self.setup.nest, **makers) as sim:
                svc = Service(self.cell, self.product, sim.endpoints,
                              options=ServiceOptions(state_dir=self.state_dir))
                svc.on_record = lambda r: self._on_record(sim, r)
                task = asyncio.create_task(svc.run(), name="daemon")
                try:
                    await self._phases(sim, svc, task, interval)
                finally:
                    svc.request_stop("trial finished")
                    await task
                summary = self._summary(sim, svc)
                template = svc.templates.load(self.product.product.label)
                summary["taught_errors"] = self.taught_errors(template)
                if not self.opts.pictures:
                    template = None
        finally:
            await self.lag.stop()
            for a in self.assemblies.values():  # products never scored
                if a.hold is not None:
                    a.hold.close()
            if self._supply is not None:
                await asyncio.to_thread(self._supply.close)
        summary.update(wall_s=round(time.perf_counter() - wall0, 1),
                       cpu_s=round(time.process_time() - cpu0, 1), time_scale=self.opts.time_scale,
                       loop_lag=self.lag.summary(), phases_s=self.phase_s,
                       phases_cpu_s=self.phase_cpu_s)
        return TrialResult(summary, [self.assemblies[k] for k in sorted(self.assemblies)], template)

    async def _wait(self, svc: Service, wanted: set[Indication], timeout_s: float, what: str) -> None:
        await wait_indication(svc, wanted, timeout_s, what, TrialError)

    async def _phases(self, sim: SimCell, svc: Service, task: asyncio.Task, interval_s: float) -> None:
        ready = {Indication.IDLE, Indication.ASSEMBLING, Indication.ASSEMBLY_REFUSED}
        await self._wait(svc, ready, READY_TIMEOUT_S + PHASE_TIMEOUT_S, "start-up and calibration")
        self._phase("calibrated")
        if svc.indication is not Indication.IDLE:
            raise TrialError(f"expected to be asked for teaching, the daemon shows {svc.indication.value}")
        # A person reads the panel's blink patterns (a 4 Hz blink against a double flash), whose edges come
        # from the daemon's event loop: at k times real time the loop's few ms of lag last k times as long and
        # blur the patterns. The cell slows to TEACH_TIME_SCALE while the operator is at the panel.
        clock.set_time_scale(min(self.opts.time_scale, TEACH_TIME_SCALE))
        try:
            await self._teach(sim, svc)
        finally:
            clock.set_time_scale(self.opts.time_scale)
        self._phase("taught")
        await self._wait(svc, {Indication.ASSEMBLING, Indication.ASSEMBLY_REFUSED}, PHASE_TIMEOUT_S,
                         "component learning and target practice")
        self._phase("target_practice")
        if svc.indication is Indication.ASSEMBLY_REFUSED:
            raise TrialError(f"assembly refused: {svc.status_text}")
        if self.inspection_factory is not None:
            template = svc.templates.load(self.product.product.label)
            self.inspection = self.inspection_factory(sim.world, template.component, seed=self.opts.seed)
        n = self.opts.n
        sim.feeder.start(interval_s, n)
        deadline = clock.monotonic_s() + n * interval_s + PHASE_TIMEOUT_S
        while True:
            self._update(sim)
            for a in self.assemblies.values():
                for t in (a.before, a.scoring):
                    if t is not None and t.done() and t.exception() is not None:
                        raise TrialError(f"scoring product {a.index}: {t.exception()}") from t.exception()
            if sum(a.done for a in self.assemblies.values()) >= n:
                break
            if task.done() or svc.supervisor.safe_stopped:
                raise TrialError(f"the daemon stopped while assembling: {svc.status_text}")
            if clock.monotonic_s() > deadline:
                done = sum(a.done for a in self.assemblies.values())
                raise TrialError(f"only {done} of {n} products finished in time")
            await asyncio.sleep(POLL_S)
        self._phase("assembled")

    async def _teach(self, sim: SimCell, svc: Service) -> None:
        if sim.panel_node is None:
            raise TrialError("the trial teaches through the panel, and the cell has none")
        # The example is made in a thread (a natural substrate is tens of ms, its truth summaries more).
        sub, comps, layout = await asyncio.to_thread(self._teach_example)
        self.setup.remember_taught(sub)
        self.layout = layout
        op = TeachOperator(sim.world, sim.panel_node, long_press_s=self.cell.panel.long_press_s, rng=self.rng)
        fixtures = [(la.item, (la.u_mm, la.v_mm, la.theta_deg)) for la in sub.layers]
        # The operator waits at the panel while the daemon learns every kind (TEACH_DONE comes after).
        timeout_s = PHASE_TIMEOUT_S + LEARN_KIND_S * (len(self.cell.stations) - 1)
        try:
            report = await op.teach(sub.base, comps, layout=layout, fixtures=fixtures, timeout_s=timeout_s)
        except OperatorError as exc:
            raise TrialError(f"teaching: the operator gave up: {exc} (daemon: {svc.status_text})") from exc
        if report.final is not Indication.TEACH_DONE:
            raise TrialError(f"teaching did not complete ({report.final.value}): {svc.status_text}")
        self.teach_report = report

    def _teach_example(self) -> tuple[Any, list[Any], list[Pose]]:
        sub, comps, layout = self.setup.teach_example(self.rng)
        for item in (sub.base, *(la.item for la in sub.layers), *comps):
            finished(item)
        return sub, comps, layout

    def taught_errors(self, template: Any) -> list[dict[str, float]]:
        """How far each taught placement (the template's stage, in its bare-substrate scan) lies from where
        the operator really put the component, in the substrate's frame: the teaching's own error."""
        x0 = float(template.source.get("substrate_belt_x0_mm", math.nan))
        if self.teach_report is None or not math.isfinite(x0):
            return []
        truth = truth_in_substrate_scan(self.teach_report, x0, self.cell.camera.y_col0_mm)
        ox, oy = template.substrate_origin_mm
        th = self.teach_report.substrate_poses[0][2]
        out = []
        for k, (st, (x, y, _)) in enumerate(zip(template.stages, truth, strict=True), 1):
            du, dv = vector_in_frame(st.x_mm + ox - x, st.y_mm + oy - y, th)
            out.append({"stage": k, "du_mm": round(du, 3), "dv_mm": round(dv, 3)})
        return out

    # ---- following the products ------------------------------------------------------------------------

    def _on_record(self, sim: SimCell, record: ProductRecord) -> None:
        x0 = record.belt_x0_mm
        fed = min(sim.feeder.fed, key=lambda f: abs(f.placed.bbox_b_mm()[0] - x0), default=None)
        if fed is None or abs(fed.placed.bbox_b_mm()[0] - x0) > MATCH_SCAN_MM:
            self.unmatched_records += 1
            return
        a = self.assemblies.setdefault(fed.index, Assembly(fed.index, fed))
        a.record = record

    def _targets(self, fed: FedSubstrate) -> list[TargetPose]:
        sub = fed.placed
        local = self.setup.targets_uv(sub.item, self.layout)
        return [TargetPose(*compose_pose((sub.x_b_mm, sub.y_b_mm, sub.theta_deg), t)) for t in local]

    def _update(self, sim: SimCell) -> None:
        p_now = float(sim.belt.position_mm(clock.now_s()))
        for fed in sim.feeder.fed:
            a = self.assemblies.setdefault(fed.index, Assembly(fed.index, fed))
            if a.done or a.scoring is not None:
                continue
            if a.hold is None:  # the reject gate retires what it diverts: keep the product's rasters
                a.hold = sim.world.holding([fed.placed, *fed.layers])
            if self.inspection is not None and a.before is None:
                # the bare substrate's scan, taken before the robot reaches it (in a thread: CPU)
                a.before = asyncio.get_running_loop().create_task(
                    asyncio.to_thread(self.inspection.scan_before, a.index, fed.parts),
                    name=f"trial-before-{a.index}")
            x0, x1, y0, y1 = fed.placed.bbox_b_mm()
            m = ON_SUBSTRATE_MARGIN_MM
            on_it = [p for p in sim.robot.placed
                     if x0 - m <= p.x_b_mm <= x1 + m and y0 - m <= p.y_b_mm <= y1 + m]
            gone = p_now - x1 > PRODUCT_DONE_U_MM
            a.hold.hold(on_it)
            if len(on_it) < self.product.component.count and not gone:
                continue
            # Truth scoring, the inspection and the pictures take tenths of a second of CPU: off the loop,
            # which paces the plant. They read the product as it is now (a snapshot of the world around
            # it), since the world goes on: a product left incomplete is scored once its upstream edge has
            # passed the arm's last reach, and by then the reject gate may be taking it off the belt from
            # its downstream edge (a salad container is 180 mm long; the gate stands 200 mm further on).
            # Its items already taken off are scored as they lay.
            m = SCORING_SNAPSHOT_MARGIN_MM
            snap = sim.world.snapshot(x0 - m, x1 + m, keep=[fed.placed, *fed.layers, *on_it])
            if snap.kept_gone:
                self.scored_after_leaving += 1
            a.hold.close()
            a.hold = None
            a.scoring = asyncio.get_running_loop().create_task(self._score_later(snap, a, on_it),
                                                               name=f"trial-score-{a.index}")

    async def _score_later(self, world: World, a: Assembly, on_it: list[PlacedItem]) -> None:
        try:
            if a.before is not None:
                await a.before
            await asyncio.to_thread(self._score, world, a, on_it)
        finally:
            world.close()

    def _score(self, world: World, a: Assembly, on_it: list[PlacedItem]) -> None:
        t0 = time.perf_counter()
        try:
            self._score_product(world, a, on_it)
        finally:
            self.scoring_wall_s += time.perf_counter() - t0

    def _score_product(self, world: World, a: Assembly, on_it: list[PlacedItem]) -> None:
        """Score one product on a snapshot of the world around it (World.snapshot)."""
        targets = self._targets(a.fed)
        chosen = _assign(on_it, targets, list(self.setup.stage_items) if self.setup.multi_kind else None)
        outcomes = [ComponentOutcome(c, t) for c, t in zip(chosen, targets, strict=True)]
        scored = score_assembly(world, a.fed.placed, outcomes, neighbours=a.fed.layers)
        like = next((c for c in chosen if c is not None), None)
        for k, (c, t, r) in enumerate(zip(chosen, targets, scored.results, strict=True)):
            if c is None:
                r = ScoreResult.missing("not on the product: the gripper lost it or the job was skipped or "
                                        "refused (see the row's motion counts)")
            comp = Component(a.index, k + 1, c, t, r.score, r.reasons[0] if r.reasons else "", r.status,
                             r.pos_err_mm, r.rot_err_deg)
            if self.opts.pictures and self._enters_worst(comp):
                comp.picture = component_crop(world, f"product {a.index}, component {k + 1}",
                                              a.fed.placed, c, t, like,
                                              caption=f"score {r.score}: {comp.reason}")
            a.components.append(comp)
        if self.opts.pictures and a.index <= SAMPLE_PICTURES:
            a.picture = product_picture(world, f"product {a.index}", a.fed.placed, chosen, targets,
                                        caption="scores " + ", ".join(str(c.score) for c in a.components))
        if self.inspection is not None:
            if a.record is not None and a.record.plan is not None:
                try:
                    a.inspection = self.inspection.inspect(a.index, self._planned_b(a), world=world)
                except ApplianceError as exc:  # counted as not inspected in the row
                    log.warning("trial.inspection_failed", product=a.index, error=str(exc))
            else:
                self.inspection.discard(a.index)  # no plan for this substrate: nothing to inspect against
        a.done = True
        self.on_product(a)

    def _enters_worst(self, comp: Component) -> bool:
        """Whether comp is among the WORST_CROPS worst so far (lowest score, then largest position error; a
        missing one counts as the largest); the one it pushes out loses its crop."""
        err = math.inf if comp.placed is None or comp.pos_err_mm is None else float(comp.pos_err_mm)
        entry = ((-int(comp.score), err), next(self._worst_seq), comp)
        with self._worst_lock:
            if len(self._worst) < WORST_CROPS:
                heapq.heappush(self._worst, entry)
                return True
            if entry[0] <= self._worst[0][0]:
                return False
            heapq.heapreplace(self._worst, entry)[2].picture = None
            return True

    def _planned_b(self, a: Assembly) -> list[Pose]:
        """The appliance's own intended placements for this product, belt frame, in stage order (for the
        inspection; a real line would hand them from the planner to the inspection station)."""
        rec = a.record
        assert rec is not None and rec.plan is not None
        y0 = self.cell.camera.y_col0_mm
        return [(p.x_mm + rec.belt_x0_mm, p.y_mm + y0, p.theta_deg)
                for p in sorted(rec.plan.placements, key=lambda p: p.stage)]

    # ---- the row -------------------------------------------------------------------------------------

    def _summary(self, sim: SimCell, svc: Service) -> dict[str, Any]:
        comps = [c for a in sorted(self.assemblies.values(), key=lambda a: a.index) if a.done
                 for c in a.components]
        placed = [c for c in comps if c.placed is not None]
        pos = [c.pos_err_mm for c in placed if c.pos_err_mm is not None]
        rot = [c.rot_err_deg for c in placed if c.rot_err_deg is not None]
        oriented = self.setup.component_symmetry != 0
        scores = np.bincount([c.score for c in comps], minlength=9).tolist()
        q = svc.motion.finished_stats[-1] if svc.motion.finished_stats else {}
        practice = svc.practice or {}
        cal = svc.calibrations.load().summary() if svc.calibrations.exists() else {}
        done = [a for a in self.assemblies.values() if a.done]
        n_comp = len(comps)
        truth, seen, miss_truth, miss_seen, not_inspected = [], [], 0, 0, 0
        for a in done:
            res = a.inspection
            if res is None or len(res.results) != len(a.components):
                not_inspected += 1
                continue
            truth += [c.score for c in a.components]
            seen += [r.score for r in res.results]
            miss_truth += sum(c.placed is None for c in a.components)
            miss_seen += missing_count(res)
        # Per stage: the mean error vector in the substrate's own frame (u, v) and the scatter about it. A
        # mean far from 0 is systematic (teaching, grasp, calibration); the scatter is per-pick.
        per_stage: dict[int, list[tuple[float, float]]] = {}
        for a in done:
            for comp in a.components:
                if comp.placed is None:
                    continue
                tx, ty = PlacedItem(-1, comp.placed.item, comp.target.x_b_mm, comp.target.y_b_mm,
                                    comp.target.theta_deg).footprint_centroid_b_mm()
                px, py = comp.placed.footprint_centroid_b_mm()
                per_stage.setdefault(comp.index, []).append(
                    vector_in_frame(px - tx, py - ty, a.fed.placed.theta_deg))
        stage_bias = []
        for k in sorted(per_stage):
            e = np.array(per_stage[k])
            m = e.mean(axis=0)
            stage_bias.append({"stage": k, "du_mm": round(float(m[0]), 3), "dv_mm": round(float(m[1]), 3),
                               "scatter_mm": round(float(np.sqrt(((e - m) ** 2).sum(axis=1).mean())), 3)})
        edge: dict[str, int] = {}  # what the planner's edge margin did to this row's placements
        for a in done:
            if a.record is not None and a.record.plan is not None:
                for status, n in a.record.plan.edge_counts().items():
                    edge[status] = edge.get(status, 0) + n
        inspection = None
        if truth:
            inspection = {**inspection_summary(truth, seen, miss_truth, miss_seen),
                          "products_not_inspected": not_inspected}
        return {
            "product": self.opts.product, "test": self.opts.test,
            "assemblies": len(done), "components_per_assembly": self.product.component.count,
            "component": self.setup.component_kind, "component_symmetry": self.setup.component_symmetry,
            "stage_components": list(self.setup.stage_items),
            "pos_err_mean_mm": round(float(np.mean(pos)), 3) if pos else None,
            "pos_err_max_mm": round(float(np.max(pos)), 3) if pos else None,
            "rot_err_mean_deg": round(float(np.mean(rot)), 3) if oriented and rot else None,
            "rot_err_max_deg": round(float(np.max(rot)), 3) if oriented and rot else None,
            "scores": scores,
            "dropped": int(sim.robot.dropped_in_transit),
            "missing": n_comp - len(placed),
            "share_ge_6": round(sum(scores[6:]) / n_comp, 4) if n_comp else None,
            "seed": self.opts.seed, "pick_fail_rate": self.cell.sim.pick_fail_rate,
            "drop_rate": self.cell.sim.drop_rate,
            "motion": dict(q) if isinstance(q, dict) else q,
            "target_practice_mean_mm": practice.get("mean_error_mm"),
            "calibration_rms_mm": cal.get("rms_mm"),
            "unmatched_scans": self.unmatched_records,
            "scored_after_leaving": self.scored_after_leaving,
            "scoring_s": round(self.scoring_wall_s, 1),
            "acquisition": {k: v for k, v in dataclasses.asdict(svc.acq_stats).items() if k != "extra"},
            "camera": {"dropped_profiles": sim.camera.dropped_profiles,
                       "overflow_batches": sim.camera.overflow_batches},
            "encoder_node": {k: sim.encoder_node.stats[k] for k in ("tpdo_sent", "tpdo_realigned")
                             if k in sim.encoder_node.stats},
            # The daemon's encoder driver: a reconnect or reset re-bases the count (exact when the position
            # value continued it, else extrapolated; every placement after an extrapolated one may be off).
            "encoder_driver": {k: svc.acquisition.encoder_stats.get(k, 0) for k in (
                "bringups", "faults_stale", "faults_heartbeat", "faults_node_reset", "faults_rx",
                "reconnects", "rebases", "rebases_continued")},
            # The robot controller's count against the host's (offset readings, changes, resets).
            "count_sync": svc.count_sync.summary(),
            "inspection": inspection,
            "stage_errors_uv": stage_bias,
            "edge_margin": edge,
            "paper": PAPER_ROWS.get((self.opts.product, self.opts.test)),
        }
