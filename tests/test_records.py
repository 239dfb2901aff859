# Production records: the record model, the SQLite store (writer thread, queue bound, retention, corrupt and
# newer files, migrations), reading back without touching the file, and `appliance records`.
from __future__ import annotations

import asyncio
import csv
import io
import json
import os
import re
import sqlite3
import time
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace

import pytest
from structlog.testing import capture_logs

from appliance import cli
from appliance.inspection.table1 import MAX_SCORE
from appliance.records import schema
from appliance.records.model import (
    INSPECTION_MAX_SCORE,
    ComponentEntry,
    JobOutcome,
    ProductEntry,
    RecordsError,
    file_sha256,
    product_from_pipeline,
    utc_iso,
)
from appliance.records.query import RecordQuery, parse_time, read_products
from appliance.records.store import RecordSettings, RecordStore

SHA = "0123456789abcdef" * 4
T0_S = 1_714_564_800.0  # 2024-05-01T12:00:00Z


def entry(i: int, *, t_s: float | None = None, product: str = "A", n: int = 3, outcome: str = "placed",
          reason: str = "", faults: tuple[str, ...] = ()) -> ProductEntry:
    comps = tuple(ComponentEntry(stage=k, kind="ham" if k == 1 else "cheese", outcome=outcome, reason=reason,
                                 x_mm=10.0 * k + i, y_mm=-5.0 * k, theta_deg=15.0 * k,
                                 inspection_score=k % (INSPECTION_MAX_SCORE + 1))
                  for k in range(1, n + 1))
    return ProductEntry(t_unix_s=T0_S + i if t_s is None else t_s, product=product, template_sha256=SHA,
                        item_index=i, belt_x0_mm=250.0 * i, components=comps, faults=faults)


def stored(path: Path) -> list[dict]:
    conn = schema.open_for_reading(path)
    try:
        return [e.to_json(pid) for pid, e in read_products(conn, RecordQuery())]
    finally:
        conn.close()


@pytest.fixture
def store(tmp_path):
    s = RecordStore.open(tmp_path)
    yield s
    s.close()


# ---- the record model -------------------------------------------------------------------------------------

@pytest.mark.parametrize(("change", "message"), [
    ({"outcome": "lost"}, "outcome 'lost' is not one of placed, dropped"),
    ({"x_mm": float("nan")}, "x_mm must be a finite number"),
    ({"x_mm": None}, "x_mm, y_mm and theta_deg are all given or all None"),
    ({"inspection_score": 9}, "inspection_score must be an integer 0..8"),
    ({"stage": 0}, "stage must be an integer 1..10000"),
    ({"kind": ""}, "kind must be 1 to 64 characters"),
])
def test_a_bad_component_field_is_one_error_naming_it(change, message):
    fields = {"stage": 2, "kind": "ham", "outcome": "placed", "x_mm": 1.0, "y_mm": 2.0, "theta_deg": 3.0}
    with pytest.raises(RecordsError, match=message):
        ComponentEntry(**{**fields, **change})


def test_a_bad_product_field_is_one_error_naming_it():
    with pytest.raises(RecordsError, match="template_sha256 must be 64 lower-case hex digits"):
        ProductEntry(T0_S, "A", SHA.upper(), 1, 0.0, ())
    with pytest.raises(RecordsError, match="belt_x0_mm must be a finite number"):
        ProductEntry(T0_S, "A", SHA, 1, float("inf"), ())
    with pytest.raises(RecordsError, match="a stage appears twice"):
        ProductEntry(T0_S, "A", SHA, 1, 0.0, (ComponentEntry(1, "ham", "placed"),) * 2)


def test_incomplete_and_why_follow_from_the_components():
    ok = entry(1)
    assert not ok.incomplete and ok.incomplete_reason == ""
    dropped = ProductEntry(T0_S, "A", SHA, 2, 0.0, (ComponentEntry(1, "ham", "placed"),
                                                    ComponentEntry(2, "ham", "dropped", "vacuum lost")))
    assert dropped.incomplete and dropped.incomplete_reason == "stage 2 dropped (vacuum lost)"
    assert ProductEntry(T0_S, "A", SHA, 3, 0.0, ()).incomplete


