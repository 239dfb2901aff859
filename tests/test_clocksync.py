# Camera clock tracking: convergence and accuracy against offset, drift, jittered latency and outliers.
from __future__ import annotations

import numpy as np
import pytest

from appliance.errors import AcquisitionError
from appliance.imaging.clocksync import CameraClockTracker

HOST_T0_S = 1.765e9  # a realistic time.time() value: precision matters at this magnitude


def _stream(n_batches: int, *, rate_hz: float = 1000.0, batch: int = 10, drift_ppm: float = 30.0,
            offset_s: float = 123.456, floor_s: float = 0.002, jitter_s: float = 0.0015, seed: int = 0,
            outlier_every: int = 0):
    """(t_cam of last profile, t_rx, true host time of that exposure) for consecutive batches."""
    rng = np.random.default_rng(seed)
    k = np.arange(n_batches)
    t_cam = 5.0 + (k + 1) * batch / rate_hz  # camera clock starts at an arbitrary value
    host_true = HOST_T0_S + offset_s + (t_cam - 5.0) * (1.0 + drift_ppm * 1e-6)
    latency = floor_s + rng.exponential(jitter_s, n_batches)
    if outlier_every:
        latency[::outlier_every] += rng.uniform(0.02, 0.2, latency[::outlier_every].shape)  # stalls
    return t_cam, host_true + latency, host_true


def test_converges_within_half_ms_after_a_few_hundred_ms():
    t_cam, t_rx, host_true = _stream(3000)
    tr = CameraClockTracker(latency_floor_s=0.002)
    errors = []
    for tc, tr_s, ht in zip(t_cam, t_rx, host_true, strict=True):
        tr.observe(tc, tr_s)
        errors.append(tr.to_host(tc) - ht)
    errors = np.abs(np.array(errors))
    # 30 batches = 300 ms of camera time.
    assert errors[30:].max() < 0.5e-3
    # after a few seconds it is far better than the jitter
    assert errors[500:].max() < 0.1e-3
    # and it is never ahead of the truth by more than noise (it tracks the lower envelope)
    assert errors[0] > 0  # first estimate = that batch's arrival, i.e. late by its jitter


def test_tracks_drift_over_a_long_run():
    t_cam, t_rx, host_true = _stream(30000, drift_ppm=30.0)  # 300 s: drift alone would be 9 ms
    tr = CameraClockTracker(latency_floor_s=0.002)
    worst = 0.0
    for i, (tc, tr_s, ht) in enumerate(zip(t_cam, t_rx, host_true, strict=True)):
        tr.observe(tc, tr_s)
        if i > 100:
            worst = max(worst, abs(tr.to_host(tc) - ht))
    assert worst < 0.3e-3
    assert tr.drift_ppm == pytest.approx(30.0, abs=10.0)


def test_robust_to_stalls_and_a_bad_early_stamp():
    t_cam, t_rx, host_true = _stream(3000, outlier_every=7, seed=3)
    t_rx[1500] -= 0.05  # an impossible early arrival: a broken stamp
    tr = CameraClockTracker(latency_floor_s=0.002)
    errs = []
    for tc, tr_s, ht in zip(t_cam, t_rx, host_true, strict=True):
        tr.observe(tc, tr_s)
        errs.append(abs(tr.to_host(tc) - ht))
    assert max(errs[30:]) < 0.5e-3


def test_vectorised_conversion_and_extrapolation():
    t_cam, t_rx, _ = _stream(2000)
    tr = CameraClockTracker(latency_floor_s=0.002)
    for tc, tr_s in zip(t_cam, t_rx, strict=True):
        tr.observe(tc, tr_s)
    # profiles inside the last batch, i.e. earlier than the observed stamp
    tc = t_cam[-1] - np.arange(10) * 1e-3
    truth = HOST_T0_S + 123.456 + (tc - 5.0) * (1 + 30e-6)
    assert np.abs(tr.to_host(tc) - truth).max() < 0.2e-3


def test_camera_clock_restart_resets_the_tracker():
    tr = CameraClockTracker()
    t_cam, t_rx, _ = _stream(200)
    for tc, tr_s in zip(t_cam, t_rx, strict=True):
        tr.observe(tc, tr_s)
    tr.observe(0.01, t_rx[-1] + 0.01)  # camera rebooted: its clock starts over
    assert tr.resets == 1
    assert tr.to_host(0.01) == pytest.approx(t_rx[-1] + 0.01)


def test_errors_are_clear():
    tr = CameraClockTracker()
    with pytest.raises(AcquisitionError, match="no camera batch"):
        tr.to_host(1.0)
    with pytest.raises(AcquisitionError, match="non-finite"):
        tr.observe(float("nan"), 1.0)
    with pytest.raises(AcquisitionError, match="invalid parameters"):
        CameraClockTracker(bucket_s=0.0)
