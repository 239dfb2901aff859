# `appliance bench soak`: fed substrates matched against the scanned items' belt spans, the context kept for
# one that no scan covered, and the tracemalloc attribution line (no daemon: fakes of the plant's truth).
from __future__ import annotations

import argparse
import tracemalloc
from types import SimpleNamespace

import numpy as np
import pytest

from firmware_io.sim.bench import soak


def fed(index: int, t_s: float, x_lo_mm: float, x_hi_mm: float) -> SimpleNamespace:
    return SimpleNamespace(index=index, t_s=t_s,
                           placed=SimpleNamespace(bbox_b_mm=lambda: (x_lo_mm, x_hi_mm, -50.0, 50.0)))


def plant(substrates: list[SimpleNamespace]) -> SimpleNamespace:
    robot = SimpleNamespace(placed=[], executed=[], picked_from=[], naks=[])
    gate = SimpleNamespace(diverted=[object() for _ in range(3 * soak.PLANT_RECORDS_KEPT)])
    return SimpleNamespace(feeder=SimpleNamespace(fed=substrates), robot=robot, reject_gate=gate)


def scan(item: int, x0_mm: float, length_mm: float) -> SimpleNamespace:
    return SimpleNamespace(item_index=item, belt_x0_mm=x0_mm, length_mm=length_mm)


def no_context(t_s: float) -> dict:
    return {}


def test_a_substrate_no_scan_covers_is_listed_and_one_scan_over_two_is_counted():
    m = soak.SubstrateMatch()
    m.fed(plant([fed(1, 0.0, 100.0, 260.0), fed(2, 10.0, 1100.0, 1260.0), fed(3, 20.0, 2100.0, 2260.0),
                 fed(4, 30.0, 2300.0, 2450.0)]))
    m.scanned(scan(1, 90.0, 180.0))  # the first, with its margins
    m.scanned(scan(2, 2090.0, 370.0))  # the third and the fourth as one item
    m.settle(1000.0, 0.0, around=lambda t_s: {"fed_at": t_s, "gaps": 0, "rows_missing": 0})
    s = m.summary()
    assert s["matched"] == 3 and s["unscanned"] == 1 and s["merged_scans"] == 1 and s["pending"] == 0
    assert s["unscanned_near_gap"] == 0  # nothing the daemon counted covers it
    (lost,) = s["unscanned_first"]
    assert lost["index"] == 2 and lost["x_mm"] == [1100.0, 1260.0]
    assert lost["t_fed_h"] == pytest.approx(10.0 / 3600.0, abs=1e-4) and lost["fed_at"] == 10.0


def test_substrates_wait_until_they_settle_or_the_run_ends():
    m = soak.SubstrateMatch()
    m.fed(plant([fed(1, 0.0, 100.0, 260.0), fed(2, 100.0, 1100.0, 1260.0)]))
    m.scanned(scan(1, 90.0, 180.0))
    m.settle(soak.SETTLE_S + 50.0, 0.0, around=no_context)  # the second was fed 70 s ago: not judged yet
    assert m.summary()["matched"] == 1 and m.summary()["unscanned"] == 0 and m.summary()["pending"] == 1
    m.settle(soak.SETTLE_S + 60.0, 0.0, around=lambda t_s: {"gaps": 1, "rows_missing": 240}, all_=True)
    assert m.summary()["unscanned"] == 1 and m.summary()["pending"] == 0
    assert m.summary()["unscanned_near_gap"] == 1  # a gap was counted as it passed
    m.fed(plant([fed(1, 0.0, 100.0, 260.0), fed(2, 100.0, 1100.0, 1260.0)]))  # seen before: not again
    assert m.summary()["pending"] == 0


def test_every_substrate_is_matched_though_the_plant_records_are_trimmed():
    n = 3 * soak.PLANT_RECORDS_KEPT
    sim = plant([fed(k, float(k), 1000.0 * k, 1000.0 * k + 150.0) for k in range(1, n + 1)])
    m, tally = soak.SubstrateMatch(), soak.PlantTally()
    tally.update(sim, keep_all=False, match=m)
    assert len(sim.feeder.fed) == soak.PLANT_RECORDS_KEPT and tally.fed == n
    # the reject gate's diverted items (rasters and all) are trimmed too, and counted
    assert len(sim.reject_gate.diverted) == soak.PLANT_RECORDS_KEPT and tally.diverted == n
    for k in range(1, n + 1):
        m.scanned(scan(k, 1000.0 * k - 10.0, 170.0))
    m.settle(1e6, 0.0, around=no_context)
    assert m.summary()["matched"] == n and m.summary()["unscanned"] == 0


def test_the_scans_kept_for_matching_are_bounded():
    m = soak.SubstrateMatch()
    for k in range(soak.SCANS_KEPT + 100):
        m.scanned(scan(k, 10.0 * k, 5.0))
    assert len(m.scans) == soak.SCANS_KEPT and m.scans[0][2] == 100