def test_the_inspection_scale_is_table_1s():
    assert INSPECTION_MAX_SCORE == MAX_SCORE


def test_utc_iso_and_parse_time_agree():
    assert utc_iso(T0_S + 0.25) == "2024-05-01T12:00:00.250Z"
    now = T0_S + 7200
    assert parse_time("2024-05-01T12:00:00Z", now) == T0_S
    assert parse_time("2024-05-01T12:00", now) == T0_S  # no offset: UTC, as the records are
    assert parse_time("2024-05-01T14:00:00+02:00", now) == T0_S
    assert parse_time("2h", now) == T0_S
    assert parse_time("30m", now) == now - 1800
    assert parse_time("1.5d", now) == now - 1.5 * 86400
    with pytest.raises(ValueError, match="neither an ISO 8601 time"):
        parse_time("yesterday", now)


def test_file_sha256_is_the_hash_of_the_bytes_as_stored(tmp_path):
    import hashlib
    f = tmp_path / "A.template.npz"
    f.write_bytes(os.urandom(3 * 1024 * 1024 + 17))
    assert file_sha256(f) == hashlib.sha256(f.read_bytes()).hexdigest()


def _placement(stage: int, x: float) -> SimpleNamespace:
    return SimpleNamespace(stage=stage, x_mm=x, y_mm=x / 2, theta_deg=x / 4, component="ham")


def _job(stage: int, job_id: int, kind: str = "ham") -> SimpleNamespace:
    return SimpleNamespace(stage=stage, job_id=job_id, kind=kind)


def test_a_record_from_the_pipeline_gives_every_stage_its_outcome():
    placements = tuple(_placement(k, 10.0 * k) for k in (1, 2, 3, 4))
    record = SimpleNamespace(item_index=7, belt_x0_mm=1234.5, error="",
                             plan=SimpleNamespace(placements=placements),
                             refused=[(2, "residual 0.300 of the hole over the limit 0.2")],
                             jobs=[_job(1, 101), _job(3, 103), _job(4, 104)])
    outcomes = {101: JobOutcome("placed", inspection_score=7, inspection_reason="well placed"),
                103: JobOutcome("skipped", "too late for its item")}
    e = product_from_pipeline(record, product="A", template_sha256=SHA, stage_kinds=["ham"] * 4,
                              outcomes=outcomes, faults=["robot: link lost"], t_unix_s=T0_S)
    got = [(c.stage, c.outcome, c.reason, c.x_mm, c.inspection_score) for c in e.components]
    assert got == [(1, "placed", "", 10.0, 7),
                   (2, "refused", "residual 0.300 of the hole over the limit 0.2", 20.0, None),
                   (3, "skipped", "too late for its item", 30.0, None),
                   (4, "unknown", "no outcome reported for its job", 40.0, None)]
    assert e.incomplete and e.faults == ("robot: link lost",)
    assert e.incomplete_reason.startswith("stage 2 refused (residual")


def test_a_failed_plan_records_every_taught_stage_refused_with_the_error():
    record = SimpleNamespace(item_index=8, belt_x0_mm=0.0, error="item 8: no substrate in the scan",
                             plan=None, refused=[], jobs=[])
    e = product_from_pipeline(record, product="D", template_sha256=SHA, stage_kinds=["ham", "cheese"],
                              outcomes={}, t_unix_s=T0_S)
    assert [(c.stage, c.kind, c.outcome, c.x_mm) for c in e.components] == [(1, "ham", "refused", None),
                                                                            (2, "cheese", "refused", None)]
    assert {c.reason for c in e.components} == {"item 8: no substrate in the scan"}
    assert e.incomplete_reason == "item 8: no substrate in the scan"


