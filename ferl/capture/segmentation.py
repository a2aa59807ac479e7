"""Segmenting a stream of arm states into feature traces (transport-free).

Two ways, as in the paper's interface:

* **explicit** — ``record()`` ... ``stop()`` (or ``discard()``), the recording buttons, with
  optional relative values v0/vn (App. A) given at either press;
* **automatic** (when ``auto``) — a trace starts when the arm leaves rest (``max |dq| >=
  move_speed``) and ends when it has been still (``max |dq| < rest_speed``) for ``rest_time``
  seconds; segments whose path is shorter than ``min_path`` are ignored (jitter). While an explicit
  recording runs, automatic segmentation pauses; after it, it waits for the arm to be at rest.

Every finished :class:`Segment` becomes a :class:`~ferl.features.traces.FeatureTrace` through
:func:`make_trace`: still ends trimmed, resampled to ``n_states`` along its path
(:mod:`ferl.capture.resample`). A :class:`GapDetector` watches sequence numbers; gaps inside a
segment are recorded in the segment and in the trace's provenance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ferl.capture.resample import SPACES, CaptureError, arc_length, resample_path, trim_still
from ferl.features.traces import FeatureTrace, InvalidTrace


@dataclass(frozen=True)
class CaptureConfig:
    """Settings of segmentation and resampling."""

    n_states: int = 30
    """States per trace after resampling (the paper's traces have about 20-100)."""
    space: str = "joint"
    """Arc length for resampling: ``joint`` (rad) or ``ee`` (m)."""
    rest_speed: float = 0.02
    """Still below this joint speed (max |dq_i|, rad/s)."""
    move_speed: float = 0.05
    """An automatic trace starts above this joint speed (rad/s; > rest_speed, hysteresis)."""
    rest_time: float = 0.3
    """Seconds of stillness that end an automatic trace (and count as rest before one)."""
    min_path: float = 0.05
    """Shortest automatic trace (arc length in ``space`` units); shorter motions are ignored."""
    trim_explicit: bool = True
    """Also trim the still ends of explicit recordings."""
    max_samples: int = 200_000
    """A recording longer than this is decimated by 2 (memory bound; the trace is resampled anyway)."""

    def __post_init__(self) -> None:
        if not isinstance(self.n_states, int) or self.n_states < 2:
            raise CaptureError(f"expected an integer >= 2, got {self.n_states!r}", field="CaptureConfig.n_states")
        if self.space not in SPACES:
            raise CaptureError(f"expected one of {SPACES}, got {self.space!r}", field="CaptureConfig.space")
        for name in ("rest_speed", "move_speed", "rest_time", "min_path"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise CaptureError(f"expected a non-negative number, got {v!r}", field=f"CaptureConfig.{name}")
        if not self.move_speed > self.rest_speed:
            raise CaptureError(f"({self.move_speed}) must exceed rest_speed ({self.rest_speed})",
                               field="CaptureConfig.move_speed")
        if not isinstance(self.max_samples, int) or self.max_samples < 100:
            raise CaptureError(f"expected an integer >= 100, got {self.max_samples!r}", field="CaptureConfig.max_samples")


@dataclass(frozen=True)
class Sample:
    """One received state, as segmentation needs it."""

    seq: int
    time: float
    q: np.ndarray
    """(7,) joint angles."""
    dq: np.ndarray
    """(7,) joint velocities."""
    ee: np.ndarray
    """(3,) EE position."""
    objects: np.ndarray
    """(6,) object centres."""


@dataclass(frozen=True)
class Gap:
    """Missing state messages: ``missing`` after ``after_seq`` (``restart``: a new publisher instance)."""

    after_seq: int
    missing: int
    kind: str = "gap"
    time: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"after_seq": self.after_seq, "missing": self.missing, "kind": self.kind, "time": self.time}


class GapDetector:
    """Checks that sequence numbers of one stream go 0, 1, 2, ...; reports gaps and restarts."""

    def __init__(self) -> None:
        self.last_seq: int | None = None
        self.source: str | None = None
        self.missing = 0
        self.gaps = 0
        self.restarts = 0
        self.out_of_order = 0

    def push(self, seq: int, source: str = "", time: float = 0.0) -> tuple[bool, Gap | None]:
        """(accept, gap): ``accept`` is False for a duplicate or out-of-order message (drop it)."""
        gap = None
        if self.last_seq is None:
            pass
        elif source != self.source:
            self.restarts += 1
            gap = Gap(self.last_seq, 0, "restart", time)
        elif seq == self.last_seq + 1:
            pass
        elif seq > self.last_seq + 1:
            missing = seq - self.last_seq - 1
            self.missing += missing
            self.gaps += 1
            gap = Gap(self.last_seq, missing, "gap", time)
        else:
            self.out_of_order += 1
            return False, None
        self.last_seq, self.source = seq, source
        return True, gap


@dataclass(frozen=True)
class Segment:
    """The samples of one trace as recorded, before trimming and resampling."""

    source: str
    """``explicit`` or ``auto``."""
    seqs: np.ndarray
    times: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ee: np.ndarray
    objects: np.ndarray
    feature: str = ""
    v0: float = 1.0
    vn: float = 0.0
    gaps: tuple[Gap, ...] = ()
    decimated: int = 0
    """How many times the recording was decimated by 2 (``max_samples``)."""

    def __len__(self) -> int:
        return len(self.seqs)


class _Buffer:
    def __init__(self, max_samples: int) -> None:
        self.samples: list[Sample] = []
        self.gaps: list[Gap] = []
        self.max_samples = max_samples
        self.decimated = 0

    def add(self, s: Sample) -> None:
        self.samples.append(s)
        if len(self.samples) > self.max_samples:
            self.samples = self.samples[::2]
            self.decimated += 1

    def segment(self, source: str, feature: str, v0: float, vn: float) -> Segment:
        ss = self.samples
        return Segment(
            source=source, seqs=np.array([s.seq for s in ss], dtype=np.int64), times=np.array([s.time for s in ss]),
            q=np.array([s.q for s in ss]), dq=np.array([s.dq for s in ss]), ee=np.array([s.ee for s in ss]),
            objects=np.array([s.objects for s in ss]), feature=feature, v0=v0, vn=vn, gaps=tuple(self.gaps),
            decimated=self.decimated,
        )


def _rel(name: str, v: float | None, default: float) -> float:
    if v is None:
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
        raise CaptureError(f"{name}: expected a relative feature value in [0, 1], got {v!r}")
    return float(v)


class Segmenter:
    """Turns samples into segments, explicitly (record/stop/discard) and automatically (rest to rest)."""

    def __init__(self, config: CaptureConfig = CaptureConfig(), *, auto: bool = True, feature: str = ""):
        self.config = config
        self.auto = auto
        self.feature = feature
        self._explicit: _Buffer | None = None
        self._explicit_meta: dict[str, Any] = {}
        self._auto: _Buffer | None = None
        self._at_rest = False
        self._still_since: float | None = None
        self._last: Sample | None = None
        self._preroll: list[Sample] = []
        self.ignored = 0
        """Automatic segments dropped as jitter (path < min_path)."""

    # --- explicit ------------------------------------------------------------------------------
    @property
    def recording(self) -> bool:
        """An explicit recording is running."""
        return self._explicit is not None

    @property
    def recording_feature(self) -> str | None:
        """Feature of the explicit recording in progress (None when not recording)."""
        return self._explicit_meta.get("feature") if self._explicit is not None else None

    @property
    def recording_samples(self) -> int:
        return len(self._explicit.samples) if self._explicit is not None else 0

    @property
    def tracking(self) -> bool:
        """An automatic segment is in progress."""
        return self._auto is not None

    def record(self, feature: str | None = None, v0: float | None = None, vn: float | None = None) -> None:
        """Start an explicit recording (from the next sample; the last one received is included)."""
        if self._explicit is not None:
            raise CaptureError("record: a recording is already running (stop or discard it first)")
        self._explicit_meta = {"feature": self.feature if feature is None else feature,
                               "v0": _rel("v0", v0, 1.0), "vn": _rel("vn", vn, 0.0)}
        if self._explicit_meta["vn"] > self._explicit_meta["v0"]:
            raise CaptureError(f"record: vn ({vn}) must not exceed v0 ({v0})")
        self._explicit = _Buffer(self.config.max_samples)
        if self._last is not None:
            self._explicit.add(self._last)
        self._auto = None  # the explicit recording takes over

    def stop(self, v0: float | None = None, vn: float | None = None) -> Segment:
        """End the explicit recording; v0/vn given here override those given to ``record``."""
        if self._explicit is None:
            raise CaptureError("stop: no recording is running")
        meta = dict(self._explicit_meta)
        meta["v0"], meta["vn"] = _rel("v0", v0, meta["v0"]), _rel("vn", vn, meta["vn"])
        buf, self._explicit = self._explicit, None
        self._at_rest, self._still_since = False, None
        if meta["vn"] > meta["v0"]:
            raise CaptureError(f"stop: vn ({meta['vn']}) must not exceed v0 ({meta['v0']})")
        return buf.segment("explicit", meta["feature"], meta["v0"], meta["vn"])

    def discard(self) -> int:
        """Drop the explicit recording; returns how many samples it had."""
        if self._explicit is None:
            raise CaptureError("discard: no recording is running")
        n = len(self._explicit.samples)
        self._explicit = None
        self._at_rest, self._still_since = False, None
        return n

    # --- stream --------------------------------------------------------------------------------
    def note_gap(self, gap: Gap) -> None:
        """Record a gap in the segment in progress; a publisher restart ends an automatic one."""
        if self._explicit is not None:
            self._explicit.gaps.append(gap)
        if self._auto is not None:
            if gap.kind == "restart":
                self._auto = None
            else:
                self._auto.gaps.append(gap)
        if gap.kind == "restart":
            self._at_rest, self._still_since, self._last, self._preroll = False, None, None, []

    def push(self, sample: Sample) -> list[Segment]:
        """Feed one sample; returns the automatic segments it completed (0 or 1)."""
        self._last = sample
        if self._explicit is not None:
            self._explicit.add(sample)
            return []
        if not self.auto:
            return []
        c = self.config
        speed = float(np.max(np.abs(sample.dq)))
        out: list[Segment] = []
        if speed < c.rest_speed:
            if self._still_since is None:
                self._still_since = sample.time
            still_long = sample.time - self._still_since >= c.rest_time
        else:
            self._still_since = None
            still_long = False
        if self._auto is not None:
            self._auto.add(sample)
            if still_long:
                seg = self._auto.segment("auto", self.feature, 1.0, 0.0)
                self._auto = None
                self._at_rest = True
                s = arc_length(seg.q, seg.ee, c.space)[-1]
                if s >= c.min_path:
                    out.append(seg)
                else:
                    self.ignored += 1
        elif self._at_rest:
            if speed >= c.move_speed:
                self._auto = _Buffer(c.max_samples)
                for s in self._preroll:
                    self._auto.add(s)
                self._auto.add(sample)
                self._at_rest = False
        elif still_long:
            self._at_rest = True
        # Pre-roll: the last still sample and the slow ones after it (a trace starts from there).
        if speed < c.rest_speed or len(self._preroll) >= self._PREROLL:
            self._preroll = [sample]
        else:
            self._preroll.append(sample)
        return out

    _PREROLL = 2000


def make_trace(segment: Segment, config: CaptureConfig, name: str, provenance: dict[str, Any] | None = None) -> FeatureTrace:
    """The feature trace of ``segment``: still ends trimmed, ``n_states`` states along the path."""
    if len(segment) < 2:
        raise CaptureError(f"trace {name!r}: a trace needs at least 2 samples, got {len(segment)}")
    trim = config.trim_explicit or segment.source == "auto"
    sl = trim_still(segment.dq, config.rest_speed) if trim else slice(0, len(segment))
    q, t, ee, obj = segment.q[sl], segment.times[sl], segment.ee[sl], segment.objects[sl]
    if len(q) < 2:
        raise CaptureError(f"trace {name!r}: fewer than 2 samples after trimming the still ends")
    states, times = resample_path(q, t, obj, config.n_states, ee=ee, space=config.space)
    prov = {
        "source": segment.source,
        "start_seq": int(segment.seqs[sl][0]), "end_seq": int(segment.seqs[sl][-1]),
        "start_time": float(t[0]), "end_time": float(t[-1]),
        "recorded_samples": len(segment), "trimmed_samples": int(len(q)),
        "gaps": [g.to_dict() for g in segment.gaps],
        "missing": int(sum(g.missing for g in segment.gaps)),
        "decimated": segment.decimated,
        "resampling": {"n_states": config.n_states, "space": config.space, "method": "equal arc length, FK rebuilt"},
    }
    prov.update(provenance or {})
    try:
        return FeatureTrace(states=states, v0=segment.v0, vn=segment.vn, feature=segment.feature, name=name,
                            timestamps=times, provenance=prov)
    except InvalidTrace as exc:
        raise CaptureError(str(exc)) from None
