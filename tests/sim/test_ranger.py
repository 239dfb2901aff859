# The simulated Ranger: occlusion geometry, sensor effects, clock, drops, the realtime stream and its queue.
from __future__ import annotations

import asyncio
import itertools
import math
import time

import numpy as np
import pytest

from firmware_io.errors import CameraError
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.items import Item, cucumber_slice, lettuce_container
from firmware_io.sim.plant.ranger import SimRanger
from firmware_io.sim.plant.ranger_optics import WINDOW_FLOOR_MM, SensorModel, shadow_horizon_kernel
from firmware_io.sim.plant.world import Material, World

T0_S = 1000.0
SPEED_MM_S = 100.0
PITCH_MM = 0.2


def _box(world: World, x0, x1, y0, y1, height_mm, *, material=Material.MATTE, transparent=False):
    """Place a rigid rectangular slab covering x_b in [x0, x1], y_b in [y0, y1] (edges halfway between the
    local pixel centres, where the world composes them). A transparent slab has no opaque layer."""
    nu, nv = round((x1 - x0) / PITCH_MM), round((y1 - y0) / PITCH_MM)
    h = np.full((nu, nv), height_mm, np.float32)
    item = Item(kind="box", pitch_mm=PITCH_MM, height_mm=h, material=np.full((nu, nv), material, np.uint8),
                origin_uv_mm=(-(nu - 1) * PITCH_MM / 2, -(nv - 1) * PITCH_MM / 2), symmetry=2,
                artificial=True, opaque_mm=np.zeros_like(h) if transparent else None)
    return world.place(item, (x0 + x1) / 2, (y0 + y1) / 2, 0.0)


def _world(speed_mm_s=SPEED_MM_S, t0_s=T0_S) -> World:
    return World(Belt(t0_s, speed_mm_s))


def _quiet(**kw) -> SensorModel:
    base = dict(noise_sigma_mm=0.0, speckle_prob=0.0, drop_prob=0.0)
    base.update(kw)
    return SensorModel(**base)


def _ranger(world, **kw) -> SimRanger:
    kw.setdefault("t_ref_s", T0_S)
    kw.setdefault("clock_offset_s", 3.0)
    kw.setdefault("seed", 7)
    return SimRanger(world, **kw)


def _stack(batches):
    seq = np.concatenate([b.seq for b in batches])
    t_cam = np.concatenate([b.t_cam_s for b in batches])
    rng = np.concatenate([b.range_mm for b in batches])
    return seq, t_cam, rng


def _positions(cam, belt, t_cam):
    return np.asarray(belt.position_mm(cam.true_time_of(t_cam)))


def _column(cam, y_mm: float) -> int:
    return int(np.argmin(np.abs(cam.y_cols_mm - y_mm)))


@pytest.mark.parametrize(("tilt_deg", "side"),
                         [(35.0, "downstream"), (45.0, "downstream"), (30.0, "upstream")])
def test_box_shadow_has_length_h_tan_tilt_on_the_right_side(tilt_deg, side):
    world = _world()
    belt = world.belt
    h_mm, x0, x1 = 20.0, 50.0, 90.0
    _box(world, x0, x1, -40.0, 40.0, h_mm)
    cam = _ranger(world, tilt_deg=tilt_deg, camera_side=side, model=_quiet())
    _, t_cam, r = _stack(cam.profiles_between(T0_S, T0_S + 1.6))
    p = _positions(cam, belt, t_cam)
    col = r[:, _column(cam, 0.0)]
    shadow = np.isnan(col)
    expect_mm = h_mm * math.tan(math.radians(tilt_deg))
    tol_mm = 0.2 + 0.1  # raster pitch + profile spacing at 100 mm/s, 1 kHz
    assert shadow.any()
    lo, hi = p[shadow].min(), p[shadow].max()
    if side == "downstream":  # hidden behind the box: the belt just upstream of it (larger x_b)
        assert lo == pytest.approx(x1, abs=tol_mm)
        assert hi == pytest.approx(x1 + expect_mm, abs=tol_mm)
    else:
        assert hi == pytest.approx(x0, abs=tol_mm)
        assert lo == pytest.approx(x0 - expect_mm, abs=tol_mm)
    # One contiguous shadow; the box top and the rest of the belt are seen at their true height.
    assert np.all(np.diff(np.flatnonzero(shadow)) == 1)
    top = (p > x0 + 0.5) & (p < x1 - 0.5)
    assert np.all(col[top] == pytest.approx(h_mm, abs=0.03))
    assert np.all(col[~shadow & ~top & ((p < x0 - 0.5) | (p > x1 + 0.5))] == pytest.approx(0.0, abs=0.03))
    # A column beside the box sees no shadow at all.
    assert not np.isnan(r[:, _column(cam, 80.0)]).any()