# ---- the store --------------------------------------------------------------------------------------------

def test_products_are_written_whole_and_read_back_as_submitted(store, tmp_path):
    sent = [entry(1), entry(2, outcome="dropped", reason="vacuum lost", faults=("a", "b")),
            entry(3, n=1, product="B")]
    for e in sent:
        assert store.submit(e)
    assert store.flush(10)
    assert store.stats.written == 3 and store.stats.dropped == store.stats.failed == 0
    assert stored(tmp_path / "records.sqlite3") == [e.to_json(k) for k, e in enumerate(sent, 1)]
    conn = sqlite3.connect(tmp_path / "records.sqlite3")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA user_version").fetchone()[0] == schema.schema_version()
    with pytest.raises(sqlite3.IntegrityError):  # the outcomes the model knows are the only ones stored
        conn.execute("INSERT INTO components VALUES (1, 9, 'ham', 0, 0, 0, 'lost', '', NULL, '')")


@pytest.mark.asyncio
async def test_submit_never_waits_for_the_flash_and_a_full_queue_refuses_the_new_product(tmp_path):
    s = RecordStore.open(tmp_path, RecordSettings(queue_max=2))
    blocker = sqlite3.connect(tmp_path / "records.sqlite3", isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")  # another writer holds the lock: the writer thread waits for it
    try:
        assert s.submit(entry(1))
        while s.queued:  # the writer has product 1 in hand, stuck on the lock
            await asyncio.sleep(0.01)
        with capture_logs() as logs:
            results = [s.submit(entry(i)) for i in (2, 3, 4, 5)]  # returns at once, the writer still stuck
        assert results == [True, True, False, False]
        assert s.stats.dropped == 2 and s.stats.written == 0
        dropped = [e for e in logs if e["event"] == "records.dropped"]
        assert [e["record"]["item_index"] for e in dropped] == [4, 5]  # the journal keeps what was refused
        assert all("queue is full (2 products" in e["reason"] for e in dropped)
        assert dropped[0]["record"] == entry(4).to_json()
    finally:
        blocker.execute("ROLLBACK")
        blocker.close()
    assert await asyncio.to_thread(s.flush, 10)
    await s.aclose()
    assert [r["item_index"] for r in stored(tmp_path / "records.sqlite3")] == [1, 2, 3]


def test_a_write_that_fails_is_rolled_back_counted_and_logged_with_the_record(tmp_path, monkeypatch):
    monkeypatch.setattr(schema, "BUSY_TIMEOUT_MS", 50)
    s = RecordStore.open(tmp_path)
    blocker = sqlite3.connect(tmp_path / "records.sqlite3", isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")
    with capture_logs() as logs:
        s.submit(entry(1))
        assert s.flush(10)
    blocker.execute("ROLLBACK")
    s.submit(entry(2))
    assert s.flush(10)
    s.close()
    assert s.stats.failed == 1 and s.stats.written == 1
    failed = [e for e in logs if e["event"] == "records.write_failed"]
    assert len(failed) == 1 and "locked" in failed[0]["reason"] and failed[0]["record"] == entry(1).to_json()
    assert [r["item_index"] for r in stored(tmp_path / "records.sqlite3")] == [2]


def test_a_closed_store_refuses_and_logs(tmp_path):
    s = RecordStore.open(tmp_path)
    s.close()
    with capture_logs() as logs:
        assert not s.submit(entry(1))
    assert s.stats.dropped == 1 and logs[0]["event"] == "records.dropped"


def test_retention_keeps_the_newest_max_products_deleting_the_oldest_in_batches(tmp_path):
    s = RecordStore.open(tmp_path, RecordSettings(max_products=20, retention_batch=5))
    with capture_logs() as logs:
        for i in range(1, 58):
            s.submit(entry(i, faults=("f",)))
            assert s.flush(10)
            assert s.products_stored <= 20
    s.close()
    rows = stored(tmp_path / "records.sqlite3")
    # Each 21st product deletes the oldest 5: 8 batches for 57 products, leaving the newest 17, whole.
    assert [r["item_index"] for r in rows] == list(range(41, 58))
    assert s.stats.deleted == 40
    assert [e["deleted"] for e in logs if e["event"] == "records.retention"] == [5] * 8
    conn = sqlite3.connect(tmp_path / "records.sqlite3")
    orphans = conn.execute("SELECT (SELECT count(*) FROM components WHERE product_id NOT IN "
                           "(SELECT id FROM products)), (SELECT count(*) FROM faults WHERE product_id NOT IN "
                           "(SELECT id FROM products))").fetchone()
    assert orphans == (0, 0)


def test_retention_keeps_the_file_within_max_bytes(tmp_path):
    max_bytes, page = 256 * 1024, 4096
    s = RecordStore.open(tmp_path, RecordSettings(max_bytes=max_bytes, retention_batch=10))
    path = tmp_path / "records.sqlite3"
    reader = sqlite3.connect(path)
    sizes = []
    for i in range(1, 301):
        s.submit(entry(i, reason="x" * 500))  # about 2 kB a product
        if i % 20 == 0:
            assert s.flush(30)
            sizes.append(reader.execute("PRAGMA page_count").fetchone()[0] * page)  # the file, WAL included
    reader.close()
    assert s.flush(30)
    s.close()
    assert max(sizes) <= max_bytes + 2 * page and path.stat().st_size <= max_bytes + 2 * page
    rows = stored(path)
    assert 50 < len(rows) < 300
    assert [r["item_index"] for r in rows] == list(range(301 - len(rows), 301))  # the newest, contiguous
    assert s.stats.deleted == 300 - len(rows) and s.stats.deleted % 10 == 0


@pytest.mark.parametrize("name", ["max_products", "max_bytes", "queue_max", "retention_batch"])
def test_bad_settings_are_refused_naming_them(name):
    with pytest.raises(RecordsError, match=f"records setting {name} must be an integer"):
        RecordSettings(**{name: 0})


def test_the_writer_and_a_reader_keep_a_small_page_cache(store):
    for i in range(20):
        store.submit(entry(i))
    assert store.flush(10.0)
    assert schema.CACHE_KIB < 2000  # below SQLite's default, which fills as the file grows
    assert store._conn.execute("PRAGMA cache_size").fetchone()[0] == -schema.CACHE_KIB
    reader = schema.open_for_reading(store.path)
    try:
        assert reader.execute("PRAGMA cache_size").fetchone()[0] == -schema.CACHE_KIB
    finally:
        reader.close()


# ---- corrupt, foreign and newer files, migrations --------------------------------------------------------

def _moved(tmp_path: Path) -> list[Path]:
    return sorted(p for p in tmp_path.iterdir() if schema.CORRUPT_INFIX in p.name)


def test_a_file_that_is_not_a_database_is_moved_aside_and_a_fresh_one_started(tmp_path):
    path = tmp_path / "records.sqlite3"
    junk = b"this is not sqlite\n" * 500
    path.write_bytes(junk)
    with capture_logs() as logs:
        s = RecordStore.open(tmp_path)
    s.submit(entry(1))
    assert s.flush(10)
    s.close()
    (moved,) = _moved(tmp_path)
    assert moved.read_bytes() == junk and moved.name.startswith("records.sqlite3.corrupt-2")
    assert s.moved_to == [moved] and s.stats.moved_aside == 1
    event = next(e for e in logs if e["event"] == "records.moved_aside")
    assert event["moved_to"] == str(moved) and "not a SQLite database" in event["reason"]
    assert [r["item_index"] for r in stored(path)] == [1]


def test_a_damaged_database_fails_its_check_and_is_moved_aside_with_its_wal(tmp_path):
    s = RecordStore.open(tmp_path)
    for i in range(1, 201):
        s.submit(entry(i, reason="r" * 200))
    assert s.flush(30)
    s.close()
    path = tmp_path / "records.sqlite3"
    data = bytearray(path.read_bytes())
    assert len(data) > 40 * 4096
    data[8 * 4096:30 * 4096] = os.urandom(22 * 4096)  # pages of the tables' b-trees
    path.write_bytes(bytes(data))
    with capture_logs() as logs:
        s = RecordStore.open(tmp_path)
    s.close()
    (moved,) = _moved(tmp_path)
    assert moved.read_bytes() == bytes(data)
    assert any(e["event"] == "records.moved_aside" and "quick_check" in e["reason"] for e in logs)
    assert stored(path) == []


def test_moving_aside_takes_the_wal_and_shm_along_and_never_overwrites(tmp_path):
    path = tmp_path / "records.sqlite3"
    for suffix in ("", "-wal", "-shm"):
        path.with_name(path.name + suffix).write_bytes(suffix.encode() or b"db")
    first = schema.move_aside(path, "test", now_s=lambda: T0_S)
    path.write_bytes(b"db 2")
    second = schema.move_aside(path, "test", now_s=lambda: T0_S)
    assert first.name == "records.sqlite3.corrupt-20240501T120000Z"
    assert second.name == "records.sqlite3.corrupt-20240501T120000Z-2"
    assert {p.name for p in tmp_path.iterdir()} == {first.name, first.name + "-shm", first.name + "-wal",
                                                    second.name}
    assert first.with_name(first.name + "-wal").read_bytes() == b"-wal" and second.read_bytes() == b"db 2"


def test_a_foreign_sqlite_database_is_moved_aside_not_written_into(tmp_path):
    path = tmp_path / "records.sqlite3"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE recipes (name TEXT)")
    conn.commit()
    conn.close()
    RecordStore.open(tmp_path).close()
    (moved,) = _moved(tmp_path)
    assert sqlite3.connect(moved).execute("SELECT name FROM sqlite_master").fetchall() == [("recipes",)]


def test_a_newer_database_is_one_error_naming_the_file_and_left_untouched(tmp_path):
    s = RecordStore.open(tmp_path)
    s.submit(entry(1))
    s.flush(10)
    s.close()
    path = tmp_path / "records.sqlite3"
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA user_version = 99")
    conn.close()
    before = path.read_bytes()
    with pytest.raises(RecordsError) as err:
        RecordStore.open(tmp_path)
    assert str(err.value).startswith(f"{path}: records schema version 99 is newer than this appliance's (1)")
    assert "\n" not in str(err.value)
    assert path.read_bytes() == before and _moved(tmp_path) == []
    with pytest.raises(RecordsError, match="schema version 99 is newer"):
        schema.open_for_reading(path)


def test_a_database_killed_before_its_tables_were_made_is_started_not_moved(tmp_path):
    path = tmp_path / "records.sqlite3"
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA journal_mode = WAL")  # the file exists, version 0, no table
    conn.close()
    s = RecordStore.open(tmp_path)
    s.close()
    assert _moved(tmp_path) == []
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    assert conn.execute("PRAGMA auto_vacuum").fetchone()[0] == 2  # incremental


def test_an_older_database_is_migrated_keeping_its_records(tmp_path, monkeypatch):
    s = RecordStore.open(tmp_path)
    s.submit(entry(1))
    s.flush(10)
    s.close()
    step = "ALTER TABLE products ADD COLUMN line TEXT NOT NULL DEFAULT 'line 1'"
    monkeypatch.setattr(schema, "MIGRATIONS", (*schema.MIGRATIONS, step))
    with capture_logs() as logs:
        RecordStore.open(tmp_path).close()
    conn = sqlite3.connect(tmp_path / "records.sqlite3")
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
    assert conn.execute("SELECT item_index, line FROM products").fetchall() == [(1, "line 1")]
    assert any(e["event"] == "records.migrated" and e["version_to"] == 2 for e in logs)


def test_a_failed_migration_leaves_the_old_version_whole(tmp_path, monkeypatch):
    RecordStore.open(tmp_path).close()
    step = "ALTER TABLE products ADD COLUMN line TEXT; ALTER TABLE no_such_table ADD COLUMN x TEXT"
    monkeypatch.setattr(schema, "MIGRATIONS", (*schema.MIGRATIONS, step))
    with pytest.raises(RecordsError, match=re.escape(
            "migration of the records schema from version 1 to 2 failed: no such table: no_such_table (the "
            "database stays at version 1)")):
        RecordStore.open(tmp_path)
    conn = sqlite3.connect(tmp_path / "records.sqlite3")
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    columns = [r[1] for r in conn.execute("PRAGMA table_info(products)")]
    assert "line" not in columns


# ---- reading without touching ------------------------------------------------------------------------------

def _snapshot(directory: Path) -> dict[str, tuple[int, int, bytes]]:
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes()) for p in directory.iterdir()}


