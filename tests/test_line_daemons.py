# Two daemons on the simulated line: station 1 assembles A, station 2 adds B's sausages to what it made.
"""One process, one SimLine (one belt, one encoder node, one virtual bus), two Services, each with its own
state directory and OPC UA server. Station 1 resumes from a stored calibration, template A and practice;
station 2 (no drive of its own, so nothing it could calibrate or learn itself) from a stored calibration,
a template of B taught offline on a finished A, its grasp and practice. Substrates are fed at station 1;
the test reads both servers with asyncua clients and checks each daemon's records, and against the line's
truth that every bread station 1 let through carries its three cucumbers and station 2's two sausages, and
any bread station 1's reject gate diverted never got a sausage. Station 2's sausages are scored from the
truth as the trial scores one station (firmware_io.sim.trial.scoring: position and rotation error against
the taught layout mapped onto each bread, Table 1's score), and the figures printed.

The same run measures the line for the report: LINE_PRODUCTS=20 pytest -s tests/test_line_daemons.py
(compare `appliance trial --product B --test i`).

Station 2's profile reads the line's encoder listen-only (station_profiles): station 1's daemon brings the
node up, so it is started first, and station 2's once station 1 assembles."""

from __future__ import annotations

import asyncio
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import daemon_sim
import numpy as np
import pytest
from asyncua import Client

from appliance.config.profiles import load_cell_profile, load_product_profile
from appliance.daemon.device_tasks import DeviceTimeouts
from appliance.daemon.service import Service, ServiceOptions
from appliance.frames import ComponentGrasp, wrap_deg
from appliance.plant_io.packml import State
from appliance.plant_io.records_feed import DEFAULT_SLOTS
from appliance.teaching.store import TemplateStore
from appliance.teaching.teach import teach
from firmware_io.runtime import clock
from firmware_io.sim.bench import teach_scenarios as teaching_sim
from firmware_io.sim.plant.line import SimLine, station_profiles
from firmware_io.sim.plant.world import compose_pose
from firmware_io.sim.trial.run import _assign
from firmware_io.sim.trial.scoring import ComponentOutcome, TargetPose, score_assembly

ROBOT_SPEED = 4.0
BELT_MM_S = 150.0  # faster than the profile's, so a product crosses the 1.75 m between the stations sooner
SPACING_MM = 1750.0
PAST_ARM_2_MM = SPACING_MM + 1400.0  # past station 2's arm, before its gate (as the trial: PRODUCT_DONE_U_MM)
PRODUCTS = int(os.environ.get("LINE_PRODUCTS", "2"))
FEED_INTERVAL_S = 2.0
WAIT_S = 60.0 + 3.0 * PRODUCTS
SNAPSHOT_MARGIN_MM = 100.0
FAST_TIMEOUTS = DeviceTimeouts(encoder_silent_s=0.5, camera_silent_s=1.0, robot_outage_s=1.0)


async def until(predicate, what: str, timeout_s: float = WAIT_S) -> None:
    await daemon_sim.until(predicate, what, timeout_s)


def store_station_2(cell, state_dir: Path, seed: int = 5) -> teaching_sim.Scenario:
    """Calibration (the arm's true mount at its own laser), template B taught offline on bread carrying
    A's three cucumbers where template A puts them, its grasp and a passed practice; the scenario taught
    (its bread and the sausages' layout on it are the truth station 2's products are scored against)."""
    state_dir.mkdir(parents=True, exist_ok=True)
    daemon_sim.store_calibration(cell, state_dir)
    sc = teaching_sim.product_b(seed)
    sc.teach_poses = [(120.0, 125.0, 0.0)] * len(sc.teach_poses)

    def scene(pose, n):
        out = [(sc.substrate, *pose)]
        out += [(item, *teaching_sim.on(pose, local)) for item, local in sc.base]
        out += [(sc.components[k], *teaching_sim.on(pose, sc.locals_[k])) for k in range(n)]
        return out

    n = len(sc.components)
    sub = teaching_sim.scan_of(scene(sc.teach_poses[0], 0), 1)
    stages = [teaching_sim.scan_of(scene(sc.teach_poses[k], k), 10 + k) for k in range(1, n + 1)]
    comp = teaching_sim.scan_of([(sc.comp_item, 60.0, 60.0, daemon_sim.COMPONENT_SCAN_THETA_DEG)], 3)
    TemplateStore(state_dir).save(teach("B", sub, stages, comp))
    yaw_deg = wrap_deg(daemon_sim.COMPONENT_SCAN_THETA_DEG - cell.robot.mount_yaw_deg)
    grasp = ComponentGrasp((0.0, 0.0), yaw_deg)
    (state_dir / "grasp_B.json").write_text(json.dumps(grasp.to_json()))
    doc = {"shots": 3, "mean_error_mm": 1.0, "max_error_mm": 1.5, "errors_mm": [1.0] * 3, "symmetry": 2,
           "product": "B"}
    (state_dir / "target_practice.json").write_text(json.dumps(doc))
    return sc