def test_horizon_kernel_against_hand_computed_values():
    # One column: belt 0, a 2 mm post one pixel wide at row 2 (x in [1.5, 2.5]), pitch 1 mm, tilt 45 deg.
    # Row 4 at height 0 is 1.5 mm past the post's far edge: the ray has risen 1.5 mm there, below the 2 mm
    # top. Flat belt between row centres is linear, so a belt row only hides what lies a whole pitch below
    # the ray from its centre.
    opaque = np.zeros((7, 1), np.float32)
    opaque[2, 0] = 2.0
    hz = shadow_horizon_kernel(opaque, 1.0, 45.0, True)[:, 0]
    assert np.isneginf(hz[0])
    np.testing.assert_allclose(hz[1:], [-1.0, -1.0, 1.5, 0.5, -0.5, -1.0], atol=1e-6)
    hz_up = shadow_horizon_kernel(opaque, 1.0, 45.0, False)[:, 0]
    assert np.isneginf(hz_up[6])
    np.testing.assert_allclose(hz_up[:6], [0.5, 1.5, -1.0, -1.0, -1.0, -1.0], atol=1e-6)


@pytest.mark.parametrize(("slope", "hidden"), [(0.8, False), (1.2, True)])
def test_smooth_slope_is_hidden_only_when_steeper_than_the_ray(slope, hidden):
    # At 45 deg the ray rises 1 mm per mm. A smooth surface falling away from the camera (downstream camera:
    # falling toward larger x) at 0.8 mm/mm faces it and is seen; at 1.2 mm/mm it faces away and is not.
    # At a 0.5 mm pitch both slopes change less than CLIFF_MM per row: slopes, not edges.
    pitch = 0.5
    opaque = np.maximum(10.0 - slope * pitch * np.arange(12), 0.0).astype(np.float32)[:, None]
    hz = shadow_horizon_kernel(opaque, pitch, 45.0, True)[:, 0]
    on_slope = opaque[1:10, 0] > 0
    seen = opaque[1:10, 0] >= hz[1:10] - 1e-6
    assert on_slope.all()
    assert (not seen.any()) if hidden else seen.all()


def test_artificial_disc_top_within_noise_and_its_shadow():
    world = _world()
    belt = world.belt
    disc = cucumber_slice(np.random.default_rng(0), artificial=True)  # 35 mm x 5 mm, matte
    cx, cy = 60.0, 10.3
    world.place(disc, cx, cy, 0.0)
    cam = _ranger(world, model=SensorModel(speckle_prob=0.0, drop_prob=0.0))
    _, t_cam, r = _stack(cam.profiles_between(T0_S, T0_S + 1.2))
    p = _positions(cam, belt, t_cam)
    dist = np.hypot(p[:, None] - cx, cam.y_cols_mm[None, :] - cy)
    top = r[dist < 16.5]
    assert top.size > 3000 and np.isfinite(top).all()
    assert float(top.mean()) == pytest.approx(5.0, abs=0.02)
    assert float(top.std()) == pytest.approx(0.25, rel=0.1)  # 0.25 mm noise; quantisation adds ~0.2 %
    # The shadow: a crescent on the upstream side, at most 5 tan(35 deg) = 3.5 mm deep, nowhere else.
    hole = np.isnan(r)
    depth = p[:, None] - (cx + np.sqrt(np.clip(17.5**2 - (cam.y_cols_mm[None, :] - cy) ** 2, 0, None)))
    assert np.all(depth[hole] > -0.3) and np.all(depth[hole] < 5.0 * math.tan(math.radians(35.0)) + 0.3)
    centre_col = _column(cam, cy)
    assert np.isnan(r[:, centre_col]).sum() == pytest.approx(35, abs=3)  # 3.5 mm at 0.1 mm per profile
    # Bare belt: signed noise about 0 (the window floor is 2 mm below the belt), never a hole.
    belt_px = r[p > 85.0]
    assert np.isfinite(belt_px).all() and belt_px.min() >= WINDOW_FLOOR_MM
    assert float(belt_px.mean()) == pytest.approx(0.0, abs=0.02)


