"""Read ``.rrd`` recordings back with rerun's own API (the one place that knows that API).

rerun-sdk 0.41: ``rerun.chunk.RrdReader(path).stream()`` yields ``Chunk`` objects; each has an
``entity_path``, ``is_static``, ``timeline_names`` and ``to_record_batch()`` (Arrow), whose component
columns are named ``Archetype:field`` (e.g. ``Points3D:positions``), one list per logged row. A file
left without a footer (its writer was killed) is still read by the streaming reader; that is reported
as ``complete=False``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_CONTROL = ("rerun.controls.RowId",)


@dataclass
class EntitySummary:
    """What one entity holds across a recording."""

    path: str
    rows: int = 0
    """Logged rows (one per ``log`` call), static and temporal."""
    static: bool = False
    """Whether any static data was logged here."""
    timelines: set[str] = field(default_factory=set)
    components: dict[str, int] = field(default_factory=dict)
    """Component column (``Archetype:field`` or a custom name) -> rows carrying it."""
    max_instances: dict[str, int] = field(default_factory=dict)
    """Component -> the largest number of instances in one row (e.g. points of one cloud)."""


@dataclass
class RrdSummary:
    """Entities, component counts and point counts of one or more ``.rrd`` files of a recording."""

    paths: list[Path]
    application_ids: set[str]
    recording_ids: set[str]
    entities: dict[str, EntitySummary]
    blueprints: int
    """Blueprint stores found (one per file that was given a default blueprint)."""
    complete: bool
    """False when some file has no footer (its writer did not close it)."""

    def has(self, entity: str) -> bool:
        return _norm(entity) in self.entities

    def under(self, prefix: str) -> list[str]:
        """Entity paths below (or equal to) ``prefix``, sorted."""
        p = _norm(prefix).rstrip("/")
        return sorted(e for e in self.entities if e == p or e.startswith(p + "/"))

    def points(self, entity: str) -> int:
        """Points in the largest ``Points3D`` row logged at ``entity`` (0 if none)."""
        e = self.entities.get(_norm(entity))
        return 0 if e is None else e.max_instances.get("Points3D:positions", 0)

    def count(self, entity: str, component: str) -> int:
        """Rows of ``component`` logged at ``entity``."""
        e = self.entities.get(_norm(entity))
        return 0 if e is None else e.components.get(component, 0)


def _norm(entity: str) -> str:
    return entity if entity.startswith("/") else "/" + entity


def _reader(path: Path):
    from rerun.chunk import RrdReader

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = RrdReader(path)
    complete = not any("no footer" in str(w.message) for w in caught)
    return reader, complete


def _chunks(path: Path, store=None):
    reader, _ = _reader(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield from reader.stream(store=store)


def read_rrd(*paths: str | Path) -> RrdSummary:
    """Summarise the recording stores of one or more ``.rrd`` files (merged by entity path)."""
    if not paths:
        raise ValueError("read_rrd: expected at least one .rrd path")
    files = [Path(p) for p in paths]
    apps: set[str] = set()
    rids: set[str] = set()
    entities: dict[str, EntitySummary] = {}
    blueprints = 0
    complete = True
    for path in files:
        reader, ok = _reader(path)
        complete &= ok
        blueprints += len(reader.blueprints())
        for store in reader.recordings():
            apps.add(store.application_id)
            rids.add(store.recording_id)
            for chunk in _chunks(path, store):
                e = entities.setdefault(chunk.entity_path, EntitySummary(chunk.entity_path))
                e.rows += chunk.num_rows
                e.static |= chunk.is_static
                e.timelines.update(chunk.timeline_names)
                batch = chunk.to_record_batch()
                for name, column in zip(batch.schema.names, batch.columns):
                    if name in _CONTROL or name in chunk.timeline_names:
                        continue
                    present = column.null_count
                    e.components[name] = e.components.get(name, 0) + len(column) - present
                    if hasattr(column, "value_lengths"):
                        lengths = column.value_lengths().drop_null().to_numpy()
                        if lengths.size:
                            e.max_instances[name] = max(e.max_instances.get(name, 0), int(lengths.max()))
    return RrdSummary(files, apps, rids, entities, blueprints, complete)


def read_session(session_dir: str | Path) -> RrdSummary:
    """All ``*.rrd`` files of a session folder, merged."""
    d = Path(session_dir)
    files = sorted(d.glob("*.rrd"))
    if not files:
        raise FileNotFoundError(f"{d}: no .rrd files")
    return read_rrd(*files)


def read_values(path: str | Path, entity: str, component: str) -> list[np.ndarray]:
    """Every row of ``component`` at ``entity`` as a numpy array, in file order (e.g. losses, field values)."""
    out: list[np.ndarray] = []
    target = _norm(entity)
    reader, _ = _reader(Path(path))
    for store in reader.recordings():
        for chunk in _chunks(Path(path), store):
            if chunk.entity_path != target:
                continue
            batch = chunk.to_record_batch()
            if component not in batch.schema.names:
                continue
            for row in batch.column(component).to_pylist():
                if row is not None:
                    out.append(np.asarray(row))
    return out


@dataclass
class ViewSummary:
    """One view of a blueprint: its class (``3D``, ``TimeSeries``, ``TextLog``, ...), name, origin, contents."""

    kind: str
    name: str
    origin: str
    contents: list[str]
    """Query expressions (``$origin/**``, ``/world/scene/**``, ``-/a/b``), as logged."""

    def selects(self, entity: str) -> bool:
        """Whether ``entity`` is in the view (rerun's rules: the last matching expression decides,
        ``-`` excludes, ``/**`` is the subtree)."""
        chosen = False
        for expr in self.contents:
            exclude = expr.startswith("-")
            rule = expr.lstrip("+-").strip().replace("$origin", self.origin.rstrip("/"))
            rule = _norm(rule) if rule else "/"
            if rule.endswith("/**"):
                base = rule[:-3].rstrip("/")
                hit = base == "" or entity == base or entity.startswith(base + "/")
            else:
                hit = entity == rule
            if hit:
                chosen = not exclude
        return chosen


@dataclass
class BlueprintSummary:
    """The default blueprint of a ``.rrd`` file: the timeline it opens on, its play state, its views."""

    timeline: str | None
    play_state: int | None
    """rerun's PlayState: 1 paused, 2 playing, 3 following (the cursor at the newest data)."""
    views: list[ViewSummary]


def _last(batch, column: str):
    if column not in batch.schema.names:
        return None
    rows = [r for r in batch.column(column).to_pylist() if r is not None]
    return rows[-1] if rows else None


def read_blueprint(path: str | Path) -> BlueprintSummary:
    """The (last sent) default blueprint of one ``.rrd`` file."""
    reader, _ = _reader(Path(path))
    stores = reader.blueprints()
    if not stores:
        raise ValueError(f"{path}: no blueprint in this recording")
    panel: dict[str, Any] = {}
    views: dict[str, dict[str, Any]] = {}
    for chunk in _chunks(Path(path), stores[-1]):
        batch = chunk.to_record_batch()
        entity = chunk.entity_path
        if entity == "/time_panel":
            for key, column in (("timeline", "TimePanelBlueprint:timeline"), ("play_state", "TimePanelBlueprint:play_state")):
                value = _last(batch, column)
                if value is not None:
                    panel[key] = value[0] if isinstance(value, list) else value
        elif entity.startswith("/view/"):
            view_id = entity.split("/")[2]
            v = views.setdefault(view_id, {})
            for key, column in (("kind", "ViewBlueprint:class_identifier"), ("name", "ViewBlueprint:display_name"),
                                ("origin", "ViewBlueprint:space_origin"), ("contents", "ViewContents:query")):
                value = _last(batch, column)
                if value is not None:
                    v[key] = value if key == "contents" else value[0]
    out = [ViewSummary(v.get("kind", "?"), v.get("name", ""), v.get("origin", "/"), list(v.get("contents", ["$origin/**"])))
           for v in views.values()]
    return BlueprintSummary(panel.get("timeline"), panel.get("play_state"), sorted(out, key=lambda v: v.name))


def views_without_data(blueprint: BlueprintSummary, summary: RrdSummary, timeline: str | None = None) -> list[str]:
    """Names of the views whose subject shows nothing on ``timeline`` (default: the blueprint's) at its
    end: no entity of the view's first content expression (its subject: ``$origin/**``, or the field
    of a feature view, not the furniture and objects shown beside it) holds rows on that timeline."""
    tl = timeline or blueprint.timeline
    out = []
    for v in blueprint.views:
        subject = ViewSummary(v.kind, v.name, v.origin, v.contents[:1])
        if not any(subject.selects(e.path) and tl in e.timelines for e in summary.entities.values()):
            out.append(v.name)
    return out