def test_reading_a_closed_database_creates_and_changes_nothing(tmp_path):
    s = RecordStore.open(tmp_path)
    for i in range(1, 4):
        s.submit(entry(i))
    s.flush(10)
    s.close()
    before = _snapshot(tmp_path)
    assert list(before) == ["records.sqlite3"]
    assert len(stored(tmp_path / "records.sqlite3")) == 3
    assert _snapshot(tmp_path) == before


def test_reading_beside_the_writer_sees_what_is_committed(store, tmp_path):
    store.submit(entry(1))
    store.flush(10)
    assert [r["item_index"] for r in stored(tmp_path / "records.sqlite3")] == [1]
    store.submit(entry(2))
    store.flush(10)
    assert [r["item_index"] for r in stored(tmp_path / "records.sqlite3")] == [1, 2]


def test_reading_a_missing_or_corrupt_file_says_so_and_leaves_it(tmp_path):
    path = tmp_path / "records.sqlite3"
    with pytest.raises(RecordsError, match="no records database"):
        schema.open_for_reading(path)
    assert not path.exists()
    path.write_bytes(b"garbage" * 100)
    with pytest.raises(RecordsError, match="not a records database"):
        schema.open_for_reading(path)
    assert list(tmp_path.iterdir()) == [path]


def test_a_product_missing_child_rows_is_reported_not_shown(tmp_path):
    s = RecordStore.open(tmp_path)
    s.submit(entry(1))
    s.flush(10)
    s.close()
    conn = sqlite3.connect(tmp_path / "records.sqlite3")
    conn.execute("DELETE FROM components WHERE stage = 2")
    conn.commit()
    conn.close()
    with pytest.raises(RecordsError, match="product id 1: 2 of its 3 components"):
        stored(tmp_path / "records.sqlite3")


