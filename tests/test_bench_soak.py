# `appliance bench soak`: a short soak through the command (its figures and counter checks), and the checks,
# the bounded loop-lag record and the plant-record trimming on their own.
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from types import SimpleNamespace

import daemon_sim
import numpy as np
import pytest

from appliance.config.profiles import load_cell_profile
from appliance.daemon.device_tasks import TRACKER_KEEP
from appliance.daemon.pipeline import RECORDS_KEPT
from appliance.daemon.service import SCAN_QUEUE_MAXSIZE
from appliance.imaging.acquisition import MAX_PENDING_ITEMS
from appliance.motion.queue import BUFFER_TIME_HIGH_S, DEFAULT_MAX_JOBS
from firmware_io.sim.bench import soak

HOURS = 0.02  # 72 simulated seconds
TIME_SCALE = 4.0
INTERVAL_S = 10.0  # about what the arm needs per product
SAMPLE_MIN = 0.5
JOB_TIME_MAX_S = 5.0  # a pick and a place at most; the time ahead exceeds the bound by the job last let in


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("soak")
    state = tmp / "state"
    daemon_sim.store_all(load_cell_profile(daemon_sim.PROFILES / "cell_sim.toml"), state)
    proc = subprocess.run(
        [sys.executable, "-m", "appliance.cli", "bench", "soak", "--state-dir", str(state),
         "--hours", str(HOURS), "--time-scale", str(TIME_SCALE), "--interval", str(INTERVAL_S),
         "--sample-min", str(SAMPLE_MIN),
         "--warmup-hours", "0", "--json"],
        capture_output=True, text=True, timeout=100)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (tmp / "soak.json").write_text(proc.stdout)
    return json.loads(proc.stdout), proc.stderr


def test_a_short_soak_reports_every_figure(figures):
    f, log = figures
    for key in ("time_scale", "sim_h", "wall_s", "cpu_s", "samples", "rss_first_mb", "rss_last_mb",
                "rss_growth_mb_per_h", "rss_series_mb", "queue_max", "handles_first", "handles_last",
                "handles", "counters", "checks", "consistent", "loop_lag", "skipped_late_fraction",
                "daemon_exit_code", "error", "substrates", "behind_belt_max_mm",
                "rss_floor_growth_after_full_mb_per_h"):
        assert key in f, key
    assert f["time_scale"] == TIME_SCALE and f["error"] == "" and f["daemon_exit_code"] == 0
    assert f["sim_h"] >= HOURS - 1e-3
    # a sample at the start, every SAMPLE_MIN, and one after the drain; each also a progress line
    assert f["samples"] >= int(HOURS * 60 / SAMPLE_MIN) + 1
    assert log.count("soak ") >= f["samples"]
    assert np.isfinite(f["rss_growth_mb_per_h"]) and f["rss_first_mb"] > 50
    lag = f["loop_lag"]
    assert lag["samples"] > 100 and 0 <= lag["p50_wall_ms"] <= lag["p99_wall_ms"] <= lag["max_wall_ms"] + 0.25
    assert lag["p99_cell_ms"] == pytest.approx(lag["p99_wall_ms"] * TIME_SCALE, abs=0.1)


def test_the_counters_add_up_and_match_the_plant(figures):
    f, _ = figures
    c = f["counters"]
    assert f["consistent"], f["checks"]
    assert {x["check"] for x in f["checks"]} == {"placements", "jobs", "in_flight", "products", "records",
                                                 "truth_placed", "truth_dropped", "truth_fed"}
    assert all(x["ok"] for x in f["checks"])
    fed = HOURS * 3600 / INTERVAL_S
    assert c["truth_substrates_fed"] >= fed - 1 and c["items_scanned"] == c["truth_substrates_fed"]
    assert f["substrates"]["unscanned"] == 0 and f["substrates"]["matched"] == c["truth_substrates_fed"]
    assert c["products_planned"] >= 0.9 * c["items_scanned"]
    assert c["placements_planned"] == 3 * c["products_planned"]  # product A: three slices each
    assert c["placed"] >= 0.5 * c["placements_planned"] and c["in_flight"] == 0  # a loaded host skips some
    assert c["placed"] == c["truth_components_placed"]


def test_queues_stay_within_their_bounds_and_no_handle_is_left_open(figures):
    f, _ = figures
    q = f["queue_max"]
    assert 0 < q["motion_ahead_s"] <= BUFFER_TIME_HIGH_S + JOB_TIME_MAX_S
    assert q["motion_jobs"] <= DEFAULT_MAX_JOBS
    assert q["scan_queue"] <= SCAN_QUEUE_MAXSIZE
    assert q["acquisition_items_waiting"] <= MAX_PENDING_ITEMS
    assert q["belt_tracker_samples"] <= TRACKER_KEEP
    assert 0 < q["product_records"] <= RECORDS_KEPT
    assert q["robot_link_in_flight"] >= 1 and q["camera_batches"] >= 0
    assert f["handles_first"]["fds"] == f["handles_last"]["fds"]
    assert f["handles_first"]["asyncio_tasks"] >= f["handles_last"]["asyncio_tasks"] - 1
    h = f["handles"]
    assert h["loop_closed"]["fds"] == h["before_loop"]["fds"]
    assert h["loop_closed"]["threads"] == h["before_loop"]["threads"]  # Python's; Numba's pool stays


