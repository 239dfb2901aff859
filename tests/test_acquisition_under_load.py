# The scanning rig (simulated belt, camera and CAN encoder through the real drivers) with its loop held up
# and beside busy processes: items come out whole, or flagged truncated when a stall outlasts the buffers.
from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from appliance.imaging.segment import SegmenterParams
from firmware_io.sim.plant.items import make_item
from firmware_io.sim.scan_rig import ScanRig

SPEED_MM_S = 150.0


def _on_belt(rows: np.ndarray, y_pitch_mm: float = 1.4) -> bool:
    """No part of an item in these rows, by the segmenter's own measure: no run of pixels above its height
    threshold as wide as its min_width_mm (isolated speckles, however many, are belt)."""
    p = SegmenterParams()
    min_run = math.ceil(p.min_width_mm / y_pitch_mm - 1e-9)
    above = np.nan_to_num(rows) > p.height_threshold_mm
    for row in above:
        runs = np.diff(np.flatnonzero(np.diff(np.concatenate(([0], row.astype(np.int8), [0])))))[::2]
        if runs.size and runs.max() >= min_run:
            return False
    return True


def _complete(scan) -> bool:
    r = scan.range_mm
    ends_on_belt = _on_belt(r[:3], scan.y_pitch_mm) and _on_belt(r[-3:], scan.y_pitch_mm)
    return not scan.meta["truncated"] and scan.meta["rows_missing"] == 0 and ends_on_belt


async def _running(rig: ScanRig) -> None:
    """Until the acquisition emits rows (the camera's clock is tracked and the encoder is paired)."""
    async with asyncio.timeout(10.0):
        while rig.stats.rows_out < 100:
            await asyncio.sleep(0.02)


async def _scan_with_stall(stall_s: float, *, seed: int = 0):
    """One artificial bread slice; the loop is held up stall_s (time.sleep in a callback) while it is under
    the laser. Returns the scan, the acquisition's stats (profiles_unpaired: since the rows started) and the
    encoder driver's, as they were when the scan came out."""
    rng = np.random.default_rng(seed)
    async with ScanRig(speed_mm_s=SPEED_MM_S, seed=seed) as rig:
        await _running(rig)
        unpaired_before = rig.stats.profiles_unpaired  # before the first encoder sample: not ours
        placed = rig.place_ahead(make_item("bread_slice", rng, artificial=True))
        loop = asyncio.get_running_loop()
        loop.call_later(0.6 + 0.2, time.sleep, stall_s)  # lead_s, then 30 mm into the item
        scan = await rig.next_scan(rig.eta_s(placed) + stall_s + 3.0)
        stats = dataclasses.replace(rig.stats)
        stats.profiles_unpaired -= unpaired_before
        return scan, stats, rig.encoder.stats


@pytest.mark.asyncio
async def test_a_loop_held_up_300_ms_mid_item_loses_nothing():
    scan, stats, enc = await _scan_with_stall(0.3)
    assert _complete(scan), scan.meta
    assert stats.profiles_unpaired == 0 and stats.rows_missing == 0 and stats.gaps == 0, stats
    assert enc["faults_stale"] == 0 and enc["faults_heartbeat"] == 0 and enc["faults_rx"] == 0, enc
    assert scan.shape[0] * scan.x_pitch_mm > 100.0  # the whole slice and its margins


@pytest.mark.asyncio
async def test_a_stall_beyond_what_the_buffers_hold_is_a_counted_gap_and_a_truncated_item():
    # 1.6 s: longer than the simulated encoder node catches up after a stalled process (1 s), so its frames
    # over most of the stall were never sent, as an encoder's frames beyond a full receive buffer are lost.
    scan, stats, enc = await _scan_with_stall(1.6)
    assert stats.gaps >= 1 and stats.rows_missing > 0
    assert scan.meta["truncated"] is True and scan.meta["rows_missing"] > 0
    assert "not imaged" in scan.meta["truncated_reason"]
    assert enc["faults_stale"] >= 1  # the encoder's silence shows in its stamps


@contextlib.contextmanager
def _busy_processes(n: int):
    procs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(5.0)


N_ITEMS = 20
SPACING_MM = 70.0


@pytest.mark.asyncio
async def test_twenty_of_twenty_items_come_out_whole_beside_two_busy_processes():
    rng = np.random.default_rng(5)
    with _busy_processes(2):
        async with ScanRig(speed_mm_s=SPEED_MM_S, variation=0.2, seed=5) as rig:
            await _running(rig)
            unpaired_before = rig.stats.profiles_unpaired
            first = rig.place_ahead(make_item("cucumber_slice", rng))
            placed = [first]
            for k in range(1, N_ITEMS):
                item = make_item("cucumber_slice", rng)
                y_b_mm, theta_deg = float(rng.uniform(-40, 40)), float(rng.uniform(-180, 180))
                placed.append(rig.world.place(item, first.x_b_mm + k * SPACING_MM, y_b_mm, theta_deg))
            timeout_s = rig.eta_s(placed[-1]) / 0.8 + 5.0
            scans = [await rig.next_scan(timeout_s) for _ in range(N_ITEMS)]
            stats, enc = dataclasses.replace(rig.stats), rig.encoder.stats
            stats.profiles_unpaired -= unpaired_before
    whole = [s for s in scans if _complete(s)]
    bad = [(s.meta, (np.nan_to_num(s.range_mm[:3]) > 2).sum(1), (np.nan_to_num(s.range_mm[-3:]) > 2).sum(1))
           for s in scans if not _complete(s)]
    assert len(whole) == N_ITEMS, (bad, stats, enc)
    x0 = np.array([s.meta["belt_x0_mm"] for s in scans])
    truth = np.array([p.x_b_mm for p in placed])
    assert np.all(np.abs(x0 + 0.5 * np.array([s.shape[0] * s.x_pitch_mm for s in scans]) - truth) < 15.0)
    assert stats.profiles_unpaired == 0 and stats.gaps == 0, stats