def test_container_walls_do_not_occlude_and_the_bed_is_seen():
    world = _world()
    belt = world.belt
    world.place(lettuce_container(np.random.default_rng(0), artificial=True), 120.0, 0.0, 0.0)  # 15 mm bed
    cam = _ranger(world, model=_quiet())
    _, t_cam, r = _stack(cam.profiles_between(T0_S, T0_S + 2.5))
    p = _positions(cam, belt, t_cam)
    cols = np.abs(cam.y_cols_mm) < 50.0
    bed = r[np.ix_((p > 40.0) & (p < 200.0), cols)]
    assert float(np.nanmedian(bed)) == pytest.approx(15.0, abs=0.05)
    assert np.isfinite(bed).mean() > 0.99
    # Upstream of the container the 15 mm bed hides 10.5 mm of belt (to x_b ~219); an opaque 40 mm wall
    # would hide 28 mm (to ~238), the transparent one hides nothing.
    after = r[np.ix_((p > 220.0) & (p < 236.0), cols)]
    assert np.isfinite(after).all() and float(np.abs(after).max()) < 1.5
    # The walls themselves: mostly no return, some returns between belt and wall top.
    wall = r[np.ix_((p > 30.3) & (p < 31.2), cols)]
    assert 0.5 < np.isnan(wall).mean() < 0.7
    assert np.nanmax(wall) > 10.0


def test_empty_world_is_bare_belt_with_noise():
    belt = Belt(T0_S, SPEED_MM_S)
    cam = _ranger(World(belt), model=SensorModel(speckle_prob=0.0))
    _, _, r = _stack(cam.profiles_between(T0_S, T0_S + 0.3))
    assert np.isfinite(r).all()
    assert float(r.mean()) == pytest.approx(0.0, abs=0.01)  # signed noise, not clipped at the belt
    assert float(r.std()) == pytest.approx(0.25, rel=0.1)
    assert float((r < 0.0).mean()) == pytest.approx(0.46, abs=0.04)  # N(0, 0.25) below -0.025 mm
    assert float(np.percentile(r, 99)) == pytest.approx(0.25 * 2.33, abs=0.1)
    assert cam.optics.renders == 0


def test_speckle_outliers_rate_and_size():
    world = _world()
    _box(world, 0.0, 230.0, -130.0, 130.0, 40.0)  # flat 40 mm plateau under the whole run
    cam = _ranger(world, model=_quiet(speckle_prob=0.01))
    _, _, r = _stack(cam.profiles_between(T0_S + 0.1, T0_S + 2.1))
    dev = np.abs(r - 40.0)
    out = dev > 1.0
    assert out.mean() == pytest.approx(0.01, rel=0.15)
    assert dev[out].min() >= 5.0 - 0.05 and dev[out].max() <= 30.0 + 0.05
    assert (r[out] > 40.0).mean() == pytest.approx(0.5, abs=0.1)


@pytest.mark.parametrize(("material", "expect"),
                         [(Material.GLOSSY, 0.3), (Material.DARK, 0.5), (Material.MATTE, 0.0)])
def test_missing_returns_on_glossy_and_dark(material, expect):
    world = _world()
    belt = world.belt
    _box(world, 20.0, 180.0, -100.0, 100.0, 1.0, material=material)
    cam = _ranger(world, model=_quiet())
    _, t_cam, r = _stack(cam.profiles_between(T0_S, T0_S + 2.0))
    p = _positions(cam, belt, t_cam)
    inner = r[np.ix_((p > 22.0) & (p < 178.0), np.abs(cam.y_cols_mm) < 98.0)]
    assert np.isnan(inner).mean() == pytest.approx(expect, abs=0.02)