# ---- `appliance records` ---------------------------------------------------------------------------------

@pytest.fixture
def filled(tmp_path):
    s = RecordStore.open(tmp_path)
    now = time.time()
    s.submit(entry(1, t_s=now - 5 * 3600, product="A"))
    s.submit(entry(2, t_s=now - 3 * 3600, product="B", outcome="skipped", reason="too late for its item",
                   faults=("robot: link lost",)))
    s.submit(entry(3, t_s=now - 1 * 3600, product="A", n=2))
    s.submit(entry(4, t_s=now - 60, product="A", n=1))
    assert s.flush(10)
    s.close()
    return tmp_path


def records_cmd(capsys, *args: str) -> tuple[int, str, str]:
    try:
        rc = cli.main(["records", *args])
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def test_the_table_shows_each_product_and_why_it_is_incomplete(filled, capsys):
    rc, out, _ = records_cmd(capsys, "--state-dir", str(filled))
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["id", "time", "(UTC)"] and lines[-1] == "4 product(s)"
    assert [line.split()[0] for line in lines[1:-1]] == ["1", "2", "3", "4"]
    row2 = lines[2]
    assert " B " in row2 and "0/3" in row2 and "INCOMPLETE: stage 1 skipped (too late for its item)" in row2
    assert lines[1].rstrip().endswith("ok") and SHA[:12] in lines[1]


