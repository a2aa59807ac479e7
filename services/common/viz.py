"""Rerun logging shared by every service: one recording id per session, one ``.rrd`` per service.

``init_rerun(service, session, mode)`` returns a :class:`Viz`. With ``mode="save"`` it streams to
``<recordings_dir>/<session>/<service>.rrd``; with ``"connect"`` to a running viewer (gRPC); with
``"off"`` every method returns at once. All services of a session use the same application id
(``ferl``) and the same recording id (:func:`recording_id`), so ``rerun recordings/<session>/*.rrd``
shows them as ONE recording.

Entity layout (the blueprint from :func:`blueprint` lays these out):

| entity | content | time |
|---|---|---|
| ``world/scene/{table,mount,legs,cabinet}`` | furniture boxes/capsules | static |
| ``world/objects/<label>`` | object transform; geometry on ``.../geom`` (static) | ``sim_time``/``step`` |
| ``world/arm/link_k`` | link transform (world frame); capsule on ``.../geom`` (static) | ``sim_time``/``step`` |
| ``world/ee_path`` | EE path line strip | ``sim_time``/``step`` |
| ``world/traces/<feature>/<trace_id>`` | EE path of a trace, segments coloured by order (+ points) | ``sim_time`` |
| ``training/<feature>/loss`` | scalar loss per epoch | ``train_iter`` |
| ``features/<name>/learned``, ``.../ground_truth`` | point cloud coloured by value (+ ``value``) | ``train_iter`` |
| ``features/<name>/legend`` | the field views' colour scale (values of purple, green, yellow) as text | ``train_iter`` |
| ``robot/{q,dq,tau,tau_ext}`` | joint angles / velocities / torques / external torques, 7 series each | ``sim_time``/``step`` |
| ``robot/ee_speed`` | EE speed (m/s, the norm of ``J(q) dq``) | ``sim_time``/``step`` |
| ``events/<service>`` | text log of notable events | any |

The blueprint opens on the ``log_time`` timeline (every service's wall clock, set on every row),
following its end, so every view shows the newest data as a recording opens.

Times: every ``log_*`` method takes the times it is logged at as keywords; unspecified timelines
are not set (the stream's time is reset per call, so one service's timelines never leak into
another kind of data).

Splits (like ``ros2 bag record --max-bag-size/--max-bag-duration``): with ``split_bytes`` /
``split_seconds`` the service's file continues in ``<service>-0001.rrd``, ``-0002``, ... (checked on
the logging path, one ``os.stat`` a second at most); each split re-sends the blueprint, the recording
name and the static data, so it opens alone; ``budget_bytes`` then removes the oldest splits (an event).
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ferl.errors import FerlError
from ferl.robot.jaco import JOINTS, N_JOINTS
from ferl.world.mjcf import HAND_LENGTH, LINK_RADII, OBJECT_SHIFT
from ferl.state import EE_POSITION, STATE_DIM
from ferl.world import scene as sc
from ferl.world.scene import Scene

APPLICATION_ID = "ferl"
MODES = ("save", "connect", "off")
SIM_TIME = "sim_time"
"""Simulator clock (s, a duration timeline): state, arm, objects, traces."""
STEP = "step"
"""Simulator step / state sequence number (sequence timeline)."""
TRAIN_ITER = "train_iter"
"""Training epoch of a feature learner (sequence timeline)."""
LOG_TIME = "log_time"
"""Wall clock that rerun sets on every row of every service: the timeline the blueprint opens on."""
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
"""Series colours (matplotlib's tab10); a feature's colour is :func:`series_color`."""
FEATURE_COLORS = {"laptop": PALETTE[0], "table": PALETTE[1], "coffee": PALETTE[2], "proxemics": PALETTE[3],
                  "between_objects": PALETTE[4]}
ARM_SERIES = (("q", "Joint angles (rad)"), ("dq", "Joint velocities (rad/s)"), ("tau", "Joint torques (N m)"),
              ("tau_ext", "External joint torques (N m)"))
"""``robot/<name>``: 7 series each (j1..j7), and their view titles."""
FIELD_RADIUS = -2.5
"""Point radius of feature-field clouds: negative = screen pixels (rerun's UI points), so 10,000
points never bury the scene however close the camera is."""
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_FEATURES = ("laptop", "table")
"""Features the blueprint has field views for before any field is logged."""
RECORDING_NAMESPACE = uuid.UUID("4b6f1f0e-2a7c-5d1e-9f3a-6e0c7a1b2d34")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TRACE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:-]*$")

# A few anchors of matplotlib's viridis; values in between are interpolated linearly.
_VIRIDIS = np.array(
    [[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
     [31, 158, 137], [53, 183, 121], [109, 205, 89], [180, 222, 44], [253, 231, 37]],
    dtype=float,
)


SAVE_FLUSH_TICK_S = 1.0
"""Chunk batching period of saved recordings (s); a viewer connection keeps rerun's default."""
SPLIT_CHECK_S = 1.0
"""How often (s, at most) the logging path looks at the file's size and age (one ``os.stat``)."""


class RerunConfigError(FerlError, ValueError):
    """A Rerun option (mode, session, service, url) is invalid; the message names it."""


def check_name(what: str, value: str) -> str:
    """A session/service/feature name usable in paths and entity paths (letters, digits, ``_.-``)."""
    if not isinstance(value, str) or not _NAME.match(value):
        raise RerunConfigError(f"{what}: expected letters, digits, '_', '.', '-' (not starting with a symbol), got {value!r}")
    return value


def recording_id(session: str) -> str:
    """The recording id every service of ``session`` logs to (a UUID derived from the name)."""
    return str(uuid.uuid5(RECORDING_NAMESPACE, check_name("session", session)))


def recording_path(recordings_dir: str | Path, session: str, service: str) -> Path:
    """``<recordings_dir>/<session>/<service>.rrd``."""
    return Path(recordings_dir) / check_name("session", session) / f"{check_name('service', service)}.rrd"


def split_path(first: Path, index: int) -> Path:
    """The ``index``-th file of a service's recording: ``<service>.rrd`` (0), ``<service>-0001.rrd``, ..."""
    first = Path(first)
    return first if index == 0 else first.with_name(f"{first.stem}-{index:04d}.rrd")


def split_paths(first: Path) -> list[Path]:
    """The existing later splits (``<service>-NNNN.rrd``) next to ``first`` (``<service>.rrd``), in order."""
    first = Path(first)
    pattern = re.compile(rf"^{re.escape(first.stem)}-(\d{{4,}})\.rrd$")
    found = [(int(m.group(1)), p) for p in first.parent.glob(f"{first.stem}-*.rrd") if (m := pattern.match(p.name))]
    return [p for _, p in sorted(found)]


@dataclass(frozen=True)
class RerunConfig:
    """How a service logs to Rerun (the ``--rerun`` family of CLI options)."""

    mode: str = "save"
    """``save`` (to ``recordings_dir``), ``connect`` (to a viewer at ``url``) or ``off``."""
    recordings_dir: Path = Path("recordings")
    """Root of the session folders (``save`` mode)."""
    url: str = DEFAULT_URL
    """gRPC URL of a running viewer (``connect`` mode), ``rerun+http://host:port/proxy``."""
    features: tuple[str, ...] = DEFAULT_FEATURES
    """Features that get field views in the blueprint from the start."""
    split_bytes: int = 0
    """``save`` mode: continue in the next split once the file holds this many bytes (0: never). A
    finished split is larger: up to a second of data more, and rerun's footer, written as the file
    is finished (about 1 kB per chunk: ~70 kB for the blueprint, ~15 kB per second of sim's data)."""
    split_seconds: float = 0.0
    """``save`` mode: continue in the next split once the file is this many seconds old (0: never)."""
    budget_bytes: int = 0
    """After a split, remove this service's oldest splits until its files total at most this (0: keep
    all; the split being written is never removed)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise RerunConfigError(f"rerun mode: expected one of {MODES}, got {self.mode!r}")
        object.__setattr__(self, "recordings_dir", Path(self.recordings_dir))
        if not re.match(r"^rerun(\+https?)?://[^/]+/proxy$", str(self.url)):
            raise RerunConfigError(f"rerun url: expected rerun+http://HOST:PORT/proxy, got {self.url!r}")
        object.__setattr__(self, "features", tuple(check_name("feature", f) for f in self.features))
        for name in ("split_bytes", "budget_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise RerunConfigError(f"expected a whole number of bytes >= 0 (0: off), got {value!r}", field=name)
            object.__setattr__(self, name, int(value))
        seconds = self.split_seconds
        if isinstance(seconds, bool) or not isinstance(seconds, (int, float, np.integer, np.floating)) \
                or not math.isfinite(seconds) or seconds < 0:
            raise RerunConfigError(f"expected a finite number of seconds >= 0 (0: off), got {seconds!r}",
                                   field="split_seconds")
        object.__setattr__(self, "split_seconds", float(seconds))
        if self.budget_bytes and not (self.split_bytes or self.split_seconds):
            raise RerunConfigError("needs split_bytes or split_seconds: the budget removes whole splits, and "
                                   "without them there is one file", field="budget_bytes")


def colormap(values: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """(n, 3) uint8 viridis colours of ``values`` scaled from [vmin, vmax] (default: their range)."""
    v = np.asarray(values, dtype=float).reshape(-1)
    finite = v[np.isfinite(v)]
    lo = float(vmin) if vmin is not None else (float(finite.min()) if finite.size else 0.0)
    hi = float(vmax) if vmax is not None else (float(finite.max()) if finite.size else 1.0)
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.full(v.shape, 0.5)
    t = np.nan_to_num(t, nan=0.0) * (len(_VIRIDIS) - 1)
    grid = np.arange(len(_VIRIDIS))
    rgb = np.stack([np.interp(t, grid, _VIRIDIS[:, c]) for c in range(3)], axis=-1)
    return np.round(rgb).astype(np.uint8)


def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) rotating +z onto unit vector ``d``."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c < -1.0 + 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = np.cross(z, d)
    q = np.array([axis[0], axis[1], axis[2], 1.0 + c])
    return q / np.linalg.norm(q)


def _capsule(a, b) -> tuple[np.ndarray, float, np.ndarray]:
    """(translation, length, quaternion xyzw) of a Rerun capsule from point ``a`` to ``b``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    d = b - a
    length = float(np.linalg.norm(d))
    quat = _quat_z_to(d / length) if length > 0 else np.array([0.0, 0.0, 0.0, 1.0])
    return a, length, quat


def link_capsules() -> list[tuple[np.ndarray, float, float, np.ndarray]]:
    """Per link k (its own frame): (start, length, radius, quaternion) of the MuJoCo model's capsule."""
    out = []
    for k in range(N_JOINTS):
        end = JOINTS[k + 1].origin_xyz if k + 1 < N_JOINTS else (0.0, 0.0, -HAND_LENGTH)
        start, length, quat = _capsule((0.0, 0.0, 0.0), end)
        out.append((start, length, LINK_RADII[k], quat))
    return out


def series_color(name: str) -> tuple[int, int, int]:
    """A feature's colour in every plot (fixed for the paper's features, else by a stable hash)."""
    import zlib

    return FEATURE_COLORS.get(name) or PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]


def format_values(values: Mapping[str, float], digits: int = 3) -> str:
    """``{"laptop": np.float64(0.5)}`` -> ``laptop 0.500, table 1.20`` (for event texts, never reprs)."""
    return ", ".join(f"{k} {float(v):.{digits}g}" if abs(float(v)) >= 1 else f"{k} {float(v):.{digits}f}"
                     for k, v in values.items())


def time_panel():
    """Opens on :data:`LOG_TIME`, following the end: what every view of the blueprint shows at once."""
    import rerun.blueprint as rrb

    return rrb.TimePanel(timeline=LOG_TIME, play_state="following", state="collapsed")


def feature_view(feature: str, which: str):
    """One side of a feature tab: the field cloud, its colour scale, the furniture and the objects."""
    import rerun.blueprint as rrb

    label = "learned" if which == "learned" else "ground truth"
    return rrb.Spatial3DView(name=f"{feature}: {label} (purple low .. yellow high)", origin="/",
                             contents=[f"/features/{feature}/{which}/**", "/world/scene/**", "/world/objects/**"])


def feature_tab(feature: str):
    """Learned | ground truth side by side; the feature's training loss and the colour legend below."""
    import rerun.blueprint as rrb

    return rrb.Vertical(
        rrb.Horizontal(feature_view(feature, "learned"), feature_view(feature, "ground_truth")),
        rrb.Horizontal(
            rrb.TimeSeriesView(name=f"{feature}: training loss (one point per epoch)", origin=f"/training/{feature}"),
            rrb.TextDocumentView(name=f"{feature}: colours", origin=f"/features/{feature}/legend"),
            column_shares=[2, 1]),
        row_shares=[3, 1], name=f"feature {feature}")


def arm_tab():
    """Time series of what the arm does: joint angles, velocities, torques, external torques, EE speed."""
    import rerun.blueprint as rrb

    views = [rrb.TimeSeriesView(name=title, origin=f"/robot/{name}") for name, title in ARM_SERIES]
    return rrb.Grid(*views, rrb.TimeSeriesView(name="EE speed (m/s)", origin="/robot/ee_speed"), grid_columns=2,
                    name="Arm")


def tab_names(features: tuple[str, ...] = DEFAULT_FEATURES) -> list[str]:
    """The tabs of :func:`blueprint`, in order."""
    return [f"feature {f}" for f in features] + ["Arm"]


def blueprint(features: tuple[str, ...] = DEFAULT_FEATURES, active_tab: str | None = None):
    """World (arm, objects, traces) and the events on the left; tabs on the right: per feature its
    learned vs GT field and its training loss, and the arm's time series. Opens on :data:`LOG_TIME`,
    showing ``active_tab`` (one of :func:`tab_names`; default the first)."""
    import rerun.blueprint as rrb

    active = None if active_tab is None else tab_names(features).index(active_tab)  # rerun matches names of views only
    right = rrb.Tabs(*[feature_tab(f) for f in features], arm_tab(), name="Features and arm", active_tab=active)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="World", origin="/world"),
                rrb.TextLogView(name="Events", origin="/events"),
                row_shares=[3, 1],
            ),
            right,
            column_shares=[1, 1],
        ),
        time_panel(),
        collapse_panels=True,
    )


