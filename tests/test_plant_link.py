# The daemon on the simulated cell as a PackML unit: a real asyncua client reads and commands it over OPC UA.
"""The SCADA's view: Status.StateCurrent through the start-up into Execute, a password user's Hold and
Unhold, refusals with their reasons (the machine's and the cell's), the counters rising while assembling,
and the panel's buttons commanding the same machine (a refused press shown on the panel's text)."""

from __future__ import annotations

import asyncio
import json
import re
import socket
import time
from pathlib import Path
from types import SimpleNamespace

import daemon_sim
import pytest
from asyncua import Client, ua

from appliance.config.profiles import load_cell_profile, load_product_profile
from appliance.daemon.device_tasks import DeviceTimeouts
from appliance.daemon.plant_link import STOP_REASON_COMMAND, PlantLink, opcua_config
from appliance.daemon.service import Service, ServiceOptions
from appliance.leds import Indication
from appliance.plant_io import users
from appliance.plant_io.packml import Command, State
from appliance.records.model import file_sha256
from appliance.records.query import RecordQuery, read_products
from appliance.records.schema import FILE_NAME, open_for_reading
from firmware_io.panel.dio_frames import Button
from firmware_io.sim.plant.cell import SimCell

ROBOT_SPEED = 4.0
WAIT_S = 30.0  # bound on one phase (never a measured figure)
PASSWORD = "line supervisor"
FAST_TIMEOUTS = DeviceTimeouts(encoder_silent_s=0.5, camera_silent_s=1.0, robot_outage_s=1.0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def until(predicate, what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not await predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


def profiles(tmp_path: Path, **opcua: str):
    """daemon_sim's cell profile with [opcua] keys set (TOML values)."""
    path = daemon_sim.write_cell_profile(tmp_path)
    head, rest = path.read_text().split("\n[opcua]\n", 1)
    table, tail = rest.split("\n[", 1)
    for key, value in opcua.items():
        table, n = re.subn(rf"^{key}\s*=.*$", f"{key} = {value}", table, count=1, flags=re.M)
        assert n == 1, f"no key {key} in [opcua]"
    path.write_text(f"{head}\n[opcua]\n{table}\n[{tail}")
    return load_cell_profile(path), load_product_profile(daemon_sim.PROFILES / "product_A.toml"), path


def tag(client: Client, path: str):
    return client.get_node(f"ns=2;s={path}")


async def command(client: Client, cmd: Command) -> str:
    """Write CntrlCmd and CmdChangeRequest as a SCADA does; the refusal ('' when taken)."""
    await tag(client, "Command.CntrlCmd").write_value(ua.Variant(int(cmd), ua.VariantType.Int32))
    await tag(client, "Command.CmdChangeRequest").write_value(ua.Variant(True, ua.VariantType.Boolean))
    return await tag(client, "Status.CommandRefusedReason").read_value()


def test_the_opcua_table_builds_the_server_config_relative_to_state_and_profile_dirs(tmp_path):
    cell, _, path = profiles(tmp_path, users_file='"plant/users"', cert_dir='"pki"')
    config = opcua_config(cell, tmp_path / "state")
    assert config.cert_dir == tmp_path / "state" / "pki"
    assert config.users_file == path.parent / "plant" / "users"
    assert config.writer_certs_dir is None and config.port == cell.opcua.port
    assert PlantLink.for_service(SimpleNamespace(cell=cell)) is None  # [opcua] disabled: no link


@pytest.mark.asyncio
async def test_a_scada_client_follows_and_commands_the_daemon_on_the_sim_cell(tmp_path):
    port = free_port()
    (tmp_path / "users").write_text(f"supervisor:{users.hash_password(PASSWORD, n=2**10).encode()}\n")
    cell, product, _ = profiles(tmp_path, enabled="true", host='"127.0.0.1"', port=str(port),
                                users_file='"users"', publish_period_s="0.05")
    daemon_sim.store_all(cell, cell.state_path)
    async with SimCell(cell, product, speed_factor=ROBOT_SPEED) as sim:
        svc = Service(cell, product, sim.endpoints,
                      options=ServiceOptions(state_dir=cell.state_path, timeouts=FAST_TIMEOUTS))
        link = svc.plant_link  # [opcua] enabled: the service built it, and its run() starts it first
        assert link is not None
        transitions = []
        link.machine.subscribe(transitions.append)
        run = asyncio.create_task(svc.run())
        for _ in range(int(WAIT_S / 0.05)):  # run() serves OPC UA first, before any device comes up
            if link.started or run.done():
                break
            await asyncio.sleep(0.05)
        assert link.started, "the service did not start its plant link"
        url = f"opc.tcp://127.0.0.1:{port}"
        watcher, scada = Client(url), Client(url)
        scada.set_user("supervisor")
        scada.set_password(PASSWORD)
        seen: list[int] = []
        try:
            async with watcher, scada:
                state = tag(watcher, "Status.StateCurrent")

                async def in_state(*states: State) -> bool:
                    value = await state.read_value()
                    if not seen or seen[-1] != value:
                        seen.append(value)
                    return value in states

                # Start-up: the daemon resets itself (Resetting while it warms up, brings the devices up and
                # loads calibration and template), then starts assembling: Execute.
                await until(lambda: in_state(State.EXECUTE), "Execute")
                assert seen[0] in (State.STOPPED, State.RESETTING) and State.RESETTING in seen
                assert [(t.from_state, t.to_state) for t in transitions] == [
                    (State.STOPPED, State.RESETTING), (State.RESETTING, State.IDLE),
                    (State.IDLE, State.STARTING), (State.STARTING, State.EXECUTE)]
                assert all(t.source == "daemon" for t in transitions)
                assert svc.indication is Indication.ASSEMBLING
                assert await tag(watcher, "Status.StateCurrentName").read_value() == "Execute"
                assert await tag(watcher, "Status.Parameter.Product").read_value() == "A"

                # Counters rise while assembling: two substrates, each planned and queued whole.
                processed = tag(watcher, "Admin.ProdProcessedCount.Count")
                assert await processed.read_value() == 0
                for _ in range(2):
                    sim.feeder.feed_one()
                    await asyncio.sleep(1.5)

                async def two_processed() -> bool:
                    return await processed.read_value() >= 2

                await until(two_processed, "two products counted")
                assert await tag(watcher, "Admin.ProdDefectiveCount.Count").read_value() == 0
                assert await tag(watcher, "Admin.ProdProcessedCount.AccCount").read_value() >= 2

                # Their production records, as the records database holds them, newest first.
                stored = tag(watcher, "Records.Stored")

                async def two_recorded() -> bool:
                    return await stored.read_value() >= 2

                await until(two_recorded, "two products recorded")
                await asyncio.sleep(0.2)  # the refresh after the second product's commit is published
                latest = json.loads(await tag(watcher, "Records.Latest").read_value())
                conn = open_for_reading(cell.state_path / FILE_NAME)
                try:
                    in_db = [e.to_json(i) for i, e in read_products(conn, RecordQuery(limit=10))][::-1]
                finally:
                    conn.close()
                assert latest == in_db and len(latest) >= 2
                assert [p["product"] for p in latest] == ["A"] * len(latest)
                assert await tag(watcher, "Records.Slot00.Id").read_value() == latest[0]["id"]
                assert await tag(watcher, "Records.Slot00.Incomplete").read_value() is latest[0]["incomplete"]
                assert await tag(watcher, "Records.Slot00.TemplateSha256").read_value() == \
                    file_sha256(svc.templates.path_for("A"))

                # A command the state does not allow: the machine's reason; anonymous clients cannot write.
                reason = await command(scada, Command.RESET)
                assert reason == "Reset refused in Execute: allowed Stop, Hold, Suspend, Abort"
                with pytest.raises(ua.UaStatusCodeError):
                    await tag(watcher, "Command.CntrlCmd").write_value(ua.Variant(4, ua.VariantType.Int32))
                assert "does not support" in await command(scada, Command.SUSPEND)

                # Hold by a user: no new jobs, the motion in hand finishes, Held; the daemon stops assembling.
                assert await command(scada, Command.HOLD) == ""
                await until(lambda: in_state(State.HELD), "Held")
                assert not svc.assembling.is_set()
                assert svc.motion.queue is not None and not svc.motion.queue._jobs
                assert await tag(watcher, "Admin.StopReason.ID").read_value() == STOP_REASON_COMMAND
                assert await tag(watcher, "Admin.StopReason.Message").read_value() == \
                    "Hold by opcua:supervisor"
                # The cell refuses Unhold while the operator teaches; the reason comes back to the client.
                svc.teachflow.request_teach()
                await until(lambda: _true(svc.teachflow.state.value != "idle"), "teaching")
                assert await command(scada, Command.UNHOLD) == \
                    "Unhold refused by the cell: the operator is teaching A at the panel"
                svc.teachflow.cancel("the test")
                await until(lambda: _true(svc.teachflow.state.value == "idle"), "teaching over")
                await asyncio.sleep(0.2)
                assert await in_state(State.HELD) and not svc.assembling.is_set()  # a user's Hold holds
                assert await command(scada, Command.UNHOLD) == ""
                await until(lambda: in_state(State.EXECUTE), "Execute after Unhold")
                assert svc.assembling.is_set() and svc.indication is Indication.ASSEMBLING

                # The panel commands the same machine: STOP pressed is Stop, a long TEACH in Stopped is
                # refused with the reason on the panel's text, short TEACH presses Reset and then Start.
                node = sim.panel_node
                await node.press(0.1, Button.CANCEL)
                await until(lambda: in_state(State.STOPPED), "Stopped from the panel")
                assert svc.status_text.startswith("stopped by panel")
                await node.press(cell.panel.long_press_s + 0.3, Button.TEACH)
                await until(lambda: _true(svc.status_text.startswith("teaching refused in Stopped")),
                            "the refusal on the panel")
                assert svc.teachflow.state.value == "idle"
                await asyncio.sleep(0.3)  # as a person does: the release registers before the next press
                await node.press(0.1, Button.TEACH)
                await until(lambda: in_state(State.IDLE), "Idle after Reset from the panel")
                await asyncio.sleep(0.3)
                await node.press(0.1, Button.TEACH)
                await until(lambda: in_state(State.EXECUTE), "Execute after Start from the panel")
                assert svc.assembling.is_set()
        finally:
            svc.request_stop("test")
            code = await asyncio.wait_for(run, WAIT_S)
        assert code == 0
        assert link.machine.state is State.STOPPED
        sources = {t.source for t in transitions if t.command is not None}
        assert {"daemon", "opcua:supervisor", "panel"} <= sources


async def _true(value: bool) -> bool:
    return value
