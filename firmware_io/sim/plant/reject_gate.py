# The simulated reject gate: a diverter arm across the belt downstream of the robot, driven by one output.
"""SimRejectGate: a pneumatic diverter at ``u_mm`` downstream of the laser (past the arm's reach).

Its solenoid valve is wired to one digital output (the panel node's spare output 6200h:02 bit
REJECT_GATE_AUX_BIT, as the node received it over CAN: :meth:`follow_panel`), or driven directly
(:meth:`set_coil`). The arm takes ``stroke_s`` to swing out once the coil is energised and as long to swing
back. While it is out it pushes off the belt whatever lies across its paddle (belt coordinates within
``paddle_mm / 2`` of the gate line at that moment): good or bad, product or a part dropped on the belt. The
gate does not know what it diverts nor why; ``diverted`` keeps what went into its bin, for tests and scoring.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import structlog

from firmware_io.runtime import clock
from firmware_io.sim.plant.panel_node import SimPanelNode
from firmware_io.sim.plant.world import PlacedItem, World

log = structlog.get_logger(__name__)

REJECT_GATE_U_MM = 1600.0  # gate line downstream of the laser: past the arm's reach (1350 mm) and scoring
PADDLE_MM = 40.0  # along the belt: what the arm sweeps when out
STROKE_S = 0.05  # solenoid valve and cylinder: coil on -> arm out (and back)
TICK_S = 0.01  # the simulation looks at the arm and the belt this often
REJECT_GATE_AUX_BIT = 1  # the panel node's auxiliary output byte (6200h:02): bit 0 the buzzer, bit 1 the gate


@dataclass(frozen=True)
class Diverted:
    t_s: float
    placed: PlacedItem


class SimRejectGate:
    def __init__(self, world: World, *, u_mm: float = REJECT_GATE_U_MM, paddle_mm: float = PADDLE_MM,
                 stroke_s: float = STROKE_S, now_s: Callable[[], float] = clock.now_s) -> None:
        if not (u_mm > 0 and paddle_mm > 0 and stroke_s >= 0):
            raise ValueError(f"reject gate: u_mm={u_mm}, paddle_mm={paddle_mm} must be > 0, stroke_s="
                             f"{stroke_s} >= 0")
        self.world = world
        self.u_mm = float(u_mm)
        self.paddle_mm = float(paddle_mm)
        self.stroke_s = float(stroke_s)
        self.now_s = now_s
        self.coil = False
        self._coil_since_s = -float("inf")
        self.diverted: list[Diverted] = []
        self.strokes = 0  # times the arm went out
        self._task: asyncio.Task[None] | None = None
        self._follow: asyncio.Task[None] | None = None

    # ---- the wire -------------------------------------------------------------------------------------

    def set_coil(self, on: bool) -> None:
        on = bool(on)
        if on != self.coil:
            self.coil, self._coil_since_s = on, self.now_s()
            self.strokes += on

    def follow_panel(self, node: SimPanelNode, bit: int = REJECT_GATE_AUX_BIT) -> None:
        """Wire the coil to the panel node's auxiliary output ``bit`` (what the node last received)."""

        async def follow() -> None:
            while True:
                self.set_coil(bool(node.outputs.aux >> bit & 1))
                await asyncio.sleep(TICK_S)

        self._follow = asyncio.get_running_loop().create_task(follow(), name="sim-reject-gate-wire")

    # ---- the arm --------------------------------------------------------------------------------------

    def out(self, t_s: float) -> bool:
        """The arm is across the belt: coil on for a stroke already, or off for less than a stroke."""
        since = t_s - self._coil_since_s
        return since >= self.stroke_s if self.coil else since < self.stroke_s and self.strokes > 0

    def sweep(self, t_s: float) -> list[Diverted]:
        """Push off what lies across the paddle now, if the arm is out."""
        if not self.out(t_s):
            return []
        p_mm = float(self.world.belt.position_mm(t_s))
        line_x_mm = p_mm - self.u_mm  # the belt coordinate at the gate line now
        lo, hi = line_x_mm - 0.5 * self.paddle_mm, line_x_mm + 0.5 * self.paddle_mm
        gone = []
        for placed in self.world.items:
            x0, x1, _, _ = placed.bbox_b_mm()
            if x0 <= hi and x1 >= lo:
                with contextlib.suppress(Exception):  # taken by someone else meanwhile
                    self.world.retire(placed.id)  # off the cell: its rasters freed
                    gone.append(Diverted(t_s, placed))
        for d in gone:
            log.info("sim.reject_gate_diverted", item_id=d.placed.id, kind=d.placed.item.kind,
                     x_b_mm=round(d.placed.x_b_mm, 1))
        self.diverted.extend(gone)
        return gone

    async def _run(self) -> None:
        while True:
            self.sweep(self.now_s())
            await asyncio.sleep(TICK_S)

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="sim-reject-gate")

    async def stop(self) -> None:
        for task in (self._follow, self._task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self._task = self._follow = None