def test_the_context_of_a_window_is_the_worst_lag_and_what_the_acquisition_counted_in_it():
    args = argparse.Namespace(seed=1, profile_sampling=False)
    s = soak.Soak(args, state_dir=None)  # type: ignore[arg-type]
    acq = SimpleNamespace(**{k: 0 for k in soak.LOOK_COUNTERS})
    tracker = SimpleNamespace(latest=None, ticks_per_mm=40.0)
    svc = SimpleNamespace(acq_stats=acq, tracker=tracker)
    sim = SimpleNamespace(camera=SimpleNamespace(overflow_batches=0),
                          belt=SimpleNamespace(position_mm=lambda t_s: 500.0))
    s._look_at_acquisition(svc, sim)
    s.lag.lags_wall_s.extend([0.002, 0.250, 0.010])
    acq.profiles_unpaired, acq.gaps, sim.camera.overflow_batches = 40, 1, 2
    s._look_at_acquisition(svc, sim)
    s.lag.lags_wall_s = [0.001]  # folded by a sample: a new list
    tracker.latest = (0.0, 40 * 380)  # the daemon's newest position 120 mm behind the belt's
    s._look_at_acquisition(svc, sim)
    assert [round(x[1], 3) for x in s.looks] == [0.0, 0.25, 0.001]
    t0, t1 = s.looks[0][0], s.looks[-1][0]
    got = s.around(t0, t1)
    assert got["lag_max_wall_ms"] == 250.0 and got["profiles_unpaired"] == 40 and got["gaps"] == 1
    assert got["camera_overflow_batches"] == 2 and got["items_dropped"] == 0
    assert got["encoder_behind_max_mm"] == 120.0 and got["rows_behind_max_mm"] is None
    assert s.around(t1 + 1.0, t1 + 2.0) == {}


def test_tracemalloc_names_the_project_line_behind_a_library_allocation():
    tb = tracemalloc.Traceback((("/usr/lib/python3/json/encoder.py", 200),
                                ("/repo/appliance/records/model.py", 42),
                                ("/repo/appliance/daemon/service.py", 7)))
    assert soak.where_allocated(tb) == ("/usr/lib/python3/json/encoder.py:200 <- "
                                        "/repo/appliance/records/model.py:42")
    ours = tracemalloc.Traceback((("/repo/appliance/daemon/pipeline.py", 308),))
    assert soak.where_allocated(ours) == "/repo/appliance/daemon/pipeline.py:308"


def soak_with(samples: list[tuple[float, float, int]], warmup_h: float = 0.5) -> soak.Soak:
    """A Soak whose samples are (t_h, RSS floor MB, product records held), plus the drain's sample."""
    s = soak.Soak(argparse.Namespace(seed=1, profile_sampling=False, warmup_hours=warmup_h),
                  state_dir=None)  # type: ignore[arg-type]
    for t_h, floor_mb, records in [*samples, samples[-1]]:
        s.samples.append({"t_h": t_h, "rss_floor_mb": floor_mb,
                          "bounded": {"product_records": records, "belt_tracker_samples": soak.TRACKER_KEEP,
                                      "latencies_kept": records}})
    return s


def filling(leak_mb_per_h: float) -> list[tuple[float, float, int]]:
    """Product records filling to their bound at 3 h (1 MB an hour meanwhile), then turning over; a leak
    on top all along; the floor's scatter of +-0.3 MB."""
    out = []
    for k in range(49):
        t_h = k / 6.0
        records = min(soak.RECORDS_KEPT, round(soak.RECORDS_KEPT * t_h / 3.0))
        out.append((t_h, 250.0 + min(t_h, 3.0) + leak_mb_per_h * t_h + 0.3 * (-1) ** k, records))
    return out


@pytest.mark.parametrize("leak_mb_per_h", [0.0, 0.6])
def test_the_floor_growth_after_the_bounded_histories_filled_is_the_leak_alone(leak_mb_per_h):
    f = soak_with(filling(leak_mb_per_h))._floor_figures()
    assert f["bounded_full_at_h"]["product_records"] == pytest.approx(3.0)
    # After the warm-up the fill and the leak together; after the fill, only what grows without a bound.
    assert f["rss_floor_growth_mb_per_h"] > leak_mb_per_h + 0.15
    assert f["rss_floor_growth_after_full_mb_per_h"] == pytest.approx(leak_mb_per_h, abs=0.1)
    assert 0 < f["rss_floor_growth_after_full_se_mb_per_h"] < 0.1
    assert f["rss_floor_after_full_samples"] == 31  # 3 h to 8 h, every 10 min


def test_no_growth_after_the_fill_is_claimed_when_a_history_never_filled():
    f = soak_with([(k / 6.0, 250.0 + k, 10 * k) for k in range(12)])._floor_figures()
    assert f["bounded_full_at_h"]["product_records"] is None
    assert np.isnan(f["rss_floor_growth_after_full_mb_per_h"]) and f["rss_floor_after_full_samples"] == 0
    assert f["rss_floor_growth_mb_per_h"] == pytest.approx(6.0)


def test_retained_memory_counts_what_the_root_alone_holds():
    shared = np.zeros(250_000, np.float64)  # 2 MB the records only point at
    records = [{"plan": np.ones(12_500, np.float64), "template": shared} for _ in range(4)]  # 0.1 MB each
    alone = soak.retained_mb(records, shared=(shared,))
    assert 0.4 <= alone < 0.45
    assert soak.retained_mb(records) > alone + 1.9  # without the shared one marked, it is counted once


class _Held:
    pass


def test_the_census_shows_the_type_whose_live_objects_grew():
    before = soak.census()
    held = [_Held() for _ in range(5_000)]
    growth = soak.census_growth(before, soak.census(), top=3)
    assert any(line.endswith(")") and "(+5000) _Held (" in line for line in growth), growth
    assert len(held) == 5_000


def test_the_census_counts_an_object_whose_every_attribute_raises():
    import canopen

    node = canopen.RemoteNode(5, None)  # its network is canopen's placeholder: any attribute raises
    counted = soak.census()
    assert counted["RemoteNode"][0] >= 1 and node.id == 5