def test_transparent_wall_returns_and_does_not_occlude():
    world = _world()
    belt = world.belt
    # A 2 mm transparent wall, 29 mm tall, on a 1 mm opaque floor: opaque surface 1 mm, top 30 mm.
    _box(world, 40.0, 70.0, -100.0, 100.0, 1.0)
    _box(world, 50.0, 52.0, -100.0, 100.0, 29.0, material=Material.TRANSPARENT, transparent=True)
    cam = _ranger(world, model=_quiet())
    _, t_cam, r = _stack(cam.profiles_between(T0_S, T0_S + 1.0))
    p = _positions(cam, belt, t_cam)
    cols = np.abs(cam.y_cols_mm) < 98.0
    wall = r[np.ix_((p > 50.3) & (p < 51.7), cols)]
    missing = np.isnan(wall).mean()
    floor = np.isclose(wall, 1.0, atol=0.03).mean()
    spurious = ((wall > 1.03) & (wall <= 30.0)).mean()
    assert missing == pytest.approx(0.6, abs=0.05)
    assert spurious == pytest.approx(0.25, abs=0.05)
    assert floor == pytest.approx(0.15, abs=0.04)
    # The 30 mm glass wall casts no shadow on the floor behind it.
    behind = r[np.ix_((p > 52.3) & (p < 69.0), cols)]
    assert np.isfinite(behind).all()


def test_reversal_sees_the_same_surface_and_shadow_in_the_belt_frame():
    # Forward at 100 mm/s, then reverse from t = 1 s: p rises to ~105 mm and comes back.
    world = World(Belt.scripted(T0_S, [(0.0, 100.0), (1.0, -100.0)]))
    belt = world.belt
    _box(world, 40.0, 60.0, -20.0, 20.0, 8.0)
    cam = _ranger(world, model=_quiet())
    _, t_cam, r = _stack(cam.profiles_between(T0_S, T0_S + 2.2))
    p = _positions(cam, belt, t_cam)
    col = r[:, _column(cam, 0.0)]
    t_rel = cam.true_time_of(t_cam) - T0_S
    fwd, back = t_rel < 1.0, t_rel > 1.2
    assert p[back].min() < 30.0  # really came back past the box
    for sel in (fwd, back):
        shadow = np.isnan(col) & sel
        assert p[shadow].min() == pytest.approx(60.0, abs=0.3)
        assert p[shadow].max() == pytest.approx(60.0 + 8.0 * math.tan(math.radians(35.0)), abs=0.3)
        on_top = sel & (p > 41.0) & (p < 59.0)
        assert on_top.sum() > 100 and np.all(col[on_top] == pytest.approx(8.0, abs=0.03))


def test_clock_offset_drift_and_rate():
    belt = Belt(T0_S, SPEED_MM_S)
    cam = _ranger(World(belt), clock_offset_s=-4.5, drift_ppm=1000.0, rate_hz=2000.0, model=_quiet())
    batches = cam.profiles_between(T0_S + 5.0, T0_S + 6.0)
    seq, t_cam, _ = _stack(batches)
    # A drifting clock that runs fast packs 2000 * (1 + 1e-3) profiles into one true second.
    assert seq.size in (2001, 2002, 2003) and np.all(np.diff(seq.astype(np.int64)) == 1)
    np.testing.assert_allclose(np.diff(t_cam), 1.0 / 2000.0, atol=2e-6)
    # t_cam = (t_true - t_ref) * (1 + drift) + offset, at the first profile exposed at or after T0 + 5 s.
    assert t_cam[0] == pytest.approx(5.0 * 1.001 - 4.5, abs=1.0 / 2000.0 + 1e-6)
    for b in batches:
        lat = b.t_rx_s - cam.true_time_of(b.t_cam_s[-1])
        assert cam.model.latency_min_s - 2e-6 <= lat <= cam.model.latency_max_s + 2e-6
    assert all(b2.t_rx_s >= b1.t_rx_s for b1, b2 in itertools.pairwise(batches))


def test_default_offset_is_seconds_and_seeded():
    belt = Belt(T0_S, SPEED_MM_S)
    a, b, c = (SimRanger(World(belt), seed=s) for s in (1, 1, 2))
    assert a.clock_offset_s == b.clock_offset_s != c.clock_offset_s
    assert 2.0 <= abs(a.clock_offset_s) <= 10.0


def test_random_drops_and_bursts_leave_seq_gaps_and_wrap():
    belt = Belt(T0_S, SPEED_MM_S)
    cam = _ranger(World(belt), model=_quiet(drop_prob=0.01), seq_start=2**32 - 500)
    cam.drop_burst(50, t_s=T0_S + 1.0)
    seq, t_cam, r = _stack(cam.profiles_between(T0_S, T0_S + 2.0))
    gaps = (np.diff(seq.astype(np.int64)) % 2**32) - 1
    assert np.all(gaps >= 0)
    n_exposed = math.ceil(2.0 * cam.cam_rate_per_true_s)
    assert int(gaps.sum()) == cam.dropped_profiles == n_exposed - seq.size
    assert 50 + 5 < cam.dropped_profiles < 50 + 40
    assert seq.min() < 1000 < 2**32 - 1000 < seq.max()  # wrapped through 2**32
    # The burst: a gap of at least 50 right at T0 + 1 s.
    big = np.flatnonzero(gaps >= 50)
    assert big.size == 1
    t_gap = cam.true_time_of(t_cam[big[0]])
    assert T0_S + 1.0 - 2e-3 <= t_gap <= T0_S + 1.0
    assert r.shape == (seq.size, 179)


