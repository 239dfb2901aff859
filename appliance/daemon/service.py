# The appliance service: devices up, kernels warm, READY; calibrate, teach or resume; assemble; stop cleanly.
"""Service: one cell, one active product.

Start-up: warm the Numba kernels (compiled or loaded from the cache) in a worker thread, start the
supervised device tasks (acquisition, motion, panel) and the scan router (planning), the watchdog, then
READY=1 once acquisition and motion are alive. Then the *cell procedure* (a one-shot supervised task):

1. calibration: load it from the state directory; when there is none, run the calibration and target
   practice (appliance.calibration) and store both. Target practice's shots are folded into the learned
   grasp (procedure.refine_grasp) and a second round verifies the refined grasp; that round over the
   product's max_target_practice_error_mm refuses assembly (ASSEMBLY_REFUSED on the LEDs) until
   recalibrated;
2. template: load the active product's template (and the learned grasp) from the state directory; without
   one the cell waits, IDLE, for the operator to teach it with the panel (teachflow.TeachFlow);
3. assembly: every item scan goes through pipeline.Assembler to the motion queue.

Production records: the record store (<state dir>/records.sqlite3, appliance.records) is opened before
anything else starts (a database that cannot be used stops the start in one line) and closed last. Every
item the assembler handles goes to the production log (appliance.records.production) with the template it
was planned with (its file's SHA-256); the motion queue reports each job's outcome there; once all of an
item's jobs have one, its record is written by the store's own thread (faults seen meanwhile: the
supervisor's task failures, what the scan said, parts lost and picked again), and an incomplete product is
logged and counted (``Service.production.stats``). At shutdown, after the motion in hand has finished, the
products still waiting are recorded with what is known.

Scans: one router reads the acquisition's queue; a procedure that waits for a scan (teaching, component
learning, calibration) gets it, otherwise the scan is assembled (or dropped with a log line when the cell is
not assembling).

Recovery without a restart: the belt task (belt_task.BeltTask) resets a drive fault or a trip of the
drive's heartbeat supervision and runs the belt again while assembling (bounded attempts, then a safe stop
naming the error); a restarted robot controller ends the motion run, so the next one homes it; belt that
passed the laser while no acquisition ran is named (acquisition.not_scanned) and diverted at the reject
gate; a jammed button is named and a teaching session it started is cancelled.

Stop (SIGTERM, request_stop): STOPPING=1, no new jobs, the motions in hand finish, devices close, run()
returns 0. A fault the supervisor cannot recover is a SAFE STOP (see supervisor.py); run() then waits for
the stop request and returns 0 as well (systemd's watchdog, no longer fed, restarts the service), unless
exit_on_safe_stop asks for exit status 3 at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from appliance.calibration.store import CalibrationStore
from appliance.config.profiles import DEFAULT_KIND, CellProfile, ProductProfile
from appliance.daemon import warmup
from appliance.daemon.belt_task import BELT_STARTUP_WITHIN_S, BeltTask
from appliance.daemon.device_tasks import (
    AcquisitionTask,
    BeltTracker,
    DeviceTimeouts,
    MotionTask,
    PanelTask,
)
from appliance.daemon.devices import DeviceFactory, Endpoints
from appliance.daemon.pipeline import MIN_SPEED_MM_S, Assembler, ProductRecord, learned_component
from appliance.daemon.sdnotify import Notifier
from appliance.daemon.supervisor import DaemonError, Fault, SafeStopRequest, Supervisor
from appliance.errors import ApplianceError, TemplateError
from appliance.frames import ComponentGrasp, Frames
from appliance.imaging.acquisition import AcquisitionStats
from appliance.leds import Indication, safe_stop_for
from appliance.motion.count_sync import CountSync
from appliance.motion.jobs import deadline_s
from appliance.records.model import ProductEntry, RecordsError, file_sha256
from appliance.records.production import ProductionLog, TemplateInfo
from appliance.records.store import RecordSettings, RecordStore
from appliance.scanfile import Scan
from appliance.teaching.store import TemplateStore
from appliance.teaching.template import Template
from firmware_io.encoder.base import EncoderSample
from firmware_io.errors import DeviceError
from firmware_io.panel.dio_frames import AUX_REJECT_GATE_BIT
from firmware_io.runtime import clock
from firmware_io.runtime.atomic import atomic_write
from firmware_io.runtime.tasks import wait_within

if TYPE_CHECKING:
    from appliance.daemon.plant_link import PlantLink

log = structlog.get_logger(__name__)

SCAN_QUEUE_MAXSIZE = 8  # item scans waiting for the router (acquisition drops beyond, logged)
READY_TIMEOUT_S = 20.0  # devices must be alive this long after start, or start-up fails
GRASP_FILE = "grasp_{label}.json"
PRACTICE_FILE = "target_practice.json"
PROCEDURE_SCAN_WAIT_S = 3600.0  # procedures bound their own waits; a scan wait never times out by itself
REACH_SLACK_MM = 30.0  # calibration targets stay this far inside the planning reach
TARGET_U_MM = (200.0, 900.0)  # calibration targets this far downstream of the laser: across the placing area
TARGET_V_SPREAD_MM = 60.0  # ... zig-zag this far either side of the belt centre line
# Target practice shots: (u mm downstream of the laser, v offset from the belt centre mm, turn deg)
PRACTICE_SHOTS = ((250.0, -40.0, 0.0), (550.0, 40.0, 45.0), (850.0, 0.0, 90.0))
REJECT_MARGIN_MM = 20.0  # the reject gate is out this much longer than the product each side (its stroke)
EXIT_OK = 0
EXIT_SAFE_STOP = 3


@dataclass(frozen=True)
class RejectGateOutput:
    """The reject gate downstream of the arm: where its line is (u mm downstream of the laser, the
    conveyor frame) and the output that swings its arm out (True) and back (False)."""

    u_mm: float
    set_output: Callable[[bool], None]
    margin_mm: float = REJECT_MARGIN_MM  # out this far before the product's leading edge, back after its tail


@dataclass
class ServiceOptions:
    state_dir: Path | None = None  # overrides [cell] state_dir
    timeouts: DeviceTimeouts = field(default_factory=DeviceTimeouts)
    supervisor_cls: type[Supervisor] = Supervisor
    exit_on_safe_stop: bool = False
    teach_scan_timeout_s: float | None = None  # overrides teachflow.SCAN_TIMEOUT_S
    reject_gate: RejectGateOutput | None = None  # incomplete products are diverted there (None: none)


class Service:
    def __init__(self, cell: CellProfile, product: ProductProfile, endpoints: Endpoints | None = None, *,
                 notifier: Notifier | None = None, options: ServiceOptions | None = None) -> None:
        self.cell = cell
        self.product = product
        self.options = options or ServiceOptions()
        if self.options.reject_gate is None and cell.reject_gate.enabled and cell.panel.backend != "none":
            g = cell.reject_gate
            self.options.reject_gate = RejectGateOutput(g.u_mm, self._panel_reject_gate, g.margin_mm)
        self.state_dir = self.options.state_dir or cell.state_path
        self.devices = DeviceFactory(cell, endpoints)
        self.notifier = notifier or Notifier({})
        self.supervisor = self.options.supervisor_cls(on_safe_stop=self._on_safe_stop)
        self.heartbeats = self.supervisor.heartbeats
        self.tracker = BeltTracker(cell.encoder.ticks_per_mm)
        self.scans: asyncio.Queue[Scan] = asyncio.Queue(SCAN_QUEUE_MAXSIZE)
        self.acq_stats = AcquisitionStats()
        self.templates = TemplateStore(self.state_dir)
        self.calibrations = CalibrationStore(self.state_dir)
        self.practice: dict[str, Any] | None = None  # target practice summary (stored)
        self.nominal: Frames = Frames.from_mount(cell.robot.mount_x_mm, cell.robot.mount_y_mm,
                                                cell.robot.mount_yaw_deg, y_col0_mm=cell.camera.y_col0_mm,
                                                 ticks_per_mm=cell.encoder.ticks_per_mm)
        self.frames: Frames = self.nominal
        self.calibrated = False
        self.grasp: ComponentGrasp | None = None  # the first dispenser's kind's: target practice's
        self.grasps: dict[str, ComponentGrasp] = {}  # every kind's, the first one's included
        self.template: Template | None = None
        self.assembler: Assembler | None = None
        self.acquisition = AcquisitionTask(self.devices, self.scans, self.heartbeats, self.tracker,
                                           timeouts=self.options.timeouts, stats=self.acq_stats)
        # The robot controller's count against the host's; reset when the host's count is re-based by
        # extrapolation or a new encoder driver (acquisition run) starts counting.
        self.count_sync = CountSync(self.tracker.count_at, ticks_per_mm=cell.encoder.ticks_per_mm,
                                    host_rebases=lambda: self.acquisition.encoder_stats.get("rebases", 0),
                                    host_epoch=lambda: self.acquisition.runs,
                                    host_rebase_count=lambda: self.acquisition.last_extrapolated_count)
        self.acquisition.on_not_scanned = self._not_scanned
        self.motion = MotionTask(self.devices, self.heartbeats, lambda: self.frames,
                                 timeouts=self.options.timeouts, grasp=lambda: self.grasp,
                                 grasps=lambda: self.grasps, count_sync=self.count_sync)
        self.panel = PanelTask(self.devices, self.heartbeats, lambda: self.indication) \
            if self.devices.has_panel else None
        if self.panel is not None:
            self.panel.on_stuck = self._button_stuck
        self.indication = Indication.STARTING
        self.status_text = "starting"
        self.assembling = asyncio.Event()
        self.belt = BeltTask(self.devices, cell.belt.speed_mm_s, wanted=self.assembling.is_set,
                             on_fault=self._recovered_fault("belt"))
        self._scan_waiters: list[asyncio.Future[Scan]] = []
        self.on_record: Callable[[ProductRecord], None] | None = None  # progress hook (the demo's lines)
        self.ready_s: float | None = None  # start -> READY
        self.t_start_s = clock.monotonic_s()
        self.teachflow: Any = None
        self.records: RecordStore | None = None  # open while run() runs
        self._gate_open = 0  # incomplete products at the reject gate now
        self._gate_pending = 0  # scheduled, not yet past it
        self.diverted = 0  # incomplete products the reject gate was out for
        self.production = ProductionLog(sink=self._write_record, faults_between=self._faults_between,
                                        on_incomplete=self._incomplete, clock=clock.now_s)
        # The plant network (PackML over OPC UA) when [opcua] is enabled; imported only then (asyncua).
        self.plant_link: PlantLink | None = None
        self._teaching_sessions = itertools.count(1)
        if cell.opcua.enabled:
            from appliance.daemon.plant_link import PlantLink

            self.plant_link = PlantLink(self)

    # ---- state shown to the operator ------------------------------------------------------------------

    def show(self, indication: Indication, text: str) -> None:
        if self.supervisor.safe_stopped and not indication.value.startswith("safe_stop"):
            return  # the fault stays on the panel
        changed = indication is not self.indication or text != self.status_text
        self.indication, self.status_text = indication, text
        if self.panel is not None:
            self.panel.show(indication)
        if self.plant_link is not None:
            self.plant_link.poke()
        self.notifier.status(text)
        if changed:
            log.info("daemon.state", indication=indication.value, status=text)

    async def _on_safe_stop(self, fault: Fault) -> None:
        """No motion: the queue stops (nothing more goes to the robot), the fault shows on the LEDs."""
        self.assembling.clear()
        queue = self.motion.queue
        if queue is not None:
            with contextlib.suppress(Exception):
                await queue.stop(finish_current=False)
        conveyor = self.devices.conveyor
        if conveyor is not None:
            with contextlib.suppress(Exception):
                await conveyor.stop()
        self.show(safe_stop_for(fault.kind), f"SAFE STOP: {fault.source}: {fault.message}")

    # ---- scans ----------------------------------------------------------------------------------------

    async def next_scan(self, timeout_s: float) -> Scan:
        """The next item scan completed after this call (for procedures); TimeoutError after timeout_s."""
        fut: asyncio.Future[Scan] = asyncio.get_running_loop().create_future()
        self._scan_waiters.append(fut)
        try:
            return await wait_within(fut, timeout_s)
        finally:
            with contextlib.suppress(ValueError):
                self._scan_waiters.remove(fut)

    async def _route_scans(self) -> None:
        while True:
            scan = await self.scans.get()
            waiters = [w for w in self._scan_waiters if not w.done()]
            if waiters:
                waiters[0].set_result(scan)
                continue
            if self.assembling.is_set() and self.assembler is not None:
                queue = self.motion.queue
                if queue is not None:  # a new motion run has a new queue: every queue gets the hook
                    queue.on_outcome = self.production.job_outcome
                record = await self.assembler.handle(scan, queue)
                if self.on_record is not None:
                    self.on_record(record)
                continue
            log.info("daemon.scan_ignored", reason=f"not assembling ({self.indication.value})",
                     belt_x0_mm=scan.meta.get("belt_x0_mm"))

    # ---- state directory ------------------------------------------------------------------------------

    @property
    def kinds(self) -> tuple[str, ...]:
        """The component kinds this cell teaches and assembles: one per dispenser, in PICK order."""
        return tuple(d.kind for d in self.cell.stations)

    def grasp_path(self, kind: str = DEFAULT_KIND) -> Path:
        """grasp_{label}.json for the lone dispenser's kind, grasp_{label}.{kind}.json for any other."""
        name = GRASP_FILE.format(label=self.product.label)
        if kind != DEFAULT_KIND:
            name = name.removesuffix(".json") + f".{kind}.json"
        return self.state_dir / name

    def save_grasp(self, grasp: ComponentGrasp, kind: str | None = None) -> None:
        kind = kind or self.kinds[0]
        data = json.dumps(grasp.to_json(), indent=1).encode() + b"\n"
        atomic_write(self.grasp_path(kind), lambda fh: fh.write(data))
        self.grasps[kind] = grasp
        if kind == self.kinds[0]:
            self.grasp = grasp

    def load_grasp(self, kind: str | None = None) -> ComponentGrasp | None:
        path = self.grasp_path(kind or self.kinds[0])
        if not path.exists():
            return None
        try:
            return ComponentGrasp.from_json(json.loads(path.read_text()))
        except (ValueError, KeyError, TypeError, ApplianceError) as exc:
            raise TemplateError(f"{path}: unusable grasp: {exc}") from exc

    def load_calibration(self) -> bool:
        if not self.calibrations.exists():
            return False
        cal = self.calibrations.load()
        self.frames = cal.frames
        self.calibrated = True
        log.info("daemon.calibration_loaded", path=str(self.calibrations.path), **cal.summary())
        return True

    def load_template(self) -> bool:
        if not self.templates.exists(self.product.label):
            return False
        template = self.templates.load(self.product.label)
        grasps = {kind: self.load_grasp(kind) for kind in self.kinds}
        missing = [kind for kind, g in grasps.items() if g is None]
        if missing:
            log.warning("daemon.template_without_grasp", product=self.product.label, kinds=missing,
                        reason="no learned grasp stored; teach again to learn the component")
            return False
        self.template, self.grasps = template, {k: g for k, g in grasps.items() if g is not None}
        self.grasp = self.grasps[self.kinds[0]]
        self.motion.replace_frames()
        log.info("daemon.template_loaded", product=self.product.label, stages=len(template.stages),
                 path=str(self.templates.path_for(self.product.label)))
        return True

    # ---- the cell procedure ---------------------------------------------------------------------------

    def latest_sample(self) -> EncoderSample | None:
        latest = self.tracker.latest
        return None if latest is None else EncoderSample(*latest)

    async def procedure_scan(self) -> Scan:
        """The next scan for a cell procedure (calibration, target practice, component learning)."""
        return await self.next_scan(PROCEDURE_SCAN_WAIT_S)

    def robot_and_conveyor(self, what: str) -> tuple[Any, Any]:
        """The robot (in the host's counts) and the conveyor drive for the procedure ``what``, None for a
        station without a drive of its own (a line's downstream station): the procedures then work on the
        belt as another station drives it forward, or refuse with the reason. A safe stop without a robot."""
        link, conveyor = self.motion.robot, self.devices.conveyor
        if link is None:
            raise SafeStopRequest(f"{what}: the robot link is not up", kind="robot")
        return link, conveyor

    async def belt_forward(self) -> None:
        """The production speed, with bounded attempts (BeltTask.forward): a command lost under load is
        retried, a drive fault reset; BeltStartError (a safe stop naming the error) when that fails."""
        await self.belt.forward()

    def calibration_targets_robot(self) -> list[tuple[float, float, float]]:
        """cell [calibration] targets poses (x_mm, y_mm, tool yaw deg) over the belt near the laser, zig-zag
        across it, in reach (through the nominal mount: the fit then measures the true transform); about
        half at tool yaw 180 so the fit also measures the target's offset on the tool
        (procedure.target_tool_yaws)."""
        from appliance.calibration import procedure  # only a first start calibrates

        n = self.cell.calibration.targets
        centre_v = -self.cell.camera.y_col0_mm
        r = self.cell.robot
        r_lo, r_hi = r.reach_min_mm + REACH_SLACK_MM, r.reach_max_mm - REACH_SLACK_MM
        out = []
        for k in range(n):
            u = TARGET_U_MM[0] + (TARGET_U_MM[1] - TARGET_U_MM[0]) * k / max(1, n - 1)
            for dv in ((TARGET_V_SPREAD_MM if k % 2 else -TARGET_V_SPREAD_MM), 0.0):
                x, y = self.nominal.conveyor_to_robot(u, centre_v + dv)
                if r_lo <= (x * x + y * y) ** 0.5 <= r_hi:
                    out.append((float(x), float(y)))
                    break
        if len(out) < 3:
            raise SafeStopRequest("calibration: fewer than 3 target points are within the robot's reach over "
                                  "the belt (check [robot] mount and reach)", kind="calibration")
        try:
            yaws = procedure.target_tool_yaws(out)
        except ApplianceError as exc:
            raise SafeStopRequest(str(exc), kind="calibration") from exc
        return [(x, y, yaw) for (x, y), yaw in zip(out, yaws, strict=True)]

    async def _run_calibration(self) -> None:
        from appliance.calibration import procedure  # only a first start calibrates

        link, conveyor = self.robot_and_conveyor("calibration")
        self.show(Indication.CALIBRATING, "calibrating: the robot lays targets on the belt")
        try:
            cal = await procedure.calibrate(
                link, conveyor, self.procedure_scan, targets_robot_xy=self.calibration_targets_robot(),
                latest_sample=self.latest_sample, ticks_per_mm=self.cell.encoder.ticks_per_mm,
                guess=self.nominal,
                rearm_scanner=self.acquisition.rearm, max_residual_mm=self.cell.calibration.max_residual_mm)
        except ApplianceError as exc:
            raise SafeStopRequest(f"calibration failed: {exc}", kind="calibration") from exc
        self.calibrations.save(cal)
        self.frames = cal.frames
        self.calibrated = True
        self.practice = None  # a new calibration needs new target practice
        with contextlib.suppress(FileNotFoundError):
            self.practice_path().unlink()
        log.info("daemon.calibrated", path=str(self.calibrations.path), **cal.summary())

    def practice_path(self) -> Path:
        return self.state_dir / PRACTICE_FILE

    def load_practice(self) -> dict[str, Any] | None:
        path = self.practice_path()
        if not path.exists():
            return None
        try:
            doc = json.loads(path.read_text())
            float(doc["mean_error_mm"])
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("daemon.practice_unreadable", path=str(path), error=str(exc))
            return None
        return doc

    def practice_shots(self) -> list[tuple[float, float, float]]:
        centre_v = -self.cell.camera.y_col0_mm
        return [(*self.frames.conveyor_to_robot(u, centre_v + dv), th) for u, dv, th in PRACTICE_SHOTS]

    async def _practice_round(self, procedure: Any, link: Any, conveyor: Any) -> Any:
        assert self.template is not None and self.grasp is not None
        try:
            return await procedure.target_practice(
                link, conveyor, self.procedure_scan, self.calibrations.load(),
                learned_component(self.template, self.kinds[0]), self.grasp, latest_sample=self.latest_sample,
                shots=self.practice_shots(),
                rearm_scanner=self.acquisition.rearm)
        except ApplianceError as exc:
            raise SafeStopRequest(f"target practice failed: {exc}", kind="target_practice") from exc

    async def _run_practice(self) -> None:
        """Target practice; its shots (more picks with known poses and measured results) are folded into
        the grasp's running mean, and a second round with new picks verifies the refined grasp: that second
        round is the report assembly is judged by (the folded shots no longer test the grasp)."""
        from appliance.calibration import procedure

        assert self.template is not None and self.grasp is not None
        link, conveyor = self.robot_and_conveyor("target practice")
        self.assembling.clear()
        self.show(Indication.TARGET_PRACTICE, "target practice: robot -> scanner -> robot")
        refined_info: dict[str, Any] | None = None
        first: Any = None
        try:
            report = await self._practice_round(procedure, link, conveyor)
            refined, info = procedure.refine_grasp(self.frames, self.grasp, report)
            if info["folded"]:
                first, refined_info = report, info
                self.save_grasp(refined)
                self.motion.replace_frames()
                log.info("daemon.grasp_refined", first_practice=report.summary(), **info)
                self.show(Indication.TARGET_PRACTICE, "target practice: verifying the refined grasp")
                # target_practice clears the belt of the first round's shots itself
                report = await self._practice_round(procedure, link, conveyor)
        finally:
            await self.belt_forward()
        self.practice = {**report.summary(), "product": self.product.label, "t_unix_s": clock.now_s(),
                         "grasp": self.grasp.spread_summary()}
        if first is not None:
            self.practice["before_refinement"] = first.summary()
            self.practice["refinement"] = refined_info
        data = json.dumps(self.practice, indent=1).encode() + b"\n"
        atomic_write(self.practice_path(), lambda fh: fh.write(data))

    def start_or_refuse(self) -> None:
        # The mean over the shots: the chain's systematic error. Single shots also scatter with the dispenser
        # presentation (about 1.5 mm per axis in the simulated cell), which no calibration can remove.
        limit = self.product.tolerances.max_target_practice_error_mm
        if self.practice is not None and self.practice["mean_error_mm"] > limit:
            self.assembling.clear()
            self.show(Indication.ASSEMBLY_REFUSED, f"assembly refused: target practice missed by "
                      f"{self.practice['mean_error_mm']:.2f} mm on average (limit {limit:g} mm); recalibrate")
            log.error("daemon.assembly_refused", mean_error_mm=self.practice["mean_error_mm"],
                      max_error_mm=self.practice["max_error_mm"], limit_mm=limit)
            return
        self.start_assembly()

    async def _cell_procedure(self) -> None:
        await self.motion.ready.wait()
        if not self.load_calibration():
            await self._run_calibration()
        await self.motion.configure_belt()
        self.motion.replace_frames()
        await self.belt.forward("start-up", within_s=BELT_STARTUP_WITHIN_S)
        self.practice = self.load_practice()
        if self.load_template():
            if self.practice is None:
                await self._run_practice()
            self.start_or_refuse()
        else:
            self.show(Indication.IDLE, f"no template for product {self.product.label}: hold TEACH to teach")
        await self._teach_loop()

    def start_assembly(self) -> None:
        assert self.template is not None
        self.assembler = Assembler(self.cell, self.product, self.template, self.frames, self.tracker,
                                   rebase_count=lambda: self.acquisition.last_extrapolated_count)
        info = self.template_info()
        self.assembler.on_handled = lambda record: self.production.item_handled(record, info)
        self.assembling.set()
        self.show(Indication.ASSEMBLING, f"assembling {self.product.label}")

    async def _teach_loop(self) -> None:
        """Teaching through the panel whenever the operator holds TEACH (forever; returns without a panel)."""
        if self.panel is None:
            return
        from appliance.daemon.teaching import make_teachflow  # teaching is only needed with a panel

        self.teachflow = make_teachflow(self)
        await self.teachflow.run()

    @property
    def teach_scan_timeout_s(self) -> float | None:
        return self.options.teach_scan_timeout_s

    def _button_stuck(self, button: Any, held_s: float) -> None:
        """A jammed button (PanelTask named it): a teaching session its long press started is cancelled,
        so the flow goes idle and assembly of the old template resumes."""
        self.supervisor.record_fault(Fault("panel", "button_stuck", f"{getattr(button, 'name', button)} held "
                                           f"{held_s:.1f} s", clock.now_s()))
        if self.teachflow is not None:
            self.teachflow.cancel(f"the {getattr(button, 'name', button)} button is stuck (held "
                                  f"{held_s:.1f} s)")

    def teaching_started(self) -> None:
        self.assembling.clear()

    def teaching_finished(self, template: Template, grasps: Mapping[str, ComponentGrasp]) -> None:
        """The teach flow saved ``template`` and is idle again: keep the grasps, run target practice and
        assemble (teaching_done), supervised, off the flow's own task."""
        self.supervisor.add(f"after-teaching-{next(self._teaching_sessions)}",
                            lambda: self.teaching_done(template, grasps), device=False)

    def teaching_idle(self) -> None:
        """The teach flow is idle again without a new template (cancelled, failed, or nothing started):
        the daemon's own state shows, and assembly of the old template resumes unless a commander holds or
        stopped the cell."""
        if self.template is None:
            self.show(Indication.IDLE, f"no template for product {self.product.label}: hold TEACH")
        elif self.practice is not None and not self.assembling.is_set():
            link = self.plant_link
            if link is not None and not link.daemon_resumes():
                link.show_waiting()  # it resumes on the commander's command
            else:
                self.start_or_refuse()  # back to the old template

    async def teaching_done(self, template: Template,
                            grasp: ComponentGrasp | Mapping[str, ComponentGrasp]) -> None:
        """A template was saved: keep the grasp (every kind's) beside it, run target practice (with the first
        dispenser's kind), then assemble (or refuse)."""
        self.template = template
        grasps = {self.kinds[0]: grasp} if isinstance(grasp, ComponentGrasp) else dict(grasp)
        for kind, g in grasps.items():
            self.save_grasp(g, kind)
        self.motion.replace_frames()
        await self._run_practice()
        if self.plant_link is None or self.plant_link.daemon_resumes():
            self.start_or_refuse()

    # ---- production records ---------------------------------------------------------------------------

    def template_info(self) -> TemplateInfo:
        """The active template as its records name it: label, the stored file's SHA-256, stage kinds."""
        assert self.template is not None
        path = self.templates.path_for(self.product.label)
        try:
            sha = file_sha256(path)
        except OSError as exc:
            raise SafeStopRequest(f"the template {path} cannot be read for its checksum: {exc}",
                                  kind="template") from exc
        return TemplateInfo(self.product.label, sha, tuple(s.component for s in self.template.stages))

    def record_settings(self) -> RecordSettings:
        r = self.cell.records
        return RecordSettings(max_products=r.max_products, max_bytes=r.max_bytes, queue_max=r.queue_max)

    async def open_records(self) -> None:
        try:
            self.records = await RecordStore.open_async(self.state_dir, self.record_settings())
        except RecordsError as exc:
            raise DaemonError(f"production records: {exc}") from exc

    def _write_record(self, entry: ProductEntry) -> bool:
        if self.records is None:
            log.error("records.not_open", item=entry.item_index, record=entry.to_json())
            return False
        return self.records.submit(entry)

    def _recovered_fault(self, source: str) -> Callable[[str, str], None]:
        """A hook that keeps a fault a task recovers from by itself in the supervisor's history (the
        product records of the products it touched name it)."""
        def record(kind: str, message: str) -> None:
            self.supervisor.record_fault(Fault(source, kind, message, clock.now_s()))

        return record

    def _faults_between(self, t0_s: float, t1_s: float) -> list[str]:
        return [f"{f.source}: {f.kind}: {f.message}" for f in self.supervisor.faults if t0_s <= f.t_s <= t1_s]

    def _incomplete(self, entry: ProductEntry, record: Any) -> None:
        """An incomplete product (logged and counted by the production log, marked in its record): the
        reject gate, where the cell has one, is out while the product's span passes its line."""
        self._divert(record.belt_x0_mm, record.belt_x0_mm + record.length_mm, entry.incomplete_reason,
                     item=entry.item_index)

    def _not_scanned(self, from_mm: float, to_mm: float, reason: str) -> None:
        """Belt that passed the laser while no acquisition ran (AcquisitionTask logged and counted it):
        whatever lay there goes to the reject gate, and the fault goes to the product records."""
        self.supervisor.record_fault(Fault("acquisition", "not_scanned",
                                           f"belt {from_mm:.0f}..{to_mm:.0f} mm not scanned: {reason}",
                                           clock.now_s()))
        self._divert(from_mm, to_mm, f"not scanned: {reason}", item=None)

    def _divert(self, lead_x_mm: float, tail_x_mm: float, reason: str, *, item: int | None) -> None:
        """The reject gate, where the cell has one, out while the belt span [lead, tail] (belt mm) passes its
        line (times from the belt tracker, as the jobs' deadlines are)."""
        gate = self.options.reject_gate
        if gate is None:
            return
        span = {"item": item} if item is not None else {"from_mm": round(lead_x_mm, 1),
                                                        "to_mm": round(tail_x_mm, 1)}
        latest = self.tracker.latest
        speed = self.tracker.speed_mm_s()
        if latest is None or speed < MIN_SPEED_MM_S:
            speed = self.cell.belt.speed_mm_s
        if latest is None:
            log.error("production.not_diverted", **span, reason="no encoder position")
            return
        t_count_s, count = latest

        def at_gate_s(x_belt_mm: float, u_mm: float) -> float:
            return deadline_s(self.frames, x_belt_mm, count=count, t_count_s=t_count_s, speed_mm_s=speed,
                              u_max_mm=u_mm)

        t_on_s = at_gate_s(lead_x_mm, gate.u_mm - gate.margin_mm)
        t_off_s = at_gate_s(tail_x_mm, gate.u_mm + gate.margin_mm)
        now = clock.now_s()
        if t_off_s <= now:
            log.error("production.not_diverted", **span, reason=reason,
                      note=f"it passed the reject gate {now - t_off_s:.1f} s before its outcome was known; "
                           "it is marked in its record only" if item is not None else
                           f"it passed the reject gate {now - t_off_s:.1f} s before the outage was known")
            return
        loop = asyncio.get_running_loop()
        loop.call_later(max(0.0, t_on_s - now), self._gate, gate, +1)
        loop.call_later(t_off_s - now, self._gate, gate, -1)
        self._gate_pending += 1
        log.warning("production.divert", **span, in_s=round(max(0.0, t_on_s - now), 2),
                    for_s=round(t_off_s - max(t_on_s, now), 2), reason=reason)

    def _panel_reject_gate(self, out: bool) -> None:
        """The cell profile's reject gate: the panel node's auxiliary output AUX_REJECT_GATE_BIT."""
        driver = None if self.panel is None else self.panel.driver
        if driver is None:
            raise DeviceError("the panel is not running: the reject gate cannot be switched")
        driver.set_aux(AUX_REJECT_GATE_BIT, out)

    def _gate(self, gate: RejectGateOutput, change: int) -> None:
        """Out while any incomplete product is at the gate (windows of neighbours may overlap)."""
        self._gate_open += change
        if change < 0:
            self._gate_pending -= 1
            self.diverted += 1
        try:
            gate.set_output(self._gate_open > 0)
        except Exception as exc:  # the output's driver: the product is still marked in its record
            log.error("production.reject_gate_failed", error=repr(exc))

    async def _close_records(self) -> None:
        self.production.finish_all("the daemon stopped before its jobs' outcomes were known")
        store, self.records = self.records, None
        if store is not None:
            await store.aclose()

    # ---- run ------------------------------------------------------------------------------------------

    def request_stop(self, reason: str = "") -> None:
        self.supervisor.request_stop(reason)

    async def run(self) -> int:
        await self.open_records()
        try:
            if self.plant_link is not None:
                await self.plant_link.start()  # an unusable port or users file: one line, before any device
            return await self._run()
        finally:
            await self._close_records()

    async def _run(self) -> int:
        sup = self.supervisor
        self.show(Indication.STARTING, "starting: compiling kernels")
        timings = await asyncio.to_thread(warmup.warm_up)
        log.info("daemon.kernels_ready", numba_cache_dir=warmup.numba_cache_dir() or "(next to the sources)",
                 **timings)
        if self.panel is not None:
            sup.add("panel", self.panel.run, device=True, keep_in_safe_stop=True)
        sup.add("acquisition", self.acquisition.run, device=True)
        sup.add("motion", self.motion.run, device=True)
        sup.add("planning", self._route_scans, device=False)
        if self.devices.conveyor is not None:
            sup.add("belt", self.belt.run, device=False)
        sup.spawn(sup.run_watchdog(self.notifier, ("acquisition", "motion")), "watchdog")
        stop = asyncio.ensure_future(sup.wait_stop_requested())
        safe = asyncio.ensure_future(sup.wait_safe_stop())
        try:
            alive = asyncio.ensure_future(self._wait_alive())
            await asyncio.wait({alive, stop, safe}, timeout=READY_TIMEOUT_S,
                               return_when=asyncio.FIRST_COMPLETED)
            if not alive.done():
                alive.cancel()
                if not (stop.done() or safe.done()):
                    stale = sup.heartbeats.stale(("acquisition", "motion"))
                    await sup.safe_stop(Fault("daemon", "start", f"devices not alive within "
                                              f"{READY_TIMEOUT_S} s (stale: {stale})", clock.now_s()))
            else:
                self.ready_s = clock.monotonic_s() - self.t_start_s
                self.notifier.ready(status=self.status_text)
                log.info("daemon.ready", start_to_ready_s=round(self.ready_s, 3))
                sup.add("cell", self._cell_procedure, device=False)
            await asyncio.wait({stop, safe}, return_when=asyncio.FIRST_COMPLETED)
            if safe.done() and not stop.done():
                if self.options.exit_on_safe_stop:
                    return await self._shutdown(EXIT_SAFE_STOP)
                await stop
            return await self._shutdown(EXIT_OK)
        finally:
            for f in (stop, safe):
                f.cancel()

    async def _wait_alive(self) -> None:
        while not (self.heartbeats.fresh(("acquisition", "motion")) and self.motion.ready.is_set()):
            await asyncio.sleep(0.05)

    async def _shutdown(self, code: int) -> int:
        self.assembling.clear()
        if not self.supervisor.safe_stopped:
            self.show(Indication.STOPPING, "stopping: finishing the motion in hand")
        self.notifier.stopping(self.status_text)
        await self.supervisor.cancel_task("cell")  # teaching or calibration stop where they are
        if self.teachflow is not None:
            with contextlib.suppress(Exception):
                await self.teachflow.aclose()
        await self.motion.finish()  # the motions already on the controller finish; nothing new is sent
        await self._close_records()  # every job has its outcome now
        conveyor = self.devices.conveyor
        if conveyor is not None:
            with contextlib.suppress(Exception):
                await conveyor.stop()
            with contextlib.suppress(Exception):
                await conveyor.close()  # a CAN drive releases its bus
        await self.supervisor.close()
        if self.plant_link is not None:
            await self.plant_link.stop()
        log.info("daemon.stopped", exit_code=code, reason=self.supervisor.stop_reason,
                 motion=self.motion.finished_stats[-1] if self.motion.finished_stats else None,
                 items_out=self.acq_stats.items_out, items_dropped=self.acq_stats.items_dropped,
                 production=self.production.stats.as_dict())
        return code


def check_products(products: Mapping[str, ProductProfile], label: str) -> ProductProfile:
    try:
        return products[label]
    except KeyError:
        raise DaemonError(f"unknown product {label!r}; the cell's product profiles are: "
                          f"{', '.join(sorted(products)) or 'none'}") from None
