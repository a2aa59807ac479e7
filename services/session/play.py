"""``ferl session play``: republish a recording onto a live bus under a new session name, paced in time.

Each recorded frame is rebuilt byte for byte (:meth:`services.session.reader.Entry.frame`, either
layout) and put on its key below the new session (``sim/state`` -> ``ferl/<new>/sim/state``),
reliably (congestion control BLOCK: a replay loses nothing), at the recorded intervals divided by
``rate`` (0: as fast as the bus takes them), in publish-time order: the senders' zenoh timestamps
place a button press among the states as it was sent, not as it happened to reach the recorder,
whose links may lag differently (``window`` bounds the lag this undoes). zenoh-python runs each
subscription's callbacks on a thread of its own, so a receiver with several subscriptions may see
close messages of different keys out of order; play leaves ``switch_gap`` seconds of quiet before
each message on another key than the one before (capture itself reads its two keys through one
subscription). By default only the session's inputs are played (:data:`DEFAULT_KEYS`: the sensor
stream and what people sent to capture, the learners and the robot), so capture and the learners
of the new session recompute their outputs from them.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

import zenoh

from ..common import recording as R
from ..common.bus import Bus
from ..common.keys import check_name
from .reader import Entry, Session

DEFAULT_KEYS = ("sim/state", "sim/interaction", "capture/cmd", "feature/*/cmd", "reward/cmd")
"""Key expressions (relative to ``ferl/<session>/``) played by default: the inputs of capture and
the learners. Outputs (traces, acks, models, status) are what a replay recomputes."""


@dataclass(frozen=True)
class PlayConfig:
    """What to replay, how fast."""

    keys: tuple[str, ...] = DEFAULT_KEYS
    rate: float = 1.0
    """Speed factor over the recorded timing; 0 = as fast as possible."""
    window: float = 2.0
    """Seconds of stream held to put messages in publish-time order (the largest receive lag undone)."""
    switch_gap: float = 0.1
    """Seconds of quiet before a message on another key than the previous one (see the module docstring)."""

    def __post_init__(self) -> None:
        if not self.window >= 0:
            raise ValueError(f"--window: expected seconds >= 0, got {self.window!r}")
        if not self.switch_gap >= 0:
            raise ValueError(f"--switch-gap: expected seconds >= 0, got {self.switch_gap!r}")
        if not self.rate >= 0:
            raise ValueError(f"--rate: expected a speed factor >= 0 (0: as fast as possible), got {self.rate!r}")
        for k in self.keys:
            if not k or k.startswith("/") or k.startswith("ferl/"):
                raise ValueError(f"--keys: expected a key expression relative to ferl/<session>/ "
                                 f"(e.g. sim/state, feature/*/cmd), got {k!r}")
            try:
                zenoh.KeyExpr(f"ferl/s/{k}")
            except zenoh.ZError as exc:
                raise ValueError(f"--keys: {k!r} is not a key expression ({exc})") from None


def recorded_session(rec: Session) -> str:
    return rec.session


def _matches(exprs: list, key: str) -> bool:
    try:
        k = zenoh.KeyExpr(f"ferl/s/{key}")
    except zenoh.ZError:
        return False
    return any(x.intersects(k) for x in exprs)


def selected(rec: Session, keys: tuple[str, ...]) -> list[str]:
    """Recorded topics holding bus messages whose keys may match ``keys`` (``/capture/trace`` for
    ``capture/trace/*``); :func:`play` checks each message's own key."""
    exprs = [zenoh.KeyExpr(f"ferl/s/{k}") for k in keys]
    out = []
    for t in rec.topics():
        if t.startswith("/recorder/") or t == R.JOINT_STATES:
            continue
        probe = t[1:] + "/x" if t == R.TRACE_TOPIC else t[1:]
        if _matches(exprs, probe) or _matches(exprs, t[1:]):
            out.append(t)
    return out


def in_publish_order(entries: Iterable[Entry], window: float) -> Iterator[Entry]:
    """``entries`` (in log-time order) re-sorted by publish time, holding ``window`` seconds of them."""
    heap: list[tuple[int, int, Entry]] = []
    lag = int(window * 1e9)
    for i, e in enumerate(entries):
        heapq.heappush(heap, (e.publish_time, i, e))
        while heap and heap[0][0] < e.log_time - lag:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


def play(rec: Session, bus: Bus, config: PlayConfig, on_progress: Callable[[int], None] | None = None) -> dict[str, int]:
    """Replay ``rec`` onto ``bus`` (whose session is the new name); returns frames put per key (new)."""
    check_name("session", bus.keys.session)
    topics = selected(rec, config.keys)
    exprs = [zenoh.KeyExpr(f"ferl/s/{k}") for k in config.keys]
    new_prefix = f"{bus.keys.prefix}/"
    pubs: dict[str, zenoh.Publisher] = {}
    counts: dict[str, int] = {}
    t0_rec: int | None = None
    t0 = time.perf_counter()
    n = 0
    previous = None
    entry: Entry
    for entry in in_publish_order(rec.entries(topics), config.window):
        rel, frame = entry.keyed_frame()
        if entry.topic == R.TRACE_TOPIC and not _matches(exprs, rel):
            continue
        key = new_prefix + rel
        if previous is not None and key != previous and config.switch_gap > 0:
            time.sleep(config.switch_gap)
        previous = key
        pub = pubs.get(key)
        if pub is None:
            pub = pubs[key] = bus.zenoh.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                          reliability=zenoh.Reliability.RELIABLE)
        if t0_rec is None:
            t0_rec = entry.publish_time
        if config.rate > 0:
            delay = t0 + (entry.publish_time - t0_rec) / 1e9 / config.rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        pub.put(frame)
        counts[key] = counts.get(key, 0) + 1
        n += 1
        if on_progress is not None and n % 1000 == 0:
            on_progress(n)
    for pub in pubs.values():
        pub.undeclare()
    return counts