def test_offline_is_deterministic_however_the_span_is_cut():
    world = _world()
    _box(world, 10.0, 60.0, -30.0, 30.0, 8.0, material=Material.GLOSSY)
    whole = _stack(_ranger(world).profiles_between(T0_S, T0_S + 0.8))
    cam = _ranger(world)
    cut_s = T0_S + 0.3337
    parts = _stack(cam.profiles_between(T0_S, cut_s) + cam.profiles_between(cut_s, T0_S + 0.8))
    for a, b in zip(whole, parts, strict=True):
        np.testing.assert_array_equal(a, b)


def test_stall_holds_delivery_then_releases_together():
    belt = Belt(T0_S, SPEED_MM_S)
    cam = _ranger(World(belt), model=_quiet())
    cam.stall(0.2, t_s=T0_S + 0.3)
    batches = cam.profiles_between(T0_S, T0_S + 1.0)
    t_last = np.array([cam.true_time_of(b.t_cam_s[-1]) for b in batches]) - T0_S
    t_rx = np.array([b.t_rx_s for b in batches]) - T0_S
    held = t_rx - t_last > 0.01
    assert np.all(held[(t_last >= 0.3) & (t_last < 0.5 - 0.003)])
    assert held.sum() <= 21  # 20 batches in 0.2 s, one more if its latency carried it into the stall
    assert np.all((t_rx[held] > 0.5) & (t_rx[held] <= 0.5 + cam.model.latency_max_s + 1e-9))
    assert np.all(t_last[held] < 0.5)


def test_configure_validates_names_and_values():
    cam = _ranger(World(Belt(T0_S, SPEED_MM_S)))
    assert cam.configure(glossy_missing_prob=0.9).glossy_missing_prob == 0.9
    with pytest.raises(ValueError, match="unknown setting"):
        cam.configure(glossy_miss=0.9)
    with pytest.raises(ValueError, match="probability"):
        cam.configure(dark_missing_prob=1.5)
    with pytest.raises(ValueError, match="tilt_deg"):
        SimRanger(World(Belt(T0_S)), tilt_deg=80.0)
    with pytest.raises(ValueError, match="camera_side"):
        SimRanger(World(Belt(T0_S)), camera_side="left")


def test_window_is_not_rerendered_every_batch_and_follows_the_version():
    world = _world()
    _box(world, 0.0, 400.0, -10.0, 10.0, 3.0)
    cam = _ranger(world, model=_quiet())
    cam.profiles_between(T0_S, T0_S + 3.0)  # 300 mm of travel, 300 batches
    assert 1 <= cam.optics.renders <= 4
    n = cam.optics.renders
    _box(world, 320.0, 330.0, -10.0, 10.0, 9.0)
    _, _, r = _stack(cam.profiles_between(T0_S + 3.21, T0_S + 3.29))
    assert cam.optics.renders == n + 1
    assert np.all(r[:, _column(cam, 0.0)] == pytest.approx(3.0 + 9.0, abs=0.03))  # resting on the slab


# ---- realtime ---------------------------------------------------------------------------------------


async def _collect(cam, duration_s):
    got, arrivals = [], []

    async def reader():
        async for b in cam.batches():
            got.append(b)
            arrivals.append(time.time())

    await cam.start()
    task = asyncio.create_task(reader())
    await asyncio.sleep(duration_s)
    await cam.stop()
    await asyncio.wait_for(task, timeout=2.0)  # the iterator ends after stop()
    return got, arrivals


