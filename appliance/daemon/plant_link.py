# The daemon on the plant network: its PackML machine, the OPC UA server, what each command does to the cell.
"""PlantLink: the cell as one PackML unit for the line's SCADA/MES (cell profile [opcua]).

One PackMLMachine is commanded by the OPC UA server (appliance.plant_io.opcua_server), by the panel's buttons
(teaching.py passes the presses the teach flow does not take) and by the daemon itself (source "daemon"),
which walks the machine through the states its own procedures reach. A disabled [opcua] table builds no
link (`PlantLink.for_service` returns None) and the daemon behaves as without one.

The daemon's states as PackML states:

    starting, calibrating, target practice at start-up   Resetting (the daemon's own Reset from Stopped)
    ready without a template, or not yet started          Idle      (Start refused with the reason)
    assembling                                            Execute   (Starting, Unholding on the way in)
    teaching, entered from Execute                        Held      (the panel's long TEACH is a Hold)
    a commander's Hold / Stop                             Holding / Stopping until the motion in hand is
                                                          done, then Held / Stopped
    safe stop                                             Aborting, then Aborted
    SIGTERM                                               Stopping, then Stopped as the server closes

What a state does on entry, whoever commanded it: Resetting completes once the cell is calibrated and its
start-up procedure is over; Starting and Unholding start assembly (service.start_or_refuse) and complete
once it runs; Holding and Stopping stop queueing new jobs (no scan is assembled), wait for the item being
planned and every job already queued to finish, and complete; Aborting is the daemon's safe stop (no
motion: the queue stops at once) and completes when it is done; Clearing completes at once. The daemon
starts assembling by itself (at start-up, after teaching) only while no commander has taken the machine out
of production; after a commander's Stop, Hold or Abort only a Start or Unhold resumes it.

Commands the cell refuses, with the reason (Command.CntrlCmd's refusal goes to Status.CommandRefusedReason,
a press's to the panel's status text): Start and Unhold while teaching, before calibration, without a
template or with target practice over the product's limit; Reset after a safe stop (the devices' tasks have
ended: systemd's watchdog restarts the daemon); Suspend (this cell has no upstream starvation state).

The panel (with the link, while the teach flow is idle): CANCEL/STOP pressed is Stop; a short TEACH press is
the state's next step (Stopped or Complete: Reset; Idle: Start; Held: Unhold; Aborted: Clear); a long TEACH
teaches in Idle, Execute (after a Hold) or Held and is refused in any other state.

Records: the newest production records as the records database holds them (plant_io.records_feed), read
back after each product the production log submits to the record store.

Counters (read on the loop each publish period): processed, every item scan assembled or refused while
assembling; defective, those not planned and queued whole (a planning error, a refused placement, jobs that
could not be made); the product label; the stop reason (STOP_REASON_* ids); the conveyor drive's fault.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import Coroutine
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from appliance.config.profiles import CellProfile, load_all
from appliance.daemon.pipeline import ProductRecord
from appliance.daemon.supervisor import Fault
from appliance.errors import ApplianceError
from appliance.leds import Indication
from appliance.plant_io import packml
from appliance.plant_io.opcua_server import CellCounters, OpcUaConfig, PackMLServer
from appliance.plant_io.packml import (
    STOPPABLE,
    Command,
    PackMLError,
    PackMLMachine,
    State,
    Transition,
    UnitMode,
)
from appliance.plant_io.records_feed import RecordsFeed
from appliance.records.schema import FILE_NAME as RECORDS_FILE
from firmware_io.errors import DeviceError
from firmware_io.runtime import clock

if TYPE_CHECKING:
    from appliance.daemon.service import Service

log = structlog.get_logger(__name__)

FOLLOW_PERIOD_S = 0.05  # the daemon's own states are followed this often
FINISH_POLL_S = 0.05  # Holding / Stopping look at the item in planning and the motion queue this often
DAEMON = "daemon"
PANEL = "panel"
TEACHING = "teaching"  # the Hold that teaching from Execute takes (the panel's long TEACH, or the daemon's)

STOP_REASON_NONE = 0
STOP_REASON_COMMAND = 1  # a commander's Stop or Hold (the message names who)
STOP_REASON_REFUSED = 2  # the cell refused to assemble (e.g. target practice over its limit)
STOP_REASON_SAFE_STOP = 3  # a fault the supervisor could not recover, or an Abort
STOP_REASON_SHUTDOWN = 4  # the daemon was told to stop (SIGTERM)

BOOT_INDICATIONS = frozenset({Indication.STARTING, Indication.CALIBRATING, Indication.TARGET_PRACTICE})
TEACH_STATES = frozenset({State.IDLE, State.EXECUTE, State.HELD})  # where a long TEACH teaches
PANEL_STEP = {State.STOPPED: Command.RESET, State.COMPLETE: Command.RESET, State.IDLE: Command.START,
              State.HELD: Command.UNHOLD, State.ABORTED: Command.CLEAR}


def _resolve(path: str, base: Path) -> Path:
    p = Path(os.path.expanduser(path))
    return p if p.is_absolute() else base / p


def opcua_config(cell: CellProfile, state_dir: Path) -> OpcUaConfig:
    """The server's configuration from [opcua]: cert_dir relative to the state directory, users_file and
    writer_certs_dir relative to the cell profile's directory."""
    o = cell.opcua
    profile_dir = Path(cell.source).parent if cell.source else Path.cwd()
    return OpcUaConfig(cert_dir=_resolve(o.cert_dir, state_dir), host=o.host, port=o.port,
                       users_file=_resolve(o.users_file, profile_dir) if o.users_file else None,
                       writer_certs_dir=(_resolve(o.writer_certs_dir, profile_dir) if o.writer_certs_dir
                                         else None),
                       server_name=o.server_name, namespace_uri=o.namespace_uri, own_thread=o.own_thread,
                       publish_period_s=o.publish_period_s, speed_window_s=o.speed_window_s,
                       command_timeout_s=o.command_timeout_s, records_slots=o.records_slots)


