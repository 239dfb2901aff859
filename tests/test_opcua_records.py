# The newest production records over OPC UA: a real record store, the feed, the server and an asyncua client.
"""Products submitted to a RecordStore appear under Records (newest in Slot00) once committed, with their
time, label, template checksum, placements and incomplete flag and reason; every Records tag is read-only
for anonymous and password users alike; an unreadable database keeps the last values and says why."""

from __future__ import annotations

import asyncio
import datetime
import json
import socket

import pytest
import pytest_asyncio
from asyncua import Client, ua

from appliance.plant_io import users
from appliance.plant_io.opcua_server import CellCounters, OpcUaConfig, PackMLServer
from appliance.plant_io.packml import PackMLMachine
from appliance.plant_io.records_feed import EMPTY_TIME, RecordsFeed, record_tags, tag_values
from appliance.records.model import ComponentEntry, ProductEntry, RecordsError
from appliance.records.schema import FILE_NAME
from appliance.records.store import RecordStore

PASSWORD = "records reader"
SHA_A = "ab" * 32
SLOTS = 3
module_loop = pytest.mark.asyncio(loop_scope="module")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def product(item: int, *, dropped: bool = False, t_unix_s: float = 1_767_000_000.0) -> ProductEntry:
    return ProductEntry(
        t_unix_s=t_unix_s + item, product="A", template_sha256=SHA_A, item_index=item,
        belt_x0_mm=100.0 * item,
        components=(ComponentEntry(1, "tomato", "placed", x_mm=10.5, y_mm=-3.25, theta_deg=12.0),
                    ComponentEntry(2, "cheese", "dropped" if dropped else "placed", "vacuum lost" if dropped
                                   else "", x_mm=-8.0, y_mm=4.0, theta_deg=-30.0)),
        faults=("robot: drop: vacuum lost at 120 mm",) if dropped else ())


class Controller:
    def __getattr__(self, name):
        return lambda *args: None


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def rig(tmp_path_factory):
    root = tmp_path_factory.mktemp("records")
    users_file = root / "users"
    users_file.write_text(f"operator:{users.hash_password(PASSWORD, n=2**10).encode()}\n")
    store = RecordStore.open(root / "state")
    server: PackMLServer | None = None

    def changed():
        if server is not None:
            server.records_changed()

    feed = RecordsFeed(root / "state" / FILE_NAME, slots=SLOTS, flush=store.flush, on_change=changed)
    config = OpcUaConfig(cert_dir=root / "pki", host="127.0.0.1", port=free_port(), users_file=users_file,
                         publish_period_s=0.05, records_slots=SLOTS)
    server = PackMLServer(config, PackMLMachine(), Controller(), CellCounters, records=lambda: feed.values)
    await server.start()
    feeder = asyncio.get_running_loop().create_task(feed.run())
    yield store, feed, server
    feeder.cancel()
    await server.stop()
    store.close()


def tag(client: Client, path: str):
    return client.get_node(f"ns=2;s={path}")


async def eventually(read, expected, timeout_s: float = 5.0):
    deadline = asyncio.get_running_loop().time() + timeout_s
    while (value := await read()) != expected:
        assert asyncio.get_running_loop().time() < deadline, f"still {value!r}, expected {expected!r}"
        await asyncio.sleep(0.02)
    return value


def test_the_tag_values_of_no_products_are_empty_slots():
    values = tag_values(0, [], 2)
    assert set(values) == set(record_tags(2))
    assert values["Records.LastId"] == 0 and values["Records.Latest"] == "[]"
    assert values["Records.Slot01.Id"] == 0 and values["Records.Slot01.Time"] == EMPTY_TIME
    with pytest.raises(RecordsError, match=r"slots must be 1\.\.100"):
        RecordsFeed(database=None, slots=0)  # type: ignore[arg-type]