class SplittingStream:
    """A ``rerun.RecordingStream`` (every other method is the stream's) that keeps what a new split
    must send again and looks at its :class:`Viz`'s file on each ``log`` (``on_log``: a clock read,
    an ``os.stat`` a second at most). Kept, bounded by the entities, not by the time logged: the last
    default blueprint, the recording name, and per static entity the last batch of each component
    (rerun's own rule for static data: the last write of a component wins)."""

    def __init__(self, stream: Any, on_log: Callable[[], None] | None = None):
        self.stream = stream
        """The ``rerun.RecordingStream`` itself (what the splits are written through)."""
        self.on_log = on_log
        self.blueprint: Any = None
        self.name: str | None = None
        self.static: dict[Any, dict[str, Any]] = {}
        """Entity path -> {component: its last static batch}, in the order the entities came."""
        self.reset_time, self.set_time = stream.reset_time, stream.set_time  # the hot path, not __getattr__

    def __getattr__(self, name: str) -> Any:
        stream = self.__dict__.get("stream")
        if stream is None:
            raise AttributeError(name)
        return getattr(stream, name)

    def log(self, entity_path: Any, entity: Any, *extra: Any, static: bool = False, strict: bool | None = None) -> None:
        if self.on_log is not None:
            self.on_log()
        if static:
            key = entity_path if isinstance(entity_path, str) else tuple(entity_path)
            kept = self.static.setdefault(key, {})
            for part in (entity, *extra):
                batches = part.as_component_batches() if hasattr(part, "as_component_batches") else list(part)
                for batch in batches:
                    kept[batch.component_descriptor().component] = batch
        self.stream.log(entity_path, entity, *extra, static=static, strict=strict)

    def send_blueprint(self, blueprint: Any, *, make_active: bool = True, make_default: bool = True) -> None:
        if make_default:
            self.blueprint = blueprint
        self.stream.send_blueprint(blueprint, make_active=make_active, make_default=make_default)

    def send_recording_name(self, name: str) -> None:
        self.name = name
        self.stream.send_recording_name(name)

    def resend(self, start_ns: int | None = None) -> None:
        """What is static, again (after ``save`` to a new file): the name, the start time, the static data."""
        if self.name is not None:
            self.stream.send_recording_name(self.name)
        if start_ns is not None:
            self.stream.send_recording_start_time_nanos(int(start_ns))
        for entity, batches in self.static.items():
            self.stream.log(entity if isinstance(entity, str) else list(entity), list(batches.values()), static=True)


