"""``ferl session export``: the state stream, the traces and the events of a recording as tables.

* ``states``: one row per state message: log/publish time (ns), the scalar fields (seq, step,
  sim_time, wall_time, instance, cmd_*), and one float64 column per array element
  (``q_0`` .. ``q_6``, ``pos_7_2`` = EE z, ...);
* ``traces``: one row per state of each announced trace: trace id, feature, v0, vn, source,
  index, timestamp and ``s_0`` .. ``s_96`` (the raw state);
* ``events``: every other message: times, topic, schema, version and its fields as JSON.

Written as ``<out>/<table>.parquet`` (pyarrow, row groups of 10,000) or ``.csv``, in row groups so
a long 1 kHz stream never sits in memory whole.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from .reader import Recording

FORMATS = ("parquet", "csv")
BATCH = 10_000


class _Table:
    """Rows appended in batches to one parquet or csv file (the schema is fixed by the first batch)."""

    def __init__(self, path: Path, fmt: str):
        self.path, self.fmt = path, fmt
        self.rows: list[dict[str, Any]] = []
        self.writer: Any = None
        self.schema: pa.Schema | None = None
        self.count = 0

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        if len(self.rows) >= BATCH:
            self._flush()

    def _flush(self) -> None:
        if not self.rows:
            return
        table = pa.Table.from_pylist(self.rows, schema=self.schema)
        if self.writer is None:
            self.schema = table.schema
            self.writer = pq.ParquetWriter(self.path, self.schema) if self.fmt == "parquet" \
                else pacsv.CSVWriter(self.path, self.schema)
        self.writer.write_table(table)
        self.count += len(self.rows)
        self.rows = []

    def close(self) -> int:
        self._flush()
        if self.writer is not None:
            self.writer.close()
        return self.count


def _flat(name: str, values: Any) -> Iterable[tuple[str, Any]]:
    a = np.asarray(values)
    if a.ndim == 0:
        yield name, a.item()
        return
    for idx in np.ndindex(a.shape):
        yield f"{name}_{'_'.join(map(str, idx))}", a[idx].item()


def export(rec: Recording, out: Path, fmt: str) -> dict[str, int]:
    """Write the three tables into ``out``; returns rows per table (tables without rows are not written)."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: expected parquet or csv, got {fmt!r}")
    out.mkdir(parents=True, exist_ok=True)
    tables = {name: _Table(out / f"{name}.{fmt}", fmt) for name in ("states", "traces", "events")}
    for e in rec.entries():
        r = e.record()
        times = {"log_time_ns": e.log_time, "publish_time_ns": e.publish_time}
        if e.schema == "state":
            row = dict(times)
            for k, v in r["fields"].items():
                row[k] = json.dumps(v) if isinstance(v, (list, dict)) else v
            for k, v in r["values"].items():
                row.update(_flat(k, v))
            tables["states"].add(row)
        elif e.schema == "trace":
            f = r["fields"]
            states = np.asarray(r["values"]["states"], dtype=float)
            ts = r["values"].get("timestamps")
            for i, s in enumerate(states):
                row = {**times, "trace_id": f["id"], "feature": f["feature"], "v0": f["v0"], "vn": f["vn"],
                       "source": f.get("source"), "index": i, "timestamp": float(ts[i]) if ts is not None else None}
                row.update((f"s_{j}", float(x)) for j, x in enumerate(s))
                tables["traces"].add(row)
        else:
            fields = r.get("fields", {k: v for k, v in r.items() if k != "frame_base64"})
            tables["events"].add({**times, "topic": e.topic, "schema": e.schema, "version": e.version,
                                  "fields": json.dumps(fields, sort_keys=True),
                                  "arrays": json.dumps({k: d["shape"] for k, d in r.get("arrays", {}).items()})})
    return {name: t.close() for name, t in tables.items()}
