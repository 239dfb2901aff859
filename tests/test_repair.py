# Repair into the system frame: filtering, isotropic NaN-aware resampling, pass-through, refusals.
from __future__ import annotations

import numpy as np
import pytest

from appliance.errors import ImagingError
from appliance.imaging.repair import RepairParams, repair_scan, resample_isotropic
from appliance.scanfile import Scan


def _disc_scan(rng, *, x_pitch=0.5, y_pitch=1.4, r_mm=20.0, h_mm=5.0, cx=40.0, cy=50.0):
    nr, nc = int(80 / x_pitch), int(100 / y_pitch)
    x = np.arange(nr)[:, None] * x_pitch
    y = np.arange(nc)[None, :] * y_pitch
    inside = (x - cx) ** 2 + (y - cy) ** 2 <= r_mm**2
    truth = np.where(inside, h_mm, 0.0).astype(np.float32)
    seen = truth + rng.normal(0, 0.1, truth.shape).astype(np.float32)
    # shadow behind the disc along x: the first 3.5 mm of belt after its trailing edge
    trailing = inside & ~np.roll(inside, -1, axis=0)
    for i, j in zip(*np.nonzero(trailing), strict=True):
        seen[i + 1:i + 1 + int(3.5 / x_pitch), j] = np.nan
    return Scan(seen, x_pitch, y_pitch, {"frame": "scanner", "repaired": False, "belt_x0_mm": 1234.5}), inside


def test_raw_scan_becomes_an_isotropic_repaired_scan():
    rng = np.random.default_rng(0)
    scan, _ = _disc_scan(rng)
    out = repair_scan(scan)
    assert (out.x_pitch_mm, out.y_pitch_mm) == (0.5, 0.5)
    assert out.meta["frame"] == "system" and out.meta["repaired"] is True
    assert out.meta["belt_x0_mm"] == 1234.5
    nr, nc = scan.shape
    assert out.shape == (nr, int(np.floor((nc - 1) * 1.4 / 0.5 + 1e-6)) + 1)
    assert np.isfinite(out.range_mm).mean() > 0.99  # shadows filled
    # the disc keeps its size and place in mm
    x = np.arange(out.shape[0])[:, None] * 0.5
    y = np.arange(out.shape[1])[None, :] * 0.5
    top = out.range_mm > 2.5
    area = top.sum() * 0.25
    assert area == pytest.approx(np.pi * 20.0**2, rel=0.02)
    cx = (np.broadcast_to(x, top.shape)[top]).mean()
    cy = (np.broadcast_to(y, top.shape)[top]).mean()
    assert abs(cx - 40.0) < 0.2 and abs(cy - 50.0) < 0.2


def test_bilinear_is_exact_on_a_plane_and_nan_aware():
    x = np.arange(30)[:, None] * 0.5
    y = np.arange(20)[None, :] * 1.4
    plane = (2.0 + 0.1 * x + 0.05 * y).astype(np.float32)
    out = resample_isotropic(plane, 0.5, 1.4, 0.5)
    xo = np.arange(out.shape[0])[:, None] * 0.5
    yo = np.arange(out.shape[1])[None, :] * 0.5
    np.testing.assert_allclose(out, 2.0 + 0.1 * xo + 0.05 * yo, atol=1e-5)
    holed = plane.copy()
    holed[10:14, 5:9] = np.nan
    out = resample_isotropic(holed, 0.5, 1.4, 0.5)
    assert np.isnan(out[11:13, int(6 * 1.4 / 0.5) + 1:int(8 * 1.4 / 0.5)]).all()  # the hole stays a hole
    ok = np.isfinite(out)
    err = np.abs(out - (2.0 + 0.1 * xo + 0.05 * yo))[ok]
    # beside the hole the valid corners are renormalised: off the plane by at most one source step
    assert err.max() < 0.05 * 1.4 + 0.1 * 0.5
    assert np.median(err) < 1e-5


def test_repaired_system_scan_passes_through_and_other_pitch_is_only_resampled():
    img = np.zeros((40, 40), np.float32)
    img[20, 20] = 9.0  # a spike the filters would remove
    done = Scan(img, 0.5, 0.5, {"frame": "system", "repaired": True, "belt_x0_mm": 10.0})
    assert repair_scan(done) is done
    coarse = Scan(img, 1.0, 1.0, {"frame": "system", "repaired": True, "belt_x0_mm": 10.0})
    out = repair_scan(coarse)
    assert out.shape == (79, 79) and out.range_mm[40, 40] == 9.0  # resampled, not filtered
    raw = Scan(img, 0.5, 0.5, {"frame": "scanner", "repaired": False})
    assert repair_scan(raw).range_mm[20, 20] == 0.0  # a raw scan is filtered


def test_refusals_are_clear():
    empty = Scan(np.full((5, 5), np.nan, np.float32), 0.5, 1.4)
    with pytest.raises(ImagingError, match="no data"):
        repair_scan(empty)
    ok = Scan(np.zeros((5, 5), np.float32), 0.5, 1.4)
    with pytest.raises(ImagingError, match="system_pitch_mm"):
        repair_scan(ok, system_pitch_mm=0.0)
    with pytest.raises(ImagingError, match="unknown scan frame"):
        repair_scan(Scan(np.zeros((5, 5), np.float32), 0.5, 1.4, {"frame": "robot"}))
    with pytest.raises(ImagingError, match="min_weight"):
        RepairParams(min_weight=0.0)