def score_b(world, fed, sausages, cucumbers, sc: teaching_sim.Scenario):
    """Station 2's two sausages on one bread, scored from a snapshot of the world around it."""
    bread = fed.placed
    taught, new = sc.substrate.params, bread.item.params
    su, sv = new["size_u_mm"] / taught["size_u_mm"], new["size_v_mm"] / taught["size_v_mm"]
    targets = [TargetPose(*compose_pose((bread.x_b_mm, bread.y_b_mm, bread.theta_deg), (u * su, v * sv, a)))
               for u, v, a in sc.locals_]
    on_it = [p for p in sausages if on_bread(p, bread)]
    chosen = _assign(on_it, targets)
    outcomes = [ComponentOutcome(c, t) for c, t in zip(chosen, targets, strict=True)]
    return score_assembly(world, bread, outcomes, neighbours=[p for p in cucumbers if on_bread(p, bread)])


def score_and_close(snap, *args):
    try:
        return score_b(snap, *args)
    finally:
        snap.close()


def on_bread(part, bread) -> bool:
    x0, x1, y0, y1 = bread.bbox_b_mm()
    x, y = part.footprint_centroid_b_mm()
    return x0 <= x <= x1 and y0 <= y <= y1


@pytest.mark.asyncio
async def test_station_2_adds_b_to_what_station_1_made(tmp_path):
    ports = (daemon_sim.free_port(), daemon_sim.free_port())
    cell = load_cell_profile(daemon_sim.write_cell_profile(tmp_path, belt__speed_mm_s=str(BELT_MM_S)))
    cell = replace(cell, opcua=replace(cell.opcua, enabled=True, host="127.0.0.1", port=ports[0],
                                       publish_period_s=0.05))
    _, cell2 = station_profiles(cell)
    # Station 2's own gate is off here so that whatever it made stays on the belt to be scored; station 1's
    # gate is the line's policy under test.
    cell2 = replace(cell2, opcua=replace(cell2.opcua, port=ports[1], server_name="station2"),
                    reject_gate=replace(cell2.reject_gate, enabled=False))
    a, b = (load_product_profile(daemon_sim.PROFILES / f"product_{x}.toml") for x in "AB")
    dirs = (tmp_path / "station1", tmp_path / "station2")
    daemon_sim.store_all(cell, dirs[0])
    scenario = store_station_2(cell2, dirs[1])
    async with SimLine(cell, a, b, speed_factor=ROBOT_SPEED, spacing_mm=SPACING_MM) as line:
        s1, s2 = line.stations
        services = [Service(c, p, st.endpoints, options=ServiceOptions(state_dir=d, timeouts=FAST_TIMEOUTS))
                    for c, p, st, d in zip((cell, cell2), (a, b), line.stations, dirs, strict=True)]
        runs: list[asyncio.Task[int]] = []
        try:
            for svc in services:  # one at a time: station 1 brings the line's encoder up
                runs.append(asyncio.create_task(svc.run()))
                await until(lambda s=svc: s.assembling.is_set(), "assembling")
            line.feeder.start(FEED_INTERVAL_S, PRODUCTS)  # while the breads already fed are followed

            def rejected() -> set[int]:  # breads station 1's gate pushed off
                return {d.placed.id for d in s1.reject_gate.diverted}

            # Each bread is scored as it leaves station 2's arm (a snapshot of the world around it: the belt
            # carries it out of the world soon after); the run ends when every bread is scored or diverted
            # and both daemons know every job's outcome.
            scored: dict[int, asyncio.Task] = {}

            def score_what_left_station_2() -> bool:
                """Snapshot each bread leaving station 2 at once, score it in a thread (scoring takes a
                while on a busy host, and the belt does not wait)."""
                p_mm = float(line.world.belt.position_mm(clock.now_s()))
                for fed in line.feeder.fed:
                    x0, x1, _, _ = fed.placed.bbox_b_mm()
                    if fed.index in scored or fed.placed.id in rejected() or p_mm - x1 <= PAST_ARM_2_MM:
                        continue
                    snap = line.world.snapshot(x0 - SNAPSHOT_MARGIN_MM, x1 + SNAPSHOT_MARGIN_MM)
                    scored[fed.index] = asyncio.create_task(asyncio.to_thread(
                        score_and_close, snap, fed, list(s2.robot.placed), list(s1.robot.placed), scenario))
                done = len(line.feeder.fed) == PRODUCTS and all(
                    f.index in scored or f.placed.id in rejected() for f in line.feeder.fed)
                return done and not any(svc.production.open_products for svc in services)

            await until(score_what_left_station_2, "every bread past station 2's arm")
            scores_of = {k: await t for k, t in scored.items()}
            async with Client(f"opc.tcp://127.0.0.1:{ports[0]}") as c1, \
                    Client(f"opc.tcp://127.0.0.1:{ports[1]}") as c2:
                for client in (c1, c2):
                    assert await client.get_node("ns=2;s=Status.StateCurrent").read_value() == State.EXECUTE
                labels = [await c.get_node("ns=2;s=Status.Parameter.Product").read_value() for c in (c1, c2)]
                assert labels == ["A", "B"]
                latest = json.loads(await c2.get_node("ns=2;s=Records.Latest").read_value())
                shown = min(services[1].production.stats.products, DEFAULT_SLOTS)  # the newest of them
                assert [p["product"] for p in latest] == ["B"] * shown
                assert all(len(p["components"]) == 2 for p in latest)
        finally:
            for svc in services[::-1]:
                svc.request_stop("test")
            codes = [await asyncio.wait_for(r, WAIT_S) for r in runs]
        assert codes == [0] * len(runs)
        stats = [svc.production.stats for svc in services]
        # The line's truth against what each daemon recorded: station 1 diverted exactly the breads it left
        # incomplete, and none of them got a sausage; station 2's complete products are exactly the breads
        # that carry two sausages (on three cucumbers); the rest station 2 marked incomplete.
        cucumbers, sausages = s1.robot.placed, s2.robot.placed
        assert {p.item.kind for p in sausages} <= {"sausage_slice"}
        whole = 0
        for fed in line.feeder.fed:
            bread = fed.placed
            n_cuc = sum(on_bread(p, bread) for p in cucumbers)
            n_sau = sum(on_bread(p, bread) for p in sausages)
            if bread.id in rejected():
                assert n_sau == 0, f"bread {bread.id}: diverted at station 1, yet {n_sau} sausages on it"
            elif n_sau == 2:
                assert n_cuc == 3, f"bread {bread.id}: B on {n_cuc} cucumbers"
                whole += 1
        assert stats[0].incomplete == len(rejected() & {f.placed.id for f in line.feeder.fed})
        assert stats[1].complete == whole >= 1
        results = [r for a in scores_of.values() for r in a.results if r.pos_err_mm is not None]
        pos = [r.pos_err_mm for r in results]
        rot = [r.rot_err_deg for r in results if r.rot_err_deg is not None]
        scores = [r.score for a in scores_of.values() for r in a.results]
        hist = [scores.count(k) for k in range(9)]
        print(f"\nline B ({len(scored)} products through station 1, {whole} whole, station 1 diverted "
              f"{len(rejected())}): position mean {np.mean(pos):.2f} max {np.max(pos):.2f} mm, rotation mean "
              f"{np.mean(rot):.2f} max {np.max(rot):.2f} deg, scores 0..8 {hist}, "
              f">=6 {np.mean(np.array(scores) >= 6):.1%}")
        assert all(math.isfinite(e) for e in pos + rot) and len(pos) >= 2 * whole
        assert np.median(pos) < 5.0  # the sausages went to their taught places, not just onto the bread
