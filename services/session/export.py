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

from ..common import codec
from ..common import recording as R
from .reader import Session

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


def export(rec: Session, out: Path, fmt: str) -> dict[str, int]:
    """Write the three tables into ``out``; returns rows per table (tables without rows are not written).
    A bus message that does not decode is an event with its error (never dropped silently)."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: expected parquet or csv, got {fmt!r}")
    out.mkdir(parents=True, exist_ok=True)
    tables = {name: _Table(out / f"{name}.{fmt}", fmt) for name in ("states", "traces", "events")}
    for e in rec.entries():
        if e.topic == R.JOINT_STATES:
            continue  # the state rows hold the same numbers
        times = {"log_time_ns": e.log_time, "publish_time_ns": e.publish_time}
        if e.local:
            fields = {k: v for k, v in e.record().items() if k != "frame_base64"}
            tables["events"].add({**times, "topic": e.topic, "schema": e.schema, "version": e.version,
                                  "fields": json.dumps(fields, sort_keys=True), "arrays": "{}"})
            continue
        try:
            m = e.message()
        except (codec.CodecError, ValueError) as exc:
            tables["events"].add({**times, "topic": e.topic, "schema": e.schema, "version": e.version,
                                  "fields": json.dumps({"error": str(exc)}), "arrays": "{}"})
            continue
        if m.schema == "state":
            row = dict(times)
            for k, v in m.fields.items():
                row[k] = json.dumps(v) if isinstance(v, (list, dict)) else v
            for k, v in m.arrays.items():
                row.update(_flat(k, v))
            tables["states"].add(row)
        elif m.schema == "trace":
            f = m.fields
            states = np.asarray(m.arrays["states"], dtype=float)
            ts = m.arrays.get("timestamps")
            for i, s in enumerate(states):
                row = {**times, "trace_id": f["id"], "feature": f["feature"], "v0": f["v0"], "vn": f["vn"],
                       "source": f.get("source"), "index": i, "timestamp": float(ts[i]) if ts is not None else None}
                row.update((f"s_{j}", float(x)) for j, x in enumerate(s))
                tables["traces"].add(row)
        else:
            tables["events"].add({**times, "topic": e.topic, "schema": e.schema, "version": e.version,
                                  "fields": json.dumps(m.fields, sort_keys=True),
                                  "arrays": json.dumps({k: list(a.shape) for k, a in m.arrays.items()})})
    return {name: t.close() for name, t in tables.items()}
