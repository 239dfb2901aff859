# Compiles (or loads from Numba's on-disk cache) every kernel the daemon runs, before it reports READY.
from __future__ import annotations

import os
import time

import cv2
import numpy as np

from appliance.imaging.acquisition import BeltResampler
from appliance.imaging.repair import repair_scan
from appliance.imaging.segment import ItemSegmenter
from appliance.scanfile import Scan
from appliance.teaching import planner
from firmware_io.camera.base import CameraGeometry, ProfileBatch

WARM_N_COLS = 40
WARM_ROWS = 120


def _imaging() -> None:
    """Acquisition resampling, segmentation and repair on a tiny synthetic stream with one bump in it
    (the imaging package has no warm_up() of its own; these are its public entry points)."""
    geometry = CameraGeometry(WARM_N_COLS, 1.4, 0.05)
    res = BeltResampler(geometry, ticks_per_mm=40.0)
    seg = ItemSegmenter(WARM_N_COLS, res.pitch_mm, geometry.y_pitch_mm)
    t = np.arange(WARM_ROWS, dtype=np.float64) * 0.01
    prof = np.zeros((WARM_ROWS, WARM_N_COLS), dtype=np.float32)
    prof[40:80, 10:30] = 8.0
    for k in range(WARM_ROWS + 2):
        res.push_encoder(k * 0.01, k * 40)  # 1 mm per 10 ms
    block = res.push_batch(ProfileBatch(np.arange(WARM_ROWS, dtype=np.uint32), t, prof, float(t[-1])))
    if block is not None:
        seg.push(block)
    seg.flush()
    scan = Scan(prof, 0.5, 1.4, {"frame": "scanner", "repaired": False, "belt_x0_mm": 0.0})
    repair_scan(scan)


def warm_up() -> dict[str, float]:
    """Run every warm-up; returns seconds per part (for the log) and where the cache is."""
    out: dict[str, float] = {}
    # The daemon runs its kernels one item at a time next to the event loop; OpenCV's own worker threads
    # would only compete with it (and with the acquisition) for the box's two cores.
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    _imaging()
    out["imaging_s"] = round(time.perf_counter() - t0, 3)
    t1 = time.perf_counter()
    planner.warm_up()  # morphing and matching kernels
    out["planning_s"] = round(time.perf_counter() - t1, 3)
    return out


def numba_cache_dir() -> str:
    """The cache directory in effect ('' = next to the sources, Numba's default)."""
    return os.environ.get("NUMBA_CACHE_DIR", "")