class PlantLink:
    """The PackML machine of one Service and its OPC UA server. start() early in Service.run(), stop() at
    the end of its shutdown; panel presses come through panel_event()."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.machine = PackMLMachine(state=State.STOPPED, modes=(UnitMode.PRODUCTION,))
        self.controller = CellController(self)
        config = opcua_config(service.cell, service.state_dir)
        self.records_feed = RecordsFeed(Path(service.state_dir) / RECORDS_FILE, slots=config.records_slots,
                                        flush=self._flush_records, on_change=self._records_changed)
        self.server = PackMLServer(config, self.machine, self.controller, self.counters,
                                   records=lambda: self.records_feed.values)
        self.processed_total = 0
        self.defective_total = 0
        self.stop_reason_id = STOP_REASON_NONE
        self.stop_reason = ""
        self.daemon_may_start = True  # no commander has taken the machine out of production yet
        self.held_for_teaching = False
        self.commanded_by = DAEMON  # the source of the newest command taken
        self.started = False
        self._last_record: ProductRecord | None = None
        self._follower: asyncio.Task[None] | None = None
        self._feeder: asyncio.Task[None] | None = None
        self._wake = asyncio.Event()
        self.machine.subscribe(self._on_transition)

    @classmethod
    def for_service(cls, service: Service) -> PlantLink | None:
        """The link when the cell profile enables [opcua], else None."""
        return cls(service) if service.cell.opcua.enabled else None

    # ---- life cycle -------------------------------------------------------------------------------------

    async def start(self) -> None:
        """Serve OPC UA and follow the daemon (the machine goes Stopped -> Resetting for the start-up);
        idempotent. OpcUaError when the server cannot listen or its certificate or users file is unusable."""
        if self.started:
            return
        previous = self.service.on_record

        def on_record(record: ProductRecord) -> None:
            self._count(record)
            if previous is not None:
                previous(record)

        production = self.service.production
        sink = production.sink

        def recorded(entry: Any) -> object:
            accepted = sink(entry) if sink is not None else False
            self.records_feed.product_submitted()
            return accepted

        await self.server.start()
        self.service.on_record = on_record
        production.sink = recorded
        self.started = True
        self.machine.command(Command.RESET, source=DAEMON)
        self._follower = self.service.supervisor.spawn(self._follow(), "plant-link")
        self._feeder = self.service.supervisor.spawn(self.records_feed.run(), "plant-records")

    async def stop(self) -> None:
        """The daemon stops: Stopped (stop reason shutdown) is published, then the server closes."""
        if not self.started:
            return
        self.started = False
        for task in (self._follower, self._feeder):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self._follower = self._feeder = None
        m = self.machine
        if not self.service.supervisor.safe_stopped:
            if m.state in STOPPABLE:
                self._set_stop_reason(STOP_REASON_SHUTDOWN, f"the daemon stopped: "
                                      f"{self.service.supervisor.stop_reason or 'stop requested'}")
                m.command(Command.STOP, source=DAEMON)
            if m.state is State.STOPPING:
                m.complete(State.STOPPING, source=DAEMON)
        await self.server.stop()

    def poke(self) -> None:
        """The daemon's state changed: follow it now rather than at the next period."""
        self._wake.set()

    # ---- counters and records ---------------------------------------------------------------------------

    def _flush_records(self, timeout_s: float) -> bool:
        """From the feed's reading thread: wait for the record store's writer (True: all committed)."""
        store = self.service.records
        return True if store is None else store.flush(timeout_s)

    def _records_changed(self) -> None:
        if self.started:
            self.server.records_changed()

    def _count(self, record: ProductRecord) -> None:
        self._last_record = record
        self.processed_total += 1
        if record.error or record.refused or not record.jobs:
            self.defective_total += 1
        self._wake.set()

    def counters(self) -> CellCounters:
        return CellCounters(processed_total=self.processed_total, defective_total=self.defective_total,
                            product=self.service.product.label, stop_reason_id=self.stop_reason_id,
                            stop_reason=self.stop_reason, conveyor_fault=self.conveyor_fault())

    def conveyor_fault(self) -> str:
        status = getattr(self.service.devices.conveyor, "status", None)
        if status is None or getattr(status, "state", None) is None:
            return ""
        from firmware_io.conveyor.cia402 import FAULT_STATES

        return str(status) if status.state in FAULT_STATES else ""

    def _set_stop_reason(self, reason_id: int, message: str) -> None:
        self.stop_reason_id, self.stop_reason = reason_id, message

    # ---- what the daemon is doing -----------------------------------------------------------------------

    @property
    def teaching(self) -> bool:
        flow = self.service.teachflow
        return flow is not None and flow.state.value != "idle"

    def _booting(self) -> bool:
        s = self.service
        return not s.calibrated or s.indication in BOOT_INDICATIONS

    def _planning_idle(self) -> bool:
        """No item between its scan and its jobs (the router is not inside Assembler.handle)."""
        assembler = self.service.assembler
        return assembler is None or not assembler.records or assembler.records[-1] is self._last_record

    def _command(self, command: Command, source: str = DAEMON) -> None:
        reason = self.machine.try_command(command, source=source)
        if reason is not None:
            log.warning("plant.daemon_command_refused", command=command.label, reason=reason)

    def _complete(self, state: State) -> None:
        with contextlib.suppress(PackMLError):  # a Stop or Abort came first: that state's work goes on
            self.machine.complete(state, source=DAEMON)

    async def _follow(self) -> None:
        """Walk the machine through the states the daemon's own procedures reach (module doc)."""
        while True:
            with contextlib.suppress(TimeoutError):  # not wait_for: see opcua_server.PackMLServer._publish
                async with asyncio.timeout(FOLLOW_PERIOD_S):
                    await self._wake.wait()
            self._wake.clear()
            self.follow_once()

    def follow_once(self) -> None:
        s, m = self.service, self.machine
        sup = s.supervisor
        if sup.safe_stopped:
            if m.state not in (State.ABORTING, State.ABORTED):
                fault = sup.fault
                self._set_stop_reason(STOP_REASON_SAFE_STOP, "safe stop" if fault is None else
                                      f"safe stop: {fault.source}: {fault.message}")
                self._command(Command.ABORT)
            return
        if sup.stopping:
            return  # stop() publishes the stop
        assembling = s.assembling.is_set()
        state = m.state
        if state is State.RESETTING and not self._booting():
            self._complete(State.RESETTING)
        elif state is State.IDLE and assembling and self.daemon_may_start:
            self._command(Command.START)
        elif state is State.EXECUTE and not assembling:
            if self.teaching:
                self.held_for_teaching = True
                self._command(Command.HOLD, source=TEACHING)
            elif s.indication is Indication.ASSEMBLY_REFUSED:
                self._set_stop_reason(STOP_REASON_REFUSED, s.status_text)
                self._command(Command.STOP)
        elif state is State.HELD and self.held_for_teaching and assembling and not self.teaching:
            self._command(Command.UNHOLD)
        elif assembling and state in (State.STOPPED, State.HELD, State.COMPLETE, State.IDLE, State.ABORTED):
            # The daemon resumed by itself (teaching done) where a commander had stopped it: the machine wins.
            s.assembling.clear()
            s.show(Indication.IDLE, self._waiting_text())

    def _waiting_text(self) -> str:
        m, label, by = self.machine, self.service.product.label, self.commanded_by
        match m.state:
            case State.HELD:
                return f"held by {by}: Unhold (or a short TEACH press) to resume {label}"
            case State.STOPPED | State.COMPLETE:
                return f"stopped by {by}: Reset, then Start (short TEACH presses) to assemble {label}"
            case State.IDLE:
                return f"ready: Start (a short TEACH press) to assemble {label}"
        return f"{m.state.label.lower()}"

    # ---- the states' work -------------------------------------------------------------------------------

    def daemon_resumes(self) -> bool:
        """Whether assembly the daemon resumes by itself (teaching over) is the machine's state too."""
        m = self.machine
        return (m.state is State.EXECUTE or (m.state is State.HELD and self.held_for_teaching)
                or (m.state is State.IDLE and self.daemon_may_start))

    def show_waiting(self) -> None:
        self.service.show(Indication.IDLE, self._waiting_text())

    def _on_transition(self, t: Transition) -> None:
        if t.command is not None:
            self.commanded_by = t.source
        if t.command in (Command.STOP, Command.HOLD, Command.ABORT) and t.source not in (DAEMON, TEACHING):
            self.daemon_may_start = False
            if t.command is not Command.ABORT:
                self._set_stop_reason(STOP_REASON_COMMAND, f"{t.command.label} by {t.source}")
        if t.command is Command.HOLD:
            self.held_for_teaching = t.source == TEACHING
        if t.to_state in (State.STARTING, State.UNHOLDING) and t.source != DAEMON:
            self._set_stop_reason(STOP_REASON_NONE, "")
        work = {State.RESETTING: self._resetting, State.STARTING: self._run_assembly,
                State.UNHOLDING: self._run_assembly, State.HOLDING: self._finish_in_hand,
                State.STOPPING: self._finish_in_hand, State.ABORTING: self._aborting,
                State.CLEARING: self._clearing}.get(t.to_state)
        if work is not None and not (t.to_state is State.STOPPING and self.service.supervisor.stopping):
            self._spawn(work(t), f"plant-{t.to_state.name.lower()}")
        self._wake.set()

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        self.service.supervisor.spawn(coro, name)

    async def _resetting(self, t: Transition) -> None:
        if t.source == DAEMON:
            return  # the start-up: _follow completes it when the daemon's procedure is through
        self._set_stop_reason(STOP_REASON_NONE, "")
        self._complete(State.RESETTING)
        if self.machine.state is State.IDLE and not self.teaching:
            self.service.show(Indication.IDLE, self._waiting_text())

    async def _run_assembly(self, t: Transition) -> None:
        """Starting / Unholding: assembly runs (the controller checked it may), then Execute."""
        s, state = self.service, t.to_state
        if not s.assembling.is_set():
            s.start_or_refuse()
        if s.assembling.is_set():
            self.held_for_teaching = False
            self._complete(state)
        elif self.machine.state is state:
            self._set_stop_reason(STOP_REASON_REFUSED, s.status_text)
            self._command(Command.STOP)

    async def _finish_in_hand(self, t: Transition) -> None:
        """Holding / Stopping: no new jobs; the item in planning and the queued jobs finish; then complete."""
        s, state = self.service, t.to_state
        s.assembling.clear()
        if state is State.STOPPING and self.teaching and s.teachflow is not None:
            s.teachflow.cancel(f"{t.command.label if t.command else 'Stop'} by {t.source}")
        if not self.held_for_teaching and not self.teaching:
            s.show(Indication.STOPPING, f"{state.label.lower()} ({t.command.label if t.command else ''} by "
                                        f"{t.source}): finishing the motion in hand")
        while not self._planning_idle() and self.machine.state is state:
            await asyncio.sleep(FINISH_POLL_S)
        queue = s.motion.queue
        if queue is not None and self.machine.state is state:
            with contextlib.suppress(ApplianceError, DeviceError):
                await queue.drain()
        if self.machine.state is not state:
            return
        self._complete(state)
        if not self.teaching and not s.supervisor.safe_stopped:
            s.show(Indication.IDLE, self._waiting_text())

    async def _aborting(self, t: Transition) -> None:
        sup = self.service.supervisor
        if not sup.safe_stopped:
            self._set_stop_reason(STOP_REASON_SAFE_STOP, f"Abort by {t.source}")
            await sup.safe_stop(Fault("plant", "abort", f"Abort commanded by {t.source}", clock.now_s()))
        await sup.wait_safe_stop()
        self._complete(State.ABORTING)

    async def _clearing(self, t: Transition) -> None:
        self._complete(State.CLEARING)

    # ---- the panel --------------------------------------------------------------------------------------

    async def panel_command(self, command: Command) -> str | None:
        """A button's command through the machine and the cell; a refusal is shown on the panel."""
        reason = await packml.dispatch(self.machine, self.controller, command, source=PANEL)
        if reason is not None:
            self.show_refusal(reason, assembly=command in (Command.START, Command.UNHOLD))
        return reason

    def show_refusal(self, reason: str, *, assembly: bool = False) -> None:
        s = self.service
        s.show(Indication.ASSEMBLY_REFUSED if assembly else s.indication, reason)

    def panel_step(self) -> Command | None:
        """What a short TEACH press commands in the current state (None: nothing)."""
        return PANEL_STEP.get(self.machine.state)

    def teach_refusal(self) -> str | None:
        """Why a long TEACH cannot teach now (None: it may; from Execute the machine is held first)."""
        m = self.machine
        if m.state not in TEACH_STATES:
            return (f"teaching refused in {m.state.label}: teach in "
                    f"{', '.join(s.label for s in sorted(TEACH_STATES))}")
        if m.state is State.EXECUTE:
            return m.try_command(Command.HOLD, source=TEACHING)
        return None