def test_json_is_one_object_per_product_with_its_components(filled, capsys):
    before = _snapshot(filled)
    rc, out, _ = records_cmd(capsys, "--state-dir", str(filled), "--json", "--since", "4h")
    assert rc == 0
    assert _snapshot(filled) == before  # read-only: nothing created or changed
    objs = [json.loads(line) for line in out.splitlines()]
    assert [o["item_index"] for o in objs] == [2, 3, 4]
    assert objs[0]["faults"] == ["robot: link lost"] and objs[0]["incomplete"] is True
    assert [len(o["components"]) for o in objs] == [3, 2, 1]
    assert objs[1]["components"][1] == entry(3, n=2).components[1].to_json()


def test_csv_is_one_row_per_component(filled, capsys):
    rc, out, _ = records_cmd(capsys, "--state-dir", str(filled), "--csv", "--product", "A")
    assert rc == 0
    rows = list(csv.DictReader(io.StringIO(out)))
    assert [(r["item_index"], r["stage"]) for r in rows] == [("1", "1"), ("1", "2"), ("1", "3"), ("3", "1"),
                                                             ("3", "2"), ("4", "1")]
    assert rows[0]["template_sha256"] == SHA and rows[0]["outcome"] == "placed"
    assert float(rows[1]["x_mm"]) == 21.0 and rows[1]["kind"] == "cheese"


