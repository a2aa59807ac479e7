"""``ferl session ls`` and ``ferl session info``: what a session folder holds, from its files."""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from ..common import codec
from ..common import recording as R
from .reader import Session, RecordingError, open_session, recorder_holding

_TRACE_FILE = re.compile(r"^\d{4,}-(.+)\.npz$")


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


def _when(t: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t)) if t else "-"


def _config(session_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((session_dir / "config.json").read_text())
    except (OSError, ValueError):
        return {}


@dataclass
class SessionRow:
    """One line of ``ferl session ls``."""

    name: str
    start: float | None
    duration: float | None
    scenario: str
    traces: dict[str, int]
    models: list[str]
    size: int
    recording: str
    """``ok``, ``recording`` (a live recorder holds it), ``cut`` (no footer, no recorder), ``none`` or
    the problem (``foreign``, ``damaged``); ``ok, 3 splits`` for a split log."""
    messages: int = 0


def _times(rec: Session) -> tuple[float | None, float | None]:
    first = last = None
    for f in rec.files:
        if f.complete:
            from mcap.reader import make_reader

            with open(f.path, "rb") as fh:
                st = make_reader(fh).get_summary()
            st = st.statistics if st is not None else None
            if st is None or st.message_count == 0:
                continue
            a, b = st.message_start_time, st.message_end_time
        else:
            a = b = None
            for e in f.entries():
                a = e.log_time if a is None else a
                b = e.log_time
            if a is None:
                continue
        first = a if first is None else min(first, a)
        last = b if last is None else max(last, b)
    return (first / 1e9, (last - first) / 1e9) if first is not None else (None, None)


def scenario_of(session_dir: Path, config: dict[str, Any]) -> str:
    rec = config.get("services", {}).get("recorder", {}).get("config") or {}
    if rec.get("scenario"):
        return str(rec["scenario"])
    if (session_dir / "online_scenario.json").exists():
        return "online"
    return "-"


def session_row(session_dir: Path) -> SessionRow:
    cfg = _config(session_dir)
    traces: dict[str, int] = {}
    for p in sorted((session_dir / "traces").glob("*.npz")):
        m = _TRACE_FILE.match(p.name)
        f = m.group(1) if m else "?"
        traces[f] = traces.get(f, 0) + 1
    models = sorted(p.stem for p in (session_dir / "features").glob("*.safetensors"))
    size = sum(p.stat().st_size for p in session_dir.rglob("*") if p.is_file())
    start, duration, status, n = cfg.get("created"), None, "none", 0
    if R.split_files(session_dir):
        try:
            rec = open_session(session_dir, allow_cut=True)
            status = "ok" if rec.complete else "recording" if rec.recording is not None else "cut"
            if len(rec.files) > 1:
                status += f", {len(rec.files)} splits"
            t0, duration = _times(rec)
            start = t0 or start
            n = rec.message_count
        except RecordingError as exc:
            status = "recording" if recorder_holding(session_dir) is not None else exc.kind
    return SessionRow(session_dir.name, start, duration, scenario_of(session_dir, cfg), traces, models, size, status, n)


def list_sessions(recordings: Path) -> list[SessionRow]:
    """Every session folder (one with a config.json or a session.mcap), oldest first."""
    if not recordings.is_dir():
        raise RecordingError("missing", f"{recordings}: missing: no recordings folder")
    dirs = [d for d in recordings.iterdir() if d.is_dir() and ((d / "config.json").exists() or R.split_files(d))]
    rows = [session_row(d) for d in dirs]
    return sorted(rows, key=lambda r: (r.start or 0.0, r.name))


def format_ls(rows: list[SessionRow]) -> str:
    head = f"{'session':<28} {'start (UTC)':<19} {'duration':>9} {'scenario':<9} {'messages':>9} {'traces':<22} {'models':<16} {'size':>9}  recording"
    lines = [head]
    for r in rows:
        tr = ", ".join(f"{f} {n}" for f, n in r.traces.items()) or "-"
        dur = f"{r.duration:.1f} s" if r.duration is not None else "-"
        lines.append(f"{r.name:<28} {_when(r.start):<19} {dur:>9} {r.scenario:<9} {r.messages:>9} {tr:<22} "
                     f"{', '.join(r.models) or '-':<16} {_size(r.size):>9}  {r.recording}")
    return "\n".join(lines)


@dataclass
class ChannelInfo:
    topic: str
    schema: str
    version: str
    messages: int = 0
    first: int | None = None
    last: int | None = None
    max_interval: float = 0.0
    """Longest time between two consecutive messages (s, log time)."""
    seq_gaps: int = 0
    seq_missing: int = 0
    invalid: int = 0
    """Bus messages a receiver would reject (the recorder stores what the bus carried; receivers validate)."""
    _prev_seq: dict[str, int] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return (self.last - self.first) / 1e9 if self.first is not None and self.last is not None else 0.0

    @property
    def rate(self) -> float | None:
        return (self.messages - 1) / self.duration if self.messages > 1 and self.duration > 0 else None


def _header_fields(e: Any) -> dict[str, Any]:
    """A bus message's fields as recorded, without rebuilding or validating the frame."""
    if e.encoding == "cdr":
        return orjson.loads(R.decode_cdr(R.kind(e.schema), e.data)[2])["fields"]
    rec = orjson.loads(e.data)
    return rec["fields"] if e.encoding == "legacy" else rec["frame"]["fields"]


def channel_infos(rec: Session, check: bool = True) -> list[ChannelInfo]:
    """Counts, rates, longest interval, (for channels with a ``seq`` field) sequence gaps and (``check``)
    how many bus messages a receiver would reject (``check=False``: 3x faster, ``invalid`` counts
    only what does not parse)."""
    infos: dict[str, ChannelInfo] = {}
    for e in rec.entries():
        key = f"{e.topic}\0{e.schema}\0{e.version}"
        ci = infos.get(key)
        if ci is None:
            ci = infos[key] = ChannelInfo(e.topic, e.schema, e.version)
        if ci.last is not None:
            ci.max_interval = max(ci.max_interval, (e.log_time - ci.last) / 1e9)
        ci.first = e.log_time if ci.first is None else ci.first
        ci.last = e.log_time
        ci.messages += 1
        if not e.bus or not (check or e.schema == "state"):
            continue
        try:
            fields = e.message().fields if check else _header_fields(e)
        except (codec.CodecError, ValueError, KeyError, TypeError):
            ci.invalid += 1
            continue
        if e.schema == "state" and isinstance(fields.get("seq"), int):
            prev = ci._prev_seq.get(fields.get("instance"))
            if prev is not None and fields["seq"] > prev + 1:
                ci.seq_gaps += 1
                ci.seq_missing += fields["seq"] - prev - 1
            ci._prev_seq[fields.get("instance")] = fields["seq"]
    return sorted(infos.values(), key=lambda c: c.topic)


def format_info(rec: Session, infos: list[ChannelInfo]) -> str:
    session_dir = rec.path
    meta = rec.meta("ferl.recording")
    total = sum(c.messages for c in infos)
    first = min((c.first for c in infos if c.first is not None), default=None)
    last = max((c.last for c in infos if c.last is not None), default=None)
    dur = (last - first) / 1e9 if first is not None and last is not None else 0.0
    if rec.complete:
        state = "complete"
    elif rec.recording is not None:
        state = (f"recording: recorder {rec.recording.get('instance', '?')} (pid {rec.recording.get('pid', '?')}) "
                 f"is writing it; read up to byte {rec.cut_at}")
    else:
        state = f"cut at byte {rec.cut_at} of {rec.files[-1].size} (read up to the cut)"
    comp = sorted({a for a in _compressions(rec)}) or ["-"]
    files = ", ".join(f.path.name for f in rec.files)
    lines = [f"session {meta.get('session', session_dir.name)}: {session_dir} ({files}: {_size(rec.size)}, {state}, "
             f"{rec.chunks} chunks, {'/'.join(comp)}; {rec.library}; layout {', '.join(rec.format_versions)})",
             f"start {_when(first / 1e9 if first else None)} UTC, duration {dur:.1f} s, {total} messages, "
             f"scenario {scenario_of(session_dir, _config(session_dir))}",
             "",
             f"{'channel':<30} {'schema':<30} {'messages':>8} {'rate Hz':>8} {'max gap s':>9} {'invalid':>7}  seq gaps (lost)"]
    for c in infos:
        rate = f"{c.rate:.1f}" if c.rate is not None else "-"
        seq = f"{c.seq_gaps} ({c.seq_missing})" if c.schema == "state" else ""
        lines.append(f"{c.topic:<30} {(c.schema + ' ' + c.version).strip():<30} {c.messages:>8} {rate:>8} "
                     f"{c.max_interval:>9.3f} {c.invalid:>7}  {seq}")
    versions = json.loads(meta.get("schema_versions", "{}"))
    if versions:
        lines += ["", "schema versions: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items()))]
    services = {k: json.loads(v) for k, v in rec.meta("ferl.services").items()}
    if services:
        lines += ["", "services:"]
        for name, s in sorted(services.items()):
            argv = " ".join(str(a) for a in s.get("argv", []))
            lines.append(f"  {name:<16} instance {s.get('instance', '?')}, started {_when(s.get('started'))} UTC: {argv}")
    return "\n".join(lines)


def _compressions(rec: Session) -> list[str]:
    from mcap.reader import make_reader

    out = []
    for f in rec.files:
        if f.complete:
            with open(f.path, "rb") as fh:
                s = make_reader(fh).get_summary()
            out += [ci.compression for ci in s.chunk_indexes] if s is not None else []
    return out
