# Teaching inside the daemon: the TeachFlow wired to the panel, the scan router and the robot learning stage.
"""The daemon's side of teaching.

appliance.teachflow.TeachFlow is the state machine; this module gives it its inputs:

- events: the panel task's event queue (it outlives panel restarts);
- next_scan: the service's scan router (a waiting procedure gets the next item scan);
- learn_component: the robot puts one component from the dispenser on the stopped belt at a known robot
  pose; the belt then runs backwards until that point is LEARN_UPSTREAM_MM upstream of the laser and
  forwards again, so the component is scanned on forward travel. The scan whose extent holds the place point
  is the component scan. The tool pose and encoder count of the release are kept: with the template's
  learned reference point they give the grasp (appliance.frames.learn_grasp), stored beside the template.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING

import structlog

from appliance.daemon.supervisor import DaemonError
from appliance.frames import ToolPose
from appliance.leds import Indication
from appliance.scanfile import Scan
from appliance.teachflow import TeachFlow, TeachState, TeachStatus
from firmware_io.panel.driver import PanelEvent
from firmware_io.robot.base import RobotPose
from firmware_io.robot.errors import NoVacuumError

if TYPE_CHECKING:
    from appliance.daemon.service import Service

log = structlog.get_logger(__name__)

LEARN_U_MM = 700.0  # the learning place point: this far downstream of the laser (across from the shoulder)
LEARN_UPSTREAM_MM = 60.0  # reverse until the place point is this far upstream of the laser
LEARN_PICK_ATTEMPTS = 3
BELT_STOP_TIMEOUT_S = 5.0
BELT_STOPPED_MM_S = 0.5
REVERSE_TIMEOUT_S = 30.0
LEARN_SCAN_TIMEOUT_S = 20.0
POLL_S = 0.02


class LearnError(DaemonError):
    """The component-learning stage could not be carried out."""


async def _events(queue: asyncio.Queue[PanelEvent]) -> AsyncIterator[PanelEvent]:
    while True:
        yield await queue.get()


async def wait_belt(service: Service, done, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            raise LearnError(f"component learning: the belt did not {what} within {timeout_s:g} s")
        await asyncio.sleep(POLL_S)


class ComponentLearner:
    """learn_component() for the TeachFlow (see module doc)."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.last_tool: ToolPose | None = None
        self.last_scan: Scan | None = None

    async def __call__(self) -> tuple[Scan, RobotPose]:
        s = self.service
        link = s.motion.link
        conveyor = s.devices.conveyor
        if link is None or s.motion.queue is None:
            raise LearnError("component learning: the robot is not ready")
        if conveyor is None:
            raise LearnError("component learning needs a conveyor drive to bring the component back under "
                             "the scanner; this cell has none")
        speed = s.cell.belt.speed_mm_s
        tracker = s.tracker
        await conveyor.stop()
        await wait_belt(s, lambda: abs(tracker.speed_mm_s()) < BELT_STOPPED_MM_S, BELT_STOP_TIMEOUT_S, "stop")
        for attempt in range(1, LEARN_PICK_ATTEMPTS + 1):
            try:
                await link.pick()
                break
            except NoVacuumError:
                if attempt == LEARN_PICK_ATTEMPTS:
                    raise
        frames = s.frames
        v_mm = -s.cell.camera.y_col0_mm  # the belt's centre line in scan coordinates
        x_r, y_r = frames.conveyor_to_robot(LEARN_U_MM, v_mm)
        latest = tracker.latest
        assert latest is not None
        count = latest[1]
        yaw = s.cell.dispenser.theta_robot_deg
        placed = await link.place(x_r, y_r, yaw, count)
        tool = ToolPose(placed.pose.x_mm, placed.pose.y_mm, placed.pose.theta_deg, int(placed.count))
        x_belt = frames.p_mm(count) - LEARN_U_MM  # the belt point under the release
        await link.move(x_r, y_r, s.cell.robot.z_travel_mm, yaw)  # lift clear before the belt moves
        try:
            await conveyor.set_speed(-speed)
            target_mm = x_belt - LEARN_UPSTREAM_MM
            await wait_belt(s, lambda: tracker.latest is not None and
                            tracker.latest[1] / tracker.ticks_per_mm <= target_mm, REVERSE_TIMEOUT_S,
                            "carry the component back upstream")
        finally:
            await conveyor.set_speed(speed)
        deadline = time.monotonic() + LEARN_SCAN_TIMEOUT_S
        while True:
            left_s = deadline - time.monotonic()
            if left_s <= 0:
                raise LearnError(f"component learning: no scan of the placed component within "
                                 f"{LEARN_SCAN_TIMEOUT_S:g} s")
            scan = await s.next_scan(left_s)
            x0 = float(scan.meta["belt_x0_mm"])
            if x0 <= x_belt <= x0 + scan.shape[0] * scan.x_pitch_mm:
                break
            log.info("teach.learn_scan_skipped", belt_x0_mm=x0, expected_x_belt_mm=round(x_belt, 1))
        self.last_tool, self.last_scan = tool, scan
        log.info("teach.component_placed", tool=tool, belt_x0_mm=float(scan.meta["belt_x0_mm"]))
        return scan, RobotPose(tool.x_mm, tool.y_mm, placed.pose.z_mm, tool.theta_deg)


def make_teachflow(service: Service) -> TeachFlow:
    assert service.panel is not None
    learner = ComponentLearner(service)

    def on_state(status: TeachStatus) -> None:
        if status.state is TeachState.WAIT_SUBSTRATE and status.stages_done == 0:
            service.teaching_started()
        if status.state is TeachState.DONE:
            tool, scan = learner.last_tool, learner.last_scan
            if tool is None or scan is None:
                log.error("teach.no_learning_record")
            else:
                try:
                    template = service.templates.load(service.product.label)  # what the flow just saved
                    grasp = service.learn_grasp(scan, tool, template)
                    service.teaching_done(template, grasp)
                    log.info("teach.grasp_learned", grasp=grasp.to_json())
                except Exception as exc:
                    log.exception("teach.grasp_failed", error=str(exc))
            return
        if status.indication is None:  # teach flow idle: the daemon's own state shows
            if service.template is not None and status.state is TeachState.IDLE:
                with contextlib.suppress(Exception):
                    service.start_assembly()
            elif service.template is None:
                service.show(Indication.IDLE, f"no template for product {service.product.label}: hold TEACH")
            return
        service.show(status.indication, status.text)

    kw = {}
    if service.options.teach_scan_timeout_s is not None:
        kw["scan_timeout_s"] = service.options.teach_scan_timeout_s
    return TeachFlow(events=_events(service.panel.events), next_scan=service.next_scan,
                     learn_component=learner, store=service.templates, product=service.product,
                     on_state=on_state, **kw)