def test_until_limit_and_the_table_default(filled, capsys):
    _, out, _ = records_cmd(capsys, "--state-dir", str(filled), "--json", "--until", "2h", "--limit", "1")
    assert [json.loads(line)["item_index"] for line in out.splitlines()] == [2]  # the latest before 2 h ago
    _, out, _ = records_cmd(capsys, "--state-dir", str(filled), "--limit", "2")
    assert out.splitlines()[-1] == "4 product(s), the latest 2 shown (--limit N for more)"
    iso = datetime.fromtimestamp(time.time() - 2 * 3600, UTC).isoformat()
    _, out, _ = records_cmd(capsys, "--state-dir", str(filled), "--json", "--since", iso)
    assert [json.loads(line)["item_index"] for line in out.splitlines()] == [3, 4]


@pytest.mark.parametrize(("args", "message"), [
    (["--since", "last tuesday"], "argument --since: 'last tuesday' is neither an ISO 8601 time"),
    (["--limit", "0"], "argument --limit: must be >= 1, got 0"),
    (["--limit", "many"], "argument --limit: 'many' is not an integer"),
    (["--product", ".hidden"], "argument --product: invalid product label '.hidden'"),
    (["--json", "--csv"], "argument --csv: not allowed with argument --json"),
    (["--since", "1h", "--until", "2h"], "error: --since must be before --until"),
])
def test_bad_options_are_one_line_errors_exit_2(filled, capsys, args, message):
    rc, out, err = records_cmd(capsys, "--state-dir", str(filled), *args)
    assert rc == 2 and out == ""
    assert message in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("appliance records: error:")


def test_a_missing_database_says_so_and_creates_nothing(tmp_path, capsys):
    state = tmp_path / "state"
    rc, out, err = records_cmd(capsys, "--state-dir", str(state))
    assert rc == 2 and out == ""
    assert err.strip() == (f"appliance records: error: {state / 'records.sqlite3'}: no records database (the "
                           "daemon creates it when it records its first product)")
    assert not state.exists()


def test_a_state_dir_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "state"
    f.write_text("x")
    rc, _, err = records_cmd(capsys, "--state-dir", str(f))
    assert rc == 2 and f"argument --state-dir: {f} is not a directory" in err