@dataclass(frozen=True)
class Split:
    """One switch of a service's recording to its next file (what :meth:`Viz.split` returns)."""

    index: int
    """Of the new file: 1 for ``<service>-0001.rrd``, ..."""
    path: Path
    previous: Path
    previous_bytes: int
    """Size of the finished file (complete, with its footer)."""
    reason: str
    removed: tuple[Path, ...] = ()
    """The oldest splits removed for ``budget_bytes``."""
    removed_bytes: int = 0
    total_bytes: int = 0
    """This service's files (of this run) on disk after the removal."""


def _size(path: Path) -> int:
    try:
        return os.stat(path).st_size
    except OSError:
        return 0


def _mb(n: int) -> str:
    return f"{n / 1e6:.3g} MB"


@dataclass
class Viz:
    """A service's handle on its Rerun recording (a no-op when ``recording`` is None, i.e. mode ``off``)."""

    service: str
    session: str
    mode: str
    recording: object | None = None
    """The ``rerun.RecordingStream`` (None when off; in ``save`` mode a :class:`SplittingStream`)."""
    path: Path | None = None
    """The ``.rrd`` file being written in ``save`` mode (the newest split)."""
    features: list[str] = field(default_factory=list)
    _arm_geometry_logged: bool = False
    _arm_series_named: bool = False
    styled: set[str] = field(default_factory=set)
    """Entities whose series style (name, colour) was logged (once, static)."""
    _closed: bool = False
    split_bytes: int = 0
    """See :class:`RerunConfig` (``save`` mode)."""
    split_seconds: float = 0.0
    budget_bytes: int = 0
    split_check_s: float = field(default_factory=lambda: SPLIT_CHECK_S)
    """Least time between two looks at the file (``split_seconds`` when shorter)."""
    on_split: Callable[[Split], None] | None = None
    """Called with every :class:`Split` (the services log it)."""
    files: list[Path] = field(default_factory=list)
    """This run's splits still on disk, oldest first; the last is :attr:`path`."""
    split_index: int = 0
    """Index of :attr:`path` (0: ``<service>.rrd``)."""
    last_split: Split | None = None
    _opened: float = field(default_factory=time.monotonic)
    _next_check: float = 0.0
    _start_ns: int = field(default_factory=time.time_ns)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def enabled(self) -> bool:
        return self.recording is not None and not self._closed

    # -- splits -----------------------------------------------------------------------------------
    def _tick(self) -> None:
        """On every log call: a clock read; once per :attr:`split_check_s` the file's size and age."""
        now = time.monotonic()
        if now < self._next_check or not self._lock.acquire(blocking=False):
            return
        try:
            if now < self._next_check or self._closed:
                return
            period = min(self.split_check_s, self.split_seconds) if self.split_seconds else self.split_check_s
            self._next_check = now + period
            reason = None
            if self.split_seconds and now - self._opened >= self.split_seconds:
                reason = f"{now - self._opened:.3g} s >= split_seconds {self.split_seconds:g} s"
            elif self.split_bytes and (size := _size(self.path)) >= self.split_bytes:
                reason = f"{_mb(size)} >= split_bytes {_mb(self.split_bytes)}"
            if reason is not None:
                self._split(reason)
        finally:
            self._lock.release()

    def split(self, reason: str = "requested") -> Split | None:
        """Finish the file now and continue in the next split (``save`` mode; else None)."""
        if not self.enabled or not isinstance(self.recording, SplittingStream):
            return None
        with self._lock:
            return self._split(reason)

    def _split(self, reason: str) -> Split:
        import rerun as rr

        stream: SplittingStream = self.recording
        raw, events = stream.stream, f"events/{self.service}"
        old, index = self.path, self.split_index + 1
        new = split_path(old.with_name(f"{self.service}.rrd"), index)
        raw.log(events, rr.TextLog(f"{self.service}'s recording continues in {new.name} ({reason})", level="INFO"))
        raw.save(new, default_blueprint=stream.blueprint)  # flushes, writes the old file's footer, then switches
        previous_bytes = _size(old)
        self.path, self.split_index, self._opened = new, index, time.monotonic()
        self.files.append(new)
        stream.resend(self._start_ns)
        removed, freed, total = self._apply_budget()
        raw.log(events, rr.TextLog(f"split {index} of {self.service}: continued from {old.name} "
                                   f"({_mb(previous_bytes)}; {reason})", level="INFO"))
        if removed:
            raw.log(events, rr.TextLog(
                f"budget_bytes {_mb(self.budget_bytes)}: removed the oldest splits of {self.service} "
                f"{', '.join(p.name for p in removed)} ({_mb(freed)}); its files now total {_mb(total)}",
                level="WARN"))
        info = Split(index, new, old, previous_bytes, reason, tuple(removed), freed, total)
        self.last_split = info
        if self.on_split is not None:
            self.on_split(info)
        return info

    def _apply_budget(self) -> tuple[list[Path], int, int]:
        """Remove the oldest splits (never the newest) until this run's files total <= budget_bytes."""
        sizes = [(p, _size(p)) for p in self.files]
        total = sum(n for _, n in sizes)
        removed, freed = [], 0
        if self.budget_bytes:
            for p, n in sizes[:-1]:
                if total <= self.budget_bytes:
                    break
                try:
                    p.unlink(missing_ok=True)
                except OSError:
                    continue
                removed.append(p)
                total -= n
                freed += n
            self.files = [p for p in self.files if p not in removed]
        return removed, freed, total

    # -- time -------------------------------------------------------------------------------------
    def _at(self, sim_time: float | None = None, step: int | None = None, train_iter: int | None = None) -> None:
        rec = self.recording
        rec.reset_time()
        if sim_time is not None:
            rec.set_time(SIM_TIME, duration=float(sim_time))
        if step is not None:
            rec.set_time(STEP, sequence=int(step))
        if train_iter is not None:
            rec.set_time(TRAIN_ITER, sequence=int(train_iter))

    # -- world ------------------------------------------------------------------------------------
    def log_static_scene(self, scene: Scene) -> None:
        """Furniture (static boxes/capsules) and the scene's objects at time 0."""
        if not self.enabled:
            return
        import rerun as rr

        rec = self.recording
        rec.reset_time()
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/scene/mount", rr.Boxes3D(centers=[sc.MOUNT_CENTER], half_sizes=[sc.MOUNT_HALF],
                                                colors=[(80, 80, 80)], fill_mode="solid"), static=True)
        rec.log("world/scene/table", rr.Boxes3D(centers=[sc.TABLE_CENTER], half_sizes=[sc.TABLE_HALF],
                                                colors=[(153, 115, 77)], fill_mode="solid"), static=True)
        rec.log("world/scene/cabinet", rr.Boxes3D(centers=[sc.CABINET_CENTER], half_sizes=[sc.CABINET_HALF],
                                                  colors=[(178, 178, 153)], fill_mode="solid"), static=True)
        legs = np.asarray(sc.LEG_CENTERS, dtype=float)
        rec.log(
            "world/scene/legs",
            rr.Capsules3D(translations=legs - [0.0, 0.0, sc.LEG_HALF_LENGTH], lengths=[2 * sc.LEG_HALF_LENGTH] * len(legs),
                          radii=[sc.LEG_RADIUS] * len(legs), colors=[(128, 102, 77)]),
            static=True,
        )
        for label in ("human", "laptop", "object1", "object2"):
            rec.log(f"world/objects/{label}/geom", _object_geometry(rr, label), static=True)
        self.log_objects(scene, sim_time=0.0, step=0)

    def log_objects(self, objects: Scene | Mapping[str, np.ndarray], *, sim_time: float | None = None,
                    step: int | None = None) -> None:
        """Object centres: a Scene, or {label: xyz centre as stored in the raw state}."""
        if not self.enabled:
            return
        import rerun as rr

        if isinstance(objects, Scene):
            objects = dict(zip(objects.labels, (objects.object_a, objects.object_b)))
        self._at(sim_time, step)
        for label, centre in objects.items():
            c = np.asarray(centre, dtype=float).reshape(3)
            if label != "human":
                c = c + np.asarray(OBJECT_SHIFT)
            self.recording.log(f"world/objects/{check_name('object label', label)}", rr.Transform3D(translation=c))

    def log_arm(self, rot: np.ndarray, pos: np.ndarray, *, sim_time: float | None = None, step: int | None = None) -> None:
        """Link transforms (world frame) of one state: rot (7, 3, 3), pos (7, 3); geometry once, static."""
        if not self.enabled:
            return
        import rerun as rr

        rot, pos = np.asarray(rot, dtype=float), np.asarray(pos, dtype=float)
        if rot.shape != (N_JOINTS, 3, 3) or pos.shape != (N_JOINTS, 3):
            raise ValueError(f"log_arm: expected rot (7, 3, 3) and pos (7, 3), got {rot.shape} and {pos.shape}")
        rec = self.recording
        if not self._arm_geometry_logged:
            rec.reset_time()
            for k, (start, length, radius, quat) in enumerate(link_capsules()):
                shade = (64, 64, 77) if k % 2 == 0 else (153, 153, 166)
                rec.log(f"world/arm/link_{k + 1}/geom",
                        rr.Capsules3D(translations=[start], lengths=[length], radii=[radius], quaternions=[quat],
                                      colors=[shade]), static=True)
            self._arm_geometry_logged = True
        self._at(sim_time, step)
        for k in range(N_JOINTS):
            rec.log(f"world/arm/link_{k + 1}", rr.Transform3D(translation=pos[k], mat3x3=rot[k]))

    def log_state(self, state: np.ndarray, *, sim_time: float | None = None, step: int | None = None) -> None:
        """Arm and objects of one raw state (97,)."""
        s = np.asarray(state, dtype=float).reshape(-1)
        if s.shape != (STATE_DIM,):
            raise ValueError(f"log_state: expected a ({STATE_DIM},) raw state, got shape {s.shape}")
        self.log_arm(s[7:70].reshape(7, 3, 3), s[70:91].reshape(7, 3), sim_time=sim_time, step=step)

    def log_arm_series(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, tau_ext: np.ndarray,
                       ee_velocity: np.ndarray, *, sim_time: float, step: int | None = None) -> None:
        """Joint angles, velocities, torques and external torques (7,) each, and the EE speed (the norm
        of the EE's linear velocity (3,), e.g. ``J(q) dq``), as time series under ``robot/``."""
        if not self.enabled:
            return
        import rerun as rr

        rec = self.recording
        if not self._arm_series_named:
            rec.reset_time()
            names = [f"j{k + 1}" for k in range(N_JOINTS)]
            for name, _ in ARM_SERIES:
                rec.log(f"robot/{name}", rr.SeriesLines(names=names, colors=PALETTE[:N_JOINTS], widths=1.5), static=True)
            rec.log("robot/ee_speed", rr.SeriesLines(names=["EE speed"], colors=[PALETTE[0]], widths=1.5), static=True)
            self._arm_series_named = True
        self._at(sim_time, step)
        for name, values in zip(("q", "dq", "tau", "tau_ext"), (q, dq, tau, tau_ext)):
            v = np.asarray(values, dtype=float).reshape(-1)
            if v.shape != (N_JOINTS,):
                raise ValueError(f"log_arm_series: {name} must have shape ({N_JOINTS},), got {np.shape(values)}")
            rec.log(f"robot/{name}", rr.Scalars(v))
        rec.log("robot/ee_speed", rr.Scalars(float(np.linalg.norm(np.asarray(ee_velocity, dtype=float).reshape(3)))))

    def log_ee_path(self, points: np.ndarray, *, sim_time: float | None = None, step: int | None = None,
                    entity: str = "world/ee_path") -> None:
        """The EE path so far (or a recent window), points (n, 3), as one line strip."""
        if not self.enabled:
            return
        import rerun as rr

        p = _points(points, "log_ee_path: points")
        self._at(sim_time, step)
        self.recording.log(entity, rr.LineStrips3D([p], radii=[0.004], colors=[(230, 60, 60)]))

    def log_trace(self, trace_id: str, states: np.ndarray, *, feature: str = "unknown",
                  sim_time: float | None = None, step: int | None = None) -> None:
        """A captured trace: EE positions of states (n, 97) (or points (n, 3)) as segments coloured by order."""
        if not self.enabled:
            return
        import rerun as rr

        if not isinstance(trace_id, str) or not _TRACE_ID.match(trace_id):
            raise ValueError(f"log_trace: trace_id must be letters, digits, '_.:-', got {trace_id!r}")
        s = np.asarray(states, dtype=float)
        p = _points(s[:, EE_POSITION] if s.ndim == 2 and s.shape[1] == STATE_DIM else s, "log_trace: states")
        if len(p) < 2:
            raise ValueError(f"log_trace: a trace needs at least 2 states, got {len(p)}")
        order = np.arange(len(p)) / (len(p) - 1)
        colors = colormap(order[::-1], 0.0, 1.0)  # yellow = start (high feature value), purple = end (low)
        segments = np.stack([p[:-1], p[1:]], axis=1)
        self._at(sim_time, step)
        base = f"world/traces/{check_name('feature', feature)}/{trace_id.replace(':', '_')}"
        self.recording.log(base, rr.LineStrips3D(segments, radii=[0.005], colors=colors[:-1]))
        self.recording.log(f"{base}/states", rr.Points3D(p, radii=[0.008], colors=colors))

    # -- learning ---------------------------------------------------------------------------------
    def log_training_progress(self, feature: str, epoch: int, loss: float, *, train_iter: int | None = None) -> None:
        """One epoch's loss of ``feature`` at ``train_iter`` (default: the epoch)."""
        if not self.enabled:
            return
        import rerun as rr

        entity = f"training/{check_name('feature', feature)}/loss"
        if entity not in self.styled:
            self.recording.reset_time()
            self.recording.log(entity, rr.SeriesLines(names=[f"{feature} loss"], colors=[series_color(feature)],
                                                      widths=2.0), static=True)
            self.styled.add(entity)
        self._at(train_iter=epoch if train_iter is None else train_iter)
        self.recording.log(entity, rr.Scalars(float(loss)))

    def log_feature_field(self, name: str, points: np.ndarray, values: np.ndarray, gt: np.ndarray | None = None, *,
                          train_iter: int | None = None, sim_time: float | None = None) -> None:
        """Point cloud of ``points`` (n, 3) coloured by the learned ``values`` (n,), and beside it the GT."""
        if not self.enabled:
            return
        import rerun as rr

        check_name("feature", name)
        p = _points(points, "log_feature_field: points")
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.shape != (len(p),):
            raise ValueError(f"log_feature_field: values must have shape ({len(p)},), got {np.shape(values)}")
        g = None
        if gt is not None:
            g = np.asarray(gt, dtype=float).reshape(-1)
            if g.shape != (len(p),):
                raise ValueError(f"log_feature_field: gt must have shape ({len(p)},), got {np.shape(gt)}")
        if name not in self.features:
            self.features.append(name)
            self.recording.send_blueprint(blueprint(tuple(self.features)), make_active=False)  # a default, like save()'s
        lo, hi = _value_range(v if g is None else np.concatenate([v, g]))
        self._at(sim_time=sim_time, train_iter=train_iter)
        self.recording.log(f"features/{name}/legend", rr.TextDocument(field_legend(name, lo, hi, len(p)),
                                                                      media_type="text/markdown"))
        self.recording.log(f"features/{name}/learned",
                           rr.Points3D(p, radii=[FIELD_RADIUS], colors=colormap(v, lo, hi)), rr.AnyValues(value=v))
        if g is not None:
            self.recording.log(f"features/{name}/ground_truth",
                               rr.Points3D(p, radii=[FIELD_RADIUS], colors=colormap(g, lo, hi)), rr.AnyValues(value=g))

    def log_event(self, text: str, *, level: str = "INFO", sim_time: float | None = None,
                  step: int | None = None, train_iter: int | None = None) -> None:
        """A line in this service's event log."""
        if not self.enabled:
            return
        import rerun as rr

        self._at(sim_time, step, train_iter)
        self.recording.log(f"events/{self.service}", rr.TextLog(str(text), level=level))

    # -- lifetime ---------------------------------------------------------------------------------
    def flush(self) -> None:
        if self.enabled:
            self.recording.flush(timeout_sec=10.0)

    def close(self) -> None:
        """Flush and close the file or connection (idempotent)."""
        if self.recording is None or self._closed:
            return
        with self._lock:  # not while a split switches files
            try:
                self.recording.flush(timeout_sec=10.0)
            finally:
                self.recording.disconnect()
                self._closed = True

    def __enter__(self) -> "Viz":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _value_range(values: np.ndarray) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    return (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)


