# The assembler keeps only its most recent ProductRecords: a plant runs for days (memory must not grow).
from __future__ import annotations

import asyncio

import numpy as np
import pytest
from test_motion_queue import FRAMES, FakeRobot
from test_pick_ahead_pipeline import _assembler

from appliance.daemon import pipeline
from appliance.motion import MotionQueue
from appliance.scanfile import Scan


@pytest.mark.asyncio
async def test_the_assembler_keeps_the_last_records_only(monkeypatch):
    monkeypatch.setattr(pipeline, "RECORDS_KEPT", 3)
    asm, _ = _assembler(monkeypatch, FakeRobot(), "fail")
    for k in range(5):
        await asm.handle(Scan(np.zeros((20, 20), np.float32), 0.5, 1.4,
                              {"belt_x0_mm": 50.0, "item_index": k}), None)
    assert [r.item_index for r in asm.records] == [2, 3, 4]
    assert asm.stats.scans == 5 and asm.stats.plan_failed == 5


def test_the_default_bound_keeps_hours_of_products():
    assert pipeline.RECORDS_KEPT >= 500  # ~10 products a minute: the last hour or more


@pytest.mark.asyncio
@pytest.mark.parametrize("when", ["before", "during"])
async def test_a_motion_queue_stopped_under_an_item_marks_it_and_planning_goes_on(monkeypatch, when):
    """The robot's run ended (controller restarted, link lost): its queue stops. The item being handled is
    recorded as not assembled, with the reason, and handle() returns (the planning task does not fail)."""
    robot = FakeRobot()
    asm, stub = _assembler(monkeypatch, robot, "ok")
    q = MotionQueue(robot, FRAMES, buffer_time_high_s=10.0)
    q.start()
    handled = []
    asm.on_handled = handled.append
    scan = Scan(np.zeros((200, 179), np.float32), 0.5, 1.4, {"belt_x0_mm": 50.0, "item_index": 7})
    loop = asyncio.get_running_loop()
    if when == "before":
        await q.stop(finish_current=False)
    else:
        real_plan = stub.plan

        def plan_then_stop(s, *, what=""):
            out = real_plan(s, what=what)
            asyncio.run_coroutine_threadsafe(q.stop(finish_current=False), loop).result(5.0)
            return out

        stub.plan = plan_then_stop
    record = await asm.handle(scan, q)
    expected = "the robot is not ready" if when == "before" else "not assembled: motion queue is stopped"
    assert record.error.startswith(expected) and record.jobs == []
    assert handled == [record]
    await robot.close()
