# The latest production records as OPC UA tags: read back from the records database after each product.
"""RecordsFeed: the newest `count` products of records.sqlite3 as the values of the server's Records tags.

What a SCADA/MES reads is what the database holds, not what the daemon meant to write: after each product
is submitted (``product_submitted()``, on the daemon's loop) the feed waits for the writer thread to commit
it, then reads the newest products back through the records query API (appliance.records.query) on a
read-only connection, off the event loop. Refreshes coalesce: products recorded while one read runs are all
picked up by the next. A read that fails (the database moved aside as corrupt, a locked file) is logged
once per distinct error and the tags keep their last values; the next product tries again.

Tags (under Objects/<server_name>/Records, read-only for every client, Slot00 the newest):

    Records.Stored             Int64   products in the database
    Records.LastId             Int64   the newest product's record id (0: none yet)
    Records.Latest             String  the slots below as one JSON array, newest first
    Records.SlotNN.Id          Int64   record id (0: empty slot)
    Records.SlotNN.Time        DateTime  when the product was finished (UTC)
    Records.SlotNN.Product     String  the product label
    Records.SlotNN.TemplateSha256  String  SHA-256 of the template file it was planned with
    Records.SlotNN.ItemIndex   Int64   the item's index in its scan stream
    Records.SlotNN.Incomplete  Boolean
    Records.SlotNN.IncompleteReason  String
    Records.SlotNN.Placements  String  JSON array: per stage its kind, planned x_mm, y_mm, theta_deg (item's
                                       scan frame), outcome, reason, inspection score
    Records.SlotNN.Faults      String  JSON array of the faults seen while it was made
"""

from __future__ import annotations

import asyncio
import datetime
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog
from asyncua import ua

from appliance.records.model import ProductEntry, RecordsError
from appliance.records.query import RecordQuery, count_products, read_products
from appliance.records.schema import open_for_reading

log = structlog.get_logger(__name__)

DEFAULT_SLOTS = 10
MAX_SLOTS = 100
FLUSH_TIMEOUT_S = 5.0  # a refresh waits this long for the writer thread to commit what was submitted
EMPTY_TIME = datetime.datetime(1601, 1, 1, tzinfo=datetime.UTC)  # OPC UA's zero DateTime

V = ua.VariantType
SLOT_FIELDS: dict[str, ua.VariantType] = {
    "Id": V.Int64, "Time": V.DateTime, "Product": V.String, "TemplateSha256": V.String,
    "ItemIndex": V.Int64, "Incomplete": V.Boolean, "IncompleteReason": V.String, "Placements": V.String,
    "Faults": V.String,
}
EMPTY_SLOT: dict[str, Any] = {"Id": 0, "Time": EMPTY_TIME, "Product": "", "TemplateSha256": "",
                              "ItemIndex": 0, "Incomplete": False, "IncompleteReason": "",
                              "Placements": "[]", "Faults": "[]"}


def slot_name(k: int) -> str:
    return f"Slot{k:02d}"


def record_tags(slots: int) -> dict[str, ua.VariantType]:
    """Tag path -> type of the Records folder with `slots` slots (all read-only)."""
    out = {"Records.Stored": V.Int64, "Records.LastId": V.Int64, "Records.Latest": V.String}
    for k in range(slots):
        out.update({f"Records.{slot_name(k)}.{name}": vtype for name, vtype in SLOT_FIELDS.items()})
    return out


def slot_values(record_id: int, entry: ProductEntry) -> dict[str, Any]:
    return {"Id": record_id, "Time": datetime.datetime.fromtimestamp(entry.t_unix_s, datetime.UTC),
            "Product": entry.product, "TemplateSha256": entry.template_sha256, "ItemIndex": entry.item_index,
            "Incomplete": entry.incomplete, "IncompleteReason": entry.incomplete_reason,
            "Placements": json.dumps([c.to_json() for c in entry.components], separators=(",", ":")),
            "Faults": json.dumps(list(entry.faults), separators=(",", ":"))}


def tag_values(stored: int, latest: list[tuple[int, ProductEntry]], slots: int) -> dict[str, Any]:
    """The Records tags' values for `latest` (newest first, at most `slots`)."""
    out: dict[str, Any] = {"Records.Stored": stored, "Records.LastId": latest[0][0] if latest else 0,
                           "Records.Latest": json.dumps([e.to_json(i) for i, e in latest[:slots]],
                                                        separators=(",", ":"))}
    for k in range(slots):
        values = slot_values(*latest[k]) if k < len(latest) else EMPTY_SLOT
        out.update({f"Records.{slot_name(k)}.{name}": v for name, v in values.items()})
    return out


@dataclass
class FeedStats:
    refreshes: int = 0
    failures: int = 0


class RecordsFeed:
    """The Records tags of one daemon (module doc). `database` is records.sqlite3; `flush(timeout_s)` waits
    for the writer thread (RecordStore.flush); `on_change` is called on the loop after each refresh."""

    def __init__(self, database: Path, *, slots: int = DEFAULT_SLOTS,
                 flush: Callable[[float], bool] | None = None,
                 on_change: Callable[[], None] = lambda: None) -> None:
        if not 1 <= slots <= MAX_SLOTS:
            raise RecordsError(f"records slots must be 1..{MAX_SLOTS}, got {slots}")
        self.database, self.slots, self.flush, self.on_change = database, slots, flush, on_change
        self.values: dict[str, Any] = tag_values(0, [], slots)
        self.stats = FeedStats()
        self._dirty = asyncio.Event()
        self._last_error = ""

    def product_submitted(self) -> None:
        """A product went to the record store: read the database again once it is committed."""
        self._dirty.set()

    def _read(self) -> dict[str, Any]:
        if self.flush is not None and not self.flush(FLUSH_TIMEOUT_S):
            log.warning("records_feed.flush_timeout", timeout_s=FLUSH_TIMEOUT_S,
                        note="reading what is committed so far")
        conn = open_for_reading(self.database)
        try:
            latest = list(read_products(conn, RecordQuery(limit=self.slots)))
            stored = count_products(conn, RecordQuery())
        finally:
            conn.close()
        latest.reverse()
        return tag_values(stored, latest, self.slots)

    async def refresh(self) -> bool:
        """Read the newest products now; False (logged) when the database cannot be read."""
        try:
            values = await asyncio.to_thread(self._read)
        except RecordsError as exc:
            self.stats.failures += 1
            if str(exc) != self._last_error:
                self._last_error = str(exc)
                log.warning("records_feed.unreadable", path=str(self.database), error=str(exc))
            return False
        self._last_error = ""
        self.stats.refreshes += 1
        if values != self.values:
            self.values = values
            self.on_change()
        return True

    async def run(self) -> None:
        """Refresh at start (a database already there), then after every product submitted."""
        if self.database.exists():
            await self.refresh()
        while True:
            await self._dirty.wait()
            self._dirty.clear()
            await self.refresh()
