# The records database's schema, its versions and migrations, and opening it to write or only to read.
"""records.sqlite3: schema and opening.

Tables (schema version 1):

- ``products``: one row per product. ``id`` (AUTOINCREMENT: never reused, so a reader that remembers the last
  id it saw misses nothing), ``t_unix_s`` and ``t_utc`` (ISO 8601, Z), ``product``, ``template_sha256``,
  ``item_index``, ``belt_x0_mm``, ``incomplete`` (0/1), ``incomplete_reason``, and ``n_components`` and
  ``n_faults``: how many child rows it has, so a reader can tell a product is whole.
- ``components``: (product_id, stage) -> kind, x_mm, y_mm, theta_deg (planned; NULL: not planned),
  outcome, reason, inspection_score (0..8 or NULL), inspection_reason.
- ``faults``: (product_id, seq) -> fault text.

The version is ``PRAGMA user_version``. MIGRATIONS[k] takes a database from version k to k + 1, in one
transaction with the version update (SQLite's DDL is transactional: a migration that fails leaves the old
version whole). A database newer than SCHEMA_VERSION is refused in one line naming the file, never touched.

Opening to write (:func:`open_for_writing`): WAL journal, synchronous=FULL (a commit is on the flash when it
returns, power loss included), a page cache of CACHE_KIB (readers' too: memory bounded whatever the file's
size), incremental auto-vacuum (so retention can give deleted pages back to the file
system). A file that is not a SQLite database, fails ``PRAGMA quick_check`` or holds tables that are not these
is moved aside as ``records.sqlite3.corrupt-<UTC time>`` (with its -wal and -shm), logged, and a fresh
database is started: production goes on, and the damaged file is kept for whoever wants to look at it.

Opening to read (:func:`open_for_reading`): never creates or changes a file. SQLite's read-only mode still
creates the -wal and -shm files of a WAL database that has none, so a database without a -wal (no writer
has it open) is opened ``immutable``; one with a -wal is opened read-only and read through its WAL.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import quote

import structlog

from appliance.records.model import OUTCOMES, RecordsError

log = structlog.get_logger(__name__)

FILE_NAME = "records.sqlite3"
SIDE_SUFFIXES = ("-wal", "-shm")
CORRUPT_INFIX = ".corrupt-"
SQLITE_MAGIC = b"SQLite format 3\x00"
BUSY_TIMEOUT_MS = 5_000  # another connection's write lock: wait this long before a write fails
JOURNAL_SIZE_LIMIT_BYTES = 8 * 1024 * 1024  # the -wal is truncated to this after a checkpoint
AUTO_VACUUM_INCREMENTAL = 2
# Page cache of each connection. SQLite's default (2000 KiB) fills as the file grows, about a day of
# production, and stays: resident memory the daemon never gives back. The writer appends and deletes the
# oldest, readers read the newest rows: a few dozen pages are all either touches, the rest is the OS's cache.
CACHE_KIB = 256

_OUTCOME_SQL = ", ".join(f"'{o}'" for o in OUTCOMES)

SCHEMA_V1 = f"""
CREATE TABLE products (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    t_unix_s REAL NOT NULL,
    t_utc TEXT NOT NULL,
    product TEXT NOT NULL,
    template_sha256 TEXT NOT NULL,
    item_index INTEGER NOT NULL,
    belt_x0_mm REAL NOT NULL,
    incomplete INTEGER NOT NULL CHECK (incomplete IN (0, 1)),
    incomplete_reason TEXT NOT NULL,
    n_components INTEGER NOT NULL,
    n_faults INTEGER NOT NULL
);
CREATE INDEX products_by_time ON products (t_unix_s);
CREATE INDEX products_by_label ON products (product, t_unix_s);
CREATE TABLE components (
    product_id INTEGER NOT NULL REFERENCES products (id) ON DELETE CASCADE,
    stage INTEGER NOT NULL,
    kind TEXT NOT NULL,
    x_mm REAL,
    y_mm REAL,
    theta_deg REAL,
    outcome TEXT NOT NULL CHECK (outcome IN ({_OUTCOME_SQL})),
    reason TEXT NOT NULL,
    inspection_score INTEGER CHECK (inspection_score BETWEEN 0 AND 8),
    inspection_reason TEXT NOT NULL,
    PRIMARY KEY (product_id, stage)
) WITHOUT ROWID;
CREATE TABLE faults (
    product_id INTEGER NOT NULL REFERENCES products (id) ON DELETE CASCADE,
    seq INTEGER NOT NULL,
    fault TEXT NOT NULL,
    PRIMARY KEY (product_id, seq)
) WITHOUT ROWID;
"""

# MIGRATIONS[k]: version k -> k + 1 (statements run in one transaction with the user_version update).
MIGRATIONS: tuple[str, ...] = (SCHEMA_V1,)
TABLES = ("products", "components", "faults")


def schema_version() -> int:
    return len(MIGRATIONS)


def side_files(path: Path) -> list[Path]:
    return [path.with_name(path.name + s) for s in SIDE_SUFFIXES]


class _Unusable(Exception):
    """The file is not a usable records database (corrupt or foreign): moved aside by the writer."""


def _tables(conn: sqlite3.Connection) -> set[str]:
    rows = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
    return {r[0] for r in rows} - {"sqlite_sequence"}


def _check(conn: sqlite3.Connection, path: Path, *, quick_check: bool) -> int:
    """The database's version, after checking it is one of ours; _Unusable or RecordsError otherwise."""
    try:
        version = int(conn.execute("PRAGMA user_version").fetchone()[0])
        tables = _tables(conn)
        if quick_check:
            problems = [r[0] for r in conn.execute("PRAGMA quick_check(5)").fetchall()]
            if problems != ["ok"]:
                raise _Unusable("quick_check: " + "; ".join(problems))
    except sqlite3.DatabaseError as exc:
        raise _Unusable(str(exc)) from exc
    if version > schema_version():
        raise RecordsError(f"{path}: records schema version {version} is newer than this appliance's "
                           f"({schema_version()}): install the appliance that wrote it, or move the file "
                           "away to start a new one")
    if version < 0 or (version == 0 and tables) or (version > 0 and not set(TABLES) <= tables):
        raise _Unusable(f"schema version {version} with tables {sorted(tables) or 'none'}: not a records "
                        "database")
    return version


