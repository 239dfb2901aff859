# What the OPC UA server costs the daemon's loop: a 500 Hz task's lag with and without subscribed clients.
"""`python -m firmware_io.sim.bench.opcua_load`

A synthetic 500 Hz task stands in for the motion queue: it sleeps to absolute deadlines 2 ms apart on the
daemon's event loop and records how late each wake-up is. The PackML server runs beside it, fed by a
machine the task cycles through Execute/Held and counters it advances every 100 ms, so every subscription
has changes to publish. Each configuration is measured twice: with no client, then with `--clients` client
processes (each its own Python, subscribed at 100 ms to every Status and Admin tag, with None or
Basic256Sha256 Sign&Encrypt security) once all of them report their subscription live. Printed per phase:
the lag p50/p99/max, the daemon process's CPU share, and the notifications the clients received.

`--daemon`: the real daemon instead of the stand-in, assembling product A on the simulated cell (real time)
with its plant link ([opcua] enabled, the server on its own thread): substrates fed every --item-interval s
(the arm keeps up), first with no client, then with `--clients` clients subscribed. Printed per phase: the
lag of a 500 Hz probe task on the daemon's loop, each item's latency from its last profile to its first
motion command queued (ProductRecord.latency_s, what `appliance bench daemon` reports), and the
notifications. The state (calibration, taught template, grasp, target practice) is made offline from the
simulation's truth, as the whole-daemon tests do, so no procedure runs first.

The clients run on the same machine as the daemon here (on a cell they are the SCADA's, elsewhere), so on a
small host part of the lag with clients is their CPU, not the server's.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from appliance.plant_io.opcua_server import TAGS, CellCounters, OpcUaConfig, PackMLServer
from appliance.plant_io.packml import Command, PackMLMachine, State

PERIOD_S = 0.002  # the stand-in for the motion queue: 500 Hz
COUNT_PERIOD_S = 0.1  # a product counted this often
HOLD_EVERY_S = 1.0  # the task holds and unholds the machine this often (state changes to publish)
SUBSCRIPTION_MS = 100.0
CLIENT_READY_TIMEOUT_S = 120.0  # ten Pythons importing asyncua on a busy 2-core host take a while
WATCHED = [p for p in TAGS if p.startswith(("Status.", "Admin."))]


@dataclass
class Phase:
    name: str
    lags_s: list[float]
    cpu_s: float
    wall_s: float
    notifications: int = 0

    def row(self) -> dict[str, Any]:
        lags = sorted(self.lags_s)

        def q(f: float) -> float:
            return round(1000 * lags[min(len(lags) - 1, int(f * len(lags)))], 3)

        return {"phase": self.name, "wakeups": len(lags), "lag_p50_ms": q(0.5), "lag_p99_ms": q(0.99),
                "lag_max_ms": round(1000 * lags[-1], 3),
                "daemon_cpu_pct": round(100 * self.cpu_s / self.wall_s, 1),
                "notifications_per_s": round(self.notifications / self.wall_s, 1)}


class LagProbe:
    """A 500 Hz task on the loop it runs on: how late each wake-up is (lags_s); tick() runs at each."""

    def __init__(self) -> None:
        self.lags_s: list[float] = []

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        self.start(deadline)
        while True:
            deadline += PERIOD_S
            await asyncio.sleep(max(0.0, deadline - loop.time()))
            now = loop.time()
            self.lags_s.append(max(0.0, now - deadline))
            if now - deadline > 10 * PERIOD_S:
                deadline = now  # a stall: measure from here on rather than replay missed periods
            self.tick(now)

    def start(self, now: float) -> None:
        """Before the first wake-up (loop time `now`)."""

    def tick(self, now: float) -> None:
        """At each wake-up (loop time `now`)."""


class Plant(LagProbe):
    """The synthetic loop: 500 Hz wake-ups (measured), a counted product every 100 ms, a hold every 1 s."""

    def __init__(self, machine: PackMLMachine) -> None:
        super().__init__()
        self.machine = machine
        self.counters = CellCounters(product="A")
        self.next_count = self.next_hold = 0.0

    def start(self, now: float) -> None:
        self.next_count, self.next_hold = now, now + HOLD_EVERY_S

    def tick(self, now: float) -> None:
        if now >= self.next_count:
            self.next_count += COUNT_PERIOD_S
            self.counters = replace(self.counters, processed_total=self.counters.processed_total + 1)
        if now >= self.next_hold:
            self.next_hold += HOLD_EVERY_S
            m = self.machine
            if m.state is State.EXECUTE:
                m.command(Command.HOLD, source="bench")
                m.complete(State.HOLDING)
            elif m.state is State.HELD:
                m.command(Command.UNHOLD, source="bench")
                m.complete(State.UNHOLDING)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _client_cert(directory: Path) -> tuple[Path, Path]:
    from asyncua.crypto import cert_gen
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key, "bench", {}, [x509.UniformResourceIdentifier("urn:bench:client")],
        extended=[ExtendedKeyUsageOID.CLIENT_AUTH])
    cert_path, key_path = directory / "client.der", directory / "client_key.pem"
    cert_path.write_bytes(cert.public_bytes(cert_gen.Encoding.DER))
    key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
    return cert_path, key_path


async def _measure(name: str, plant: Plant, seconds: float) -> Phase:
    plant.lags_s = []
    t0, c0 = time.monotonic(), resource.getrusage(resource.RUSAGE_SELF)
    await asyncio.sleep(seconds)
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    return Phase(name, list(plant.lags_s), cpu, time.monotonic() - t0)


async def _with_clients(url: str, args: argparse.Namespace, certs: tuple[Path, Path] | None, name: str,
                        plant: Any, measure: Any = None) -> Phase:
    cmd = [sys.executable, "-m", "firmware_io.sim.bench.opcua_load", "--client", url]
    if certs is not None:
        cmd += ["--cert", str(certs[0]), "--key", str(certs[1])]
    procs = [await asyncio.create_subprocess_exec(*cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
             for _ in range(args.clients)]
    try:
        for p in procs:
            assert p.stdout is not None
            line = await asyncio.wait_for(p.stdout.readline(), CLIENT_READY_TIMEOUT_S)
            if line.strip() != b"subscribed":
                raise RuntimeError(f"a client did not subscribe: {line!r}")
        before = 0
        for p in procs:  # notifications so far (start-up), to subtract
            assert p.stdin is not None and p.stdout is not None
            p.stdin.write(b"count\n")
            await p.stdin.drain()
            before += int(await p.stdout.readline())
        phase = await (measure or _measure)(name, plant, args.seconds)
        after = 0
        for p in procs:
            assert p.stdin is not None and p.stdout is not None
            p.stdin.write(b"count\n")
            await p.stdin.drain()
            after += int(await p.stdout.readline())
        phase.notifications = after - before
        return phase
    finally:
        for p in procs:
            if p.returncode is None:
                p.terminate()
        await asyncio.gather(*(p.wait() for p in procs))


# ---- the real daemon ----------------------------------------------------------------------------------


def _daemon_cell(tmp: Path, port: int) -> Path:
    root = Path(__file__).resolve().parents[3] / "profiles"
    text = (root / "cell_sim.toml").read_text()
    head, rest = text.split("\n[opcua]\n", 1)
    table, tail = rest.split("\n[", 1)
    values = {"enabled": "true", "host": '"127.0.0.1"', "port": str(port)}
    for key, value in values.items():
        table = "\n".join(f"{key} = {value}" if line.split("=")[0].strip() == key else line
                          for line in table.split("\n"))
    head = head.replace('state_dir = ', f'state_dir = {json.dumps(str(tmp / "state"))} #', 1)
    head = head.replace('products_dir = ', f'products_dir = {json.dumps(str(root))} #', 1)
    path = tmp / "cell_bench.toml"
    path.write_text(f"{head}\n[opcua]\n{table}\n[{tail}")
    return path


def _store_state(cell: Any, state_dir: Path) -> None:
    """Calibration (the arm's true mount), product A's template taught offline, its grasp, a passed target
    practice: what a cell that was calibrated and taught resumes from."""
    import numpy as np

    from appliance.calibration.fit import fit
    from appliance.calibration.store import CalibrationStore
    from appliance.frames import ComponentGrasp, Frames, wrap_deg
    from appliance.teaching.store import TemplateStore
    from appliance.teaching.teach import teach
    from firmware_io.sim.bench import teach_scenarios as ts

    state_dir.mkdir(parents=True, exist_ok=True)
    r = cell.robot
    f = Frames.from_mount(r.mount_x_mm, r.mount_y_mm, r.mount_yaw_deg, y_col0_mm=cell.camera.y_col0_mm,
                          ticks_per_mm=cell.encoder.ticks_per_mm)
    uv = np.array([[500, 60], [700, 200], [900, 100], [650, 30], [800, 230], [600, 150]], float)
    xy = np.array([f.conveyor_to_robot(u, v) for u, v in uv])
    CalibrationStore(state_dir).save(fit(uv, xy, ticks_per_mm=cell.encoder.ticks_per_mm))
    sc = ts.product_a(3)
    sc.teach_poses = [(120.0, 125.0, 0.0)] * len(sc.teach_poses)

    def scene(pose: Any, n: int) -> list[Any]:
        return [(sc.substrate, *pose)] + [(sc.components[k], *ts.on(pose, sc.locals_[k])) for k in range(n)]

    n = len(sc.components)
    stages = [ts.scan_of(scene(sc.teach_poses[k], k), 10 + k) for k in range(1, n + 1)]
    comp_theta_deg = 30.0
    TemplateStore(state_dir).save(teach("A", ts.scan_of(scene(sc.teach_poses[0], 0), 1), stages,
                                        ts.scan_of([(sc.comp_item, 60.0, 60.0, comp_theta_deg)], 3)))
    grasp = ComponentGrasp((0.0, 0.0), wrap_deg(comp_theta_deg - r.mount_yaw_deg))
    (state_dir / "grasp_A.json").write_text(json.dumps(grasp.to_json()))
    (state_dir / "target_practice.json").write_text(json.dumps(
        {"shots": 3, "mean_error_mm": 1.0, "max_error_mm": 1.5, "errors_mm": [1.0] * 3, "symmetry": 0,
         "product": "A"}))


def _latency_row(name: str, lags_s: list[float], latencies_s: list[float], cpu_s: float, wall_s: float,
                 notifications: int) -> dict[str, Any]:
    row = Phase(name, lags_s, cpu_s, wall_s, notifications).row()
    lat = sorted(latencies_s)

    def q(f: float) -> float | None:
        return round(1000 * lat[min(len(lat) - 1, int(f * len(lat)))], 1) if lat else None

    return {**row, "items": len(lat), "latency_p50_ms": q(0.5), "latency_max_ms": q(1.0)}


async def run_daemon(args: argparse.Namespace) -> list[dict[str, Any]]:
    from appliance.config.profiles import load_cell_profile, load_product_profile
    from appliance.daemon.service import Service, ServiceOptions
    from firmware_io.sim.plant.cell import SimCell

    rows = []
    with tempfile.TemporaryDirectory(prefix="opcua-daemon-bench-") as tmp_name:
        tmp = Path(tmp_name)
        port = _free_port()
        cell = load_cell_profile(_daemon_cell(tmp, port))
        product = load_product_profile(cell.products_path / "product_A.toml")
        _store_state(cell, cell.state_path)
        async with SimCell(cell, product) as sim:
            svc = Service(cell, product, sim.endpoints, options=ServiceOptions(state_dir=cell.state_path))
            link = svc.plant_link  # [opcua] enabled: Service.run() starts it
            assert link is not None
            run = asyncio.create_task(svc.run())
            while not (link.started or run.done()):  # OPC UA is served first, before any device comes up
                await asyncio.sleep(0.05)
            probe = LagProbe()
            probe_task = asyncio.get_running_loop().create_task(probe.run())
            try:
                deadline = time.monotonic() + 120.0
                while svc.indication.value != "assembling":
                    if svc.supervisor.safe_stopped or time.monotonic() > deadline:
                        raise RuntimeError(f"the daemon did not reach assembling: {svc.status_text}")
                    await asyncio.sleep(0.1)
                await asyncio.sleep(1.0)

                async def phase(name: str) -> tuple[list[float], list[float], float, float]:
                    n0 = len(svc.assembler.records)
                    probe.lags_s = []
                    t0, c0 = time.monotonic(), resource.getrusage(resource.RUSAGE_SELF)
                    sim.feeder.start(args.item_interval, args.items)
                    await asyncio.sleep(args.item_interval * args.items + 6.0)
                    await sim.feeder.stop()
                    c1 = resource.getrusage(resource.RUSAGE_SELF)
                    recs = list(svc.assembler.records)[n0:]
                    lat = [r.latency_s for r in recs if r.latency_s is not None]
                    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
                    return list(probe.lags_s), lat, cpu, time.monotonic() - t0

                lags, lat, cpu, wall = await phase("no clients")
                rows.append({"server": "daemon", **_latency_row("no clients", lags, lat, cpu, wall, 0)})
                result: dict[str, Any] = {}

                async def measured(name: str, _plant: Any, _seconds: float) -> Phase:
                    result["phase"] = await phase(name)
                    lags_, _, cpu_, wall_ = result["phase"]
                    return Phase(name, lags_, cpu_, wall_)

                ph = await _with_clients(link.server.endpoint_url, args, None,
                                         f"{args.clients} clients (none)", None, measure=measured)
                lags, lat, cpu, wall = result["phase"]
                rows.append({"server": "daemon", **_latency_row(ph.name, lags, lat, cpu, wall,
                                                                ph.notifications)})
            finally:
                probe_task.cancel()
                svc.request_stop("bench")
                await asyncio.wait_for(run, 60.0)
    return rows


async def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    machine = PackMLMachine(state=State.EXECUTE)
    plant = Plant(machine)
    task = asyncio.get_running_loop().create_task(plant.run())
    rows = []
    try:
        await asyncio.sleep(0.5)
        rows.append({"server": "none", **(await _measure("no server", plant, args.seconds)).row()})
        with tempfile.TemporaryDirectory(prefix="opcua-bench-") as tmp:
            certs = _client_cert(Path(tmp)) if args.security == "sign-encrypt" else None
            for own_thread in args.modes:
                config = OpcUaConfig(cert_dir=Path(tmp) / "pki", host="127.0.0.1", port=_free_port(),
                                     own_thread=own_thread)
                server = PackMLServer(config, machine, object(), lambda: plant.counters)
                mode = "own thread" if own_thread else "daemon's loop"
                await server.start()
                try:
                    await asyncio.sleep(0.5)
                    rows.append({"server": mode, **(await _measure("no clients", plant, args.seconds)).row()})
                    phase = await _with_clients(server.endpoint_url, args, certs,
                                                f"{args.clients} clients ({args.security})", plant)
                    rows.append({"server": mode, **phase.row()})
                finally:
                    await server.stop()
    finally:
        task.cancel()
    return rows


# ---- the client process -----------------------------------------------------------------------------


async def client_main(url: str, cert: str | None, key: str | None) -> None:
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    client = Client(url)
    if cert and key:
        client.application_uri = "urn:bench:client"
        await client.set_security(SecurityPolicyBasic256Sha256, cert, key,
                                  mode=ua.MessageSecurityMode.SignAndEncrypt)
    received = 0

    class Handler:
        def datachange_notification(self, node, val, data):
            nonlocal received
            received += 1

    async with client:
        sub = await client.create_subscription(SUBSCRIPTION_MS, Handler())
        await sub.subscribe_data_change([client.get_node(f"ns=2;s={p}") for p in WATCHED])
        print("subscribed", flush=True)
        reader = asyncio.StreamReader()
        await asyncio.get_running_loop().connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader),
                                                           sys.stdin)
        while line := await reader.readline():
            if line.strip() == b"count":
                print(received, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware_io.sim.bench.opcua_load", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=15.0, help="each phase's measuring time (15)")
    ap.add_argument("--clients", type=int, default=10)
    ap.add_argument("--security", choices=("none", "sign-encrypt"), default="none")
    ap.add_argument("--mode", choices=("thread", "loop", "both"), default="both",
                    help="the server on its own thread, on the daemon's loop, or both in turn")
    ap.add_argument("--switch-interval-ms", type=float, default=None,
                    help="sys.setswitchinterval for the daemon process (Python's default is 5 ms): how long "
                         "the server's thread may keep the GIL from the loop")
    ap.add_argument("--daemon", action="store_true",
                    help="measure the real daemon assembling on the simulated cell (see above)")
    ap.add_argument("--items", type=int, default=5, help="--daemon: substrates per phase (5)")
    ap.add_argument("--item-interval", type=float, default=12.0,
                    help="--daemon: seconds between substrates (12: the arm keeps up)")
    ap.add_argument("--json", action="store_true", help="one JSON object per phase")
    ap.add_argument("--client", metavar="URL", help=argparse.SUPPRESS)
    ap.add_argument("--cert", help=argparse.SUPPRESS)
    ap.add_argument("--key", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.client:
        asyncio.run(client_main(args.client, args.cert, args.key))
        return 0
    if args.switch_interval_ms is not None:
        sys.setswitchinterval(args.switch_interval_ms / 1000.0)
    args.modes = {"thread": [True], "loop": [False], "both": [True, False]}[args.mode]
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    if args.daemon:
        rows = asyncio.run(run_daemon(args))
        print(f"the daemon assembling A on the sim cell, {args.items} items {args.item_interval:g} s apart "
              f"per phase, probe at 500 Hz, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
        print(f"{'phase':<22} {'lag p50':>8} {'p99':>8} {'max ms':>8} {'items':>5} {'lat p50':>8} "
              f"{'max ms':>8} {'cpu %':>6} {'notif/s':>8}")
        for r in rows:
            print(f"{r['phase']:<22} {r['lag_p50_ms']:>8.3f} {r['lag_p99_ms']:>8.3f} {r['lag_max_ms']:>8.3f} "
                  f"{r['items']:>5} {r['latency_p50_ms'] or 0:>8.1f} {r['latency_max_ms'] or 0:>8.1f} "
                  f"{r['daemon_cpu_pct']:>6.1f} {r['notifications_per_s']:>8.1f}")
        return 0
    rows = asyncio.run(run(args))
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print(f"500 Hz loop task, {args.seconds:g} s per phase, subscriptions at {SUBSCRIPTION_MS:g} ms to "
          f"{len(WATCHED)} tags, {os.cpu_count()} CPUs, GIL switch interval "
          f"{1000 * sys.getswitchinterval():g} ms, load average {os.getloadavg()[0]:.1f}")
    print(f"{'server':<14} {'phase':<24} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'cpu %':>6} "
          f"{'notif/s':>8}")
    for r in rows:
        print(f"{r['server']:<14} {r['phase']:<24} {r['lag_p50_ms']:>8.3f} {r['lag_p99_ms']:>8.3f} "
              f"{r['lag_max_ms']:>8.3f} {r['daemon_cpu_pct']:>6.1f} {r['notifications_per_s']:>8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