@pytest.mark.asyncio
async def test_realtime_rate_and_clean_stop():
    belt = Belt(time.time(), SPEED_MM_S)
    world = World(belt)
    _box(world, 20.0, 40.0, -20.0, 20.0, 6.0)
    cam = SimRanger(world, rate_hz=1000.0, batch_size=10, model=_quiet())
    got, arrivals = await _collect(cam, 0.5)
    assert 40 <= len(got) <= 52
    seq = np.concatenate([b.seq for b in got]).astype(np.int64)
    assert np.all(np.diff(seq) == 1)
    assert all(len(b) == 10 for b in got[1:])
    lateness = np.array(arrivals) - np.array([b.t_rx_s for b in got])
    assert lateness.min() > -1e-3 and np.median(lateness) < 0.01
    t_cam = np.concatenate([b.t_cam_s for b in got])
    span = cam.true_time_of(t_cam[-1]) - cam.true_time_of(t_cam[0])
    assert (seq.size - 1) / span == pytest.approx(1000.0 * (1 + 30e-6), rel=1e-6)
    await cam.stop()  # twice is fine


@pytest.mark.asyncio
async def test_realtime_stall_then_burst_delivery():
    cam = SimRanger(World(Belt(time.time())), rate_hz=1000.0, batch_size=10, model=_quiet())
    await cam.start()
    cam.stall(0.15, t_s=time.time() + 0.1)
    got, arrivals = [], []

    async def reader():
        async for b in cam.batches():
            got.append(b)
            arrivals.append(time.time())

    task = asyncio.create_task(reader())
    await asyncio.sleep(0.4)
    await cam.stop()
    await asyncio.wait_for(task, timeout=2.0)
    gaps = np.diff(arrivals)
    assert gaps.max() > 0.12  # nothing arrived during the stall
    burst = int(np.argmax(gaps)) + 1
    assert np.sum(np.diff(arrivals[burst:burst + 12]) < 0.003) >= 8  # then the held batches came at once
    seq = np.concatenate([b.seq for b in got]).astype(np.int64)
    assert np.all(np.diff(seq) == 1)  # a stall delays, it does not lose


@pytest.mark.asyncio
async def test_realtime_full_queue_drops_oldest_and_counts():
    cam = SimRanger(World(Belt(time.time())), rate_hz=2000.0, batch_size=5, queue_maxsize=3,
                    model=_quiet())
    await cam.start()
    await asyncio.sleep(0.15)  # nobody reads: ~60 batches into a queue of 3
    await cam.stop()
    got = [b async for b in cam.batches()]
    assert len(got) == 3
    assert cam.overflow_batches >= 40 and cam.overflow_batches == cam.delivered_batches - 3
    seq = np.concatenate([b.seq for b in got]).astype(np.int64)
    assert np.all(np.diff(seq) == 1)  # the newest three, consecutive
    assert got[-1].t_rx_s > time.time() - 0.02


@pytest.mark.asyncio
async def test_a_camera_task_late_beyond_its_queue_loses_batches_as_overflow_not_images_them_late():
    """The camera exposes on time: when its own task runs late (a starved host), the batches beyond what its
    host queue holds are lost and counted, a seq gap for the reader, rather than imaged late."""
    cam = SimRanger(World(Belt(time.time())), rate_hz=1000.0, batch_size=10, queue_maxsize=4, model=_quiet())
    await cam.start()
    got = []

    async def reader():
        async for b in cam.batches():
            got.append(b)

    task = asyncio.create_task(reader())
    await asyncio.sleep(0.1)
    time.sleep(0.3)  # the loop blocked: about 30 batches' exposures pass with nobody producing them
    await asyncio.sleep(0.1)
    await cam.stop()
    await asyncio.wait_for(task, timeout=2.0)
    assert cam.overflow_batches >= 20
    seq = np.concatenate([b.seq for b in got]).astype(np.int64)
    steps = np.diff(seq)
    assert steps.max() >= 200 and np.sum(steps != 1) <= 2  # one gap where the batches were lost


@pytest.mark.asyncio
async def test_realtime_failure_surfaces_as_camera_error():
    class Broken(World):
        def render(self, *a):
            raise RuntimeError("render exploded")

    world = Broken(Belt(time.time() - 1.0))
    _box(world, 0.0, 400.0, -10.0, 10.0, 3.0)
    cam = SimRanger(world)
    await cam.start()
    with pytest.raises(CameraError, match="render exploded"):
        async for _ in cam.batches():
            pass
    await cam.stop()


@pytest.mark.asyncio
async def test_batches_before_start_is_an_error():
    cam = SimRanger(World(Belt(time.time())))
    with pytest.raises(CameraError, match="start"):
        async for _ in cam.batches():
            pass