class CellController:
    """packml.Controller for the daemon: each method says why the cell refuses a command (None: go ahead).
    The work itself is done on entry to the state the command leads to (PlantLink._on_transition)."""

    def __init__(self, link: PlantLink) -> None:
        self.link = link

    @property
    def _service(self) -> Service:
        return self.link.service

    def _assembly_refusal(self) -> str | None:
        s = self._service
        label = s.product.label
        if s.supervisor.safe_stopped:
            return "the cell is in a safe stop"
        if self.link.teaching:
            return f"the operator is teaching {label} at the panel"
        if not s.calibrated:
            return "the cell is not calibrated yet"
        if s.template is None:
            return f"no template for product {label}: teach it at the panel (hold TEACH)"
        if s.motion.queue is None:
            return "the robot is not ready"
        limit = s.product.tolerances.max_target_practice_error_mm
        if s.practice is None:
            return f"target practice has not run for product {label}"
        if s.practice["mean_error_mm"] > limit:
            return (f"target practice missed by {s.practice['mean_error_mm']:.2f} mm on average (limit "
                    f"{limit:g} mm): recalibrate")
        return None

    def start(self) -> str | None:
        return self._assembly_refusal()

    def unhold(self) -> str | None:
        return self._assembly_refusal()

    def stop(self) -> None:
        return None

    def hold(self) -> None:
        return None

    def abort(self) -> None:
        return None

    def clear(self) -> None:
        return None

    def reset(self) -> str | None:
        s = self._service
        if s.supervisor.safe_stopped:
            return ("the safe stop ended the device tasks; the daemon must restart to bring them up "
                    "(systemd's watchdog restarts it)")
        if not s.calibrated:
            return "the cell is not calibrated yet"
        return None

    async def select_product(self, label: str) -> str | None:
        s = self._service
        if label == s.product.label:
            return None
        if self.link.teaching:
            return f"the operator is teaching {s.product.label} at the panel"
        try:
            products = (await asyncio.to_thread(load_all, s.cell.products_path)).products
        except ApplianceError as exc:
            return f"the product profiles cannot be read: {exc}"
        if label not in products:
            return (f"no product profile {label!r} in {s.cell.products_path} (products: "
                    f"{', '.join(sorted(products)) or 'none'})")
        previous = s.product
        s.product = products[label]
        try:
            loaded = s.load_template()
        except ApplianceError as exc:
            s.product = previous
            return f"the template of {label} cannot be loaded: {exc}"
        if not loaded:
            s.template = None
        if s.practice is not None and s.practice.get("product") != label:
            s.practice = None
        if s.teachflow is not None:
            s.teachflow.product = s.product
        log.info("plant.product_selected", product=label, previous=previous.label, template=loaded)
        return None

    async def reset_conveyor_fault(self) -> str | None:
        conveyor = self._service.devices.conveyor
        if conveyor is None:
            return "this cell has no conveyor drive"
        reset = getattr(conveyor, "reset_fault", None)
        if reset is None:
            return f"the conveyor drive ({type(conveyor).__name__}) has no fault reset"
        try:
            await reset()
        except DeviceError as exc:
            return f"the drive is still faulted: {exc}"
        if self.link.machine.state is State.EXECUTE:
            with contextlib.suppress(DeviceError):
                await self._service.belt_forward()
        return None