def field_legend(feature: str, lo: float, hi: float, n: int) -> str:
    """The colour legend of a feature's field views (markdown)."""
    mid = 0.5 * (lo + hi)
    return (f"**{feature}** at {n:,} reachable EE positions, one colour scale for both views:\n\n"
            f"| colour | value |\n|---|---|\n| purple | {lo:.3g} (low) |\n| green | {mid:.3g} |\n"
            f"| yellow | {hi:.3g} (high) |\n\nThe furniture and the objects are drawn as in the World view.")


def _object_geometry(rr, label: str):
    if label == "human":
        return rr.Capsules3D(translations=[(0, 0, -0.45)], lengths=[0.9], radii=[0.18], colors=[(230, 178, 153, 160)])
    if label == "laptop":
        return rr.Boxes3D(half_sizes=[sc.LAPTOP_HALF], colors=[(26, 26, 26)], fill_mode="solid")
    colour = (51, 102, 230) if label == "object1" else (230, 77, 51)
    return rr.Capsules3D(translations=[(0, 0, 0)], lengths=[0.12], radii=[0.04], colors=[colour])


def _points(points: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{what}: expected shape (n, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what}: contains non-finite values")
    return p


def init_rerun(service: str, session: str, mode: str = "save", recordings_dir: str | Path = "recordings", *,
               url: str = DEFAULT_URL, features: tuple[str, ...] = DEFAULT_FEATURES, split_bytes: int = 0,
               split_seconds: float = 0.0, budget_bytes: int = 0) -> Viz:
    """Open ``service``'s Rerun stream for ``session`` (see the module docstring for the modes and splits)."""
    config = RerunConfig(mode=mode, recordings_dir=Path(recordings_dir), url=url, features=tuple(features),
                         split_bytes=split_bytes, split_seconds=split_seconds, budget_bytes=budget_bytes)
    return open_viz(service, session, config)


def open_viz(service: str, session: str, config: RerunConfig) -> Viz:
    """:func:`init_rerun` from a :class:`RerunConfig`."""
    check_name("service", service)
    rid = recording_id(session)
    if config.mode == "off":
        return Viz(service, session, "off")
    import rerun as rr

    # A file needs no low latency: chunks flushed every 1 s instead of rerun's 0.2 s. Every chunk
    # carries its own schema, which was most of sim.rrd (30 Hz arm poses: 15 MB per 150 s).
    batcher = rr.ChunkBatcherConfig(flush_tick=SAVE_FLUSH_TICK_S) if config.mode == "save" else None
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid, batcher_config=batcher)
    bp = blueprint(config.features)
    path = None
    stale: list[Path] = []
    if config.mode == "save":
        path = recording_path(config.recordings_dir, session, service)
        path.parent.mkdir(parents=True, exist_ok=True)
        # save() rewrites <service>.rrd: the later splits of an earlier run would be a stray tail of it.
        for p in (stale := split_paths(path)):
            p.unlink(missing_ok=True)
        rec.save(path, default_blueprint=bp)
        rec = SplittingStream(rec)
        rec.blueprint = bp
    else:
        rec.connect_grpc(config.url, default_blueprint=bp)
    rec.send_recording_name(f"ferl {session}")
    viz = Viz(service, session, config.mode, rec, path, list(config.features), split_bytes=config.split_bytes,
              split_seconds=config.split_seconds, budget_bytes=config.budget_bytes, files=[path] if path else [])
    if isinstance(rec, SplittingStream) and (config.split_bytes or config.split_seconds):
        rec.on_log = viz._tick
    viz.log_event(f"{service} joined session {session} (recording {rid})")
    if stale:
        viz.log_event(f"removed {len(stale)} splits of an earlier run of {service} in this session "
                      f"({', '.join(p.name for p in stale)}): {path.name} was rewritten", level="WARN")
    return viz
