# The assembler keeps only its most recent ProductRecords: a plant runs for days (memory must not grow).
from __future__ import annotations

import numpy as np
import pytest
from test_motion_queue import FakeRobot
from test_pick_ahead_pipeline import _assembler

from appliance.daemon import pipeline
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