def _counters(**changes):
    c = {"placed": 30, "skipped_late": 1, "dropped": 1, "failed": 0, "cancelled": 0, "in_flight": 0,
         "placements_refused": 1, "placements_not_queued": 0, "placements_planned": 33, "jobs_queued": 32,
         "items_scanned": 11, "products_taken_in": 11, "product_records": 11, "truth_components_placed": 30,
         "truth_dropped_in_transit": 1, "truth_substrates_fed": 12, "items_dropped_by_acquisition": 1}
    c.update(changes)
    return c


def test_the_checks_fail_when_something_is_lost():
    assert all(x["ok"] for x in soak.consistency(_counters(), final=True, in_flight_max=19))
    failed = lambda c, final=True: {x["check"] for x in soak.consistency(c, final=final, in_flight_max=19)  # noqa: E731
                                    if not x["ok"]}
    assert failed(_counters(placed=29, truth_components_placed=29)) == {"placements"}  # a placement vanished
    assert failed(_counters(truth_components_placed=31)) == {"truth_placed"}  # the arm placed one unseen
    assert failed(_counters(products_taken_in=10, product_records=10)) == {"products"}
    assert failed(_counters(truth_substrates_fed=13)) == {"truth_fed"}
    assert failed(_counters(truth_dropped_in_transit=2)) == {"truth_dropped"}
    # while running, jobs in flight and an item between the queue and the planner are expected
    running = _counters(placed=28, in_flight=2, products_taken_in=10, product_records=10)
    assert failed(running, final=False) == set() and "in_flight" in failed(running)
    assert failed(_counters(placed=10, in_flight=20), final=False) == {"in_flight"}


def test_the_loop_lag_record_is_bounded_and_matches_the_quantiles():
    rng = np.random.default_rng(3)
    hist = soak.LagHistogram()
    lags = rng.exponential(0.004, 20_000)
    for chunk in np.array_split(lags, 10):
        window = hist.fold(SimpleNamespace(lags_wall_s=list(chunk)))
        assert window["p99_ms"] > 0
    assert hist.counts.size == soak.LAG_BINS + 1
    s = hist.summary(4.0)
    assert s["samples"] == lags.size
    assert s["p99_wall_ms"] == pytest.approx(np.percentile(lags, 99) * 1000, abs=2 * soak.LAG_BIN_MS)
    assert s["p50_wall_ms"] == pytest.approx(np.percentile(lags, 50) * 1000, abs=2 * soak.LAG_BIN_MS)
    assert s["max_wall_ms"] == pytest.approx(lags.max() * 1000, abs=0.1)
    monitor = SimpleNamespace(lags_wall_s=[0.001])
    hist.fold(monitor)
    assert monitor.lags_wall_s == []  # handed over, so the monitor's list does not grow with the run


def test_the_plant_records_are_counted_before_they_are_trimmed():
    n = soak.PLANT_RECORDS_KEPT
    robot = SimpleNamespace(placed=list(range(3 * n)), executed=list(range(5 * n)), picked_from=[0] * (3 * n),
                            naks=[])
    sim = SimpleNamespace(feeder=SimpleNamespace(fed=list(range(n + 7))), robot=robot)
    tally = soak.PlantTally()
    tally.update(sim, keep_all=False)
    assert (tally.fed, tally.placed, tally.executed) == (n + 7, 3 * n, 5 * n)
    assert len(sim.feeder.fed) == len(robot.placed) == len(robot.executed) == n
    assert robot.placed[-1] == 3 * n - 1  # the newest are kept
    robot.placed += [-1, -2]
    tally.update(sim, keep_all=False)
    assert tally.placed == 3 * n + 2
    kept = soak.PlantTally()
    sim2 = SimpleNamespace(feeder=SimpleNamespace(fed=list(range(2 * n))), robot=SimpleNamespace(
        placed=[], executed=[], picked_from=[], naks=[]))
    kept.update(sim2, keep_all=True)
    assert kept.fed == 2 * n and len(sim2.feeder.fed) == 2 * n and kept.trimmed == 0


def test_bad_arguments_are_one_line_errors(capsys):
    base = {"hours": 1.0, "interval": 10.0, "sample_min": 10.0, "warmup_hours": 1.0, "time_scale": 4.0}
    for bad in ({"hours": 0.0}, {"interval": -1.0}, {"time_scale": 0.5}, {"time_scale": 60.0}):
        assert soak.run(argparse.Namespace(**{**base, **bad})) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("appliance bench soak: --") and "\n" not in err