@module_loop
async def test_products_appear_newest_first_as_the_database_holds_them(rig):
    store, feed, server = rig
    async with Client(server.endpoint_url) as c:
        assert await tag(c, "Records.Slot00.Id").read_value() == 0  # nothing recorded yet
        assert store.submit(product(1))
        feed.product_submitted()
        await eventually(tag(c, "Records.Stored").read_value, 1)
        first_id = await tag(c, "Records.LastId").read_value()
        assert first_id >= 1 and await tag(c, "Records.Slot00.Id").read_value() == first_id
        assert await tag(c, "Records.Slot00.ItemIndex").read_value() == 1
        assert await tag(c, "Records.Slot00.Incomplete").read_value() is False
        # two more, the newest incomplete: published once the writer committed them
        for item, dropped in ((2, False), (3, True)):
            assert store.submit(product(item, dropped=dropped))
        feed.product_submitted()
        await eventually(tag(c, "Records.Stored").read_value, 3)
        assert await tag(c, "Records.Slot00.Id").read_value() == first_id + 2
        assert await tag(c, "Records.Slot00.Incomplete").read_value() is True
        assert await tag(c, "Records.Slot00.IncompleteReason").read_value() == "stage 2 dropped (vacuum lost)"
        assert json.loads(await tag(c, "Records.Slot00.Faults").read_value()) == [
            "robot: drop: vacuum lost at 120 mm"]
        placements = json.loads(await tag(c, "Records.Slot00.Placements").read_value())
        assert [(p["stage"], p["kind"], p["outcome"]) for p in placements] == [
            (1, "tomato", "placed"), (2, "cheese", "dropped")]
        assert placements[0]["x_mm"] == 10.5 and placements[1]["theta_deg"] == -30.0
        assert await tag(c, "Records.Slot00.Product").read_value() == "A"
        assert await tag(c, "Records.Slot00.TemplateSha256").read_value() == SHA_A
        time_utc = await tag(c, "Records.Slot00.Time").read_value()
        assert time_utc.replace(tzinfo=datetime.UTC).timestamp() == pytest.approx(1_767_000_003.0, abs=1e-3)
        assert await tag(c, "Records.Slot02.ItemIndex").read_value() == 1  # the oldest of three
        latest = json.loads(await tag(c, "Records.Latest").read_value())
        assert [p["item_index"] for p in latest] == [3, 2, 1]
        assert [p["incomplete"] for p in latest] == [True, False, False]
        # a fourth pushes the first out of the three slots; Stored counts the database
        assert store.submit(product(4))
        feed.product_submitted()
        await eventually(tag(c, "Records.Slot00.ItemIndex").read_value, 4)
        assert await tag(c, "Records.Slot02.ItemIndex").read_value() == 2
        assert await tag(c, "Records.Stored").read_value() == 4


@module_loop
async def test_no_client_can_write_a_record(rig):
    server = rig[2]
    anonymous = Client(server.endpoint_url)
    operator = Client(server.endpoint_url)
    operator.set_user("operator")
    operator.set_password(PASSWORD)
    for client in (anonymous, operator):
        async with client as c:
            before = await tag(c, "Records.Slot00.Product").read_value()
            for path, value in (("Records.Slot00.Product", ua.Variant("forged", ua.VariantType.String)),
                                ("Records.Slot00.Incomplete", ua.Variant(False, ua.VariantType.Boolean)),
                                ("Records.Stored", ua.Variant(0, ua.VariantType.Int64))):
                with pytest.raises((ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadNotWritable)):
                    await tag(c, path).write_value(value)
            assert await tag(c, "Records.Slot00.Product").read_value() == before
            level = await tag(c, "Records.Slot00.Product").read_attribute(ua.AttributeIds.UserAccessLevel)
            assert not level.Value.Value & ua.AccessLevel.CurrentWrite.mask


@pytest.mark.asyncio
async def test_an_unreadable_database_keeps_the_last_values_and_says_why(tmp_path, capsys):
    store = RecordStore.open(tmp_path)
    assert store.submit(product(7))
    changes = []
    feed = RecordsFeed(tmp_path / FILE_NAME, slots=2, flush=store.flush, on_change=lambda: changes.append(1))
    assert await feed.refresh() and changes == [1]
    assert feed.values["Records.Slot00.ItemIndex"] == 7
    store.close()
    (tmp_path / FILE_NAME).write_bytes(b"not a database at all" * 10)
    for side in (tmp_path / f"{FILE_NAME}-wal", tmp_path / f"{FILE_NAME}-shm"):
        side.unlink(missing_ok=True)
    assert not await feed.refresh()
    assert not await feed.refresh()
    assert feed.values["Records.Slot00.ItemIndex"] == 7 and changes == [1]
    assert feed.stats.failures == 2
    out = capsys.readouterr().out
    assert out.count("records_feed.unreadable") == 1 and "not a records database" in out