def _migrate(conn: sqlite3.Connection, path: Path, version: int) -> None:
    for k in range(version, schema_version()):
        try:
            conn.execute("BEGIN IMMEDIATE")
            for statement in MIGRATIONS[k].split(";"):
                if statement.strip():
                    conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {k + 1}")
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            with contextlib.suppress(sqlite3.Error):
                conn.execute("ROLLBACK")
            raise RecordsError(f"{path}: migration of the records schema from version {k} to {k + 1} "
                               f"failed: {exc} (the database stays at version {k})") from exc
        if k > 0:
            log.info("records.migrated", path=str(path), version_from=k, version_to=k + 1)


def move_aside(path: Path, reason: str, *, now_s: Callable[[], float] = time.time) -> Path:
    """Rename path (and its -wal, -shm) to <name>.corrupt-<UTC time>[-n]; logged. Returns the new name."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now_s()))
    base = path.with_name(f"{path.name}{CORRUPT_INFIX}{stamp}")
    target, n = base, 1
    while target.exists() or any(s.exists() for s in side_files(target)):
        n += 1
        target = base.with_name(f"{base.name}-{n}")
    for src, dst in zip([path, *side_files(path)], [target, *side_files(target)], strict=True):
        if os.path.lexists(src):
            os.replace(src, dst)
    log.error("records.moved_aside", path=str(path), moved_to=str(target), reason=reason,
              note="a fresh records database is started")
    return target


def _connect_rw(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
    conn.execute(f"PRAGMA cache_size = -{CACHE_KIB}")
    return conn


def _configure(conn: sqlite3.Connection, fresh: bool) -> None:
    if fresh:
        conn.execute("PRAGMA auto_vacuum = INCREMENTAL")  # before the first table: fixed from then on
        if conn.execute("PRAGMA auto_vacuum").fetchone()[0] != AUTO_VACUUM_INCREMENTAL:
            conn.execute("VACUUM")  # a file already started (killed before its tables): rebuilt, empty
    mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
    if str(mode).lower() != "wal":
        raise sqlite3.OperationalError(f"journal_mode WAL refused (got {mode})")
    conn.execute("PRAGMA synchronous = FULL")
    conn.execute(f"PRAGMA journal_size_limit = {JOURNAL_SIZE_LIMIT_BYTES}")
    conn.execute("PRAGMA foreign_keys = ON")


def _looks_like_sqlite(path: Path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(len(SQLITE_MAGIC))
    return head in (b"", SQLITE_MAGIC)  # an empty file is a database not yet started


def open_for_writing(path: Path, *, quick_check: bool = True) -> tuple[sqlite3.Connection, list[Path]]:
    """A connection to the records database at ``path``, at the current schema version, and the files a
    corrupt database was moved to (empty, or one). RecordsError for a newer schema, a failed migration or a
    file that cannot be opened or moved."""
    moved: list[Path] = []
    for _ in range(2):
        if path.exists() and not path.is_file():
            raise RecordsError(f"{path}: is not a regular file")
        conn = None
        try:
            if path.exists() and not _looks_like_sqlite(path):
                raise _Unusable("not a SQLite database (bad header)")
            conn = _connect_rw(path)
            version = _check(conn, path, quick_check=quick_check)
            try:
                _configure(conn, version == 0)  # no table yet: a new file, or one killed while it started
            except sqlite3.DatabaseError as exc:
                raise _Unusable(str(exc)) from exc
            _migrate(conn, path, version)
            return conn, moved
        except _Unusable as exc:
            if conn is not None:
                conn.close()
            if moved:
                raise RecordsError(f"{path}: a fresh records database is unusable too: {exc}") from exc
            try:
                moved.append(move_aside(path, str(exc)))
            except OSError as move_exc:
                raise RecordsError(f"{path}: corrupt records database ({exc}) and it cannot be moved "
                                   f"aside: {move_exc}") from move_exc
        except (RecordsError, OSError, sqlite3.Error) as exc:
            if conn is not None:
                conn.close()
            if isinstance(exc, RecordsError):
                raise
            raise RecordsError(f"{path}: cannot open the records database: {exc}") from exc
    raise AssertionError("unreachable")


def open_for_reading(path: Path) -> sqlite3.Connection:
    """A read-only connection that creates and changes nothing; RecordsError naming the file if it is
    missing, not a records database or of another schema version."""
    if not path.exists():
        raise RecordsError(f"{path}: no records database (the daemon creates it when it records its first "
                           "product)")
    if not path.is_file():
        raise RecordsError(f"{path}: is not a regular file")
    try:
        if not _looks_like_sqlite(path):
            raise RecordsError(f"{path}: not a records database (not a SQLite file)")
    except OSError as exc:
        raise RecordsError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    live = path.with_name(path.name + "-wal").exists()
    uri = f"file:{quote(str(path.resolve()))}?mode=ro" + ("" if live else "&immutable=1")
    try:
        conn = sqlite3.connect(uri, uri=True, isolation_level=None)
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        conn.execute(f"PRAGMA cache_size = -{CACHE_KIB}")
        version = _check(conn, path, quick_check=False)
    except _Unusable as exc:
        raise RecordsError(f"{path}: not a usable records database: {exc}") from exc
    except sqlite3.Error as exc:
        raise RecordsError(f"{path}: cannot open the records database: {exc}") from exc
    if version != schema_version():
        conn.close()
        if version == 0:
            raise RecordsError(f"{path}: the records database is empty (not started yet)")
        raise RecordsError(f"{path}: records schema version {version}; this appliance reads version "
                           f"{schema_version()} (the daemon migrates it when it next starts)")
    return conn
